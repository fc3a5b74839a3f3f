"""The realistic renderer's offscreen GL context (MuJoCo), looked for once.

``@gl`` marks a test that renders with the realistic renderer when a GL context can be made (and
with the flat one otherwise); ``@needs_gl`` one that needs the context, skipped without it.
``pytest -m "not gl"`` deselects both.
"""

from __future__ import annotations

import pytest

try:
    from projkin.sim.render.realistic import gl_available
except ImportError as e:  # MuJoCo not installed
    GL_OK, GL_WHY = False, f"the realistic renderer cannot be imported: {e}"
else:
    GL_OK, GL_WHY = gl_available()

gl = pytest.mark.gl


def needs_gl(test):
    """Marked ``gl``, and skipped when no GL context can be made."""
    return gl(pytest.mark.skipif(not GL_OK, reason=f"no GL context: {GL_WHY}")(test))
