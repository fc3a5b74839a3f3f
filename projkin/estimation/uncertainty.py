"""How sure a fitted model is: parameter covariance and the covariance of any prediction.

At the final bundle's solution (docs/method.md §11), with residual Jacobian J on the chart's
tangent space and σ̂² = Σ r² / (observations − effective parameters),

    Σ = σ̂² (JᵀJ)⁺,

and a predicted marker image m(q) has covariance J_m Σ J_mᵀ (2×2 per marker and camera),
J_m = ∂m/∂(parameters) at q. Parameters: the chart coordinates of every operator at the reference
configuration (its joint kind's chart, projkin.geometry.joints: 10 for a revolute joint, 6 for a prismatic
one, docs/method.md §3 and §9), 3 per marker, and the right camera's 7 epipolar coordinates;
with a lens model (docs/method.md §10) also the centres of distortion (2 per camera, when
`calibrate` estimated them) and the division parameters λ (one per camera), last. The left camera
and the rest of the right one fix the projective gauge, as in the bundle; any direction the data
and prior still leave free is removed by the pseudo-inverse (a relative eigenvalue cut-off). With
a lens, a prediction is the measured (distorted) image of the pinhole prediction: J_m carries the
lens's derivative, and λ (and the centres) their own columns.

The rigidity prior's rows (bundle.ChainProblem) enter JᵀJ: the truth satisfies the prior exactly,
so it is a constraint, not a measurement (at its default weight it pins the directions it
constrains to ~10⁻⁶ of their data variance). It does not enter σ̂²: only pixel residuals measure
the noise, and the effective number of parameters is the trace of the data's hat matrix
tr(J_d (JᵀJ)⁺ J_dᵀ), which counts a constrained direction as spent. The prior's quadric Q* is a
nuisance parameter: it is estimated jointly and marginalised out (the covariance keeps the
operator, marker and camera block only).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from projkin.estimation.bundle import ChainProblem
from projkin.estimation.chunked import sample_chunks
from projkin.geometry.checks import check_q
from projkin.geometry.joints import KINDS, check_joint_types, infer_joint_types
from projkin.geometry.kinematics import predict_images

if TYPE_CHECKING:
    from projkin.geometry.camera import LensPair

EIG_RCOND = 1e-12  # relative cut-off of the pseudo-inverse on the column-scaled normal matrix


@dataclass
class ModelUncertainty:
    """The fit's covariance and the linearisation point it belongs to.

    Attributes:
        reference_q: (n,) configuration the chain was parameterised about.
        operators: (n, 4, 4) operators at the reference (the linearisation point).
        markers: (M, 4) markers at the reference (last coordinate 1).
        cameras: (2, 3, 4) cameras (left, right).
        operator_basis: per operator, the (dof_i, 4, 4) chart generators E_k of its joint kind
            (docs/method.md §3, §9); an (n, 10, 4, 4) array for an all-revolute arm also does.
        camera_basis: (7, 3, 4) epipolar directions of the right camera, or None if it was fixed.
        covariance: (P, P) parameter covariance in px-consistent units, P = Σ dof_i + 3 M (+ 7).
        prior_information: (P, P) information of the rigidity prior, quadric marginalised out
            (unit pixel weight: the prior's share of JᵀJ), for planning new trials.
        sigma_px: σ̂, the estimated image noise per coordinate.
        n_residuals: used scalar pixel residuals.
        effective_parameters: trace of the data's hat matrix.
        gauge_dims: directions removed by the pseudo-inverse.
        joint_types: "revolute" / "prismatic" per joint (None: read off the operators).
        lens: (2,) division parameters λ (left, right) when the model has a lens: then the last
            2 parameters (None: pinhole cameras, or a lens whose uncertainty was not kept).
        lens_centre: (2, 2) centres of distortion (camera, uv), px; lens_scale: R, px.
        free_lens_centre: the centres are parameters too (4, before the two λ).
    """

    reference_q: np.ndarray
    operators: np.ndarray
    markers: np.ndarray
    cameras: np.ndarray
    operator_basis: list[np.ndarray]
    camera_basis: np.ndarray | None
    covariance: np.ndarray
    prior_information: np.ndarray
    sigma_px: float
    n_residuals: int
    effective_parameters: float
    gauge_dims: int = 0
    joint_types: list[str] | None = None
    lens: np.ndarray | None = None
    lens_centre: np.ndarray | None = None
    lens_scale: float = 1.0
    free_lens_centre: bool = False

    def __post_init__(self):
        if self.joint_types is None and np.ndim(self.operators) == 3:
            self.joint_types = infer_joint_types(self.operators)
        self.operator_basis = [np.asarray(b, dtype=float) for b in self.operator_basis]
        if self.lens is not None:
            self.lens = np.asarray(self.lens, dtype=float)
            self.lens_centre = np.asarray(self.lens_centre, dtype=float)
        elif self.free_lens_centre:
            raise ValueError("uncertainty.free_lens_centre: needs the lens parameters (lens)")

    @property
    def n_lens(self) -> int:
        """Lens parameters at the end of the parameter vector (0, 2, or 6 with the centres)."""
        return 0 if self.lens is None else 6 if self.free_lens_centre else 2

    def lenses(self) -> LensPair | None:
        """The `camera.LensPair` of the linearisation point (None: pinhole cameras)."""
        from projkin.geometry.camera import Lens, LensPair

        if self.lens is None or self.lens_centre is None:  # both or neither (__post_init__)
            return None
        return LensPair(
            *(
                Lens(float(lam), np.asarray(e, float), float(self.lens_scale))
                for lam, e in zip(self.lens, self.lens_centre, strict=True)
            )
        )

    @property
    def n_joints(self) -> int:
        return int(self.operators.shape[0])

    @property
    def n_markers(self) -> int:
        return int(self.markers.shape[0])

    @property
    def dofs(self) -> list[int]:
        """Chart dimension of every operator (its joint kind's)."""
        assert self.joint_types is not None  # read off the operators by __post_init__
        return [KINDS[t].dof for t in self.joint_types]

    @property
    def operator_slices(self) -> list[slice]:
        """Each operator's coordinates in the parameter vector."""
        ends = np.cumsum([0] + self.dofs)
        return [slice(int(a), int(b)) for a, b in zip(ends[:-1], ends[1:], strict=True)]

    @property
    def n_params(self) -> int:
        return sum(self.dofs) + 3 * self.n_markers + (0 if self.camera_basis is None else 7) + self.n_lens

    def check(self) -> None:
        """Raise ValueError if the arrays do not fit together."""
        n, M = self.n_joints, self.n_markers
        self.joint_types = check_joint_types(self.joint_types, n)
        P = self.n_params
        if len(self.operator_basis) != n:
            raise ValueError(
                f"uncertainty.operator_basis: expected {n} chart bases (one per joint), got {len(self.operator_basis)}"
            )
        shapes: dict[str, tuple[Any, tuple[int, ...]]] = {  # anything given, checked here
            "reference_q": (self.reference_q, (n,)),
            "operators": (self.operators, (n, 4, 4)),
            "markers": (self.markers, (M, 4)),
            "cameras": (self.cameras, (2, 3, 4)),
            "covariance": (self.covariance, (P, P)),
            "prior_information": (self.prior_information, (P, P)),
        }
        for i, (b, d) in enumerate(zip(self.operator_basis, self.dofs, strict=True)):
            shapes[f"operator_basis[{i}]"] = (b, (d, 4, 4))
        if self.camera_basis is not None:
            shapes["camera_basis"] = (self.camera_basis, (7, 3, 4))
        if self.lens is not None:
            shapes["lens.lambda"] = (self.lens, (2,))
            shapes["lens.centre"] = (self.lens_centre, (2, 2))
            if not (np.isfinite(self.lens_scale) and self.lens_scale > 0):
                raise ValueError(f"uncertainty.lens.scale: expected a positive number, got {self.lens_scale!r}")
        for name, (a, shape) in shapes.items():
            if np.shape(a) != shape:
                raise ValueError(f"uncertainty.{name}: expected shape {shape}, got {np.shape(a)}")
            if not np.isfinite(a).all():
                raise ValueError(f"uncertainty.{name}: contains NaN or inf")
        if not (np.isfinite(self.sigma_px) and self.sigma_px >= 0):
            raise ValueError(f"uncertainty.sigma_px: expected a non-negative number, got {self.sigma_px!r}")


def pinv_psd(A: np.ndarray, rcond: float = EIG_RCOND) -> tuple[np.ndarray, int]:
    """Pseudo-inverse of a symmetric PSD (P, P) matrix, column-scaled first; (A⁺, dropped dims)."""
    d = np.sqrt(np.maximum(np.diag(A), 0.0))
    d[d == 0] = 1.0
    As = A / np.outer(d, d)
    w, V = np.linalg.eigh(As)
    keep = w > rcond * max(w.max(), 1e-300)
    inv = (V[:, keep] / w[keep]) @ V[:, keep].T
    return inv / np.outer(d, d), int((~keep).sum())


def fit_uncertainty(chain: ChainProblem, reference_q: np.ndarray) -> ModelUncertainty:
    """The covariance of a solved chain problem (markers free), at its current solution.

    Args:
        chain: the final bundle problem (``bundle.solve`` done, weights = the used observations).
        reference_q: (n,) the configuration the chain's ``t`` is relative to.

    Returns:
        ModelUncertainty with σ̂ from the pixel residuals.
    """
    if not chain.free_markers or sorted(chain.free_joints) != list(range(len(chain.operators))):
        raise ValueError("fit_uncertainty: needs the final problem (every joint and marker free)")
    # The data's normal matrix and squared residual accumulated over chunks of samples (memory
    # linear in a chunk, not in the samples); the prior's rows are the same in every chunk.
    x = chain.x0()
    Ad = np.zeros((chain.n_params, chain.n_params))
    rr = 0.0
    for sub in sample_chunks(chain):
        r, J = sub.evaluate(x)
        nd = sub.obs.size
        Ad += J[:nd].T @ J[:nd]
        rr += float(r[:nd] @ r[:nd])
        Jp = J[nd:]
    nq = chain.n_quadric
    A = Ad + Jp.T @ Jp
    A_inv, gauge = pinv_psd(A)
    n_res = 2 * int((chain.weights > 0).sum())
    p_eff = float(np.einsum("ij,ji->", A_inv, Ad))
    dof = n_res - p_eff
    if dof <= 0:
        raise ValueError(
            f"fit_uncertainty: {n_res} residuals cannot estimate the noise of {p_eff:.1f} effective parameters"
        )
    sigma2 = rr / dof
    # The quadric's 9 coordinates sit between the camera's and the lens's: marginalised out.
    quad = np.arange(chain.quadric_offset, chain.quadric_offset + nq)
    keep = np.setdiff1d(np.arange(chain.n_params), quad)
    cov = sigma2 * A_inv[np.ix_(keep, keep)]
    Ap = Jp.T @ Jp
    prior = Ap[np.ix_(keep, keep)]
    if nq:  # Schur complement: the prior's information on the other parameters, Q* unknown
        D_inv, _ = pinv_psd(Ap[np.ix_(quad, quad)])
        prior = prior - Ap[np.ix_(keep, quad)] @ D_inv @ Ap[np.ix_(quad, keep)]
    prior = 0.5 * (prior + prior.T)
    n = len(chain.operators)
    lens: dict[str, Any] | None = (
        None
        if chain.lens is None
        else dict(
            lens=np.array(chain.lens, float),
            lens_centre=np.array(chain.lens_centre, float),
            lens_scale=float(chain.lens_scale),
            free_lens_centre=bool(chain.free_lens_centre),
        )
    )
    return ModelUncertainty(
        reference_q=np.asarray(reference_q, dtype=float).copy(),
        operators=chain.operators.copy(),
        markers=chain.markers.copy(),
        cameras=np.asarray(chain.cameras, dtype=float).copy(),
        operator_basis=[chain.bases[i].copy() for i in range(n)],
        camera_basis=chain.camera_basis.copy() if chain.free_camera else None,
        covariance=0.5 * (cov + cov.T),
        prior_information=prior,
        sigma_px=float(np.sqrt(sigma2)),
        n_residuals=n_res,
        effective_parameters=p_eff,
        gauge_dims=gauge,
        joint_types=[k.name for k in chain.kinds],
        **(lens or {}),
    )


def _problem_at(u: ModelUncertainty, q: np.ndarray) -> ChainProblem:
    """A chain problem at configurations q (K, n) with u's linearisation point and chart bases."""
    K, n, M = len(q), u.n_joints, u.n_markers
    # The stored bases, not fresh ones: the covariance's coordinates are defined by them (an SVD
    # basis is only unique up to sign and rotation within equal singular values).
    return ChainProblem(
        t=q - u.reference_q,
        obs=np.zeros((K, 2, M, 2)),
        cameras=u.cameras.copy(),
        operators=u.operators,
        markers=u.markers,
        free_joints=list(range(n)),
        free_markers=True,
        free_camera=u.camera_basis is not None,
        joint_types=u.joint_types,
        charts=({i: u.operator_basis[i] for i in range(n)}, u.camera_basis),
    )


def prediction_jacobian(u: ModelUncertainty, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted images and their derivatives with respect to the parameters.

    Args:
        u: the model's uncertainty (linearisation point).
        q: (K, n) configurations.

    Returns:
        uv: (K, 2, M, 2) predicted pixels (camera, marker, uv).
        J: (K, 2, M, 2, P) ∂uv/∂parameters.
    """
    q = np.atleast_2d(check_q(q, u.n_joints))
    prob = _problem_at(u, q)
    r, J = prob.evaluate(prob.x0())
    K, M = len(q), u.n_markers
    uv, J = r.reshape(K, 2, M, 2), J.reshape(K, 2, M, 2, -1)
    pair = u.lenses()
    if pair is None:
        return uv, J
    return _through_lens(pair, uv, J, u.free_lens_centre)


def _through_lens(pair, uv: np.ndarray, J: np.ndarray, free_centre: bool) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole predictions uv (K, 2, M, 2) and their Jacobian J (K, 2, M, 2, P₀) carried to the
    measured images: x = e + (p − e) g(ρ²), g = 2 / (1 + s), s = √(1 − 4 λ ρ²), ρ = |p − e| / R
    (`camera.Lens.distort`). Columns: D J for the pinhole parameters (D = ∂x/∂p), then the
    centres' I − D (when free), then λ's (p − e) ∂g/∂λ = (p − e) 4 ρ² / (s (1 + s)²)."""
    K, _, M, _, P0 = J.shape
    n_extra = 6 if free_centre else 2
    x = np.empty_like(uv)
    Jx = np.zeros((K, 2, M, 2, P0 + n_extra))
    for c, lens in enumerate(pair.lenses):
        p = uv[:, c]
        D = lens.distort_jacobian(p)  # (K, M, 2, 2)
        x[:, c] = lens.distort(p)
        Jx[:, c, :, :, :P0] = D @ J[:, c]
        d = (p - lens.centre) / lens.scale
        rho2 = np.sum(d * d, axis=-1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.sqrt(1.0 - 4.0 * lens.lam * rho2)
            Jx[:, c, :, :, P0 + n_extra - 2 + c] = (p - lens.centre) * 4.0 * rho2 / (s * (1.0 + s) ** 2)
        if free_centre:
            Jx[:, c, :, :, P0 + 2 * c : P0 + 2 * c + 2] = np.eye(2) - D
    return x, Jx


def prediction_covariance(u: ModelUncertainty, q: np.ndarray, covariance: np.ndarray | None = None) -> np.ndarray:
    """(K, 2, M, 2, 2) covariance (px²) of each marker's predicted image in each camera.

    Args:
        u: the model's uncertainty.
        q: (K, n) or (n,) configurations.
        covariance: (P, P) parameter covariance to propagate (default ``u.covariance``).
    """
    _, J = prediction_jacobian(u, q)
    S = u.covariance if covariance is None else covariance
    C = np.einsum("kcmap,pr,kcmbr->kcmab", J, S, J)
    return 0.5 * (C + np.swapaxes(C, -1, -2))


def camera_prediction_covariance(u: ModelUncertainty, P: np.ndarray, q: np.ndarray, lens=None) -> np.ndarray:
    """(K, M, 2, 2) covariance (px²) of the predicted images in a camera ``P (3, 4)`` of the
    model's frame that the fit did not estimate (a camera after the first two, or one
    re-registered): the arm's part of the fit's uncertainty (operators and markers), the camera
    taken as exact, carried through its ``lens`` (a `camera.Lens`, None: pinhole)."""
    n_arm = sum(u.dofs) + 3 * u.n_markers
    _, J = camera_prediction_jacobian(u, P, q, lens)
    C = np.einsum("kmap,pr,kmbr->kmab", J, u.covariance[:n_arm, :n_arm], J)
    return 0.5 * (C + np.swapaxes(C, -1, -2))


def camera_prediction_jacobian(u: ModelUncertainty, P: np.ndarray, q: np.ndarray, lens=None):
    """Predicted images in a camera ``P (3, 4)`` the fit did not estimate (as
    `camera_prediction_covariance`) and their derivatives with respect to the arm's parameters
    (the first ``sum(u.dofs) + 3 M`` of u's: operators, markers), the camera and its ``lens``
    taken as exact: ``uv (K, M, 2)`` (pinhole points), ``J (K, M, 2, n_arm)`` (of the measured
    image, through the lens)."""
    n_arm = sum(u.dofs) + 3 * u.n_markers
    # The camera in the first slot (fixed in the fit: no parameters of its own), the arm's block.
    arm = dataclasses.replace(
        u,
        cameras=np.stack([np.asarray(P, dtype=float), u.cameras[1]]),
        camera_basis=None,
        lens=None,
        lens_centre=None,
        free_lens_centre=False,
        covariance=u.covariance[:n_arm, :n_arm],
        prior_information=u.prior_information[:n_arm, :n_arm],
    )
    uv, J = prediction_jacobian(arm, q)
    uv, J = uv[:, 0], J[:, 0]  # (K, M, 2), (K, M, 2, P)
    if lens is not None:
        J = lens.distort_jacobian(uv) @ J
    return uv, J


def prediction_rms(u: ModelUncertainty, q: np.ndarray) -> np.ndarray:
    """(K,) predicted RMS error (px) of the marker images at each configuration q (K, n):
    √(mean over cameras and markers of tr C), the Euclidean error's 1σ-equivalent."""
    C = prediction_covariance(u, q)
    return np.sqrt(np.mean(np.trace(C, axis1=-2, axis2=-1), axis=(1, 2)))


def model_prediction_covariance(model, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(left_cov, right_cov), each (K, M, 2, 2) px², of a model's predictions at q (K, n).

    Raises:
        ValueError: if the model carries no uncertainty (fitted before it was kept).
    """
    u = getattr(model, "uncertainty", None)
    if u is None:
        raise ValueError("the model has no uncertainty block; re-run calibrate (or give the trials)")
    C = prediction_covariance(u, q)
    return C[:, 0], C[:, 1]


def nees(errors: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Normalised squared errors eᵀ C⁻¹ e: errors (..., 2), cov (..., 2, 2) → (...)."""
    e = np.asarray(errors, dtype=float)
    return np.einsum("...a,...ab,...b->...", e, np.linalg.inv(cov), e)


def typical_configurations(
    reference_q: np.ndarray, lower: np.ndarray, upper: np.ndarray, n: int, rng: np.random.Generator
) -> np.ndarray:
    """(n, n_joints) configurations drawn uniformly in the box [lower, upper] (per joint)."""
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    if lower.shape != np.shape(reference_q) or upper.shape != lower.shape or np.any(upper < lower):
        raise ValueError("typical_configurations: lower and upper must be (n,) with lower <= upper")
    return rng.uniform(lower, upper, size=(int(n), lower.size))


def predicted_error(model, q: np.ndarray) -> dict:
    """Expected error of a model's predictions at configurations q (K, n) vs the truth.

    Only predictions inside both images count (what a held-out test can measure). Returns
    ``{"rms_px", "median_px", "n"}``: RMS √(mean tr C) of the Euclidean error, and the median of
    the Euclidean error (from the 2×2 covariances: sampled, fixed seed).
    """
    u = model.uncertainty
    left, right = predict_images(model, q)  # inside the images as measured (a lens bends)
    inside = np.ones(left.shape[:2], dtype=bool)
    w, h = model.image_size
    for uv in (left, right):
        inside &= (
            np.isfinite(uv).all(-1)
            & (uv[..., 0] >= 0)
            & (uv[..., 0] <= w - 1)
            & (uv[..., 1] >= 0)
            & (uv[..., 1] <= h - 1)
        )
    C = prediction_covariance(u, q)  # (K, 2, M, 2, 2)
    C = C.transpose(0, 2, 1, 3, 4)[inside]  # (N, 2, 2, 2): per camera
    C = C.reshape(-1, 2, 2)
    if not len(C):
        return {"rms_px": float("nan"), "median_px": float("nan"), "n": 0}
    rms = float(np.sqrt(np.mean(np.trace(C, axis1=1, axis2=2))))
    L = np.linalg.cholesky(C + 1e-18 * np.eye(2))
    z = np.random.default_rng(0).standard_normal((64, len(C), 2))
    med = float(np.median(np.linalg.norm(np.einsum("nab,snb->sna", L, z), axis=-1)))
    return {"rms_px": rms, "median_px": med, "n": int(len(C))}


def uncertainty_from_trials(model, trials, rigidity: float = 1000.0) -> ModelUncertainty:
    """The covariance of a model that was saved without it, from its trial data.

    The chain is rebuilt at the model (operators and markers carried to the reference
    configuration, eq 16) against the trials' observations, the model's outliers left out, and
    linearised there: no refit, so the result belongs to the model as it is.

    Args:
        model: a ProjectiveModel (its ``reference_q``, or the trials' reference when missing).
        trials: the TrialData the model was fitted to.
        rigidity: weight of the rigidity prior the model was fitted with (calibrate's default).
    """
    if trials.n_joints != model.n_joints or trials.n_markers != model.n_markers:
        raise ValueError(
            f"trials: {trials.n_joints} joints and {trials.n_markers} markers, but the "
            f"model has {model.n_joints} joints and {model.n_markers} markers"
        )
    Q = trials.infer_reference_q() if model.reference_q is None else np.asarray(model.reference_q, float)
    types = getattr(model, "joint_types", None) or None
    obs = np.stack([trials.left, trials.right], axis=1)
    weights = np.isfinite(obs).all(-1).astype(float)
    for s, m, c in model.outliers:
        if s < len(weights):
            weights[s, c, m] = 0.0
    from projkin.geometry.camera import Lens, lenses_of

    pair = lenses_of(model)
    # The lens parameters at the model's values, the centres free if estimated.
    image = Lens.for_image(model.image_size)
    free_centre = pair is not None and any(np.max(np.abs(l.centre - image.centre)) > 1e-9 for l in pair.lenses)
    chain = ChainProblem.from_model(
        model,
        trials.q,
        obs,
        Q,
        joint_types=types,
        weights=weights,
        rigidity=rigidity,
        free_camera=True,
        lenses=pair,
        free_lens_centre=free_centre,
    )
    return fit_uncertainty(chain, Q)


def typical_error(model, trials, n: int = 200, rng: np.random.Generator | None = None) -> dict:
    """Predicted held-out error of a model at typical configurations of its trials.

    ``n`` configurations drawn uniformly in the box of the trial motions' joint ranges (every
    joint within the span it was moved over), as `predicted_error` (predictions inside both
    images only). Returns its dict plus ``sigma_px`` (σ̂ of the fit).
    """
    rng = np.random.default_rng(0) if rng is None else rng
    q = typical_configurations(trials.q[0], trials.q.min(axis=0), trials.q.max(axis=0), n, rng)
    return predicted_error(model, q) | {"sigma_px": float(model.uncertainty.sigma_px)}


def sample_models(model, n: int, rng: np.random.Generator) -> list:
    """``n`` models drawn from the fit's Gaussian N(model, Σ) on the chart (operators at the
    reference, markers, the right camera), carried back to q = 0 (eq 16): for Monte-Carlo
    propagation through maps without a simple derivative (e.g. the metric upgrade)."""
    import dataclasses

    from projkin.geometry.kinematics import forward, operators_at_zero
    from projkin.geometry.rotations import chart_apply

    u = model.uncertainty
    if u is None:
        raise ValueError("the model has no uncertainty block; re-run calibrate (or give the trials)")
    nj, M = u.n_joints, u.n_markers
    w, V = np.linalg.eigh(u.covariance)
    L = V * np.sqrt(np.maximum(w, 0.0))
    slices = u.operator_slices
    out = []
    for _ in range(int(n)):
        x = L @ rng.standard_normal(len(w))
        # Ĥ(δ) = S Ĥ₀ S⁻¹ whatever the kind: only the basis (and its size) differs.
        ops_Q = np.stack([chart_apply(u.operators[i], u.operator_basis[i], x[slices[i]]) for i in range(nj)])
        off = slices[-1].stop
        markers_Q = u.markers + np.c_[x[off : off + 3 * M].reshape(M, 3), np.zeros(M)]
        cams = u.cameras.copy()
        if u.camera_basis is not None:
            cams[1] = cams[1] + np.tensordot(x[off + 3 * M : off + 3 * M + 7], u.camera_basis, axes=1)
        ops0 = operators_at_zero(ops_Q, u.reference_q, u.joint_types)
        markers0 = np.linalg.solve(forward(ops0, u.reference_q, u.joint_types), markers_Q.T).T
        extra = {}
        if u.lens is not None:  # λ (and the centres) drawn with the rest
            from projkin.geometry.camera import Lens, LensPair

            tail = x[len(x) - u.n_lens :]
            centres = u.lens_centre + (tail[:4].reshape(2, 2) if u.free_lens_centre else 0.0)
            extra["distortion"] = LensPair(
                *(Lens(float(lam), e, u.lens_scale) for lam, e in zip(u.lens + tail[-2:], centres, strict=True))
            ).to_json()
        out.append(
            dataclasses.replace(model, operators=ops0, markers=markers0, P_left=cams[0], P_right=cams[1], **extra)
        )
    return out
