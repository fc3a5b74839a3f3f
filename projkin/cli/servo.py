"""``projkin servo`` and ``check-target`` (docs/interface.md): the servo of eq 25 on a line-based
protocol, one JSON answer per reading, and target images checked before a run."""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from typing import Any

import numpy as np

from projkin import io as pio
from projkin.cli.common import (
    DEFAULT_DT,
    EXIT_OK,
    MAX_LINE_BYTES,
    CommandError,
    module,
    one_line,
    read_joint_limits,
    write_line,
)
from projkin.io.checks import Where, show


def cmd_check_target(args: argparse.Namespace) -> int:
    model = pio.load_model(args.model)
    cameras = tuple(model.camera_names)
    target_left, target_right = read_target(args.target, model.n_markers, cameras[:2])
    more = read_more_targets(args.target, model.n_markers, cameras[2:]) if len(cameras) > 2 else {}
    lower = upper = None
    if args.joint_limits:
        lower, upper = read_joint_limits(args.joint_limits, model.n_joints)
    targets = module("projkin.control.targets")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check = targets.check_target(
            model, target_left, target_right, q_lower=lower, q_upper=upper, accept_px=args.accept_px, more=more
        )
    write_line(sys.stdout, check.to_json())
    return EXIT_OK


def read_target(path: str, n_markers: int, cameras=("left", "right")) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2), (M, 2) target images from ``{"left": [[u, v] | null, ...], "right": [...]}`` (the
    first two ``cameras``' entries)."""
    targets = module("projkin.control.targets")
    if tuple(cameras) == ("left", "right"):
        return targets.parse_target(pio.load_json(path, "target"), path, n_markers)
    return targets.parse_target(pio.load_json(path, "target"), path, n_markers, tuple(cameras))


def read_more_targets(path: str, n_markers: int, cameras) -> dict[str, np.ndarray]:
    """The target file's (M, 2) entries of the cameras after the first two that it has (a camera
    without one gets the first two's targets, transferred: `projkin.control.more_cameras`)."""
    obj = pio.load_json(path, "target")
    w = Where(path)
    if not isinstance(obj, dict):
        raise w.error(f"expected a JSON object with an entry per camera, got {show(obj)}")
    return {c: pio.parse_points(obj[c], w.key(c), n_markers) for c in cameras if obj.get(c) is not None}


def servo_config(servo_module, args: argparse.Namespace, n_joints: int):
    """A ``ServoConfig`` from the command-line options (defaults for those not given)."""
    kwargs = {
        k: v
        for k, v in {
            "law": args.law,
            "gain": args.gain,
            "lam": args.lam,
            "lam_0": args.lam_0,
            "lam_inf": args.lam_inf,
            "max_qdot": args.max_qdot,
            "tol_px": args.tol_px,
            "dt": args.dt,
            "max_qddot": args.max_qddot,
            "latency_periods": args.latency_periods,
            "settle_periods": args.settle_periods,
            "settle_px": args.settle_px,
            "exposure_s": getattr(args, "exposure_s", None),
            "max_image_speed_px": getattr(args, "max_image_speed", None),
        }.items()
        if v is not None
    }
    kwargs.setdefault("dt", DEFAULT_DT)
    # The JSON-lines protocol's "converged" means "within --tol-px, holding still" for the tools
    # built on it; the settle (which answers "converged": false while it averages) is opt-in here.
    if args.settle_periods is None:
        kwargs["settle_periods"] = 0
    if args.joint_limits is not None:
        kwargs["q_lower"], kwargs["q_upper"] = read_joint_limits(args.joint_limits, n_joints)
    if getattr(args, "posture", None) is not None:
        kwargs["posture"] = read_posture(args.posture, n_joints)
    try:
        return servo_module.ServoConfig(**kwargs)
    except (TypeError, ValueError) as e:
        raise CommandError(f"servo: bad option: {e}") from None


def read_posture(path: str, n_joints: int) -> np.ndarray:
    """(n,) preferred configuration from ``{"q": [n]}`` (a redundant arm's null-space goal)."""
    obj = pio.load_json(path, "posture")
    w = Where(path)
    if not isinstance(obj, dict) or "q" not in obj:
        raise w.error(f'expected {{"q": [{n_joints} joint readings]}}, got {show(obj)}')
    return pio.parse_joints(obj["q"], w.key("q"), n_joints)


def parse_servo_line(text: str, where: str, n_joints: int, n_markers: int):
    """(q (n,), left (M, 2), right (M, 2), t or None, t_image or None) from one JSON line
    ``{"q": [...], "left": [...], "right": [...], "t": seconds, "t_image": seconds}`` (both
    times optional; ``t_image``: when the images were exposed, mid-exposure)."""
    q, points, t, t_image = parse_servo_cameras(text, where, n_joints, n_markers)
    return q, points["left"], points["right"], t, t_image


def parse_servo_cameras(text: str, where: str, n_joints: int, n_markers: int, cameras=("left", "right")):
    """(q (n,), {camera: (M, 2)}, t or None, t_image or None) from one JSON line with an entry
    per camera of ``cameras``; a camera left out or ``null`` has all its markers lost (NaN)
    that period (docs/interface.md, "More than two cameras")."""
    if not text.strip():
        raise ValueError(f"{where}: empty line")
    obj = pio.loads(text, where)
    w = Where(where)
    if not isinstance(obj, dict):
        a, b = cameras[0], cameras[1]
        raise w.error(f'expected a JSON object {{"q": [...], "{a}": [...], "{b}": [...]}}, got {show(obj)}')
    if "q" not in obj:
        raise w.key("q").error("missing")
    q = pio.parse_joints(obj["q"], w.key("q"), n_joints)
    points = {
        cam: np.full((n_markers, 2), np.nan)
        if obj.get(cam) is None
        else pio.parse_points(obj[cam], w.key(cam), n_markers)
        for cam in cameras
    }
    # "t" is returned as given: `projkin.control.safety.TimeStamps` checks it (size, order) line by line.
    t_image = obj.get("t_image")
    if t_image is not None and (
        isinstance(t_image, bool) or not isinstance(t_image, (int, float)) or not math.isfinite(t_image)
    ):
        raise w.key("t_image").error(f"expected a finite time in seconds, got {show(t_image)}")
    return q, points, obj.get("t"), t_image


def _finite_or_none(v: Any) -> float | None:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def servo_answer(
    servo, text: str, where: str, n_joints: int, n_markers: int, stamps=None, watch=None, cameras=("left", "right")
) -> dict:
    """The answer to one stdin line: a command, or zero ``qdot`` with an ``"error"`` field.

    A line with a time ``"t"`` gets ``"t"`` and ``"valid_until"`` = t + dt back: the robot's
    watchdog must not apply the command after that (see ``projkin.control.safety.Watchdog``). ``stamps``
    (a ``projkin.control.safety.TimeStamps``) refuses implausible or out-of-order stamps and warns
    (``"warning"`` field) about repeated ones. ``watch`` (a ``projkin.control.camera_watch.CameraWatch``)
    sees every line first: a camera that moved holds the arm still (or, tracked, is re-estimated).
    ``cameras``: the model's camera names, the first two the servo's. Whatever the line, the
    answer is a dict: the loop goes on.
    """
    answer = _servo_answer(servo, text, where, n_joints, n_markers, stamps, watch, tuple(cameras))
    if answer.get("error") and hasattr(servo, "hold"):
        servo.hold()  # the robot stops on this answer: the servo must know (motion in flight)
    return answer


def _servo_answer(servo, text: str, where: str, n_joints: int, n_markers: int, stamps, watch, cameras) -> dict:
    zero = [0.0] * n_joints
    try:
        q, points, t, t_image = parse_servo_cameras(text, where, n_joints, n_markers, cameras)
        left, right = points[cameras[0]], points[cameras[1]]
    except ValueError as e:
        return {"qdot": zero, "error_px": None, "converged": False, "error": one_line(e)}
    except Exception as e:  # e.g. RecursionError, MemoryError on a hostile line: still one answer
        return {
            "qdot": zero,
            "error_px": None,
            "converged": False,
            "error": f"{where}: unusable line: {type(e).__name__}",
        }
    warning = None
    try:
        if stamps is None:
            stamps = module("projkin.control").TimeStamps()
        t, warning = stamps.check(t)
        stamps.check_jump(q)
        if t_image is not None and t is None:
            t_image, warning = None, "t_image ignored: the line has no t to measure it against"
        elif t_image is not None and t_image > t:
            raise ValueError(
                f"t_image: {t_image!r} is after the line's t = {t!r} (images are exposed before their joint reading)"
            )
    except ValueError as e:
        return {"qdot": zero, "error_px": None, "converged": False, "error": f"{where}: {one_line(e)}"}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            multi = hasattr(servo, "pairs")  # more than two cameras: projkin.control.more_cameras
            held = None if watch is None else watch.observe(q, points)
            if held is not None:
                return _held(servo, q, points, cameras, held, t)
            if multi:
                cmd = servo.step(q, points, t=t, t_image=t_image)
            else:
                cmd = servo.step(q, left, right, t=t, t_image=t_image)
        qdot = np.asarray(cmd.qdot, dtype=float)
        if qdot.shape != (n_joints,) or not np.isfinite(qdot).all():
            # Never hand a robot NaN or a wrong-length command: stop instead.
            raise RuntimeError(f"servo produced an unusable qdot {qdot.tolist()}")
        cfg = servo.config
        # The cap last, on exactly what is sent, whatever the controller did.
        qdot = module("projkin.control").safe_command(q, qdot, cfg.dt, cfg.max_qdot, cfg.q_lower, cfg.q_upper)
    except ValueError as e:
        return {"qdot": zero, "error_px": None, "converged": False, "error": f"{where}: {one_line(e)}"}
    except Exception as e:  # the loop must go on for the next line, and the robot must stop
        return {
            "qdot": zero,
            "error_px": None,
            "converged": False,
            "error": f"{where}: internal: {type(e).__name__}: {one_line(e)}",
        }
    out: dict[str, Any] = {
        "qdot": [float(v) for v in qdot],
        "error_px": _finite_or_none(getattr(cmd, "error_px", None)),
        "converged": bool(getattr(cmd, "converged", False)),
    }
    jumped = watch is not None and module("projkin.control.camera_watch").is_image_jump(cmd)
    named = watch.moved_now() if jumped else None
    if named is not None:
        out["reason"] = named  # the image jump is one camera's: say which (docs/interface.md, "Cameras that move")
    cond = _finite_or_none(getattr(cmd, "cond", None))
    if cond is not None:  # NaN: the step did not evaluate the Jacobian
        out["cond"] = cond
    if getattr(cmd, "reason", None) and "reason" not in out:
        out["reason"] = str(cmd.reason)
    if getattr(cmd, "bridged", 0):
        out["bridged"] = int(cmd.bridged)  # marker images the model predicted over a short loss
    if t is not None:
        out["t"] = float(t)
        out["valid_until"] = float(t) + float(servo.config.dt)
    if warning:
        out["warning"] = warning
    return out


def _held(servo, q: np.ndarray, points: dict, cameras, reason: str, t) -> dict:
    """The answer holding the arm still (a camera moved): zero ``qdot``, the image error of the
    servo's cameras against their targets, the reason."""
    if hasattr(servo, "hold"):
        servo.hold()  # the robot stops on this answer: the servo must know (motion in flight)
    pair = getattr(servo, "primary", servo)  # the first two cameras' servo
    lenses = getattr(pair, "lenses", None)
    seen = [points[cameras[0]], points[cameras[1]]]
    if lenses is not None:
        seen = [lenses.left.undistort(seen[0]), lenses.right.undistort(seen[1])]
    e = np.stack(seen) - np.stack([pair.target_left, pair.target_right])
    used = np.isfinite(e).all(-1)
    rms = float(np.sqrt(np.mean(np.sum(e[used] ** 2, axis=-1)))) if used.any() else None
    out: dict[str, Any] = {"qdot": [0.0] * len(q), "error_px": rms, "converged": False, "reason": reason}
    if t is not None:
        out["t"] = float(t)
        out["valid_until"] = float(t) + float(servo.config.dt)
    return out


def _ends_line(raw: bytes | str) -> bool:
    return raw.endswith(b"\n") if isinstance(raw, bytes) else raw.endswith("\n")


def cmd_servo(args: argparse.Namespace) -> int:
    model = pio.load_model(args.model)
    cameras = tuple(model.camera_names)
    target_left, target_right = read_target(args.target, model.n_markers, cameras[:2])
    servo_module = module("projkin.control")
    config = servo_config(servo_module, args, model.n_joints)
    try:
        if len(cameras) > 2:
            targets = {cameras[0]: target_left, cameras[1]: target_right}
            targets |= read_more_targets(args.target, model.n_markers, cameras[2:])
            servo = module("projkin.control.more_cameras").MultiCameraServo(model, targets, config)
        else:
            servo = servo_module.Servo(model, target_left, target_right, config)
    except ValueError as e:
        raise CommandError(f"servo: {e}") from None
    track = bool(getattr(args, "track_cameras", False))
    covariance = None
    if track and model.uncertainty is not None:
        u = model.uncertainty
        prediction_covariance = module("projkin.estimation.uncertainty").prediction_covariance

        def covariance(q):
            return prediction_covariance(u, q)

    watch = module("projkin.control.camera_watch").CameraWatch(servo, track=track, covariance=covariance)

    stdin = sys.stdin.buffer if hasattr(sys.stdin, "buffer") else None
    stamps = servo_module.TimeStamps()
    n_line = 0
    while True:
        raw = stdin.readline(MAX_LINE_BYTES) if stdin is not None else sys.stdin.readline(MAX_LINE_BYTES)
        if not raw:
            return EXIT_OK  # end of input
        n_line += 1
        where = f"line {n_line}"
        if len(raw) >= MAX_LINE_BYTES and not _ends_line(raw):
            # Skip the rest of an endless line in bounded pieces, then answer it once.
            while raw and not _ends_line(raw):
                raw = stdin.readline(MAX_LINE_BYTES) if stdin is not None else sys.stdin.readline(MAX_LINE_BYTES)
            write_line(
                sys.stdout,
                {
                    "qdot": [0.0] * model.n_joints,
                    "error_px": None,
                    "converged": False,
                    "error": f"{where}: longer than {MAX_LINE_BYTES} bytes",
                },
            )
            continue
        if isinstance(raw, bytes):
            try:
                text = raw.decode("utf-8")
            except UnicodeDecodeError:
                write_line(
                    sys.stdout,
                    {
                        "qdot": [0.0] * model.n_joints,
                        "error_px": None,
                        "converged": False,
                        "error": f"{where}: not UTF-8 text",
                    },
                )
                continue
        else:
            text = raw
        write_line(
            sys.stdout, servo_answer(servo, text, where, model.n_joints, model.n_markers, stamps, watch, cameras)
        )
