"""Projective robot calibration from trial motions: stereo frame → joints → chain (eq 26–29).

1. Fundamental matrix from all correspondences, canonical cameras, triangulation, conditioning.
2. Per joint: linear initialisation from all positions of its trial motion, then step 1 (eq 26):
   that joint alone, markers fixed.
3. Step 2 (eq 27): the whole chain, markers fixed. Step 3 (eq 28): markers free too, with a
   robust loss, outlier rejection, and a final least-squares pass on the inliers.
4. Operators at the reference configuration are transferred to operators at zero (eq 16).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from . import stereo
from .bundle import ChainProblem, rank_report, solve
from .kinematics import forward, operators_at_zero
from .model import JointReport, ProjectiveModel
from .projective_rotation import expm_operator, operator_candidates
from .trials import TrialData

ProgressFn = Callable[[str, float], None]

MIN_POSITIONS = 3
MIN_MARKERS = 3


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


def _frame(trials: TrialData, threshold_px: float):
    """Robust F, canonical cameras and the conditioned frame; triangulated points (S, M, 4)."""
    vis = trials.visible()
    xl, xr = trials.left[vis], trials.right[vis]
    F, inliers = stereo.fundamental_from_points(xl, xr, threshold_px=threshold_px)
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
    return np.stack([P_left, P_right]), points, stereo_outliers



def _joint_step1(H0, pts, theta, Q_i, obs, cameras, refine=True):
    """Step 1 (eq 26) for one joint from one initial operator: markers fixed at the reference.

    Each marker is transported to the reference angle from its visible position nearest it.
    Returns the solved problem and the markers (M, 4) it used (NaN rows for unseen markers).
    """
    n_markers = pts.shape[1]
    M_ref = np.full((n_markers, 4), np.nan)
    for m in range(n_markers):
        seen = np.flatnonzero(np.isfinite(pts[:, m, 0]))
        if len(seen):
            b = seen[np.argmin(np.abs(theta[seen] - Q_i))]
            M_ref[m] = _dehomogenise(expm_operator(H0, Q_i - theta[b]) @ pts[b, m])
    known = np.isfinite(M_ref[:, 0])
    prob = ChainProblem(
        t=(theta - Q_i)[:, None],
        obs=obs * np.where(known, 1.0, np.nan)[None, None, :, None],
        cameras=cameras,
        operators=H0[None],
        markers=np.where(known[:, None], M_ref, np.r_[0.0, 0.0, 0.0, 1.0]),
        free_joints=[0],
        free_markers=False,
    )
    if refine:
        solve(prob, loss="soft_l1", f_scale=1.0, max_nfev=50)
    return prob, M_ref


def _obs(trials: TrialData) -> np.ndarray:
    """(S, 2, M, 2) observations in the bundle's layout."""
    return np.stack([trials.left, trials.right], axis=1)


