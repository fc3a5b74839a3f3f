"""The plant a servo drives: read joints and images, command a joint velocity for one period.

``Plant`` is the interface (a real robot + cameras, or the simulator); ``ScenePlant`` plays it on
a simulated scene: the robot integrates the command for ``dt`` with each joint clipped at
``max_joint_speed`` (the robot's own limit, independent of any controller's) and at its joint
limits, and the cameras add Gaussian pixel noise. ``run_loop`` closes the loop for any
controller with ``step(q, left, right) -> ServoCommand``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Plant(Protocol):
    """A robot with two cameras, driven one control period at a time."""

    dt: float

    def read(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Current joint reading q (n,) and marker images left, right (M, 2), NaN if unseen."""
        ...

    def command(self, qdot: np.ndarray) -> None:
        """Apply the joint velocity qdot (n,) for one period dt."""
        ...


class SceneLike(Protocol):
    """What ``ScenePlant`` needs of a scene (the simulator's SimScene has it)."""

    robot: Any  # check_q(q), q_lower, q_upper

    def observe(
        self, q: np.ndarray, sigma: float = ..., rng: np.random.Generator | None = ...
    ) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass
class ScenePlant:
    """A ``Plant`` on a simulated scene (anything with ``robot`` and ``observe(q, sigma, rng)``).

    Args:
        scene: the simulator's SimScene.
        q: (n,) start configuration.
        dt: control period (s).
        sigma: image noise (px, per coordinate) of every read.
        max_joint_speed: per-joint speed cap of the robot (rad/s), applied by clipping.
        rng: noise generator.
    """

    scene: SceneLike
    q: np.ndarray
    dt: float = 0.1
    sigma: float = 0.1
    max_joint_speed: float = 1.0
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    def __post_init__(self):
        robot = self.scene.robot
        self.q = np.array(robot.check_q(self.q), dtype=float)
        for name in ("dt", "max_joint_speed"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be a positive number, got {v!r}")
        if not (np.isfinite(self.sigma) and self.sigma >= 0):
            raise ValueError(f"sigma: must be a non-negative number, got {self.sigma!r}")
        self._lo = np.asarray(robot.q_lower, dtype=float)
        self._hi = np.asarray(robot.q_upper, dtype=float)

    def read(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        left, right = self.scene.observe(self.q, self.sigma, self.rng)
        return self.q.copy(), left, right

    def true_images(self) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free marker images at the current configuration (for scoring)."""
        return self.scene.observe(self.q)

    def command(self, qdot) -> None:
        qdot = np.asarray(qdot, dtype=float)
        if qdot.shape != self.q.shape or not np.isfinite(qdot).all():
            raise ValueError(f"qdot: expected {self.q.size} finite numbers, got shape {qdot.shape}")
        v = np.clip(qdot, -self.max_joint_speed, self.max_joint_speed)
        self.q = np.clip(self.q + self.dt * v, self._lo, self._hi)


@dataclass
class LoopLog:
    """One closed-loop run: per period, the true (noise-free) RMS image error before the command,
    the joint reading, the command and the controller's wall time."""

    error_px: np.ndarray
    q: np.ndarray
    commands: list
    step_s: np.ndarray
    step_cpu_s: np.ndarray | None = None  # the controller's CPU time (this thread) per period


def rms_error(left, right, target_left, target_right) -> float:
    """RMS Euclidean pixel error over the marker images seen in both (as the servos measure)."""
    e = np.stack([left, right]) - np.stack([target_left, target_right])
    ok = np.isfinite(e).all(-1)
    return float(np.sqrt(np.mean(np.sum(e[ok] ** 2, axis=-1)))) if ok.any() else float("nan")


def run_loop(controller, plant: ScenePlant, steps: int, target_left=None, target_right=None) -> LoopLog:
    """Run ``steps`` control periods of ``controller`` on ``plant`` (no early stop).

    The error is scored on the plant's noise-free images against the controller's targets (or
    the given ones).
    """
    tl = controller.target_left if target_left is None else np.asarray(target_left, float)
    tr = controller.target_right if target_right is None else np.asarray(target_right, float)
    errors, qs, cmds, times, cpu = [], [], [], [], []
    for _ in range(int(steps)):
        errors.append(rms_error(*plant.true_images(), tl, tr))
        q, left, right = plant.read()
        t0, c0 = time.perf_counter(), time.thread_time()
        cmd = controller.step(q, left, right)
        cpu.append(time.thread_time() - c0)
        times.append(time.perf_counter() - t0)
        qs.append(q)
        cmds.append(cmd)
        plant.command(cmd.qdot)
    errors.append(rms_error(*plant.true_images(), tl, tr))
    qs.append(plant.q.copy())
    return LoopLog(np.array(errors), np.array(qs), cmds, np.array(times), np.array(cpu))
