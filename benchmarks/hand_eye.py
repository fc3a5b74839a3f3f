"""The cameras in the robot's frame: OpenCV's hand-eye route against projkin (issue 26).

On the same simulated arm and cameras, each camera's pose in the URDF's base frame, measured
against the simulator's truth (position error in mm, rotation error in degrees, the worse of the
two cameras):

- **OpenCV hand-eye** (eye-to-hand): a 7 × 5 chessboard (6 × 4 inner corners, 30 mm squares) bolted
  to the flange where the marker plate is, its corners projected by the true cameras with the same
  image noise σ, at random configurations around the reference (±0.5 rad per joint, the board
  facing the camera); the TRUE intrinsics; ``cv2.solvePnP`` per pose, then
  ``cv2.calibrateRobotWorldHandEye`` (Shah's method) per camera with the URDF's forward kinematics.
  Its best case: true intrinsics, no lens, 24 corners per image, no detection bias.
- **projkin**: no board, no intrinsics: the trial motions (one joint at a time, ``positions`` per
  joint over ±0.6 rad) of the 4-marker plate, ``calibrate``, ``self_calibrate``, then
  ``metric --urdf``'s robot frame (projkin.metric.robot_frame).
- **ML bundle** (``metric --urdf --trials``): the maximum-likelihood fit given the URDF's
  kinematics to projkin's own image points (cameras' intrinsics and poses, markers on the flange):
  the best any method can do with those points; the default route's target is within 1.2× of it.

Both routes see the same number of images: poses = 6 × positions. Rigs: the RX90-like arm with
its default rig, the UR5 with a random rig, random 6R arms with random rigs (not tuned on).

    python benchmarks/hand_eye.py [--quick] [--sigmas 0.1 0.5] [--draws 1]

Writes benchmarks/results/hand_eye[_quick].md and .json.
"""

from __future__ import annotations

import warnings

import cv2
import numpy as np
from _common import Run, parser, stem, use_this_checkout, write_json, write_markdown
from scipy.spatial.transform import Rotation

use_this_checkout()

from projkin.estimation.calibration import calibrate
from projkin.geometry.urdf import parse_urdf
from projkin.metric import self_calibrate
from projkin.metric.robot_frame import robot_frame
from projkin.metric.std import robot_frame_std
from projkin.sim.scene import make_scene
from projkin.sim.trials import make_trials
from projkin.threads import limit_process_blas

RIGS = [("rx90", 0, False), ("ur5", 2, True), ("random6r", 3, True), ("random6r", 4, True)]
QUICK_RIGS = RIGS[:2]
POSITIONS = (9, 5, 3)  # per joint; poses = 6 × positions for both routes
SIGMAS = (0.1, 0.5)
BOARD = (6, 4, 0.03)  # inner corners across, down; square size (m)


def board_points(scene, board: str = "chessboard") -> np.ndarray:
    """(N, 3) target points in the flange frame: the chessboard's corners (centred on the marker
    plate, in its plane), or (``"plate"``) projkin's own 4 markers as the board."""
    if board == "plate":
        return scene.plate.points_world(np.eye(4))
    nx, ny, sq = BOARD
    gx, gy = np.meshgrid((np.arange(nx) - (nx - 1) / 2) * sq, (np.arange(ny) - (ny - 1) / 2) * sq)
    local = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size), np.ones(gx.size)]
    return (local @ scene.plate.T_flange_plate.T)[:, :3]


def board_poses(scene, n: int, sigma: float, rng, board: str = "chessboard") -> tuple[list, list]:
    """Per camera, [(T_base_flange, image points (N, 2))] at ``n`` random configurations where the
    whole board is seen by both cameras, facing each within 70°."""
    robot, rig = scene.robot, scene.rig
    X_f = board_points(scene, board)
    normal_f = scene.plate.T_flange_plate[:3, 2]
    lo = np.maximum(robot.q_reference - 0.5, robot.q_lower)
    hi = np.minimum(robot.q_reference + 0.5, robot.q_upper)
    out: list[list] = [[], []]
    tries = 0
    while len(out[0]) < n and tries < 200 * n:
        tries += 1
        q = rng.uniform(lo, hi)
        T = robot.T_world_flange(q)
        Xw = X_f @ T[:3, :3].T + T[:3, 3]
        uv = rig.project(Xw)
        if not np.isfinite(uv).all():
            continue
        nrm = T[:3, :3] @ normal_f
        to_cam = rig.centers - Xw.mean(0)
        cos = to_cam @ nrm / np.linalg.norm(to_cam, axis=1)
        if np.any(np.abs(cos) < np.cos(np.radians(70))):
            continue
        for c in range(2):
            out[c].append((T, uv[c] + rng.normal(0.0, sigma, uv[c].shape)))
    return out[0], out[1]


