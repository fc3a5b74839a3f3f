"""The metric bundle adjustment of `projkin.metric.self_calibrate` and its starts (docs/method.md
§6): intrinsics, the right camera's pose, axis lines and markers fitted to image points; starts
from the linear upgrade, its algebraic refinement and axes fitted to the markers' rigid motions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from projkin.geometry.joints import PRISMATIC, infer_joint_types
from projkin.geometry.kinematics import forward
from projkin.metric.geometry import apply_similarity
from projkin.metric.linalg import (
    IU,
    SYM,
    SYM_W,
    camera_depths,
    exp_coefficients,
    perp_basis,
    skew,
    twist_matrices,
    unit,
    unskew,
    velocities,
)
from projkin.metric.upgrade import (
    absolute_conic,
    affine_frame,
    decompose_camera,
    plane_at_infinity,
    twist_axes,
    upgrade_from,
)
from projkin.trials import TrialData


@dataclass
class Metric:
    """A metric model in the left camera's frame (lengths in any unit)."""

    K: np.ndarray  # (2, 3, 3)
    R_right: np.ndarray  # (3, 3) right camera rotation (world = left camera frame)
    t_right: np.ndarray  # (3,)
    c: np.ndarray  # (n, 3) axis points
    w: np.ndarray  # (n, 3) unit axis directions
    X: np.ndarray  # (M, 3) markers at q = 0
    pris: np.ndarray | None = None  # (n,) bool: slides (w their velocity, c unused)


def _rotvec_batch(r: np.ndarray) -> np.ndarray:
    """(B, 3) rotation vectors → (B, 3, 3) rotations (Rodrigues)."""
    th = np.linalg.norm(r, axis=-1)[:, None, None]
    K = skew(r) / np.where(th > 1e-12, th, 1.0)
    small = th < 1e-12
    sin = np.where(small, 0.0, np.sin(th))
    cos = np.where(small, 0.0, 1 - np.cos(th))
    R = np.eye(3) + sin * K + cos * (K @ K)
    return np.where(small, np.eye(3) + skew(r), R)


# Memory of the batched projections: at most this many 4×4 joint transforms at once (B models ×
# S samples × n joints; 32 MB an array, a few of them live at once). One batch of every
# finite-difference model of a 32-joint arm over its 288 synthetic samples was 156 × 288 × 32 of
# them (370 MB peak); over a 200,000-sample trial file one model alone would be 6.4 million.
PROJECT_BATCH_TRANSFORMS = 250_000
# The metric bundle adjustment fits at most this many samples, evenly spread over the data (the
# trial motions joint after joint): its Jacobian is dense, (samples · 4M, 4n + 3M + 15), and a
# few thousand samples already determine its parameters far below the pixel noise.
BUNDLE_SAMPLES = 2000


