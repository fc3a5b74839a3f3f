"""The lens stage (docs/method.md §10): is there a lens?

On a pinhole fit's inliers the division model is fitted with the chain; a likelihood-ratio test
(barrel: a χ̄² threshold; pincushion held to a tenth of its level) keeps it or not, the evidence is
reported either way, and the centres of distortion are freed when the images determine them."""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace

import numpy as np

from projkin.estimation.bundle import NOISE_FLOOR_CHI2, ChainProblem, solve
from projkin.estimation.chunked import POLISH_DAMPING
from projkin.estimation.common import FIT_SAMPLES, fit_sample_limit, observations, on_observations, rms, spread_samples
from projkin.estimation.passes import (
    EXCESS_PREFIX,
    FREE_CAMERA,
    MIN_NOISE_PX,
    RIGIDITY,
    ProgressFn,
    reject_and_polish,
    residual_excess_warning,
)
from projkin.estimation.uncertainty import fit_uncertainty
from projkin.geometry.kinematics import forward, operators_at_zero
from projkin.model import ProjectiveModel
from projkin.trials import TrialData


def model_cost(model: ProjectiveModel, trials: TrialData, epipolar: tuple[float, int]) -> float:
    """MSAC score of a model over every trial observation: squared errors, each capped at the
    outlier threshold a noise of σ̂ (the stereo pairs') sets (5 √2 σ̂)."""
    from projkin.geometry.kinematics import predict_images

    obs = observations(trials)
    err = np.linalg.norm(np.stack(predict_images(model, trials.q), axis=1) - obs, axis=-1)
    cap = 5.0 * np.sqrt(2.0) * max(epipolar[0], MIN_NOISE_PX)
    return float(np.sum(np.minimum(np.nan_to_num(err, nan=cap), cap)[np.isfinite(obs).all(-1)] ** 2))


