"""Projective forward kinematics: H(q) = exp(q₁Ĥ₁)…exp(qₙĤₙ) (eq 10), operators at Q (eq 16).

Markers rigid with the flange move as M(q) = H(q) M₀ and are seen at m ≃ P M(q). Every function
takes the joints' kinds as ``joint_types`` (revolute or prismatic, `joints`); None reads them off the
operators (a prismatic joint's operator is nilpotent).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from projkin.geometry.checks import check_q
from projkin.geometry.joints import JointKind, exponentials, exponentials_of, kinds_of
from projkin.model import ProjectiveModel


def _check_operators(operators: np.ndarray) -> np.ndarray:
    operators = np.asarray(operators, dtype=float)
    if operators.ndim != 3 or operators.shape[1:] != (4, 4):
        raise ValueError(f"operators: expected shape (n_joints, 4, 4), got {operators.shape}")
    return operators


@dataclass(frozen=True)
class ChainConstants:
    """What FK and the image Jacobian need of a model, once: operators (n, 4, 4), their squares,
    kinds, markers (4, M) as columns, cameras (2, 3, 4) — or (C, 3, 4): `camera_constants` — and
    each camera's orientation sign (2, M) of the markers (for `predict`'s behind-the-camera test)."""

    key: tuple
    kinds: tuple[JointKind, ...]
    ops: np.ndarray
    ops2: np.ndarray
    markers_T: np.ndarray
    cameras: np.ndarray
    sign: np.ndarray


def chain_constants(model: ProjectiveModel) -> ChainConstants:
    """The model's `ChainConstants`, cached on the model and rebuilt when its operators,
    markers, cameras or joint types change (compared by value: a model is a plain dataclass
    that callers may edit)."""
    ops = np.asarray(model.operators, dtype=float)
    markers = np.asarray(model.markers, dtype=float)
    P_left, P_right = np.asarray(model.P_left, dtype=float), np.asarray(model.P_right, dtype=float)
    # Called several times per servo period: the key is cheap bytes, nothing stacked.
    key = (
        ops.tobytes(),
        ops.shape,
        markers.tobytes(),
        markers.shape,
        P_left.tobytes(),
        P_right.tobytes(),
        repr(model.joint_types),
    )
    cached = model.__dict__.get("_chain_constants")
    if cached is not None and cached.key == key:
        return cached
    ops = _check_operators(ops)
    P = np.stack([P_left, P_right])
    if markers.ndim != 2 or markers.shape[1] != 4:
        raise ValueError(f"markers: expected shape (n_markers, 4), got {markers.shape}")
    c = ChainConstants(
        key=key,
        kinds=tuple(kinds_of(model.joint_types, ops)),
        ops=ops.copy(),
        ops2=ops @ ops,
        markers_T=markers.T.copy(),
        cameras=P,
        sign=np.sign(markers @ P[:, 2].T).T,
    )
    model.__dict__["_chain_constants"] = c
    return c


def camera_constants(model: ProjectiveModel, cameras: np.ndarray) -> ChainConstants:
    """The model's `ChainConstants` with other cameras: ``cameras (C, 3, 4)`` of the model's frame
    (e.g. every camera of the model, `ProjectiveModel.all_cameras`), so that the image Jacobian
    (`projkin.geometry.jacobian.image_jacobian_of`) and the image IK work on C cameras at once."""
    c = chain_constants(model)
    P = np.asarray(cameras, dtype=float)
    if P.ndim != 3 or P.shape[1:] != (3, 4):
        raise ValueError(f"cameras: expected shape (C, 3, 4), got {P.shape}")
    markers = c.markers_T.T
    return ChainConstants(
        key=c.key + (P.tobytes(),),
        kinds=c.kinds,
        ops=c.ops,
        ops2=c.ops2,
        markers_T=c.markers_T,
        cameras=P,
        sign=np.sign(markers @ P[:, 2].T).T,
    )


def joint_exponentials(operators: np.ndarray, q: np.ndarray, joint_types=None) -> np.ndarray:
    """(..., n, 4, 4) exp(q_i Ĥ_i) for operators (n, 4, 4) and q (..., n)."""
    operators = _check_operators(operators)
    q = check_q(q, len(operators))
    return exponentials(operators, q, joint_types)


def chain(E: np.ndarray) -> np.ndarray:
    """Ordered product E₁ E₂ … Eₙ of (..., n, 4, 4) → (..., 4, 4)."""
    H = E[..., 0, :, :]
    for i in range(1, E.shape[-3]):
        H = H @ E[..., i, :, :]
    return H


def forward(operators: np.ndarray, q: np.ndarray, joint_types=None) -> np.ndarray:
    """H(q) (eq 10): operators (n, 4, 4), q (..., n) → (..., 4, 4)."""
    return chain(joint_exponentials(operators, q, joint_types))


def operators_at(operators: np.ndarray, Q: np.ndarray, joint_types=None) -> np.ndarray:
    """Operators at configuration Q (eq 16): Ĥ_i(Q) = H_{<i}(Q) Ĥ_i H_{<i}(Q)⁻¹.

    Args:
        operators: (n, 4, 4) operators at zero.
        Q: (n,) configuration.

    Returns:
        (n, 4, 4).
    """
    operators = _check_operators(operators)
    Q = check_q(Q, len(operators))
    if Q.ndim != 1:
        raise ValueError(f"Q: expected shape ({len(operators)},), got {Q.shape}")
    out = np.empty_like(operators)
    kinds = kinds_of(joint_types, operators)
    E = joint_exponentials(operators, Q, joint_types)
    L = np.eye(4)
    L_inv = np.eye(4)
    for i in range(len(operators)):
        out[i] = L @ operators[i] @ L_inv
        L = L @ E[i]
        # exp(θĤ)⁻¹ = exp(-θĤ): exact and cheaper than a general inverse.
        L_inv = kinds[i].exp(operators[i], -Q[i]) @ L_inv
    return out


def operators_at_zero(operators_Q: np.ndarray, Q: np.ndarray, joint_types=None) -> np.ndarray:
    """Inverse of `operators_at`: from operators at Q (n, 4, 4) back to operators at zero.

    Joint by joint: Ĥ_i = H_{<i}(Q)⁻¹ Ĥ_i(Q) H_{<i}(Q), where H_{<i}(Q) only involves the operators
    at zero of the joints before i, which are already known.
    """
    operators_Q = _check_operators(operators_Q)
    Q = check_q(Q, len(operators_Q))
    out = np.empty_like(operators_Q)
    kinds = kinds_of(joint_types, operators_Q)  # conjugation keeps a joint's kind
    L = np.eye(4)
    L_inv = np.eye(4)
    for i in range(len(operators_Q)):
        out[i] = L_inv @ operators_Q[i] @ L
        L = L @ kinds[i].exp(out[i], Q[i])
        L_inv = kinds[i].exp(out[i], -Q[i]) @ L_inv
    return out


def markers_at(operators: np.ndarray, markers: np.ndarray, q: np.ndarray, joint_types=None) -> np.ndarray:
    """Marker points M(q) = H(q) M₀: markers (M, 4), q (..., n) → (..., M, 4)."""
    markers = np.asarray(markers, dtype=float)
    if markers.ndim != 2 or markers.shape[1] != 4:
        raise ValueError(f"markers: expected shape (n_markers, 4), got {markers.shape}")
    H = forward(operators, q, joint_types)
    return np.einsum("...ij,mj->...mi", H, markers)


def predict(model: ProjectiveModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted marker images of a model at configurations q.

    Args:
        model: projective kinematic model.
        q: (K, n) or (n,) joint configurations.

    Returns:
        left, right: (K, M, 2) (or (M, 2) for a single q) pixels; NaN where a marker would be
        behind a camera (non-positive projective depth in the model's oriented frame).
    """
    c = chain_constants(model)
    q = check_q(q, c.ops.shape[0])
    X = chain(exponentials_of(c.kinds, c.ops, c.ops2, q)) @ c.markers_T  # (..., 4, M)
    m = c.cameras @ X[..., None, :, :]  # (..., 2, 3, M)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (m[..., :2, :] / m[..., 2:, :]).swapaxes(-1, -2)  # (..., 2, M, 2)
    uv[(m[..., 2, :] * c.sign) <= 0] = np.nan
    return uv[..., 0, :, :], uv[..., 1, :, :]


