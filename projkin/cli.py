"""The ``projkin`` command (interface.md): ``calibrate``, ``predict``, ``servo``, ``metric``, ``report``.

Every command exits 0 on success and 2 on bad input or failure, printing exactly one line
``error: <what and where>`` on stderr and never a traceback; Ctrl-C exits 130. Output files are
written atomically, so nothing given is overwritten on error. The maths modules are imported only
by the command that needs them: a bad input file is reported even if they are missing or broken.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import math
import os
import signal
import sys
import warnings
from pathlib import Path
from typing import Any, Callable, TextIO

import numpy as np

from projkin import __version__
from projkin import io as pio
from projkin.model import ProjectiveModel
from projkin.trials import TrialData

EXIT_OK = 0
EXIT_ERROR = 2
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143
DEFAULT_DT = 0.1  # s, the servo's control period (10 Hz as in the paper)


class CommandError(Exception):
    """A failure to report as ``error: <message>`` with exit code 2."""


class _Terminated(BaseException):
    """SIGTERM, turned into an exception so temporary files are cleaned up."""


class _Parser(argparse.ArgumentParser):
    # argparse prints usage plus "prog: error: ..." and exits; we want one "error: ..." line.
    def error(self, message: str):  # type: ignore[override]
        raise CommandError(f"{self.prog}: {message} (see --help)")


def _one_line(text: str) -> str:
    return " ".join(str(text).split()) or "unknown error"


def _number(name: str, zero_ok: bool = False) -> Callable[[str], float]:
    """argparse type: a finite number > 0 (or ≥ 0 with zero_ok)."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(v) or v < 0 or (v == 0 and not zero_ok):
            raise argparse.ArgumentTypeError(f"expected a finite number {'>=' if zero_ok else '>'} 0, got {text!r}")
        return v

    return parse


def _positive(name: str) -> Callable[[str], float]:
    return _number(name)


def _non_negative(name: str) -> Callable[[str], float]:
    return _number(name, zero_ok=True)


def _module(name: str):
    """Import a maths module when a command needs it (``sys.modules`` first, so tests can stub it)."""
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as e:
        if e.name == name:
            raise CommandError(f"internal: module {name} is missing from this installation") from None
        raise


# --------------------------------------------------------------------------------------------
# calibrate


class _Progress:
    """``progress(stage, fraction)`` callback printing ``[calibrate] <stage> 40%`` on stderr.

    On a terminal one line is rewritten in place; otherwise (logs, pipes) a line is printed when
    the stage changes or the fraction advances by 10%, so logs stay short.
    """

    def __init__(self, stream: TextIO, enabled: bool = True) -> None:
        self.stream = stream
        self.enabled = enabled
        self.tty = enabled and getattr(stream, "isatty", lambda: False)()
        self.stage: str | None = None
        self.last_pct = -100.0
        self.dirty = False

    def __call__(self, stage: str, fraction: float | None = None) -> None:
        if not self.enabled:
            return
        try:  # a display problem must never break the fit
            pct = float(fraction) * 100.0 if fraction is not None else float("nan")
            stage = _one_line(stage)
            text = f"[calibrate] {stage}" + (f" {min(max(pct, 0.0), 100.0):3.0f}%" if math.isfinite(pct) else "")
            if self.tty:
                self.stream.write("\r" + text + "\033[K")
                self.dirty = True
            elif stage != self.stage or not math.isfinite(pct) or pct >= self.last_pct + 10.0 or (
                    pct >= 100.0 > self.last_pct):
                self.stream.write(text + "\n")
                self.last_pct = pct if math.isfinite(pct) else -100.0
            self.stage = stage
            self.stream.flush()
        except Exception:
            pass

    def close(self) -> None:
        if self.dirty:
            try:
                self.stream.write("\n")
                self.stream.flush()
            except Exception:
                pass
            self.dirty = False


def _check_calibratable(t: TrialData, where: str) -> None:
    """Before a long fit: every joint needs a trial motion that actually moves."""
    for j in range(t.n_joints):
        rows = t.joint == j
        if not rows.any():
            raise CommandError(f"{where}: samples: joint {j} has no trial samples; "
                               "calibrate needs a trial motion of every joint")
        angles = t.q[rows, j]
        if np.ptp(angles) < 1e-6:
            raise CommandError(f"{where}: samples: joint {j} does not move in its trial motion "
                               f"(all {int(rows.sum())} samples at q[{j}] = {angles[0]:.6g})")


