"""One pass of the fit (docs/method.md §7.4–7.7): step 1 per joint, step 2 (eq 27: the whole chain,
markers fixed), step 3 (eq 28: markers free, a robust loss, outliers out, then least squares on
the inliers; the cost of eq 29), and the residual's excess over what the noise explains, which
starts fresh fits."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from projkin.estimation.bundle import NOISE_FLOOR_CHI2, ChainProblem, solve
from projkin.estimation.chunked import DAMPING
from projkin.estimation.common import on_observations, rms
from projkin.estimation.joint_init import THOROUGH_INIT, frame, joint_init, metric_seed, robust_quadric
from projkin.geometry.joints import KINDS
from projkin.model import JointReport

ProgressFn = Callable[[str, float], None]


LOSSES = ("huber", "soft_l1", "cauchy", "arctan", "linear")
MAX_REJECTED_FRACTION = 0.3  # of one joint's trial images: beyond, the fit failed (not outliers)
FREE_CAMERA = True
RIGIDITY = 1000.0  # weight of the rigidity prior in steps 2 and 3 (see bundle.ChainProblem)


@dataclass
class Fit:
    """One pass of the three steps: the final chain problem and what the report needs."""

    chain: ChainProblem
    joints: list[JointReport]
    rejected: np.ndarray  # (S, 2, M) bool
    threshold_px: float
    epipolar: tuple[float, int] = (float("nan"), 0)  # noise σ̂ (px) from F's inliers, their number


#: A joint whose step-1 RMS error exceeds this many times the joints' median is initialised again,
#: thoroughly.
STEP1_OUTLIER_RATIO = 3.0
#: Fresh fits from other random subsets while a joint explains too few of its trial images.
FAILED_RESTARTS = 2


def fit_chain(
    trials, obs, Q, rng, report, span, loss, threshold_px, outlier_sigmas, rigidity, thorough=frozenset()
) -> Fit:
    """Stereo frame, step 1 per joint, step 2, step 3 with outlier rejection (one pass)."""
    n = trials.n_joints
    types = trials.types()
    lo, hi = span

    def at(f):  # this pass's share of the overall progress
        return lo + (hi - lo) * f

    report("stereo frame", at(0.0))
    cameras, points, stereo_out, epipolar = frame(trials, threshold_px)
    points[stereo_out] = np.nan  # inconsistent with F: not used to initialise

    # --- Per joint: linear initialisation and step 1 (markers fixed) -------------------------
    ops_Q = np.zeros((n, 4, 4))
    markers_per_joint = []
    joints = []

    def init_joint(i, thorough_here, seeds=()):
        rows = np.flatnonzero(trials.joint == i)
        theta = trials.q[rows, i]
        try:
            effort: dict[str, Any] = THOROUGH_INIT if thorough_here else {}
            prob, M_ref, err = joint_init(
                points[rows],
                theta,
                Q[i],
                obs[rows],
                cameras,
                rng,
                threshold_px,
                kind=KINDS[types[i]],
                seeds=seeds,
                **effort,
            )
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise ValueError(f"joint {i + 1}: cannot initialise its operator: {exc}") from None
        used = np.isfinite(err)
        rms_fixed = rms(err, used & (err < max(10 * np.nanmedian(err), 1e-9)))
        return (
            prob.operators[0],
            M_ref,
            JointReport(joint=i, n_positions=len(np.unique(theta)), rms_fixed_px=rms_fixed, rms_free_px=float("nan")),
        )

    for i in range(n):
        report(f"step 1: joint {i + 1} of {n}", at(0.05 + 0.35 * i / n))
        ops_Q[i], M_ref, joint = init_joint(i, i in thorough)
        markers_per_joint.append(M_ref)
        joints.append(joint)
    # A joint whose step-1 error stands far above the others' (all see the same triangulated
    # markers and noise) was likely initialised in a wrong basin by an unlucky draw of position
    # subsets: once more with the thorough effort, kept if it explains its images better.
    rms_all = np.array([j.rms_fixed_px for j in joints])
    typical = float(np.nanmedian(rms_all))
    for i in np.flatnonzero(rms_all > STEP1_OUTLIER_RATIO * typical).tolist():
        if i in thorough:
            continue
        op, M_ref, joint = init_joint(int(i), True)
        if joint.rms_fixed_px < joints[i].rms_fixed_px:
            ops_Q[i], markers_per_joint[i], joints[i] = op, M_ref, joint
    # Still far above the others: the joint's own trial motion (short, one-sided) does not fix
    # the 10 unknowns of a projective rotation. The other joints agree on a metric frame (their
    # common dual absolute quadric, §6), where its motion has 4 (a slide 3): a further seed.
    rms_all = np.array([j.rms_fixed_px for j in joints])
    stray = rms_all > STEP1_OUTLIER_RATIO * typical
    if stray.any() and (~stray).sum() >= 2:
        for i in np.flatnonzero(stray).tolist():
            seed = metric_seed(
                ops_Q, ~stray, types, KINDS[types[i]], points[trials.joint == i], trials.q[trials.joint == i, i]
            )
            if seed is None:
                continue
            op, M_ref, joint = init_joint(int(i), False, seeds=(seed,))
            if joint.rms_fixed_px < joints[i].rms_fixed_px:
                ops_Q[i], markers_per_joint[i], joints[i] = op, M_ref, joint

    # Markers at the reference: median of the per-joint transports (refined in step 3), so one
    # poorly fitted joint cannot drag them off.
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        M_Q = np.nanmedian(np.stack(markers_per_joint), axis=0)
    if not np.isfinite(M_Q).all():
        missing = np.flatnonzero(~np.isfinite(M_Q[:, 0]))
        raise ValueError(f"trials: markers {missing.tolist()} are never seen in a trial motion")

    # --- Step 2 (eq 27): whole chain, markers fixed -------------------------------------------
    report("step 2: chain, markers fixed", at(0.4))
    t_all = trials.q - Q
    chain = ChainProblem(
        t=t_all,
        obs=obs,
        cameras=cameras,
        operators=ops_Q,
        markers=M_Q,
        free_joints=list(range(n)),
        free_markers=False,
        rigidity=rigidity,
        quadric=robust_quadric(ops_Q, types) if rigidity > 0 else None,
        joint_types=types,
    )
    # Steps 2 and 3 stop at the noise floor (bundle.NOISE_FLOOR_CHI2); step 1's candidates
    # converge fully: their costs are compared, and a knife-edge choice among them changes the basin.
    solve(chain, loss="soft_l1", f_scale=1.0, max_nfev=50, noise_floor=NOISE_FLOOR_CHI2)

    # --- Step 3 (eq 28): markers free, robust, then outliers out and a least-squares pass ----
    report("step 3: chain and markers free", at(0.6))
    chain = ChainProblem(
        t=t_all,
        obs=obs,
        cameras=cameras,
        operators=chain.operators,
        markers=chain.markers,
        free_joints=list(range(n)),
        free_markers=True,
        rigidity=rigidity,
        quadric=chain.quadric,
        joint_types=types,
    )
    if loss != "linear":
        solve(chain, loss=loss, f_scale=1.0, max_nfev=100, noise_floor=NOISE_FLOOR_CHI2)
    report("step 3: final least-squares pass", at(0.85))
    # The right camera's epipolar parameters join only the last pass, from a converged chain:
    # freed earlier, they let a poorly initialised joint drag the frame into a wrong basin.
    chain = on_observations(chain, obs, free_camera=FREE_CAMERA)
    rejected, threshold = reject_and_polish(chain, outlier_sigmas)
    return Fit(chain, joints, rejected, threshold, epipolar)


#: The model's residual may exceed √2 σ̂ (σ̂: the image noise F's epipolar distances show) by
#: this fraction, or by 3 standard errors of σ̂ if more, before the fit is reported as leaving
#: more error than the images' noise. Good fits at σ = 0.5–1 px: up to 5 % above.
RESIDUAL_EXCESS = 0.15
EXCESS_PREFIX = "residual "


def residual_excess_warning(residual_px: float, epipolar_sigma_px: float, n_pairs: int) -> str | None:
    """The warning when a model leaves more error than the images' own noise explains, else None.

    Every marker image is a measurement with noise σ per coordinate, so a model at the truth
    leaves an RMS of about √2 σ per image (a little less after the fit). The stereo pairs show σ
    independently of the kinematics: their distances to the epipolar geometry (σ̂ from
    ``n_pairs`` pairs, standard error σ̂ / √(2 n)). A residual well above √2 σ̂ means the model
    does not explain the trial images: a wrong basin of the fit, or joint readings or an arm that
    are not what the model assumes (backlash, a loose plate, a mislabelled joint).
    """
    if not (np.isfinite(residual_px) and np.isfinite(epipolar_sigma_px)) or n_pairs < 8:
        return None
    sigma = max(epipolar_sigma_px, MIN_NOISE_PX)
    expected = np.sqrt(2.0) * sigma
    if residual_px <= expected * (1.0 + max(RESIDUAL_EXCESS, 3.0 / np.sqrt(2.0 * n_pairs))):
        return None
    return (
        f"{EXCESS_PREFIX}{residual_px:.3g} px is {residual_px / expected:.2f}x what the image noise explains "
        f"(sqrt(2) x {sigma:.3g} px, the noise the stereo pairs' epipolar distances show): the fit "
        "may sit in a wrong basin, or the joint readings or the arm are not what the model assumes; "
        "check its predictions on images it was not fitted to, and move each joint over a wider, "
        "two-sided span"
    )


def fit_excess(fit: Fit) -> bool:
    """Whether a pass leaves more error than its images' noise explains (`residual_excess_warning`)."""
    err = fit.chain.observation_errors()
    return residual_excess_warning(rms(err, (fit.chain.weights > 0) & ~fit.rejected), *fit.epipolar) is not None


def reject_and_polish(chain: ChainProblem, outlier_sigmas: float, damping: float = DAMPING) -> tuple[np.ndarray, float]:
    """Reject observations beyond outlier_sigmas σ̂ (σ̂ from the median error, Rayleigh), then a
    least-squares pass on the rest (``damping``: as `bundle.solve`'s). Returns (rejected (S, 2, M),
    threshold px)."""
    err = chain.observation_errors()
    seen = np.isfinite(err)
    sigma = float(np.median(err[seen]) / np.sqrt(2 * np.log(2)))  # Rayleigh median → σ
    threshold = max(outlier_sigmas * sigma, 1e-3)
    rejected = seen & (err > threshold)
    chain.weights = (seen & ~rejected).astype(float)
    # To the noise floor: what it leaves moves the lens test's likelihood ratio by ~1e-4.
    solve(chain, loss="linear", max_nfev=100, noise_floor=NOISE_FLOOR_CHI2, damping=damping)
    return rejected, threshold


MIN_NOISE_PX = 0.01  # floor of the noise estimate of the lens test (per coordinate)