def with_lens(
    pinhole: ProjectiveModel,
    epipolar: tuple[float, int],
    trials: TrialData,
    distortion: str,
    report: ProgressFn,
    kwargs: dict,
    span: tuple[float, float],
) -> ProjectiveModel:
    """`calibrate`'s lens stage on a pinhole fit: the lens fitted on its inliers, tested, and (if
    kept or asked for) every observation judged again with it; progress reported within span."""
    from projkin.geometry import camera

    report("lens: the distortion fitted with the chain", span[0])
    obs = observations(trials)
    seen = np.isfinite(obs).all(-1)
    inliers = seen.copy()
    for s_, m_, c_ in pinhole.outliers:
        inliers[s_, c_, m_] = False
    rigidity = kwargs.get("rigidity", RIGIDITY)
    outlier_sigmas = kwargs.get("outlier_sigmas", 5.0)
    # Many samples: the lens is fitted and tested on an evenly spread subset (as the passes are),
    # then polished with every sample when kept.
    part, rows = spread_samples(trials, fit_sample_limit(FIT_SAMPLES, trials.n_markers))
    part_obs, part_in = (obs, inliers) if rows is None else (obs[rows], inliers[rows])
    fixed = _chain_of(pinhole, part, part_obs, part_in, rigidity)  # the pinhole fit, on the same inliers
    if rows is not None:
        # The likelihood ratio compares two optima on the same data: the pinhole fit, polished
        # on every sample, is not the subset's (the lens chain would gain its ~p degrees of
        # freedom of refitting, and keep a lens where there is none).
        solve(fixed, loss="linear", max_nfev=20, rounds=1)
    lens_fit = _lens_on_inliers(pinhole, part, part_obs, part_in, rigidity)
    if lens_fit is None:
        pinhole.warnings.append("lens: the distortion could not be fitted (the lens chain diverged): pinhole cameras")
        return pinhole
    evidence = lens_evidence(fixed, lens_fit, part_in, trials.image_size)
    if distortion == "auto" and not evidence.supported():
        weak = evidence.supported(WEAK_LENS_SIGNIFICANCE)
        if weak or evidence.undetermined():
            pinhole.warnings.append(evidence.warning(weak))
        return pinhole
    # Every observation is judged again with the lens model (and once more if λ moved).
    report("lens: every observation judged again with the lens model", span[1])
    chain = on_observations(lens_fit, part_obs)
    assert chain.lens is not None  # a lens chain
    lam0 = chain.lens.copy()
    reject_and_polish(chain, outlier_sigmas)
    if np.max(np.abs(chain.lens - lam0)) > 1e-3:
        reject_and_polish(chain, outlier_sigmas)
    chain = _with_lens_centres(chain)
    if rows is not None:  # the lens model chosen on the subset: every sample judged and polished once
        chain = on_observations(chain, obs, t=trials.q - trials.infer_reference_q())
        reject_and_polish(chain, outlier_sigmas, POLISH_DAMPING)
    assert chain.lens is not None and chain.lens_centre is not None  # a lens chain
    implausible = _implausible_lens(chain.lens)
    if implausible:
        pinhole.warnings.append(implausible)
        return pinhole
    used = chain.weights > 0
    out = _with_chain(pinhole, chain, trials)
    err = chain.observation_errors()  # measured pixels: the residual is in distorted images
    rejected = np.isfinite(err) & ~used
    out.outliers = [[int(s_), int(m_), int(c_)] for s_, c_, m_ in zip(*np.nonzero(rejected), strict=True)]
    out.n_outliers = len(out.outliers)
    out.n_observations = int(used.sum())
    out.warnings = [w for w in out.warnings if "rejected as outliers" not in w]
    if rejected.any():
        out.warnings.append(f"{int(rejected.sum())} observations rejected as outliers (with the lens model)")
    out.residual_rms_px = rms(err, used)
    out.warnings = [w for w in out.warnings if not w.startswith(EXCESS_PREFIX)]  # the pinhole fit's
    excess = residual_excess_warning(out.residual_rms_px, *epipolar)
    if excess:
        out.warnings.append(excess)
    out.per_joint_rms_px = [rms(err[trials.joint == i], used[trials.joint == i]) for i in range(trials.n_joints)]
    for jr, v in zip(out.joints, out.per_joint_rms_px, strict=True):
        jr.rms_free_px = v
    # The final lens chain's covariance (docs/method.md §11): λ (and the centres, when estimated)
    # are parameters of it like the operators, markers and right camera.
    out.warnings = [w for w in out.warnings if not w.startswith("no uncertainty estimate")]
    try:
        out.uncertainty = fit_uncertainty(chain, trials.infer_reference_q())
    except Exception as exc:  # an optional extra: it must never cost the user the fit itself
        out.uncertainty = None
        out.warnings.append(f"no uncertainty estimate: {type(exc).__name__}: {exc}")
    base = camera.LensPair.pinhole(trials.image_size)
    out.distortion = camera.LensPair(
        *(
            camera.Lens(float(lam), np.array(e, float), b.scale)
            for lam, e, b in zip(chain.lens, chain.lens_centre, base.lenses, strict=True)
        )
    ).to_json()
    return out


#: No real lens bends pincushion-wise (λ > 0) this strongly: OpenCV k1 = −0.2 on 1024 × 768
#: images fits λ of −0.03…−0.09 (benchmarks/generality.py), so λ = 0.3 is k1 ≈ +1; a fit beyond
#: it absorbed a misfit of the kinematics. Beyond `camera.MAX_ABS_LAMBDA` either way a model
#: file would not load.
MAX_PINCUSHION_LAMBDA = 0.3


def _implausible_lens(lam: np.ndarray) -> str | None:
    """The warning for fitted λ (2,) that no real lens has (then the fit stays pinhole), or None."""
    from projkin.geometry.camera import MAX_ABS_LAMBDA

    lam = np.asarray(lam, dtype=float)
    if np.isfinite(lam).all() and np.max(np.abs(lam)) <= MAX_ABS_LAMBDA and np.max(lam) <= MAX_PINCUSHION_LAMBDA:
        return None
    return (
        f"lens: the fit ran to lambda {lam[0]:.3g} / {lam[1]:.3g} (left / right), which no real lens has: "
        "it absorbed a misfit of the kinematics, not a lens; fitted with pinhole cameras"
    )