def _project_batch(K, R, t, c, w, X, q, pris=None) -> np.ndarray:
    """(B, 2, S, M, 2) pixels of B metric models at configurations q (S, n).

    K (B, 2, 3, 3), R (B, 3, 3), t (B, 3): intrinsics and the right camera's pose (the left
    camera is [I | 0]); c, w (B, n, 3) axis lines at q = 0 (slides, ``pris (n,)``: w their
    velocity, c unused); X (B, M, 3) markers at q = 0. In chunks of samples of at most
    `PROJECT_BATCH_TRANSFORMS` transforms (memory bounded whatever B, S and n).
    """
    B, S, n = len(K), len(q), q.shape[-1]
    step = max(1, PROJECT_BATCH_TRANSFORMS // max(B * n, 1))
    if S > step:
        return np.concatenate(
            [_project_batch(K, R, t, c, w, X, q[s0 : s0 + step], pris) for s0 in range(0, S, step)], axis=2
        )

    T = twist_matrices(w, c, pris)  # (B, n, 4, 4)
    f, g = exp_coefficients(q, pris)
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


def _project_metric(m: Metric, q: np.ndarray) -> np.ndarray:
    """(2, S, M, 2) pixels of the metric model at configurations q (S, n)."""
    return _project_batch(m.K[None], m.R_right[None], m.t_right[None], m.c[None], m.w[None], m.X[None], q, m.pris)[0]


class _Chart:
    """Minimal parametrisation of a `Metric` about a start (51 dof for 6 joints, 4 markers):
    intrinsics 2 × 5, right camera rotation 3 and translation 2 (scale is the gauge), 4 per
    axis (direction 2, position 2 across it), 3 per slide (its velocity), 3 per marker."""

    def __init__(self, m0: Metric) -> None:
        self.m0 = m0
        n, M = m0.w.shape[0], m0.X.shape[0]
        self.pris = np.zeros(n, dtype=bool) if m0.pris is None else np.asarray(m0.pris, dtype=bool)
        self.Uw = np.stack([perp_basis(unit(w)) for w in m0.w])  # (n, 3, 2)
        self.Bt = perp_basis(m0.t_right / np.linalg.norm(m0.t_right))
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
            x[5 * cam : 5 * cam + 5] = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]]
        return x

    def batch(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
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
        a[:, self.axis_mask] = xs[:, 15 : 15 + self.n_axis]
        w = unit(self.m0.w + np.einsum("nij,bnj->bni", self.Uw, a[..., :2]))
        c = self.m0.c + np.einsum("nij,bnj->bni", self.Uw, a[..., 2:])
        if self.pris.any():
            v = self.m0.w + a[..., :3]  # a slide's velocity, free in 3-D
            w = np.where(self.pris[:, None], v, w)
            c = np.where(self.pris[:, None], self.m0.c, c)
        X = self.m0.X + xs[:, 15 + self.n_axis :].reshape(B, self.M, 3)
        return K, R, t, c, w, X

    def model(self, x: np.ndarray) -> Metric:
        K, R, t, c, w, X = (v[0] for v in self.batch(x[None]))
        return Metric(K, R, t, c, w, X, self.pris)


def bundle(m0: Metric, q: np.ndarray, obs: np.ndarray, max_iter: int = 50):
    """Fit the metric model to image points obs (2, S, M, 2) (NaN = unused) at q (S, n).

    Levenberg–Marquardt with a forward-difference Jacobian, its shifted models evaluated in
    batches (`PROJECT_BATCH_TRANSFORMS`); on at most `BUNDLE_SAMPLES` samples, evenly spread
    (the RMS and the point count are those of the samples fitted). Returns ``(model, rms,
    rms_start, n_points, scipy result)``.
    """
    chart = _Chart(m0)
    if len(q) > BUNDLE_SAMPLES:  # time and memory: an even spread of the samples
        keep = np.unique(np.linspace(0, len(q) - 1, BUNDLE_SAMPLES).round().astype(int))
        q, obs = q[keep], obs[:, keep]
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
        f0 = batch_residuals(x[None])[0]
        # The shifted models in batches: every one at once holds (p + 1) S n transforms.
        size = max(1, PROJECT_BATCH_TRANSFORMS // max(len(q) * q.shape[-1], 1))
        J = np.empty((len(f0), len(x)))
        for k0 in range(0, len(x), size):
            k = np.arange(k0, min(k0 + size, len(x)))
            xs = np.repeat(x[None], len(k), axis=0)
            xs[np.arange(len(k)), k] += h[k]
            J[:, k] = ((batch_residuals(xs) - f0) / h[k, None]).T
        return J

    x0 = chart.x0()
    r0 = fun(x0)
    sol = least_squares(fun, x0, jac=jac, method="lm", x_scale="jac", max_nfev=max_iter)
    rms0 = float(np.sqrt(np.mean(np.sum(r0.reshape(-1, 2) ** 2, 1))))
    rms = float(np.sqrt(np.mean(np.sum(sol.fun.reshape(-1, 2) ** 2, axis=1))))
    return chart.model(sol.x), rms, rms0, int(used.sum()), sol


def camera_upgrade(P_proj: np.ndarray, P_metric: np.ndarray) -> np.ndarray:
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


def linear_upgrade(ops: np.ndarray, X_seen: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, dict]:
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
    depth = np.stack([camera_depths(Pc, Y[:, :3] / Y[:, 3:]) for Pc in P_E])
    front = np.sign(np.median(depth, axis=1))
    if front.sum() < 0:
        H = np.diag([1.0, 1.0, -1.0, 1.0]) @ H
    return H, {
        "pi_cond": pi_cond,
        "conic_cond": conic_cond,
        "conic_ratio": float(lam[0] / lam[-1]),
        "mirror_disagree": bool(front[0] != front[1]),
    }


def _kabsch(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R (3, 3) and translation t (3,) with B ≈ R A + t for points A, B (N, 3)."""
    ma, mb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((B - mb).T @ (A - ma))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    return R, mb - R @ ma


def axes_from_tracks(tracks: list, ref: np.ndarray, pris: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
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
            w_sum += unskew(R) * np.sign(theta[k] - theta[mid])
            rows.append(np.eye(3) - R)
            rhs.append(t)
        if not rows or not np.linalg.norm(w_sum) > 0:
            raise ValueError(f"joint {j + 1}: no rigid motion of the markers to fit an axis to")
        L_inv = np.linalg.inv(L)
        if pris[j]:
            c0[j] = 0.0
            w0[j] = L_inv[:3, :3] @ (w_sum / np.sum(rows, axis=0))
            T = twist_matrices(w0[j][None], c0[j][None], np.array([True]))[0]
            L = L @ (np.eye(4) + ref[j] * T)
            continue
        w = w_sum / np.linalg.norm(w_sum)
        c = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
        c0[j] = L_inv[:3, :3] @ c + L_inv[:3, 3]
        w0[j] = unit(L_inv[:3, :3] @ w)
        T = twist_matrices(w0[j], c0[j])
        L = L @ (np.eye(4) + math.sin(ref[j]) * T + (1 - math.cos(ref[j])) * T @ T)
    return c0, w0


def model_tracks(H: np.ndarray, ops: np.ndarray, markers: np.ndarray, ref: np.ndarray, span, k: int = 5) -> list:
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


def trial_tracks(H: np.ndarray, P: np.ndarray, trials: TrialData, obs: np.ndarray) -> list | None:
    """Per joint, metric marker positions (frame of H) triangulated from its trial samples."""
    from projkin.geometry.stereo import triangulate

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


def metric_start(
    H: np.ndarray,
    ops: np.ndarray,
    markers: np.ndarray,
    P: np.ndarray,
    axes: tuple[np.ndarray, np.ndarray] | None = None,
):
    """The metric model of the upgrade H in the left camera's frame (unit baseline), and the
    (4, 4) map from the projective frame to that frame. ``axes`` (points, dirs) in H's frame
    replace the axes of the twists H Ĥ H⁻¹ (for a slide: its velocity in place of a direction)."""
    pris = np.array([k == PRISMATIC for k in infer_joint_types(ops)])
    if axes is None:
        c, w = twist_axes(ops, H)[:2]
        w = np.where(pris[:, None], velocities(ops, H), w)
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
    m = Metric(np.stack([K0, K1]), R_r, t_r / baseline, apply_similarity(G, c), w, apply_similarity(G, Xe), pris)
    return m, G @ H


def _upgrade_basis() -> np.ndarray:
    """(8, 4, 4) directions of H that change π∞ (3) and the conic (5), not the similarity."""
    blocks = []
    for j in range(3):
        B = np.zeros((4, 4))
        B[3, j] = 1.0
        blocks.append(B)
    for k in range(6):
        B = np.zeros((4, 4))
        B[:3, :3] = SYM[k]
        blocks.append(B)
    E = np.array(blocks)
    # The symmetric block minus its trace part (a scale is a similarity): 5 directions.
    sym = E[3:].reshape(6, 16)
    trace = np.zeros(16)
    trace[[0, 5, 10]] = 1.0 / math.sqrt(3.0)
    sym = sym - np.outer(sym @ trace, trace)
    U, s, Vt = np.linalg.svd(sym)
    return np.concatenate([E[:3], Vt[:5].reshape(5, 4, 4)])


_UPGRADE_BASIS = _upgrade_basis()


def refine_upgrade(ops: np.ndarray, H0: np.ndarray) -> np.ndarray | None:
    """H0 refined over its 8 dof (π∞, conic) so that every H Ĥ H⁻¹ is as near a twist as possible.

    Residuals per operator: the symmetric part of the 3×3 block and the last row of H Ĥ H⁻¹, in
    a frame normalised by the upgrade itself. Returns None when it does not improve.
    """

    def residuals(d):
        H = (np.eye(4) + np.tensordot(d, _UPGRADE_BASIS, axes=1)) @ H0
        T = H[None] @ ops @ np.linalg.inv(H)[None]
        W = T[:, :3, :3]
        sym = 0.5 * (W + np.swapaxes(W, 1, 2))
        return np.concatenate([sym[:, IU[0], IU[1]] * SYM_W, T[:, 3, :]], axis=1).ravel()

    try:
        r0 = residuals(np.zeros(8))
        sol = least_squares(residuals, np.zeros(8), method="lm", max_nfev=400)
    except (np.linalg.LinAlgError, ValueError):
        return None
    if not np.isfinite(sol.fun).all() or sol.fun @ sol.fun >= r0 @ r0:
        return None
    return (np.eye(4) + np.tensordot(sol.x, _UPGRADE_BASIS, axes=1)) @ H0


def per_joint_rms(m: Metric, q: np.ndarray, obs: np.ndarray, n: int, k: int) -> np.ndarray:
    """(n,) RMS pixel distance over each joint's block of k synthetic trial configurations."""
    d = np.sum((_project_metric(m, q) - obs) ** 2, axis=-1)  # (2, S, M)
    return np.array([np.sqrt(np.nanmean(d[:, j * k : (j + 1) * k])) for j in range(n)])


def rms_of(m: Metric, q: np.ndarray, obs: np.ndarray) -> float:
    used = np.isfinite(obs).all(-1)
    with np.errstate(all="ignore"):
        d = _project_metric(m, q)[used] - obs[used]
    e = np.sum(d * d, axis=-1)
    return float(np.sqrt(np.mean(e))) if np.isfinite(e).all() else float("inf")
