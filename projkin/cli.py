"""The ``projkin`` command (docs/interface.md): ``calibrate``, ``predict``, ``servo``, ``metric``, ``report``.

Every command exits 0 on success and 2 on bad input or failure, printing exactly one line
``error: <what and where>`` on stderr and never a traceback; SIGINT exits 130 and SIGTERM 143
(``projkin.entry``). ``-o`` goes through ``projkin.io.write_output``, so nothing given is
overwritten on error. The maths modules are imported only
by the command that needs them: a bad input file is reported even if they are missing or broken.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import math
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Callable, TextIO

import numpy as np

from projkin import __version__, entry
from projkin import io as pio
from projkin.io import checks as io_checks
from projkin.io import jsonfile
from projkin.model import ProjectiveModel
from projkin.trials import TrialData

EXIT_OK = 0
EXIT_ERROR = 2
EXIT_INTERRUPTED = entry.EXIT_INTERRUPTED
EXIT_TERMINATED = entry.EXIT_TERMINATED
DEFAULT_DT = 0.1  # s, the servo's control period (10 Hz as in the paper)
MAX_LINE_BYTES = 1 << 24  # a servo input line longer than 16 MiB is refused, not buffered


class CommandError(Exception):
    """A failure to report as ``error: <message>`` with exit code 2."""


_Terminated = entry.Terminated  # SIGTERM as an exception (projkin.entry), so temporary files are cleaned up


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


class Progress:
    """``progress(stage, fraction)`` callback printing ``[calibrate] <stage> 40%`` on stderr.

    On a terminal one line is rewritten in place; otherwise (logs, pipes) a line is printed when
    the stage changes or the fraction advances by 10%, so logs stay short.
    """

    HEARTBEAT_S = 30.0  # a stage lasting longer (a fit of many samples) says it is still working

    def __init__(self, stream: TextIO, enabled: bool = True) -> None:
        import threading

        self.stream = stream
        self.enabled = enabled
        self.tty = enabled and getattr(stream, "isatty", lambda: False)()
        self.stage: str | None = None
        self.last_pct = -100.0
        self.dirty = False
        self._lock = threading.Lock()
        self._since = time.monotonic()
        self._stop = threading.Event()
        self._thread = None
        if enabled:
            self._thread = threading.Thread(target=self._heartbeat, name="projkin-progress", daemon=True)
            self._thread.start()

    def _heartbeat(self) -> None:
        while not self._stop.wait(self.HEARTBEAT_S):
            with self._lock:
                elapsed = time.monotonic() - self._since
                if self.stage is None or elapsed < self.HEARTBEAT_S or self._stop.is_set():
                    continue
                try:
                    text = f"[calibrate] {self.stage} (still working, {int(elapsed // 60)}m{int(elapsed % 60):02d}s)"
                    self.stream.write(("\r" + text + "\033[K") if self.tty else text + "\n")
                    self.stream.flush()
                except Exception:
                    pass

    def __call__(self, stage: str, fraction: float | None = None) -> None:
        if not self.enabled:
            return
        with self._lock:
            self._report(stage, fraction)

    def _report(self, stage: str, fraction: float | None) -> None:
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
            if stage != self.stage:
                self._since = time.monotonic()
            self.stage = stage
            self.stream.flush()
        except Exception:
            pass

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            self._close()

    def _close(self) -> None:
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
    if m.uncertainty is not None and t is not None:
        lines.append(_typical_error_line(m, t))
    if m.warnings:
        lines.append(f"warnings ({len(m.warnings)}):")
        lines += [f"  - {_one_line(w)}" for w in m.warnings]
    else:
        lines.append("warnings: none")
    if numerical:
        lines.append(f"numerical warnings during the fit: {len(numerical)} (first: {_one_line(numerical[0])})")
    return "\n".join(lines)


def _typical_error_line(m: ProjectiveModel, t: TrialData) -> str:
    """The predicted held-out error at typical configurations (from the fit's covariance)."""
    try:
        e = _module("projkin.estimation.uncertainty").typical_error(m, t)
    except (ValueError, np.linalg.LinAlgError) as exc:
        return f"predicted held-out error: not available ({_one_line(str(exc))})"
    return (f"predicted held-out error: median {_fmt_px(e['median_px'])} px, RMS {_fmt_px(e['rms_px'])} px "
            f"(noise-free truth, random configurations within the trial motions' ranges; "
            f"noise σ̂ = {_fmt_px(e['sigma_px'])} px)")


def _same_file(a: str, b: str) -> bool:
    if pio.is_stdout(b):
        return False
    try:
        return Path(a).resolve() == Path(b).resolve()
    except (OSError, RuntimeError):
        return False


def check_output(output: str, *inputs: str | None) -> None:
    """Before any long work: ``-o`` can be written (``pio.output_target``) and is no input file."""
    for given in inputs:
        if given is not None and _same_file(given, output):
            raise CommandError(f"{output}: is an input file; refusing to overwrite it")
    pio.output_target(output)


def _info_stream(output: str | None) -> TextIO:
    """Where a command's messages go: stderr when ``-o -`` (or ``/dev/stdout``) puts the result on stdout."""
    return sys.stderr if output is not None and pio.is_stdout(output) else sys.stdout


def cmd_calibrate(args: argparse.Namespace) -> int:
    trials = pio.load_trials(args.trials)
    check_output(args.output, args.trials)  # fail before a long fit rather than after it
    _check_calibratable(trials, args.trials)

    calibration = _module("projkin.estimation.calibration")
    progress = Progress(sys.stderr, enabled=not args.quiet)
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
    info = _info_stream(args.output)
    if info is sys.stdout:
        print(f"model written to {args.output}", file=info)
    print(calibration_report(model, trials, numerical), file=info, flush=True)
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# predict


def _points_json(a: np.ndarray) -> list:
    """(K, M, 2) pixels → nested lists, ``null`` for missing (NaN) predictions."""
    return [[[float(p[0]), float(p[1])] if np.isfinite(p).all() else None for p in row] for row in a]


def read_q_file(path: str, n_joints: int) -> np.ndarray:
    """(K, n) configurations from ``{"q": [[n numbers], ...]}``."""
    obj = pio.load_json(path, "q")
    w = io_checks.Where(path)
    if not isinstance(obj, dict):
        raise ValueError(f'{path}: expected a JSON object {{"q": [[{n_joints} numbers], ...]}}, got {io_checks.show(obj)}')
    if "q" not in obj:
        raise w.key("q").error(f"missing (expected a list of configurations of {n_joints} joint angles)")
    qs = obj["q"]
    if not isinstance(qs, list):
        raise w.key("q").error(f"expected a list of configurations, got {io_checks.show(qs)}")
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
    out = {"left": _points_json(left), "right": _points_json(right)}
    if args.covariance:
        out.update(prediction_covariance_json(model, q, left, right, args.model, args.trials))
    _write_line(sys.stdout, out)
    return EXIT_OK


def model_uncertainty(model: ProjectiveModel, where: str, trials_path: str | None):
    """The model's uncertainty block, or one computed from its trials (old model files)."""
    if trials_path is not None:
        uncertainty = _module("projkin.estimation.uncertainty")
        trials = _load_matching_trials(trials_path, model)
        try:
            return uncertainty.uncertainty_from_trials(model, trials)
        except (ValueError, np.linalg.LinAlgError) as e:
            raise CommandError(f"{trials_path}: cannot estimate the model's uncertainty: {e}") from None
    if model.uncertainty is None:
        raise CommandError(f'{where}: has no "uncertainty" block (written by an older projkin '
                           "calibrate): calibrate again, or give --trials TRIALS.json (the model's "
                           "trial data) to compute it")
    return model.uncertainty


def prediction_covariance_json(model: ProjectiveModel, q: np.ndarray, left: np.ndarray,
                               right: np.ndarray, where: str, trials_path: str | None) -> dict:
    """``{"left_cov", "right_cov"}``: (K, M) 2×2 covariances (px²), null where no prediction."""
    u = model_uncertainty(model, where, trials_path)
    uncertainty = _module("projkin.estimation.uncertainty")
    C = uncertainty.prediction_covariance(u, q) if len(q) else np.empty((0, 2, model.n_markers, 2, 2))
    out = {}
    for c, (name, uv) in enumerate((("left_cov", left), ("right_cov", right))):
        out[name] = [[C[k, c, m].tolist() if np.isfinite(uv[k, m]).all() else None
                      for m in range(model.n_markers)] for k in range(len(q))]
    return out


# --------------------------------------------------------------------------------------------
# plan


def plan_report(plan) -> str:
    """Short human-readable summary of a trial plan."""
    lines = ["joint  interval used [rad]           positions  (feasible interval)"]
    for i in range(len(plan.reference_q)):
        v = plan.q[plan.joint == i, i]
        lo, hi = plan.intervals[i]
        lines.append(f"{i:5d}  [{v.min():+.3f}, {v.max():+.3f}]  {v.size:>17}  ([{lo:+.3f}, {hi:+.3f}])")
    uniform = getattr(plan, "uniform_predicted_rms_px", float("nan"))
    gain = (plan.predicted_rms_px / uniform) ** 2 if uniform > 0 else float("nan")
    lines.append(f"predicted held-out RMS of the next fit: {_fmt_px(plan.predicted_rms_px)} px "
                 f"({gain:.2f}x the variance of uniform spacing on the same intervals; "
                 f"{getattr(plan, 'criterion', 'A')}-optimal design; the given model's own: "
                 f"{_fmt_px(getattr(plan, 'model_predicted_rms_px', float('nan')))} px)")
    lines.append(f"total joint travel: {plan.travel:.2f} (from the reference, through every sample, and back)")
    lines += [f"note: {_one_line(n)}" for n in plan.notes]
    return "\n".join(lines)


def cmd_plan(args: argparse.Namespace) -> int:
    for given in (args.model, args.joint_limits, args.trials):
        if given is not None and args.output != "-" and _same_file(given, args.output):
            raise CommandError(f"{args.output}: is an input file; refusing to overwrite it")
    model = pio.load_model(args.model)
    lower, upper = read_joint_limits(args.joint_limits, model.n_joints)
    if args.trials is not None or model.uncertainty is None:
        model = dataclasses.replace(model, uncertainty=model_uncertainty(model, args.model, args.trials))
    plan_module = _module("projkin.estimation.plan")
    config = plan_module.PlanConfig(positions=args.positions, margin_px=args.margin_px,
                                    region_offset=args.region, criterion=args.criterion,
                                    distortion=args.distortion)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            plan = plan_module.plan_trials(model, lower, upper, config)
        except np.linalg.LinAlgError as e:
            raise CommandError(f"plan: {args.model}: numerical failure: {e}") from None
        except ValueError as e:
            raise CommandError(f"plan: {args.model}: {e}") from None
    text = pio.dumps(plan.to_json())
    report = plan_report(plan)
    if args.output == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        sys.stderr.write(report + "\n")
    else:
        pio.write_atomic(args.output, text)
        print(f"plan written to {args.output}: {len(plan.q)} samples")
        print(report)
    return EXIT_OK


def cmd_check_target(args: argparse.Namespace) -> int:
    model = pio.load_model(args.model)
    target_left, target_right = read_target(args.target, model.n_markers)
    lower = upper = None
    if args.joint_limits:
        lower, upper = read_joint_limits(args.joint_limits, model.n_joints)
    targets = _module("projkin.control.targets")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check = targets.check_target(model, target_left, target_right, q_lower=lower, q_upper=upper,
                                     accept_px=args.accept_px)
    _write_line(sys.stdout, check.to_json())
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# servo


def _write_line(stream: TextIO, obj: Any) -> None:
    stream.write(json.dumps(jsonfile.plain(obj), allow_nan=False) + "\n")
    stream.flush()


def read_target(path: str, n_markers: int) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2), (M, 2) target images from ``{"left": [[u, v] | null, ...], "right": [...]}``."""
    return _module("projkin.control.targets").parse_target(pio.load_json(path, "target"), path, n_markers)


def read_joint_limits(path: str, n_joints: int) -> tuple[np.ndarray, np.ndarray]:
    """(lower (n,), upper (n,)) from ``{"lower": [n], "upper": [n]}`` (radians)."""
    obj = pio.load_json(path, "joint limits")
    w = io_checks.Where(path)
    if not isinstance(obj, dict):
        raise w.error(f'expected {{"lower": [...], "upper": [...]}}, got {io_checks.show(obj)}')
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
                                 "dt": args.dt, "max_qddot": args.max_qddot,
                                 "latency_periods": args.latency_periods, "settle_periods": args.settle_periods,
                                 "settle_px": args.settle_px, "exposure_s": getattr(args, "exposure_s", None),
                                 "max_image_speed_px": getattr(args, "max_image_speed", None)}.items()
              if v is not None}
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
    w = io_checks.Where(path)
    if not isinstance(obj, dict) or "q" not in obj:
        raise w.error(f'expected {{"q": [{n_joints} joint readings]}}, got {io_checks.show(obj)}')
    return pio.parse_joints(obj["q"], w.key("q"), n_joints)


def parse_servo_line(text: str, where: str, n_joints: int, n_markers: int):
    """(q (n,), left (M, 2), right (M, 2), t or None, t_image or None) from one JSON line
    ``{"q": [...], "left": [...], "right": [...], "t": seconds, "t_image": seconds}`` (both
    times optional; ``t_image``: when the images were exposed, mid-exposure)."""
    if not text.strip():
        raise ValueError(f"{where}: empty line")
    obj = pio.loads(text, where)
    w = io_checks.Where(where)
    if not isinstance(obj, dict):
        raise w.error(f'expected a JSON object {{"q": [...], "left": [...], "right": [...]}}, got {io_checks.show(obj)}')
    out = []
    for key in ("q", "left", "right"):
        if key not in obj:
            raise w.key(key).error("missing")
        parse = pio.parse_joints if key == "q" else pio.parse_points
        out.append(parse(obj[key], w.key(key), n_joints if key == "q" else n_markers))
    # "t" is returned as given: `projkin.control.safety.TimeStamps` checks it (size, order) line by line.
    t_image = obj.get("t_image")
    if t_image is not None and (isinstance(t_image, bool) or not isinstance(t_image, (int, float))
                                or not math.isfinite(t_image)):
        raise w.key("t_image").error(f"expected a finite time in seconds, got {io_checks.show(t_image)}")
    return (*out, obj.get("t"), t_image)


def _finite_or_none(v: Any) -> float | None:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def servo_answer(servo, text: str, where: str, n_joints: int, n_markers: int, stamps=None) -> dict:
    """The answer to one stdin line: a command, or zero ``qdot`` with an ``"error"`` field.

    A line with a time ``"t"`` gets ``"t"`` and ``"valid_until"`` = t + dt back: the robot's
    watchdog must not apply the command after that (see ``projkin.control.safety.Watchdog``). ``stamps``
    (a ``projkin.control.safety.TimeStamps``) refuses implausible or out-of-order stamps and warns
    (``"warning"`` field) about repeated ones. Whatever the line, the answer is a dict: the
    loop goes on.
    """
    answer = _servo_answer(servo, text, where, n_joints, n_markers, stamps)
    if answer.get("error") and hasattr(servo, "hold"):
        servo.hold()  # the robot stops on this answer: the servo must know (motion in flight)
    return answer


def _servo_answer(servo, text: str, where: str, n_joints: int, n_markers: int, stamps) -> dict:
    zero = [0.0] * n_joints
    try:
        q, left, right, t, t_image = parse_servo_line(text, where, n_joints, n_markers)
    except ValueError as e:
        return {"qdot": zero, "error_px": None, "converged": False, "error": _one_line(e)}
    except Exception as e:  # e.g. RecursionError, MemoryError on a hostile line: still one answer
        return {"qdot": zero, "error_px": None, "converged": False,
                "error": f"{where}: unusable line: {type(e).__name__}"}
    warning = None
    try:
        if stamps is None:
            stamps = _module("projkin.control").TimeStamps()
        t, warning = stamps.check(t)
        if t_image is not None and t is None:
            t_image, warning = None, "t_image ignored: the line has no t to measure it against"
        elif t_image is not None and t_image > t:
            raise ValueError(f"t_image: {t_image!r} is after the line's t = {t!r} (images are exposed before "
                             "their joint reading)")
    except ValueError as e:
        return {"qdot": zero, "error_px": None, "converged": False, "error": f"{where}: {_one_line(e)}"}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cmd = servo.step(q, left, right, t=t, t_image=t_image)
        qdot = np.asarray(cmd.qdot, dtype=float)
        if qdot.shape != (n_joints,) or not np.isfinite(qdot).all():
            # Never hand a robot NaN or a wrong-length command: stop instead.
            raise RuntimeError(f"servo produced an unusable qdot {qdot.tolist()}")
        cfg = servo.config
        # The cap last, on exactly what is sent, whatever the controller did.
        qdot = _module("projkin.control").safe_command(q, qdot, cfg.dt, cfg.max_qdot, cfg.q_lower, cfg.q_upper)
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
    if getattr(cmd, "bridged", 0):
        out["bridged"] = int(cmd.bridged)  # marker images the model predicted over a short loss
    if t is not None:
        out["t"] = float(t)
        out["valid_until"] = float(t) + float(servo.config.dt)
    if warning:
        out["warning"] = warning
    return out


def cmd_servo(args: argparse.Namespace) -> int:
    model = pio.load_model(args.model)
    target_left, target_right = read_target(args.target, model.n_markers)
    servo_module = _module("projkin.control")
    config = servo_config(servo_module, args, model.n_joints)
    try:
        servo = servo_module.Servo(model, target_left, target_right, config)
    except ValueError as e:
        raise CommandError(f"servo: {e}") from None

    stdin = sys.stdin.buffer if hasattr(sys.stdin, "buffer") else None
    stamps = servo_module.TimeStamps()
    n_line = 0
    while True:
        raw = stdin.readline(MAX_LINE_BYTES) if stdin is not None else sys.stdin.readline(MAX_LINE_BYTES)
        if not raw:
            return EXIT_OK  # end of input
        n_line += 1
        where = f"line {n_line}"
        if len(raw) >= MAX_LINE_BYTES and not raw.endswith(b"\n" if isinstance(raw, bytes) else "\n"):
            # Skip the rest of an endless line in bounded pieces, then answer it once.
            while raw and not raw.endswith(b"\n" if isinstance(raw, bytes) else "\n"):
                raw = stdin.readline(MAX_LINE_BYTES) if stdin is not None else sys.stdin.readline(MAX_LINE_BYTES)
            _write_line(sys.stdout, {"qdot": [0.0] * model.n_joints, "error_px": None, "converged": False,
                                     "error": f"{where}: longer than {MAX_LINE_BYTES} bytes"})
            continue
        if isinstance(raw, bytes):
            try:
                text = raw.decode("utf-8")
            except UnicodeDecodeError:
                _write_line(sys.stdout, {"qdot": [0.0] * model.n_joints, "error_px": None, "converged": False,
                                         "error": f"{where}: not UTF-8 text"})
                continue
        else:
            text = raw
        _write_line(sys.stdout, servo_answer(servo, text, where, model.n_joints, model.n_markers, stamps))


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
    std = _metric_std(model, args.model, args.trials, args.std) if args.std else None
    if args.table:
        truth = trials.meta.get("truth") if trials is not None else None
        text = metric.format_table(result, truth)
        if std is not None:
            text += "\n" + _metric_std_lines(std)
        sys.stdout.write(text + "\n")
        sys.stdout.flush()
    else:
        _write_line(sys.stdout, result.to_json() | ({} if std is None else {"std": std}))
    return EXIT_OK


def _metric_std(model: ProjectiveModel, where: str, trials_path: str | None, n: int) -> dict:
    """Standard deviations of the metric results from the fit's covariance (Monte Carlo)."""
    if n < 2:
        raise CommandError(f"--std: expected a number of sampled models >= 2, got {n}")
    u = model_uncertainty(model, where, trials_path)
    metric_std = _module("projkin.metric.std")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            std = metric_std.metric_std(dataclasses.replace(model, uncertainty=u), n=n)
        except (ValueError, np.linalg.LinAlgError) as e:
            raise CommandError(f"metric: {where}: --std: {e}") from None
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in std.items()}