LENS_SIGNIFICANCE = 0.01  # false-alarm rate of the (barrel) lens test on pinhole cameras
WEAK_LENS_SIGNIFICANCE = 0.05  # beyond this (and short of the test) the model warns
PINCUSHION_FRACTION = 0.1  # λ > 0 (pincushion) is kept at a tenth of the barrel test's level


def lens_statistic(e_pinhole: np.ndarray, e_lens: np.ndarray, n_params: int) -> float:
    """The likelihood-ratio statistic (SSE_pinhole − SSE_lens) / σ̂² of the two lens parameters.

    Args:
        e_pinhole, e_lens: (N,) pixel errors of the same N observations (two coordinates
            each) under the pinhole fit and under the fit with the lens parameters free.
        n_params: parameters of the lens fit (for the noise estimate σ̂² = SSE_lens / (2N − p),
            at least ``MIN_NOISE_PX``²).

    It is χ²(2)-distributed when the cameras are pinhole (`lens_threshold`).
    """
    e_pinhole, e_lens = np.asarray(e_pinhole, float), np.asarray(e_lens, float)
    if e_pinhole.shape != e_lens.shape or e_lens.ndim != 1:
        raise ValueError("e_pinhole and e_lens: expected the errors (N,) of the same observations")
    sse0, sse1 = float(np.sum(e_pinhole**2)), float(np.sum(e_lens**2))
    # σ̂ no smaller than any detector's noise: on exact (synthetic) data σ̂ → 0, and rounding
    # errors would look significant.
    return (sse0 - sse1) / max(sse1 / max(2 * len(e_lens) - n_params, 1), MIN_NOISE_PX**2)


UNSEEN_LENS_LAMBDA = 0.05  # a lens this strong (a typical webcam's) should not pass unseen


@dataclass
class LensEvidence:
    """What the trial motions say about the lens (docs/method.md §10), per camera (left, right).

    Attributes:
        statistic: the likelihood-ratio statistic of the two λ (`lens_statistic`).
        lam: (2,) the fitted λ; lam_se: (2,) their standard errors (the lens fit's Gauss–Newton
            covariance, the chain's other parameters free).
        reach: (2,) how far out the trial markers reach: the largest distance from the image
            centre in half-diagonals (1: a corner).
        scale_px: the half-diagonal R (px).
        lam_cov: (2, 2) the covariance of λ (None: diagonal, from lam_se).
    """

    statistic: float
    lam: np.ndarray
    lam_se: np.ndarray
    reach: np.ndarray
    scale_px: float
    lam_cov: np.ndarray | None = None

    def covariance(self) -> np.ndarray:
        """(2, 2) the covariance of λ."""
        return np.diag(self.lam_se**2) if self.lam_cov is None else self.lam_cov

    @property
    def correlation(self) -> float:
        """The correlation of the two λ."""
        C = self.covariance()
        d = np.sqrt(C[0, 0] * C[1, 1])
        return float(C[0, 1] / d) if np.isfinite(d) and d > 0 else 0.0

    def supported(self, significance: float = LENS_SIGNIFICANCE) -> bool:
        """Whether the data support a lens model: the one-sided test of barrel lenses
        (`barrel_statistic` > `barrel_threshold`; real webcams' lenses bend barrel-wise, k1 < 0),
        or the two-sided one (χ²(2)) at a tenth of the level for λ > 0. On pinhole cameras it
        keeps a lens in at most 1.1 · significance of the fits."""
        return self.barrel_statistic() > barrel_threshold(
            significance, self.correlation
        ) or self.statistic > lens_threshold(PINCUSHION_FRACTION * significance)

    def barrel_statistic(self) -> float:
        """The likelihood-ratio statistic of barrel lenses (λ ≤ 0 in both cameras) against
        pinhole ones: `statistic` less the quadratic (Gauss–Newton) distance from λ̂ to the
        nearest barrel λ; equal to `statistic` when both λ̂ ≤ 0."""
        return max(self.statistic - _orthant_distance(self.lam, self.covariance()), 0.0)

    def unseen_lambda(self, significance: float = LENS_SIGNIFICANCE) -> np.ndarray:
        """(2,) |λ| a barrel lens may have and still, typically, pass the test unseen: √threshold · se."""
        return np.sqrt(barrel_threshold(significance, self.correlation)) * self.lam_se

    def undetermined(self) -> bool:
        """Whether a lens as strong as UNSEEN_LENS_LAMBDA could pass unseen in either camera."""
        return bool(np.max(self.unseen_lambda()) > UNSEEN_LENS_LAMBDA)

    def warning(self, weak: bool) -> str:
        """The model's warning when the lens was not kept: how weak the evidence is and why."""
        bend = self.unseen_lambda() * self.scale_px  # ≈ the shift of an image corner, px
        reach = " / ".join(f"{100 * r:.0f} %" for r in self.reach)
        if not weak:
            head = "lens: not determined by these trials"
        elif self.barrel_statistic() > barrel_threshold(WEAK_LENS_SIGNIFICANCE, self.correlation):
            head = (
                f"lens: weak sign of distortion (likelihood ratio {self.barrel_statistic():.1f}, "
                f"{barrel_threshold(correlation=self.correlation):.1f} needed)"
            )
        else:  # only the two-sided statistic: λ̂ > 0, which real lenses rarely are
            head = (
                f"lens: weak sign of pincushion distortion (λ > 0, likelihood ratio {self.statistic:.1f}, "
                f"{lens_threshold(PINCUSHION_FRACTION * LENS_SIGNIFICANCE):.1f} needed; real lenses "
                "rarely bend that way: it may be a misfit of the kinematics instead)"
            )
        return (
            f"{head}: fitted with pinhole cameras; the trial markers reach {reach} of the way to the "
            f"image corners (left / right), and a lens that shifts the corners by up to "
            f"{' / '.join(f'{b:.0f}' for b in bend)} px could pass unseen — to tell, record trial "
            "motions that reach further out: `projkin plan MODEL.json --joint-limits LIMITS.json -o "
            "PLAN.json` plans them from this model (each joint over the widest span that keeps the "
            "markers in view, toward the image corners, the lens weighed), then calibrate those trials; "
            "`--distortion division` fits the lens anyway (at a cost in accuracy when the lenses are "
            "pinhole)"
        )