def hand_eye(scene, poses: list, K: np.ndarray, board: str = "chessboard") -> np.ndarray:
    """T_base_cam (4, 4) by solvePnP (true K) and calibrateRobotWorldHandEye (eye-to-hand)."""
    X_f = board_points(scene, board).astype(np.float64)
    R_w2c, t_w2c, R_b2g, t_b2g = [], [], [], []
    for T_bf, uv in poses:
        ok, rvec, tvec = cv2.solvePnP(X_f, uv.astype(np.float64), K, None, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            continue
        # Eye-to-hand as OpenCV's robot-world problem: the board is its "world", the flange its
        # "base", the robot base its "gripper" (cam_T_board = cam_T_base · base_T_flange · flange_T_board).
        R_w2c.append(cv2.Rodrigues(rvec)[0])
        t_w2c.append(tvec)
        R_b2g.append(T_bf[:3, :3])
        t_b2g.append(T_bf[:3, 3:])
    _, _, R_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(R_w2c, t_w2c, R_b2g, t_b2g)
    T_cam_base = np.eye(4)
    T_cam_base[:3, :3], T_cam_base[:3, 3] = R_g2c, t_g2c.ravel()
    return np.linalg.inv(T_cam_base)


def pose_error(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    mm = float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]) * 1000.0)
    return mm, float(np.degrees(Rotation.from_matrix(T[:3, :3] @ T_true[:3, :3].T).magnitude()))


def run_case(robot: str, seed: int, random_rig: bool, sigma: float, positions: int, draw: int) -> dict:
    limit_process_blas()
    rng = np.random.default_rng(1000 * seed + draw)
    scene = make_scene(robot, rng=np.random.default_rng(seed), random_rig=random_rig)
    truth = [scene.rig.T_world_left, scene.rig.T_world_right]
    chain = parse_urdf(scene.robot.urdf_xml, n_joints=scene.robot.n_joints)
    row = {"robot": robot, "seed": seed, "sigma": sigma, "positions": positions, "poses": 6 * positions,
           "draw": draw}
    # OpenCV: a board, true intrinsics; the chessboard, and projkin's 4 markers as the board.
    for board, key in (("chessboard", "opencv"), ("plate", "opencv4")):
        left, right = board_poses(scene, 6 * positions, sigma, rng, board)
        Ks = (scene.rig.K_left, scene.rig.K_right)
        e = [pose_error(hand_eye(scene, p, K, board), Tt) for p, K, Tt in zip((left, right), Ks, truth, strict=True)]
        row[f"{key}_mm"], row[f"{key}_deg"] = max(x[0] for x in e), max(x[1] for x in e)
    # projkin: the trial motions, nothing known but the URDF. Refined on the model's predictions
    # (`metric --urdf`), and on the trial images (`metric --urdf --trials`: the ML bundle).
    trials = make_trials(scene, n_positions=positions, sigma=sigma, rng=rng)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            model = calibrate(trials)
        except (ValueError, np.linalg.LinAlgError) as err:
            row["projkin_error"] = row["ml_error"] = f"calibrate: {err}"
            return row
        try:
            result = self_calibrate(model)
        except (ValueError, np.linalg.LinAlgError):
            result = None
        obs = np.stack([trials.left, trials.right])
        for key, kw in (("projkin", {}), ("ml", {"q": trials.q, "obs": obs})):
            try:
                frame = robot_frame(model, result, chain, **kw)
            except (ValueError, np.linalg.LinAlgError) as err:
                row[f"{key}_error"] = str(err)
                continue
            e = [pose_error(T, Tt) for T, Tt in zip(frame.T_base_cam, truth, strict=True)]
            row[f"{key}_mm"], row[f"{key}_deg"] = max(x[0] for x in e), max(x[1] for x in e)
            if key == "projkin" and model.uncertainty is not None:
                # The uncertainty one can trust: each camera's error in units of its own σ.
                std = robot_frame_std(model, frame, n=30, rng=np.random.default_rng(draw))
                row["z_mm"] = max(x[0] / s for x, s in zip(e, std["position_mm"], strict=True))
                row["z_deg"] = max(x[1] / s for x, s in zip(e, std["rotation_deg"], strict=True))
                row["std_mm"] = float(np.max(std["position_mm"]))
    return row


