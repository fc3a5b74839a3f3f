"""``projkin metric --urdf`` and ``projkin export`` (docs/interface.md, "From a robot's recordings
to the robot's frame"): every camera of the model in the URDF's base link frame, in metres, with
their uncertainty (`projkin.metric.robot_frame`), and written for tf, URDF, OpenCV and ROS."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

from projkin import io as pio
from projkin.cli.common import EXIT_OK, CommandError, check_output, load_matching_trials, module
from projkin.model import ProjectiveModel
from projkin.trials import TrialData

STD_SAMPLES = 30
EXPORT_KINDS = ("urdf", "tf", "opencv", "ros")


def add_urdf_arguments(p: argparse.ArgumentParser) -> None:
    """``--urdf`` and ``--base-link`` (metric and export)."""
    p.add_argument(
        "--urdf",
        metavar="ROBOT.urdf",
        default=None,
        help="the robot's URDF: add each camera's pose in its base link frame, in metres (\"T_base_<name>\")",
    )
    p.add_argument(
        "--base-link", metavar="LINK", default=None, help="the frame of the poses (default: the URDF's root link)"
    )


def add_export_parser(sub) -> None:
    e = sub.add_parser(
        "export",
        help="the cameras in the robot's frame for URDF, tf, OpenCV or ROS",
        description="Write the cameras in the URDF's base frame: --to urdf (a URDF fragment), tf (JSON "
        "frames), opencv (a folder of FileStorage YAML, one per camera) or ros (a folder of "
        "camera_calibration YAML, plumb_bob).",
    )
    e.add_argument("model", metavar="MODEL.json")
    add_urdf_arguments(e)
    e.add_argument("--to", choices=EXPORT_KINDS, required=True, help="the format")
    e.add_argument("-o", "--output", metavar="PATH", required=True, help="file (urdf, tf; '-' for stdout) or folder")
    e.add_argument(
        "--trials",
        metavar="TRIALS.json",
        default=None,
        help="the model's trial data: their configurations for the refinement and their image points "
        "for the region the distortion is fitted over (default: the model's predictions over trial motions)",
    )
    e.set_defaults(func=cmd_export)


def _chain(args: argparse.Namespace, model: ProjectiveModel):
    urdf = module("projkin.geometry.urdf")
    path = Path(args.urdf)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise CommandError(f"{args.urdf}: cannot read the URDF: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise CommandError(f"{args.urdf}: not a text file") from None
    try:
        return urdf.parse_urdf(text, base_link=args.base_link, n_joints=model.n_joints)
    except ValueError as e:
        raise CommandError(f"{args.urdf}: {e}") from None


def trial_points(model: ProjectiveModel, trials: TrialData) -> np.ndarray:
    """(C, S, M, 2) the trials' image points of each of the model's C cameras through its lens
    (pinhole points), the model's outliers NaN."""
    names = model.camera_names
    for name in names:
        if name not in trials.camera_names:
            raise CommandError(f"the trial data have no camera {name!r} (they have {', '.join(trials.camera_names)})")
    obs = np.stack([np.asarray(trials.points(name), dtype=float) for name in names])
    for o in model.outliers or []:
        s, m, c = (int(v) for v in o)
        if 0 <= s < obs.shape[1] and 0 <= m < obs.shape[2] and 0 <= c < len(names):
            obs[c, s, m] = np.nan
    camera_lens = module("projkin.geometry.camera").camera_lens
    lenses = [camera_lens(model, name) for name in names]
    return np.stack([obs[c] if lens is None else lens.undistort(obs[c]) for c, lens in enumerate(lenses)])


def check_urdf(args: argparse.Namespace, model: ProjectiveModel) -> None:
    """Refuse an unreadable URDF, a moving base link or a joint count not the model's, at once."""
    _chain(args, model)


