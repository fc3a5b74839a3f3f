"""Projective robot calibration from trial motions: stereo frame → joints → chain (eq 26–29).

1. Fundamental matrix from all correspondences, canonical cameras, triangulation, conditioning.
2. Per joint: linear initialisation from all positions of its trial motion (by its kind, `joints`:
   markers on circles for a revolute joint, on lines for a prismatic one), then step 1 (eq 26):
   that joint alone, markers fixed.
3. Step 2 (eq 27): the whole chain, markers fixed. Step 3 (eq 28): markers free too, with a
   robust loss, outlier rejection, and a final least-squares pass on the inliers.
4. Operators at the reference configuration are transferred to operators at zero (eq 16).
"""

from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from projkin.geometry import stereo
from projkin.estimation.bundle import NOISE_FLOOR_CHI2, ChainProblem, common_quadric, rank_report, solve
from projkin.geometry.joints import KINDS, JointKind, check_joint_types
from projkin.geometry.kinematics import forward, operators_at_zero
from projkin.geometry.quadric import frame_from_quadric
from projkin.model import JointReport, ProjectiveModel
from projkin.threads import single_threaded
from projkin.trials import TrialData
from projkin.estimation.uncertainty import fit_uncertainty

ProgressFn = Callable[[str, float], None]

MIN_POSITIONS = 3
MIN_MARKERS = 3
LOSSES = ("huber", "soft_l1", "cauchy", "arctan", "linear")
MAX_REJECTED_FRACTION = 0.3  # of one joint's trial images: beyond, the fit failed (not outliers)
FREE_CAMERA = True
RIGIDITY = 1000.0  # weight of the rigidity prior in steps 2 and 3 (see bundle.ChainProblem)


def _dehomogenise(X: np.ndarray) -> np.ndarray:
    return X / X[..., 3:]


def _rms(err: np.ndarray, used: np.ndarray) -> float:
    e = err[used]
    return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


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
                f"trials: joint {i} has {n_pos} distinct positions in its trial motion, "
                f"need at least {MIN_POSITIONS}"
            )


def frame(trials: TrialData, threshold_px: float):
    """Robust F, canonical cameras and the conditioned frame; triangulated points (S, M, 4), the
    stereo outliers (S, M) and the image noise the epipolar distances of F's inliers show (px per
    coordinate: the Sampson distance is the noise's component normal to the epipolar manifold)."""
    vis = trials.visible()
    xl, xr = trials.left[vis], trials.right[vis]
    F, inliers = stereo.fundamental_from_points(xl, xr, threshold_px=threshold_px)
    d = stereo.sampson_distances(F, xl[inliers], xr[inliers])
    epipolar_sigma = float(np.sqrt(np.sum(d**2) / max(len(d) - 7, 1)))  # F: 7 dof
    P_left, P_right = stereo.canonical_cameras(F)
    X = stereo.triangulate(P_left, P_right, xl, xr)
    G = stereo.conditioning_transform(X[inliers], P_left)
    G_inv = np.linalg.inv(G)
    P_left, P_right = P_left @ G_inv, P_right @ G_inv
    P_left /= np.linalg.norm(P_left)
    P_right /= np.linalg.norm(P_right)
    points = np.full(trials.left.shape[:2] + (4,), np.nan)
    points[vis] = _dehomogenise(X @ G.T)
    stereo_outliers = np.zeros(vis.shape, dtype=bool)
    stereo_outliers[vis] = ~inliers
    return np.stack([P_left, P_right]), points, stereo_outliers, (epipolar_sigma, int(inliers.sum()))



def _transported_markers(H: np.ndarray, pts: np.ndarray, theta: np.ndarray, Q_i: float,
                         kind: JointKind) -> np.ndarray:
    """(M, 4) markers at the reference angle: every position's triangulation carried there by
    exp((Q_i - θ_k) Ĥ), then the per-coordinate median (robust to a bad position)."""
    E = kind.exp(H, Q_i - theta)  # (K, 4, 4)
    moved = _dehomogenise(np.einsum("kij,kmj->kmi", E, pts))  # (K, M, 4), NaN where unseen
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN markers stay NaN
        return np.nanmedian(moved, axis=0)


