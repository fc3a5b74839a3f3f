"""The lab's state machine as plain dataclasses: idle → trials → fitting → fitted → servoing →
converged, the settings a user can change, and the commands the GUI sends.

GUI callbacks never do work: they append a :class:`Command` to :attr:`LabState.commands` and the
loop (``app.lab.Lab.tick``) carries it out. The same commands drive the headless mode, so a
scripted run and a browser session go through one code path.
"""

from __future__ import annotations

import collections
import enum
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

ROBOTS = ("rx90", "ur5", "panda", "xarm7", "ur3", "ur10", "z1", "kinova", "bravo7", "talos_arm")
GAIN_MODES = ("adaptive", "constant")
# Servo methods the lab can switch between on the same target (issue: side by side).
SERVO_METHODS = ("projkin (model)", "projkin (eq 25)", "calibrated IBVS", "Broyden UVS")


class Phase(str, enum.Enum):
    IDLE = "idle"  # robot at its reference configuration, no data
    TRIALS = "trials"  # running the trial motions
    TRIALS_DONE = "trials done"  # trial data recorded, no model yet
    FITTING = "fitting"  # calibration running in a worker thread
    FITTED = "fitted"  # a model exists; targets can be set and the servo started
    SERVOING = "servoing"
    CONVERGED = "converged"


class CommandKind(str, enum.Enum):
    RUN_TRIALS = "run trials"
    FIT = "fit"
    RANDOM_TARGET = "random target"
    TARGET_FROM_GOAL = "target from goal"  # payload: goal q (n,)
    START_SERVO = "start servo"
    STOP_SERVO = "stop servo"
    RESET = "reset"  # payload: LabSettings or None (keep)
    LOAD_TRIALS = "load trials"  # payload: (file name, bytes)
    DOWNLOAD = "download"  # payload: "model" | "trials" | "log" | "report"
    METRIC = "metric upgrade"


@dataclass
class Command:
    kind: CommandKind
    payload: Any = None
    client_id: int | None = None  # who asked: downloads and notifications go back to them


@dataclass
class LabSettings:
    """Everything a user can choose. ``Reset`` applies robot and seed changes.

    Attributes:
        robot: simulated arm.
        seed: seeds the rig, the marker plate, noise and random targets.
        sigma_px: σ of the marker-position noise in the rendered images, pixels.
        auto_plan: let the planner choose each joint's trial span (else ``span`` for all).
        span: trial-motion span in radians (upper bound for the planner when ``auto_plan``).
        n_steps: positions per trial motion.
        method: servo method: projkin's model law or eq 25 (both on the projective model), or
            the baselines: calibrated stereo IBVS (knows the true cameras and kinematics) and
            Broyden uncalibrated servoing (probes each joint, then rank-one updates).
        gain: servo gain mode.
        lam: constant servo gain λ (1/s).
        lam_0: adaptive gain at zero error λ₀ (1/s); λ∞ = min(2.5, λ₀) far from the target.
        dt: servo period in seconds (the paper's rig ran at 10 Hz).
        max_iterations: the servo gives up after this many steps.
        n_held_out: random configurations recorded after the trials to judge the model.
    """

    robot: str = "rx90"
    seed: int = 0
    sigma_px: float = 0.1
    auto_plan: bool = True
    span: float = 1.0
    n_steps: int = 9
    method: str = SERVO_METHODS[0]
    gain: str = "adaptive"
    lam: float = 1.0
    lam_0: float = 8.0
    dt: float = 0.1
    max_iterations: int = 300
    n_held_out: int = 8

    def check(self) -> "LabSettings":
        if self.robot not in ROBOTS:
            raise ValueError(f"robot: {self.robot!r} is not one of {', '.join(ROBOTS)}")
        if self.method not in SERVO_METHODS:
            raise ValueError(f"method: {self.method!r} is not one of {', '.join(SERVO_METHODS)}")
        if self.gain not in GAIN_MODES:
            raise ValueError(f"gain: {self.gain!r} is not one of {', '.join(GAIN_MODES)}")
        if not (self.sigma_px >= 0):
            raise ValueError(f"sigma_px must be >= 0, got {self.sigma_px}")
        if not (0.05 <= self.span <= 3.0):
            raise ValueError(f"span must be within [0.05, 3.0] rad, got {self.span}")
        if not (3 <= int(self.n_steps) <= 50):
            raise ValueError(f"n_steps must be within [3, 50], got {self.n_steps}")
        if not (self.lam > 0) or not (self.lam_0 > 0):
            raise ValueError(f"lam and lam_0 must be > 0, got {self.lam}, {self.lam_0}")
        return self


@dataclass
class Frame:
    """One stereo observation: what the cameras saw at ``q`` and what was detected.

    Attributes:
        q: (n,) configuration.
        images: (2, H, W) uint8 measurement images, left then right.
        detections: (2, M, 2) detected marker centroids, NaN where lost.
        predictions: (2, M, 2) the model's predictions at q (NaN before a model exists).
        markers_world: (M, 3) true marker positions (simulator ground truth, for drawing only).
    """

    q: np.ndarray
    images: np.ndarray
    detections: np.ndarray
    predictions: np.ndarray
    markers_world: np.ndarray