def robot_frame_of(args: argparse.Namespace, model: ProjectiveModel, result, trials: TrialData | None):
    """``(chain, RobotFrame, std dict or None, note)``: the cameras in the URDF's base frame, fitted
    to the model's predictions (std from its covariance), or with the trials to their image points
    (the maximum-likelihood fit given the URDF; std from its residual)."""
    chain = _chain(args, model)
    rf = module("projkin.metric.robot_frame")
    q = obs = None
    if trials is not None:
        q, obs = np.asarray(trials.q, dtype=float), trial_points(model, trials)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            frame = rf.robot_frame(model, result, chain, q=q, obs=obs)
        except np.linalg.LinAlgError as e:
            raise CommandError(f"metric --urdf: {args.urdf}: numerical failure: {e}") from None
        except ValueError as e:
            raise CommandError(f"metric --urdf: {args.model}, {args.urdf}: {e}") from None
        std, note = None, None
        try:
            if trials is not None:
                std = rf.noise_spread(frame)
            elif model.uncertainty is None:
                note = "the model has no uncertainty block (calibrate again): no standard deviations"
            else:
                std = module("projkin.metric.std").robot_frame_std(model, frame, n=STD_SAMPLES)
        except (ValueError, np.linalg.LinAlgError) as e:
            note = f"no standard deviations: {e}"
    return chain, frame, std, note


def robot_frame_fields(chain, frame, std: dict | None, note: str | None) -> dict:
    """The JSON fields ``metric --urdf`` adds: ``T_base_<name>`` (every camera) and ``robot_frame``."""
    out: dict = {f"T_base_{name}": frame.T_base_cam[c] for c, name in enumerate(frame.cameras)}
    cams = {}
    for c, name in enumerate(frame.cameras):
        cam = {"K": frame.K[c], "T_base_aligned": frame.aligned[c]}
        if std is not None:
            cam |= {
                "position_std_mm": float(std["position_mm"][c]),
                "position_std_mm_xyz": std["position_mm_xyz"][c],
                "rotation_std_deg": float(std["rotation_deg"][c]),
            }
        cams[name] = cam
    al = frame.alignment
    out["robot_frame"] = {
        "robot": chain.robot_name,
        "base_link": chain.base_link,
        "tip_link": chain.tip_link,
        "joint_names": chain.joint_names,
        "cameras": cams,
        "markers_tip": frame.markers_tip,
        "rms_px": frame.rms_px,
        "n_points": frame.n_points,
        "start": frame.start,
        "fitted_to": frame.data,
        "alignment": None
        if al is None
        else {
            "metres_per_unit": al.scale,
            "direction_rms_deg": al.direction_rms_deg,
            "line_rms_mm": 1000.0 * al.line_rms_m,
        },
        "std_samples": None if std is None else int(std["n_samples"]),
        "warnings": frame.warnings + ([] if note is None else [note]),
    }
    return out


def robot_frame_lines(fields: dict) -> str:
    """The ``--table`` lines of the robot frame."""
    rf = fields["robot_frame"]
    lines = [f"cameras in the robot frame (URDF {rf['robot']}, base link {rf['base_link']}, metres; OpenCV axes):"]
    for name, cam in rf["cameras"].items():
        T = np.asarray(fields[f"T_base_{name}"])
        std = f" ± {cam['position_std_mm']:.2g} mm, {cam['rotation_std_deg']:.2g}°" if "position_std_mm" in cam else ""
        lines.append(f"  {name:<6} centre [{', '.join(f'{v:.4f}' for v in T[:3, 3])}]{std}")
    al = rf["alignment"]
    lines.append(
        f"  fit to the {rf['fitted_to']}: {rf['rms_px']:.3g} px RMS over {rf['n_points']} points "
        f"(from the {rf['start']})" + ("" if al is None else f"; axes aligned to {al['direction_rms_deg']:.2g}° RMS")
    )
    lines += [f"  warning: {w}" for w in rf["warnings"]]
    return "\n".join(lines)


