"""Projective robot calibration from trial motions: stereo frame → joints → chain (eq 26–29).

1. Fundamental matrix from all correspondences, canonical cameras, triangulation, conditioning.
2. Per joint: linear initialisation from all positions of its trial motion (by its kind, `joints`:
   markers on circles for a revolute joint, on lines for a prismatic one), then step 1 (eq 26):
   that joint alone, markers fixed.
3. Step 2 (eq 27): the whole chain, markers fixed. Step 3 (eq 28): markers free too, with a
   robust loss, outlier rejection, and a final least-squares pass on the inliers.
4. Operators at the reference configuration are transferred to operators at zero (eq 16).

Above `common.FIT_SAMPLES` samples (fewer with more than four markers: `common.fit_sample_limit`),
1–3 (and the lens test) run on an evenly spread subset of them,
then one least-squares polish on every sample: time and memory linear in the samples.

This module holds the entry points (`calibrate`, `calibrate_pinhole`) and the passes' control
flow; the parts live beside it: `joint_init` (step 1), `passes` (one pass of the three steps),
`lens_test` (the lens stage, docs/method.md §10) and `common`.
"""

from __future__ import annotations

import copy

import numpy as np

from projkin.estimation.bundle import ChainProblem, rank_report
from projkin.estimation.chunked import POLISH_DAMPING
from projkin.estimation.common import FIT_SAMPLES, fit_sample_limit, observations, on_observations, rms, spread_samples
from projkin.estimation.lens_test import model_cost, with_lens
from projkin.estimation.passes import (
    EXCESS_PREFIX,
    FAILED_RESTARTS,
    LOSSES,
    MAX_REJECTED_FRACTION,
    RIGIDITY,
    Fit,
    ProgressFn,
    fit_chain,
    fit_excess,
    reject_and_polish,
    residual_excess_warning,
)
from projkin.estimation.uncertainty import fit_uncertainty
from projkin.geometry.joints import check_joint_types
from projkin.geometry.kinematics import forward, operators_at_zero
from projkin.model import ProjectiveModel
from projkin.threads import single_threaded
from projkin.trials import TrialData

MIN_POSITIONS = 3
MIN_MARKERS = 3


def check_trials(trials: TrialData) -> None:
    """Raise ValueError if the trial data cannot determine a model."""
    if trials.q.ndim != 2 or trials.left.ndim != 3 or trials.left.shape != trials.right.shape:
        raise ValueError("trials: inconsistent array shapes")
    if trials.left.shape[:1] != trials.q.shape[:1] or trials.joint.shape != trials.q.shape[:1]:
        raise ValueError("trials: q, joint, left and right must have one row per sample")
    if not np.isfinite(trials.q).all():
        raise ValueError("trials: q contains NaN or inf")
    check_joint_types(trials.joint_types, trials.n_joints)
    vis = trials.visible()
    if not vis.any():
        raise ValueError("trials: no marker is visible in both images in any sample")
    if (vis.any(axis=0)).sum() < MIN_MARKERS:
        raise ValueError(f"trials: fewer than {MIN_MARKERS} markers are ever seen in both images")
    for i in range(trials.n_joints):
        rows = trials.joint == i
        n_pos = len(np.unique(np.round(trials.q[rows, i], 9)))
        if n_pos < MIN_POSITIONS:
            raise ValueError(
                f"trials: joint {i + 1} has {n_pos} distinct positions in its trial motion, "
                f"need at least {MIN_POSITIONS}"
            )


def _failed_joints(trials: TrialData, rejected: np.ndarray) -> list[int]:
    """Joints with more than MAX_REJECTED_FRACTION of their trial images rejected."""
    seen = np.isfinite(observations(trials)).all(-1)
    out = []
    for i in range(trials.n_joints):
        rows = trials.joint == i
        n_seen = int(seen[rows].sum())
        if n_seen and rejected[rows].sum() > MAX_REJECTED_FRACTION * n_seen:
            out.append(i)
    return out


