"""The linear metric upgrade of a projective model (docs/method.md §6): plane at infinity,
dual absolute conic, the upgrade H, twists and camera decomposition (the small helpers are in `linalg`).

Part of `projkin.metric` (which re-exports the public names). Pure numpy/scipy; shapes are in the
docstrings. Bad input raises ``ValueError``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.linalg import rq

from projkin.geometry.checks import as_array
from projkin.geometry.joints import PRISMATIC, infer_joint_types
from projkin.metric.linalg import IU, SYM, SYM_W, twist_matrices, unit, unskew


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
    for H, kind in zip(ops, infer_joint_types(ops), strict=True):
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
    pi = as_array(pi, (4,), "pi")
    pi = pi / np.linalg.norm(pi)
    Q = np.linalg.svd(pi.reshape(1, 4))[2]  # rows: pi (±), then a basis of its complement
    H_a = np.vstack([Q[1:], pi])
    return H_a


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
        out = Ai[None] @ SYM + SYM @ Ai.T[None]  # (6 basis, 3, 3)
        rows.append((out[:, IU[0], IU[1]] * SYM_W).T)  # (6 equations, 6 unknowns)
    M = np.vstack(rows)
    _, s, Vt = np.linalg.svd(M)
    c = Vt[-1]
    C = np.tensordot(c, SYM, axes=1)
    if np.trace(C) < 0:
        C = -C
    return C, float(s[-1] / max(s[-2], 1e-300))


def upgrade_from(pi: np.ndarray, C: np.ndarray) -> np.ndarray:
    """(4, 4) upgrade H = [[S, 0], [0, 1]] H_a with C = S⁻¹ S⁻ᵀ (C made positive definite)."""
    H_a = affine_frame(pi)
    C = as_array(C, (3, 3), "C")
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
    frame's origin is returned; see `velocities` for v itself).

    Returns:
        ``(points (n, 3), unit directions (n, 3), twist_error (n,))`` where twist_error is
        ‖T − twist(w, c)‖ / ‖twist‖ (zero for an exact metric upgrade).
    """
    ops = _check_operators(operators)
    H = as_array(H, (4, 4), "H")
    T = H[None] @ ops @ np.linalg.inv(H)[None]
    pris = np.array([k == PRISMATIC for k in infer_joint_types(ops)])
    w = unskew(T[:, :3, :3])
    v = T[:, :3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.cross(w, v) / np.sum(w * w, axis=1, keepdims=True)
    c[pris] = 0.0
    w[pris] = v[pris]
    ideal = twist_matrices(w, c, pris)
    err = np.linalg.norm(T - ideal, axis=(1, 2)) / np.linalg.norm(ideal, axis=(1, 2))
    return c, unit(w), err


def decompose_camera(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``P ≃ K [R | t]`` (P (3, 4), Euclidean frame) with K[2, 2] = 1, K's diagonal > 0, det R = +1.

    Returns:
        ``(K (3, 3), R (3, 3), t (3,))``; the sign of P is chosen so that det(P[:, :3]) > 0.
    """
    P = as_array(P, (3, 4), "P")
    if np.linalg.det(P[:, :3]) < 0:
        P = -P
    K, R = rq(P[:, :3])
    D = np.diag(np.sign(np.diag(K)))
    K, R = K @ D, D @ R
    t = np.linalg.solve(K, P[:, 3])
    return K / K[2, 2], R, t
