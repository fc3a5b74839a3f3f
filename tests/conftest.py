"""Test-wide settings and fixtures.

- The lab's own tests run on the flat renderer (fast, no GL); the realistic renderer's tests
  (test_render*.py, test_app_realistic.py) ask for it explicitly.
- ``server``: a lab server on a free port, stopped after the test (needs viser).

The helpers shared by the test modules are in tests/helpers/.
"""

import os

import pytest

os.environ.setdefault("PROJKIN_RENDERER", "flat")


@pytest.fixture
def server():
    """A lab server on a free port (the loopback tests' browsers connect to it), stopped after."""
    from app.server import LabServer

    srv = LabServer(port=0, verbose=False, animate=1, rate_hz=60.0, grace_s=30.0).start()
    try:
        yield srv
    finally:
        srv.stop()
