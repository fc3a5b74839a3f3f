"""Metric self-calibration: the Euclidean robot and both cameras from a projective model (§6).

All operators of a `ProjectiveModel` share one unknown upgrade ``H`` (4×4) from the model's
projective frame to a Euclidean one (``X_E ≃ H X``, cameras ``P_E = P H⁻¹``), and in that frame every
operator is a unit twist ``H Ĥ H⁻¹ = [[ [w]×, -[w]× c ], [0, 0]]``. Recovering ``H`` (up to a
similarity) goes in three linear steps and one refinement:

1. **Plane at infinity** ``π∞`` (4,): a twist has a zero last row, so ``π∞ᵀ Ĥ = 0`` for every
   operator, i.e. the ``±i`` eigenvectors (the circular points of the planes perpendicular to
   the axis; they span the column space of Ĥ) lie on ``π∞``. The points at infinity of the axes
   (in the kernels) then lie on it too. Least squares over the operators at zero and at the
   reference configuration (eq 16), ≥ 2 non-parallel axes.
2. **Absolute conic.** In an affine frame (``π∞ → (0, 0, 0, 1)``) each operator's 3×3 block ``A``
   must be a rotation generator of the metric: ``A C + C Aᵀ = 0`` for the dual absolute conic ``C``
   (3×3, 5 dof). These equations contain the circular-point conditions (2 per axis direction)
   and also the fact that the operators have unit rate (eigenvalues exactly ±i), which ties the
   axis direction to its perpendicular plane; two non-parallel axes already fix ``C``, more
   directions add redundancy. ``C = L Lᵀ`` (Cholesky) gives the metric 3×3 block ``S = L⁻¹``.
3. **Euclidean frame.** ``H = [[S, 0], [0, 1]] H_affine``; cameras ``P H⁻¹ = K [R | t]`` by RQ with
   positive focal lengths and ``det R = +1``; a mirrored frame (markers behind the cameras) is
   flipped. Twists give unit axis directions (oriented: positive joint angles turn right-handed
   about them) and axis lines.
4. **Metric bundle adjustment**: intrinsics ``K`` (5 each), the right camera's pose relative to
   the left (5: scale is the gauge), every axis line (4) and the markers (3) are fitted to image
   points — the trial observations when given, else the projective model's own predictions over
   trial-like motions about its reference configuration: the metric model nearest to the data
   in pixels. Starts: the linear upgrade, its algebraic refinement (8 dof: π∞ and the conic, so
   that every H Ĥ H⁻¹ is as near a twist as possible), the upgrades from subsets of the
   operators (each joint left out), each with the axes of its twists or with axes fitted to the
   markers' rigid motions (predicted, or triangulated from the trials); the best start of each
   kind (initial RMS) is refined and the lowest final RMS kept. So one operator far from any
   metric rotation (a projective fit stuck in a poor minimum at high noise) does not spoil the
   result when the trials are given; without them it is detected and reported.

From the axis lines: angles between consecutive axes (in [0°, 90°], as lines), common-normal
distances (scaled so that the largest is 1; axes within ``PARALLEL_TOL_DEG`` = 2° are parallel
and use the distance between the lines), DH parameters of consecutive axes, and the camera
poses in a robot-base frame. Degenerate configurations (fewer than three distinct axis
directions, parallel or nearly parallel consecutive axes, a non-definite or poorly determined
conic, a poor fit) are reported in ``MetricResult.warnings``.

The steps live in their own modules of `projkin.metric` (which re-exports the public names):
`upgrade` (steps 1–3), `geometry` (the chain of axis lines, `MetricResult`), `bundle` (step 4 and
its starts) and `report` (tables and the markdown report); this module runs them
(`self_calibrate`). Pure numpy/scipy; shapes are in the docstrings. Bad input raises ``ValueError``.
"""

from __future__ import annotations

import numpy as np

