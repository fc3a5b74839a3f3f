"""Metric self-calibration: the Euclidean robot and both cameras from a projective model (§6).

All operators of a `ProjectiveModel` share one unknown upgrade ``H`` (4×4) from the model's
projective frame to a Euclidean one (``X_E ≃ H X``, cameras ``P_E = P H⁻¹``), and in that frame every
operator is a unit twist ``H Ĥ H⁻¹ = [[ [w]×, -[w]× c ], [0, 0]]``. Recovering ``H`` (up to a
similarity) goes in three linear steps and one refinement:

1. **Plane at infinity** ``π∞`` (4,): a twist has a zero last row, so ``π∞ᵀ Ĥ = 0`` for every
   operator, i.e. the ``±i`` eigenvectors (the circular points of the planes perpendicular to
   the axis; they span the column space of Ĥ) lie on ``π∞``. The points at infinity of the axes
   (in the kernels) then lie on it too. Least squares over the operators at zero and at the
   reference configuration (eq 16), ≥ 2 non-parallel axes.
2. **Absolute conic.** In an affine frame (``π∞ → (0, 0, 0, 1)``) each operator's 3×3 block ``A``
   must be a rotation generator of the metric: ``A C + C Aᵀ = 0`` for the dual absolute conic ``C``
   (3×3, 5 dof). These equations contain the circular-point conditions (2 per axis direction)
   and also the fact that the operators have unit rate (eigenvalues exactly ±i), which ties the
   axis direction to its perpendicular plane; two non-parallel axes already fix ``C``, more
   directions add redundancy. ``C = L Lᵀ`` (Cholesky) gives the metric 3×3 block ``S = L⁻¹``.
3. **Euclidean frame.** ``H = [[S, 0], [0, 1]] H_affine``; cameras ``P H⁻¹ = K [R | t]`` by RQ with
   positive focal lengths and ``det R = +1``; a mirrored frame (markers behind the cameras) is
   flipped. Twists give unit axis directions (oriented: positive joint angles turn right-handed
   about them) and axis lines.
4. **Metric bundle adjustment**: intrinsics ``K`` (5 each), the right camera's pose relative to
   the left (5: scale is the gauge), every axis line (4) and the markers (3) are fitted to image
   points — the trial observations when given, else the projective model's own predictions over
   trial-like motions about its reference configuration: the metric model nearest to the data
   in pixels. Starts: the linear upgrade, its algebraic refinement (8 dof: π∞ and the conic, so
   that every H Ĥ H⁻¹ is as near a twist as possible), the upgrades from subsets of the
   operators (each joint left out), each with the axes of its twists or with axes fitted to the
   markers' rigid motions (predicted, or triangulated from the trials); the best start of each
   kind (initial RMS) is refined and the lowest final RMS kept. So one operator far from any
   metric rotation (a projective fit stuck in a poor minimum at high noise) does not spoil the
   result when the trials are given; without them it is detected and reported.

From the axis lines: angles between consecutive axes (in [0°, 90°], as lines), common-normal
distances (scaled so that the largest is 1; axes within ``PARALLEL_TOL_DEG`` = 2° are parallel
and use the distance between the lines), DH parameters of consecutive axes, and the camera
poses in a robot-base frame. Degenerate configurations (fewer than three distinct axis
directions, parallel or nearly parallel consecutive axes, a non-definite or poorly determined
conic, a poor fit) are reported in ``MetricResult.warnings``.

Pure numpy/scipy; shapes are in the docstrings. Bad input raises ``ValueError``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.linalg import rq
from scipy.optimize import least_squares

from .joints import KINDS, PRISMATIC, infer_joint_types
from .kinematics import forward, operators_at
from .model import ProjectiveModel
from .threads import single_threaded
from .trials import TrialData

__all__ = [
    "ChainGeometry",
    "MetricResult",
    "absolute_conic",
    "align_similarity",
    "base_frame",
    "chain_geometry",
    "count_directions",
    "decompose_camera",
    "format_table",
    "place_slides",
    "plane_at_infinity",
    "report_markdown",
    "self_calibrate",
    "truth_summary",
    "twist_axes",
    "upgrade_from",
]

PARALLEL_TOL_DEG = 2.0  # consecutive axes closer than this (as lines) are treated as parallel
NEAR_PARALLEL_DEG = 10.0  # below this (and above PARALLEL_TOL_DEG) a common normal is ill-conditioned
DIRECTION_TOL_DEG = 1.0  # axis directions closer than this count as one direction
TRIAL_SPAN = 0.6  # rad, half-range of the synthetic trial motions when no trials are given
TRIAL_POSITIONS = 9
SLIDE_SPAN = 0.15  # m, half-range of a prismatic joint's synthetic trial motion


# --------------------------------------------------------------------------------------------
# Small helpers


def _skew(w: np.ndarray) -> np.ndarray:
    """(..., 3) → (..., 3, 3) cross-product matrices."""
    w = np.asarray(w, dtype=float)
    W = np.zeros(w.shape[:-1] + (3, 3))
    W[..., 0, 1], W[..., 0, 2] = -w[..., 2], w[..., 1]
    W[..., 1, 0], W[..., 1, 2] = w[..., 2], -w[..., 0]
    W[..., 2, 0], W[..., 2, 1] = -w[..., 1], w[..., 0]
    return W


def _unskew(W: np.ndarray) -> np.ndarray:
    """(..., 3, 3) → (..., 3) axial vector of the skew part."""
    return 0.5 * np.stack([W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0],
                           W[..., 1, 0] - W[..., 0, 1]], axis=-1)


def _unit(v: np.ndarray, axis: int = -1) -> np.ndarray:
    return v / np.linalg.norm(v, axis=axis, keepdims=True)


def _perp_basis(w: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane perpendicular to the unit vector w (3,)."""
    u = np.linalg.svd(w.reshape(1, 3))[2][1:].T
    return u


def _rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def _line_angle_deg(u: np.ndarray, v: np.ndarray) -> float:
    """Angle in [0°, 90°] between the lines of directions u, v (3,)."""
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(u, v)), abs(float(u @ v)))))


