"""The motor–image Jacobian of a projective kinematic model (eq 19–24).

∂M/∂q_i = Ĥ_i(q) M(q) (eq 21) and, per point and camera, J = J_G(P M) P J_H (eq 22–24).
"""

from __future__ import annotations

import numpy as np

from .joints import exponentials_of
from .kinematics import _check_q, chain_constants, joint_exponentials
from .model import ProjectiveModel


def prefix_suffix(E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Prefix and suffix products of a chain E (..., n, 4, 4).

    Returns:
        L: (..., n + 1, 4, 4) with L[i] = E₁…E_i (L[0] = I).
        R: (..., n + 1, 4, 4) with R[i] = E_{i+1}…Eₙ (R[n] = I).
    """
    n = E.shape[-3]
    eye = np.broadcast_to(np.eye(4), E.shape[:-3] + (4, 4))
    Es = [E[..., i, :, :] for i in range(n)]
    L, R = [eye], [eye]
    for i in range(n):  # lists, stacked once: cheaper than n strided writes per product
        L.append(L[-1] @ Es[i])
        R.append(Es[n - 1 - i] @ R[-1])
    return np.stack(L, axis=-3), np.stack(R[::-1], axis=-3)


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


def point_jacobian(operators: np.ndarray, markers: np.ndarray, q: np.ndarray, joint_types=None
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
    q = _check_q(q, len(operators))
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
    # The servo and its IK call this ~10 times a period: the model's constants are cached
    # (`chain_constants`) and every product is a batched matmul over joints and markers.
    c = chain_constants(model)
    q = _check_q(q, c.ops.shape[0])
    L, R = prefix_suffix(exponentials_of(c.kinds, c.ops, c.ops2, q))
    RM = R[..., :-1, :, :] @ c.markers_T  # (..., n, 4, M): E_{k+1}…Eₙ M₀
    JH = L[..., :-1, :, :] @ (c.ops @ RM)  # (..., n, 4, M): L_k Ĥ_k R_k M₀ (eq 21)
    m = c.cameras @ RM[..., None, 0, :, :]  # (..., 2, 3, M)
    PJ = c.cameras[:, None] @ JH[..., None, :, :, :]  # (..., 2, n, 3, M)
    w = m[..., 2, :]
    uv = m[..., :2, :] / w[..., None, :]  # (..., 2, 2, M)
    # J_G (eq 22) applied without forming it: (P J_H)_{u,v} - (u, v) (P J_H)_w, over w.
    J = (PJ[..., :2, :] - uv[..., None, :, :] * PJ[..., 2:, :]) / w[..., None, None, :]  # (..., 2, n, 2, M)
    return np.moveaxis(J, -3, -1).swapaxes(-3, -2), uv.swapaxes(-1, -2)
