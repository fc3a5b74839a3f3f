"""The cameras in the robot's own frame, in metres, from a projective model and the robot's URDF.

`projkin.metric.self_calibrate` recovers the arm's axis lines and the cameras up to a similarity
(docs/method.md §6); the URDF (`projkin.geometry.urdf.UrdfChain`) knows the same axes in the base
link's frame, in metres. Two steps:

1. **Starts.** The similarity that carries the recovered axis lines onto the URDF's at the
   model's reference configuration, where the trial motions were (`align_axes`: the rotation
   from the axis directions, then scale and translation from the lines, each line giving two
   linear equations); and, needing no self-calibration, the URDF's own upgrade of the model's
   frame (`urdf_start`: ``H Ĥ_i = T_i H``, linear in H), which holds where a short trial's metric
   upgrade is poor.
2. **Refinement** (`robot_bundle`): with the URDF's kinematics fixed, the only unknowns are each
   camera's intrinsics (fx, fy, cx, cy; zero skew) and pose, and the markers in the tip link's
   frame; they are fitted (Levenberg–Marquardt) to the projective model's own pinhole
   predictions over trial motions about its reference (or at the given configurations), from
   each start, keeping the better fit. The alignment alone stops near 0.2°: an error of the
   principal point looks like a rotation of the camera, and only the images tell them apart.
   Fitted to measured image points instead, the same bundle is the maximum-likelihood estimate
   given the URDF (the benchmarks' yardstick).

The uncertainty (`pose_spread`) carries models drawn from the projective fit's covariance
(docs/uncertainty.md) through the refinement, linearised at its solution: one least-squares step
per drawn model. Pure numpy/scipy; shapes in the docstrings; bad input raises ``ValueError``.

Every camera of the model is fitted (docs/interface.md, "More than two cameras"): a camera after
the first two starts from its matrix in the self-calibration's metric frame (`camera_in_frame`,
through the upgrade) or the URDF's upgrade, like the first two.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from projkin.geometry.joints import PRISMATIC
from projkin.geometry.kinematics import forward
from projkin.geometry.urdf import UrdfChain, joint_motion
from projkin.metric.geometry import MetricResult, camera_in_frame
from projkin.metric.linalg import twist_matrices, unit
from projkin.metric.upgrade import decompose_camera

TRIAL_SPAN = 0.6  # rad, half-range of the trial-like motions whose predictions are fitted
SLIDE_SPAN = 0.15  # m, the same for a slide
TRIAL_POSITIONS = 9
MISMATCH_PX = 1.0  # the URDF's kinematics fit the model's predictions worse: another robot's URDF
CAMERA_PARAMS = 10  # rotation vector 3, translation 3, fx, fy, cx, cy


@dataclass
class Alignment:
    """The similarity ``x_base = scale R x + t`` from the metric frame to the base link's frame.

    Attributes:
        scale: metres per unit of the metric frame; R (3, 3); t (3,) metres.
        direction_rms_deg: RMS angle between the mapped axis directions and the URDF's.
        line_rms_m: RMS distance of the mapped axis points from the URDF's lines (revolute axes).
    """

    scale: float
    R: np.ndarray
    t: np.ndarray
    direction_rms_deg: float
    line_rms_m: float

    def matrix(self) -> np.ndarray:
        G = np.eye(4)
        G[:3, :3], G[:3, 3] = self.scale * self.R, self.t
        return G


@dataclass
class RobotFrame:
    """The cameras and markers in the base link's frame.

    Attributes:
        T_base_cam: (C, 4, 4) camera-to-base poses (OpenCV camera frames), metres.
        K: (C, 3, 3) intrinsics (zero skew).
        markers_tip: (M, 3) markers in the tip link's frame, metres.
        rms_px: RMS pixel distance to the points fitted; n_points: their number.
        aligned: (C, 4, 4) the poses of the kept fit's start (before refinement).
        alignment: the `Alignment` of the self-calibration's axes (None without one).
        warnings: problems found, human readable.
        cameras: the cameras' names (the model's), in the order of the arrays.
    """

    T_base_cam: np.ndarray
    K: np.ndarray
    markers_tip: np.ndarray
    rms_px: float
    n_points: int
    aligned: np.ndarray
    alignment: Alignment | None
    warnings: list[str] = field(default_factory=list)
    jacobian: np.ndarray | None = field(default=None, repr=False)  # (N, P) at the solution
    used: np.ndarray | None = field(default=None, repr=False)  # (C, S, M) points fitted
    q: np.ndarray | None = field(default=None, repr=False)  # (S, n) their configurations
    target: np.ndarray | None = field(default=None, repr=False)  # (C, S, M, 2) the points fitted
    start: str = ""  # the start the kept fit came from
    data: str = "model predictions"  # or "image points"
    cameras: list[str] = field(default_factory=lambda: ["left", "right"])


def _metric_motions(result: MetricResult, q: np.ndarray) -> np.ndarray:
    """(n + 1, 4, 4) products of the metric model's joint motions before each joint (and all of
    them, last) at ``q (n,)``, in the metric frame."""
    types = result.joint_types or ["revolute"] * len(result.axis_dirs)
    pris = np.array([t == PRISMATIC for t in types], dtype=bool)
    speeds = np.full(len(pris), np.nan) if result.slide_speeds is None else np.asarray(result.slide_speeds)
    out = [np.eye(4)]
    for i, (c, w) in enumerate(zip(result.axis_points, result.axis_dirs, strict=True)):
        if pris[i]:
            speed = speeds[i] if np.isfinite(speeds[i]) else 1.0
            M = joint_motion(unit(w), np.array([q[i] * speed]), True)[0]
        else:
            M = np.eye(4)
            R = joint_motion(unit(w), np.array([q[i]]), False)[0][:3, :3]
            M[:3, :3], M[:3, 3] = R, c - R @ c
        out.append(out[-1] @ M)
    return np.stack(out)


def align_axes(result: MetricResult, chain: UrdfChain, q_ref: np.ndarray) -> Alignment:
    """The similarity carrying the recovered axis lines onto the URDF's at ``q_ref (n,)``.

    Raises ValueError when the joint counts differ or the axes cannot fix it (fewer than two
    axis directions, or all revolute axes through one point).
    """
    n = chain.n_joints
    if len(result.axis_dirs) != n:
        raise ValueError(f"the model has {len(result.axis_dirs)} joints, the URDF's chain {n}")
    q_ref = np.asarray(q_ref, dtype=float)
    L = _metric_motions(result, q_ref)
    w = np.einsum("nij,nj->ni", L[:-1, :3, :3], unit(result.axis_dirs))
    c = np.einsum("nij,nj->ni", L[:-1, :3, :3], result.axis_points) + L[:-1, :3, 3]
    p_u, w_u = chain.axis_lines(q_ref)
    U, s, Vt = np.linalg.svd(w_u.T @ w)
    if s[1] < 1e-6 * s[0]:
        raise ValueError("the joint axes have one direction only: their lines cannot fix the robot frame")
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    rev = np.array([t != PRISMATIC for t in chain.joint_types])
    rows, rhs = [], []
    for i in np.flatnonzero(rev):
        Pn = np.eye(3) - np.outer(w_u[i], w_u[i])  # across URDF axis i
        rows.append(np.c_[Pn @ R @ c[i], Pn])
        rhs.append(Pn @ p_u[i])
    A, b = np.vstack(rows), np.concatenate(rhs)
    sv = np.linalg.svd(A, compute_uv=False)
    if len(rows) < 2 or sv[-1] < 1e-9 * sv[0]:
        raise ValueError(
            "the revolute axes cannot fix the robot frame's scale (fewer than two, or all through one point)"
        )
    x = np.linalg.lstsq(A, b, rcond=None)[0]
    scale, t = float(x[0]), x[1:]
    if not scale > 0:
        raise ValueError(f"the recovered axes do not match the URDF's (scale {scale:.3g} m per unit)")
    ang = np.degrees(np.arccos(np.clip(np.sum((w @ R.T) * w_u, axis=1), -1.0, 1.0)))
    resid = (A @ x - b).reshape(-1, 3)
    return Alignment(scale, R, t, float(np.sqrt(np.mean(ang**2))), float(np.sqrt(np.mean(np.sum(resid**2, 1)))))


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def aligned_start(
    result: MetricResult, chain: UrdfChain, q_ref: np.ndarray, more: tuple = ()
) -> tuple[Alignment, np.ndarray, np.ndarray]:
    """(`Alignment`, camera-to-base poses (C, 4, 4), markers in the tip frame (M, 3)) from the
    metric result mapped by the alignment: its two cameras, then the camera-to-metric-frame poses
    (4, 4) of ``more`` (the cameras after the first two)."""
    al = align_axes(result, chain, q_ref)
    T = []
    for Tw in (result.T_world_left, result.T_world_right, *more):
        T.append(_pose(al.R @ Tw[:3, :3], al.scale * al.R @ Tw[:3, 3] + al.t))
    X_ref = _metric_motions(result, np.asarray(q_ref, dtype=float))[-1]
    Xw = result.markers @ X_ref[:3, :3].T + X_ref[:3, 3]
    Xb = al.scale * Xw @ al.R.T + al.t
    tip = chain.tip_poses(np.asarray(q_ref, dtype=float)[None])[0]
    X_tip = (Xb - tip[:3, 3]) @ tip[:3, :3]
    return al, np.stack(T), X_tip


def urdf_start(model, chain: UrdfChain) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(camera-to-base poses (C, 4, 4), intrinsics (C, 3, 3), markers in the tip frame (M, 3)) of
    every camera of the model from the URDF alone: the upgrade H from the model's frame to the
    base frame solves ``H Ĥ_i = T_i H`` for every joint (Ĥ_i the model's operator, T_i the URDF's
    twist at q = 0: both unit-rate generators of the same motion), linear in H. It needs no
    self-calibration, so it holds where the metric upgrade of a short trial is poor."""
    ops = np.asarray(model.operators, dtype=float)
    p, u = chain.axis_lines(np.zeros(chain.n_joints))
    pris = np.array([t == PRISMATIC for t in chain.joint_types])
    T = twist_matrices(u, p, pris)
    rows = []
    for Hi, Ti in zip(ops, T, strict=True):
        # vec(H Ĥ) − vec(T H) = (Ĥᵀ ⊗ I − I ⊗ T) vec(H) (column-major vec), per joint on one scale.
        rows.append((np.kron(Hi.T, np.eye(4)) - np.kron(np.eye(4), Ti)) / max(np.linalg.norm(Ti), 1e-12))
    H = np.linalg.svd(np.vstack(rows))[2][-1].reshape(4, 4, order="F")
    Y = np.asarray(model.markers, dtype=float) @ H.T
    if not np.all(np.abs(Y[:, 3]) > 1e-12 * np.abs(Y).max()):
        raise ValueError("the URDF's twists give no finite upgrade of the model's frame")
    X_base = Y[:, :3] / Y[:, 3:]
    poses, Ks = [], []
    for P in _all_cameras(model):
        K, R, t = decompose_camera(P @ np.linalg.inv(H))
        if np.median((X_base @ R.T + t)[:, 2]) < 0:  # the sign of H: markers in front of the camera
            K, R, t = decompose_camera(-P @ np.linalg.inv(H))
        poses.append(_pose(R.T, -R.T @ t))
        Ks.append(K)
    tip = chain.tip_poses(np.zeros((1, chain.n_joints)))[0]
    return np.stack(poses), np.stack(Ks), (X_base - tip[:3, 3]) @ tip[:3, :3]