def joint_problem(H0, pts, theta, Q_i, obs, cameras, kind: JointKind) -> tuple[ChainProblem, np.ndarray]:
    """Step 1 (eq 26) set-up for one joint: its operator free, markers fixed at the reference."""
    M_ref = _transported_markers(H0, pts, theta, Q_i, kind)
    known = np.isfinite(M_ref[:, 0])
    prob = ChainProblem(
        t=(theta - Q_i)[:, None],
        obs=obs * np.where(known, 1.0, np.nan)[None, None, :, None],
        cameras=cameras,
        operators=H0[None],
        markers=np.where(known[:, None], M_ref, np.r_[0.0, 0.0, 0.0, 1.0]),
        free_joints=[0],
        free_markers=False,
        joint_types=[kind.name],
    )
    return prob, M_ref


def trimmed_cost(err: np.ndarray, keep: float = 0.75) -> float:
    """Mean squared error of the best `keep` fraction of observations (ignores outliers)."""
    e = np.sort(err[np.isfinite(err)])
    if e.size == 0:
        return float("inf")
    return float(np.mean(e[: max(1, int(keep * e.size))] ** 2))


def candidate_errors(Hs: np.ndarray, pts, theta, Q_i, obs, cameras, kind: JointKind) -> np.ndarray:
    """(C, K, 2, M) image errors of C candidate operators (C, 4, 4) with step 1's set-up, as
    `joint_problem(...).observation_errors()` of each, in one batched evaluation: markers
    transported to the reference (`_transported_markers`), moved to every position, projected."""
    E = kind.exp(Hs[:, None], (Q_i - theta)[None])  # (C, K, 4, 4)
    moved = _dehomogenise(np.einsum("ckij,kmj->ckmi", E, pts))  # (C, K, M, 4)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN markers stay NaN
        M_ref = np.nanmedian(moved, axis=1)  # (C, M, 4)
    X = np.einsum("ckij,cmj->ckmi", kind.exp(Hs[:, None], (theta - Q_i)[None]), M_ref)
    m = np.einsum("aij,ckmj->ckami", cameras, X)  # (C, K, 2, M, 3)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.linalg.norm(m[..., :2] / m[..., 2:] - obs[None], axis=-1)


def _trimmed_costs(err: np.ndarray, keep: float = 0.75) -> np.ndarray:
    """`trimmed_cost` of each candidate's errors (C, ...) → (C,)."""
    return np.array([trimmed_cost(e, keep) for e in err])


def at_noise_level(err: np.ndarray, threshold_px: float) -> bool:
    """Whether errors (any shape, NaN: not seen) look like image noise alone: a noise level
    σ̂ (from the median, Rayleigh) well inside the inlier threshold, and no error beyond the
    largest that σ̂ explains among this many (tail probability 1e-3 over all of them)."""
    e = err[np.isfinite(err)]
    if e.size < 8:
        return False
    sigma = float(np.median(e)) / np.sqrt(2 * np.log(2))
    return sigma <= threshold_px / 3 and float(e.max()) <= sigma * np.sqrt(2 * np.log(1e3 * e.size))


