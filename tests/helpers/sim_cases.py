"""Shared simulator cases for the end-to-end tests: scenes, trial data and held-out errors."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from projkin.estimation.calibration import calibrate
from projkin.model import ProjectiveModel
from projkin.control.servo import Servo
from projkin.control.config import ServoConfig
from projkin.sim.scene import SimScene, make_scene
from projkin.sim.trials import held_out_errors as trials_held_out_errors
from projkin.sim.trials import make_trials

# (robot, seed, random rig): the project's arms with their default rigs, and random arms and rigs.
CASES = [("rx90", 0, False), ("ur5", 0, False), ("rx90", 1, True), ("ur5", 2, True),
         ("random6r", 3, True), ("random6r", 4, True), ("random6r", 5, True)]


@dataclass
class Case:
    scene: SimScene
    model: ProjectiveModel
    sigma: float
    rng: np.random.Generator


@lru_cache(maxsize=None)
def fitted(robot: str, seed: int, random_rig: bool, sigma: float) -> Case:
    rng = np.random.default_rng(seed)
    scene = make_scene(robot, rng=rng, random_rig=random_rig)
    trials = make_trials(scene, sigma=sigma, rng=rng)
    return Case(scene, calibrate(trials), sigma, rng)


def held_out_errors(case: Case, n: int = 100, max_offset: float = 0.5) -> np.ndarray:
    """Finite pixel errors of the model's predictions at random configurations vs the simulator."""
    e = trials_held_out_errors(case.scene, case.model, n, max_offset)
    return e[np.isfinite(e)]


def run_servo(case: Case, q_start, q_goal, config: ServoConfig, steps: int = 100, sigma: float | None = None,
              rng=None):
    """Closed loop on the simulator: measured images (noisy) in, q̇ applied for dt. Returns the log."""
    sigma = case.sigma if sigma is None else sigma
    rng = np.random.default_rng(7) if rng is None else rng
    tl, tr = case.scene.observe(q_goal)
    servo = Servo(case.model, tl, tr, config)
    q = np.array(q_start, dtype=float)
    log = []
    for _ in range(steps):
        left, right = case.scene.observe(q, sigma, rng)
        cmd = servo.step(q, left, right)
        log.append((q.copy(), cmd))
        if cmd.converged:
            break
        q = q + config.dt * cmd.qdot
    return log
