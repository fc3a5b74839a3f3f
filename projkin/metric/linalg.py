"""Small linear-algebra helpers of the metric upgrade and its bundle (docs/method.md §6): cross-product
matrices, unit vectors and perpendicular bases, angles between rotations and lines, the symmetric
3×3 basis, metric twists and their exponential's coefficients, camera depths."""

from __future__ import annotations

import math

import numpy as np


def skew(w: np.ndarray) -> np.ndarray:
    """(..., 3) → (..., 3, 3) cross-product matrices."""
    w = np.asarray(w, dtype=float)
    W = np.zeros(w.shape[:-1] + (3, 3))
    W[..., 0, 1], W[..., 0, 2] = -w[..., 2], w[..., 1]
    W[..., 1, 0], W[..., 1, 2] = w[..., 2], -w[..., 0]
    W[..., 2, 0], W[..., 2, 1] = -w[..., 1], w[..., 0]
    return W


def unskew(W: np.ndarray) -> np.ndarray:
    """(..., 3, 3) → (..., 3) axial vector of the skew part."""
    return 0.5 * np.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]], axis=-1
    )


def unit(v: np.ndarray, axis: int = -1) -> np.ndarray:
    return v / np.linalg.norm(v, axis=axis, keepdims=True)


def perp_basis(w: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane perpendicular to the unit vector w (3,)."""
    u = np.linalg.svd(w.reshape(1, 3))[2][1:].T
    return u


def rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def line_angle_deg(u: np.ndarray, v: np.ndarray) -> float:
    """Angle in [0°, 90°] between the lines of directions u, v (3,)."""
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(u, v)), abs(float(u @ v)))))


def _sym_basis() -> np.ndarray:
    E = np.zeros((6, 3, 3))
    for k, (i, j) in enumerate([(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]):
        E[k, i, j] = E[k, j, i] = 1.0
    return E


SYM = _sym_basis()
IU = np.triu_indices(3)
SYM_W = np.where(IU[0] == IU[1], 1.0, math.sqrt(2.0))  # Frobenius weights of the 6 entries


def twist_matrices(w: np.ndarray, c: np.ndarray, pris: np.ndarray | None = None) -> np.ndarray:
    """(..., n, 4, 4) metric generators: rotations about axes (w (..., n, 3) unit, c points),
    and, where ``pris (n,)`` is True, slides [[0, w], [0, 0]] (w the velocity per unit reading:
    direction times the frame's length per metre; docs/method.md §9)."""
    W = skew(w)
    T = np.zeros(w.shape[:-1] + (4, 4))
    T[..., :3, :3] = W
    T[..., :3, 3] = -np.einsum("...ij,...j->...i", W, c)
    if pris is not None and np.any(pris):
        S = np.zeros_like(T)
        S[..., :3, 3] = w
        T = np.where(np.asarray(pris)[:, None, None], S, T)
    return T


def exp_coefficients(q: np.ndarray, pris: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """exp(q T) = I + f T + g T² per joint (q (..., n)): rotations (sin, 1 - cos), slides (q, 0)."""
    if pris is None or not np.any(pris):
        return np.sin(q), 1 - np.cos(q)
    return np.where(pris, q, np.sin(q)), np.where(pris, 0.0, 1 - np.cos(q))


def velocities(operators: np.ndarray, H: np.ndarray) -> np.ndarray:
    """(n, 3) translation part v of H Ĥ_i H⁻¹: a slide's velocity per unit reading."""
    return (H[None] @ np.asarray(operators, dtype=float) @ np.linalg.inv(H)[None])[:, :3, 3]


def camera_depths(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Depths of Euclidean points X (N, 3) in front (> 0) of camera P (3, 4) sign-fixed by det."""
    P = P if np.linalg.det(P[:, :3]) > 0 else -P
    return X @ P[2, :3] + P[2, 3]