def _fmt_px(v: Any) -> str:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return "-"
    return f"{v:.3f}" if math.isfinite(v) else "-"


def calibration_report(m: ProjectiveModel, t: TrialData | None = None, numerical: list[str] | None = None) -> str:
    """Short human-readable report of a fitted model (per-joint residuals, outliers, warnings)."""
    lines = []
    if t is not None:
        lines.append(f"data: {t.n_samples} samples, {t.n_joints} joints, {t.n_markers} markers")
    lines.append("joint  positions  rms fixed [px]  rms free [px]")
    reports = {r.joint: r for r in m.joints}
    for j in range(m.n_joints):
        r = reports.get(j)
        free = r.rms_free_px if r is not None else (m.per_joint_rms_px[j] if j < len(m.per_joint_rms_px) else None)
        flag = "  rank deficient" if r is not None and r.rank_deficient else ""
        lines.append(f"{j:5d}  {(r.n_positions if r is not None else '-'):>9}  "
                     f"{_fmt_px(r.rms_fixed_px if r is not None else None):>14}  {_fmt_px(free):>13}{flag}")
    obs = f" over {m.n_observations} observations" if m.n_observations else ""
    lines.append(f"overall RMS: {_fmt_px(m.residual_rms_px)} px{obs}")
    lines.append(f"outliers: {m.n_outliers}")
    if m.warnings:
        lines.append(f"warnings ({len(m.warnings)}):")
        lines += [f"  - {_one_line(w)}" for w in m.warnings]
    else:
        lines.append("warnings: none")
    if numerical:
        lines.append(f"numerical warnings during the fit: {len(numerical)} (first: {_one_line(numerical[0])})")
    return "\n".join(lines)


def _same_file(a: str, b: str) -> bool:
    try:
        return Path(a).resolve() == Path(b).resolve()
    except OSError:
        return False


def cmd_calibrate(args: argparse.Namespace) -> int:
    trials = pio.load_trials(args.trials)
    if _same_file(args.trials, args.output):
        raise CommandError(f"{args.output}: is the input trials file; refusing to overwrite it")
    out_dir = Path(args.output).parent
    # Fail before a long fit rather than after it.
    if not out_dir.is_dir():
        raise CommandError(f"{args.output}: cannot write: directory {str(out_dir)!r} does not exist")
    if Path(args.output).is_dir():
        raise CommandError(f"{args.output}: cannot write: is a directory")
    _check_calibratable(trials, args.trials)

    calibration = _module("projkin.calibration")
    progress = _Progress(sys.stderr, enabled=not args.quiet)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            model = calibration.calibrate(trials, progress=progress, rigidity=args.rigidity,
                                          distortion=getattr(args, "distortion", "auto"))
        except np.linalg.LinAlgError as e:  # before ValueError: it is a subclass
            raise CommandError(f"calibrate: {args.trials}: numerical failure: {e}") from None
        except ValueError as e:
            raise CommandError(f"calibrate: {args.trials}: {e}") from None
        finally:
            progress.close()
    if not isinstance(model, ProjectiveModel):
        raise CommandError(f"internal: calibrate returned a {type(model).__name__}, not a ProjectiveModel")
    pio.save_model(model, args.output)
    numerical = [str(w.message) for w in caught]
    print(f"model written to {args.output}")
    print(calibration_report(model, trials, numerical))
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# predict


def _points_json(a: np.ndarray) -> list:
    """(K, M, 2) pixels → nested lists, ``null`` for missing (NaN) predictions."""
    return [[[float(p[0]), float(p[1])] if np.isfinite(p).all() else None for p in row] for row in a]


def read_q_file(path: str, n_joints: int) -> np.ndarray:
    """(K, n) configurations from ``{"q": [[n numbers], ...]}``."""
    obj = pio.load_json(path, "q")
    w = pio._Where(path)
    if not isinstance(obj, dict):
        raise ValueError(f'{path}: expected a JSON object {{"q": [[{n_joints} numbers], ...]}}, got {pio._show(obj)}')
    if "q" not in obj:
        raise w.key("q").error(f"missing (expected a list of configurations of {n_joints} joint angles)")
    qs = obj["q"]
    if not isinstance(qs, list):
        raise w.key("q").error(f"expected a list of configurations, got {pio._show(qs)}")
    q = np.empty((len(qs), n_joints))
    for k, row in enumerate(qs):
        q[k] = pio.parse_joints(row, w.key("q").index(k), n_joints)
    return q


