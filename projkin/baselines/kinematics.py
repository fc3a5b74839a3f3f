"""Metric kinematics of a serial revolute arm, pure numpy (for the calibrated baselines).

Product of exponentials: joint ``i`` turns about the line through ``axis_points[i]`` with unit
direction ``axis_dirs[i]`` (both in the robot base frame, at q = 0), and

    T_base_flange(q) = exp(ξ₁ (q₁ + o₁)) ⋯ exp(ξₙ (qₙ + oₙ)) T_base_flange(0)

with ``o`` the joint zero offsets (zero for an exact model). This is what a calibrated IBVS
needs of the robot — forward kinematics and the geometric Jacobian — read from a URDF or DH
table on a real arm. ``MetricKinematics.from_robot`` reads it from any object with
``joint_axes(q)`` and ``T_world_flange(q)`` (e.g. the simulator's SimRobot; duck-typed so
this module never imports Pinocchio).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """(3, 3) cross-product matrix of v (3,)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) Rodrigues rotation about the unit vector ``axis`` by ``angle`` radians."""
    K = skew(np.asarray(axis, dtype=float))
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def random_unit(rng: np.random.Generator, perpendicular_to: np.ndarray | None = None) -> np.ndarray:
    """A random unit 3-vector, optionally perpendicular to a given unit vector."""
    for _ in range(100):
        v = rng.normal(size=3)
        if perpendicular_to is not None:
            v -= (v @ perpendicular_to) * perpendicular_to
        norm = np.linalg.norm(v)
        if norm > 1e-6:
            return v / norm
    raise RuntimeError("random_unit: degenerate draw")  # pragma: no cover


@dataclass
class MetricKinematics:
    """Forward kinematics and geometric Jacobian of a revolute arm (product of exponentials).

    Attributes:
        axis_points: (n, 3) a point of each joint axis at q = 0, base frame, metres.
        axis_dirs: (n, 3) unit direction of each joint axis at q = 0.
        T_flange_zero: (4, 4) flange pose in the base frame at q = 0.
        joint_offsets: (n,) radians added to every joint reading (zero-position error; zeros
            for an exact model).
    """

    axis_points: np.ndarray
    axis_dirs: np.ndarray
    T_flange_zero: np.ndarray
    joint_offsets: np.ndarray = field(default=None)  # type: ignore[arg-type]  # None: zeros, in __post_init__

    def __post_init__(self):
        p = np.asarray(self.axis_points, dtype=float)
        w = np.asarray(self.axis_dirs, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
            raise ValueError(f"axis_points: expected shape (n, 3), got {p.shape}")
        if w.shape != p.shape:
            raise ValueError(f"axis_dirs: expected shape {p.shape}, got {w.shape}")
        if not (np.isfinite(p).all() and np.isfinite(w).all()):
            raise ValueError("axis_points/axis_dirs: contain NaN or inf")
        norms = np.linalg.norm(w, axis=1)
        if np.any(norms < 1e-9):
            raise ValueError("axis_dirs: every joint needs a non-zero axis direction")
        T = np.asarray(self.T_flange_zero, dtype=float)
        if T.shape != (4, 4) or not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1]):
            raise ValueError("T_flange_zero: expected a finite (4, 4) rigid transform")
        n = p.shape[0]
        o = np.zeros(n) if self.joint_offsets is None else np.asarray(self.joint_offsets, dtype=float)
        if o.shape != (n,) or not np.isfinite(o).all():
            raise ValueError(f"joint_offsets: expected {n} finite numbers, got shape {o.shape}")
        self.axis_points, self.axis_dirs = p, w / norms[:, None]
        self.T_flange_zero, self.joint_offsets = T, o

    @property
    def n_joints(self) -> int:
        return int(self.axis_points.shape[0])

    @classmethod
    def from_robot(cls, robot) -> MetricKinematics:
        """Exact kinematics of a robot object with ``n_joints``, ``joint_axes(q)`` and
        ``T_world_flange(q)`` (the simulator's SimRobot; its base is the world frame)."""
        n = int(robot.n_joints)
        points, dirs = robot.joint_axes(np.zeros(n))
        return cls(
            np.asarray(points, float), np.asarray(dirs, float), np.asarray(robot.T_world_flange(np.zeros(n)), float)
        )

    def _check_q(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n_joints,) or not np.isfinite(q).all():
            raise ValueError(f"q: expected {self.n_joints} finite joint readings, got shape {q.shape}")
        return q

    def _chain(self, q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World joint axes (points, dirs) at q and the flange pose."""
        q = self._check_q(q) + self.joint_offsets
        n = self.n_joints
        T = np.eye(4)
        points, dirs = np.empty((n, 3)), np.empty((n, 3))
        for i in range(n):
            points[i] = T[:3, :3] @ self.axis_points[i] + T[:3, 3]
            dirs[i] = T[:3, :3] @ self.axis_dirs[i]
            R = rotation_about(self.axis_dirs[i], q[i])
            E = np.eye(4)
            E[:3, :3] = R
            E[:3, 3] = self.axis_points[i] - R @ self.axis_points[i]
            T = T @ E
        return points, dirs, T @ self.T_flange_zero

    def forward(self, q) -> np.ndarray:
        """(4, 4) flange pose in the base frame at joint readings ``q (n,)``."""
        return self._chain(q)[2]

    def flange_jacobian(self, q) -> np.ndarray:
        """(6, n) geometric Jacobian (linear velocity of the flange origin; angular velocity),
        base-aligned — the convention of ``SimRobot.flange_jacobian``."""
        points, dirs, T = self._chain(q)
        p = T[:3, 3]
        return np.vstack([np.cross(dirs, p - points).T, dirs.T])

    def perturbed(self, rng: np.random.Generator, mm: float = 0.0, deg: float = 0.0) -> MetricKinematics:
        """A miscalibrated copy, as a real arm's nominal (URDF/DH) kinematics differ from it.

        Every joint axis is shifted by ``mm`` millimetres (perpendicular to itself) and tilted by
        ``deg`` degrees in a random direction, every joint zero is off by ±``deg`` degrees, and
        the flange is moved by ``mm`` mm and turned by ``deg`` degrees.
        """
        if not (np.isfinite(mm) and mm >= 0 and np.isfinite(deg) and deg >= 0):
            raise ValueError(f"kinematic error must be non-negative: got {mm} mm, {deg} deg")
        d, a = 1e-3 * mm, np.deg2rad(deg)
        points, dirs = self.axis_points.copy(), self.axis_dirs.copy()
        for i in range(self.n_joints):
            points[i] += d * random_unit(rng, dirs[i])
            dirs[i] = rotation_about(random_unit(rng, dirs[i]), a) @ dirs[i]
        offsets = self.joint_offsets + a * rng.choice([-1.0, 1.0], self.n_joints)
        T = self.T_flange_zero.copy()
        T[:3, :3] = rotation_about(random_unit(rng), a) @ T[:3, :3]
        T[:3, 3] += d * random_unit(rng)
        return MetricKinematics(points, dirs, T, offsets)