def fmt(v) -> str:
    return "–" if v is None or not np.isfinite(v) else (f"{v:.2f}" if v < 10 else f"{v:.1f}")


def table(rows: list[dict]) -> list[str]:
    lines = [
        "| arm (seed) | σ px | poses | OpenCV 24 mm | OpenCV 4 mm | projkin mm | ML mm "
        "| OpenCV 24 ° | OpenCV 4 ° | projkin ° | ML ° | projkin / ML (mm, °) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    keys = sorted({(r["robot"], r["seed"], r["sigma"], r["positions"]) for r in rows},
                  key=lambda k: (k[2], -k[3], k[0], k[1]))
    for robot, seed, sigma, pos in keys:
        rs = [r for r in rows if (r["robot"], r["seed"], r["sigma"], r["positions"]) == (robot, seed, sigma, pos)]

        def med(k, rs=rs):
            v = [r[k] for r in rs if k in r]
            return float(np.median(v)) if v else float("nan")

        ratio = f"{med('projkin_mm') / med('ml_mm'):.2f}, {med('projkin_deg') / med('ml_deg'):.2f}"
        lines.append(
            f"| {robot} ({seed}) | {sigma:g} | {6 * pos} | {fmt(med('opencv_mm'))} | {fmt(med('opencv4_mm'))} | "
            f"{fmt(med('projkin_mm'))} | {fmt(med('ml_mm'))} | {fmt(med('opencv_deg'))} | {fmt(med('opencv4_deg'))} | "
            f"{fmt(med('projkin_deg'))} | {fmt(med('ml_deg'))} | {ratio} |"
        )
    return lines


def uncertainty_check(draws: int, sigma: float = 0.1) -> dict:
    """Over ``draws`` noise draws on the RX90 with its default rig (54 images): each camera's RMS
    true error against the mean σ that `metric --urdf` states (the model's covariance)."""
    scene = make_scene("rx90", rng=np.random.default_rng(0))
    chain = parse_urdf(scene.robot.urdf_xml, n_joints=scene.robot.n_joints)
    truth = [scene.rig.T_world_left, scene.rig.T_world_right]
    err, std = [], []
    for d in range(draws):
        trials = make_trials(scene, sigma=sigma, rng=np.random.default_rng(100 + d))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = calibrate(trials)
            frame = robot_frame(model, self_calibrate(model), chain)
            s = robot_frame_std(model, frame, n=30, rng=np.random.default_rng(d))
        err.append([pose_error(T, Tt) for T, Tt in zip(frame.T_base_cam, truth, strict=True)])
        std.append(np.c_[s["position_mm"], s["rotation_deg"]])
    e, sd = np.array(err), np.array(std)  # (draws, 2 cameras, mm/deg)
    return {"draws": draws, "sigma": sigma, "rms_error": np.sqrt(np.mean(e**2, axis=0)).tolist(),
            "mean_std": np.mean(sd, axis=0).tolist()}


def z_line(rows: list[dict]) -> str:
    z = [(r["z_mm"], r["z_deg"]) for r in rows if "z_mm" in r]
    if not z:
        return "none."
    a = np.array(z)
    return (
        f"position median {np.median(a[:, 0]):.2f} σ (largest {a[:, 0].max():.2f} σ), rotation median "
        f"{np.median(a[:, 1]):.2f} σ (largest {a[:, 1].max():.2f} σ), {len(a)} cases. σ is the RMS of the 3-D "
        "error (and of the rotation angle), so values near 1 say it is right; the worse of the two cameras is shown."
    )