def cmd_predict(args: argparse.Namespace) -> int:
    model = pio.load_model(args.model)
    q = read_q_file(args.q_file, model.n_joints)
    if len(q):
        kinematics = _module("projkin.kinematics")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # NaN for markers behind a camera is a result, not news
            left, right = kinematics.predict_images(model, q)  # as the cameras measure them
        left, right = np.asarray(left, dtype=float), np.asarray(right, dtype=float)
        shape = (len(q), model.n_markers, 2)
        if left.shape != shape or right.shape != shape:
            raise CommandError(f"internal: predict returned shapes {left.shape}, {right.shape}, expected {shape}")
    else:
        left = right = np.empty((0, model.n_markers, 2))
    _write_line(sys.stdout, {"left": _points_json(left), "right": _points_json(right)})
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# servo


def _write_line(stream: TextIO, obj: Any) -> None:
    stream.write(json.dumps(pio._plain(obj), allow_nan=False) + "\n")
    stream.flush()


def read_target(path: str, n_markers: int) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2), (M, 2) target images from ``{"left": [[u, v] | null, ...], "right": [...]}``."""
    obj = pio.load_json(path, "target")
    w = pio._Where(path)
    if not isinstance(obj, dict):
        raise ValueError(f'{path}: expected a JSON object {{"left": [...], "right": [...]}}, got {pio._show(obj)}')
    out = []
    for cam in ("left", "right"):
        if cam not in obj:
            raise w.key(cam).error(f"missing (expected {n_markers} target points [u, v] or null)")
        out.append(pio.parse_points(obj[cam], w.key(cam), n_markers))
    both = int((np.isfinite(out[0]).all(-1) & np.isfinite(out[1]).all(-1)).sum())
    if both < pio.MIN_MARKERS:
        raise ValueError(f"{path}: only {both} markers have a target in both images, need at least {pio.MIN_MARKERS}")
    return out[0], out[1]


def read_joint_limits(path: str, n_joints: int) -> tuple[np.ndarray, np.ndarray]:
    """(lower (n,), upper (n,)) from ``{"lower": [n], "upper": [n]}`` (radians)."""
    obj = pio.load_json(path, "joint limits")
    w = pio._Where(path)
    if not isinstance(obj, dict):
        raise w.error(f'expected {{"lower": [...], "upper": [...]}}, got {pio._show(obj)}')
    out = []
    for key in ("lower", "upper"):
        if key not in obj:
            raise w.key(key).error("missing")
        out.append(pio.parse_joints(obj[key], w.key(key), n_joints))
    if np.any(out[0] >= out[1]):
        raise w.error("every lower limit must be below its upper limit")
    return out[0], out[1]


def servo_config(servo_module, args: argparse.Namespace, n_joints: int):
    """A ``ServoConfig`` from the command-line options (defaults for those not given)."""
    kwargs = {k: v for k, v in {"law": args.law, "gain": args.gain, "lam": args.lam, "lam_0": args.lam_0,
                                 "lam_inf": args.lam_inf, "max_qdot": args.max_qdot, "tol_px": args.tol_px,
                                 "dt": args.dt}.items() if v is not None}
    kwargs.setdefault("dt", DEFAULT_DT)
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
    w = pio._Where(path)
    if not isinstance(obj, dict) or "q" not in obj:
        raise w.error(f'expected {{"q": [{n_joints} joint readings]}}, got {pio._show(obj)}')
    return pio.parse_joints(obj["q"], w.key("q"), n_joints)


def parse_servo_line(text: str, where: str, n_joints: int, n_markers: int):
    """(q (n,), left (M, 2), right (M, 2), t or None) from one JSON line
    ``{"q": [...], "left": [...], "right": [...], "t": seconds (optional)}``."""
    if not text.strip():
        raise ValueError(f"{where}: empty line")
    obj = pio.loads(text, where)
    w = pio._Where(where)
    if not isinstance(obj, dict):
        raise w.error(f'expected a JSON object {{"q": [...], "left": [...], "right": [...]}}, got {pio._show(obj)}')
    out = []
    for key in ("q", "left", "right"):
        if key not in obj:
            raise w.key(key).error("missing")
        parse = pio.parse_joints if key == "q" else pio.parse_points
        out.append(parse(obj[key], w.key(key), n_joints if key == "q" else n_markers))
    t = obj.get("t")
    if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t)):
        raise w.key("t").error(f"expected a time in seconds, got {pio._show(t)}")
    return (*out, t)


def _finite_or_none(v: Any) -> float | None:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def servo_answer(servo, text: str, where: str, n_joints: int, n_markers: int) -> dict:
    """The answer to one stdin line: a command, or zero ``qdot`` with an ``"error"`` field.

    A line with a time ``"t"`` gets ``"t"`` and ``"valid_until"`` = t + dt back: the robot's
    watchdog must not apply the command after that (see ``projkin.servo.Watchdog``).
    """
    zero = [0.0] * n_joints
    try:
        q, left, right, t = parse_servo_line(text, where, n_joints, n_markers)
    except ValueError as e:
        return {"qdot": zero, "error_px": None, "converged": False, "error": _one_line(e)}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cmd = servo.step(q, left, right)
        qdot = np.asarray(cmd.qdot, dtype=float)
        if qdot.shape != (n_joints,) or not np.isfinite(qdot).all():
            # Never hand a robot NaN or a wrong-length command: stop instead.
            raise RuntimeError(f"servo produced an unusable qdot {qdot.tolist()}")
    except ValueError as e:
        return {"qdot": zero, "error_px": None, "converged": False, "error": f"{where}: {_one_line(e)}"}
    except Exception as e:  # the loop must go on for the next line, and the robot must stop
        return {"qdot": zero, "error_px": None, "converged": False,
                "error": f"{where}: internal: {type(e).__name__}: {_one_line(e)}"}
    out: dict[str, Any] = {
        "qdot": [float(v) for v in qdot],
        "error_px": _finite_or_none(getattr(cmd, "error_px", None)),
        "converged": bool(getattr(cmd, "converged", False)),
    }
    cond = _finite_or_none(getattr(cmd, "cond", None))
    if cond is not None:  # NaN: the step did not evaluate the Jacobian
        out["cond"] = cond
    if getattr(cmd, "reason", None):
        out["reason"] = str(cmd.reason)
    if t is not None:
        out["t"] = float(t)
        out["valid_until"] = float(t) + float(servo.config.dt)
    return out


def cmd_servo(args: argparse.Namespace) -> int:
    model = pio.load_model(args.model)
    target_left, target_right = read_target(args.target, model.n_markers)
    servo_module = _module("projkin.servo")
    config = servo_config(servo_module, args, model.n_joints)
    try:
        servo = servo_module.Servo(model, target_left, target_right, config)
    except ValueError as e:
        raise CommandError(f"servo: {e}") from None

    stdin = sys.stdin.buffer if hasattr(sys.stdin, "buffer") else None
    n_line = 0
    while True:
        raw = stdin.readline() if stdin is not None else sys.stdin.readline()
        if not raw:
            return EXIT_OK  # end of input
        n_line += 1
        where = f"line {n_line}"
        if isinstance(raw, bytes):
            try:
                text = raw.decode("utf-8")
            except UnicodeDecodeError:
                _write_line(sys.stdout, {"qdot": [0.0] * model.n_joints, "error_px": None, "converged": False,
                                         "error": f"{where}: not UTF-8 text"})
                continue
        else:
            text = raw
        _write_line(sys.stdout, servo_answer(servo, text, where, model.n_joints, model.n_markers))


# --------------------------------------------------------------------------------------------
# metric


def _self_calibrate(metric, model: ProjectiveModel, where: str, trials: TrialData | None = None,
                    refine: bool = True):
    """``metric.self_calibrate`` with its failures turned into one-line command errors."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numerical chatter is not the user's business here
        try:
            return metric.self_calibrate(model, trials, refine=refine)
        except np.linalg.LinAlgError as e:  # before ValueError: it is a subclass
            raise CommandError(f"metric: {where}: numerical failure: {e}") from None
        except ValueError as e:
            raise CommandError(f"metric: {where}: {e}") from None


