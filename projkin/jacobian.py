"""The motor–image Jacobian of a projective kinematic model (eq 19–24).

∂M/∂q_i = Ĥ_i(q) M(q) (eq 21) and, per point and camera, J = J_G(P M) P J_H (eq 22–24).
"""

from __future__ import annotations

import numpy as np

from .kinematics import _check_q, joint_exponentials
from .model import ProjectiveModel


def prefix_suffix(E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Prefix and suffix products of a chain E (..., n, 4, 4).

    Returns:
        L: (..., n + 1, 4, 4) with L[i] = E₁…E_i (L[0] = I).
        R: (..., n + 1, 4, 4) with R[i] = E_{i+1}…Eₙ (R[n] = I).
    """
    n = E.shape[-3]
    shape = E.shape[:-3]
    L = np.empty(shape + (n + 1, 4, 4))
    R = np.empty(shape + (n + 1, 4, 4))
    L[..., 0, :, :] = np.eye(4)
    R[..., n, :, :] = np.eye(4)
    for i in range(n):
        L[..., i + 1, :, :] = L[..., i, :, :] @ E[..., i, :, :]
        R[..., n - 1 - i, :, :] = E[..., n - 1 - i, :, :] @ R[..., n - i, :, :]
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
    X, JH = point_jacobian(model.operators, model.markers, q, model.joint_types)
    P = model.cameras  # (2, 3, 4)
    m = np.einsum("cij,...mj->...cmi", P, X)  # (..., 2, M, 3)
    JG = projection_jacobian(m)  # (..., 2, M, 2, 3)
    PJ = np.einsum("cij,...mjn->...cmin", P, JH)  # (..., 2, M, 3, n)
    J = np.einsum("...cmab,...cmbn->...cman", JG, PJ)
    s = m[..., :2] / m[..., 2:]
    return J, s