def predict_images(model: ProjectiveModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted marker images as the cameras measure them: `predict` through the model's lens
    model (`camera`, docs/method.md §10); the same as `predict` for pinhole cameras."""
    from projkin.geometry.camera import lenses_of

    left, right = predict(model, q)
    lenses = lenses_of(model)
    if lenses is None:
        return left, right
    return lenses.left.distort(left), lenses.right.distort(right)


def predict_all_images(model: ProjectiveModel, q: np.ndarray) -> dict[str, np.ndarray]:
    """Every camera's predicted marker images, as the cameras measure them, by camera name
    (`predict_images` for the first two; the model's ``more_cameras`` likewise, through their
    lenses): ``{name: (K, M, 2)}`` (or (M, 2) for a single q), NaN behind a camera."""
    from projkin.geometry.camera import camera_lens

    names = list(model.camera_names)
    left, right = predict_images(model, q)
    out = {names[0]: left, names[1]: right}
    if len(names) == 2:
        return out
    c = chain_constants(model)
    q = check_q(q, c.ops.shape[0])
    X = chain(exponentials_of(c.kinds, c.ops, c.ops2, q)) @ c.markers_T  # (..., 4, M)
    for name in names[2:]:
        P = np.asarray(model.more_cameras[name], dtype=float)
        m = P @ X  # (..., 3, M)
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (m[..., :2, :] / m[..., 2:, :]).swapaxes(-1, -2)
        uv[(m[..., 2, :] * np.sign(model.markers @ P[2])) <= 0] = np.nan
        lens = camera_lens(model, name)
        out[name] = uv if lens is None else lens.distort(uv)
    return out