def _load_matching_trials(path: str, model: ProjectiveModel) -> TrialData:
    trials = pio.load_trials(path)
    if trials.n_joints != model.n_joints or trials.n_markers != model.n_markers:
        raise CommandError(f"{path}: {trials.n_joints} joints and {trials.n_markers} markers, but the model "
                           f"has {model.n_joints} joints and {model.n_markers} markers")
    return trials


def cmd_metric(args: argparse.Namespace) -> int:
    model = pio.load_model(args.model)
    trials = _load_matching_trials(args.trials, model) if args.trials else None
    metric = _module("projkin.metric")
    result = _self_calibrate(metric, model, args.model, trials, refine=not args.no_refine)
    if args.table:
        truth = trials.meta.get("truth") if trials is not None else None
        sys.stdout.write(metric.format_table(result, truth) + "\n")
        sys.stdout.flush()
    else:
        _write_line(sys.stdout, result.to_json())
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# report


def cmd_report(args: argparse.Namespace) -> int:
    trials = pio.load_trials(args.trials)
    if args.output is not None:
        for given in (args.trials, args.model):
            if given is not None and _same_file(given, args.output):
                raise CommandError(f"{args.output}: is an input file; refusing to overwrite it")
        out_dir = Path(args.output).parent
        if not out_dir.is_dir():
            raise CommandError(f"{args.output}: cannot write: directory {str(out_dir)!r} does not exist")
        if Path(args.output).is_dir():
            raise CommandError(f"{args.output}: cannot write: is a directory")
    if args.model is not None:
        model = pio.load_model(args.model)
        if trials.n_joints != model.n_joints or trials.n_markers != model.n_markers:
            raise CommandError(f"{args.trials}: {trials.n_joints} joints and {trials.n_markers} markers, but "
                               f"{args.model} has {model.n_joints} joints and {model.n_markers} markers")
    else:
        _check_calibratable(trials, args.trials)
        calibration = _module("projkin.calibration")
        progress = _Progress(sys.stderr, enabled=not args.quiet)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                model = calibration.calibrate(trials, progress=progress)
            except np.linalg.LinAlgError as e:
                raise CommandError(f"calibrate: {args.trials}: numerical failure: {e}") from None
            except ValueError as e:
                raise CommandError(f"calibrate: {args.trials}: {e}") from None
            finally:
                progress.close()
    metric = _module("projkin.metric")
    result, failure = None, None
    try:
        result = _self_calibrate(metric, model, args.model or args.trials, trials)
    except CommandError as e:  # a report without the metric part is still a report
        failure = str(e)
    truth = (trials.meta or {}).get("truth")
    text = metric.report_markdown(model, result, trials=trials, truth=truth,
                                  source=Path(args.trials).name, metric_error=failure)
    if args.output is None:
        sys.stdout.write(text)
        sys.stdout.flush()
    else:
        pio.write_atomic(args.output, text)
        print(f"report written to {args.output}")
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# main


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="projkin", description="Visual servoing with projective kinematics and two uncalibrated "
                                            "cameras. File formats: interface.md.")
    p.add_argument("--version", action="version", version=f"projkin {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    c = sub.add_parser("calibrate", help="fit the projective kinematic model to trial data",
                       description="Fit the projective kinematic model (all steps) and print a short report.")
    c.add_argument("trials", metavar="TRIALS.json", help="trial data (projkin-trials/1)")
    c.add_argument("-o", "--output", metavar="MODEL.json", required=True, help="model file to write (projkin-model/1)")
    c.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    c.add_argument("--distortion", choices=("auto", "none", "division"), default="auto",
                   help="lens model: auto — one radial division parameter per camera when the data support "
                        "it (default); none — pinhole cameras; division — always fitted")
    c.add_argument("--rigidity", type=_non_negative("--rigidity"), default=1000.0,
                   help="weight of the rigidity prior (all joints one rigid arm; 0: the plain "
                        "projective model of the paper; default 1000)")
    c.set_defaults(func=cmd_calibrate)

    pr = sub.add_parser("predict", help="predicted marker images at given configurations",
                        description='Print {"left": [[[u, v], ...], ...], "right": [...]} for each q of QS.json.')
    pr.add_argument("model", metavar="MODEL.json")
    pr.add_argument("--q-file", metavar="QS.json", required=True, help='{"q": [[n numbers], ...]}')
    pr.set_defaults(func=cmd_predict)

    s = sub.add_parser("servo", help="visual servo over JSON lines on stdin/stdout",
                       description='Each stdin line {"q": [...], "left": [...], "right": [...]} is answered by one '
                                   'stdout line {"qdot": [...], "error_px": e, "converged": bool}.')
    s.add_argument("model", metavar="MODEL.json")
    s.add_argument("--target", metavar="TARGET.json", required=True, help='{"left": [[u, v], ...], "right": [...]}')
    s.add_argument("--dt", type=_positive("--dt"), default=None,
                   help=f"control period in seconds (default {DEFAULT_DT})")
    s.add_argument("--law", choices=("model", "jacobian"), default=None,
                   help="model: move towards the model's configuration for the measured error (default); "
                        "jacobian: the paper's q̇ = -λ J⁺ (s - s*) (eq 25)")
    s.add_argument("--gain", choices=("adaptive", "constant"), default=None, help="gain schedule (default adaptive)")
    s.add_argument("--lam", type=_positive("--lam"), default=None, help="constant gain λ [1/s]")
    s.add_argument("--lam-0", type=_positive("--lam-0"), default=None, help="adaptive gain at zero error [1/s]")
    s.add_argument("--lam-inf", type=_positive("--lam-inf"), default=None, help="adaptive gain at large error [1/s]")
    s.add_argument("--joint-limits", metavar="LIMITS.json", default=None,
                   help='{"lower": [n], "upper": [n]} radians (metres for prismatic joints): no command leaves them within one period')
    s.add_argument("--max-qdot", type=_positive("--max-qdot"), default=None, help="joint speed limit [rad/s; m/s for prismatic joints]")
    s.add_argument("--tol-px", type=_positive("--tol-px"), default=None, help="convergence tolerance [px]")
    s.add_argument("--posture", metavar="Q.json", default=None,
                   help='{"q": [n]}: a redundant arm (more joints than the images fix) goes to the solution '
                        "nearest this posture; default: the one nearest its current reading (least joint motion)")
    s.set_defaults(func=cmd_servo)

    m = sub.add_parser("metric", help="self-calibration: axis angles, link lengths, intrinsics",
                       description='Recover the metric robot and both cameras from a projective model and print '
                                   '{"axis_angles_deg": [...], "link_lengths": [...], "K_left": 3x3, "K_right": 3x3, '
                                   '...} (one JSON line), or tables with --table.')
    m.add_argument("model", metavar="MODEL.json")
    m.add_argument("--trials", metavar="TRIALS.json", default=None,
                   help="refine on these observations (the model's trial data) instead of the model's predictions")
    m.add_argument("--table", action="store_true", help="human-readable tables instead of JSON")
    m.add_argument("--no-refine", action="store_true", help="linear upgrade only (no metric bundle adjustment)")
    m.set_defaults(func=cmd_metric)

    r = sub.add_parser("report", help="markdown report like the paper's Table 1 (residuals, axes, intrinsics)",
                       description="Per-joint residuals with fixed and free markers, axis angles, link lengths, DH "
                                   "parameters and intrinsics from metric self-calibration, with the simulator's "
                                   "true values beside them when the trial file holds them. Calibrates TRIALS.json "
                                   "unless --model is given.")
    r.add_argument("trials", metavar="TRIALS.json", help="trial data (projkin-trials/1)")
    r.add_argument("--model", metavar="MODEL.json", default=None, help="use this model instead of calibrating")
    r.add_argument("-o", "--output", metavar="REPORT.md", default=None, help="write here instead of stdout")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    r.set_defaults(func=cmd_report)
    return p


