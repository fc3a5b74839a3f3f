"""Screenshot of the lab's camera images after a fit: the predictions' uncertainty ellipses.

    .venv/bin/python scripts/ellipses_screenshot.py ellipses.png   (the README shows a crop of it)
"""

from __future__ import annotations

import sys

import cv2
import numpy as np

from app.headless import run_until
from app.lab import Lab
from app.lab_state import CommandKind, LabSettings, Phase
from app.overlays import OverlayBuilder, ViewOptions


def main(path: str, robot: str = "ur5", seed: int = 3) -> None:
    lab = Lab(LabSettings(robot=robot, seed=seed), animate=0)
    try:
        lab.push(CommandKind.RUN_TRIALS)
        run_until(lab, {Phase.TRIALS}, 120, "trial motions")
        lab.push(CommandKind.FIT)
        run_until(lab, {Phase.FITTING}, 120, "fit")
        lab.tick()
        images = OverlayBuilder(lab).display_images(ViewOptions(zoom=True, scale=0.75, trails=False,
                                                                epipolar_marker=None))
        cv2.imwrite(path, cv2.cvtColor(np.hstack(images), cv2.COLOR_RGB2BGR))
    finally:
        lab.close()


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "uncertainty_ellipses.png")
