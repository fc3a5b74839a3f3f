"""Joint kinds behind one small interface: revolute (projective rotations) and prismatic
(projective translations), docs/method.md §3 and §9.

Both kinds are operators Ĥ whose exponential is a polynomial of degree 2 in Ĥ,
exp(qĤ) = I + f(q) Ĥ + g(q) Ĥ² (rotations: f = sin q, g = 1 - cos q, eq 13; translations:
Ĥ² = 0 and f = q), both live on a conjugation orbit with the local chart Ĥ(δ) = S Ĥ₀ S⁻¹
(10 dof for a rotation, 6 for a translation), and both annihilate the rig's dual absolute
quadric Q* (rotations: Ĥ Q* + Q* Ĥᵀ = 0; translations the stronger Ĥ Q* = 0). Kinematics,
Jacobians, bundle adjustment, calibration and the metric upgrade call a `JointKind` for these
few things and are otherwise the same for every joint.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from projkin.geometry import rotations as rot
from projkin.geometry import translations as tra

REVOLUTE = "revolute"
PRISMATIC = "prismatic"
JOINT_TYPES = (REVOLUTE, PRISMATIC)

_IU4 = np.triu_indices(4)
_SYM_W4 = np.where(_IU4[0] == _IU4[1], 1.0, np.sqrt(2.0))


def _sym_coords(X: np.ndarray) -> np.ndarray:
    return X[..., _IU4[0], _IU4[1]] * _SYM_W4


@dataclass(frozen=True)
class JointKind:
    """What differs between a revolute and a prismatic joint.

    Attributes:
        name: "revolute" or "prismatic" (the file formats' ``joint_types`` values).
        unit: unit of the joint reading ("rad" or "m").
        dof: dimension of the operator's local chart.
        coefficients: q (...) → (f, g) with exp(qĤ) = I + f Ĥ + g Ĥ².
        chart_basis: Ĥ₀ (4, 4) → (dof, 4, 4) basis of the conjugation chart at Ĥ₀.
        project: approximate (4, 4) → nearest operator of this kind.
        is_operator: (Ĥ, tol) → whether Ĥ is an operator of this kind.
        candidates: (points (K, M, 4), readings (K,)) → list of linear estimates.
        from_images: (images (K, C, M, 2), readings (K,), cameras (C, 3, 4)) → (Ĥ, markers (M, 4)).
        inliers: (images (K, C, M, 2), readings (K,), threshold_px) → (K, C, M) bool, the images
            consistent with their marker's path (a circle or a line).
        prior: (Ĥ, Q) → residual vector of the rigidity prior, bilinear in Ĥ and Q.
        conditioning: Ĥ → condition number of its frame (inf when degenerate).
        from_metric_motion: (points (K, M, 3), readings (K,)) → (4, 4) metric generator of the
            motion of points seen in a frame known up to a similarity (fewer unknowns).
    """

    name: str
    unit: str
    dof: int
    coefficients: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
    chart_basis: Callable[[np.ndarray], np.ndarray]
    project: Callable[[np.ndarray], np.ndarray]
    is_operator: Callable[[np.ndarray, float], bool]
    candidates: Callable[..., list]
    from_images: Callable[..., tuple]
    inliers: Callable[..., np.ndarray]
    prior: Callable[[np.ndarray, np.ndarray], np.ndarray]
    conditioning: Callable[[np.ndarray], float]
    from_metric_motion: Callable[..., np.ndarray]

    def exp(self, H_hat: np.ndarray, q: np.ndarray | float) -> np.ndarray:
        """exp(qĤ): (4, 4) or (..., 4, 4) operator(s) broadcast against q (...) → (..., 4, 4)."""
        f, g = self.coefficients(np.asarray(q, dtype=float))
        H_hat = np.asarray(H_hat, dtype=float)
        return np.eye(4) + f[..., None, None] * H_hat + g[..., None, None] * (H_hat @ H_hat)

    def __reduce__(self):
        # A kind holds functions (some lambdas), so it pickles as its name: a model, servo or
        # controller sent to another process finds that process's own table.
        return (_kind_named, (self.name,))


def _flat(X: np.ndarray) -> np.ndarray:
    return X.reshape(X.shape[:-2] + (16,))


def _rotation_conditioning(H: np.ndarray) -> float:
    try:
        return float(np.linalg.cond(rot.frame_of(H)))
    except (ValueError, np.linalg.LinAlgError):
        return float("inf")


def _translation_conditioning(H: np.ndarray) -> float:
    # a bᵀ has no frame to degenerate, only its nilpotency (bᵀ a = 0) to lose: the chart keeps
    # that exactly, so the only failure is a vanishing operator.
    return 1.0 if np.linalg.norm(H) > 1e-12 else float("inf")


REVOLUTE_KIND = JointKind(
    name=REVOLUTE,
    unit="rad",
    dof=10,
    coefficients=lambda q: (np.sin(q), 1.0 - np.cos(q)),
    chart_basis=rot.chart_basis,
    project=rot.project_to_manifold,
    is_operator=rot.is_projective_rotation,
    candidates=rot.operator_candidates,
    from_images=rot.operator_from_images,
    inliers=rot.circle_inliers,
    prior=lambda H, Q: _sym_coords(H @ Q + Q @ np.swapaxes(H, -1, -2)),
    conditioning=_rotation_conditioning,
    from_metric_motion=rot.twist_from_metric_motion,
)

PRISMATIC_KIND = JointKind(
    name=PRISMATIC,
    unit="m",
    dof=tra.CHART_DOF,
    coefficients=lambda q: (q, 0.5 * q**2),  # Ĥ² = 0: g only keeps the exponential series exact
    chart_basis=tra.chart_basis,
    project=tra.project_to_manifold,
    is_operator=tra.is_projective_translation,
    candidates=tra.operator_candidates,
    from_images=tra.operator_from_images,
    inliers=tra.line_inliers,
    prior=lambda H, Q: _flat(H @ Q),
    conditioning=_translation_conditioning,
    from_metric_motion=tra.generator_from_metric_motion,
)

KINDS = {REVOLUTE: REVOLUTE_KIND, PRISMATIC: PRISMATIC_KIND}


def _kind_named(name: str) -> JointKind:
    return KINDS[name]


# ‖Ĥ²‖ / ‖Ĥ‖² of a rotation is at least ~1/cond(H_J)², of a translation zero to rounding.
_NILPOTENT_TOL = 1e-9


def check_joint_types(joint_types: Sequence[str] | None, n_joints: int) -> list[str]:
    """The list of joint types (all revolute when None); ValueError on a wrong length or name."""
    if joint_types is None:
        return [REVOLUTE] * n_joints
    types = list(joint_types)
    if len(types) != n_joints:
        raise ValueError(f"joint_types: expected {n_joints} entries (one per joint), got {len(types)}")
    for i, t in enumerate(types):
        if t not in KINDS:
            raise ValueError(f"joint_types[{i}]: expected 'revolute' or 'prismatic', got {t!r}")
    return types


def infer_joint_types(operators: np.ndarray) -> list[str]:
    """Joint types read off the operators (n, 4, 4): nilpotent ones (Ĥ² = 0) are prismatic."""
    ops = np.asarray(operators, dtype=float)
    out = []
    for H in ops:
        n2 = float(np.sum(H * H))
        out.append(PRISMATIC if n2 > 0 and np.linalg.norm(H @ H) < _NILPOTENT_TOL * n2 else REVOLUTE)
    return out


def kinds_of(joint_types: Sequence[str] | None, operators: np.ndarray) -> list[JointKind]:
    """One `JointKind` per operator (n, 4, 4): from joint_types, or inferred when None."""
    ops = np.asarray(operators, dtype=float)
    types = infer_joint_types(ops) if joint_types is None else check_joint_types(joint_types, len(ops))
    return [KINDS[t] for t in types]


def exponentials(operators: np.ndarray, q: np.ndarray, joint_types: Sequence[str] | None = None) -> np.ndarray:
    """(..., n, 4, 4) exp(q_i Ĥ_i) for operators (n, 4, 4) and readings q (..., n)."""
    ops = np.asarray(operators, dtype=float)
    return exponentials_of(kinds_of(joint_types, ops), ops, ops @ ops, np.asarray(q, dtype=float))


_EYE4 = np.eye(4)


def exponentials_of(
    kinds: Sequence[JointKind], ops: np.ndarray, ops2: np.ndarray, q: np.ndarray, joint_axis: int = -1
) -> np.ndarray:
    """`exponentials` with the kinds and Ĥ_i² (n, 4, 4) already known (the servo's inner loops):
    one coefficient call per kind, not per joint. ``joint_axis=0``: q is (n, ...) and ops, ops2
    broadcast against it as (n, ..., 4, 4); the result is joint-first (n, ..., 4, 4)."""
    names = [k.name for k in kinds]
    if names and all(nm == names[0] for nm in names):
        f, g = kinds[0].coefficients(q)
    else:
        f = np.empty(q.shape)
        g = np.empty(q.shape)
        qj = np.moveaxis(q, joint_axis, 0)
        fj, gj = np.moveaxis(f, joint_axis, 0), np.moveaxis(g, joint_axis, 0)  # views of f, g
        for kind in {k.name: k for k in kinds}.values():
            idx = [i for i, nm in enumerate(names) if nm == kind.name]
            fj[idx], gj[idx] = kind.coefficients(qj[idx])
    return _EYE4 + f[..., None, None] * ops + g[..., None, None] * ops2


def exponential(operator: np.ndarray, q: np.ndarray | float, joint_type: str | None = None) -> np.ndarray:
    """exp(qĤ) of one operator (4, 4) at readings q (...) → (..., 4, 4)."""
    kind = kinds_of(None if joint_type is None else [joint_type], np.asarray(operator)[None])[0]
    return kind.exp(operator, q)
