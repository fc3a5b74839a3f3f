"""What the commands share: argument types, the lazy import of the maths modules (`module`), the
progress line, output checks and the small readers of docs/interface.md's files."""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn, TextIO

import numpy as np

from projkin import io as pio
from projkin.io import jsonfile
from projkin.io.checks import Where, show
from projkin.model import ProjectiveModel
from projkin.trials import TrialData

EXIT_OK = 0
EXIT_ERROR = 2
DEFAULT_DT = 0.1  # s, the servo's control period (10 Hz as in the paper)
MAX_LINE_BYTES = 1 << 24  # a servo input line longer than 16 MiB is refused, not buffered


class CommandError(Exception):
    """A failure to report as ``error: <message>`` with exit code 2."""


class Parser(argparse.ArgumentParser):
    # argparse prints usage plus "prog: error: ..." and exits; we want one "error: ..." line.
    def error(self, message: str) -> NoReturn:
        raise CommandError(f"{self.prog}: {message} (see --help)")


def one_line(text: object) -> str:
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


def positive(name: str) -> Callable[[str], float]:
    return _number(name)


def non_negative(name: str) -> Callable[[str], float]:
    return _number(name, zero_ok=True)


def module(name: str):
    """Import a maths module when a command needs it (``sys.modules`` first, so tests can stub it)."""
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as e:
        if e.name == name:
            raise CommandError(f"internal: module {name} is missing from this installation") from None
        raise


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
            stage = one_line(stage)
            text = f"[calibrate] {stage}" + (f" {min(max(pct, 0.0), 100.0):3.0f}%" if math.isfinite(pct) else "")
            if self.tty:
                self.stream.write("\r" + text + "\033[K")
                self.dirty = True
            elif (
                stage != self.stage
                or not math.isfinite(pct)
                or pct >= self.last_pct + 10.0
                or (pct >= 100.0 > self.last_pct)
            ):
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


def check_calibratable(t: TrialData, where: str) -> None:
    """Before a long fit: every joint needs a trial motion that actually moves."""
    for j in range(t.n_joints):
        rows = t.joint == j
        if not rows.any():
            raise CommandError(
                f"{where}: samples: joint {j + 1} has no trial samples; calibrate needs a trial motion of every joint"
            )
        angles = t.q[rows, j]
        if np.ptp(angles) < 1e-6:
            raise CommandError(
                f"{where}: samples: joint {j + 1} does not move in its trial motion "
                f"(all {int(rows.sum())} samples at q[{j}] = {angles[0]:.6g})"
            )


def fmt_px(v: Any) -> str:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return "-"
    return f"{v:.3f}" if math.isfinite(v) else "-"


def same_file(a: str, b: str) -> bool:
    if pio.is_stdout(b):
        return False
    try:
        return Path(a).resolve() == Path(b).resolve()
    except (OSError, RuntimeError):
        return False


def check_output(output: str, *inputs: str | None) -> None:
    """Before any long work: ``-o`` can be written (``pio.output_target``) and is no input file."""
    for given in inputs:
        if given is not None and same_file(given, output):
            raise CommandError(f"{output}: is an input file; refusing to overwrite it")
    pio.output_target(output)


def info_stream(output: str | None) -> TextIO:
    """Where a command's messages go: stderr when ``-o -`` (or ``/dev/stdout``) puts the result on stdout."""
    return sys.stderr if output is not None and pio.is_stdout(output) else sys.stdout


def points_json(a: np.ndarray) -> list:
    """(K, M, 2) pixels → nested lists, ``null`` for missing (NaN) predictions."""
    return [[[float(p[0]), float(p[1])] if np.isfinite(p).all() else None for p in row] for row in a]


def read_q_file(path: str, n_joints: int) -> np.ndarray:
    """(K, n) configurations from ``{"q": [[n numbers], ...]}``."""
    obj = pio.load_json(path, "q")
    w = Where(path)
    if not isinstance(obj, dict):
        raise ValueError(f'{path}: expected a JSON object {{"q": [[{n_joints} numbers], ...]}}, got {show(obj)}')
    if "q" not in obj:
        raise w.key("q").error(f"missing (expected a list of configurations of {n_joints} joint angles)")
    qs = obj["q"]
    if not isinstance(qs, list):
        raise w.key("q").error(f"expected a list of configurations, got {show(qs)}")
    q = np.empty((len(qs), n_joints))
    for k, row in enumerate(qs):
        q[k] = pio.parse_joints(row, w.key("q").index(k), n_joints)
    return q


def model_uncertainty(model: ProjectiveModel, where: str, trials_path: str | None):
    """The model's uncertainty block, or one computed from its trials (old model files)."""
    if trials_path is not None:
        uncertainty = module("projkin.estimation.uncertainty")
        trials = load_matching_trials(trials_path, model)
        try:
            return uncertainty.uncertainty_from_trials(model, trials)
        except (ValueError, np.linalg.LinAlgError) as e:
            raise CommandError(f"{trials_path}: cannot estimate the model's uncertainty: {e}") from None
    if model.uncertainty is None:
        raise CommandError(
            f'{where}: has no "uncertainty" block (written by an older projkin '
            "calibrate): calibrate again, or give --trials TRIALS.json (the model's "
            "trial data) to compute it"
        )
    return model.uncertainty


def write_line(stream: TextIO, obj: Any) -> None:
    stream.write(json.dumps(jsonfile.plain(obj), allow_nan=False) + "\n")
    stream.flush()


def read_joint_limits(path: str, n_joints: int) -> tuple[np.ndarray, np.ndarray]:
    """(lower (n,), upper (n,)) from ``{"lower": [n], "upper": [n]}`` (radians)."""
    obj = pio.load_json(path, "joint limits")
    w = Where(path)
    if not isinstance(obj, dict):
        raise w.error(f'expected {{"lower": [...], "upper": [...]}}, got {show(obj)}')
    out = []
    for key in ("lower", "upper"):
        if key not in obj:
            raise w.key(key).error("missing")
        out.append(pio.parse_joints(obj[key], w.key(key), n_joints))
    if np.any(out[0] >= out[1]):
        raise w.error("every lower limit must be below its upper limit")
    return out[0], out[1]


def load_matching_trials(path: str, model: ProjectiveModel) -> TrialData:
    trials = pio.load_trials(path)
    if trials.n_joints != model.n_joints or trials.n_markers != model.n_markers:
        raise CommandError(
            f"{path}: {trials.n_joints} joints and {trials.n_markers} markers, but the model "
            f"has {model.n_joints} joints and {model.n_markers} markers"
        )
    return trials


def int_list(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def float_list(text: str) -> list[float]:
    try:
        out = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise argparse.ArgumentTypeError(f"expected finite numbers, got {text!r}")
    return out