def calibrate(
    trials: TrialData,
    *,
    progress: ProgressFn | None = None,
    loss: str = "huber",
    threshold_px: float = 3.0,
    outlier_sigmas: float = 5.0,
) -> ProjectiveModel:
    """Fit a projective kinematic model to trial motions seen by an uncalibrated stereo pair.

    Args:
        trials: joint readings and marker images; every joint needs a trial motion with ≥ 3
            distinct positions, the other joints at the reference configuration.
        progress: called as progress(stage, fraction in [0, 1]).
        loss: robust loss of step 3 ("huber", "soft_l1", "cauchy" or "linear").
        threshold_px: inlier threshold of the robust fundamental matrix.
        outlier_sigmas: observations whose error exceeds this many estimated σ are rejected.

    Returns:
        The fitted model, operators and markers at q = 0, with per-joint report and warnings.
    """
    check_trials(trials)
    report = progress or (lambda stage, fraction: None)
    n = trials.n_joints
    Q = trials.infer_reference_q()
    obs = _obs(trials)
    warnings: list[str] = []

    report("stereo frame", 0.0)
    cameras, points, stereo_out = _frame(trials, threshold_px)

    # --- Per joint: linear initialisation and step 1 (markers fixed) -------------------------
    ops_Q = np.zeros((n, 4, 4))
    markers_per_joint = []
    joint_reports = []
    for i in range(n):
        report(f"joint {i + 1}/{n}", i / n)
        rows = np.flatnonzero(trials.joint == i)
        theta = trials.q[rows, i]
        pts = points[rows]
        try:
            candidates = operator_candidates(pts, theta)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise ValueError(f"joint {i}: cannot initialise its operator: {exc}") from None
        # Refine the two candidates that start best (by median image error); keep the winner.
        start = [_joint_step1(H0, pts, theta, Q[i], obs[rows], cameras, refine=False) for H0 in candidates]
        order = np.argsort([np.nanmedian(p.observation_errors()) for p, _ in start])
        best = None
        for k in order[:2]:
            prob, M_ref = _joint_step1(candidates[k], pts, theta, Q[i], obs[rows], cameras)
            err = prob.observation_errors()
            cost = np.nanmedian(err)
            if best is None or cost < best[0]:
                best = (cost, prob, M_ref, err)
        _, prob, M_ref, err = best
        ops_Q[i] = prob.operators[0]
        used = np.isfinite(err)
        rms_fixed = _rms(err, used & (err < max(10 * np.nanmedian(err), 1e-9)))
        markers_per_joint.append(M_ref)
        joint_reports.append(JointReport(joint=i, n_positions=len(np.unique(theta)), rms_fixed_px=rms_fixed, rms_free_px=float("nan")))

    # Markers at the reference: average of the per-joint transports (refined in step 3).
    with np.errstate(invalid="ignore"):
        M_Q = np.nanmean(np.stack(markers_per_joint), axis=0)
    if not np.isfinite(M_Q).all():
        missing = np.flatnonzero(~np.isfinite(M_Q[:, 0]))
        raise ValueError(f"trials: markers {missing.tolist()} are never seen in a trial motion")

    # --- Step 2: whole chain, markers fixed ---------------------------------------------------
    report("step 2: chain, markers fixed", 0.0)
    t_all = trials.q - Q
    chain = ChainProblem(
        t=t_all, obs=obs, cameras=cameras, operators=ops_Q, markers=M_Q,
        free_joints=list(range(n)), free_markers=False,
    )
    solve(chain, loss="soft_l1", f_scale=1.0, max_nfev=50)

    # --- Step 3: markers free, robust, then outliers out and a last least-squares pass -------
    report("step 3: chain and markers", 0.0)
    chain = ChainProblem(
        t=t_all, obs=obs, cameras=cameras, operators=chain.operators, markers=chain.markers,
        free_joints=list(range(n)), free_markers=True,
    )
    if loss != "linear":
        solve(chain, loss=loss, f_scale=1.0, max_nfev=100)
    err = chain.observation_errors()
    seen = np.isfinite(err)
    sigma = float(np.median(err[seen]) / np.sqrt(2 * np.log(2)))  # Rayleigh median → σ
    threshold = max(outlier_sigmas * sigma, 1e-3)
    rejected = seen & (err > threshold)
    chain.weights = (seen & ~rejected).astype(float)
    report("step 3: final pass", 0.5)
    solve(chain, loss="linear", max_nfev=100)
    err = chain.observation_errors()
    used = chain.weights > 0
    report("step 3: final pass", 1.0)

    cond, weak = rank_report(chain)
    for i in weak:
        joint_reports[i].rank_deficient = True
        warnings.append(
            f"joint {i}: the data do not determine its operator (normal matrix is rank-deficient, "
            f"cond {cond:.2g}); move it over a wider span or tilt the marker plate"
        )
    if rejected.any():
        warnings.append(f"{int(rejected.sum())} observations rejected as outliers (> {threshold:.3g} px)")

    per_joint = []
    for i in range(n):
        rows = trials.joint == i
        jr = joint_reports[i]
        jr.rms_free_px = _rms(err[rows], used[rows])
        per_joint.append(jr.rms_free_px)

    # --- Operators and markers at zero (eq 16) -----------------------------------------------
    ops_zero = operators_at_zero(chain.operators, Q)
    H_Q = forward(ops_zero, Q)
    markers_zero = np.linalg.solve(H_Q, chain.markers.T).T
    outliers = [[int(s), int(m), int(c)] for s, c, m in zip(*np.nonzero(rejected))]
    report("done", 1.0)
    return ProjectiveModel(
        operators=ops_zero,
        markers=markers_zero,
        P_left=cameras[0],
        P_right=cameras[1],
        image_size=tuple(trials.image_size),
        residual_rms_px=_rms(err, used),
        per_joint_rms_px=per_joint,
        n_outliers=int(rejected.sum()),
        outliers=outliers,
        joints=joint_reports,
        warnings=warnings,
        reference_q=Q,
        n_observations=int(used.sum()),
    )