def _metric_std_lines(std: dict) -> str:
    def row(v):
        return ", ".join(f"{x:.3g}" for x in np.ravel(v))
    return "\n".join([
        f"standard deviations (fit covariance, {std['n_samples']} sampled models, linear upgrade):",
        f"  axis angles [deg]: {row(std['axis_angles_deg'])}",
        f"  link lengths: {row(std['link_lengths'])}",
        f"  K_left  fx, fy, skew, cx, cy: {row(np.asarray(std['K_left'])[[0, 1, 0, 0, 1], [0, 1, 1, 2, 2]])}",
        f"  K_right fx, fy, skew, cx, cy: {row(np.asarray(std['K_right'])[[0, 1, 0, 0, 1], [0, 1, 1, 2, 2]])}"])


# --------------------------------------------------------------------------------------------
# report


def cmd_report(args: argparse.Namespace) -> int:
    if args.std < 0 or args.std == 1:
        raise CommandError(f"--std: expected 0 (off) or a number of sampled models >= 2, got {args.std}")
    trials = pio.load_trials(args.trials)
    if args.output is not None:
        check_output(args.output, args.trials, args.model)
    if args.model is not None:
        model = pio.load_model(args.model)
        if trials.n_joints != model.n_joints or trials.n_markers != model.n_markers:
            raise CommandError(f"{args.trials}: {trials.n_joints} joints and {trials.n_markers} markers, but "
                               f"{args.model} has {model.n_joints} joints and {model.n_markers} markers")
    else:
        _check_calibratable(trials, args.trials)
        calibration = _module("projkin.estimation.calibration")
        progress = Progress(sys.stderr, enabled=not args.quiet)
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
    std = None
    if result is not None and args.std:
        if model.uncertainty is None:  # an older model file: from its trials, no refit
            try:
                model = dataclasses.replace(model, uncertainty=_module("projkin.estimation.uncertainty")
                                            .uncertainty_from_trials(model, trials))
            except (ValueError, np.linalg.LinAlgError):
                pass  # the report says the std is not available
        std = _module("projkin.metric.std").safe_metric_std(model, n=args.std)
    text = metric.report_markdown(model, result, trials=trials, truth=truth,
                                  source=Path(args.trials).name, metric_error=failure, std=std)
    if args.output is None:
        sys.stdout.write(text)
        sys.stdout.flush()
    else:
        pio.write_output(args.output, text)
        if _info_stream(args.output) is sys.stdout:
            print(f"report written to {args.output}")
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# detect, trials-from-images (docs/interface.md, projkin-images/1)