from projkin.geometry.checks import as_array
from projkin.geometry.joints import KINDS, PRISMATIC, infer_joint_types
from projkin.geometry.kinematics import forward, operators_at
from projkin.metric.bundle import (
    Metric,
    axes_from_tracks,
    bundle,
    camera_upgrade,
    linear_upgrade,
    metric_start,
    model_tracks,
    per_joint_rms,
    refine_upgrade,
    rms_of,
    trial_tracks,
)
from projkin.metric.geometry import (
    NEAR_PARALLEL_DEG,
    PARALLEL_TOL_DEG,
    MetricResult,
    apply_similarity,
    base_frame,
    chain_geometry,
    count_directions,
    place_slides,
    pose_in,
)
from projkin.metric.linalg import unit
from projkin.metric.upgrade import twist_axes
from projkin.model import ProjectiveModel
from projkin.threads import single_threaded
from projkin.trials import TrialData

TRIAL_SPAN = 0.6  # rad, half-range of the synthetic trial motions when no trials are given
TRIAL_POSITIONS = 9
SLIDE_SPAN = 0.15  # m, half-range of a prismatic joint's synthetic trial motion


def _check_model(model: ProjectiveModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if not isinstance(model, ProjectiveModel):
        raise ValueError(f"model: expected a ProjectiveModel, got {type(model).__name__}")
    ops = np.asarray(model.operators, dtype=float)
    if ops.ndim != 3 or ops.shape[1:] != (4, 4):
        raise ValueError(f"model.operators: expected shape (n_joints, 4, 4), got {ops.shape}")
    if ops.shape[0] < 2:
        raise ValueError(
            f"model: {ops.shape[0]} joint(s); self-calibration needs at least 2 joints with non-parallel axes"
        )
    if not np.isfinite(ops).all():
        raise ValueError("model.operators: contain NaN or inf")
    markers = np.asarray(model.markers, dtype=float)
    if markers.ndim != 2 or markers.shape[1] != 4 or markers.shape[0] < 1:
        raise ValueError(f"model.markers: expected shape (M, 4), got {markers.shape}")
    if not np.isfinite(markers).all():
        raise ValueError("model.markers: contain NaN or inf")
    P = np.stack([as_array(model.P_left, (3, 4), "model.P_left"), as_array(model.P_right, (3, 4), "model.P_right")])
    for i, H in enumerate(ops):
        if not np.linalg.norm(H) > 0:
            raise ValueError(f"model.operators[{i}]: zero matrix, not a projective rotation")
    return ops, markers, P


def _synthetic_observations(
    model: ProjectiveModel, ops: np.ndarray, P: np.ndarray, markers: np.ndarray, span, n_positions: int
):
    """Trial-like motions about the model's reference (or zero) and the model's own images
    (span: half-range, a number or (n,) per joint)."""
    n = ops.shape[0]
    spans = np.broadcast_to(np.asarray(span, dtype=float), (n,))
    ref = np.zeros(n) if model.reference_q is None else np.asarray(model.reference_q, dtype=float)
    if ref.shape != (n,) or not np.isfinite(ref).all():
        ref = np.zeros(n)
    qs = []
    for i in range(n):
        q = np.tile(ref, (n_positions, 1))
        q[:, i] += np.linspace(-spans[i], spans[i], n_positions)
        qs.append(q)
    q = np.concatenate(qs)
    X = np.einsum("sij,mj->smi", forward(ops, q), markers)  # (S, M, 4)
    X_ref = markers @ forward(ops, ref).T  # oriented: in front of the cameras
    obs = np.empty((2,) + X.shape[:2] + (2,))
    w, h = model.image_size if model.image_size else (np.inf, np.inf)
    for c in range(2):
        m = X @ P[c].T
        sign = np.sign(X_ref @ P[c][2])[None]
        uv = m[..., :2] / m[..., 2:]
        bad = (
            (m[..., 2] * sign <= 0)
            | (uv[..., 0] < -0.5)
            | (uv[..., 1] < -0.5)
            | (uv[..., 0] > w - 0.5)
            | (uv[..., 1] > h - 0.5)
        )
        uv[bad] = np.nan
        obs[c] = uv
    return q, obs


def _trial_observations(model: ProjectiveModel, trials: TrialData):
    if not isinstance(trials, TrialData):
        raise ValueError(f"trials: expected a TrialData, got {type(trials).__name__}")
    if trials.n_joints != model.n_joints or trials.n_markers != model.n_markers:
        raise ValueError(
            f"trials: {trials.n_joints} joints and {trials.n_markers} markers, the model "
            f"has {model.n_joints} and {model.n_markers}"
        )
    obs = np.stack([np.asarray(trials.left, dtype=float), np.asarray(trials.right, dtype=float)]).copy()
    for o in model.outliers or []:
        try:
            s, mk, cam = (int(v) for v in o)
        except (TypeError, ValueError):
            continue
        if 0 <= s < obs.shape[1] and 0 <= mk < obs.shape[2] and cam in (0, 1):
            obs[cam, s, mk] = np.nan
    return np.asarray(trials.q, dtype=float), obs


def _placed(m: Metric) -> np.ndarray:
    """`place_slides` of a metric model's axes."""
    pris = np.zeros(len(m.c), dtype=bool) if m.pris is None else m.pris
    return place_slides(m.c, m.w, pris, m.X)


def _summary(c: np.ndarray, w: np.ndarray, K: np.ndarray, tol: float) -> dict:
    g = chain_geometry(c, w, tol)
    scale = float(g.distances.max()) if g.distances.max() > 0 else 1.0
    return {"axis_angles_deg": g.angles_deg, "link_lengths": g.distances / scale, "K_left": K[0], "K_right": K[1]}


@single_threaded  # BLAS threads limited at run time, whatever the import order
def self_calibrate(
    model: ProjectiveModel,
    trials: TrialData | None = None,
    *,
    refine: bool = True,
    parallel_tol_deg: float = PARALLEL_TOL_DEG,
    span: float = TRIAL_SPAN,
    n_positions: int = TRIAL_POSITIONS,
) -> MetricResult:
    """Recover the metric robot and both cameras from a projective model (docs/method.md §6).

    Args:
        model: a fitted `ProjectiveModel` (operators at zero, markers, cameras in one frame).
        trials: the trial data the model was fitted to; when given, the metric bundle adjustment
            fits the observed image points (outliers of the model excluded). Otherwise it fits
            the model's own predictions over trial-like motions (each joint over
            reference ± ``span`` rad in ``n_positions`` steps).
        refine: run the metric bundle adjustment (else the linear upgrade only).
        parallel_tol_deg: consecutive axes closer than this (degrees) are treated as parallel.

    Returns:
        `MetricResult`.

    Raises:
        ValueError: bad input, or a model from which no metric upgrade exists (all axes
            parallel, conic not recoverable).
    """
    ops, markers, P = _check_model(model)
    if not (isinstance(span, (int, float)) and span > 0):
        raise ValueError(f"span: expected a positive number of radians, got {span!r}")
    if int(n_positions) != n_positions or n_positions < 3:
        raise ValueError(f"n_positions: expected an integer >= 3, got {n_positions!r}")
    warn: list[str] = []
    n = ops.shape[0]
    types = list(model.joint_types)
    pris = np.array([t == PRISMATIC for t in types])
    if infer_joint_types(ops) != types:
        raise ValueError(
            f"model: joint_types {types} do not match its operators (a prismatic joint's "
            "operator is nilpotent, a revolute joint's is not)"
        )
    bad = [i for i, H in enumerate(ops) if not KINDS[types[i]].is_operator(H, 1e-6)]
    if bad:
        warn.append(
            f"operators of joints {[i + 1 for i in bad]} are not exact projective rotations / translations "
            f"(Ĥ³ ≠ -Ĥ or Ĥ² ≠ 0); the upgrade uses them as they are"
        )
    spans = np.where(pris, SLIDE_SPAN, float(span)) if isinstance(span, (int, float)) else span

    # 1.-3. Linear upgrades: π∞ and the conic from the operators at zero and at the reference
    # configuration (the main one), and from each set alone (alternative starts).
    sets = [ops]
    ref = model.reference_q
    if ref is not None and np.shape(ref) == (n,) and np.isfinite(ref).all() and np.abs(ref).max() > 0:
        sets.append(operators_at(ops, np.asarray(ref, dtype=float)))
    all_ops = np.concatenate(sets)
    ref_q = np.asarray(ref, dtype=float) if len(sets) > 1 else np.zeros(n)
    X_ref = markers @ forward(ops, ref_q).T  # seen by the cameras: in front of them
    H, info = linear_upgrade(all_ops, X_ref, P)
    if info["pi_cond"] > 0.3 and n >= 3:
        # One operator far from the others' plane at infinity: leave each joint out in turn.
        alt = []
        for j in range(n):
            try:
                alt.append((*linear_upgrade(np.concatenate([S[np.arange(n) != j] for S in sets]), X_ref, P), j))
            except (ValueError, np.linalg.LinAlgError):
                continue
        if alt:
            H_j, info_j, j = min(alt, key=lambda a: a[1]["pi_cond"])
            if info_j["pi_cond"] <= 0.3:
                warn.append(
                    f"joint {j + 1}'s operator does not share the other joints' plane at infinity "
                    f"(singular-value ratio {info['pi_cond']:.2f} with it, {info_j['pi_cond']:.2f} "
                    "without): left out of the linear upgrade"
                )
                H, info = H_j, info_j
    if info["pi_cond"] > 0.3:
        raise ValueError(
            "no metric upgrade: the plane at infinity is undetermined (all joint axes "
            "parallel, or operators far from metric rotations; singular-value ratio "
            f"{info['pi_cond']:.2f})"
        )
    if info["conic_ratio"] <= 1e-9:
        warn.append(
            f"the absolute conic from the operators is not positive definite (eigenvalue "
            f"ratio {info['conic_ratio']:.2g}): noise too large; clipped to definite"
        )
    if info["conic_cond"] > 0.3:
        warn.append(f"the absolute conic is poorly determined (singular-value ratio {info['conic_cond']:.2f})")
    if info["mirror_disagree"]:
        warn.append(
            "the cameras disagree on which side of them the markers are: the frame's orientation (mirror) is uncertain"
        )

    c_lin, w_lin, twist_err = twist_axes(ops, H)
    # Only the rotations' directions fix the absolute conic.
    n_dir = count_directions(w_lin[~pris])
    n_all = count_directions(twist_axes(all_ops, H)[1][~np.tile(pris, len(sets))])
    if n_all < 2:
        raise ValueError("no metric upgrade: all joint axes are parallel (one axis direction)")
    if n_dir < 3:
        ref_note = (
            f"the operators at the reference configuration ({count_directions(twist_axes(sets[1], H)[1][~pris])} "
            "distinct directions) and "
            if len(sets) > 1
            else ""
        )
        warn.append(
            f"only {n_dir} distinct axis directions at q = 0 (circular points alone need 3 "
            f"to fix the absolute conic); the upgrade also uses {ref_note}the operators' unit "
            f"rotation rate, with which 2 non-parallel axes suffice"
        )
    if twist_err.max() > 1e-2:
        warn.append(
            f"the linear upgrade leaves operators up to {twist_err.max():.2g} (relative) away "
            f"from metric twists (joint {int(np.argmax(twist_err)) + 1})"
        )
    m_lin, H_left = metric_start(H, ops, markers, P)
    linear = _summary(_placed(m_lin), m_lin.w, m_lin.K, parallel_tol_deg)

    m, refined, rms, n_pts, data = m_lin, False, float("nan"), 0, "none"
    if refine:
        if trials is not None:
            q, obs = _trial_observations(model, trials)
            data = "trials"
        else:
            q, obs = _synthetic_observations(model, ops, P, markers, spans, int(n_positions))
            data = "model predictions"
        n_params = 15 + 4 * n - int(pris.sum()) + 3 * markers.shape[0]
        if 2 * np.isfinite(obs).all(-1).sum() < 1.5 * n_params:
            warn.append(
                f"too few image points ({int(np.isfinite(obs).all(-1).sum())}) for the metric bundle "
                f"adjustment ({n_params} parameters): linear upgrade only"
            )
        else:
            # Starts, in three families: the linear upgrades (from all operators, their
            # algebraic refinement to exact twists, each operator set alone, each joint left
            # out) with the axes of their twists; the same upgrades with the axes fitted to the
            # markers' motions the model predicts; and (with trials) to the observed ones. The
            # bundle adjustment runs from the best start of each family (initial pixel RMS) and
            # keeps the lowest final RMS: one operator far from a metric rotation (a projective
            # fit in a poor minimum) or a noisy conic must not leave it in a wrong minimum.
            uppers = [H]
            H_alg = refine_upgrade(all_ops, H)
            if H_alg is not None:
                uppers.append(H_alg)
            subsets = sets if len(sets) > 1 else []
            if n >= 3:
                subsets = subsets + [np.concatenate([S[np.arange(n) != j] for S in sets]) for j in range(n)]
            for S in subsets:
                try:
                    H_s, info_s = linear_upgrade(S, X_ref, P)
                except (ValueError, np.linalg.LinAlgError):
                    continue
                if info_s["pi_cond"] < 0.3:
                    uppers.append(H_s)
            t_ref = trials.infer_reference_q() if trials is not None else None
            families: dict[str, list] = {"twists": [], "model motions": [], "observed motions": []}
            for H_s in uppers:
                try:
                    families["twists"].append(metric_start(H_s, ops, markers, P))
                    tracks = model_tracks(H_s, ops, markers, ref_q, spans)
                    families["model motions"].append(
                        metric_start(H_s, ops, markers, P, axes_from_tracks(tracks, ref_q, pris))
                    )
                    observed = trial_tracks(H_s, P, trials, obs) if trials is not None else None
                    if observed is not None and t_ref is not None:  # both from trials
                        families["observed motions"].append(
                            metric_start(H_s, ops, markers, P, axes_from_tracks(observed, t_ref, pris))
                        )
                except (ValueError, np.linalg.LinAlgError):
                    continue
            fits, best = [], float("inf")
            for name, starts in families.items():
                if not starts:
                    continue
                rms0 = np.array([rms_of(st[0], q, obs) for st in starts])
                if not np.isfinite(rms0).any():
                    continue
                k = int(np.nanargmin(rms0))
                best = min(best, float(rms0[k]))
                m_ba, rms_k, _, n_pts, _ = bundle(starts[k][0], q, obs)
                if np.isfinite(rms_k) and np.all(m_ba.K[:, [0, 1], [0, 1]] > 0):
                    fits.append((rms_k, name, m_ba))
            if fits and min(f[0] for f in fits) <= best + 1e-12:
                rms, _, m = min(fits, key=lambda f: f[0])
                refined = True
                P_m = np.stack([m.K[0] @ np.eye(3, 4), m.K[1] @ np.c_[m.R_right, m.t_right]])
                H_left = camera_upgrade(P, P_m)
                worst = max(f[0] for f in fits)
                if worst - rms > 0.05 + 0.5 * rms:
                    warn.append(
                        "the metric bundle adjustment has several minima ("
                        + ", ".join(f"{f[1]}: {f[0]:.3g} px" for f in fits)
                        + "); kept the best"
                    )
            else:
                warn.append(
                    f"the metric bundle adjustment did not improve the fit (start {best:.3g} px): linear upgrade kept"
                )
                rms = best
            floor = model.residual_rms_px if np.isfinite(model.residual_rms_px) else 0.0
            if data == "trials" and rms > 1.1 * floor + 0.02:
                warn.append(
                    f"the metric model fits the trials at {rms:.3g} px RMS, the projective "
                    f"model at {floor:.3g} px: a wrong minimum, or the data do not come from a "
                    "rigid arm with these joint types"
                )
            if data != "trials" and rms > max(0.4 * floor, 0.05):
                per = per_joint_rms(m, q, obs, n, int(n_positions))
                j = int(np.nanargmax(per))
                warn.append(
                    f"the metric model is {rms:.3g} px RMS from the projective model's predictions "
                    f"(the projective model fits its data at {floor:.3g} px; worst joint {j + 1}: "
                    f"{per[j]:.3g} px): the projective model is far from any metric arm, so the "
                    "result is unreliable; refine on the trial data (--trials) or recalibrate"
                )

    # 4. Geometry, base frame, outputs. A slide has a direction but no line of its own: it is
    # drawn through a point of the next axis (the DH convention for a prismatic joint).
    c_geo = _placed(m)
    g = chain_geometry(c_geo, m.w, parallel_tol_deg)
    scale = float(g.distances.max())
    if not scale > 1e-9 * max(np.ptp(m.c, axis=0).max(), 1e-12):
        warn.append("all consecutive axes intersect: link lengths cannot be normalised (baseline = 1)")
        scale = 1.0
    # A slide's velocity is the frame's length per metre of its reading: metric scale.
    speeds = np.linalg.norm(m.w, axis=1)
    metres_per_unit = float(np.median(scale / speeds[pris])) if pris.any() else float("nan")
    for i in g.parallel:
        warn.append(
            f"axes {i} and {i + 1} are parallel (angle {g.angles_deg[i]:.3g}°): their common "
            f"normal is not unique; the link length is the distance between the lines and "
            f"d_{i} is set to 0 by convention"
        )
    near = [i for i in range(n - 1) if i not in g.parallel and g.angles_deg[i] < NEAR_PARALLEL_DEG]
    if near:
        g_par = chain_geometry(m.c, m.w, NEAR_PARALLEL_DEG)
        for i in near:
            warn.append(
                f"axes {i} and {i + 1} are nearly parallel (angle {g.angles_deg[i]:.3g}°): their "
                f"common normal is ill-conditioned (link length {g.distances[i] / scale:.3g}); if "
                f"they are parallel, their distance is {g_par.distances[i] / scale:.3g}"
            )
    B = base_frame(c_geo, m.w, scale, parallel_tol_deg)
    R_b = B[:3, :3] * scale
    T_left = np.eye(4)
    T_right = np.eye(4)
    T_right[:3, :3] = m.R_right.T
    T_right[:3, 3] = -m.R_right.T @ m.t_right
    dh = g.dh.copy()
    dh[:, [0, 1]] /= scale
    # Canonical points of the axes: the foot of the common normal with the next axis (the
    # last axis: with the previous one), independent of any frame's origin.
    feet = np.r_[g.feet[:, 0], g.feet[-1:, 1]]
    return MetricResult(
        axis_angles_deg=g.angles_deg,
        link_lengths=g.distances / scale,
        K_left=m.K[0] / m.K[0][2, 2],
        K_right=m.K[1] / m.K[1][2, 2],
        T_world_left=pose_in(B, T_left),
        T_world_right=pose_in(B, T_right),
        axis_points=apply_similarity(B, feet),
        axis_dirs=unit(m.w) @ R_b.T,
        dh=dh,
        markers=apply_similarity(B, m.X),
        H_upgrade=B @ H_left,
        warnings=warn,
        parallel_pairs=[[i, i + 1] for i in g.parallel],
        n_directions=n_dir,
        twist_error=twist_err,
        refined=refined,
        rms_px=rms,
        n_points=n_pts,
        data=data,
        linear=linear,
        joint_types=types,
        slide_speeds=np.where(pris, speeds / scale, np.nan),
        metres_per_unit=metres_per_unit,
    )