# The lens centres are estimated when the statistic of their 4 coordinates passes χ²(4) at
# CENTRE_SIGNIFICANCE and their standard errors are below CENTRE_MAX_SE half-diagonals. The
# division model's mismatch to a real lens (OpenCV's polynomial on non-square pixels) pulls on e
# too: centred lenses scored 9.8 (kinova) and 15.2 (bravo7; e moved 2.5 se, λ 1.7×, held-out 1.7×)
# against 26–77 for centres 100 px off, so the level is a tenth of the lens test's.
CENTRE_SIGNIFICANCE = 0.001
CENTRE_MAX_SE = 0.05


def _tail_covariance(chain: ChainProblem, k: int, sigma2: float) -> np.ndarray | None:
    """(k, k) covariance of the chain's last k parameters, the others free: σ̂² times the inverse
    of the Schur complement of the Gauss–Newton normal matrix (pinv: the chain's charts may
    leave a near-gauge direction). None when singular."""
    from projkin.estimation.chunked import normal_equations

    _, A, _ = normal_equations(chain, chain.x0(), "linear", 1.0, True)
    p = chain.n_params - k
    S_ = A[p:, p:] - A[p:, :p] @ np.linalg.pinv(A[:p, :p], rcond=1e-12) @ A[:p, p:]
    try:
        return np.linalg.inv(S_) * sigma2
    except np.linalg.LinAlgError:
        return None


