"""Step 1 (eq 26, docs/method.md §7.1–7.4): the stereo frame and each joint alone.

The stereo frame: F from every correspondence, the canonical cameras, conditioning and
triangulation. Each joint: §3's linear candidates from all positions and from random position
subsets, scored by a trimmed image error and the best refined with its markers fixed; a joint whose
trial motion does not determine its operator also gets a candidate from the other joints' dual
absolute quadric (the metric seed)."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from projkin.estimation.bundle import ChainProblem, common_quadric, solve
from projkin.estimation.common import dehomogenise, on_observations
from projkin.geometry import stereo
from projkin.geometry.joints import KINDS, JointKind
from projkin.geometry.quadric import frame_from_quadric
from projkin.trials import TrialData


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
    points[vis] = dehomogenise(X @ G.T)
    stereo_outliers = np.zeros(vis.shape, dtype=bool)
    stereo_outliers[vis] = ~inliers
    return np.stack([P_left, P_right]), points, stereo_outliers, (epipolar_sigma, int(inliers.sum()))


def _transported_markers(H: np.ndarray, pts: np.ndarray, theta: np.ndarray, Q_i: float, kind: JointKind) -> np.ndarray:
    """(M, 4) markers at the reference angle: every position's triangulation carried there by
    exp((Q_i - θ_k) Ĥ), then the per-coordinate median (robust to a bad position)."""
    E = kind.exp(H, Q_i - theta)  # (K, 4, 4)
    moved = dehomogenise(np.einsum("kij,kmj->kmi", E, pts))  # (K, M, 4), NaN where unseen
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
    moved = dehomogenise(np.einsum("ckij,kmj->ckmi", E, pts))  # (C, K, M, 4)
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


def joint_init(
    pts,
    theta,
    Q_i,
    obs,
    cameras,
    rng,
    threshold_px: float,
    n_subsets: int = 8,
    n_refine: int = 3,
    kind: JointKind = KINDS["revolute"],
    adaptive: bool = True,
    seeds: tuple = (),
):
    """Initial operator of one joint and its step-1 fit (robust to bad positions and markers).

    Images off their marker's path (a circle or a line, `JointKind.inliers`: RANSAC per marker and
    camera) are left out first. Candidates: the linear estimates of the joint's kind from the
    images (`JointKind.from_images`) and from the triangulated points (`JointKind.candidates`),
    from all positions and from random subsets of positions (RANSAC over positions: a subset free
    of outliers gives a clean estimate). Each is scored by the trimmed image error it explains;
    the best few are refined (step 1, robust loss), the best kept. ``seeds``: further candidate
    operators (4, 4), scored alike. Returns the step-1 problem, its markers and the errors of all
    images.
    """
    keep = kind.inliers(obs, theta, threshold_px)  # (K, 2, M)
    obs_in = np.where(keep[..., None], obs, np.nan)
    pts_in = np.where(np.all(keep, axis=1)[..., None], pts, np.nan)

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
        return prob, M_ref, on_observations(prob, obs * known).observation_errors()

    K = len(theta)
    size = max(4, (K + 1) // 2)
    # The subsets are drawn whether or not they are used, so the generator's state after this
    # joint (and every later joint's subsets) does not depend on which joints stopped early.
    subsets = [np.sort(rng.choice(K, size=size, replace=False)) for _ in range(n_subsets)] if K > size else []
    candidates = linear(np.arange(K)) + [np.asarray(H, dtype=float) for H in seeds]
    costs = (
        _trimmed_costs(candidate_errors(np.array(candidates), pts_in, theta, Q_i, obs_in, cameras, kind))
        if candidates
        else np.zeros(0)
    )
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
            costs = np.r_[
                costs, _trimmed_costs(candidate_errors(np.array(extra), pts_in, theta, Q_i, obs_in, cameras, kind))
            ]
            candidates = candidates + extra
    if not candidates:
        raise ValueError("the linear initialisation is degenerate for every subset of positions")
    for j in np.argsort(costs, kind="stable")[:n_refine]:
        if int(j) not in refined:
            refined[int(j)] = refine(candidates[j])
    return result(min(refined.values(), key=lambda r: r[0]))


def metric_seed(
    ops: np.ndarray, trusted: np.ndarray, joint_types: list[str], kind: JointKind, pts: np.ndarray, theta: np.ndarray
) -> np.ndarray | None:
    """A joint's operator (4, 4) from its trial motion in the metric frame that the trusted
    joints' operators agree on (their common quadric Q*, `geometry.quadric.frame_from_quadric`),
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


def robust_quadric(ops: np.ndarray, joint_types: list[str], iterations: int = 5) -> np.ndarray:
    """Q* shared by the operators, by iteratively reweighted least squares: a joint whose linear
    initialisation went astray gets little say in the quadric it will be pulled towards."""
    w = np.ones(len(ops))
    for _ in range(iterations):
        Qs, res = common_quadric(ops, w, joint_types)
        scale = max(float(np.median(res)), 1e-12)
        w = 1.0 / np.maximum(res, scale) ** 2
    return Qs


#: The initialisation's effort for a joint that needs it: more random position subsets, more
#: candidates refined, no early stop.
THOROUGH_INIT: dict[str, Any] = dict(n_subsets=32, n_refine=8, adaptive=False)