def _as_array(x: Any, shape: tuple, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or inf")
    return a


# --------------------------------------------------------------------------------------------
# Linear upgrade


def _check_operators(operators: Any) -> np.ndarray:
    ops = np.asarray(operators, dtype=float)
    if ops.ndim != 3 or ops.shape[1:] != (4, 4) or ops.shape[0] < 2:
        raise ValueError(f"operators: expected shape (k >= 2, 4, 4), got {ops.shape}")
    if not np.isfinite(ops).all():
        raise ValueError("operators: contain NaN or inf")
    return ops


def plane_at_infinity(operators: np.ndarray) -> tuple[np.ndarray, float]:
    """Plane at infinity π∞ (4,) as the common left null vector of all operators.

    Every twist has a zero last row, so ``π∞ᵀ Ĥ_i = 0``: the ``±i`` eigenvectors of every operator
    (spanning its column space) lie on π∞. Solved by SVD of ``[Ĥ_1/‖Ĥ_1‖ … Ĥ_k/‖Ĥ_k‖]`` (4, 4k).

    Args:
        operators: (k, 4, 4) projective rotations and translations (slides are recognised as
            nilpotent operators and also contribute their kernel plane, π∞ itself).

    Returns:
        ``(pi (4,) unit, conditioning)`` where conditioning is σ₄/σ₃ of that matrix (near 0: well
        determined; near 1: all axes parallel, π∞ undetermined; 1 when σ₃ vanishes).
    """
    ops = _check_operators(operators)
    blocks = [H / np.linalg.norm(H) for H in ops]
    for H, kind in zip(ops, infer_joint_types(ops)):
        if kind == PRISMATIC:
            # A slide a bᵀ has b ≃ π∞ itself (docs/method.md §9): π∞ᵀ (I - b bᵀ) = 0.
            b = np.linalg.svd(H)[2][0]
            blocks.append(np.eye(4) - np.outer(b, b))
    stack = np.concatenate(blocks, axis=1)  # (4, 4k + 4 slides)
    U, s, _ = np.linalg.svd(stack)
    if s[2] < 1e-9 * s[0]:  # rank 2: every column space is the same plane (parallel axes)
        return U[:, 3], 1.0
    return U[:, 3], float(s[3] / s[2])


def affine_frame(pi: np.ndarray) -> np.ndarray:
    """(4, 4) orthogonal H_a whose last row is π∞ (unit): maps π∞ to (0, 0, 0, 1)."""
    pi = _as_array(pi, (4,), "pi")
    pi = pi / np.linalg.norm(pi)
    Q = np.linalg.svd(pi.reshape(1, 4))[2]  # rows: pi (±), then a basis of its complement
    H_a = np.vstack([Q[1:], pi])
    return H_a


def _sym_basis() -> np.ndarray:
    E = np.zeros((6, 3, 3))
    for k, (i, j) in enumerate([(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]):
        E[k, i, j] = E[k, j, i] = 1.0
    return E


_SYM = _sym_basis()
_IU = np.triu_indices(3)
_SYM_W = np.where(_IU[0] == _IU[1], 1.0, math.sqrt(2.0))  # Frobenius weights of the 6 entries


def absolute_conic(blocks: np.ndarray) -> tuple[np.ndarray, float]:
    """Dual absolute conic C (3, 3) from rotation generators A_i (k, 3, 3) of an affine frame.

    Solves ``A_i C + C A_iᵀ = 0`` for all i (C symmetric, up to scale) by SVD.

    Returns:
        ``(C (3, 3) with trace > 0, conditioning)``: conditioning is σ₆/σ₅ of the stacked system.
    """
    A = np.asarray(blocks, dtype=float)
    if A.ndim != 3 or A.shape[1:] != (3, 3):
        raise ValueError(f"blocks: expected shape (k, 3, 3), got {A.shape}")
    rows = []
    for Ai in A:
        Ai = Ai / np.linalg.norm(Ai)
        out = Ai[None] @ _SYM + _SYM @ Ai.T[None]  # (6 basis, 3, 3)
        rows.append((out[:, _IU[0], _IU[1]] * _SYM_W).T)  # (6 equations, 6 unknowns)
    M = np.vstack(rows)
    _, s, Vt = np.linalg.svd(M)
    c = Vt[-1]
    C = np.tensordot(c, _SYM, axes=1)
    if np.trace(C) < 0:
        C = -C
    return C, float(s[-1] / max(s[-2], 1e-300))


def upgrade_from(pi: np.ndarray, C: np.ndarray) -> np.ndarray:
    """(4, 4) upgrade H = [[S, 0], [0, 1]] H_a with C = S⁻¹ S⁻ᵀ (C made positive definite)."""
    H_a = affine_frame(pi)
    C = _as_array(C, (3, 3), "C")
    C = 0.5 * (C + C.T)
    lam, V = np.linalg.eigh(C)
    if lam[0] <= 0:
        lam = np.maximum(lam, 1e-9 * max(lam[-1], 1e-300))
        C = (V * lam) @ V.T
    L = np.linalg.cholesky(C / np.trace(C))
    H_m = np.eye(4)
    H_m[:3, :3] = np.linalg.inv(L)
    return H_m @ H_a


def twist_axes(operators: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Axis lines of operators (n, 4, 4) in the frame of the upgrade H (4, 4).

    ``T_i = H Ĥ_i H⁻¹`` should be a unit twist; its skew part gives the direction ``w_i`` and
    ``c_i = w_i × v_i / ‖w_i‖²`` the point of the axis nearest the origin. A slide (nilpotent
    operator) should be ``[[0, v], [0, 0]]``: its direction is v, and it has no axis point (the
    frame's origin is returned; see `_velocities` for v itself).

    Returns:
        ``(points (n, 3), unit directions (n, 3), twist_error (n,))`` where twist_error is
        ‖T − twist(w, c)‖ / ‖twist‖ (zero for an exact metric upgrade).
    """
    ops = _check_operators(operators)
    H = _as_array(H, (4, 4), "H")
    T = H[None] @ ops @ np.linalg.inv(H)[None]
    pris = np.array([k == PRISMATIC for k in infer_joint_types(ops)])
    w = _unskew(T[:, :3, :3])
    v = T[:, :3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.cross(w, v) / np.sum(w * w, axis=1, keepdims=True)
    c[pris] = 0.0
    w[pris] = v[pris]
    ideal = _twist_matrices(w, c, pris)
    err = np.linalg.norm(T - ideal, axis=(1, 2)) / np.linalg.norm(ideal, axis=(1, 2))
    return c, _unit(w), err


def _velocities(operators: np.ndarray, H: np.ndarray) -> np.ndarray:
    """(n, 3) translation part v of H Ĥ_i H⁻¹: a slide's velocity per unit reading."""
    return (H[None] @ np.asarray(operators, dtype=float) @ np.linalg.inv(H)[None])[:, :3, 3]


def decompose_camera(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``P ≃ K [R | t]`` (P (3, 4), Euclidean frame) with K[2, 2] = 1, K's diagonal > 0, det R = +1.

    Returns:
        ``(K (3, 3), R (3, 3), t (3,))``; the sign of P is chosen so that det(P[:, :3]) > 0.
    """
    P = _as_array(P, (3, 4), "P")
    if np.linalg.det(P[:, :3]) < 0:
        P = -P
    K, R = rq(P[:, :3])
    D = np.diag(np.sign(np.diag(K)))
    K, R = K @ D, D @ R
    t = np.linalg.solve(K, P[:, 3])
    return K / K[2, 2], R, t


def _camera_depths(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Depths of Euclidean points X (N, 3) in front (> 0) of camera P (3, 4) sign-fixed by det."""
    P = P if np.linalg.det(P[:, :3]) > 0 else -P
    return X @ P[2, :3] + P[2, 3]


# --------------------------------------------------------------------------------------------
# Geometry of a chain of axis lines


def count_directions(dirs: np.ndarray, tol_deg: float = DIRECTION_TOL_DEG) -> int:
    """Number of distinct line directions among unit vectors dirs (n, 3) (greedy, tol in degrees)."""
    reps: list[np.ndarray] = []
    for d in np.asarray(dirs, dtype=float):
        if all(_line_angle_deg(d, r) > tol_deg for r in reps):
            reps.append(d)
    return len(reps)


@dataclass
class ChainGeometry:
    """Geometry of consecutive axis lines (classic distal DH, rows for axis pairs (i, i+1)).

    The common normal x_{i+1} of non-parallel axes is oriented as w_i × w_{i+1} (so alpha_i is
    in (0°, 180°) and a_i is signed: that choice does not flip with noise when axes nearly
    intersect); for parallel axes it points from axis i to axis i+1 (a_i ≥ 0, alpha_i ≈ 0° or
    ±180°).

    Attributes:
        angles_deg: (n-1,) angle between axes i and i+1 as lines, in [0°, 90°].
        distances: (n-1,) common-normal distance |a_i| between axes i and i+1 (input units).
        dh: (n-1, 4) rows ``(d_i, a_i, alpha_i, theta_i)`` in input units and radians: a_i and
            alpha_i (about x_{i+1}, from w_i to w_{i+1}) relate axes i and i+1; d_i and theta_i
            are the offset along and the angle about axis i from the previous common normal to
            this one at q = 0, NaN for i = 0 (the base frame is not observable).
        feet: (n-1, 2, 3) feet of the common normal on axis i and on axis i+1.
        normals: (n-1, 3) unit common-normal directions x_{i+1}.
        parallel: indices i of the pairs (i, i+1) treated as parallel.
    """

    angles_deg: np.ndarray
    distances: np.ndarray
    dh: np.ndarray
    feet: np.ndarray
    normals: np.ndarray
    parallel: list[int] = field(default_factory=list)


def chain_geometry(points: np.ndarray, dirs: np.ndarray,
                   parallel_tol_deg: float = PARALLEL_TOL_DEG) -> ChainGeometry:
    """Angles, common normals and DH parameters of a chain of axis lines.

    Parallel consecutive axes (closer than ``parallel_tol_deg``) have no unique common normal:
    the classic convention is used — the normal through the foot of the previous normal on
    axis i (so d_i = 0), and the distance between the lines measured there. For pair 0 the
    point of axis 0 nearest axis 1's given point is used.

    Args:
        points: (n, 3) a point on each axis.
        dirs: (n, 3) directions (normalised here; their sign orients alpha and theta).
        parallel_tol_deg: threshold in degrees.
    """
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 2:
        raise ValueError(f"points: expected shape (n >= 2, 3), got {p.shape}")
    w = _as_array(dirs, p.shape, "dirs")
    if not np.isfinite(p).all():
        raise ValueError("points: contain NaN or inf")
    if np.any(np.linalg.norm(w, axis=1) < 1e-12):
        raise ValueError("dirs: contain a zero vector")
    w = _unit(w)
    n = p.shape[0]
    angles = np.zeros(n - 1)
    dist = np.zeros(n - 1)
    feet = np.zeros((n - 1, 2, 3))
    normals = np.zeros((n - 1, 3))
    dh = np.full((n - 1, 4), np.nan)
    parallel = []
    prev_foot = None  # foot of the previous common normal on the current axis
    prev_x = None
    for i in range(n - 1):
        wi, wj = w[i], w[i + 1]
        angles[i] = _line_angle_deg(wi, wj)
        cr = np.cross(wi, wj)
        if angles[i] < parallel_tol_deg:
            parallel.append(i)
            ref = prev_foot if prev_foot is not None else p[i] + wi * ((p[i + 1] - p[i]) @ wi)
            fi = ref
            fj = p[i + 1] + wj * ((fi - p[i + 1]) @ wj)
            delta = fj - fi
            delta = delta - wi * (delta @ wi)  # perpendicular to the (nearly common) direction
            dist[i] = float(np.linalg.norm(delta))
            fj = fi + delta
            scale = max(np.ptp(p, axis=0).max(), 1e-12)
            if dist[i] > 1e-9 * scale:
                x = delta / dist[i]
            elif prev_x is not None:
                x = prev_x - wi * (prev_x @ wi)
                x = x / np.linalg.norm(x)
            else:
                x = _perp_basis(wi)[:, 0]
        else:
            r = p[i + 1] - p[i]
            nn = cr @ cr
            ti = np.cross(r, wj) @ cr / nn
            tj = np.cross(r, wi) @ cr / nn
            fi, fj = p[i] + ti * wi, p[i + 1] + tj * wj
            x = cr / math.sqrt(nn)
            dist[i] = float(abs(r @ x))
        feet[i] = fi, fj
        normals[i] = x
        alpha = math.atan2(float(np.cross(wi, wj) @ x), float(wi @ wj))
        dh[i, 1], dh[i, 2] = float((fj - fi) @ x), alpha
        if i > 0 and prev_foot is not None:
            dh[i, 0] = float((fi - prev_foot) @ wi)
            dh[i, 3] = math.atan2(float(np.cross(prev_x, x) @ wi), float(prev_x @ x))
        prev_foot, prev_x = fj, x
    return ChainGeometry(angles, dist, dh, feet, normals, parallel)


def base_frame(points: np.ndarray, dirs: np.ndarray, scale: float,
               parallel_tol_deg: float = PARALLEL_TOL_DEG) -> np.ndarray:
    """(4, 4) similarity taking a metric frame to the robot-base frame of the axes.

    Base frame: origin at the foot on axis 0 of its common normal with axis 1, z along axis 0,
    x along that normal, lengths divided by ``scale`` (the largest common-normal distance).
    """
    g = chain_geometry(points[:2], dirs[:2], parallel_tol_deg)
    z = _unit(np.asarray(dirs[0], dtype=float))
    x = g.normals[0] - z * (g.normals[0] @ z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    G = np.eye(4)
    G[:3, :3] = R / scale
    G[:3, 3] = -R @ g.feet[0, 0] / scale
    return G


def _apply_similarity(G: np.ndarray, X: np.ndarray) -> np.ndarray:
    return X @ G[:3, :3].T + G[:3, 3]


def _pose_in(G: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """Camera-to-world pose re-expressed in the frame X' = G X (G a similarity)."""
    s = np.cbrt(np.linalg.det(G[:3, :3]))
    R = G[:3, :3] / s
    T = np.eye(4)
    T[:3, :3] = R @ T_world_cam[:3, :3]
    T[:3, 3] = _apply_similarity(G, T_world_cam[:3, 3])
    return T


def align_similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity (Umeyama) with dst ≈ s R src + t, for points (N, 3), N ≥ 3.

    Useful to draw a recovered robot (e.g. ``MetricResult.markers`` and camera centres) over a
    known one. Returns ``(s, R (3, 3), t (3,))``.
    """
    a = np.asarray(src, dtype=float)
    b = np.asarray(dst, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape != b.shape or a.shape[0] < 3:
        raise ValueError(f"src, dst: expected equal shapes (N >= 3, 3), got {a.shape}, {b.shape}")
    ma, mb = a.mean(0), b.mean(0)
    A, B = a - ma, b - mb
    U, S, Vt = np.linalg.svd(B.T @ A / len(a))
    D = np.eye(3)
    if np.linalg.det(U @ Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (np.sum(A * A) / len(a)))
    return s, R, mb - s * R @ ma


# --------------------------------------------------------------------------------------------
# Result


@dataclass
class MetricResult:
    """The metric robot and cameras recovered from a projective model.

    Lengths are in units of the largest common-normal distance (``link_lengths.max() == 1``) in
    the robot-base frame (origin on axis 0 at its common normal with axis 1, z along axis 0, x
    along that normal); angles in degrees unless named otherwise.

    Attributes:
        axis_angles_deg: (n-1,) angle between axes i and i+1, in [0°, 90°].
        link_lengths: (n-1,) common-normal distance between axes i and i+1, largest = 1.
        K_left, K_right: (3, 3) intrinsics (K[2, 2] = 1, positive focal lengths).
        T_world_left, T_world_right: (4, 4) camera-to-base poses (OpenCV camera frames).
        axis_points, axis_dirs: (n, 3) a point on each axis and its unit direction, at q = 0
            (a positive joint angle turns right-handed about the direction). The point is the
            foot of the common normal with the next axis (the last axis: with the previous one).
            A slide has a direction only: its line is drawn through the next revolute axis.
        dh: (n-1, 4) DH rows ``(d, a, alpha, theta)`` of consecutive axes (lengths scaled,
            radians, a signed); NaN where undefined (row 0's d and theta need a base frame).
            Conventions: `ChainGeometry`.
        markers: (M, 3) markers at q = 0 in the base frame.
        H_upgrade: (4, 4) the model's projective frame → base frame (X_base ≃ H X).
        warnings: degeneracies and fit problems, human readable.
        parallel_pairs: pairs (i, i+1) treated as parallel.
        n_directions: distinct axis directions among the operators at zero.
        twist_error: (n,) relative deviation of H Ĥ_i H⁻¹ from a unit twist (linear upgrade).
        refined: whether the metric bundle adjustment ran and was kept.
        rms_px: RMS pixel distance of the metric model to the image points it was fitted to.
        n_points: number of image points of that fit.
        linear: the same summary (angles, lengths, K) from the linear upgrade alone.
        joint_types: "revolute" / "prismatic" per joint.
        slide_speeds: (n,) base-frame length per metre of each slide's reading (NaN: revolute).
        metres_per_unit: metres per unit of the base frame's lengths, known from the slides'
            readings in metres (NaN without a slide: a revolute arm's scale is unobservable).
    """

    axis_angles_deg: np.ndarray
    link_lengths: np.ndarray
    K_left: np.ndarray
    K_right: np.ndarray
    T_world_left: np.ndarray
    T_world_right: np.ndarray
    axis_points: np.ndarray
    axis_dirs: np.ndarray
    dh: np.ndarray
    markers: np.ndarray
    H_upgrade: np.ndarray
    warnings: list[str] = field(default_factory=list)
    parallel_pairs: list[list[int]] = field(default_factory=list)
    n_directions: int = 0
    twist_error: np.ndarray = field(default_factory=lambda: np.zeros(0))
    refined: bool = False
    rms_px: float = float("nan")
    n_points: int = 0
    data: str = ""
    linear: dict = field(default_factory=dict)
    joint_types: list[str] | None = None
    slide_speeds: np.ndarray | None = None
    metres_per_unit: float = float("nan")

    @property
    def prismatic(self) -> np.ndarray:
        """(n,) bool: which joints slide."""
        types = self.joint_types or ["revolute"] * self.n_joints
        return np.array([t == PRISMATIC for t in types])

    @property
    def n_joints(self) -> int:
        return int(self.axis_dirs.shape[0])

    @property
    def axes(self) -> dict:
        """``{"points": (n, 3), "directions": (n, 3)}`` axis lines at q = 0 in the base frame."""
        return {"points": self.axis_points, "directions": self.axis_dirs}

    def _chain(self, q: Any) -> np.ndarray:
        n = self.n_joints
        q = np.asarray(q, dtype=float)
        if q.shape[-1:] != (n,) or not np.isfinite(q).all():
            raise ValueError(f"q: expected finite (..., {n}) joint angles, got shape {q.shape}")
        pris = self.prismatic
        w = self.axis_dirs
        if pris.any():
            w = np.where(pris[:, None], self.axis_dirs * np.nan_to_num(self.slide_speeds)[:, None], w)
        T = _twist_matrices(w, self.axis_points, pris)  # (n, 4, 4)
        f, g = _exp_coefficients(q, pris)
        return np.eye(4) + f[..., None, None] * T + g[..., None, None] * (T @ T)  # (..., n, 4, 4)

    def axes_at(self, q: Any) -> tuple[np.ndarray, np.ndarray]:
        """Axis lines at configuration q (n,) in the base frame: ``(points (n, 3), dirs (n, 3))``.

        Axis i moves with the joints before it: ``exp(q₀T₀)…exp(q_{i-1}T_{i-1})`` (metric twists).
        """
        E = self._chain(np.asarray(q, dtype=float).reshape(-1))
        L = np.eye(4)
        pts, dirs = np.empty((self.n_joints, 3)), np.empty((self.n_joints, 3))
        for i in range(self.n_joints):
            pts[i] = L[:3, :3] @ self.axis_points[i] + L[:3, 3]
            dirs[i] = L[:3, :3] @ self.axis_dirs[i]
            L = L @ E[i]
        return pts, dirs

    def markers_at(self, q: Any) -> np.ndarray:
        """(..., M, 3) markers at configurations q (..., n) in the base frame."""
        E = self._chain(q)
        H = E[..., 0, :, :]
        for i in range(1, self.n_joints):
            H = H @ E[..., i, :, :]
        return np.einsum("...ij,mj->...mi", H[..., :3, :3], self.markers) + H[..., None, :3, 3]

    def intrinsics(self) -> dict:
        """``{"left"|"right": {"fx", "fy", "cx", "cy", "skew"}}``."""
        return {cam: _k_dict(K) for cam, K in (("left", self.K_left), ("right", self.K_right))}

    def to_json(self) -> dict:
        """docs/interface.md's ``projkin metric`` output (``axis_angles_deg``, ``link_lengths``,
        ``K_left``, ``K_right``) plus extra fields; plain Python types, NaN as None."""
        def plain(a):
            a = np.asarray(a, dtype=float)
            return _nan_to_none(a.tolist())

        return {
            "axis_angles_deg": plain(self.axis_angles_deg),
            "link_lengths": plain(self.link_lengths),
            "K_left": plain(self.K_left),
            "K_right": plain(self.K_right),
            "T_world_left": plain(self.T_world_left),
            "T_world_right": plain(self.T_world_right),
            "axes": {"points": plain(self.axis_points), "directions": plain(self.axis_dirs)},
            "dh": {"columns": ["d", "a", "alpha_deg", "theta_deg"],
                   "rows": plain(np.c_[self.dh[:, :2], np.degrees(self.dh[:, 2:])]),
                   # Joint i's variable: theta_i (revolute) or d_i (prismatic, a length).
                   "variables": ["d" if p else "theta" for p in self.prismatic[:-1]]},
            "joint_types": [str(t) for t in (self.joint_types or ["revolute"] * self.n_joints)],
            "slides": [{"joint": int(i), "direction": plain(self.axis_dirs[i]),
                        "angle_to_previous_deg": plain(self.axis_angles_deg[i - 1]) if i > 0 else None,
                        "angle_to_next_deg": plain(self.axis_angles_deg[i]) if i < self.n_joints - 1 else None}
                       for i in np.flatnonzero(self.prismatic)],
            "metres_per_unit": _nan_to_none(float(self.metres_per_unit)),
            "markers": plain(self.markers),
            "H_upgrade": plain(self.H_upgrade),
            "parallel_pairs": [list(map(int, p)) for p in self.parallel_pairs],
            "n_directions": int(self.n_directions),
            "refined": bool(self.refined),
            "rms_px": _nan_to_none(float(self.rms_px)),
            "n_points": int(self.n_points),
            "data": self.data,
            "warnings": [str(w) for w in self.warnings],
        }


def _k_dict(K: np.ndarray) -> dict:
    return {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]),
            "cy": float(K[1, 2]), "skew": float(K[0, 1])}


def _nan_to_none(x):
    if isinstance(x, list):
        return [_nan_to_none(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def truth_summary(axis_points: np.ndarray, axis_dirs: np.ndarray, K_left: np.ndarray,
                  K_right: np.ndarray, T_world_left: np.ndarray | None = None,
                  T_world_right: np.ndarray | None = None,
                  parallel_tol_deg: float = PARALLEL_TOL_DEG) -> dict:
    """Known (e.g. simulated) robot and cameras in the conventions of `MetricResult.to_json`.

    Args:
        axis_points, axis_dirs: (n, 3) world axis lines at q = 0 (e.g. ``robot.joint_axes(0)``).
        K_left, K_right: (3, 3) intrinsics.
        T_world_left, T_world_right: (4, 4) camera-to-world poses (optional).

    Returns:
        ``{"axis_angles_deg", "link_lengths" (largest 1), "dh" (rows d, a, alpha_deg,
        theta_deg, lengths scaled), "K_left", "K_right"[, "T_world_left", "T_world_right"
        in the base frame]}`` as plain lists (NaN as None).
    """
    p = np.asarray(axis_points, dtype=float)
    w = _unit(np.asarray(axis_dirs, dtype=float))
    g = chain_geometry(p, w, parallel_tol_deg)
    scale = float(g.distances.max()) if g.distances.max() > 0 else 1.0
    dh = np.c_[g.dh[:, :2] / scale, np.degrees(g.dh[:, 2:])]
    out = {"axis_angles_deg": g.angles_deg.tolist(), "link_lengths": (g.distances / scale).tolist(),
           "dh": _nan_to_none(dh.tolist()),
           "K_left": np.asarray(K_left, dtype=float).tolist(),
           "K_right": np.asarray(K_right, dtype=float).tolist()}
    if T_world_left is not None and T_world_right is not None:
        G = base_frame(p, w, scale, parallel_tol_deg)
        out["T_world_left"] = _pose_in(G, np.asarray(T_world_left, dtype=float)).tolist()
        out["T_world_right"] = _pose_in(G, np.asarray(T_world_right, dtype=float)).tolist()
    return out


# --------------------------------------------------------------------------------------------
# Metric bundle adjustment


@dataclass
class _Metric:
    """A metric model in the left camera's frame (lengths in any unit)."""

    K: np.ndarray  # (2, 3, 3)
    R_right: np.ndarray  # (3, 3) right camera rotation (world = left camera frame)
    t_right: np.ndarray  # (3,)
    c: np.ndarray  # (n, 3) axis points
    w: np.ndarray  # (n, 3) unit axis directions
    X: np.ndarray  # (M, 3) markers at q = 0
    pris: np.ndarray | None = None  # (n,) bool: slides (w their velocity, c unused)


def _twist_matrices(w: np.ndarray, c: np.ndarray, pris: np.ndarray | None = None) -> np.ndarray:
    """(..., n, 4, 4) metric generators: rotations about axes (w (..., n, 3) unit, c points),
    and, where ``pris (n,)`` is True, slides [[0, w], [0, 0]] (w the velocity per unit reading:
    direction times the frame's length per metre; docs/method.md §9)."""
    W = _skew(w)
    T = np.zeros(w.shape[:-1] + (4, 4))
    T[..., :3, :3] = W
    T[..., :3, 3] = -np.einsum("...ij,...j->...i", W, c)
    if pris is not None and np.any(pris):
        S = np.zeros_like(T)
        S[..., :3, 3] = w
        T = np.where(np.asarray(pris)[:, None, None], S, T)
    return T


def _exp_coefficients(q: np.ndarray, pris: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """exp(q T) = I + f T + g T² per joint (q (..., n)): rotations (sin, 1 - cos), slides (q, 0)."""
    if pris is None or not np.any(pris):
        return np.sin(q), 1 - np.cos(q)
    return np.where(pris, q, np.sin(q)), np.where(pris, 0.0, 1 - np.cos(q))


def _rotvec_batch(r: np.ndarray) -> np.ndarray:
    """(B, 3) rotation vectors → (B, 3, 3) rotations (Rodrigues)."""
    th = np.linalg.norm(r, axis=-1)[:, None, None]
    K = _skew(r) / np.where(th > 1e-12, th, 1.0)
    small = th < 1e-12
    sin = np.where(small, 0.0, np.sin(th))
    cos = np.where(small, 0.0, 1 - np.cos(th))
    R = np.eye(3) + sin * K + cos * (K @ K)
    return np.where(small, np.eye(3) + _skew(r), R)


def _project_batch(K, R, t, c, w, X, q, pris=None) -> np.ndarray:
    """(B, 2, S, M, 2) pixels of B metric models at configurations q (S, n).

    K (B, 2, 3, 3), R (B, 3, 3), t (B, 3): intrinsics and the right camera's pose (the left
    camera is [I | 0]); c, w (B, n, 3) axis lines at q = 0 (slides, ``pris (n,)``: w their
    velocity, c unused); X (B, M, 3) markers at q = 0.
    """
    T = _twist_matrices(w, c, pris)  # (B, n, 4, 4)
    f, g = _exp_coefficients(q, pris)
    sq = f[None, :, :, None, None]
    kq = g[None, :, :, None, None]
    E = np.eye(4) + sq * T[:, None] + kq * (T @ T)[:, None]  # (B, S, n, 4, 4)
    H = E[:, :, 0]
    for i in range(1, E.shape[2]):
        H = H @ E[:, :, i]
    Y = H[:, :, :3, :3] @ np.swapaxes(X, 1, 2)[:, None] + H[:, :, :3, 3:]  # (B, S, 3, M)
    out = []
    for cam in range(2):
        Yc = Y if cam == 0 else R[:, None] @ Y + t[:, None, :, None]
        uvw = K[:, cam][:, None] @ Yc  # (B, S, 3, M)
        with np.errstate(divide="ignore", invalid="ignore"):
            out.append(np.swapaxes(uvw[:, :, :2] / uvw[:, :, 2:], 2, 3))
    return np.stack(out, axis=1)


def _project_metric(m: _Metric, q: np.ndarray) -> np.ndarray:
    """(2, S, M, 2) pixels of the metric model at configurations q (S, n)."""
    return _project_batch(m.K[None], m.R_right[None], m.t_right[None], m.c[None], m.w[None],
                          m.X[None], q, m.pris)[0]


class _Chart:
    """Minimal parametrisation of a `_Metric` about a start (51 dof for 6 joints, 4 markers):
    intrinsics 2 × 5, right camera rotation 3 and translation 2 (scale is the gauge), 4 per
    axis (direction 2, position 2 across it), 3 per slide (its velocity), 3 per marker."""

    def __init__(self, m0: _Metric) -> None:
        self.m0 = m0
        n, M = m0.w.shape[0], m0.X.shape[0]
        self.pris = np.zeros(n, dtype=bool) if m0.pris is None else np.asarray(m0.pris, dtype=bool)
        self.Uw = np.stack([_perp_basis(_unit(w)) for w in m0.w])  # (n, 3, 2)
        self.Bt = _perp_basis(m0.t_right / np.linalg.norm(m0.t_right))
        self.n, self.M = n, M
        # Axis parameters: the columns of a (B, n, 4) that exist (a slide has no position: 3).
        self.axis_mask = np.ones((n, 4), dtype=bool)
        self.axis_mask[self.pris, 3] = False
        self.n_axis = int(self.axis_mask.sum())
        self.size = 10 + 3 + 2 + self.n_axis + 3 * M

    def x0(self) -> np.ndarray:
        x = np.zeros(self.size)
        for cam in range(2):
            K = self.m0.K[cam]
            x[5 * cam:5 * cam + 5] = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]]
        return x

    def batch(self, xs: np.ndarray):
        """Model arrays (see `_project_batch`) of parameter vectors xs (B, size)."""
        B = xs.shape[0]
        K = np.zeros((B, 2, 3, 3))
        for cam in range(2):
            fx, fy, cx, cy, sk = (xs[:, 5 * cam + k] for k in range(5))
            K[:, cam, 0, 0], K[:, cam, 0, 1], K[:, cam, 0, 2] = fx, sk, cx
            K[:, cam, 1, 1], K[:, cam, 1, 2], K[:, cam, 2, 2] = fy, cy, 1.0
        R = _rotvec_batch(xs[:, 10:13]) @ self.m0.R_right
        t = self.m0.t_right + xs[:, 13:15] @ self.Bt.T
        a = np.zeros((B, self.n, 4))
        a[:, self.axis_mask] = xs[:, 15:15 + self.n_axis]
        w = _unit(self.m0.w + np.einsum("nij,bnj->bni", self.Uw, a[..., :2]))
        c = self.m0.c + np.einsum("nij,bnj->bni", self.Uw, a[..., 2:])
        if self.pris.any():
            v = self.m0.w + a[..., :3]  # a slide's velocity, free in 3-D
            w = np.where(self.pris[:, None], v, w)
            c = np.where(self.pris[:, None], self.m0.c, c)
        X = self.m0.X + xs[:, 15 + self.n_axis:].reshape(B, self.M, 3)
        return K, R, t, c, w, X

    def model(self, x: np.ndarray) -> _Metric:
        K, R, t, c, w, X = (v[0] for v in self.batch(x[None]))
        return _Metric(K, R, t, c, w, X, self.pris)


def _bundle(m0: _Metric, q: np.ndarray, obs: np.ndarray, max_iter: int = 50):
    """Fit the metric model to image points obs (2, S, M, 2) (NaN = unused) at q (S, n).

    Levenberg–Marquardt with a forward-difference Jacobian computed for all parameters in one
    batched evaluation. Returns ``(model, rms, rms_start, n_points, scipy result)``.
    """
    chart = _Chart(m0)
    used = np.isfinite(obs).all(-1)
    target = obs[used]

    def batch_residuals(xs):
        pred = _project_batch(*chart.batch(xs), q, chart.pris)[:, used]  # (B, N, 2)
        r = (pred - target).reshape(len(xs), -1)
        return np.where(np.isfinite(r), r, 1e3)

    def fun(x):
        return batch_residuals(x[None])[0]

    def jac(x):
        h = 1e-6 * np.maximum(1.0, np.abs(x))
        xs = np.vstack([x, x + np.diag(h)])
        F = batch_residuals(xs)
        return ((F[1:] - F[0]) / h[:, None]).T

    x0 = chart.x0()
    r0 = fun(x0)
    sol = least_squares(fun, x0, jac=jac, method="lm", x_scale="jac", max_nfev=max_iter)
    rms0 = float(np.sqrt(np.mean(np.sum(r0.reshape(-1, 2) ** 2, 1))))
    rms = float(np.sqrt(np.mean(np.sum(sol.fun.reshape(-1, 2) ** 2, axis=1))))
    return chart.model(sol.x), rms, rms0, int(used.sum()), sol


def _camera_upgrade(P_proj: np.ndarray, P_metric: np.ndarray) -> np.ndarray:
    """(4, 4) H with P_proj[c] ≃ P_metric[c] H for both cameras (linear least squares, (2, 3, 4))."""
    rows = []
    for c in range(2):
        Pm = P_metric[c] / np.linalg.norm(P_metric[c])
        Pp = P_proj[c] / np.linalg.norm(P_proj[c])
        A = np.zeros((12, 18))
        A[:, :16] = np.kron(Pm, np.eye(4))
        A[:, 16 + c] = -Pp.ravel()
        rows.append(A)
    h = np.linalg.svd(np.vstack(rows))[2][-1]
    H = h[:16].reshape(4, 4)
    return H / np.linalg.norm(H)


# --------------------------------------------------------------------------------------------
# Starts of the bundle adjustment


def _linear_upgrade(ops: np.ndarray, X_seen: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, dict]:
    """Linear upgrade H (4, 4) from operators (k, 4, 4); X_seen (M, 4) projective points the
    cameras P (2, 3, 4) saw (they fix the mirror ambiguity: points in front of the cameras)."""
    pi, pi_cond = plane_at_infinity(ops)
    H_a = affine_frame(pi)
    rot = np.array([k != PRISMATIC for k in infer_joint_types(ops)])
    # A slide's 3×3 block is zero: only rotations constrain the conic.
    A = (H_a[None] @ ops[rot] @ H_a.T[None])[:, :3, :3]
    if len(A) == 0:
        raise ValueError("no metric upgrade: no revolute joint to fix the absolute conic")
    C, conic_cond = absolute_conic(A)
    lam = np.linalg.eigvalsh(C)
    H = upgrade_from(pi, C)
    Y = X_seen @ H.T
    P_E = P @ np.linalg.inv(H)[None]
    depth = np.stack([_camera_depths(Pc, Y[:, :3] / Y[:, 3:]) for Pc in P_E])
    front = np.sign(np.median(depth, axis=1))
    if front.sum() < 0:
        H = np.diag([1.0, 1.0, -1.0, 1.0]) @ H
    return H, {"pi_cond": pi_cond, "conic_cond": conic_cond, "conic_ratio": float(lam[0] / lam[-1]),
               "mirror_disagree": bool(front[0] != front[1])}


def _kabsch(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R (3, 3) and translation t (3,) with B ≈ R A + t for points A, B (N, 3)."""
    ma, mb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((B - mb).T @ (A - ma))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    return R, mb - R @ ma


def _axes_from_tracks(tracks: list, ref: np.ndarray, pris: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Axis lines at q = 0 (points (n, 3), unit dirs (n, 3)) from the rigid motions of markers.

    Args:
        tracks: per joint j, ``(Y (K, M, 3), theta (K,))``: metric marker positions (NaN =
            unknown) while joint j alone turns to ``theta`` (others at ``ref``).
        ref: (n,) the configuration of the trial motions.

    Only what the markers' motions constrain enters, not the parts of an operator that no marker
    pins down: a start for the bundle adjustment when an operator is far from a metric twist.
    Joint j's axis at ref is brought back to q = 0 through the twists of the joints before it.
    A slide (``pris[j]``) gets its velocity (translation per unit reading) in place of a direction.
    """
    n = len(tracks)
    pris = np.zeros(n, dtype=bool) if pris is None else np.asarray(pris, dtype=bool)
    L = np.eye(4)
    c0, w0 = np.zeros((n, 3)), np.zeros((n, 3))
    for j, (Y, theta) in enumerate(tracks):
        ok = np.isfinite(Y).all(-1)
        mid = int(np.argmax(ok.sum(1) - 1e-3 * np.abs(theta - ref[j])))
        w_sum, rows, rhs = np.zeros(3), [], []
        for k in range(len(theta)):
            both = ok[mid] & ok[k]
            if k == mid or both.sum() < 3 or abs(theta[k] - theta[mid]) < 1e-6:
                continue
            R, t = _kabsch(Y[mid, both], Y[k, both])
            if pris[j]:  # a slide: t = Δ v
                w_sum += t * (theta[k] - theta[mid])
                rows.append(np.full(3, (theta[k] - theta[mid]) ** 2))
                continue
            w_sum += _unskew(R) * np.sign(theta[k] - theta[mid])
            rows.append(np.eye(3) - R)
            rhs.append(t)
        if not rows or not np.linalg.norm(w_sum) > 0:
            raise ValueError(f"joint {j}: no rigid motion of the markers to fit an axis to")
        L_inv = np.linalg.inv(L)
        if pris[j]:
            c0[j] = 0.0
            w0[j] = L_inv[:3, :3] @ (w_sum / np.sum(rows, axis=0))
            T = _twist_matrices(w0[j][None], c0[j][None], np.array([True]))[0]
            L = L @ (np.eye(4) + ref[j] * T)
            continue
        w = w_sum / np.linalg.norm(w_sum)
        c = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
        c0[j] = L_inv[:3, :3] @ c + L_inv[:3, 3]
        w0[j] = _unit(L_inv[:3, :3] @ w)
        T = _twist_matrices(w0[j], c0[j])
        L = L @ (np.eye(4) + math.sin(ref[j]) * T + (1 - math.cos(ref[j])) * T @ T)
    return c0, w0


def _model_tracks(H: np.ndarray, ops: np.ndarray, markers: np.ndarray, ref: np.ndarray,
                  span, k: int = 5) -> list:
    """Per joint, the metric marker positions (frame of H) the model predicts over ref ± span
    (a number or (n,) per joint)."""
    out = []
    spans = np.broadcast_to(np.asarray(span, dtype=float), (ops.shape[0],))
    for j in range(ops.shape[0]):
        q = np.tile(ref, (k, 1))
        q[:, j] += np.linspace(-spans[j], spans[j], k)
        Y = np.einsum("ij,sjk,mk->smi", H, forward(ops, q), markers)
        out.append((Y[..., :3] / Y[..., 3:], q[:, j]))
    return out


def _trial_tracks(H: np.ndarray, P: np.ndarray, trials: TrialData, obs: np.ndarray) -> list | None:
    """Per joint, metric marker positions (frame of H) triangulated from its trial samples."""
    from .stereo import triangulate

    out = []
    joint = np.asarray(trials.joint)
    for j in range(trials.n_joints):
        rows = np.flatnonzero(joint == j)
        if len(rows) < 3:
            return None
        xl, xr = obs[0, rows].reshape(-1, 2), obs[1, rows].reshape(-1, 2)
        ok = np.isfinite(xl).all(1) & np.isfinite(xr).all(1)
        Y = np.full((len(rows) * trials.n_markers, 3), np.nan)
        if ok.sum() >= 3:
            X = triangulate(P[0], P[1], xl[ok], xr[ok]) @ H.T
            Y[ok] = X[:, :3] / X[:, 3:]
        out.append((Y.reshape(len(rows), trials.n_markers, 3), np.asarray(trials.q, dtype=float)[rows, j]))
    return out


def _metric_start(H: np.ndarray, ops: np.ndarray, markers: np.ndarray, P: np.ndarray,
                  axes: tuple[np.ndarray, np.ndarray] | None = None):
    """The metric model of the upgrade H in the left camera's frame (unit baseline), and the
    (4, 4) map from the projective frame to that frame. ``axes`` (points, dirs) in H's frame
    replace the axes of the twists H Ĥ H⁻¹ (for a slide: its velocity in place of a direction)."""
    pris = np.array([k == PRISMATIC for k in infer_joint_types(ops)])
    if axes is None:
        c, w = twist_axes(ops, H)[:2]
        w = np.where(pris[:, None], _velocities(ops, H), w)
    else:
        c, w = axes
    Xe = markers @ H.T
    Xe = Xe[:, :3] / Xe[:, 3:]
    (K0, R0, t0), (K1, R1, t1) = (decompose_camera(Pc) for Pc in P @ np.linalg.inv(H)[None])
    G = np.eye(4)
    G[:3, :3], G[:3, 3] = R0, t0  # metric → left camera frame
    R_r = R1 @ R0.T
    t_r = t1 - R_r @ t0
    baseline = float(np.linalg.norm(t_r))
    if not baseline > 0:
        raise ValueError("no metric upgrade: the two camera centres coincide")
    G = np.diag([1 / baseline] * 3 + [1.0]) @ G
    w = w @ R0.T
    w[pris] /= baseline  # a slide's velocity is a length per unit reading
    m = _Metric(np.stack([K0, K1]), R_r, t_r / baseline, _apply_similarity(G, c), w,
                _apply_similarity(G, Xe), pris)
    return m, G @ H


def _upgrade_basis() -> np.ndarray:
    """(8, 4, 4) directions of H that change π∞ (3) and the conic (5), not the similarity."""
    E = []
    for j in range(3):
        B = np.zeros((4, 4))
        B[3, j] = 1.0
        E.append(B)
    for k in range(6):
        B = np.zeros((4, 4))
        B[:3, :3] = _SYM[k]
        E.append(B)
    E = np.array(E)
    # The symmetric block minus its trace part (a scale is a similarity): 5 directions.
    sym = E[3:].reshape(6, 16)
    trace = np.zeros(16)
    trace[[0, 5, 10]] = 1.0 / math.sqrt(3.0)
    sym = sym - np.outer(sym @ trace, trace)
    U, s, Vt = np.linalg.svd(sym)
    return np.concatenate([E[:3], Vt[:5].reshape(5, 4, 4)])


_UPGRADE_BASIS = _upgrade_basis()


def _refine_upgrade(ops: np.ndarray, H0: np.ndarray) -> np.ndarray | None:
    """H0 refined over its 8 dof (π∞, conic) so that every H Ĥ H⁻¹ is as near a twist as possible.

    Residuals per operator: the symmetric part of the 3×3 block and the last row of H Ĥ H⁻¹, in
    a frame normalised by the upgrade itself. Returns None when it does not improve.
    """
    def residuals(d):
        H = (np.eye(4) + np.tensordot(d, _UPGRADE_BASIS, axes=1)) @ H0
        T = H[None] @ ops @ np.linalg.inv(H)[None]
        W = T[:, :3, :3]
        sym = 0.5 * (W + np.swapaxes(W, 1, 2))
        return np.concatenate([sym[:, _IU[0], _IU[1]] * _SYM_W, T[:, 3, :]], axis=1).ravel()

    try:
        r0 = residuals(np.zeros(8))
        sol = least_squares(residuals, np.zeros(8), method="lm", max_nfev=400)
    except (np.linalg.LinAlgError, ValueError):
        return None
    if not np.isfinite(sol.fun).all() or sol.fun @ sol.fun >= r0 @ r0:
        return None
    return (np.eye(4) + np.tensordot(sol.x, _UPGRADE_BASIS, axes=1)) @ H0


def _per_joint_rms(m: _Metric, q: np.ndarray, obs: np.ndarray, n: int, k: int) -> np.ndarray:
    """(n,) RMS pixel distance over each joint's block of k synthetic trial configurations."""
    d = np.sum((_project_metric(m, q) - obs) ** 2, axis=-1)  # (2, S, M)
    return np.array([np.sqrt(np.nanmean(d[:, j * k:(j + 1) * k])) for j in range(n)])


def _rms_of(m: _Metric, q: np.ndarray, obs: np.ndarray) -> float:
    used = np.isfinite(obs).all(-1)
    with np.errstate(all="ignore"):
        d = _project_metric(m, q)[used] - obs[used]
    e = np.sum(d * d, axis=-1)
    return float(np.sqrt(np.mean(e))) if np.isfinite(e).all() else float("inf")


# --------------------------------------------------------------------------------------------
# Main entry


def _check_model(model: ProjectiveModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if not isinstance(model, ProjectiveModel):
        raise ValueError(f"model: expected a ProjectiveModel, got {type(model).__name__}")
    ops = np.asarray(model.operators, dtype=float)
    if ops.ndim != 3 or ops.shape[1:] != (4, 4):
        raise ValueError(f"model.operators: expected shape (n_joints, 4, 4), got {ops.shape}")
    if ops.shape[0] < 2:
        raise ValueError(f"model: {ops.shape[0]} joint(s); self-calibration needs at least 2 "
                         "joints with non-parallel axes")
    if not np.isfinite(ops).all():
        raise ValueError("model.operators: contain NaN or inf")
    markers = np.asarray(model.markers, dtype=float)
    if markers.ndim != 2 or markers.shape[1] != 4 or markers.shape[0] < 1:
        raise ValueError(f"model.markers: expected shape (M, 4), got {markers.shape}")
    if not np.isfinite(markers).all():
        raise ValueError("model.markers: contain NaN or inf")
    P = np.stack([_as_array(model.P_left, (3, 4), "model.P_left"),
                  _as_array(model.P_right, (3, 4), "model.P_right")])
    for i, H in enumerate(ops):
        if not np.linalg.norm(H) > 0:
            raise ValueError(f"model.operators[{i}]: zero matrix, not a projective rotation")
    return ops, markers, P


def _synthetic_observations(model: ProjectiveModel, ops: np.ndarray, P: np.ndarray,
                            markers: np.ndarray, span, n_positions: int):
    """Trial-like motions about the model's reference (or zero) and the model's own images
    (span: half-range, a number or (n,) per joint)."""
    n = ops.shape[0]
    spans = np.broadcast_to(np.asarray(span, dtype=float), (n,))
    ref = np.zeros(n) if model.reference_q is None else np.asarray(model.reference_q, dtype=float)
    if ref.shape != (n,) or not np.isfinite(ref).all():
        ref = np.zeros(n)
    qs = []
    for i in range(n):
        q = np.tile(ref, (n_positions, 1))
        q[:, i] += np.linspace(-spans[i], spans[i], n_positions)
        qs.append(q)
    q = np.concatenate(qs)
    X = np.einsum("sij,mj->smi", forward(ops, q), markers)  # (S, M, 4)
    X_ref = markers @ forward(ops, ref).T  # oriented: in front of the cameras
    obs = np.empty((2,) + X.shape[:2] + (2,))
    w, h = model.image_size if model.image_size else (np.inf, np.inf)
    for c in range(2):
        m = X @ P[c].T
        sign = np.sign(X_ref @ P[c][2])[None]
        uv = m[..., :2] / m[..., 2:]
        bad = (m[..., 2] * sign <= 0) | (uv[..., 0] < -0.5) | (uv[..., 1] < -0.5) \
            | (uv[..., 0] > w - 0.5) | (uv[..., 1] > h - 0.5)
        uv[bad] = np.nan
        obs[c] = uv
    return q, obs


def _trial_observations(model: ProjectiveModel, trials: TrialData):
    if not isinstance(trials, TrialData):
        raise ValueError(f"trials: expected a TrialData, got {type(trials).__name__}")
    if trials.n_joints != model.n_joints or trials.n_markers != model.n_markers:
        raise ValueError(f"trials: {trials.n_joints} joints and {trials.n_markers} markers, the model "
                         f"has {model.n_joints} and {model.n_markers}")
    obs = np.stack([np.asarray(trials.left, dtype=float), np.asarray(trials.right, dtype=float)]).copy()
    for o in model.outliers or []:
        try:
            s, mk, cam = (int(v) for v in o)
        except (TypeError, ValueError):
            continue
        if 0 <= s < obs.shape[1] and 0 <= mk < obs.shape[2] and cam in (0, 1):
            obs[cam, s, mk] = np.nan
    return np.asarray(trials.q, dtype=float), obs


def _nearest_on(p_a: np.ndarray, w_a: np.ndarray, p_b: np.ndarray, w_b: np.ndarray) -> np.ndarray:
    """(3,) the point of line a nearest line b (for parallel lines: nearest b's point)."""
    w_a, w_b = _unit(w_a), _unit(w_b)
    cr = np.cross(w_a, w_b)
    if cr @ cr < 1e-12:
        return p_a + w_a * ((p_b - p_a) @ w_a)
    r = p_b - p_a
    return p_a + (np.cross(r, w_b) @ cr / (cr @ cr)) * w_a


def place_slides(points: np.ndarray, dirs: np.ndarray, prismatic: np.ndarray,
                 markers: np.ndarray | None = None) -> np.ndarray:
    """(n, 3) axis points with a line for every slide: a prismatic joint has a direction but no
    axis of its own, so (DH convention) its line is drawn through the next revolute axis (the
    previous one for a last slide), at that axis' point nearest the revolute axis on the slide's
    other side (or the next one after; the markers' centroid when there is none). Frame-free.

    Args:
        points, dirs: (n, 3) axis points and directions (slides: any point, their direction).
        prismatic: (n,) bool.
        markers: (M, 3) fallback anchor.
    """
    c = np.array(points, dtype=float)
    pris = np.asarray(prismatic, dtype=bool)
    rev = np.flatnonzero(~pris)
    for i in np.flatnonzero(pris):
        after, before = rev[rev > i], rev[rev < i]
        if after.size:
            a, others = after[0], np.r_[before[::-1], after[1:]]
        elif before.size:
            a, others = before[-1], before[-2::-1]
        else:
            c[i] = markers.mean(0) if markers is not None else 0.0
            continue
        if others.size:
            c[i] = _nearest_on(points[a], dirs[a], points[others[0]], dirs[others[0]])
        else:
            anchor = markers.mean(0) if markers is not None else points[a]
            c[i] = points[a] + _unit(dirs[a]) * ((anchor - points[a]) @ _unit(dirs[a]))
    return c


def _placed(m: _Metric) -> np.ndarray:
    """`place_slides` of a metric model's axes."""
    pris = np.zeros(len(m.c), dtype=bool) if m.pris is None else m.pris
    return place_slides(m.c, m.w, pris, m.X)


def _summary(c: np.ndarray, w: np.ndarray, K: np.ndarray, tol: float) -> dict:
    g = chain_geometry(c, w, tol)
    scale = float(g.distances.max()) if g.distances.max() > 0 else 1.0
    return {"axis_angles_deg": g.angles_deg, "link_lengths": g.distances / scale,
            "K_left": K[0], "K_right": K[1]}


@single_threaded  # BLAS threads limited at run time, whatever the import order
def self_calibrate(model: ProjectiveModel, trials: TrialData | None = None, *,
                   refine: bool = True, parallel_tol_deg: float = PARALLEL_TOL_DEG,
                   span: float = TRIAL_SPAN, n_positions: int = TRIAL_POSITIONS) -> MetricResult:
    """Recover the metric robot and both cameras from a projective model (docs/method.md §6).

    Args:
        model: a fitted `ProjectiveModel` (operators at zero, markers, cameras in one frame).
        trials: the trial data the model was fitted to; when given, the metric bundle adjustment
            fits the observed image points (outliers of the model excluded). Otherwise it fits
            the model's own predictions over trial-like motions (each joint over
            reference ± ``span`` rad in ``n_positions`` steps).
        refine: run the metric bundle adjustment (else the linear upgrade only).
        parallel_tol_deg: consecutive axes closer than this (degrees) are treated as parallel.

    Returns:
        `MetricResult`.

    Raises:
        ValueError: bad input, or a model from which no metric upgrade exists (all axes
            parallel, conic not recoverable).
    """
    ops, markers, P = _check_model(model)
    if not (isinstance(span, (int, float)) and span > 0):
        raise ValueError(f"span: expected a positive number of radians, got {span!r}")
    if int(n_positions) != n_positions or n_positions < 3:
        raise ValueError(f"n_positions: expected an integer >= 3, got {n_positions!r}")
    warn: list[str] = []
    n = ops.shape[0]
    types = list(model.joint_types)
    pris = np.array([t == PRISMATIC for t in types])
    if infer_joint_types(ops) != types:
        raise ValueError(f"model: joint_types {types} do not match its operators (a prismatic joint's "
                         "operator is nilpotent, a revolute joint's is not)")
    bad = [i for i, H in enumerate(ops) if not KINDS[types[i]].is_operator(H, 1e-6)]
    if bad:
        warn.append(f"operators of joints {bad} are not exact projective rotations / translations "
                    f"(Ĥ³ ≠ -Ĥ or Ĥ² ≠ 0); the upgrade uses them as they are")
    spans = np.where(pris, SLIDE_SPAN, float(span)) if isinstance(span, (int, float)) else span

    # 1.-3. Linear upgrades: π∞ and the conic from the operators at zero and at the reference
    # configuration (the main one), and from each set alone (alternative starts).
    sets = [ops]
    ref = model.reference_q
    if ref is not None and np.shape(ref) == (n,) and np.isfinite(ref).all() and np.abs(ref).max() > 0:
        sets.append(operators_at(ops, np.asarray(ref, dtype=float)))
    all_ops = np.concatenate(sets)
    ref_q = np.asarray(ref, dtype=float) if len(sets) > 1 else np.zeros(n)
    X_ref = markers @ forward(ops, ref_q).T  # seen by the cameras: in front of them
    H, info = _linear_upgrade(all_ops, X_ref, P)
    if info["pi_cond"] > 0.3 and n >= 3:
        # One operator far from the others' plane at infinity: leave each joint out in turn.
        alt = []
        for j in range(n):
            try:
                alt.append((*_linear_upgrade(np.concatenate([S[np.arange(n) != j] for S in sets]), X_ref, P), j))
            except (ValueError, np.linalg.LinAlgError):
                continue
        if alt:
            H_j, info_j, j = min(alt, key=lambda a: a[1]["pi_cond"])
            if info_j["pi_cond"] <= 0.3:
                warn.append(f"joint {j}'s operator does not share the other joints' plane at infinity "
                            f"(singular-value ratio {info['pi_cond']:.2f} with it, {info_j['pi_cond']:.2f} "
                            "without): left out of the linear upgrade")
                H, info = H_j, info_j
    if info["pi_cond"] > 0.3:
        raise ValueError("no metric upgrade: the plane at infinity is undetermined (all joint axes "
                         "parallel, or operators far from metric rotations; singular-value ratio "
                         f"{info['pi_cond']:.2f})")
    if info["conic_ratio"] <= 1e-9:
        warn.append(f"the absolute conic from the operators is not positive definite (eigenvalue "
                    f"ratio {info['conic_ratio']:.2g}): noise too large; clipped to definite")
    if info["conic_cond"] > 0.3:
        warn.append(f"the absolute conic is poorly determined (singular-value ratio {info['conic_cond']:.2f})")
    if info["mirror_disagree"]:
        warn.append("the cameras disagree on which side of them the markers are: the frame's "
                    "orientation (mirror) is uncertain")

    c_lin, w_lin, twist_err = twist_axes(ops, H)
    # Only the rotations' directions fix the absolute conic.
    n_dir = count_directions(w_lin[~pris])
    n_all = count_directions(twist_axes(all_ops, H)[1][~np.tile(pris, len(sets))])
    if n_all < 2:
        raise ValueError("no metric upgrade: all joint axes are parallel (one axis direction)")
    if n_dir < 3:
        ref_note = (f"the operators at the reference configuration ({count_directions(twist_axes(sets[1], H)[1][~pris])} "
                    "distinct directions) and " if len(sets) > 1 else "")
        warn.append(f"only {n_dir} distinct axis directions at q = 0 (circular points alone need 3 "
                    f"to fix the absolute conic); the upgrade also uses {ref_note}the operators' unit "
                    f"rotation rate, with which 2 non-parallel axes suffice")
    if twist_err.max() > 1e-2:
        warn.append(f"the linear upgrade leaves operators up to {twist_err.max():.2g} (relative) away "
                    f"from metric twists (joint {int(np.argmax(twist_err))})")
    m_lin, H_left = _metric_start(H, ops, markers, P)
    linear = _summary(_placed(m_lin), m_lin.w, m_lin.K, parallel_tol_deg)

    m, refined, rms, n_pts, data = m_lin, False, float("nan"), 0, "none"
    if refine:
        if trials is not None:
            q, obs = _trial_observations(model, trials)
            data = "trials"
        else:
            q, obs = _synthetic_observations(model, ops, P, markers, spans, int(n_positions))
            data = "model predictions"
        n_params = 15 + 4 * n - int(pris.sum()) + 3 * markers.shape[0]
        if 2 * np.isfinite(obs).all(-1).sum() < 1.5 * n_params:
            warn.append(f"too few image points ({int(np.isfinite(obs).all(-1).sum())}) for the metric bundle "
                        f"adjustment ({n_params} parameters): linear upgrade only")
        else:
            # Starts, in three families: the linear upgrades (from all operators, their
            # algebraic refinement to exact twists, each operator set alone, each joint left
            # out) with the axes of their twists; the same upgrades with the axes fitted to the
            # markers' motions the model predicts; and (with trials) to the observed ones. The
            # bundle adjustment runs from the best start of each family (initial pixel RMS) and
            # keeps the lowest final RMS: one operator far from a metric rotation (a projective
            # fit in a poor minimum) or a noisy conic must not leave it in a wrong minimum.
            uppers = [H]
            H_alg = _refine_upgrade(all_ops, H)
            if H_alg is not None:
                uppers.append(H_alg)
            subsets = sets if len(sets) > 1 else []
            if n >= 3:
                subsets = subsets + [np.concatenate([S[np.arange(n) != j] for S in sets]) for j in range(n)]
            for S in subsets:
                try:
                    H_s, info_s = _linear_upgrade(S, X_ref, P)
                except (ValueError, np.linalg.LinAlgError):
                    continue
                if info_s["pi_cond"] < 0.3:
                    uppers.append(H_s)
            t_ref = trials.infer_reference_q() if trials is not None else None
            families: dict[str, list] = {"twists": [], "model motions": [], "observed motions": []}
            for H_s in uppers:
                try:
                    families["twists"].append(_metric_start(H_s, ops, markers, P))
                    tracks = _model_tracks(H_s, ops, markers, ref_q, spans)
                    families["model motions"].append(
                        _metric_start(H_s, ops, markers, P, _axes_from_tracks(tracks, ref_q, pris)))
                    tracks = _trial_tracks(H_s, P, trials, obs) if trials is not None else None
                    if tracks is not None:
                        families["observed motions"].append(
                            _metric_start(H_s, ops, markers, P, _axes_from_tracks(tracks, t_ref, pris)))
                except (ValueError, np.linalg.LinAlgError):
                    continue
            fits, best = [], float("inf")
            for name, starts in families.items():
                if not starts:
                    continue
                rms0 = np.array([_rms_of(st[0], q, obs) for st in starts])
                if not np.isfinite(rms0).any():
                    continue
                k = int(np.nanargmin(rms0))
                best = min(best, float(rms0[k]))
                m_ba, rms_k, _, n_pts, _ = _bundle(starts[k][0], q, obs)
                if np.isfinite(rms_k) and np.all(m_ba.K[:, [0, 1], [0, 1]] > 0):
                    fits.append((rms_k, name, m_ba))
            if fits and min(f[0] for f in fits) <= best + 1e-12:
                rms, _, m = min(fits, key=lambda f: f[0])
                refined = True
                P_m = np.stack([m.K[0] @ np.eye(3, 4), m.K[1] @ np.c_[m.R_right, m.t_right]])
                H_left = _camera_upgrade(P, P_m)
                worst = max(f[0] for f in fits)
                if worst - rms > 0.05 + 0.5 * rms:
                    warn.append("the metric bundle adjustment has several minima (" + ", ".join(
                        f"{f[1]}: {f[0]:.3g} px" for f in fits) + "); kept the best")
            else:
                warn.append(f"the metric bundle adjustment did not improve the fit (start {best:.3g} px): "
                            "linear upgrade kept")
                rms = best
            floor = model.residual_rms_px if np.isfinite(model.residual_rms_px) else 0.0
            if data == "trials" and rms > 1.1 * floor + 0.02:
                warn.append(f"the metric model fits the trials at {rms:.3g} px RMS, the projective "
                            f"model at {floor:.3g} px: a wrong minimum, or the data do not come from a "
                            "rigid arm with these joint types")
            if data != "trials" and rms > max(0.4 * floor, 0.05):
                per = _per_joint_rms(m, q, obs, n, int(n_positions))
                j = int(np.nanargmax(per))
                warn.append(f"the metric model is {rms:.3g} px RMS from the projective model's predictions "
                            f"(the projective model fits its data at {floor:.3g} px; worst joint {j}: "
                            f"{per[j]:.3g} px): the projective model is far from any metric arm, so the "
                            "result is unreliable; refine on the trial data (--trials) or recalibrate")

    # 4. Geometry, base frame, outputs. A slide has a direction but no line of its own: it is
    # drawn through a point of the next axis (the DH convention for a prismatic joint).
    c_geo = _placed(m)
    g = chain_geometry(c_geo, m.w, parallel_tol_deg)
    scale = float(g.distances.max())
    if not scale > 1e-9 * max(np.ptp(m.c, axis=0).max(), 1e-12):
        warn.append("all consecutive axes intersect: link lengths cannot be normalised (baseline = 1)")
        scale = 1.0
    # A slide's velocity is the frame's length per metre of its reading: metric scale.
    speeds = np.linalg.norm(m.w, axis=1)
    metres_per_unit = float(np.median(scale / speeds[pris])) if pris.any() else float("nan")
    for i in g.parallel:
        warn.append(f"axes {i} and {i + 1} are parallel (angle {g.angles_deg[i]:.3g}°): their common "
                    f"normal is not unique; the link length is the distance between the lines and "
                    f"d_{i} is set to 0 by convention")
    near = [i for i in range(n - 1) if i not in g.parallel and g.angles_deg[i] < NEAR_PARALLEL_DEG]
    if near:
        g_par = chain_geometry(m.c, m.w, NEAR_PARALLEL_DEG)
        for i in near:
            warn.append(f"axes {i} and {i + 1} are nearly parallel (angle {g.angles_deg[i]:.3g}°): their "
                        f"common normal is ill-conditioned (link length {g.distances[i] / scale:.3g}); if "
                        f"they are parallel, their distance is {g_par.distances[i] / scale:.3g}")
    B = base_frame(c_geo, m.w, scale, parallel_tol_deg)
    R_b = B[:3, :3] * scale
    T_left = np.eye(4)
    T_right = np.eye(4)
    T_right[:3, :3] = m.R_right.T
    T_right[:3, 3] = -m.R_right.T @ m.t_right
    dh = g.dh.copy()
    dh[:, [0, 1]] /= scale
    # Canonical points of the axes: the foot of the common normal with the next axis (the
    # last axis: with the previous one), independent of any frame's origin.
    feet = np.r_[g.feet[:, 0], g.feet[-1:, 1]]
    return MetricResult(
        axis_angles_deg=g.angles_deg, link_lengths=g.distances / scale,
        K_left=m.K[0] / m.K[0][2, 2], K_right=m.K[1] / m.K[1][2, 2],
        T_world_left=_pose_in(B, T_left), T_world_right=_pose_in(B, T_right),
        axis_points=_apply_similarity(B, feet), axis_dirs=_unit(m.w) @ R_b.T,
        dh=dh, markers=_apply_similarity(B, m.X), H_upgrade=B @ H_left,
        warnings=warn, parallel_pairs=[[i, i + 1] for i in g.parallel], n_directions=n_dir,
        twist_error=twist_err, refined=refined, rms_px=rms, n_points=n_pts, data=data,
        linear=linear, joint_types=types, slide_speeds=np.where(pris, speeds / scale, np.nan),
        metres_per_unit=metres_per_unit)


# --------------------------------------------------------------------------------------------
# Human-readable output: `projkin metric --table` and `projkin report`


def _truth_arrays(truth: Any) -> dict:
    """The usable parts of a ground-truth block (`truth_summary` layout), as arrays; {} if none."""
    if not isinstance(truth, dict):
        return {}
    out = {}
    for key, shape in (("axis_angles_deg", None), ("link_lengths", None), ("K_left", (3, 3)),
                       ("K_right", (3, 3)), ("T_world_left", (4, 4)), ("T_world_right", (4, 4))):
        try:
            a = np.asarray(truth[key], dtype=float)
        except (KeyError, TypeError, ValueError):
            continue
        if (shape is None and a.ndim == 1) or a.shape == shape:
            out[key] = a
    return out


def _fmt(v: float, digits: int = 3) -> str:
    return f"{v:.{digits}f}" if v is not None and math.isfinite(v) else "-"


def _axis_rows(result: MetricResult, truth: dict) -> list[list[str]]:
    n = len(result.axis_angles_deg)
    ta, tl = truth.get("axis_angles_deg"), truth.get("link_lengths")
    ta = ta if ta is not None and ta.shape == (n,) else None
    tl = tl if tl is not None and tl.shape == (n,) else None
    rows = []
    for i in range(n):
        a, ll = float(result.axis_angles_deg[i]), float(result.link_lengths[i])
        d, al, th = result.dh[i, 0], np.degrees(result.dh[i, 2]), np.degrees(result.dh[i, 3])
        row = [f"{i}-{i + 1}", _fmt(a, 3)]
        if ta is not None:
            row += [_fmt(float(ta[i]), 3), _fmt(a - float(ta[i]), 3)]
        row.append(_fmt(ll, 4))
        if tl is not None:
            row += [_fmt(float(tl[i]), 4), _fmt(ll - float(tl[i]), 4)]
        row += [_fmt(float(d), 4), _fmt(float(al), 2), _fmt(float(th), 2)]
        rows.append(row)
    return rows


def _axis_header(truth: dict, n: int) -> list[str]:
    head = ["axes", "angle [deg]"]
    if "axis_angles_deg" in truth and truth["axis_angles_deg"].shape == (n,):
        head += ["true [deg]", "error [deg]"]
    head.append("link length")
    if "link_lengths" in truth and truth["link_lengths"].shape == (n,):
        head += ["true", "error"]
    head += ["DH d", "DH alpha [deg]", "DH theta [deg]"]
    return head


def _k_rows(result: MetricResult, truth: dict) -> list[list[str]]:
    rows = []
    for cam, K in (("left", result.K_left), ("right", result.K_right)):
        vals = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]]
        rows.append([cam] + [_fmt(float(v), 2) for v in vals])
        Kt = truth.get(f"K_{cam}")
        if Kt is not None:
            tv = [Kt[0, 0], Kt[1, 1], Kt[0, 2], Kt[1, 2], Kt[0, 1]]
            rows.append([f"{cam} (true)"] + [_fmt(float(v), 2) for v in tv])
            rows.append([f"{cam} (error)", f"{100 * (vals[0] / tv[0] - 1):+.2f} %",
                         f"{100 * (vals[1] / tv[1] - 1):+.2f} %"]
                        + [_fmt(float(a - b), 2) for a, b in zip(vals[2:], tv[2:])])
    return rows


def _text_table(head: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(h), *(len(r[k]) for r in rows)) for k, h in enumerate(head)]
    out = ["  ".join(h.rjust(wd) for h, wd in zip(head, widths))]
    out += ["  ".join(c.rjust(wd) for c, wd in zip(r, widths)) for r in rows]
    return out


def _md_table(head: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(head) + " |", "|" + "|".join("---:" for _ in head) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def format_table(result: MetricResult, truth: dict | None = None) -> str:
    """Human-readable tables of a `MetricResult` (axes, DH, intrinsics, cameras, warnings).

    Args:
        truth: optional ground truth in the `truth_summary` layout, shown beside.
    """
    t = _truth_arrays(truth)
    n = len(result.axis_angles_deg)
    lines = [f"metric self-calibration: {result.n_joints} joints"
             + (f", bundle adjustment on {result.n_points} image points ({result.data}), "
                f"RMS {result.rms_px:.3f} px" if result.refined else ", linear upgrade only")]
    lines += _text_table(_axis_header(t, n), _axis_rows(result, t))
    lines.append("lengths in units of the largest common-normal distance")
    lines.append("")
    lines += _text_table(["camera", "fx", "fy", "cx", "cy", "skew"], _k_rows(result, t))
    lines.append("")
    for cam, T in (("left", result.T_world_left), ("right", result.T_world_right)):
        lines.append(f"{cam} camera centre in the base frame: "
                     + ", ".join(f"{v:.4f}" for v in T[:3, 3]))
    lines.append(f"baseline: {np.linalg.norm(result.T_world_left[:3, 3] - result.T_world_right[:3, 3]):.4f}")
    if result.warnings:
        lines.append(f"warnings ({len(result.warnings)}):")
        lines += [f"  - {' '.join(str(w).split())}" for w in result.warnings]
    else:
        lines.append("warnings: none")
    return "\n".join(lines)


def report_markdown(model: ProjectiveModel, result: MetricResult | None, *,
                    trials: TrialData | None = None, truth: dict | None = None,
                    source: str = "", metric_error: str | None = None,
                    std: tuple[dict | None, str | None] | None = None) -> str:
    """Markdown report like the paper's Table 1, with the metric self-calibration.

    Per-joint residuals with fixed and with free markers (from ``model.joints``), axis angles,
    link lengths and DH parameters of consecutive axes, the intrinsics — and the true values
    beside them when ``truth`` (the `truth_summary` layout, e.g. ``trials.meta["truth"]`` of
    simulated data) is given.

    Args:
        model: the fitted projective model.
        result: its `MetricResult`, or None when self-calibration failed (``metric_error`` says why).
        trials: the trial data (for the data summary).
        source: the trial file's name, for the title.
        std: (standard deviations, why not) of `projkin.uncertainty.safe_metric_std`, shown
            after the intrinsics; None: not shown.
    """
    t = _truth_arrays(truth)
    lines = [f"# projkin calibration report{': ' + source if source else ''}", ""]
    if trials is not None:
        lines.append(f"Data: {trials.n_samples} samples, {trials.n_joints} joints, {trials.n_markers} "
                     f"markers, images {trials.image_size[0]}×{trials.image_size[1]} px.")
        meta = trials.meta or {}
        if meta.get("source") == "projkin.sim":
            lines.append(f"Simulated: robot `{meta.get('robot', '?')}`, image noise σ = "
                         f"{meta.get('sigma', '?')} px per coordinate"
                         + (" — true values from the simulator beside the recovered ones." if t else "."))
    obs = f" over {model.n_observations} observations" if model.n_observations else ""
    lines += [f"Projective model: overall RMS {_fmt(model.residual_rms_px)} px{obs}, "
              f"{model.n_outliers} outliers.", ""]

    lines += ["## Residuals per joint (Table 1)", ""]
    reports = {r.joint: r for r in model.joints}
    rows = []
    for j in range(model.n_joints):
        r = reports.get(j)
        free = r.rms_free_px if r is not None else (
            model.per_joint_rms_px[j] if j < len(model.per_joint_rms_px) else float("nan"))
        rows.append([str(j), str(r.n_positions) if r is not None else "-",
                     _fmt(r.rms_fixed_px if r is not None else float("nan")), _fmt(free),
                     "yes" if r is not None and r.rank_deficient else ""])
    lines += _md_table(["joint", "positions", "RMS fixed markers [px]", "RMS free markers [px]",
                        "rank deficient"], rows)
    lines.append("")
    lines.append("Fixed: each joint alone with its markers fixed where its triangulations put them at the reference "
                 "(eq 26); free: the final model with the markers free too (eq 28).")
    lines.append("")

    lines += ["## Metric self-calibration", ""]
    if result is None:
        lines += [f"Failed: {metric_error or 'unknown error'}", ""]
    else:
        how = (f"bundle adjustment on {result.n_points} image points ({result.data}), RMS "
               f"{result.rms_px:.3f} px" if result.refined else "linear upgrade only")
        lines += [f"Upgrade: plane at infinity and absolute conic from the operators, then {how}.",
                  "Angles between consecutive axes (as lines, 0–90°); link lengths are common-normal "
                  "distances in units of the largest; DH rows per pair of axes (d in the same unit).",
                  ""]
        n = len(result.axis_angles_deg)
        lines += _md_table(_axis_header(t, n), _axis_rows(result, t))
        lines += ["", "### Intrinsics", ""]
        lines += _md_table(["camera", "fx", "fy", "cx", "cy", "skew"], _k_rows(result, t))
        lines.append("")
        if std is not None:
            from .uncertainty import metric_std_markdown

            lines += metric_std_markdown(std[0], [r[0] for r in _axis_rows(result, t)], std[1])
        if "T_world_left" in t and "T_world_right" in t:
            lines += ["### Camera poses (base frame, unit = largest link length)", ""]
            rows = []
            for cam in ("left", "right"):
                T = getattr(result, f"T_world_{cam}")
                Tt = t[f"T_world_{cam}"]
                rows.append([cam, ", ".join(f"{v:.4f}" for v in T[:3, 3]),
                             ", ".join(f"{v:.4f}" for v in Tt[:3, 3]),
                             _fmt(float(np.linalg.norm(T[:3, 3] - Tt[:3, 3])), 4),
                             _fmt(_rotation_angle_deg(T[:3, :3].T @ Tt[:3, :3]), 3)])
            lines += _md_table(["camera", "centre", "true centre", "error", "rotation error [deg]"], rows)
            lines.append("")
    warn = list(model.warnings) + (list(result.warnings) if result is not None else [])
    lines += ["## Warnings", ""]
    lines += [f"- {' '.join(str(w).split())}" for w in warn] if warn else ["none"]
    return "\n".join(lines) + "\n"