def _error(message: str) -> None:
    try:
        sys.stderr.write(f"error: {_one_line(message)}\n")
        sys.stderr.flush()
    except Exception:
        pass


def _on_sigterm(signum, frame):
    raise _Terminated()


def main(argv: list[str] | None = None) -> int:
    """Run the ``projkin`` command line; returns the exit code (0, 2, or 130 on Ctrl-C)."""
    old_term = None
    try:
        old_term = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread (e.g. called from a test runner thread)
        pass
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if args.command is None:
            raise CommandError("missing command (calibrate, predict, servo, metric or report); see projkin --help")
        return args.func(args)
    except SystemExit as e:  # --help / --version
        return e.code if isinstance(e.code, int) else EXIT_OK
    except (CommandError, ValueError) as e:
        _error(str(e))
    except OSError as e:
        if isinstance(e, BrokenPipeError):  # the reader went away (`| head`): not our failure
            _silence_stdout()
            return EXIT_OK
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        _error(f"{where}{e.strerror or e}")
    except KeyboardInterrupt:
        _error("interrupted")
        return EXIT_INTERRUPTED
    except _Terminated:
        _error("terminated")
        return EXIT_TERMINATED
    except Exception as e:  # a bug: still one line and exit 2, never a traceback
        _error(f"internal: {type(e).__name__}: {e}")
    finally:
        if old_term is not None:
            try:
                signal.signal(signal.SIGTERM, old_term)
            except ValueError:
                pass
    return EXIT_ERROR


def _silence_stdout() -> None:
    # After EPIPE, Python would complain again when flushing stdout at exit.
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):
        pass


if __name__ == "__main__":
    raise SystemExit(main())
