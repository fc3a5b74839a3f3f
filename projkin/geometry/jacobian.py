"""The motor–image Jacobian of a projective kinematic model (eq 19–24).

∂M/∂q_i = Ĥ_i(q) M(q) (eq 21) and, per point and camera, J = J_G(P M) P J_H (eq 22–24).
"""

from __future__ import annotations

from typing import Literal, overload

import numpy as np

from projkin.geometry.checks import check_q
from projkin.geometry.joints import exponentials_of
from projkin.geometry.kinematics import ChainConstants, chain_constants, joint_exponentials
from projkin.model import ProjectiveModel

_EYE4 = np.eye(4)


def prefix_suffix(E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Prefix and suffix products of a chain E (..., n, 4, 4).

    Returns:
        L: (..., n + 1, 4, 4) with L[i] = E₁…E_i (L[0] = I).
        R: (..., n + 1, 4, 4) with R[i] = E_{i+1}…Eₙ (R[n] = I).
    """
    Et = np.moveaxis(E, -3, 0)
    L, R = _open_products(Et)
    full = L[-1] @ Et[-1]  # E₁…Eₙ
    eye = np.broadcast_to(_EYE4, full.shape)
    return np.moveaxis(np.concatenate([L, full[None]]), 0, -3), np.moveaxis(np.concatenate([R, eye[None]]), 0, -3)


def _open_products(E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Joint-first products of E (n, ..., 4, 4): L[k] = E₁…E_k (L[0] = I) and R[k] = E_{k+1}…Eₙ,
    k = 0…n-1, each (n, ..., 4, 4). Joint-first, every product writes a contiguous block (the
    servo's inner loop: strided writes and stacking cost more than the 4×4 products)."""
    n = E.shape[0]
    L = np.empty_like(E)
    R = np.empty_like(E)
    L[0] = _EYE4
    R[n - 1] = E[n - 1]
    for i in range(1, n):
        np.matmul(L[i - 1], E[i - 1], out=L[i])
        np.matmul(E[n - 1 - i], R[n - i], out=R[n - 1 - i])
    return L, R


def projection_jacobian(m: np.ndarray) -> np.ndarray:
    """J_G (eq 22): d(u, v)/dm for homogeneous image points m (..., 3) → (..., 2, 3)."""
    m = np.asarray(m, dtype=float)
    w = m[..., 2]
    J = np.zeros(m.shape[:-1] + (2, 3))
    J[..., 0, 0] = 1.0 / w
    J[..., 1, 1] = 1.0 / w
    J[..., 0, 2] = -m[..., 0] / w**2
    J[..., 1, 2] = -m[..., 1] / w**2
    return J


def point_jacobian(
    operators: np.ndarray, markers: np.ndarray, q: np.ndarray, joint_types=None
) -> tuple[np.ndarray, np.ndarray]:
    """J_H (eq 21) of every marker: d M(q) / d q.

    Args:
        operators: (n, 4, 4) operators at zero.
        markers: (M, 4) markers at zero.
        q: (..., n).
        joint_types: the joints' kinds (None: read off the operators).

    Returns:
        X: (..., M, 4) marker points M(q).
        J_H: (..., M, 4, n) with J_H[..., m, :, i] = Ĥ_i(q) M_m(q) = L_i Ĥ_i R_{i-1} M₀.
    """
    operators = np.asarray(operators, dtype=float)
    q = check_q(q, len(operators))
    E = joint_exponentials(operators, q, joint_types)
    L, R = prefix_suffix(E)
    # R[..., i] M₀ for i = 0..n-1 is E_{i+1}…Eₙ M₀, the marker seen from just before joint i+1.
    RM = np.einsum("...kij,mj->...kmi", R[..., :-1, :, :], markers)  # (..., n, M, 4)
    HL = np.einsum("kij,...kjl->...kil", operators, RM.swapaxes(-1, -2))  # Ĥ_k R_k M: (..., n, 4, M)
    JH = np.einsum("...kij,...kjm->...mik", L[..., :-1, :, :], HL)  # (..., M, 4, n)
    X = RM[..., 0, :, :]
    return X, JH


def image_jacobian(model: ProjectiveModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Stacked motor–image Jacobian of all markers in both cameras (eq 24).

    Args:
        model: projective kinematic model.
        q: (n,) or (..., n) configuration.

    Returns:
        J: (..., 2, M, 2, n): J[..., c, m] = d(pixel of marker m in camera c)/dq.
        s: (..., 2, M, 2) predicted pixels.
    """
    return image_jacobian_of(chain_constants(model), q)


@overload
def image_jacobian_of(
    c: ChainConstants, q: np.ndarray, depths: Literal[False] = False
) -> tuple[np.ndarray, np.ndarray]: ...
@overload
def image_jacobian_of(
    c: ChainConstants, q: np.ndarray, depths: Literal[True]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...
@overload
def image_jacobian_of(c: ChainConstants, q: np.ndarray, depths: bool) -> tuple[np.ndarray, ...]: ...
def image_jacobian_of(c: ChainConstants, q: np.ndarray, depths: bool = False) -> tuple[np.ndarray, ...]:
    """`image_jacobian` from a model's `ChainConstants` (a solver's loop fetches them once); with
    ``depths`` also each marker's projective depth (..., 2, M) in each camera (the third
    coordinate of P M(q): `predict`'s test for a marker behind a camera)."""
    # The servo and its IK call this ~10 times a period: every product is a batched matmul over
    # joints, configurations and markers, joint-first (contiguous per joint).
    n = c.ops.shape[0]
    q = check_q(q, n)
    batch = q.shape[:-1]
    qt = q.T if q.ndim <= 2 else np.moveaxis(q, -1, 0)  # (n, ...)
    ops = c.ops.reshape((n,) + (1,) * len(batch) + (4, 4))
    E = exponentials_of(c.kinds, ops, c.ops2.reshape(ops.shape), qt, joint_axis=0)  # (n, ..., 4, 4)
    L, R = _open_products(E)
    RM = R @ c.markers_T  # (n, ..., 4, M): E_{k+1}…Eₙ M₀
    JH = L @ (ops @ RM)  # (n, ..., 4, M): L_k Ĥ_k R_k M₀ (eq 21)
    m = c.cameras @ RM[0][..., None, :, :]  # (..., 2, 3, M)
    PJ = c.cameras @ JH[..., None, :, :]  # (n, ..., 2, 3, M)
    w = m[..., 2:, :]
    uv = m[..., :2, :] / w  # (..., 2, 2, M)
    # J_G (eq 22) applied without forming it: (P J_H)_{u,v} - (u, v) (P J_H)_w, over w.
    J = (PJ[..., :2, :] - uv * PJ[..., 2:, :]) / w  # (n, ..., 2, 2, M)
    k = len(batch)  # (n, ..., c, uv, M) → (..., c, M, uv, n) in one view
    out = J.transpose(tuple(range(1, k + 1)) + (k + 1, k + 3, k + 2, 0)), uv.swapaxes(-1, -2)
    return out + (w[..., 0, :],) if depths else out
