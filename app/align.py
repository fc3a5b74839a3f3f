"""Alignment of the reconstructed projective frame with the robot's world frame, for drawing.

The projective model lives in a frame known only up to a 4×4 homography. To *show* how well it
matches the real arm, the lab fits the 4×4 ``T_world_proj`` that maps the model's marker points
``H(q) M₀`` onto the simulator's true marker positions (DLT on conditioned points, then a short
nonlinear refinement of 3D distances). This uses ground truth and exists only for the viewer:
the calibration and the servo never see it.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares


def apply_h(H: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Euclidean points (N, 3) of homogeneous points ``X (N, 4)`` mapped by ``H (4, 4)``;
    NaN where a point maps to (or near) infinity."""
    Y = np.asarray(X, float).reshape(-1, 4) @ np.asarray(H, float).T
    w = Y[:, 3:]
    scale = np.linalg.norm(Y, axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = Y[:, :3] / w
    out[(np.abs(w) < 1e-9 * np.maximum(scale, 1e-300))[:, 0]] = np.nan
    return out


def _similarity(x: np.ndarray) -> np.ndarray:
    c = x.mean(axis=0)
    s = np.sqrt(3.0) / max(np.sqrt(((x - c) ** 2).sum(axis=1).mean()), 1e-12)
    T = np.eye(4)
    T[:3, :3] *= s
    T[:3, 3] = -s * c
    return T


def align_projective_to_world(X_proj: np.ndarray, X_world: np.ndarray, refine: bool = True) -> np.ndarray:
    """4×4 ``T_world_proj`` with ``X_world ≃ T_world_proj @ X_proj``.

    Args:
        X_proj: (N, 4) homogeneous points in the projective frame (N ≥ 5, general position).
        X_world: (N, 3) the same points in the world, metres.
        refine: minimise 3D distances after the linear solution.

    Returns:
        (4, 4), scaled to unit Frobenius norm.
    """
    X_proj = np.asarray(X_proj, float).reshape(-1, 4)
    X_world = np.asarray(X_world, float).reshape(-1, 3)
    ok = np.isfinite(X_proj).all(axis=1) & np.isfinite(X_world).all(axis=1)
    X_proj, X_world = X_proj[ok], X_world[ok]
    if len(X_proj) < 5:
        raise ValueError(f"alignment needs at least 5 points, got {len(X_proj)}")
    Xp = X_proj / np.linalg.norm(X_proj, axis=1, keepdims=True)
    Tw = _similarity(X_world)
    xw = X_world @ Tw[:3, :3].T + Tw[:3, 3]
    # (H_r - x_r H_4) · X = 0, r = 1..3: three rows per point, linear in the 16 entries of H.
    N = len(Xp)
    A = np.zeros((3 * N, 16))
    for r in range(3):
        A[r::3, 4 * r : 4 * r + 4] = Xp
        A[r::3, 12:16] = -xw[:, r : r + 1] * Xp
    Hn = np.linalg.svd(A)[2][-1].reshape(4, 4)
    if refine:

        def residual(h):
            Y = Xp @ h.reshape(4, 4).T
            return (Y[:, :3] / Y[:, 3:] - xw).ravel()

        h0 = Hn.ravel() / np.linalg.norm(Hn)
        sol = least_squares(residual, h0, method="lm", max_nfev=200)
        if np.isfinite(sol.x).all():
            Hn = sol.x.reshape(4, 4)
    H = np.linalg.inv(Tw) @ Hn
    if np.linalg.matrix_rank(H) < 4:
        raise ValueError("alignment: the points are degenerate (all coplanar?)")
    return H / np.linalg.norm(H)


def line_segment(H: np.ndarray, line: np.ndarray, near: np.ndarray, half_length: float) -> np.ndarray | None:
    """A drawable piece of a projective line.

    Args:
        H: (4, 4) map to the drawing frame.
        line: (2, 4) two homogeneous points spanning the line (e.g. a joint axis, ker Ĥ).
        near: (3,) the segment is centred on the line's point closest to this.
        half_length: metres each side.

    Returns:
        (2, 3) end points, or None when the line maps to infinity.
    """
    A, B = np.asarray(line, float) @ np.asarray(H, float).T
    # Direction: the combination with zero weight (the line's point at infinity).
    d = A[3] * B[:3] - B[3] * A[:3]
    if np.linalg.norm(d) < 1e-12:
        return None
    d = d / np.linalg.norm(d)
    # A finite point: whichever of A, B is farther from infinity.
    P = A if abs(A[3]) >= abs(B[3]) else B
    if abs(P[3]) < 1e-12:
        return None
    p = P[:3] / P[3]
    c = p + d * np.dot(np.asarray(near, float) - p, d)
    return np.stack([c - half_length * d, c + half_length * d])
