"""Camera names (docs/interface.md, "More than two cameras"): a file's optional top-level
``"cameras": ["left", "right", "top"]``, checked once for every reader.

The default ``["left", "right"]`` makes every file without the key read exactly as before. The
first two cameras listed fix the projective frame; an entry per camera is held under its name.
"""

from __future__ import annotations

import re
from typing import Any

from projkin.io.checks import Where, as_list, show

DEFAULT_CAMERAS = ("left", "right")
NAME = re.compile(r"^[a-z][a-z0-9_]*$")
# Keys of the objects that hold one entry per camera (a trial or image sample, a servo line and
# its answer, predict's output, the model): a camera may not take one of these names.
RESERVED = frozenset(
    {
        "q",
        "joint",
        "t",
        "t_image",
        "format",
        "cameras",
        "qdot",
        "error_px",
        "converged",
        "error",
        "reason",
        "markers",
        "operators",
        "distortion",
        "model",
        "samples",
        "uncertainty",
    }
)


def parse_camera_names(x: Any, where: Where) -> list[str]:
    """The ``cameras`` list: at least two distinct names (lower-case letters, digits and ``_``,
    starting with a letter; no reserved key, none ending in ``_cov``); ``None`` → the default."""
    if x is None:
        return list(DEFAULT_CAMERAS)
    items = as_list(x, where, 'a list of camera names, e.g. ["left", "right", "top"]')
    if len(items) < 2:
        raise where.error(f"expected at least two cameras (the first two fix the projective frame), got {len(items)}")
    for i, name in enumerate(items):
        if not isinstance(name, str) or not NAME.match(name):
            raise where.index(i).error(
                f"expected a camera name (lower-case letters, digits and _, starting with a letter), got {show(name)}"
            )
        if name in RESERVED or name.endswith("_cov"):
            raise where.index(i).error(f"{show(name)} is a key of the files; name the camera otherwise")
    if len(set(items)) != len(items):
        dup = next(n for n in items if items.count(n) > 1)
        raise where.error(f"camera {show(dup)} is named twice")
    return list(items)


def check_camera_names(names: Any, what: str = "cameras") -> list[str]:
    """`parse_camera_names` for names given in code (ValueError naming ``what``)."""
    return parse_camera_names(list(names), Where(None, what))