@dataclass
class TrialPlan:
    """Where the trial motions go.

    Attributes:
        reference_q: (n,) configuration every motion starts from.
        intervals: (n, 2) per joint, offsets [low, high] from the reference (radians).
        n_steps: positions per motion.
        limited_by: per joint, why the planner stopped widening ("span", "limits", "visibility").
    """

    reference_q: np.ndarray
    intervals: np.ndarray
    n_steps: int
    limited_by: list[str] = field(default_factory=list)

    def samples(self) -> list[tuple[int, np.ndarray]]:
        """[(joint, q (n,))] in the order the arm visits them."""
        out = []
        for j, (lo, hi) in enumerate(self.intervals):
            for t in np.linspace(lo, hi, self.n_steps):
                q = self.reference_q.copy()
                q[j] += t
                out.append((j, q))
        return out

    @property
    def spans(self) -> np.ndarray:
        return self.intervals[:, 1] - self.intervals[:, 0]


@dataclass
class ServoLog:
    """One row per servo iteration."""

    error_px: list[float] = field(default_factory=list)
    cond: list[float] = field(default_factory=list)
    q: list[np.ndarray] = field(default_factory=list)
    qdot: list[np.ndarray] = field(default_factory=list)
    reason: list[str] = field(default_factory=list)

    @property
    def iterations(self) -> int:
        return len(self.error_px)

    def to_csv(self) -> str:
        n = len(self.q[0]) if self.q else 0
        head = ["iteration", "error_px", "cond"] + [f"q{i + 1}" for i in range(n)]
        head += [f"qdot{i + 1}" for i in range(n)] + ["reason"]
        rows = [",".join(head)]
        for k in range(self.iterations):
            vals = [str(k), f"{self.error_px[k]:.6g}", f"{self.cond[k]:.6g}"]
            vals += [f"{v:.6g}" for v in self.q[k]] + [f"{v:.6g}" for v in self.qdot[k]]
            vals.append(self.reason[k].replace(",", ";"))
            rows.append(",".join(vals))
        return "\n".join(rows) + "\n"


@dataclass
class FitSummary:
    """What the GUI shows after a fit (the paper's Table 1 and our held-out check)."""

    residual_rms_px: float
    held_out_median_px: float
    per_joint: list[tuple[int, int, float, float]]  # (joint, positions, rms fixed, rms free)
    n_outliers: int
    warnings: list[str]
    seconds: float
    aligned: bool  # a projective→world 4×4 could be fitted (simulated data only)


@dataclass
class LabState:
    """All of the lab's mutable state; owned by the loop thread.

    Only ``commands`` is touched from other threads (GUI callbacks), under ``lock``.
    """

    settings: LabSettings = field(default_factory=LabSettings)
    phase: Phase = Phase.IDLE
    status: str = "Ready: press Run trial motions"
    progress: float = 0.0  # 0–100, of the current phase
    q: np.ndarray | None = None
    frame: Frame | None = None
    plan: TrialPlan | None = None
    trial_index: int = 0
    trail: list[np.ndarray] = field(default_factory=list)  # (2, M, 2) detections, this motion
    trail_history: list[np.ndarray] = field(default_factory=list)  # (K, 2, M, 2) per motion done
    trials: Any = None  # projkin.trials.TrialData
    held_out: tuple[np.ndarray, np.ndarray] | None = None  # q (K, n), detections (K, 2, M, 2)
    F: np.ndarray | None = None  # (3, 3) fundamental matrix, for the epipolar overlay
    model: Any = None  # projkin.model.ProjectiveModel
    fit: FitSummary | None = None
    T_world_proj: np.ndarray | None = None  # (4, 4) fitted alignment, for drawing
    goal_q: np.ndarray | None = None
    targets: np.ndarray | None = None  # (2, M, 2)
    log: ServoLog = field(default_factory=ServoLog)
    metric_md: str = ""  # the metric upgrade's report (recovered vs true), markdown
    metric: Any = None  # projkin.metric.MetricResult
    T_world_metric: tuple | None = None  # (s, R (3, 3), t (3,)): similarity onto the world, drawing only
    data_source: str = "simulated"  # or the name of an uploaded trials file
    version: int = 0  # bumped whenever something the GUI shows changed
    commands: collections.deque = field(default_factory=collections.deque)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def clear_results(self) -> None:
        """Forget the trial data, the model, targets and servo log (a new experiment starts)."""
        self.trial_index = 0
        self.trail = []
        self.trail_history = []
        self.trials = None
        self.held_out = None
        self.F = None
        self.model = None
        self.fit = None
        self.T_world_proj = None
        self.goal_q = None
        self.targets = None
        self.log = ServoLog()
        self.metric_md = ""
        self.metric = None
        self.T_world_metric = None
        self.data_source = "simulated"

    def push(self, kind: CommandKind, payload: Any = None, client_id: int | None = None) -> None:
        with self.lock:
            self.commands.append(Command(kind, payload, client_id))

    def pop_all(self) -> list[Command]:
        with self.lock:
            out = list(self.commands)
            self.commands.clear()
        return out
