"""The checks of single values in the files of docs/interface.md, shared by every reader (trials,
models, targets, image indexes, servo lines): each raises a ``ValueError`` whose message names the
file and the place in it (``Where``, e.g. ``trials.json: samples[12].left[3]: expected [u, v] or
null, got "abc"``); image points, joint vectors and joint types.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any

import numpy as np

from projkin.model import FORMAT_MODEL
from projkin.trials import FORMAT_TRIALS

MAX_ABS_PIXEL = 1e7  # beyond this a "pixel" is a unit or parsing bug, not an image point
MAX_ABS_ANGLE = 1e3  # radians; ~160 turns, far past any joint's range
MAX_IMAGE_SIDE = 100_000


# --------------------------------------------------------------------------------------------
# Locations and checks of single values


class Where:
    """A place in a JSON document, for error messages: ``file: samples[3].left[1]``."""

    def __init__(self, file: str | os.PathLike | None, path: str = "") -> None:
        self.file = "" if file is None else str(file)
        self.path = path

    def key(self, name: str) -> Where:
        return Where(self.file, f"{self.path}.{name}" if self.path else name)

    def index(self, i: int) -> Where:
        return Where(self.file, f"{self.path}[{i}]")

    def error(self, message: str) -> ValueError:
        parts = [p for p in (self.file, self.path) if p]
        return ValueError(": ".join([*parts, message]))


def show(x: Any, limit: int = 40) -> str:
    """Short JSON-like text of a value for messages (``"abc"``, ``NaN``, ``true``)."""
    try:
        text = json.dumps(x, allow_nan=True)
    except (TypeError, ValueError):
        text = repr(x)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_number(x: Any) -> bool:
    # bool is an int in Python, but `true` is never a number in these files.
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def number(x: Any, where: Where, *, limit: float | None = None, what: str = "a number") -> float:
    if not _is_number(x):
        raise where.error(f"expected {what}, got {show(x)}")
    try:
        v = float(x)
    except OverflowError:  # an integer with hundreds of digits
        raise where.error(f"expected {what}, got a huge integer") from None
    if not math.isfinite(v):
        raise where.error(f"expected a finite number, got {show(x)}")
    if limit is not None and abs(v) > limit:
        raise where.error(f"implausible value {v!r} (|x| > {limit:g})")
    return v


def number_or_null(x: Any, where: Where, *, nonnegative: bool = False) -> float:
    """A finite number, or ``null`` read as NaN (a statistic that was not computed)."""
    if x is None:
        return float("nan")
    v = number(x, where)
    if nonnegative and v < 0:
        raise where.error(f"expected a number >= 0, got {show(x)}")
    return v


def integer(x: Any, where: Where, lo: int | None = None, hi: int | None = None, what: str = "an integer") -> int:
    """An integer in [lo, hi]; integral floats such as ``2.0`` are accepted (MATLAB, numpy writers)."""
    if not _is_number(x):
        raise where.error(f"expected {what}, got {show(x)}")
    try:
        v = float(x)
    except OverflowError:
        raise where.error(f"expected {what}, got a huge integer") from None
    if not math.isfinite(v) or v != int(v):
        raise where.error(f"expected {what}, got {show(x)}")
    i = int(x)
    if (lo is not None and i < lo) or (hi is not None and i > hi):
        rng = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise where.error(f"{i} out of range, expected {what} in {rng}")
    return i


def as_list(x: Any, where: Where, what: str, n: int | None = None) -> list:
    if not isinstance(x, list):
        raise where.error(f"expected {what}, got {show(x)}")
    if n is not None and len(x) != n:
        raise where.error(f"expected {what}, got a list of {len(x)}")
    return x


def as_object(x: Any, where: Where, what: str = "an object") -> dict:
    if not isinstance(x, dict):
        raise where.error(f"expected {what}, got {show(x)}")
    return x


def require(obj: dict, name: str, where: Where, what: str) -> Any:
    if name not in obj:
        raise where.key(name).error(f"missing (expected {what})")
    return obj[name]


def vector(x: Any, where: Where, n: int, what: str, limit: float | None = None) -> np.ndarray:
    items = as_list(x, where, what, n)
    return np.array([number(v, where.index(i), limit=limit) for i, v in enumerate(items)], dtype=float)


def matrix(x: Any, where: Where, rows: int, cols: int) -> np.ndarray:
    what = f"a {rows}x{cols} matrix (list of {rows} rows of {cols} numbers)"
    items = as_list(x, where, what, rows)
    out = np.empty((rows, cols))
    for r, row in enumerate(items):
        if not isinstance(row, list) or len(row) != cols:
            raise where.index(r).error(f"expected a row of {cols} numbers, got {show(row)}")
        out[r] = [number(v, where.index(r).index(c)) for c, v in enumerate(row)]
    return out


def check_format(obj: Any, where: Where, expected: str) -> dict:
    obj = as_object(obj, where, f'a JSON object with "format": "{expected}"')
    if "format" not in obj:
        raise where.key("format").error(f'missing (expected "{expected}")')
    tag = obj["format"]
    if tag != expected:
        hint = ""
        if tag == FORMAT_TRIALS:
            hint = " (this is a trial data file)"
        elif tag == FORMAT_MODEL:
            hint = " (this is a model file)"
        raise where.key("format").error(f'expected "{expected}", got {show(tag)}{hint}')
    return obj


def parse_image_size(x: Any, where: Where) -> tuple[int, int]:
    items = as_list(x, where, "[width, height] in pixels", 2)
    w, h = (integer(v, where.index(i), 1, MAX_IMAGE_SIDE, "a positive integer") for i, v in enumerate(items))
    return (w, h)


# --------------------------------------------------------------------------------------------
# Shared pieces: image points and joint vectors (also used for q-files, targets, servo lines)


def parse_points(x: Any, where: Where | str | None, n_markers: int) -> np.ndarray:
    """(n_markers, 2) pixels from a JSON list of ``[u, v]`` or ``null`` (NaN) per marker.

    Args:
        x: the decoded JSON value.
        where: a location for messages (a string is taken as the prefix, e.g. ``"line 3: left"``).
        n_markers: expected number of markers.
    """
    where = where if isinstance(where, Where) else Where(None, where or "")
    items = as_list(x, where, f"a list of {n_markers} markers ([u, v] or null)")
    if len(items) != n_markers:
        raise where.error(f"expected {n_markers} markers (n_markers), got {len(items)}")
    out = np.full((n_markers, 2), np.nan)
    for m, p in enumerate(items):
        if p is None:
            continue
        if not isinstance(p, list) or len(p) != 2:
            raise where.index(m).error(f"expected [u, v] or null, got {show(p)}")
        out[m] = [number(v, where.index(m).index(k), limit=MAX_ABS_PIXEL) for k, v in enumerate(p)]
    return out


def parse_joints(x: Any, where: Where | str | None, n_joints: int) -> np.ndarray:
    """(n_joints,) joint readings (radians; metres for prismatic joints) from a JSON list of numbers."""
    where = where if isinstance(where, Where) else Where(None, where or "")
    items = as_list(x, where, f"a list of {n_joints} joint angles")
    if len(items) != n_joints:
        raise where.error(f"expected {n_joints} joint angles, got {len(items)}")
    return np.array([number(v, where.index(i), limit=MAX_ABS_ANGLE) for i, v in enumerate(items)])


# --------------------------------------------------------------------------------------------
# JSON files


# --------------------------------------------------------------------------------------------
# Trial data: projkin-trials/1

JOINT_TYPES = ("revolute", "prismatic")


def parse_joint_types(x: Any, where: Where, n_joints: int) -> list[str]:
    """``joint_types``: one of "revolute" / "prismatic" per joint; ``null`` or absent: all revolute."""
    if x is None:
        return ["revolute"] * n_joints
    items = as_list(x, where, f'a list of {n_joints} joint types ("revolute" or "prismatic")')
    if len(items) != n_joints:
        raise where.error(f"expected {n_joints} joint types (one per joint), got {len(items)}")
    for i, v in enumerate(items):
        if v not in JOINT_TYPES:
            raise where.index(i).error(f'expected "revolute" or "prismatic", got {show(v)}')
    return list(items)


# --------------------------------------------------------------------------------------------
# Model: projkin-model/1