def trial_configurations(q_ref: np.ndarray, joint_types: list[str], span: float = TRIAL_SPAN, k: int = TRIAL_POSITIONS):
    """(n k, n) trial-like motions: each joint over reference ± span (a slide ± `SLIDE_SPAN`)."""
    q_ref = np.asarray(q_ref, dtype=float)
    n = len(q_ref)
    qs = []
    for i in range(n):
        q = np.tile(q_ref, (k, 1))
        half = SLIDE_SPAN if joint_types[i] == PRISMATIC else span
        q[:, i] += np.linspace(-half, half, k)
        qs.append(q)
    return np.concatenate(qs)


def _all_cameras(model) -> list[np.ndarray]:
    """(3, 4) matrices of every camera of the model, in its order (the first two for a model
    without ``camera_names``)."""
    if hasattr(model, "all_cameras"):
        return [np.asarray(P, dtype=float) for P in model.all_cameras()]
    return [np.asarray(model.P_left, dtype=float), np.asarray(model.P_right, dtype=float)]


def model_pinhole(model, q: np.ndarray) -> np.ndarray:
    """(C, S, M, 2) pinhole images the projective model predicts at ``q (S, n)`` in each of its C
    cameras: NaN behind a camera or outside the image (the lens is not applied: the cameras
    fitted are pinhole)."""
    ops, markers = np.asarray(model.operators, dtype=float), np.asarray(model.markers, dtype=float)
    X = np.einsum("sij,mj->smi", forward(ops, np.asarray(q, dtype=float)), markers)
    ref = np.zeros(ops.shape[0]) if model.reference_q is None else np.asarray(model.reference_q, dtype=float)
    X_ref = markers @ forward(ops, ref).T
    w, h = model.image_size
    out = []
    for P in _all_cameras(model):
        m = X @ P.T
        sign = np.sign(X_ref @ P[2])[None]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = m[..., :2] / m[..., 2:]
        bad = (m[..., 2] * sign <= 0) | (uv[..., 0] < -0.5) | (uv[..., 1] < -0.5) | (uv[..., 0] > w - 0.5)
        uv[bad | (uv[..., 1] > h - 0.5)] = np.nan
        out.append(uv)
    return np.stack(out)