def _with_lens_centres(chain: ChainProblem) -> ChainProblem:
    """The lens chain with both cameras' centres of distortion free, when the data determine
    them: the likelihood-ratio statistic of the 4 centre coordinates passes χ²(4) at
    CENTRE_SIGNIFICANCE (18.5 at 0.1 %) and their standard errors are below CENTRE_MAX_SE half-diagonals
    (docs/method.md §10). Else the chain as it was (centres at the image centre)."""
    from scipy.stats import chi2

    used = chain.weights > 0
    free = replace(chain, free_joints=list(chain.free_joints), weights=chain.weights.copy(), free_lens_centre=True)
    # The test needs the statistic to ~0.1, not the optimum (as the lens test, `_lens_on_inliers`):
    # one round of 20 evaluations; a kept centre is then solved to the noise floor.
    solve(free, loss="linear", max_nfev=20, rounds=1)
    e0, e1 = chain.observation_errors()[used], free.observation_errors()[used]
    if not np.isfinite(e1).all():
        return chain
    statistic = lens_statistic(e0, e1, free.n_params)
    sigma2 = max(float(np.sum(e1**2)) / max(2 * len(e1) - free.n_params, 1), MIN_NOISE_PX**2)
    cov = _tail_covariance(free, 6, sigma2)
    se = np.full(4, np.inf) if cov is None else np.sqrt(np.maximum(np.diag(cov)[:4], 0.0))
    if statistic <= chi2.isf(CENTRE_SIGNIFICANCE, 4) or np.max(se) >= CENTRE_MAX_SE * chain.lens_scale:
        return chain
    solve(free, loss="linear", max_nfev=50, noise_floor=NOISE_FLOOR_CHI2)
    return free


def lens_evidence(pinhole: ChainProblem, lens_fit: ChainProblem, inliers: np.ndarray, image_size) -> LensEvidence:
    """The lens test's evidence: statistic, λ ± se, and how far out the inliers reach.

    Args:
        pinhole, lens_fit: the same chain on the same observations, with pinhole cameras and
            with λ fitted (`ChainProblem` with ``lens``).
        inliers: (S, 2, M) the observations both were fitted to.
    """
    e0, e1 = pinhole.observation_errors()[inliers], lens_fit.observation_errors()[inliers]
    statistic = lens_statistic(e0, e1, lens_fit.n_params)
    sigma2 = max(float(np.sum(e1**2)) / max(2 * len(e1) - lens_fit.n_params, 1), MIN_NOISE_PX**2)
    cov = _tail_covariance(lens_fit, 2, sigma2)  # the λ block, the other parameters free
    se = np.full(2, np.inf) if cov is None else np.sqrt(np.maximum(np.diag(cov), 0.0))
    w, h = image_size
    centre, scale = np.array([(w - 1) / 2.0, (h - 1) / 2.0]), float(np.hypot(w, h) / 2.0)
    obs = lens_fit.obs
    reach = np.array(
        [np.max(np.linalg.norm(obs[:, c][inliers[:, c]] - centre, axis=-1), initial=0.0) / scale for c in range(2)]
    )
    return LensEvidence(float(statistic), np.array(lens_fit.lens, float), se, reach, scale, cov)


def _orthant_distance(lam: np.ndarray, cov: np.ndarray) -> float:
    """min over λ ≤ 0 of (λ − lam)ᵀ cov⁻¹ (λ − lam), lam (2,): the best of the four active sets
    (a convex quadratic on the quadrant; its minimiser is one of them)."""
    lam = np.asarray(lam, float)
    if np.all(lam <= 0):
        return 0.0
    try:
        P = np.linalg.inv(cov)
    except np.linalg.LinAlgError:
        return float("inf")
    best = float(lam @ P @ lam)  # both at 0
    for k in range(2):
        j = 1 - k  # λ_k = 0, λ_j free: d_j = −P_jk d_k / P_jj
        d = np.zeros(2)
        d[k] = -lam[k]
        d[j] = -P[j, k] * d[k] / P[j, j]
        if lam[j] + d[j] <= 0:
            best = min(best, float(d @ P @ d))
    return best


def barrel_threshold(significance: float = LENS_SIGNIFICANCE, correlation: float = 0.0) -> float:
    """The quantile of the one-sided (λ ≤ 0) statistic on pinhole cameras: a χ̄² mixture,
    ½ χ²(1) + w χ²(2) (+ a point mass at 0), w = ¼ + asin(ρ) / 2π for λ's correlation ρ
    (7.3 at 1 % for ρ = 0, against χ²(2)'s 9.2)."""
    from scipy.optimize import brentq
    from scipy.special import erfc

    if not 0 < significance < 1:
        raise ValueError(f"significance: expected a number in (0, 1), got {significance!r}")
    w2 = 0.25 + np.arcsin(np.clip(correlation, -1.0, 1.0)) / (2 * np.pi)

    def tail(c):
        return 0.5 * erfc(np.sqrt(c / 2)) + w2 * np.exp(-c / 2) - significance

    return float(brentq(tail, 1e-9, 100.0))