def main() -> None:
    ap = parser(__doc__, quick="two rigs, one draw")
    ap.add_argument("--sigmas", type=float, nargs="*", default=list(SIGMAS), metavar="PX")
    ap.add_argument("--draws", type=int, default=1)
    args = ap.parse_args()
    run = Run(__file__)
    rigs = QUICK_RIGS if args.quick else RIGS
    rows = []
    for sigma in args.sigmas:
        for positions in POSITIONS:
            for robot, seed, rr in rigs:
                for draw in range(args.draws):
                    row = run_case(robot, seed, rr, sigma, positions, draw)
                    rows.append(row)
                    print({k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()}, flush=True)
    check = uncertainty_check(4 if args.quick else 12)
    print(check, flush=True)
    wins = [r for r in rows if "projkin_mm" in r]
    lines = [
        "# Cameras in the robot's frame: OpenCV hand-eye against projkin",
        "",
        "Each camera's pose in the URDF's base frame against the simulator's truth; the worse camera of the "
        "pair, median over draws. **OpenCV 24**: a chessboard (24 corners) on the flange, the TRUE intrinsics, "
        "`solvePnP` + `calibrateRobotWorldHandEye` at random poses; **OpenCV 4**: the same with projkin's 4 "
        "markers as the board. **projkin**: the 4-marker plate's trial "
        "motions, no board, no intrinsics (`calibrate`, `metric --urdf`: refined on the model's predictions). "
        "**ML**: the maximum-likelihood bundle given the URDF on projkin's own image points (`metric --urdf "
        "--trials`; the best possible with them). Same σ, same number of images.",
        "",
        *table(rows),
        "",
        f"projkin is more accurate than OpenCV with the chessboard in position in "
        f"{sum(r['projkin_mm'] < r['opencv_mm'] for r in wins)} of {len(wins)} cases and in rotation in "
        f"{sum(r['projkin_deg'] < r['opencv_deg'] for r in wins)}; than OpenCV with the same 4 markers in position in "
        f"{sum(r['projkin_mm'] < r['opencv4_mm'] for r in wins)} and in rotation in "
        f"{sum(r['projkin_deg'] < r['opencv4_deg'] for r in wins)}; within 1.2× of the ML bundle in position in "
        f"{sum(r['projkin_mm'] <= 1.2 * r['ml_mm'] for r in wins if 'ml_mm' in r)} and in rotation in "
        f"{sum(r['projkin_deg'] <= 1.2 * r['ml_deg'] for r in wins if 'ml_deg' in r)}; "
        f"{len(rows) - len(wins)} of {len(rows)} fits on the model's predictions failed.",
        "",
        "The uncertainty: the worse camera's true error in units of its standard deviation from the model's "
        "covariance (`metric --urdf`'s `position_std_mm`, `rotation_std_deg`), over all cases where the fit held: "
        + z_line(wins),
        "",
        f"Over {check['draws']} noise draws (σ = {check['sigma']:g} px) on the RX90 with its default rig and 54 images, "
        "RMS true error against the mean stated σ: "
        + "; ".join(
            f"{cam} camera {e[0]:.2f} mm against {s[0]:.2f} mm, {e[1]:.3f}° against {s[1]:.3f}°"
            for cam, e, s in zip(("left", "right"), check["rms_error"], check["mean_std"], strict=True)
        )
        + ".",
    ]
    for key, what in (("projkin", "metric --urdf"), ("ml", "metric --urdf --trials")):
        lines += [f"- {what} failed: {r['robot']} ({r['seed']}), σ {r['sigma']}, {r['poses']} poses: "
                  f"{r[key + '_error']}" for r in rows if key + "_error" in r]
    out = args.out
    name = stem("hand_eye", args.quick)
    meta = run.meta()
    write_json(out / f"{name}.json", {"uncertainty_check": check, "rows": rows}, meta, one_line="rows")
    write_markdown(out / f"{name}.md", lines, meta)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
