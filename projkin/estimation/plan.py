"""Optimal trial design: the trial motions that make the next fit predict best (docs/method.md §11).

From a model fitted to a short first trial, choose for every joint ``K`` positions of its trial
motion (the other joints at the reference configuration, as calibrate needs them) that minimise
the predicted prediction error of the next fit over the working region:

    f = mean over region configurations r of tr(J_r (Σ_s J_sᵀ J_s + Λ_prior)⁻¹ J_rᵀ),

J the prediction Jacobians of the current model (projkin.estimation.uncertainty) at planned samples s and
region configurations r, Λ_prior the rigidity prior's information. That is A-optimality on the
prediction covariance (its mean trace, in units of σ²). The D-optimal alternative minimises the
mean log-determinant of the predicted 2×2 covariances instead (per region configuration, marker
and camera: the mean log-area of the error ellipses), which weighs every predicted point's
relative improvement alike rather than its absolute variance. Positions come from a grid over each
joint's feasible interval (within the limits, every marker predicted inside every camera's image
with a margin, the marker plate not turned edge-on or away from a camera, connected to the
reference),
keep a minimum spacing (clustered positions make the per-joint initialisation fragile), and are
chosen by coordinate exchange from the uniform design. They are written in recording order: per
joint, from the end nearer the reference to the other end.

The lens (docs/method.md §10): the next `calibrate` fits one division parameter λ per camera when
the data determine it, and λ's estimation variance is part of the next fit's prediction error. So
λ is a parameter of the design too (``PlanConfig.distortion = "auto"``): at the model's λ when the
first model kept a lens, else at λ = 0 — a first trial too short to see a lens is exactly the case
where the planned positions must determine it, which takes markers toward the image corners.

More than two cameras (docs/interface.md): the next `calibrate` refines the chain on every
camera's images, so a camera after the first two adds its images' information on the arm (its
own matrix and lens held at the model's, as `predict --covariance` takes them) and its predicted
images to the criterion; and every marker must stay inside its image too.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from projkin.estimation.uncertainty import ModelUncertainty, camera_prediction_jacobian, prediction_jacobian
from projkin.geometry.camera import camera_lens
from projkin.geometry.checks import check_q
from projkin.geometry.kinematics import predict_all_images
from projkin.model import ProjectiveModel

FORMAT_PLAN = "projkin-plan/1"
CRITERIA = ("A", "D")
DISTORTION_MODES = ("auto", "none")


@dataclass
class PlanConfig:
    """Settings of `plan_trials`.

    Attributes:
        positions: positions per joint (K ≥ 3).
        margin_px: every marker predicted at least this far inside every camera's image.
        min_plate_area: the markers' image polygon keeps at least this fraction of its signed
            area at the reference in every image (smaller: the plate turns edge-on; negative: it
            shows its back).
        min_spacing: positions of one joint keep at least this fraction of the uniform spacing
            (feasible interval / (K − 1)) apart.
        grid: candidate positions per joint (default 4 K + 1).
        region_size: configurations of the working region the error is averaged over.
        region_offset: the working region is reference ± this (radians, metres; a number or
            (n,)), cut to the feasible intervals; None: the whole box of feasible intervals.
        rounds: exchange sweeps at most.
        scan_step: radians between the feasibility checks along each joint.
        criterion: "A" (mean trace of the prediction covariance) or "D" (mean log-determinant
            of its 2×2 blocks).
        distortion: the lens model of the next fit: "auto" (calibrate's default: λ of both
            cameras are design parameters, at λ = 0 when the model has no lens), or "none"
            (`calibrate --distortion none`: pinhole cameras, the model's λ held fixed).
    """

    positions: int = 9
    margin_px: float = 20.0
    min_plate_area: float = 0.3
    min_spacing: float = 0.5
    grid: int | None = None
    region_size: int = 64
    region_offset: float | list | None = None
    rounds: int = 4
    scan_step: float = 0.01
    criterion: str = "A"
    distortion: str = "auto"

    def check(self) -> None:
        if self.criterion not in CRITERIA:
            raise ValueError(f"criterion: expected one of {', '.join(CRITERIA)}, got {self.criterion!r}")
        if self.distortion not in DISTORTION_MODES:
            raise ValueError(f"distortion: expected one of {', '.join(DISTORTION_MODES)}, got {self.distortion!r}")
        if int(self.positions) != self.positions or self.positions < 3:
            raise ValueError(f"positions: expected an integer >= 3, got {self.positions!r}")
        for name in ("margin_px", "min_plate_area", "min_spacing", "scan_step"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a non-negative number, got {v!r}")
        if self.scan_step <= 0 or self.min_spacing > 1:
            raise ValueError("scan_step must be > 0 and min_spacing at most 1")
        if self.grid is not None and (int(self.grid) != self.grid or self.grid < self.positions):
            raise ValueError(f"grid: expected an integer >= positions, got {self.grid!r}")


@dataclass
class TrialPlan:
    """Planned trial motions.

    Attributes:
        q: (S, n) configurations in recording order.
        joint: (S,) the joint moving in each sample.
        intervals: (n, 2) feasible interval of every joint (the others at the reference).
        objective: the criterion's value over the region: A, mean tr of the prediction
            covariance in units of σ²; D, mean log det of its 2×2 blocks in units of σ⁴.
        uniform_objective: the same for K uniformly spaced positions on the feasible intervals.
        predicted_rms_px: √(σ̂² objective / (2 M · 2)) with the model's σ̂: the predicted RMS
            held-out error per marker image (C cameras × M markers), if the new recording has
            the first one's noise (whatever the criterion).
        uniform_predicted_rms_px: the same for the uniform design.
        model_predicted_rms_px: the same for the given model itself (its own covariance), over
            the same region: what the plan is to improve on.
        travel: total joint travel from the reference through every sample and back (rad, m).
        reference_q: (n,) the reference configuration.
    """

    q: np.ndarray
    joint: np.ndarray
    intervals: np.ndarray
    objective: float
    uniform_objective: float
    predicted_rms_px: float
    travel: float
    reference_q: np.ndarray
    notes: list[str] = field(default_factory=list)
    criterion: str = "A"
    uniform_predicted_rms_px: float = float("nan")
    model_predicted_rms_px: float = float("nan")

    def to_json(self) -> dict:
        """The ``projkin-plan/1`` document."""
        return {
            "format": FORMAT_PLAN,
            "samples": [{"q": [float(v) for v in q], "joint": int(j)} for q, j in zip(self.q, self.joint, strict=True)],
        }


def _polygon_area(uv: np.ndarray) -> np.ndarray:
    """Signed area of the polygon of points uv (..., M, 2) in marker order (shoelace)."""
    x, y = uv[..., 0], uv[..., 1]
    return 0.5 * np.sum(x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y, axis=-1)


def feasible(
    model: ProjectiveModel,
    q: np.ndarray,
    margin_px: float = 20.0,
    min_plate_area: float = 0.3,
    reference_q: np.ndarray | None = None,
) -> np.ndarray:
    """(K,) bool: every marker predicted inside every camera's image with a margin, plate not
    edge-on to any camera (`feasible_in`, all cameras).

    Args:
        model: the projective model predicting the images.
        q: (K, n) configurations.
        margin_px: pixels from the border.
        min_plate_area: minimum ratio of the markers' signed image area to that at reference_q.
        reference_q: (n,) configuration the plate's area is compared with (model.reference_q).
    """
    return np.all(list(feasible_in(model, q, margin_px, min_plate_area, reference_q).values()), axis=0)


def feasible_in(
    model: ProjectiveModel,
    q: np.ndarray,
    margin_px: float = 20.0,
    min_plate_area: float = 0.3,
    reference_q: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Per camera of the model, by name, (K,) bool: `feasible` in that camera alone."""
    q = np.atleast_2d(check_q(q, model.n_joints))
    ref = model.reference_q if reference_q is None else reference_q
    w, h = model.image_size
    images = predict_all_images(model, q)  # as the cameras measure them (a lens bends)
    refs = predict_all_images(model, np.asarray(ref, dtype=float)[None])
    out = {}
    for name in model.camera_names:
        uv, uv_ref = images[name], refs[name]
        ok = np.ones(len(q), dtype=bool)
        inside = (
            np.isfinite(uv).all(-1)
            & (uv[..., 0] >= margin_px)
            & (uv[..., 0] <= w - 1 - margin_px)
            & (uv[..., 1] >= margin_px)
            & (uv[..., 1] <= h - 1 - margin_px)
        )
        ok &= inside.all(-1)
        if model.n_markers >= 3:
            a_ref = _polygon_area(uv_ref[0])
            with np.errstate(invalid="ignore"):
                ratio = _polygon_area(np.where(np.isfinite(uv), uv, 0.0)) / a_ref
            ok &= np.isfinite(ratio) & (ratio >= min_plate_area)
        out[name] = ok
    return out


def feasible_intervals(model: ProjectiveModel, lower: np.ndarray, upper: np.ndarray, config: PlanConfig) -> np.ndarray:
    """(n, 2) for every joint the feasible interval (`feasible`) around the reference, others fixed.

    Raises:
        ValueError: if the reference itself is infeasible or outside the limits.
    """
    Q = np.asarray(model.reference_q, dtype=float)
    if np.any(Q < lower) or np.any(Q > upper):
        bad = int(np.flatnonzero((Q < lower) | (Q > upper))[0])
        raise ValueError(
            f"joint limits: the model's reference configuration is outside them (joint {bad + 1}: "
            f"{Q[bad]:.4g} not in [{lower[bad]:.4g}, {upper[bad]:.4g}])"
        )
    at_ref = feasible_in(model, Q[None], config.margin_px, config.min_plate_area)
    if not all(ok[0] for ok in at_ref.values()):
        where = "" if len(at_ref) == 2 else f" (camera {', '.join(n for n, ok in at_ref.items() if not ok[0])})"
        raise ValueError(
            f"the model predicts a marker within {config.margin_px:g} px of an image border (or "
            f"outside){where} at its reference configuration: no trial motion can start there"
        )
    out = np.zeros((len(Q), 2))
    for i in range(len(Q)):
        n_steps = int(np.ceil((upper[i] - lower[i]) / config.scan_step)) + 1
        grid = np.unique(np.r_[np.linspace(lower[i], upper[i], min(n_steps, 20001)), Q[i]])
        qs = np.tile(Q, (grid.size, 1))
        qs[:, i] = grid
        ok = feasible(model, qs, config.margin_px, config.min_plate_area)
        k = int(np.flatnonzero(grid == Q[i])[0])
        lo = k
        while lo > 0 and ok[lo - 1]:
            lo -= 1
        hi = k
        while hi < grid.size - 1 and ok[hi + 1]:
            hi += 1
        out[i] = grid[lo], grid[hi]
    return out


def _region(
    model: ProjectiveModel, intervals: np.ndarray, size: int, config: PlanConfig, rng: np.random.Generator
) -> np.ndarray:
    """(≤ size, n) configurations of the working region: uniform in the box of the feasible
    intervals, every marker inside every image (the box shrinks about the reference if few are)."""
    Q = np.asarray(model.reference_q, dtype=float)
    lo, hi = intervals[:, 0], intervals[:, 1]
    if config.region_offset is not None:
        off = np.broadcast_to(np.asarray(config.region_offset, dtype=float), Q.shape)
        lo, hi = np.maximum(lo, Q - off), np.minimum(hi, Q + off)
    for _ in range(8):
        q = rng.uniform(lo, hi, size=(40 * size, len(Q)))
        ok = feasible(model, q, 0.0, config.min_plate_area)
        if ok.sum() >= size // 2:
            return q[ok][:size]
        lo, hi = Q + 0.7 * (lo - Q), Q + 0.7 * (hi - Q)
    return q[ok][:size] if ok.any() else Q[None]


def design_uncertainty(model: ProjectiveModel, distortion: str = "auto") -> ModelUncertainty:
    """The model's uncertainty with the parameters the next fit estimates (`PlanConfig.distortion`).

    "auto" on a model without a lens in its uncertainty: λ of both cameras appended as parameters
    without information of their own — at 0 (the image centre, R the half-diagonal) for pinhole
    cameras, else at the model's lens (the model's covariance is 0 there: it held λ fixed); their
    information comes from the planned samples.
    "none": the lens parameters dropped (held at the model's values, the marginal covariance of
    the rest).
    """
    from dataclasses import replace

    from projkin.geometry.camera import LensPair, lenses_of

    u = model.uncertainty
    if distortion == "none" and u.lens is not None:
        n = u.n_params - u.n_lens
        return replace(
            u,
            lens=None,
            lens_centre=None,
            free_lens_centre=False,
            covariance=u.covariance[:n, :n],
            prior_information=u.prior_information[:n, :n],
        )
    if distortion == "auto" and u.lens is None:
        # At the model's own lens when it has one (a block written before the lens joined it).
        pair = lenses_of(model) or LensPair.pinhole(model.image_size)
        P = u.n_params + 2
        pad = np.zeros((P, P))
        cov, prior = pad.copy(), pad.copy()
        cov[:-2, :-2], prior[:-2, :-2] = u.covariance, u.prior_information
        return replace(
            u,
            lens=np.array([l.lam for l in pair.lenses]),
            lens_centre=np.stack([l.centre for l in pair.lenses]),
            lens_scale=pair.left.scale,
            covariance=cov,
            prior_information=prior,
        )
    return u


def _sample_rows(u: ModelUncertainty, q: np.ndarray, more: tuple = ()) -> np.ndarray:
    """(K, R, P) Jacobian rows of the predicted images (C cameras × M markers × uv) at q: the
    first two cameras', then those of each camera ``(P (3, 4), lens or None)`` of ``more`` (the
    cameras after the first two: on the arm's parameters only, the camera held as it is)."""
    _, J = prediction_jacobian(u, q)
    rows = [J.reshape(len(q), -1, J.shape[-1])]
    for P, lens in more:
        _, Jc = camera_prediction_jacobian(u, P, q, lens)  # (K, M, 2, n_arm)
        R = np.zeros((len(q), Jc.shape[1] * 2, J.shape[-1]))
        R[..., : Jc.shape[-1]] = Jc.reshape(len(q), -1, Jc.shape[-1])
        rows.append(R)
    return np.concatenate(rows, axis=1)


def _objective(Lam: np.ndarray, W: np.ndarray) -> float:
    """A: tr(Λ⁻¹ W), W the region's mean JᵀJ (the mean trace of the prediction covariance)."""
    try:
        return float(np.trace(np.linalg.solve(Lam, W)))
    except np.linalg.LinAlgError:
        return float("inf")


def _logdet2(C: np.ndarray) -> np.ndarray:
    """log det of 2×2 blocks C (..., 2, 2) (inf where not positive)."""
    d = C[..., 0, 0] * C[..., 1, 1] - C[..., 0, 1] * C[..., 1, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(d > 0, np.log(np.where(d > 0, d, 1.0)), np.inf)


def _d_objective(Lam: np.ndarray, Jb: np.ndarray) -> float:
    """D: mean log det(J_b Λ⁻¹ J_bᵀ) over the region's 2-row blocks Jb (B, 2, P)."""
    try:
        S = np.linalg.inv(Lam)
    except np.linalg.LinAlgError:
        return float("inf")
    return float(np.mean(_logdet2((Jb @ S) @ Jb.transpose(0, 2, 1))))


def _d_gains(S: np.ndarray, R: np.ndarray, Jb: np.ndarray) -> np.ndarray:
    """(G,) D objective after adding each candidate's rows R (G, r, P) to the information S⁻¹.

    Woodbury: (S⁻¹ + RᵀR)⁻¹ = S − S Rᵀ (I + R S Rᵀ)⁻¹ R S, so every block's covariance is
    C_b − U_b (I + A)⁻¹ U_bᵀ with U_b = J_b S Rᵀ (B, 2, r): no (P, P) solve per candidate.
    """
    B, _, P = Jb.shape
    G, r, _ = R.shape
    JS = Jb @ S  # (B, 2, P)
    C0 = JS @ Jb.transpose(0, 2, 1)  # (B, 2, 2)
    A = (R @ S) @ R.transpose(0, 2, 1)  # (G, r, r)
    inv = np.linalg.inv(np.eye(r) + A)
    U = (JS.reshape(-1, P) @ R.reshape(-1, P).T).reshape(2 * B, G, r).transpose(1, 0, 2)  # (G, 2B, r)
    V = (U @ inv).reshape(G, B, 2, r)
    C = C0[None] - np.einsum("gbar,gbcr->gbac", V, U.reshape(G, B, 2, r), optimize=True)
    return np.mean(_logdet2(C), axis=1)


def _spread_ok(values: np.ndarray, x: float, gap: float) -> bool:
    return bool(np.all(np.abs(values - x) >= gap - 1e-12))


def recording_order(q: np.ndarray, joint: np.ndarray, reference_q: np.ndarray) -> np.ndarray:
    """Indices of samples (S,) in recording order: joints in turn, each swept from the end
    nearer the reference to the other end (one pass, no back-tracking)."""
    order = []
    for i in dict.fromkeys(joint.tolist()):
        rows = np.flatnonzero(joint == i)
        rows = rows[np.argsort(q[rows, i])]
        if abs(q[rows[-1], i] - reference_q[i]) < abs(q[rows[0], i] - reference_q[i]):
            rows = rows[::-1]
        order.extend(rows.tolist())
    return np.array(order, dtype=int)


def joint_travel(q: np.ndarray, reference_q: np.ndarray) -> float:
    """Σ |Δq| (all joints) from the reference through the samples (S, n) in order and back."""
    path = np.vstack([reference_q, q, reference_q])
    return float(np.abs(np.diff(path, axis=0)).sum())


def plan_trials(
    model: ProjectiveModel, lower, upper, config: PlanConfig | None = None, rng: np.random.Generator | None = None
) -> TrialPlan:
    """The trial motions (K positions per joint) that minimise the next fit's prediction error.

    Args:
        model: a model with its uncertainty (``model.uncertainty``) and ``reference_q``.
        lower, upper: (n,) joint limits.
        config: settings (defaults of PlanConfig).
        rng: generator of the working region's configurations (default seed 0: repeatable).

    Returns:
        TrialPlan in recording order.
    """
    config = PlanConfig() if config is None else config
    config.check()
    rng = np.random.default_rng(0) if rng is None else rng
    if model.uncertainty is None:
        raise ValueError("the model has no uncertainty block; calibrate again (or give its trials)")
    u = design_uncertainty(model, config.distortion)
    if model.reference_q is None:
        raise ValueError("the model has no reference_q (the configuration its trial motions started from)")
    n = model.n_joints
    lower = np.asarray(lower, dtype=float)
    upper = np.asarray(upper, dtype=float)
    if lower.shape != (n,) or upper.shape != (n,):
        raise ValueError(f"joint limits: expected {n} lower and {n} upper values")
    if np.any(~np.isfinite(lower)) or np.any(~np.isfinite(upper)) or np.any(lower >= upper):
        raise ValueError("joint limits: every lower limit must be finite and below its upper limit")
    K = int(config.positions)
    G = int(config.grid) if config.grid is not None else 4 * K + 1
    Q = np.asarray(model.reference_q, dtype=float)
    intervals = feasible_intervals(model, lower, upper, config)
    notes = []
    if u.lens is not None and model.uncertainty.lens is None and model.distortion is None:
        notes.append(
            "the model has no lens: planned with both cameras' lens parameters free at λ = 0 "
            "(positions that also determine a lens; `--distortion none` plans for pinhole cameras)"
        )
    width = intervals[:, 1] - intervals[:, 0]
    for i in np.flatnonzero(width < 0.2).tolist():
        notes.append(
            f"joint {i + 1}: only {width[i]:.3g} of travel keeps every marker in view; its operator "
            "will be weakly determined"
        )
    if np.any(width <= 0):
        raise ValueError(
            f"joint {int(np.flatnonzero(width <= 0)[0]) + 1}: cannot move at all without a marker "
            "leaving an image (or the plate turning edge-on)"
        )

    # Candidates per joint and their Jacobian rows (every camera's images).
    more = tuple((model.camera(c), camera_lens(model, c)) for c in model.camera_names[2:])
    cand_q, cand_rows = [], []
    for i in range(n):
        values = np.linspace(intervals[i, 0], intervals[i, 1], G)
        qs = np.tile(Q, (G, 1))
        qs[:, i] = values
        cand_q.append(values)
        cand_rows.append(_sample_rows(u, qs, more))
    region = _region(model, intervals, config.region_size, config, rng)
    Jr = _sample_rows(u, region, more)
    W = np.einsum("krp,krs->ps", Jr, Jr) / len(region)
    Jb = Jr.reshape(-1, 2, Jr.shape[-1])  # (region × camera × marker, uv, P)
    prior = u.prior_information
    d_opt = config.criterion == "D"

    def criterion(L):
        return _d_objective(L, Jb) if d_opt else _objective(L, W)

    # Start: K uniformly spaced grid positions per joint (the uniform design on the intervals).
    chosen = [list(np.round(np.linspace(0, G - 1, K)).astype(int)) for _ in range(n)]

    def information(ch):
        Lam = prior.copy()
        for i in range(n):
            R = cand_rows[i][ch[i]]
            Lam += np.einsum("krp,krs->ps", R, R)
        return Lam

    Lam = information(chosen)
    uniform_obj = criterion(Lam)
    uniform_a = _objective(Lam, W)
    best_obj = uniform_obj
    for _ in range(config.rounds):
        improved = False
        for i in range(n):
            gap = config.min_spacing * width[i] / (K - 1)
            for slot in range(K):
                old = chosen[i][slot]
                R_old = cand_rows[i][old]
                Lam_minus = Lam - np.einsum("rp,rs->ps", R_old, R_old)
                others = np.array([cand_q[i][c] for k, c in enumerate(chosen[i]) if k != slot])
                try:
                    S = np.linalg.inv(Lam_minus)
                except np.linalg.LinAlgError:
                    continue
                R = cand_rows[i]  # (G, r, P)
                if d_opt:
                    gain = -_d_gains(S, R, Jb)  # minus the objective with each candidate
                else:
                    B = S @ W @ S
                    A = (R @ S) @ R.transpose(0, 2, 1)  # (G, r, r)
                    D = (R @ B) @ R.transpose(0, 2, 1)
                    eye = np.eye(A.shape[1])
                    gain = np.trace(np.linalg.solve(eye + A, D), axis1=1, axis2=2)
                # f(minus) - gain = f(with candidate): pick the largest admissible gain.
                for c in np.argsort(-gain):
                    if c != old and c in chosen[i]:
                        continue
                    if not _spread_ok(others, cand_q[i][c], gap):
                        continue
                    break
                else:
                    continue
                if c == old:
                    continue
                Lam_new = Lam_minus + np.einsum("rp,rs->ps", R[c], R[c])
                obj = criterion(Lam_new)
                if obj < best_obj - 1e-9 * abs(best_obj):
                    chosen[i][slot] = int(c)
                    Lam, best_obj, improved = Lam_new, obj, True
        if not improved:
            break

    q_list, j_list = [], []
    for i in range(n):
        for c in sorted(chosen[i]):
            qv = Q.copy()
            qv[i] = cand_q[i][c]
            q_list.append(qv)
            j_list.append(i)
    q_all, joint = np.array(q_list), np.array(j_list, dtype=int)
    order = recording_order(q_all, joint, Q)
    q_all, joint = q_all[order], joint[order]
    rms = float(u.sigma_px * np.sqrt(_objective(Lam, W) / Jr.shape[1]))
    return TrialPlan(
        q=q_all,
        joint=joint,
        intervals=intervals,
        objective=best_obj,
        uniform_objective=uniform_obj,
        predicted_rms_px=rms,
        travel=joint_travel(q_all, Q),
        reference_q=Q,
        notes=notes,
        criterion=config.criterion,
        uniform_predicted_rms_px=float(u.sigma_px * np.sqrt(uniform_a / Jr.shape[1])),
        model_predicted_rms_px=float(
            np.sqrt(np.einsum("krp,pq,krq->", Jr, u.covariance, Jr, optimize=True) / Jr[..., 0].size)
        ),
    )


def plan_from_json(obj, n_joints: int, where: str = "plan") -> tuple[np.ndarray, np.ndarray]:
    """(q (S, n), joint (S,)) from a decoded ``projkin-plan/1`` document."""
    if not isinstance(obj, dict) or obj.get("format") != FORMAT_PLAN:
        raise ValueError(f'{where}: format: expected "{FORMAT_PLAN}"')
    samples = obj.get("samples")
    if not isinstance(samples, list) or not samples:
        raise ValueError(f"{where}: samples: expected a non-empty list")
    q = np.empty((len(samples), n_joints))
    joint = np.empty(len(samples), dtype=int)
    for k, s in enumerate(samples):
        if not isinstance(s, dict) or not isinstance(s.get("q"), list) or len(s["q"]) != n_joints:
            raise ValueError(f'{where}: samples[{k}]: expected {{"q": [{n_joints} numbers], "joint": i}}')
        q[k] = np.asarray(s["q"], dtype=float)
        j = s.get("joint")
        if not isinstance(j, int) or not 0 <= j < n_joints:
            raise ValueError(f"{where}: samples[{k}].joint: expected a joint index in [0, {n_joints})")
        joint[k] = j
    return q, joint
