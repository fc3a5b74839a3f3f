"""Helpers shared by the test modules; no test module imports another.

- ``cli``: ``python -m projkin`` in a subprocess (``run_projkin``, ``env``, ``assert_error``).
- ``data``: the recorded data beside the repository (``RECORDED``, ``ARUCO``, the ``recorded`` marker).
- ``models``: small models with known answers (``projective_model``, ``random_model``, ``plant_model``,
  ``true_model``, ``small_model``).
- ``lab``: the Viser lab in a loopback server (``open_lab``, ``wait_for``, ``rss_mb``, ``fitted_lab``).
- ``browser``: the Chromium the browser tests (and scripts/*_screenshots.py) drive.
- ``sim_cases``, ``poe_arms``: simulator cases and product-of-exponentials arms.

``tests/fake_browser.py`` (the scripted browser) stays beside the tests: benchmarks/bench_app.py
imports it from there.
"""

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