def _int_list(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def _float_list(text: str) -> list[float]:
    try:
        out = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise argparse.ArgumentTypeError(f"expected finite numbers, got {text!r}")
    return out


def cmd_detect(args: argparse.Namespace) -> int:
    images = _module("projkin.vision.images")
    detection = _module("projkin.vision")
    n = args.n_markers
    if n < 1:
        raise CommandError(f"--n-markers: expected a positive integer, got {n}")
    if args.aruco is not None:
        if args.ids is None or len(args.ids) != n:
            raise CommandError(f"--ids: expected {n} tag ids (one per marker, --n-markers {n}), "
                               f"got {0 if args.ids is None else len(args.ids)}")
        detection.aruco_dictionary(args.aruco)  # unknown name: error before reading images
        spec = images.MarkerSpec("aruco", dictionary=args.aruco, ids=args.ids)
        predicted = {"left": None, "right": None}
    else:
        if args.model is None or args.q is None:
            raise CommandError("blobs need --model MODEL.json and --q q1,q2,... (markers are ordered by the "
                               "model's prediction), or give --aruco DICT --ids ...")
        model = pio.load_model(args.model)
        if model.n_markers != n:
            raise CommandError(f"{args.model}: has {model.n_markers} markers, but --n-markers is {n}")
        if len(args.q) != model.n_joints:
            raise CommandError(f"--q: expected {model.n_joints} joint values for {args.model}, got {len(args.q)}")
        kinematics = _module("projkin.kinematics")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pl, pr_ = kinematics.predict_images(model, np.asarray(args.q, float)[None])  # windows: measured
        predicted = {"left": np.asarray(pl, float)[0], "right": np.asarray(pr_, float)[0]}
        spec = images.MarkerSpec("blobs", seeds=predicted)
    out = {}
    for cam, file in (("left", args.left), ("right", args.right)):
        img = images.read_image(file)
        out[cam] = images.MarkerFinder(spec, n, cam).find(img, predicted[cam])
    _write_line(sys.stdout, {"left": _points_json(out["left"][None])[0], "right": _points_json(out["right"][None])[0]})
    return EXIT_OK


def cmd_trials_from_images(args: argparse.Namespace) -> int:
    images = _module("projkin.vision.images")
    index = images.load_index(args.index)
    if args.output != "-":
        if _same_file(args.index, args.output):
            raise CommandError(f"{args.output}: is the input index file; refusing to overwrite it")
        for s in index.samples:
            for file in (s.left, s.right):
                if _same_file(str(file), args.output):
                    raise CommandError(f"{args.output}: is an input image; refusing to overwrite it")
        out_dir = Path(args.output).parent
        if not out_dir.is_dir():
            raise CommandError(f"{args.output}: cannot write: directory {str(out_dir)!r} does not exist")
    tty = sys.stderr.isatty()

    def progress(done: int, total: int) -> None:
        if args.quiet:
            return
        if tty:
            sys.stderr.write(f"\r[trials-from-images] {done}/{total} pairs\033[K" + ("\n" if done == total else ""))
        elif done == total or done % max(total // 10, 1) == 0:
            sys.stderr.write(f"[trials-from-images] {done}/{total} pairs\n")
        sys.stderr.flush()

    trials = images.trials_from_images(index, progress=progress)
    obj = pio.trials_to_json(trials)
    pio.trials_from_json(obj, f"{args.output} (not written: the markers found are not enough)")
    text = pio.dumps(obj)
    if args.output == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
    else:
        pio.write_atomic(args.output, text)
    found_l, found_r = np.isfinite(trials.left).all(-1), np.isfinite(trials.right).all(-1)
    total = found_l.size
    msg = (f"{index.n_markers} markers in {trials.n_samples} stereo pairs: found {int(found_l.sum())}/{total} left, "
           f"{int(found_r.sum())}/{total} right")
    lost = [f"{m}: {int((~found_l[:, m]).sum())}+{int((~found_r[:, m]).sum())}" for m in range(index.n_markers)
            if (~found_l[:, m]).any() or (~found_r[:, m]).any()]
    msg += "; lost (left+right) " + ", ".join(lost) if lost else "; none lost"
    print(msg, file=sys.stderr if args.output == "-" else sys.stdout)
    if args.output != "-":
        print(f"trial data written to {args.output}")
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# main


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="projkin", description="Visual servoing with projective kinematics and two uncalibrated "
                                            "cameras. File formats: docs/interface.md.")
    p.add_argument("--version", action="version", version=f"projkin {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    c = sub.add_parser("calibrate", help="fit the projective kinematic model to trial data",
                       description="Fit the projective kinematic model (all steps) and print a short report.")
    c.add_argument("trials", metavar="TRIALS.json", help="trial data (projkin-trials/1)")
    c.add_argument("-o", "--output", metavar="MODEL.json", required=True,
                   help="model file to write (projkin-model/1); '-' for stdout (the report then goes to stderr)")
    c.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    c.add_argument("--distortion", choices=("auto", "none", "division"), default="auto",
                   help="lens model: auto — one radial division parameter per camera when the data support it "
                        "(default; tested on the pinhole fit's inliers); none — pinhole cameras; division — "
                        "always fitted")
    c.add_argument("--rigidity", type=_non_negative("--rigidity"), default=1000.0,
                   help="weight of the rigidity prior (all joints one rigid arm; 0: the plain "
                        "projective model of the paper; default 1000)")
    c.set_defaults(func=cmd_calibrate)

    pr = sub.add_parser("predict", help="predicted marker images at given configurations",
                        description='Print {"left": [[[u, v], ...], ...], "right": [...]} for each q of QS.json.')
    pr.add_argument("model", metavar="MODEL.json")
    pr.add_argument("--q-file", metavar="QS.json", required=True, help='{"q": [[n numbers], ...]}')
    pr.add_argument("--covariance", action="store_true",
                    help='add "left_cov" and "right_cov": each prediction\'s 2x2 covariance [px^2] '
                         "from the fit's own uncertainty")
    pr.add_argument("--trials", metavar="TRIALS.json", default=None,
                    help="with --covariance: compute the uncertainty from the model's trial data "
                         "(for a model file without an uncertainty block)")
    pr.set_defaults(func=cmd_predict)

    pl = sub.add_parser("plan", help="trial motions that make the next fit predict best",
                        description="From a model (e.g. fitted to a short first trial), choose for each joint the "
                                    "positions of its trial motion, within the limits, every marker predicted inside "
                                    "both images, that minimise the next fit's predicted held-out error "
                                    "(A- or D-optimal design, docs/method.md §11). Writes projkin-plan/1 in recording "
                                    "order.")
    pl.add_argument("model", metavar="MODEL.json")
    pl.add_argument("--joint-limits", metavar="LIMITS.json", required=True, help='{"lower": [n], "upper": [n]}')
    pl.add_argument("--positions", type=int, default=9, help="positions per joint (default 9, at least 3)")
    pl.add_argument("--margin-px", type=_non_negative("--margin-px"), default=20.0,
                    help="every marker predicted at least this far inside both images (default 20)")
    pl.add_argument("--region", type=_positive("--region"), default=None,
                    help="working region: reference ± this per joint (default: every configuration the "
                         "trial motions can see)")
    pl.add_argument("--criterion", choices=("A", "D"), default="A",
                    help="A: least mean variance of the predicted images (default); D: least mean "
                         "log-determinant of their 2x2 covariances (every point's relative gain alike)")
    pl.add_argument("--distortion", choices=("auto", "none"), default="auto",
                    help="the lens model of the next calibrate: auto (default; both cameras' lens parameters "
                         "are weighed too, at 0 when the model has no lens) or none (pinhole cameras)")
    pl.add_argument("--trials", metavar="TRIALS.json", default=None,
                    help="the model's trial data, to compute its uncertainty (for a model file without it)")
    pl.add_argument("-o", "--output", metavar="PLAN.json", required=True, help="plan file to write (- for stdout)")
    pl.set_defaults(func=cmd_plan)

    s = sub.add_parser("servo", help="visual servo over JSON lines on stdin/stdout",
                       description='Each stdin line {"q": [...], "left": [...], "right": [...], "t": s, "t_image": s} '
                                   '("t", the reading\'s time, and "t_image", when its images were exposed '
                                   '(mid-exposure), optional) is answered by one stdout line {"qdot": [...], '
                                   '"error_px": e, "converged": bool}; "error_px" is null when no marker with a target '
                                   'was measured (or predicted by the model over a short loss) that period. A line it '
                                   'cannot use (or a time stamp out of order) is answered by zero qdot and an "error" '
                                   'field.')
    s.add_argument("model", metavar="MODEL.json")
    s.add_argument("--target", metavar="TARGET.json", required=True, help='{"left": [[u, v], ...], "right": [...]}')
    s.add_argument("--dt", type=_positive("--dt"), default=None,
                   help=f"control period in seconds (default {DEFAULT_DT})")
    s.add_argument("--law", choices=("model", "jacobian"), default=None,
                   help="model: move towards the model's configuration for the measured error (default); "
                        "jacobian: the paper's q̇ = -λ J⁺ (s - s*) (eq 25)")
    s.add_argument("--gain", choices=("planned", "adaptive", "constant"), default=None,
                   help="planned: straight to the verified goal at the speed/acceleration limits (default); "
                        "adaptive: λ from λ₀ near to λ∞ far from the target; constant: λ = --lam")
    s.add_argument("--lam", type=_positive("--lam"), default=None, help="constant gain λ [1/s]")
    s.add_argument("--lam-0", type=_positive("--lam-0"), default=None, help="adaptive gain at zero error [1/s]")
    s.add_argument("--lam-inf", type=_positive("--lam-inf"), default=None, help="adaptive gain at large error [1/s]")
    s.add_argument("--joint-limits", metavar="LIMITS.json", default=None,
                   help='{"lower": [n], "upper": [n]} radians (metres for prismatic joints): no command leaves '
                        'them within one period')
    s.add_argument("--max-qdot", type=_positive("--max-qdot"), default=None,
                   help="joint speed limit [rad/s; m/s for prismatic joints], applied last: no component of any "
                        "answer exceeds it, whatever the readings and --joint-limits (default 1)")
    s.add_argument("--max-qddot", type=_positive("--max-qddot"), default=None,
                   help="joint acceleration limit of the planned motion [rad/s²] (default none)")
    s.add_argument("--latency-periods", type=int, default=None, metavar="N",
                   help="the robot's command latency in periods, when known (default: measured from the readings)")
    s.add_argument("--exposure-s", type=_non_negative("--exposure-s"), default=None, metavar="S",
                   help="the cameras' exposure time [s]: a line without \"t_image\" was exposed over the S before "
                        "its reading, so the servo plans from the configuration at mid-exposure (default: the reading's)")
    s.add_argument("--max-image-speed", type=_positive("--max-image-speed"), default=None, metavar="PX",
                   help="fastest a marker's image may move per period [px], predicted by the model for each command "
                        "(default: learned from the images: markers lost at speed lower it)")
    s.add_argument("--tol-px", type=_positive("--tol-px"), default=None, help="convergence tolerance [px]")
    s.add_argument("--settle-periods", type=int, default=None, metavar="N",
                   help="after the error falls below --tol-px, up to N periods servoing on the mean of the measured "
                        "errors before converged (default 0: converged at the first line within --tol-px, as the "
                        "JSON-lines protocol has it; 20 gives about 3x less error at rest at 0.1 px of noise)")
    s.add_argument("--settle-px", type=_positive("--settle-px"), default=None,
                   help="the settle ends once that mean and its noise are below this [px] (default 0.03)")
    s.add_argument("--posture", metavar="Q.json", default=None,
                   help='{"q": [n]}: a redundant arm (more joints than the images fix) goes to the solution '
                        "nearest this posture; default: the one nearest its current reading (least joint motion)")
    s.set_defaults(func=cmd_servo)

    ct = sub.add_parser("check-target", help="whether an image target can be reached (the model's best configuration)",
                        description='Print {"reachable": bool, "error_px": e, "q": [n], "inside_images": bool, ...}: '
                                    "the best configuration the model finds for the target, its image error, whether "
                                    "every target point lies inside both images; exit 0 either way.")
    ct.add_argument("model", metavar="MODEL.json")
    ct.add_argument("target", metavar="TARGET.json", help='{"left": [[u, v], ...], "right": [...]}')
    ct.add_argument("--joint-limits", metavar="LIMITS.json", default=None,
                    help='{"lower": [n], "upper": [n]}: the configuration must lie within them')
    ct.add_argument("--accept-px", type=_positive("--accept-px"), default=None,
                    help="largest RMS image error that counts as reached (default max(1, 3 × the model's residual))")
    ct.set_defaults(func=cmd_check_target)

    m = sub.add_parser("metric", help="self-calibration: axis angles, link lengths, intrinsics",
                       description='Recover the metric robot and both cameras from a projective model and print '
                                   '{"axis_angles_deg": [...], "link_lengths": [...], "K_left": 3x3, "K_right": 3x3, '
                                   '...} (one JSON line), or tables with --table.')
    m.add_argument("model", metavar="MODEL.json")
    m.add_argument("--trials", metavar="TRIALS.json", default=None,
                   help="refine on these observations (the model's trial data) instead of the model's predictions")
    m.add_argument("--table", action="store_true", help="human-readable tables instead of JSON")
    m.add_argument("--no-refine", action="store_true", help="linear upgrade only (no metric bundle adjustment)")
    m.add_argument("--std", type=int, default=0, metavar="N",
                   help='add "std": standard deviations of axis angles, link lengths and intrinsics from the '
                        "fit's covariance (N sampled models through the linear upgrade; e.g. 30)")
    m.set_defaults(func=cmd_metric)

    r = sub.add_parser("report", help="markdown report like the paper's Table 1 (residuals, axes, intrinsics)",
                       description="Per-joint residuals with fixed and free markers, axis angles, link lengths, DH "
                                   "parameters and intrinsics from metric self-calibration, with the simulator's "
                                   "true values beside them when the trial file holds them. Calibrates TRIALS.json "
                                   "unless --model is given.")
    r.add_argument("trials", metavar="TRIALS.json", help="trial data (projkin-trials/1)")
    r.add_argument("--model", metavar="MODEL.json", default=None, help="use this model instead of calibrating")
    r.add_argument("-o", "--output", metavar="REPORT.md", default=None, help="write here instead of stdout ('-': stdout)")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    r.add_argument("--std", type=int, default=30, metavar="N",
                   help="standard deviations of the metric results from N models sampled from the fit's "
                        "covariance (default 30; 0: none)")
    r.set_defaults(func=cmd_report)

    d = sub.add_parser("detect", help="find the markers in one stereo pair of images",
                       description='Print {"left": [[u, v] | null, ...], "right": [...]}. With --aruco, marker i is '
                                   'tag ids[i] (its point the intersection of its diagonals); without it, bright '
                                   'discs ordered by the model\'s prediction at --q.')
    d.add_argument("left", metavar="LEFT_IMAGE")
    d.add_argument("right", metavar="RIGHT_IMAGE")
    d.add_argument("--n-markers", type=int, required=True, help="number of markers M")
    d.add_argument("--aruco", metavar="DICT", default=None, help="OpenCV ArUco dictionary, e.g. DICT_4X4_50")
    d.add_argument("--ids", type=_int_list, default=None, metavar="I0,I1,...", help="tag id of each marker")
    d.add_argument("--model", metavar="MODEL.json", default=None, help="model predicting the discs (blobs)")
    d.add_argument("--q", type=_float_list, default=None, metavar="q1,q2,...", help="joint readings (blobs); write --q=-0.1,... when the first one is negative")
    d.set_defaults(func=cmd_detect)

    ti = sub.add_parser("trials-from-images", help="detect markers in a projkin-images/1 folder, write trial data",
                        description="Detect the markers in every image pair of INDEX.json and write the trial data "
                                    "(projkin-trials/1); lost markers are null.")
    ti.add_argument("index", metavar="INDEX.json", help="image index (projkin-images/1)")
    ti.add_argument("-o", "--output", metavar="TRIALS.json", required=True, help="trial data to write, - for stdout")
    ti.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    ti.set_defaults(func=cmd_trials_from_images)
    return p


def _error(message: str) -> None:
    if entry.signal_received():
        # A failure caused by the signal (a library can turn its exception into another, as
        # numpy's import makes an ImportError of it): the signal is the outcome, and
        # projkin.entry sets the exit code.
        message = entry.signal_message()
    entry._State.reported = True  # the run's one error line (a signal after it adds none)
    try:
        sys.stderr.write(f"error: {_one_line(message)}\n")
        sys.stderr.flush()
    except Exception:
        pass


def main(argv: list[str] | None = None) -> int:
    """Run the ``projkin`` command line; returns the exit code (0, 2, 130 on SIGINT, 143 on SIGTERM).

    The console script (``projkin.entry.main``) installs the signal handlers before this module
    is imported; called directly, SIGINT arrives as Python's KeyboardInterrupt.
    """
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if args.command is None:
            raise CommandError("missing command (calibrate, predict, plan, servo, check-target, metric, report, detect "
                               "or trials-from-images); see projkin --help")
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
