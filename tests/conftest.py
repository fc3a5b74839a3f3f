"""Test-wide settings: the lab's own tests run on the flat renderer (fast, no GL); the realistic
renderer's tests (test_render*.py, test_app_realistic.py) ask for it explicitly."""

import os

os.environ.setdefault("PROJKIN_RENDERER", "flat")
