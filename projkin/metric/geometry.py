"""Geometry of a chain of axis lines (docs/method.md §6): angles, common normals, DH rows, the
robot-base frame, slides placed on their neighbours, similarity alignment, and the
`MetricResult` of `projkin.metric.self_calibrate` with the ground-truth summary in its layout.

Part of `projkin.metric` (which re-exports the public names). Pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from projkin.geometry.checks import as_array
from projkin.geometry.joints import PRISMATIC
from projkin.metric.linalg import exp_coefficients, line_angle_deg, perp_basis, twist_matrices, unit

PARALLEL_TOL_DEG = 2.0  # consecutive axes closer than this (as lines) are treated as parallel
NEAR_PARALLEL_DEG = 10.0  # below this (and above PARALLEL_TOL_DEG) a common normal is ill-conditioned
DIRECTION_TOL_DEG = 1.0  # axis directions closer than this count as one direction


def count_directions(dirs: np.ndarray, tol_deg: float = DIRECTION_TOL_DEG) -> int:
    """Number of distinct line directions among unit vectors dirs (n, 3) (greedy, tol in degrees)."""
    reps: list[np.ndarray] = []
    for d in np.asarray(dirs, dtype=float):
        if all(line_angle_deg(d, r) > tol_deg for r in reps):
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


def chain_geometry(points: np.ndarray, dirs: np.ndarray, parallel_tol_deg: float = PARALLEL_TOL_DEG) -> ChainGeometry:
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
    w = as_array(dirs, p.shape, "dirs")
    if not np.isfinite(p).all():
        raise ValueError("points: contain NaN or inf")
    if np.any(np.linalg.norm(w, axis=1) < 1e-12):
        raise ValueError("dirs: contain a zero vector")
    w = unit(w)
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
        angles[i] = line_angle_deg(wi, wj)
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
                x = perp_basis(wi)[:, 0]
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
        if i > 0 and prev_foot is not None and prev_x is not None:  # both set together
            dh[i, 0] = float((fi - prev_foot) @ wi)
            dh[i, 3] = math.atan2(float(np.cross(prev_x, x) @ wi), float(prev_x @ x))
        prev_foot, prev_x = fj, x
    return ChainGeometry(angles, dist, dh, feet, normals, parallel)


def base_frame(
    points: np.ndarray, dirs: np.ndarray, scale: float, parallel_tol_deg: float = PARALLEL_TOL_DEG
) -> np.ndarray:
    """(4, 4) similarity taking a metric frame to the robot-base frame of the axes.

    Base frame: origin at the foot on axis 0 of its common normal with axis 1, z along axis 0,
    x along that normal, lengths divided by ``scale`` (the largest common-normal distance).
    """
    g = chain_geometry(points[:2], dirs[:2], parallel_tol_deg)
    z = unit(np.asarray(dirs[0], dtype=float))
    x = g.normals[0] - z * (g.normals[0] @ z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    G = np.eye(4)
    G[:3, :3] = R / scale
    G[:3, 3] = -R @ g.feet[0, 0] / scale
    return G


def apply_similarity(G: np.ndarray, X: np.ndarray) -> np.ndarray:
    return X @ G[:3, :3].T + G[:3, 3]


def pose_in(G: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """Camera-to-world pose re-expressed in the frame X' = G X (G a similarity)."""
    s = np.cbrt(np.linalg.det(G[:3, :3]))
    R = G[:3, :3] / s
    T = np.eye(4)
    T[:3, :3] = R @ T_world_cam[:3, :3]
    T[:3, 3] = apply_similarity(G, T_world_cam[:3, 3])
    return T