def _pack(T_base_cam: np.ndarray, K: np.ndarray, X_tip: np.ndarray) -> np.ndarray:
    parts = []
    for T, Kc in zip(T_base_cam, K, strict=True):
        R_cb = T[:3, :3].T  # base → camera
        parts += [Rotation.from_matrix(R_cb).as_rotvec(), -R_cb @ T[:3, 3], [Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2]]]
    return np.concatenate([np.concatenate(parts), np.ravel(X_tip)])


def _unpack(x: np.ndarray, C: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(R_cam_base (..., C, 3, 3), t_cam_base (..., C, 3), K (..., C, 3, 3), X_tip (..., M, 3)) of
    parameter vectors x (..., P)."""
    lead = x.shape[:-1]
    cams = x[..., : CAMERA_PARAMS * C].reshape(lead + (C, CAMERA_PARAMS))
    R = Rotation.from_rotvec(cams[..., :3].reshape(-1, 3)).as_matrix().reshape(lead + (C, 3, 3))
    K = np.zeros(lead + (C, 3, 3))
    K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2] = cams[..., 6], cams[..., 7], cams[..., 8], cams[..., 9]
    K[..., 2, 2] = 1.0
    return R, cams[..., 3:6], K, x[..., CAMERA_PARAMS * C :].reshape(lead + (-1, 3))


def project_robot(x: np.ndarray, tips: np.ndarray, C: int) -> np.ndarray:
    """(..., C, S, M, 2) pixels of parameter vectors x (..., P) given the tip poses (S, 4, 4)."""
    R, t, K, X = _unpack(x, C)
    Xb = np.einsum("sij,...mj->...smi", tips[:, :3, :3], X) + tips[:, None, :3, 3]  # (..., S, M, 3)
    Xc = np.einsum("...cij,...smj->...csmi", R, Xb) + t[..., :, None, None, :]
    uvw = np.einsum("...cij,...csmj->...csmi", K, Xc)
    with np.errstate(divide="ignore", invalid="ignore"):
        return uvw[..., :2] / uvw[..., 2:]


def _solution(x: np.ndarray, C: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    R, t, K, X = _unpack(x, C)
    T = np.stack([_pose(Rc.T, -Rc.T @ tc) for Rc, tc in zip(R, t, strict=True)])
    return T, K, X


def robot_bundle(
    chain: UrdfChain,
    q: np.ndarray,
    obs: np.ndarray,
    T_base_cam: np.ndarray,
    K: np.ndarray,
    X_tip: np.ndarray,
    max_iter: int = 25,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, np.ndarray, np.ndarray]:
    """Cameras and markers fitted to image points given the URDF's kinematics.

    Args:
        chain: the URDF's chain; q (S, n) configurations; obs (C, S, M, 2) pinhole image points
            (NaN: not used); T_base_cam (C, 4, 4), K (C, 3, 3), X_tip (M, 3): the start.

    Returns:
        ``(T_base_cam (C, 4, 4), K (C, 3, 3), X_tip (M, 3), rms_px, jacobian (N, P), used (C, S, M))``.
    """
    obs = np.asarray(obs, dtype=float)
    C = obs.shape[0]
    if obs.ndim != 4 or obs.shape[-1] != 2 or obs.shape[1] != len(q) or T_base_cam.shape != (C, 4, 4):
        raise ValueError(f"obs: expected (C, S, M, 2) for {len(q)} configurations and {len(T_base_cam)} cameras")
    tips = chain.tip_poses(q)
    used = np.isfinite(obs).all(-1)
    n_params = CAMERA_PARAMS * C + 3 * obs.shape[2]
    if 2 * used.sum() < 2 * n_params:
        raise ValueError(f"too few image points ({int(used.sum())}) to fit the cameras in the robot frame")

    def batch(xs):
        r = (project_robot(xs, tips, C)[:, used] - obs[used]).reshape(len(xs), -1)
        return np.where(np.isfinite(r), r, 1e3)

    def fun(x):
        return batch(x[None])[0]

    def jac(x):  # forward differences, all parameters in one batched evaluation
        h = 1e-6 * np.maximum(1.0, np.abs(x))
        F = batch(np.vstack([x, x + np.diag(h)]))
        return ((F[1:] - F[0]) / h[:, None]).T

    x0 = _pack(T_base_cam, K, X_tip)
    sol = least_squares(fun, x0, jac=jac, method="lm", x_scale="jac", max_nfev=max_iter)
    rms = float(np.sqrt(np.mean(np.sum(sol.fun.reshape(-1, 2) ** 2, axis=1))))
    T, Kf, X = _solution(sol.x, C)
    return T, Kf, X, rms, sol.jac, used


def robot_frame(
    model,
    result: MetricResult | None,
    chain: UrdfChain,
    q: np.ndarray | None = None,
    obs: np.ndarray | None = None,
) -> RobotFrame:
    """The cameras in the URDF's base frame: `robot_bundle` on the model's pinhole predictions at
    ``q (S, n)`` (default: trial-like motions about the reference), or on the pinhole image points
    ``obs (C, S, M, 2)`` of the model's C cameras when given, from two starts — the
    self-calibration ``result`` aligned with the URDF (`aligned_start`) and the URDF's own upgrade
    (`urdf_start`) — keeping the better fit.

    Raises ValueError when the joints differ, or when neither start lets the URDF's kinematics
    explain the model's predictions (another arm, joints in another order or sign)."""
    n = chain.n_joints
    if model.n_joints != n:
        raise ValueError(
            f"the model has {model.n_joints} joints, the URDF's chain {n} ({', '.join(chain.joint_names)})"
        )
    if list(model.joint_types) != list(chain.joint_types):
        raise ValueError(f"joint types: the model's {list(model.joint_types)}, the URDF's {chain.joint_types}")
    ref = model.reference_q
    q_ref = np.zeros(n) if ref is None or np.shape(ref) != (n,) else np.asarray(ref, dtype=float)
    if q is None:
        q = trial_configurations(q_ref, list(chain.joint_types))
    q = np.asarray(q, dtype=float)
    target = model_pinhole(model, q) if obs is None else np.asarray(obs, dtype=float)
    warn: list[str] = []
    starts, al = [], None
    if result is not None:
        try:
            # The cameras after the first two through the self-calibration's upgrade.
            more = [camera_in_frame(P, result.H_upgrade) for P in _all_cameras(model)[2:]]
            al, T0, X0 = aligned_start(result, chain, q_ref, tuple(T for _, T in more))
            starts.append(("aligned axes", T0, np.stack([result.K_left, result.K_right] + [K for K, _ in more]), X0))
        except ValueError as e:
            warn.append(f"the self-calibration's axes cannot be aligned with the URDF's ({e}): its own upgrade used")
    try:
        starts.append(("URDF upgrade", *urdf_start(model, chain)))
    except (ValueError, np.linalg.LinAlgError):
        pass
    if not starts:
        raise ValueError("no start for the cameras in the robot frame (neither the axes nor the URDF's upgrade)")
    fits = []
    for name, T0, K0, X0 in starts:
        try:
            fits.append((robot_bundle(chain, q, target, T0, K0, X0), name, T0))
        except (ValueError, np.linalg.LinAlgError):
            continue
    if not fits:
        raise ValueError("the cameras in the robot frame could not be fitted (too few image points?)")
    (T, K, X, rms, J, used), name, T_start = min(fits, key=lambda f: f[0][3])
    floor = model.residual_rms_px if np.isfinite(model.residual_rms_px) else 0.0
    if obs is not None and rms > max(MISMATCH_PX, 3 * floor):
        raise ValueError(
            f"the URDF's ({chain.robot_name}) kinematics fit the image points only to {rms:.3g} px RMS (the model "
            f"fits them at {floor:.3g} px): not this arm, or joints in another order, sign or zero, or no good start "
            "(a model far from any rigid arm)"
        )
    if obs is None and rms > max(MISMATCH_PX, 10 * floor):
        raise ValueError(
            f"the URDF's ({chain.robot_name}) kinematics explain the model's predictions only to {rms:.3g} px RMS "
            f"(the model fits its data at {floor:.3g} px): not this arm, or joints in another order, sign or zero "
            "(or a model far from any rigid arm: fit the trial images instead, with --trials)"
        )
    if al is not None and (al.direction_rms_deg > 3.0 or al.line_rms_m > 0.02):
        warn.append(
            f"the self-calibration's axes are {al.direction_rms_deg:.2g}° and {1000 * al.line_rms_m:.3g} mm RMS from "
            f"the URDF's after alignment (a poor metric upgrade: short trial motions?); kept the fit from the {name}"
        )
    if obs is None and rms > max(0.3 * floor, 0.05):
        warn.append(
            f"the URDF's kinematics fit the model's predictions at {rms:.3g} px RMS (the model fits its data at "
            f"{floor:.3g} px): the URDF or its joint zeros may not be this robot's"
        )
    data = "model predictions" if obs is None else "image points"
    names = list(getattr(model, "camera_names", ["left", "right"]))
    return RobotFrame(T, K, X, rms, int(used.sum()), T_start, al, warn, J, used, q, target, name, data, names)


def pose_spread(frame: RobotFrame, sampled_predictions: list[np.ndarray]) -> dict:
    """Standard deviations of the camera poses over drawn models, linearised at the solution.

    Args:
        frame: a `RobotFrame` fitted to a model's predictions.
        sampled_predictions: per drawn model, its pinhole predictions (C, S, M, 2) at ``frame.q``.

    Returns:
        ``{"position_mm": (C,) RMS 3-D error of the camera centre, "position_mm_xyz": (C, 3),
        "rotation_deg": (C,) RMS rotation angle, "n_samples": k}``.
    """
    if frame.jacobian is None or frame.used is None:
        raise ValueError("frame: no Jacobian (not fitted by robot_bundle)")
    J, used = frame.jacobian, frame.used
    C = used.shape[0]
    x = _pack(frame.T_base_cam, frame.K, frame.markers_tip)
    assert frame.target is not None
    nominal = frame.target[used]  # the data fitted: a drawn model moves them by d
    dpos, drot = [], []
    for pred in sampled_predictions:
        d = np.asarray(pred, dtype=float)[used] - nominal
        if not np.isfinite(d).all():
            continue
        dx = np.linalg.lstsq(J, d.ravel(), rcond=None)[0]
        T, _, _ = _solution(x + dx, C)
        dpos.append((T[:, :3, 3] - frame.T_base_cam[:, :3, 3]) * 1000.0)
        drot.append(
            [
                np.degrees(Rotation.from_matrix(Ti[:3, :3] @ T0[:3, :3].T).magnitude())
                for Ti, T0 in zip(T, frame.T_base_cam, strict=True)
            ]
        )
    if len(dpos) < 2:
        raise ValueError(f"pose_spread: only {len(dpos)} drawn models could be used")
    P, A = np.array(dpos), np.array(drot)
    return {
        "position_mm": np.sqrt(np.mean(np.sum(P**2, axis=2), axis=0)),
        "position_mm_xyz": np.sqrt(np.mean(P**2, axis=0)),
        "rotation_deg": np.sqrt(np.mean(A**2, axis=0)),
        "n_samples": len(dpos),
    }


def noise_spread(frame: RobotFrame, n: int = 40, rng: np.random.Generator | None = None) -> dict:
    """`pose_spread` of a fit to measured points under fresh image noise of the fit's own residual
    (σ per coordinate = RMS / √2): the maximum-likelihood fit's uncertainty."""
    if frame.target is None:
        raise ValueError("frame: no fitted points")
    rng = np.random.default_rng(0) if rng is None else rng
    sigma = frame.rms_px / np.sqrt(2.0)
    return pose_spread(frame, [frame.target + rng.normal(0.0, sigma, frame.target.shape) for _ in range(n)])
