"""Arms with revolute and prismatic joints made independently of the fitted model.

A product-of-exponentials arm in metres: each joint is a metric twist ξ_i (a unit rotation axis
through a point, or a unit slide direction), the flange pose is
T(q) = exp(q₁ ξ̂₁) … exp(qₙ ξ̂ₙ) T₀ with the matrix exponential of scipy (not the model's closed
forms), and the markers are seen by two pinhole cameras K [R | t] of the simulator's rig.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from projkin.sim.rig import StereoRig, default_rig, random_rig
from projkin.trials import TrialData


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def twist(kind: str, direction, point=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(4, 4) metric twist: a rotation about the unit axis through point, or a slide along it."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    X = np.zeros((4, 4))
    if kind == "revolute":
        X[:3, :3] = _hat(d)
        X[:3, 3] = -_hat(d) @ np.asarray(point, dtype=float)
    else:
        X[:3, 3] = d
    return X


@dataclass
class PoeArm:
    """A product-of-exponentials arm, its marker plate (flange frame, metres) and a stereo rig."""

    types: list[str]
    twists: np.ndarray  # (n, 4, 4) at q = 0, in the base frame
    flange0: np.ndarray  # (4, 4) flange pose at q = 0
    plate: np.ndarray  # (M, 3) marker points in the flange frame
    rig: StereoRig
    reference_q: np.ndarray
    directions: np.ndarray  # (n, 3) axis / slide directions at q = 0

    @property
    def n_joints(self) -> int:
        return len(self.types)

    def flange(self, q: np.ndarray) -> np.ndarray:
        T = np.eye(4)
        for X, qi in zip(self.twists, q):
            T = T @ expm(qi * X)
        return T @ self.flange0

    def markers_world(self, q: np.ndarray) -> np.ndarray:
        T = self.flange(q)
        return self.plate @ T[:3, :3].T + T[:3, 3]

    def observe(self, q: np.ndarray, sigma: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(left (M, 2), right (M, 2)) pixels with Gaussian noise, NaN outside the images."""
        uv = self.rig.project(self.markers_world(np.asarray(q, dtype=float)))  # (2, M, 2)
        uv = uv + sigma * rng.standard_normal(uv.shape)
        return uv[0], uv[1]

    def directions_at(self, q: np.ndarray) -> np.ndarray:
        """(n, 3) axis / slide directions of every joint at configuration q."""
        out = []
        T = np.eye(4)
        for X, qi, t in zip(self.twists, q, self.types):
            d = _unhat(X[:3, :3]) if t == "revolute" else X[:3, 3]
            out.append(T[:3, :3] @ d)
            T = T @ expm(qi * X)
        return np.array(out)


def _unhat(W: np.ndarray) -> np.ndarray:
    return np.array([W[2, 1], W[0, 2], W[1, 0]])


def make_arm(types: list[str], rng: np.random.Generator, random_cameras: bool = False) -> PoeArm:
    """A tabletop arm of the given joint types: revolute joints alternate between vertical and
    horizontal axes along a zig-zag chain; slides point along varied, non-parallel directions."""
    n = len(types)
    twists, dirs = [], []
    p = np.array([0.0, 0.0, 0.3])
    for i, t in enumerate(types):
        if t == "revolute":
            d = np.array([0.0, 0.0, 1.0]) if i % 2 == 0 else np.array([0.0, 1.0, 0.0])
            d = d + 0.15 * rng.normal(size=3)
        else:
            d = np.array([[1.0, 0.2, 0.1], [0.1, 0.3, 1.0], [0.2, 1.0, 0.3]])[i % 3] + 0.2 * rng.normal(size=3)
        d = d / np.linalg.norm(d)
        twists.append(twist(t, d, p))
        dirs.append(d)
        p = p + np.array([0.12, 0.02, 0.08]) + 0.03 * rng.normal(size=3)
    flange0 = np.eye(4)
    flange0[:3, 3] = p
    # A tilted, non-coplanar plate (a flat one centred on the last axis leaves it unobservable).
    plate = np.array([[0.06, 0.0, 0.0], [0.0, 0.06, 0.01], [-0.05, -0.02, 0.03], [0.01, -0.06, -0.02],
                      [0.03, 0.04, 0.05]])
    rig = random_rig(rng, p, distance=1.6, baseline=0.4) if random_cameras else default_rig(p, distance=1.6)
    ref = np.zeros(n)
    return PoeArm(types=list(types), twists=np.array(twists), flange0=flange0, plate=plate, rig=rig,
                  reference_q=ref, directions=np.array(dirs))


def trial_data(arm: PoeArm, sigma: float, rng: np.random.Generator, n_positions: int = 9,
               span_rad: float = 0.6, stroke_m: float = 0.15) -> TrialData:
    """Trial motions (each joint alone about the reference: ±span_rad or ±stroke_m)."""
    qs, joint = [], []
    for i, t in enumerate(arm.types):
        half = span_rad if t == "revolute" else stroke_m
        for v in np.linspace(-half, half, n_positions):
            q = arm.reference_q.copy()
            q[i] += v
            qs.append(q)
            joint.append(i)
    q = np.array(qs)
    obs = [arm.observe(qk, sigma, rng) for qk in q]
    return TrialData(image_size=tuple(arm.rig.image_size), q=q, joint=np.array(joint),
                     left=np.stack([o[0] for o in obs]), right=np.stack([o[1] for o in obs]),
                     reference_q=arm.reference_q.copy(), joint_types=list(arm.types))


def held_out(arm: PoeArm, n: int, rng: np.random.Generator, span_rad: float = 0.5,
             stroke_m: float = 0.15) -> np.ndarray:
    """(n, n_joints) random configurations about the reference, every joint moved."""
    half = np.array([span_rad if t == "revolute" else stroke_m for t in arm.types])
    return arm.reference_q + rng.uniform(-1.0, 1.0, size=(n, arm.n_joints)) * half