def _few_positions_notes(trials: TrialData, markers: np.ndarray) -> list[str]:
    """A note naming the revolute joints moved to only MIN_POSITIONS positions while the markers
    (M, 4) lie in one plane (or are only four): such a motion does not determine a projective
    rotation (on random arms and rigs every such fit came out far above the noise; with 8 markers
    off one plane all fitted)."""
    X = markers / np.linalg.norm(markers, axis=1, keepdims=True)
    s = np.linalg.svd(X, compute_uv=False)
    if len(s) > 4 and s[3] > 1e-2 * s[0]:  # four markers: any fit may tilt them off their plane
        return []
    few = [
        i + 1
        for i, kind in enumerate(trials.types())
        if kind == "revolute" and len(np.unique(np.round(trials.q[trials.joint == i, i], 9))) <= MIN_POSITIONS
    ]
    if not few:
        return []
    which = f"joint {few[0]}" if len(few) == 1 else "joints " + ", ".join(map(str, few))
    return [
        f"{which}: {MIN_POSITIONS} positions of a trial motion do not determine a rotation's operator when the "
        "markers lie in one plane (or are only four): record 4 or more positions (9 by default)"
    ]


def _truncated_cost(chain: ChainProblem, obs: np.ndarray, threshold: float) -> float:
    """Σ min(e², threshold²) over the observations obs (NaN: not counted): an MSAC score."""
    err = on_observations(chain, obs).observation_errors()
    return float(np.sum(np.minimum(err[np.isfinite(err)], threshold) ** 2))


DISTORTION_MODES = ("auto", "none", "division")


@single_threaded  # BLAS threads limited at run time, whatever the import order
def calibrate(
    trials: TrialData, *, distortion: str = "auto", progress: ProgressFn | None = None, **kwargs
) -> ProjectiveModel:
    """Fit a projective kinematic model, with a lens model when the data support it (§10).

    The pinhole fit comes first, with its own outlier rejection. The lens parameters (one
    radial division parameter per camera, `camera`) are then fitted with the chain on that fit's
    inliers only, so that they cannot absorb gross errors, and kept when they lower the
    inliers' squared error significantly (a likelihood-ratio test, `LensEvidence.supported`). Only
    then is every observation judged again with the lens model: images far from the centre that
    the pinhole fit rejected come back.

    Args:
        trials: as `calibrate_pinhole`.
        distortion: "auto" (default) — the lens model when the data support it, else pinhole
            cameras (the model's ``distortion`` is None); "none" — pinhole cameras;
            "division" — the lens model always.
        progress, kwargs: as `calibrate_pinhole` (loss, threshold_px, outlier_sigmas,
            rigidity, rng).

    Returns:
        The fitted model; ``residual_rms_px`` and ``per_joint_rms_px`` are measured in the
        images as the cameras see them (distorted), ``distortion`` is the lens model or None.
    """
    if distortion not in DISTORTION_MODES:
        raise ValueError(f"distortion: expected one of {DISTORTION_MODES}, got {distortion!r}")
    check_trials(trials)
    if distortion == "none":
        return calibrate_pinhole(trials, progress=progress, **kwargs)
    report = monotonic(progress)
    # Restarts for a residual above the noise wait until the lens had its say: a lens explains
    # such a residual more often (and more cheaply) than a wrong basin does.
    pinhole, epipolar, stop = _fit_pinhole(
        trials, progress=lambda s, f: report(s, 0.8 * f), excess_restarts=False, **kwargs
    )
    out = with_lens(pinhole, epipolar, trials, distortion, report, kwargs, (0.8, 0.9))
    if any(w.startswith(EXCESS_PREFIX) for w in out.warnings):
        report("the fit explains its images poorly: fitting again from other subsets", 0.9)
        again, _, _ = _fit_pinhole(trials, progress=lambda s, f: report(s, 0.9 + 0.04 * f), resume=stop, **kwargs)
        other = with_lens(again, epipolar, trials, distortion, report, kwargs, (0.95, 0.98))
        if model_cost(other, trials, epipolar) < model_cost(out, trials, epipolar):
            out = other
    report("done", 1.0)
    return out


