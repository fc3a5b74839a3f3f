"""A simulated rig of three cameras (docs/interface.md, "More than two cameras"): a random 6R arm
and stereo rig, a third camera looking from above and to the side (`projkin.sim.cameras.extra_camera`),
trials seen by all three and the model calibrated on them."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cache

import numpy as np

from projkin.estimation.calibration import calibrate
from projkin.estimation.more_cameras import refine_with_more_cameras
from projkin.model import ProjectiveModel
from projkin.sim.cameras import SimCamera, extra_camera
from projkin.sim.scene import SimScene, make_scene
from projkin.sim.trials import make_trials
from projkin.trials import TrialData

SIGMA = 0.1


@dataclass
class ThreeCameras:
    scene: SimScene
    top: SimCamera
    trials: TrialData
    model: ProjectiveModel

    def observe(self, q, sigma: float = 0.0, rng=None) -> dict[str, np.ndarray]:
        """Every camera's (M, 2) marker images at q (n,), noise σ px."""
        left, right = self.scene.observe(q, sigma, rng) if sigma else self.scene.observe(q)
        return {"left": left, "right": right, "top": self.top.observe(self.scene, q, sigma, rng)}


@cache
def three_cameras(seed: int) -> ThreeCameras:
    """The rig of ``seed``, calibrated with all three cameras as `projkin calibrate` does (cached:
    treat as read-only)."""
    rng = np.random.default_rng(seed)
    scene = make_scene("random6r", rng=rng, random_rig=True)
    trials = make_trials(scene, sigma=SIGMA, rng=rng)
    top = extra_camera(scene, rng)
    pts = np.stack([top.observe(scene, q, SIGMA, rng) for q in trials.q])
    trials3 = dataclasses.replace(trials, camera_names=["left", "right", "top"], more={"top": pts})
    return ThreeCameras(scene, top, trials3, refine_with_more_cameras(calibrate(trials3), trials3))