def lens_threshold(significance: float = LENS_SIGNIFICANCE) -> float:
    """The χ²(2) quantile 2 ln(1 / significance) (9.2 at 1 %): its survival function is exp(−x / 2)."""
    if not 0 < significance < 1:
        raise ValueError(f"significance: expected a number in (0, 1), got {significance!r}")
    return 2.0 * np.log(1.0 / significance)


def lens_is_supported(
    e_pinhole: np.ndarray, e_lens: np.ndarray, n_params: int, significance: float = LENS_SIGNIFICANCE
) -> bool:
    """Whether the two lens parameters explain the same inliers significantly better: the
    likelihood-ratio test (`lens_statistic` > `lens_threshold`).

    A fixed level rather than one growing with the data (BIC): trial motions often cover a small
    part of the image, where a homography absorbs most of a lens's bending, yet configurations
    beyond them still show it. Measured on such rigs (UR3-sized plates), the test cannot always
    tell a k1 = −0.2 lens from a pinhole one: then the model warns (`calibrate`).
    """
    threshold = lens_threshold(significance)
    return lens_statistic(e_pinhole, e_lens, n_params) > threshold


def _lens_on_inliers(
    pinhole: ProjectiveModel, trials: TrialData, obs: np.ndarray, inliers: np.ndarray, rigidity: float
) -> ChainProblem | None:
    """The pinhole fit's chain with the lens parameters free, solved on its inliers only.

    From λ = 0: started at the pinhole fit, the solve found the same λ and squared error (to
    10⁻³ px²) as one started at the epipolar estimate on every rig measured (33 rigs, k1 from
    −0.45 to +0.15), so the epipolar estimate (`camera.estimate_from_stereo`) is only the fallback
    when that solve fails. None when the lens cannot be fitted."""
    from projkin.geometry import camera

    def fitted(start):
        chain = _chain_of(pinhole, trials, obs, inliers, rigidity, start)
        # The test needs the statistic to ~0.1, not the optimum to 10⁻¹²: one round of 20
        # evaluations moved it by ≤ 0.12 on the 10 rigs measured, at half the CPU time (a kept
        # lens is solved to convergence again with every observation, `calibrate`).
        try:
            solve(chain, loss="linear", max_nfev=20, rounds=1)
        except ValueError:  # a degenerate pinhole fit (e.g. 3 positions a joint) puts a marker at infinity
            return None
        return chain if np.isfinite(chain.observation_errors()[inliers]).all() else None

    chain = fitted(camera.LensPair.pinhole(trials.image_size))
    if chain is not None:
        return chain
    both = inliers.all(axis=1)  # (S, M): seen, and kept, in both images
    try:
        pair, c0, c1 = camera.estimate_from_stereo(obs[:, 0][both], obs[:, 1][both], trials.image_size)
    except ValueError:
        return None
    return fitted(pair) if c1 < c0 else None


def _chain_of(
    model: ProjectiveModel, trials: TrialData, obs: np.ndarray, used: np.ndarray, rigidity: float, lenses=None
) -> ChainProblem:
    """Step 3's chain problem of a fitted model (about the reference), on measured images obs
    with the lens parameters free when ``lenses`` (a `camera.LensPair`) is given."""
    return ChainProblem.from_model(
        model,
        trials.q,
        obs,
        trials.infer_reference_q(),
        joint_types=trials.types(),
        weights=(used & np.isfinite(obs).all(-1)).astype(float),
        rigidity=rigidity,
        free_camera=FREE_CAMERA,
        lenses=lenses,
    )


def _with_chain(model: ProjectiveModel, chain: ChainProblem, trials: TrialData) -> ProjectiveModel:
    """The model with the chain's operators, markers and cameras (transferred to q = 0)."""
    Q = trials.infer_reference_q()
    types = trials.types()
    out = copy.copy(model)
    out.operators = operators_at_zero(chain.operators, Q, types)
    out.markers = np.linalg.solve(forward(out.operators, Q, types), chain.markers.T).T
    out.P_left, out.P_right = chain.cameras[0], chain.cameras[1]
    return out