def _covered_points(model: ProjectiveModel, frame, trials: TrialData | None) -> np.ndarray:
    """(C, N, 2) measured image points of the trials in each of the model's C cameras (or the
    model's predictions over its trial motions, through its lens): the region a lens was
    observed over."""
    names = model.camera_names
    if trials is not None:
        return np.stack([np.asarray(trials.points(name), dtype=float).reshape(-1, 2) for name in names])
    pin = module("projkin.metric.robot_frame").model_pinhole(model, frame.q)
    camera_lens = module("projkin.geometry.camera").camera_lens
    lenses = [camera_lens(model, name) for name in names]
    pts = np.stack([pin[c] if lens is None else lens.distort(pin[c]) for c, lens in enumerate(lenses)])
    return pts.reshape(len(names), -1, 2)


def cmd_export(args: argparse.Namespace) -> int:
    if args.urdf is None:
        raise CommandError("export: --urdf ROBOT.urdf is required (the robot's frame and scale)")
    folder = Path(args.output)
    if args.to in ("urdf", "tf"):
        check_output(args.output, args.model, args.urdf, args.trials)
    elif pio.is_stdout(args.output) or (folder.exists() and not folder.is_dir()):
        raise CommandError(f"{args.output}: --to {args.to} writes a folder (one YAML per camera)")
    model = pio.load_model(args.model)
    trials = load_matching_trials(args.trials, model) if args.trials else None
    check_urdf(args, model)  # a bad URDF before the long part
    metric = module("projkin.metric")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            result = metric.self_calibrate(model, trials)
        except (ValueError, np.linalg.LinAlgError) as e:
            raise CommandError(f"export: {args.model}: {e}") from None
    chain, frame, _, _ = robot_frame_of(args, model, result, trials)
    for w in frame.warnings:
        print(f"warning: {w}", file=sys.stderr)
    names = list(frame.cameras)
    poses = {name: frame.T_base_cam[c] for c, name in enumerate(names)}
    export = module("projkin.io.export")
    if args.to in ("urdf", "tf"):
        text = (
            export.urdf_fragment(chain.base_link, poses)
            if args.to == "urdf"
            else export.tf_json(chain.base_link, poses)
        )
        pio.write_output(args.output, text)
        if not pio.is_stdout(args.output):
            print(f"{args.to}: {', '.join(f'{n}_optical_frame' for n in names)} in {chain.base_link} → {args.output}")
        return EXIT_OK
    plumb = module("projkin.geometry.plumb_bob")
    camera_lens = module("projkin.geometry.camera").camera_lens
    covered = _covered_points(model, frame, trials)
    texts = {}
    for c, name in enumerate(names):
        lens = camera_lens(model, name)
        try:
            pb = plumb.fit_plumb_bob(lens, frame.K[c], covered[c], model.image_size)
        except ValueError as e:
            raise CommandError(f"export: camera {name}: {e}") from None
        if pb.beyond:
            print(
                f"warning: camera {name}: the trial markers covered {pb.covered_radius_px:.0f} px around the principal "
                f"point, the image reaches {pb.image_radius_px:.0f} px: k1..k3 are extrapolated beyond "
                f"(up to {pb.corner_px:.2g} px from the division lens at the corners)",
                file=sys.stderr,
            )
        if args.to == "opencv":
            texts[name] = export.opencv_yaml(frame.K[c], pb.coefficients, model.image_size)
        else:
            texts[name] = export.ros_yaml(name, frame.K[c], pb.coefficients, model.image_size)
        print(
            f"{name}: k1 k2 p1 p2 k3 = {', '.join(f'{v:.4g}' for v in pb.coefficients)} "
            f"({pb.rms_px:.2g} px RMS from the model's lens)"
        )
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in texts.items():
        pio.write_output(str(folder / f"{name}.yaml"), text)
    print(f"{args.to}: {', '.join(f'{n}.yaml' for n in texts)} → {folder}")
    return EXIT_OK


def metric_urdf(args: argparse.Namespace, model: ProjectiveModel, result, trials: TrialData | None) -> dict:
    """The fields ``metric --urdf`` adds to the output (see `robot_frame_fields`)."""
    return robot_frame_fields(*robot_frame_of(args, model, result, trials))
