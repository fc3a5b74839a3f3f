"""Test-wide settings and fixtures.

- The lab's own tests run on the flat renderer (fast, no GL); the realistic renderer's tests
  (test_render*.py, test_app_realistic.py) ask for it explicitly.
- Tests marked ``recorded`` (``helpers.data.needs_recorded`` / ``needs_aruco``) are skipped, naming
  what is missing, when the recorded data is not found (see helpers/data.py).
- ``server``: a lab server on a free port, stopped after the test (needs viser).

The helpers shared by the test modules are in tests/helpers/.
"""

import os

import pytest

os.environ.setdefault("PROJKIN_RENDERER", "flat")

from helpers import data  # noqa: E402  (after the renderer default: nothing here imports projkin)


def pytest_collection_modifyitems(config, items):
    for item in items:
        for marker in item.iter_markers("recorded"):
            gone = data.missing(marker.args or (data.TRIALS_NAME,))
            if gone:
                item.add_marker(pytest.mark.skip(
                    reason=f"recorded data not found: {', '.join(gone)} in {data.SHARED_DATA} "
                           f"(looked in {len(data.candidates())} places; set PROJKIN_SHARED_DATA)"))


@pytest.fixture
def server():
    """A lab server on a free port (the loopback tests' browsers connect to it), stopped after;
    skipped without viser or its websocket client."""
    pytest.importorskip("viser")
    pytest.importorskip("websockets.sync.client")
    from app.server import LabServer

    srv = LabServer(port=0, verbose=False, animate=1, rate_hz=60.0, grace_s=30.0).start()
    try:
        yield srv
    finally:
        srv.stop()