def _fit_pinhole(
    trials: TrialData,
    *,
    progress: ProgressFn | None = None,
    loss: str = "huber",
    threshold_px: float = 3.0,
    outlier_sigmas: float = 5.0,
    rigidity: float = RIGIDITY,
    rng: np.random.Generator | None = None,
    excess_restarts: bool = True,
    resume: tuple | None = None,
) -> tuple[ProjectiveModel, tuple[float, int], tuple]:
    """`calibrate_pinhole`, the image noise its stereo pairs show (σ̂ px, pairs) and where it
    stopped (its last pass and generator) for `calibrate`. ``excess_restarts=False``: a residual
    above the noise alone starts no fresh fits (`calibrate` first asks whether a lens explains
    it); ``resume``: such a stop, to go on from with the fresh fits (its passes are not run again)."""
    check_trials(trials)
    if loss not in LOSSES:
        raise ValueError(f"loss: expected one of {LOSSES}, got {loss!r}")
    for name, v in (("threshold_px", threshold_px), ("outlier_sigmas", outlier_sigmas)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name}: must be a positive number, got {v!r}")
    if not (np.isfinite(rigidity) and rigidity >= 0):
        raise ValueError(f"rigidity: must be a non-negative number, got {rigidity!r}")
    rng = np.random.default_rng(0) if rng is None else rng
    report = progress or (lambda stage, fraction: None)
    Q = trials.infer_reference_q()
    obs = observations(trials)
    # Many samples: the passes (and their restarts) run on an evenly spread subset, every sample
    # joins the final polish only: time and memory linear in the samples (docs/safety.md).
    part, rows = spread_samples(trials, fit_sample_limit(FIT_SAMPLES, trials.n_markers))
    part_obs = obs if rows is None else obs[rows]
    args = (loss, threshold_px, outlier_sigmas, rigidity)
    fit, rng = resume if resume is not None else (fit_chain(part, part_obs, Q, rng, report, (0.0, 0.5), *args), rng)
    # Gross errors are sparse: a joint whose trial images are rejected wholesale was fitted in
    # a wrong basin. Its images are kept, and the second pass initialises it more thoroughly.
    failed = _failed_joints(part, fit.rejected)
    if fit.rejected.any() and resume is None:
        # A fresh fit without the rejected observations, kept if it explains the remaining
        # ones better (MSAC score): gross errors can spoil the first pass's initialisation.
        clean_obs = part_obs.copy()
        suspect = fit.rejected & ~np.isin(part.joint, failed)[:, None, None]
        clean_obs[suspect] = np.nan
        clean = copy.copy(part)
        clean.left, clean.right = clean_obs[:, 0], clean_obs[:, 1]
        try:
            check_trials(clean)
            second = fit_chain(clean, clean_obs, Q, rng, report, (0.5, 0.9), *args, thorough=frozenset(failed))
        except ValueError:
            second = None
        if second is not None and _truncated_cost(second.chain, clean_obs, fit.threshold_px) < _truncated_cost(
            fit.chain, clean_obs, fit.threshold_px
        ):
            fit = second
        # Every observation is judged again by the chosen chain: a good observation that a poor
        # intermediate model rejected comes back.
        report("outliers: final check of every observation", 0.9)
        chain = on_observations(fit.chain, part_obs)
        rejected, threshold = reject_and_polish(chain, outlier_sigmas)
        fit = Fit(chain, fit.joints, rejected, threshold, fit.epipolar)
    for _ in range(FAILED_RESTARTS):
        # A joint still explaining too few of its images, or a residual above what the images'
        # noise explains: the fit may sit in a wrong basin that the random position subsets led
        # it to. Fresh fits on other draws compete on the MSAC score over every observation (a
        # rejected one costs the threshold).
        if not _failed_joints(part, fit.rejected) and not (excess_restarts and fit_excess(fit)):
            break
        report("the fit explains its images poorly: fitting again from other subsets", 0.9)
        other = fit_chain(part, part_obs, Q, rng, report, (0.9, 0.9), *args, thorough=frozenset(range(trials.n_joints)))
        if _truncated_cost(other.chain, part_obs, fit.threshold_px) < _truncated_cost(
            fit.chain, part_obs, fit.threshold_px
        ):
            fit = other
    stop = (fit, rng)  # on the subset: where `calibrate` may go on from
    if rows is not None:
        report("outliers: every sample, the final polish", 0.9)
        chain = on_observations(fit.chain, obs, t=trials.q - Q)
        rejected, threshold = reject_and_polish(chain, outlier_sigmas, POLISH_DAMPING)
        fit = Fit(chain, fit.joints, rejected, threshold, fit.epipolar)
    chain = fit.chain
    rejected = fit.rejected
    err = chain.observation_errors()
    used = (chain.weights > 0) & ~rejected

    notes: list[str] = _few_positions_notes(trials, chain.markers)
    cond, weak = rank_report(chain)
    for i in weak:
        fit.joints[i].rank_deficient = True
        notes.append(
            f"joint {i + 1}: the data do not determine its operator (normal matrix is rank-deficient, "
            f"cond {cond:.2g}){'; the rigidity prior pins it from the other joints' if rigidity > 0 else ''}"
            "; move it over a wider span or tilt the marker plate"
        )
    if rejected.any():
        notes.append(f"{int(rejected.sum())} observations rejected as outliers (> {fit.threshold_px:.3g} px)")
    excess = residual_excess_warning(rms(err, used), *fit.epipolar)
    if excess:
        notes.append(excess)
    for i in _failed_joints(trials, rejected):
        notes.append(
            f"joint {i + 1}: the model explains too few of its trial images (over "
            f"{MAX_REJECTED_FRACTION:.0%} rejected): its operator is not to be trusted; "
            "check its trial data"
        )

    per_joint = []
    for i, jr in enumerate(fit.joints):
        rows = trials.joint == i
        jr.rms_free_px = rms(err[rows], used[rows])
        per_joint.append(jr.rms_free_px)

    # --- Operators and markers at zero (eq 16) -----------------------------------------------
    types = trials.types()
    ops_zero = operators_at_zero(chain.operators, Q, types)
    H_Q = forward(ops_zero, Q, types)
    markers_zero = np.linalg.solve(H_Q, chain.markers.T).T
    outliers = [[int(s), int(m), int(c)] for s, c, m in zip(*np.nonzero(rejected), strict=True)]
    try:  # the final problem's covariance (docs/method.md §11), kept for predictions and plans
        uncertainty = fit_uncertainty(chain, Q)
    except Exception as exc:  # an optional extra: it must never cost the user the fit itself
        uncertainty = None
        notes.append(f"no uncertainty estimate: {type(exc).__name__}: {exc}")
    report("pinhole cameras fitted", 1.0)  # a stage of calibrate(); calibrate_pinhole says "done"
    w, h = trials.image_size
    return (
        ProjectiveModel(
            operators=ops_zero,
            markers=markers_zero,
            P_left=chain.cameras[0],
            P_right=chain.cameras[1],
            image_size=(w, h),
            residual_rms_px=rms(err, used),
            per_joint_rms_px=per_joint,
            n_outliers=int(rejected.sum()),
            outliers=outliers,
            joints=fit.joints,
            warnings=notes,
            reference_q=Q,
            n_observations=int(used.sum()),
            uncertainty=uncertainty,
            joint_types=types,
        ),
        fit.epipolar,
        stop,
    )