def camera_in_frame(P: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Intrinsics K (3, 3; K[2, 2] = 1, positive focal lengths) and camera-to-frame pose T (4, 4)
    of a camera ``P (3, 4)`` of the projective frame, in the metric frame X' ≃ H X (``H``: a
    `MetricResult`'s ``H_upgrade``) — for a camera the self-calibration did not fit (one after
    the first two, re-registered): P H⁻¹ ≃ K [R | t] (RQ decomposition)."""
    from scipy.linalg import rq

    Pm = np.asarray(P, dtype=float) @ np.linalg.inv(np.asarray(H, dtype=float))
    if np.linalg.det(Pm[:, :3]) < 0:
        Pm = -Pm
    K, R = rq(Pm[:, :3])
    D = np.diag(np.sign(np.diag(K)))  # positive focal lengths (and K[2, 2]), R stays a rotation
    K, R = K @ D, D @ R
    t = np.linalg.solve(K, Pm[:, 3])
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ t
    return K / K[2, 2], T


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


def _nearest_on(p_a: np.ndarray, w_a: np.ndarray, p_b: np.ndarray, w_b: np.ndarray) -> np.ndarray:
    """(3,) the point of line a nearest line b (for parallel lines: nearest b's point)."""
    w_a, w_b = unit(w_a), unit(w_b)
    cr = np.cross(w_a, w_b)
    if cr @ cr < 1e-12:
        return p_a + w_a * ((p_b - p_a) @ w_a)
    r = p_b - p_a
    return p_a + (np.cross(r, w_b) @ cr / (cr @ cr)) * w_a


def place_slides(
    points: np.ndarray, dirs: np.ndarray, prismatic: np.ndarray, markers: np.ndarray | None = None
) -> np.ndarray:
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
            c[i] = points[a] + unit(dirs[a]) * ((anchor - points[a]) @ unit(dirs[a]))
    return c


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
            assert self.slide_speeds is not None  # a model with slides has their speeds
            w = np.where(pris[:, None], self.axis_dirs * np.nan_to_num(self.slide_speeds)[:, None], w)
        T = twist_matrices(w, self.axis_points, pris)  # (n, 4, 4)
        f, g = exp_coefficients(q, pris)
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
            "dh": {
                "columns": ["d", "a", "alpha_deg", "theta_deg"],
                "rows": plain(np.c_[self.dh[:, :2], np.degrees(self.dh[:, 2:])]),
                # Joint i's variable: theta_i (revolute) or d_i (prismatic, a length).
                "variables": ["d" if p else "theta" for p in self.prismatic[:-1]],
            },
            "joint_types": [str(t) for t in (self.joint_types or ["revolute"] * self.n_joints)],
            "slides": [
                {
                    "joint": int(i),
                    "direction": plain(self.axis_dirs[i]),
                    "angle_to_previous_deg": plain(self.axis_angles_deg[i - 1]) if i > 0 else None,
                    "angle_to_next_deg": plain(self.axis_angles_deg[i]) if i < self.n_joints - 1 else None,
                }
                for i in np.flatnonzero(self.prismatic)
            ],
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
            "indices": "0-based: joint i, axis i, slides[].joint, parallel_pairs and the warnings count "
            "joints from 0 (the tables and reports for people number them 1..n)",
        }


def _k_dict(K: np.ndarray) -> dict:
    return {
        "fx": float(K[0, 0]),
        "fy": float(K[1, 1]),
        "cx": float(K[0, 2]),
        "cy": float(K[1, 2]),
        "skew": float(K[0, 1]),
    }


def _nan_to_none(x):
    if isinstance(x, list):
        return [_nan_to_none(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def truth_summary(
    axis_points: np.ndarray,
    axis_dirs: np.ndarray,
    K_left: np.ndarray,
    K_right: np.ndarray,
    T_world_left: np.ndarray | None = None,
    T_world_right: np.ndarray | None = None,
    parallel_tol_deg: float = PARALLEL_TOL_DEG,
) -> dict:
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
    w = unit(np.asarray(axis_dirs, dtype=float))
    g = chain_geometry(p, w, parallel_tol_deg)
    scale = float(g.distances.max()) if g.distances.max() > 0 else 1.0
    dh = np.c_[g.dh[:, :2] / scale, np.degrees(g.dh[:, 2:])]
    out = {
        "axis_angles_deg": g.angles_deg.tolist(),
        "link_lengths": (g.distances / scale).tolist(),
        "dh": _nan_to_none(dh.tolist()),
        "K_left": np.asarray(K_left, dtype=float).tolist(),
        "K_right": np.asarray(K_right, dtype=float).tolist(),
    }
    if T_world_left is not None and T_world_right is not None:
        G = base_frame(p, w, scale, parallel_tol_deg)
        out["T_world_left"] = pose_in(G, np.asarray(T_world_left, dtype=float)).tolist()
        out["T_world_right"] = pose_in(G, np.asarray(T_world_right, dtype=float)).tolist()
    return out
