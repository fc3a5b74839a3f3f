"""Uncalibrated visual servoing with a Broyden-estimated image Jacobian (Jägersand; Hosoda & Asada).

Nothing is known — no camera, no kinematics, no model. The image Jacobian J (4M × n: pixels of
every marker in both cameras per joint) is initialised from small probe motions of each joint
executed on the plant, then corrected after every period by Broyden's rank-one secant update

    J ← J + α (Δs - J Δq) Δqᵀ / (Δqᵀ Δq),

from the measured image change Δs and the joint change Δq read from the robot. The control law
is q̇ = -λ J⁺ (s - s*) with a damped pseudo-inverse and, by default, projkin's own gain schedule
(the same adaptive gain on the RMS pixel error, the same speed limit).

The probes are ordinary commands of ``step``: for the first n periods the servo answers
"probing joint i" and moves joint i by ``probe_rad`` (from the start pose), so any loop that
applies ``step``'s commands runs them on the plant. ``initialise(plant)`` does the same through
the ``Plant`` interface before the loop starts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from projkin.baselines.common import (
    adaptive_gain,
    check_gains,
    check_limits,
    check_measurement,
    check_targets,
    stop_or_converged,
)
from projkin.control.config import ServoCommand, ServoConfig
from projkin.control.law import damped_pinv, image_error
from projkin.control.safety import safe_command

_DEFAULT = ServoConfig()


@dataclass
class BroydenConfig:
    """Settings of the Broyden servo.

    Attributes:
        gain, lam, lam_0, lam_inf, lam_slope: gain schedule, as ``projkin.control.config.ServoConfig``
            (adaptive on the RMS pixel error with projkin's λ₀, λ∞, λ'₀; projkin's own
            default "planned" needs its model's IK goal, which Broyden has not).
        dt: control period (s).
        max_qdot: joint-speed limit (rad/s), by scaling the whole command.
        tol_px: convergence threshold on the RMS pixel error.
        damping_threshold: relative singular value below which the pseudo-inverse is damped.
        min_markers: fewest markers each camera must see (with a target and a Jacobian row).
        probe_rad: size of each joint's probe motion (rad).
        update_rate: Broyden step α in (0, 1].
        min_update_rad: no update when the joints moved less than this (noise would dominate Δs).
        q_lower, q_upper: optional (n,) joint limits the command never leaves in one period.
    """

    gain: str = "adaptive"
    lam: float = _DEFAULT.lam
    # 8, not projkin's 4: the estimated Jacobian's linear law needs the larger gain near the
    # target to arrive within a run (projkin's λ₀ = 4 only filters noise after its IK goal).
    lam_0: float = 8.0
    lam_inf: float = _DEFAULT.lam_inf
    lam_slope: float = _DEFAULT.lam_slope
    dt: float = _DEFAULT.dt
    max_qdot: float = _DEFAULT.max_qdot
    tol_px: float = _DEFAULT.tol_px
    damping_threshold: float = _DEFAULT.damping_threshold
    min_markers: int = _DEFAULT.min_markers
    probe_rad: float = 0.05
    update_rate: float = 0.5
    min_update_rad: float = 0.01
    q_lower: np.ndarray | None = None
    q_upper: np.ndarray | None = None

    def __post_init__(self):
        check_gains(self)
        if not (np.isfinite(self.probe_rad) and self.probe_rad > 0):
            raise ValueError(f"probe_rad: must be a positive number, got {self.probe_rad!r}")
        if not (np.isfinite(self.update_rate) and 0 < self.update_rate <= 1):
            raise ValueError(f"update_rate: must be in (0, 1], got {self.update_rate!r}")
        if not (np.isfinite(self.min_update_rad) and self.min_update_rad >= 0):
            raise ValueError(f"min_update_rad: must be a non-negative number, got {self.min_update_rad!r}")
        if self.probe_rad > self.max_qdot * self.dt:
            raise ValueError(
                f"probe_rad: {self.probe_rad} rad cannot be moved in one period at max_qdot = {self.max_qdot} rad/s"
            )
        self.q_lower, self.q_upper = check_limits(self.q_lower, self.q_upper)

    def gain_at(self, error_px: float) -> float:
        if self.gain == "constant":
            return self.lam
        return adaptive_gain(error_px, self.lam_0, self.lam_inf, self.lam_slope)


@dataclass
class BroydenUVS:
    """Broyden uncalibrated visual servo towards image targets.

    Args:
        n_joints: number of joints.
        target_left, target_right: (M, 2) target pixels (NaN for markers without a target).
        config: settings.
        jacobian: optional (2, M, 2, n) initial Jacobian (pixels per radian); skips the probes.

    ``step(q, left, right) -> ServoCommand``, as ``projkin.control.servo.Servo``; the first n calls
    (without ``jacobian``) return the probe motions.
    """

    n_joints: int
    target_left: np.ndarray
    target_right: np.ndarray
    config: BroydenConfig = field(default_factory=BroydenConfig)
    jacobian: np.ndarray | None = None
    iteration: int = 0
    n_updates: int = 0
    name: str = "Broyden UVS"

    def __post_init__(self):
        if int(self.n_joints) != self.n_joints or self.n_joints < 1:
            raise ValueError(f"n_joints: must be a positive integer, got {self.n_joints!r}")
        self.n_joints = int(self.n_joints)
        if not isinstance(self.config, BroydenConfig):
            raise ValueError("config: expected a BroydenConfig")
        self.target_left, self.target_right = check_targets(self.target_left, self.target_right)
        n, M = self.n_joints, self.target_left.shape[0]
        self.config.q_lower, self.config.q_upper = check_limits(self.config.q_lower, self.config.q_upper, n)
        self._probes: list[tuple[np.ndarray, np.ndarray]] = []  # (q, s) at the start and each probe
        if self.jacobian is not None:
            J = np.asarray(self.jacobian, dtype=float)
            if J.shape != (2, M, 2, n) or np.isinf(J).any():
                raise ValueError(f"jacobian: expected shape (2, {M}, 2, {n}) without inf, got {J.shape}")
            self.jacobian = J.copy()
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def n_markers(self) -> int:
        return int(self.target_left.shape[0])

    @property
    def probing(self) -> bool:
        """True until the initial Jacobian has been measured."""
        return self.jacobian is None

    def initialise(self, plant) -> int:
        """Run the probe motions on ``plant`` (a ``Plant``: ``read()``, ``command(qdot)``).

        Returns the number of control periods used (n for n joints, 0 if already initialised).
        """
        periods = 0
        while self.probing:
            cmd = self.step(*plant.read())
            if not self.probing:
                break  # the last probe's reading finished the Jacobian; nothing to apply yet
            plant.command(cmd.qdot)
            periods += 1
        return periods

    def _probe_step(self, q, s) -> np.ndarray | None:
        """Record a probe reading; the next probe's command, or None when the Jacobian is done."""
        cfg, n = self.config, self.n_joints
        self._probes.append((q.copy(), s.copy()))
        k = len(self._probes) - 1  # probes done so far
        q0 = self._probes[0][0]
        if k < n:
            goal = q0.copy()
            goal[k] += cfg.probe_rad
            if cfg.q_upper is not None and goal[k] > cfg.q_upper[k]:
                goal[k] = q0[k] - cfg.probe_rad
            return (goal - q) / cfg.dt
        # J ΔQ = ΔS from the joint changes actually read (the plant may not follow exactly).
        dQ = np.stack([p[0] - q0 for p in self._probes[1:]])  # (n, n): row k = probe k
        dS = np.stack([p[1] - self._probes[0][1] for p in self._probes[1:]])  # (n, 2, M, 2)
        dS = dS.reshape(n, -1)
        J = np.linalg.lstsq(dQ, np.nan_to_num(dS, nan=0.0), rcond=None)[0].T  # (4M, n)
        J[np.isnan(dS).any(axis=0)] = np.nan  # rows never seen in a probe stay unknown
        self.jacobian = J.reshape(2, self.n_markers, 2, n)
        self._probes = []
        return None

    def _update(self, q, s) -> None:
        if self._last is None:
            return
        dq = q - self._last[0]
        if np.linalg.norm(dq) < max(self.config.min_update_rad, 1e-12):
            return
        ds = (s - self._last[1]).reshape(-1)
        assert self.jacobian is not None  # not probing
        J = self.jacobian.reshape(-1, self.n_joints)
        ok = np.isfinite(ds) & np.isfinite(J).all(axis=1)
        J[ok] += self.config.update_rate * np.outer(ds[ok] - J[ok] @ dq, dq) / (dq @ dq)
        self.n_updates += 1

    def step(self, q, left, right) -> ServoCommand:
        """One control step from the joint reading q (n,) and the measured images (M, 2) each."""
        cfg, n = self.config, self.n_joints
        q, left, right = check_measurement(q, left, right, n, self.n_markers)
        self.iteration += 1
        s = np.stack([left, right])
        e, seen, rms = image_error(left, right, self.target_left, self.target_right)
        if self.probing:
            k = len(self._probes)
            qdot = self._probe_step(q, s)
            if qdot is not None:
                qdot = safe_command(q, qdot, cfg.dt, cfg.max_qdot, cfg.q_lower, cfg.q_upper)
                seen_n = (int(seen[0].sum()), int(seen[1].sum()))
                return ServoCommand(qdot, rms, False, reason=f"probing joint {k + 1}", n_visible=seen_n)
        else:
            self._update(q, s)
        self._last = (q.copy(), s)
        assert self.jacobian is not None  # given, or measured by the probes
        known = np.isfinite(self.jacobian).all(axis=(-1, -2))  # (2, M)
        used = seen & known
        n_vis = (int(used[0].sum()), int(used[1].sum()))
        done = stop_or_converged(n_vis, rms, n, cfg.min_markers, cfg.tol_px)
        if done is not None:
            return done
        J = self.jacobian[used].reshape(-1, n)
        J_pinv, cond = damped_pinv(J, cfg.damping_threshold)
        lam = cfg.gain_at(rms)
        # Limits first, the speed cap last (projkin.control.safety.safe_command).
        qdot = safe_command(q, -lam * (J_pinv @ e[used].reshape(-1)), cfg.dt, cfg.max_qdot, cfg.q_lower, cfg.q_upper)
        return ServoCommand(qdot, rms, False, cond=cond, reason="servoing", gain=lam, n_visible=n_vis)