def calibrate_pinhole(
    trials: TrialData,
    *,
    progress: ProgressFn | None = None,
    loss: str = "huber",
    threshold_px: float = 3.0,
    outlier_sigmas: float = 5.0,
    rigidity: float = RIGIDITY,
    rng: np.random.Generator | None = None,
) -> ProjectiveModel:
    """Fit a projective kinematic model to trial motions seen by an uncalibrated stereo pair
    with pinhole cameras (`calibrate` adds the lens model).

    When the first pass rejects outliers, the whole fit runs again without them: a gross error
    spoils the linear initialisation, and a chain started there can settle in a wrong basin
    that fits the trial samples yet predicts other configurations badly.

    Args:
        trials: joint readings and marker images; every joint needs a trial motion with ≥ 3
            distinct positions, the other joints at the reference configuration.
        progress: called as progress(stage, fraction) with the overall fraction done in [0, 1].
        loss: robust loss of step 3 ("huber", "soft_l1", "cauchy" or "linear").
        threshold_px: inlier threshold of the robust fundamental matrix.
        outlier_sigmas: observations whose error exceeds this many estimated σ are rejected.
        rigidity: weight of the rigidity prior of steps 2 and 3 (all operators annihilate one
            dual absolute quadric, as those of a rigid arm do); 0 turns it off, leaving the
            paper's plain projective model.
        rng: generator for the random position subsets of the initialisation (default: seed 0,
            so a fit is repeatable).

    Returns:
        The fitted model, operators and markers at q = 0, with per-joint report and warnings.
    """
    report = monotonic(progress)
    model = _fit_pinhole(
        trials,
        progress=report,
        loss=loss,
        threshold_px=threshold_px,
        outlier_sigmas=outlier_sigmas,
        rigidity=rigidity,
        rng=rng,
    )[0]
    report("done", 1.0)
    return model


def monotonic(progress: ProgressFn | None) -> ProgressFn:
    """``progress`` that never goes back: a fraction below one already reported is reported as
    that one (a refit after a check, or a pass re-entered, restarts its own count); a no-op for None."""
    if progress is None:
        return lambda stage, fraction: None
    done = [0.0]

    def report(stage: str, fraction: float) -> None:
        if fraction is not None and np.isfinite(fraction):
            fraction = done[0] = max(float(fraction), done[0])
        progress(stage, fraction)

    return report