def joint_init(pts, theta, Q_i, obs, cameras, rng, threshold_px: float, n_subsets: int = 8,
                n_refine: int = 3, kind: JointKind = KINDS["revolute"], adaptive: bool = True,
                seeds: tuple = ()):
    """Initial operator of one joint and its step-1 fit (robust to bad positions and markers).

    Images off their marker's path (a circle or a line, `JointKind.inliers`: RANSAC per marker and
    camera) are left out first. Candidates: the linear estimates of the joint's kind from the
    images (`JointKind.from_images`) and from the triangulated points (`JointKind.candidates`), from all positions and from random subsets
    of positions (RANSAC over positions: a subset free of outliers gives a clean estimate). Each
    is scored by the trimmed image error it explains; the best few are refined (step 1, robust
    loss), the best kept. ``seeds``: further candidate operators (4, 4), scored alike. Returns
    the step-1 problem, its markers and the errors of all images.
    """
    keep = kind.inliers(obs, theta, threshold_px)  # (K, 2, M)
    obs_in = np.where(keep[..., None], obs, np.nan)
    pts_in = np.where(keep.all(axis=1)[..., None], pts, np.nan)

    def linear(sub):
        found = []
        try:
            found.append(kind.from_images(obs_in[sub], theta[sub] - Q_i, cameras)[0])
        except (ValueError, np.linalg.LinAlgError):
            pass
        try:
            found.extend(kind.candidates(pts_in[sub], theta[sub]))
        except (ValueError, np.linalg.LinAlgError):
            pass
        return found

    def refine(H0):
        prob, M_ref = joint_problem(H0, pts_in, theta, Q_i, obs_in, cameras, kind)
        solve(prob, loss="soft_l1", f_scale=1.0, max_nfev=50)
        err_in = prob.observation_errors()
        return trimmed_cost(err_in), prob, M_ref, err_in

    def result(best):
        _, prob, M_ref, _ = best
        known = np.where(np.isfinite(M_ref[:, 0]), 1.0, np.nan)[None, None, :, None]
        return prob, M_ref, _on_observations(prob, obs * known).observation_errors()

    K = len(theta)
    size = max(4, (K + 1) // 2)
    # The subsets are drawn whether or not they are used, so the generator's state after this
    # joint (and every later joint's subsets) does not depend on which joints stopped early.
    subsets = [np.sort(rng.choice(K, size=size, replace=False)) for _ in range(n_subsets)] if K > size else []
    candidates = linear(np.arange(K)) + [np.asarray(H, dtype=float) for H in seeds]
    costs = _trimmed_costs(candidate_errors(np.array(candidates), pts_in, theta, Q_i, obs_in, cameras, kind)) \
        if candidates else np.zeros(0)
    refined: dict[int, tuple] = {}
    if candidates and adaptive:
        # Adaptive: the best estimate from all positions, refined, already explains the joint's
        # images at the noise level in most trials; random subsets are only for the others.
        first = int(np.argmin(costs))
        refined[first] = refine(candidates[first])
        if at_noise_level(refined[first][3], threshold_px):
            return result(refined[first])
    if subsets:
        extra = []
        for sub in subsets:
            extra.extend(linear(sub)[:2])
        if extra:
            costs = np.r_[costs, _trimmed_costs(candidate_errors(np.array(extra), pts_in, theta, Q_i, obs_in,
                                                                  cameras, kind))]
            candidates = candidates + extra
    if not candidates:
        raise ValueError("the linear initialisation is degenerate for every subset of positions")
    for j in np.argsort(costs, kind="stable")[:n_refine]:
        if int(j) not in refined:
            refined[int(j)] = refine(candidates[j])
    return result(min(refined.values(), key=lambda r: r[0]))


def _metric_seed(ops: np.ndarray, trusted: np.ndarray, joint_types: list[str], kind: JointKind,
                 pts: np.ndarray, theta: np.ndarray) -> np.ndarray | None:
    """A joint's operator (4, 4) from its trial motion in the metric frame that the trusted
    joints' operators agree on (their common quadric Q*, `metric_upgrade.frame_from_quadric`),
    or None when they agree on none.

    Args:
        ops: (n, 4, 4) step-1 operators; trusted: (n,) bool, the joints whose operators count.
        kind: the joint's kind; pts: (K, M, 4) its triangulated markers; theta: (K,) readings.
    """
    Qs, _ = common_quadric(ops, trusted.astype(float), joint_types)
    try:
        T = frame_from_quadric(Qs)
        T_inv = np.linalg.inv(T)
        X = np.einsum("ij,kmj->kmi", T_inv, pts)
        with np.errstate(invalid="ignore", divide="ignore"):
            X = X[..., :3] / X[..., 3:]
        H = T @ kind.from_metric_motion(X, theta) @ T_inv
    except (ValueError, np.linalg.LinAlgError):
        return None
    return H if np.isfinite(H).all() else None


def _robust_quadric(ops: np.ndarray, joint_types: list[str], iterations: int = 5) -> np.ndarray:
    """Q* shared by the operators, by iteratively reweighted least squares: a joint whose linear
    initialisation went astray gets little say in the quadric it will be pulled towards."""
    w = np.ones(len(ops))
    for _ in range(iterations):
        Qs, res = common_quadric(ops, w, joint_types)
        scale = max(float(np.median(res)), 1e-12)
        w = 1.0 / np.maximum(res, scale) ** 2
    return Qs


def observations(trials: TrialData) -> np.ndarray:
    """(S, 2, M, 2) observations in the bundle's layout."""
    return np.stack([trials.left, trials.right], axis=1)


@dataclass
class _Fit:
    """One pass of the three steps: the final chain problem and what the report needs."""

    chain: ChainProblem
    joints: list[JointReport]
    rejected: np.ndarray  # (S, 2, M) bool
    threshold_px: float
    epipolar: tuple[float, int] = (float("nan"), 0)  # noise σ̂ (px) from F's inliers, their number


#: The initialisation's effort for a joint that needs it: more random position subsets, more
#: candidates refined, no early stop.
THOROUGH_INIT = dict(n_subsets=32, n_refine=8, adaptive=False)
#: A joint whose step-1 RMS error exceeds this many times the joints' median is initialised again,
#: thoroughly.
STEP1_OUTLIER_RATIO = 3.0
#: Fresh fits from other random subsets while a joint explains too few of its trial images.
FAILED_RESTARTS = 2


def _fit(trials, obs, Q, rng, report, span, loss, threshold_px, outlier_sigmas, rigidity,
         thorough=frozenset()) -> _Fit:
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
            effort = THOROUGH_INIT if thorough_here else {}
            prob, M_ref, err = joint_init(points[rows], theta, Q[i], obs[rows], cameras, rng,
                                           threshold_px, kind=KINDS[types[i]], seeds=seeds, **effort)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise ValueError(f"joint {i}: cannot initialise its operator: {exc}") from None
        used = np.isfinite(err)
        rms_fixed = _rms(err, used & (err < max(10 * np.nanmedian(err), 1e-9)))
        return prob.operators[0], M_ref, JointReport(joint=i, n_positions=len(np.unique(theta)),
                                                     rms_fixed_px=rms_fixed, rms_free_px=float("nan"))

    for i in range(n):
        report(f"step 1: joint {i} ({i + 1} of {n})", at(0.05 + 0.35 * i / n))
        ops_Q[i], M_ref, joint = init_joint(i, i in thorough)
        markers_per_joint.append(M_ref)
        joints.append(joint)
    # A joint whose step-1 error stands far above the others' (all see the same triangulated
    # markers and noise) was likely initialised in a wrong basin by an unlucky draw of position
    # subsets: once more with the thorough effort, kept if it explains its images better.
    rms_all = np.array([j.rms_fixed_px for j in joints])
    typical = float(np.nanmedian(rms_all))
    for i in np.flatnonzero(rms_all > STEP1_OUTLIER_RATIO * typical):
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
        for i in np.flatnonzero(stray):
            seed = _metric_seed(ops_Q, ~stray, types, KINDS[types[i]], points[trials.joint == i],
                                trials.q[trials.joint == i, i])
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
    chain = ChainProblem(t=t_all, obs=obs, cameras=cameras, operators=ops_Q, markers=M_Q,
                         free_joints=list(range(n)), free_markers=False, rigidity=rigidity,
                         quadric=_robust_quadric(ops_Q, types) if rigidity > 0 else None,
                         joint_types=types)
    # Steps 2 and 3 stop at the noise floor (bundle.NOISE_FLOOR_CHI2); step 1's candidates
    # converge fully: their costs are compared, and a knife-edge choice among them changes the basin.
    solve(chain, loss="soft_l1", f_scale=1.0, max_nfev=50, noise_floor=NOISE_FLOOR_CHI2)

    # --- Step 3 (eq 28): markers free, robust, then outliers out and a least-squares pass ----
    report("step 3: chain and markers free", at(0.6))
    chain = ChainProblem(t=t_all, obs=obs, cameras=cameras, operators=chain.operators,
                         markers=chain.markers, free_joints=list(range(n)), free_markers=True,
                         rigidity=rigidity, quadric=chain.quadric, joint_types=types)
    if loss != "linear":
        solve(chain, loss=loss, f_scale=1.0, max_nfev=100, noise_floor=NOISE_FLOOR_CHI2)
    report("step 3: final least-squares pass", at(0.85))
    # The right camera's epipolar parameters join only the last pass, from a converged chain:
    # freed earlier, they let a poorly initialised joint drag the frame into a wrong basin.
    chain = _on_observations(chain, obs, free_camera=FREE_CAMERA)
    rejected, threshold = _reject_and_polish(chain, outlier_sigmas)
    return _Fit(chain, joints, rejected, threshold, epipolar)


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
    return (f"{EXCESS_PREFIX}{residual_px:.3g} px is {residual_px / expected:.2f}x what the image noise explains "
            f"(sqrt(2) x {sigma:.3g} px, the noise the stereo pairs' epipolar distances show): the fit "
            "may sit in a wrong basin, or the joint readings or the arm are not what the model assumes; "
            "check its predictions on images it was not fitted to, and move each joint over a wider, "
            "two-sided span")


def _fit_excess(fit: _Fit) -> bool:
    """Whether a pass leaves more error than its images' noise explains (`residual_excess_warning`)."""
    err = fit.chain.observation_errors()
    return residual_excess_warning(_rms(err, (fit.chain.weights > 0) & ~fit.rejected), *fit.epipolar) is not None


def _reject_and_polish(chain: ChainProblem, outlier_sigmas: float) -> tuple[np.ndarray, float]:
    """Reject observations beyond outlier_sigmas σ̂ (σ̂ from the median error, Rayleigh), then a
    least-squares pass on the rest. Returns (rejected (S, 2, M), threshold px)."""
    err = chain.observation_errors()
    seen = np.isfinite(err)
    sigma = float(np.median(err[seen]) / np.sqrt(2 * np.log(2)))  # Rayleigh median → σ
    threshold = max(outlier_sigmas * sigma, 1e-3)
    rejected = seen & (err > threshold)
    chain.weights = (seen & ~rejected).astype(float)
    # To the noise floor: what it leaves moves the lens test's likelihood ratio by ~1e-4.
    solve(chain, loss="linear", max_nfev=100, noise_floor=NOISE_FLOOR_CHI2)
    return rejected, threshold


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


def _on_observations(chain: ChainProblem, obs: np.ndarray, free_camera: bool | None = None
                     ) -> ChainProblem:
    """The same chain (cameras, operators, markers, quadric, lens) against other observations."""
    return replace(chain, obs=obs, weights=None, free_joints=list(chain.free_joints),
                   free_camera=chain.free_camera if free_camera is None else free_camera)


def _truncated_cost(chain: ChainProblem, obs: np.ndarray, threshold: float) -> float:
    """Σ min(e², threshold²) over the observations obs (NaN: not counted): an MSAC score."""
    err = _on_observations(chain, obs).observation_errors()
    return float(np.sum(np.minimum(err[np.isfinite(err)], threshold) ** 2))


DISTORTION_MODES = ("auto", "none", "division")


@single_threaded  # BLAS threads limited at run time, whatever the import order
def calibrate(trials: TrialData, *, distortion: str = "auto", progress: ProgressFn | None = None,
              **kwargs) -> ProjectiveModel:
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
    report = progress or (lambda stage, fraction: None)
    # Restarts for a residual above the noise wait until the lens had its say: a lens explains
    # such a residual more often (and more cheaply) than a wrong basin does.
    pinhole, epipolar, stop = _fit_pinhole(trials, progress=lambda s, f: report(s, 0.8 * f),
                                           excess_restarts=False, **kwargs)
    out = _with_lens(pinhole, epipolar, trials, distortion, report, kwargs, (0.8, 0.9))
    if any(w.startswith(EXCESS_PREFIX) for w in out.warnings):
        report("the fit explains its images poorly: fitting again from other subsets", 0.9)
        again, _, _ = _fit_pinhole(trials, progress=lambda s, f: report(s, 0.9 + 0.04 * f), resume=stop,
                                   **kwargs)
        other = _with_lens(again, epipolar, trials, distortion, report, kwargs, (0.95, 0.98))
        if _model_cost(other, trials, epipolar) < _model_cost(out, trials, epipolar):
            out = other
    report("done", 1.0)
    return out


def _model_cost(model: ProjectiveModel, trials: TrialData, epipolar: tuple[float, int]) -> float:
    """MSAC score of a model over every trial observation: squared errors, each capped at the
    outlier threshold a noise of σ̂ (the stereo pairs') sets (5 √2 σ̂)."""
    from projkin.geometry.kinematics import predict_images

    obs = observations(trials)
    err = np.linalg.norm(np.stack(predict_images(model, trials.q), axis=1) - obs, axis=-1)
    cap = 5.0 * np.sqrt(2.0) * max(epipolar[0], MIN_NOISE_PX)
    return float(np.sum(np.minimum(np.nan_to_num(err, nan=cap), cap)[np.isfinite(obs).all(-1)] ** 2))


def _with_lens(pinhole: ProjectiveModel, epipolar: tuple[float, int], trials: TrialData, distortion: str,
               report: ProgressFn, kwargs: dict, span: tuple[float, float]) -> ProjectiveModel:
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
    fixed = _chain_of(pinhole, trials, obs, inliers, rigidity)  # the pinhole fit, on the same inliers
    lens_fit = _lens_on_inliers(pinhole, trials, obs, inliers, rigidity)
    if lens_fit is None:
        pinhole.warnings.append("lens: the distortion could not be fitted (the lens chain diverged): "
                                "pinhole cameras")
        return pinhole
    evidence = lens_evidence(fixed, lens_fit, inliers, trials.image_size)
    if distortion == "auto" and not evidence.supported():
        weak = evidence.supported(WEAK_LENS_SIGNIFICANCE)
        if weak or evidence.undetermined():
            pinhole.warnings.append(evidence.warning(weak))
        return pinhole
    # Every observation is judged again with the lens model (and once more if λ moved).
    report("lens: every observation judged again with the lens model", span[1])
    chain = _on_observations(lens_fit, obs)
    lam0 = chain.lens.copy()
    _reject_and_polish(chain, outlier_sigmas)
    if np.max(np.abs(chain.lens - lam0)) > 1e-3:
        _reject_and_polish(chain, outlier_sigmas)
    chain = _with_lens_centres(chain)
    implausible = _implausible_lens(chain.lens)
    if implausible:
        pinhole.warnings.append(implausible)
        return pinhole
    used = chain.weights > 0
    out = _with_chain(pinhole, chain, trials)
    err = chain.observation_errors()  # measured pixels: the residual is in distorted images
    rejected = np.isfinite(err) & ~used
    out.outliers = [[int(s_), int(m_), int(c_)] for s_, c_, m_ in zip(*np.nonzero(rejected))]
    out.n_outliers = len(out.outliers)
    out.n_observations = int(used.sum())
    out.warnings = [w for w in out.warnings if "rejected as outliers" not in w]
    if rejected.any():
        out.warnings.append(f"{int(rejected.sum())} observations rejected as outliers (with the lens model)")
    out.residual_rms_px = _rms(err, used)
    out.warnings = [w for w in out.warnings if not w.startswith(EXCESS_PREFIX)]  # the pinhole fit's
    excess = residual_excess_warning(out.residual_rms_px, *epipolar)
    if excess:
        out.warnings.append(excess)
    out.per_joint_rms_px = [_rms(err[trials.joint == i], used[trials.joint == i]) for i in range(trials.n_joints)]
    for jr, v in zip(out.joints, out.per_joint_rms_px):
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
    out.distortion = camera.LensPair(*(camera.Lens(float(lam), np.array(e, float), b.scale)
                                       for lam, e, b in zip(chain.lens, chain.lens_centre, base.lenses))).to_json()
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
    return (f"lens: the fit ran to lambda {lam[0]:.3g} / {lam[1]:.3g} (left / right), which no real lens has: "
            "it absorbed a misfit of the kinematics, not a lens; fitted with pinhole cameras")


LENS_SIGNIFICANCE = 0.01  # false-alarm rate of the (barrel) lens test on pinhole cameras
WEAK_LENS_SIGNIFICANCE = 0.05  # beyond this (and short of the test) the model warns
PINCUSHION_FRACTION = 0.1  # λ > 0 (pincushion) is kept at a tenth of the barrel test's level
MIN_NOISE_PX = 0.01  # floor of the noise estimate of the lens test (per coordinate)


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
        return (self.barrel_statistic() > barrel_threshold(significance, self.correlation)
                or self.statistic > lens_threshold(PINCUSHION_FRACTION * significance))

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
            head = (f"lens: weak sign of distortion (likelihood ratio {self.barrel_statistic():.1f}, "
                    f"{barrel_threshold(correlation=self.correlation):.1f} needed)")
        else:  # only the two-sided statistic: λ̂ > 0, which real lenses rarely are
            head = (f"lens: weak sign of pincushion distortion (λ > 0, likelihood ratio {self.statistic:.1f}, "
                    f"{lens_threshold(PINCUSHION_FRACTION * LENS_SIGNIFICANCE):.1f} needed; real lenses "
                    "rarely bend that way: it may be a misfit of the kinematics instead)")
        return (f"{head}: fitted with pinhole cameras; the trial markers reach {reach} of the way to the "
                f"image corners (left / right), and a lens that shifts the corners by up to "
                f"{' / '.join(f'{b:.0f}' for b in bend)} px could pass unseen — to tell, record trial "
                "motions that reach further out: `projkin plan MODEL.json --joint-limits LIMITS.json -o "
                "PLAN.json` plans them from this model (each joint over the widest span that keeps the "
                "markers in view, toward the image corners, the lens weighed), then calibrate those trials; "
                "`--distortion division` fits the lens anyway (at a cost in accuracy when the lenses are "
                "pinhole)")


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
    from projkin.estimation.bundle import normal_equations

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
    free = replace(chain, free_joints=list(chain.free_joints), weights=chain.weights.copy(),
                   free_lens_centre=True)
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


def lens_evidence(pinhole: ChainProblem, lens_fit: ChainProblem, inliers: np.ndarray,
                  image_size) -> LensEvidence:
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
    reach = np.array([np.max(np.linalg.norm(obs[:, c][inliers[:, c]] - centre, axis=-1), initial=0.0) / scale
                      for c in range(2)])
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


def lens_is_supported(e_pinhole: np.ndarray, e_lens: np.ndarray, n_params: int,
                      significance: float = LENS_SIGNIFICANCE) -> bool:
    """Whether the two lens parameters explain the same inliers significantly better: the
    likelihood-ratio test (`lens_statistic` > `lens_threshold`).

    A fixed level rather than one growing with the data (BIC): trial motions often cover a small
    part of the image, where a homography absorbs most of a lens's bending, yet configurations
    beyond them still show it. Measured on such rigs (UR3-sized plates), the test cannot always
    tell a k1 = −0.2 lens from a pinhole one: then the model warns (`calibrate`).
    """
    threshold = lens_threshold(significance)
    return lens_statistic(e_pinhole, e_lens, n_params) > threshold


def _lens_on_inliers(pinhole: ProjectiveModel, trials: TrialData, obs: np.ndarray, inliers: np.ndarray,
                     rigidity: float) -> ChainProblem | None:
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
        solve(chain, loss="linear", max_nfev=20, rounds=1)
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


def _chain_of(model: ProjectiveModel, trials: TrialData, obs: np.ndarray, used: np.ndarray, rigidity: float,
              lenses=None) -> ChainProblem:
    """Step 3's chain problem of a fitted model (about the reference), on measured images obs
    with the lens parameters free when ``lenses`` (a `camera.LensPair`) is given."""
    from projkin.geometry.kinematics import operators_at

    Q = trials.infer_reference_q()
    types = trials.types()
    ops_Q = operators_at(model.operators, Q, types)
    M_Q = model.markers @ forward(model.operators, Q, types).T
    M_Q = M_Q / M_Q[:, 3:]
    lens = None if lenses is None else np.array([lenses.left.lam, lenses.right.lam])
    return ChainProblem(t=trials.q - Q, obs=obs, cameras=model.cameras, operators=ops_Q, markers=M_Q,
                        free_joints=list(range(trials.n_joints)), free_markers=True, rigidity=rigidity,
                        free_camera=FREE_CAMERA, joint_types=types,
                        weights=(used & np.isfinite(obs).all(-1)).astype(float), lens=lens,
                        lens_centre=None if lenses is None else np.stack([l.centre for l in lenses.lenses]),
                        lens_scale=1.0 if lenses is None else lenses.left.scale)


def _with_chain(model: ProjectiveModel, chain: ChainProblem, trials: TrialData) -> ProjectiveModel:
    """The model with the chain's operators, markers and cameras (transferred to q = 0)."""
    Q = trials.infer_reference_q()
    types = trials.types()
    out = copy.copy(model)
    out.operators = operators_at_zero(chain.operators, Q, types)
    out.markers = np.linalg.solve(forward(out.operators, Q, types), chain.markers.T).T
    out.P_left, out.P_right = chain.cameras[0], chain.cameras[1]
    return out


def _fit_pinhole(trials: TrialData, *, progress: ProgressFn | None = None, loss: str = "huber",
                 threshold_px: float = 3.0, outlier_sigmas: float = 5.0, rigidity: float = RIGIDITY,
                 rng: np.random.Generator | None = None, excess_restarts: bool = True,
                 resume: tuple | None = None) -> tuple[ProjectiveModel, tuple[float, int], tuple]:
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
    args = (loss, threshold_px, outlier_sigmas, rigidity)
    fit, rng = resume if resume is not None else (_fit(trials, obs, Q, rng, report, (0.0, 0.5), *args), rng)
    # Gross errors are sparse: a joint whose trial images are rejected wholesale was fitted in
    # a wrong basin. Its images are kept, and the second pass initialises it more thoroughly.
    failed = _failed_joints(trials, fit.rejected)
    if fit.rejected.any() and resume is None:
        # A fresh fit without the rejected observations, kept if it explains the remaining
        # ones better (MSAC score): gross errors can spoil the first pass's initialisation.
        clean_obs = obs.copy()
        suspect = fit.rejected & ~np.isin(trials.joint, failed)[:, None, None]
        clean_obs[suspect] = np.nan
        clean = copy.copy(trials)
        clean.left, clean.right = clean_obs[:, 0], clean_obs[:, 1]
        try:
            check_trials(clean)
            second = _fit(clean, clean_obs, Q, rng, report, (0.5, 0.9), *args,
                          thorough=frozenset(failed))
        except ValueError:
            second = None
        if second is not None and _truncated_cost(second.chain, clean_obs, fit.threshold_px) \
                < _truncated_cost(fit.chain, clean_obs, fit.threshold_px):
            fit = second
        # Every observation is judged again by the chosen chain: a good observation that a poor
        # intermediate model rejected comes back.
        report("outliers: final check of every observation", 0.9)
        chain = _on_observations(fit.chain, obs)
        rejected, threshold = _reject_and_polish(chain, outlier_sigmas)
        fit = _Fit(chain, fit.joints, rejected, threshold, fit.epipolar)
    for _ in range(FAILED_RESTARTS):
        # A joint still explaining too few of its images, or a residual above what the images'
        # noise explains: the fit may sit in a wrong basin that the random position subsets led
        # it to. Fresh fits on other draws compete on the MSAC score over every observation (a
        # rejected one costs the threshold).
        if not _failed_joints(trials, fit.rejected) and not (excess_restarts and _fit_excess(fit)):
            break
        report("the fit explains its images poorly: fitting again from other subsets", 0.9)
        other = _fit(trials, obs, Q, rng, report, (0.9, 0.9), *args,
                     thorough=frozenset(range(trials.n_joints)))
        if _truncated_cost(other.chain, obs, fit.threshold_px) < _truncated_cost(fit.chain, obs, fit.threshold_px):
            fit = other
    chain = fit.chain
    rejected = fit.rejected
    err = chain.observation_errors()
    used = (chain.weights > 0) & ~rejected

    notes: list[str] = []
    cond, weak = rank_report(chain)
    for i in weak:
        fit.joints[i].rank_deficient = True
        notes.append(
            f"joint {i}: the data do not determine its operator (normal matrix is rank-deficient, "
            f"cond {cond:.2g}){'; the rigidity prior pins it from the other joints' if rigidity > 0 else ''}"
            "; move it over a wider span or tilt the marker plate"
        )
    if rejected.any():
        notes.append(f"{int(rejected.sum())} observations rejected as outliers (> {fit.threshold_px:.3g} px)")
    excess = residual_excess_warning(_rms(err, used), *fit.epipolar)
    if excess:
        notes.append(excess)
    for i in _failed_joints(trials, rejected):
        notes.append(f"joint {i}: the model explains too few of its trial images (over "
                     f"{MAX_REJECTED_FRACTION:.0%} rejected): its operator is not to be trusted; "
                     "check its trial data")

    per_joint = []
    for i, jr in enumerate(fit.joints):
        rows = trials.joint == i
        jr.rms_free_px = _rms(err[rows], used[rows])
        per_joint.append(jr.rms_free_px)

    # --- Operators and markers at zero (eq 16) -----------------------------------------------
    types = trials.types()
    ops_zero = operators_at_zero(chain.operators, Q, types)
    H_Q = forward(ops_zero, Q, types)
    markers_zero = np.linalg.solve(H_Q, chain.markers.T).T
    outliers = [[int(s), int(m), int(c)] for s, c, m in zip(*np.nonzero(rejected))]
    try:  # the final problem's covariance (docs/method.md §11), kept for predictions and plans
        uncertainty = fit_uncertainty(chain, Q)
    except Exception as exc:  # an optional extra: it must never cost the user the fit itself
        uncertainty = None
        notes.append(f"no uncertainty estimate: {type(exc).__name__}: {exc}")
    report("done", 1.0)
    return ProjectiveModel(
        operators=ops_zero,
        markers=markers_zero,
        P_left=chain.cameras[0],
        P_right=chain.cameras[1],
        image_size=tuple(trials.image_size),
        residual_rms_px=_rms(err, used),
        per_joint_rms_px=per_joint,
        n_outliers=int(rejected.sum()),
        outliers=outliers,
        joints=fit.joints,
        warnings=notes,
        reference_q=Q,
        n_observations=int(used.sum()),
        uncertainty=uncertainty,
        joint_types=types,
    ), fit.epipolar, (fit, rng)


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
    return _fit_pinhole(trials, progress=progress, loss=loss, threshold_px=threshold_px,
                        outlier_sigmas=outlier_sigmas, rigidity=rigidity, rng=rng)[0]
