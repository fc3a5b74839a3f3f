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
from typing import TYPE_CHECKING, Any

import numpy as np

from projkin.control.config import ServoConfig

if TYPE_CHECKING:
    from app.lab_worker import RemoteImages

ROBOTS = ("rx90", "ur5", "panda", "xarm7", "ur3", "ur10", "z1", "kinova", "bravo7", "talos_arm")
# "planned": straight to the verified goal at the speed limit (the servo's default); "adaptive" and
# "constant": the paper's Fig 6 gains, which the lessons compare.
GAIN_MODES = ("planned", "adaptive", "constant")
#: Servo playback: how fast simulated time runs against the wall clock ("1×" = the plant's own
#: rate, one period of ``dt`` per ``dt`` seconds).
PLAYBACK = ("0.1×", "0.25×", "0.5×", "1× (real time)", "2×", "5×", "10×", "as fast as possible")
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
    PLAN_TRIALS = "plan trials"  # probe motion, fit, projkin.plan, then the planned motions
    FIT = "fit"
    RANDOM_TARGET = "random target"
    TARGET_FROM_GOAL = "target from goal"  # payload: goal q (n,)
    START_SERVO = "start servo"
    STOP_SERVO = "stop servo"
    RESET = "reset"  # payload: LabSettings or None (keep)
    LOAD_TRIALS = "load trials"  # payload: (file name, bytes)
    DOWNLOAD = "download"  # payload: "model" | "trials" | "log" | "report"
    METRIC = "metric upgrade"
    BACK_TO_START = "back to start"  # the arm back to where the last servo run started
    RACE = "race"  # every servo method from the same start on the same target
    SCRUB = "scrub"  # payload: servo period to show (int), or None for the live state
    BUMP_CAMERA = "bump camera"  # payload: "left", "right" or None (one at random)
    REREGISTER = "reregister"  # the moved cameras resected from the views since the bump
    COMPARE_TRACKING = "compare tracking"  # payload: "left", "right" or None: that camera drifts, two runs
    TARGET_TOOL = "target tool"  # payload: app.lab.hand_targets.TargetAction (ghost, picks, workpiece, files)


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
        gain: servo gain mode, the library's default (`ServoConfig.gain`, "planned") first.
        lam: constant servo gain λ (1/s).
        lam_0: adaptive gain at zero error λ₀ (1/s), the library's default (`ServoConfig.lam_0`);
            λ∞ = min(2.5, λ₀) far from the target.
        dt: servo period in seconds (the paper's rig ran at 10 Hz).
        max_iterations: the servo gives up after this many steps.
        n_held_out: random configurations recorded after the trials to judge the model.
        real_camera: see the arm through `projkin.sim.real_camera.RealCamera` (GitHub issue 28's
            camera): lens, principal points off centre, sensor noise and vignetting in every
            image, and while servoing motion blur over the end of each period and commands
            acting one period late. Applied by Reset (the trial images must be taken through
            the same lens).
        track_cameras: servo with the cameras tracked (`projkin.control.camera_watch.WatchedServo`,
            ``projkin servo --track-cameras``): a camera that moved is re-estimated from the
            servo's readings as it runs (projkin's methods; the next Start servo).
        third_camera: a third camera beside the stereo pair (`projkin.sim.cameras.extra_camera`),
            in the trial motions, the fit, the servo and the scene. Applied by Reset; not with
            the real camera (its lens and timing are the stereo pair's).
    """

    robot: str = "rx90"
    seed: int = 0
    sigma_px: float = 0.1
    auto_plan: bool = True
    span: float = 1.0
    n_steps: int = 9
    method: str = SERVO_METHODS[0]
    gain: str = ServoConfig.gain  # the library's default: "planned"
    lam: float = 1.0
    lam_0: float = ServoConfig.lam_0
    dt: float = 0.1
    max_iterations: int = 300
    n_held_out: int = 8
    playback: str = PLAYBACK[3]
    real_camera: bool = False
    track_cameras: bool = False
    third_camera: bool = False

    def check(self) -> LabSettings:
        """Raise ValueError naming the field unless every value is within :data:`LIMITS`.

        The GUI's widgets show the same limits, and the server checks every value a browser
        sends against them (a client can send anything, not only what its widgets allow).
        """
        for name, options in (
            ("robot", ROBOTS),
            ("method", SERVO_METHODS),
            ("gain", GAIN_MODES),
            ("playback", PLAYBACK),
        ):
            if getattr(self, name) not in options:
                raise ValueError(f"{name}: {getattr(self, name)!r} is not one of {', '.join(options)}")
        for name, (lo, hi) in LIMITS.items():
            v = getattr(self, name)
            label = LABELS.get(name, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ValueError(f"{label}: expected a number, got {v!r}")
            if not np.isfinite(v):
                raise ValueError(f"{label}: must be a finite number, got {v}")
            if name in INTEGER_FIELDS and float(v) != int(v):
                raise ValueError(f"{label}: must be a whole number, got {v}")
            if not (lo <= v <= hi):
                # whole numbers as typed: "99999999999 is outside [0, 1000000]", not 1e+11
                f = "{:d}" if name in INTEGER_FIELDS else "{:g}"
                shown = [f.format(int(x) if name in INTEGER_FIELDS else x) for x in (v, lo, hi)]
                raise ValueError(f"{label}: {shown[0]} is outside [{shown[1]}, {shown[2]}]")
        for name in ("auto_plan", "real_camera", "track_cameras", "third_camera"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name}: expected true or false, got {getattr(self, name)!r}")
        if self.third_camera and self.real_camera:
            raise ValueError(
                "Third camera: not with Real camera (its lens and timing are modelled for the stereo pair)"
            )
        return self


#: Allowed range of every numeric setting (inclusive); the widgets use the same numbers.
LIMITS: dict[str, tuple[float, float]] = {
    "seed": (0, 10**6),
    "sigma_px": (0.0, 2.0),
    "span": (0.2, 2.0),
    "n_steps": (3, 25),
    "lam": (0.1, 15.0),
    "lam_0": (2.5, 15.0),
    "dt": (0.01, 1.0),
    "max_iterations": (1, 2000),
    "n_held_out": (0, 50),
}
INTEGER_FIELDS = {"seed", "n_steps", "max_iterations", "n_held_out"}
#: What the GUI calls each setting (messages name the widget a user sees).
LABELS = {
    "seed": "Seed",
    "sigma_px": "Noise σ (px)",
    "span": "Trial span (rad)",
    "n_steps": "Positions per motion",
    "lam": "λ (constant gain)",
    "lam_0": "λ₀ (adaptive gain)",
    "dt": "Servo period dt (s)",
    "max_iterations": "Max servo periods",
    "n_held_out": "Held-out views",
}


@dataclass
class Frame:
    """One stereo observation: what the cameras saw at ``q`` and what was detected.

    Attributes:
        q: (n,) configuration.
        images: (2, H, W) uint8 measurement images, left then right (or a handle on them, when
            the lab's worker process holds them).
        detections: (2, M, 2) detected marker centroids, NaN where lost.
        predictions: (2, M, 2) the model's predictions at q (NaN before a model exists).
        markers_world: (M, 3) true marker positions (simulator ground truth, for drawing only).
        extra_images, extra_detections, extra_predictions: the same of the cameras after the
            first two (Setup ▸ Third camera), (E, H, W) and (E, M, 2); E = 0 without.
    """

    q: np.ndarray
    images: np.ndarray | RemoteImages
    detections: np.ndarray
    predictions: np.ndarray
    markers_world: np.ndarray
    extra_images: np.ndarray = field(default_factory=lambda: np.zeros((0, 1, 1), np.uint8))
    extra_detections: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 2)))
    extra_predictions: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 2)))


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
    detections: list[np.ndarray] = field(default_factory=list)  # (2, M, 2) per period, for replay
    # What the camera did to each period (GUI readout, lessons, report): markers inside an image
    # that were not detected, marker images the servo predicted over a short loss
    # (`ServoCommand.bridged`), the image-speed limit in force (px per period, inf: none).
    lost: list[int] = field(default_factory=list)
    bridged: list[int] = field(default_factory=list)
    image_speed_px: list[float] = field(default_factory=list)
    method: str = ""
    converged: bool = False
    real_camera: bool = False  # the run was seen through the real camera (blur, latency)

    @property
    def iterations(self) -> int:
        return len(self.error_px)

    def to_csv(self) -> str:
        n = len(self.q[0]) if self.q else 0
        head = ["iteration", "error_px", "cond"] + [f"q{i + 1}" for i in range(n)]
        head += [f"qdot{i + 1}" for i in range(n)] + ["reason"]
        if self.real_camera:
            head += ["markers_lost", "bridged", "image_speed_px"]
        rows = [",".join(head)]
        for k in range(self.iterations):
            vals = [str(k), f"{self.error_px[k]:.6g}", f"{self.cond[k]:.6g}"]
            vals += [f"{v:.6g}" for v in self.q[k]] + [f"{v:.6g}" for v in self.qdot[k]]
            vals.append(self.reason[k].replace(",", ";"))
            if self.real_camera:
                vals += [str(self.lost[k]), str(self.bridged[k]), f"{self.image_speed_px[k]:.6g}"]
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
    lens: bool = False  # the fit kept a lens model (calibrate's default: when the data show one)


@dataclass
class LabState:
    """All of the lab's mutable state; owned by the loop thread.

    Only ``commands`` is touched from other threads (GUI callbacks), under ``lock``.
    """

    settings: LabSettings = field(default_factory=LabSettings)
    phase: Phase = Phase.IDLE
    status: str = "Ready: press Run trial motions"
    progress: float = 0.0  # 0–100, of the current phase
    q: np.ndarray = None  # type: ignore[assignment]  # the arm's configuration, from the Lab's first reset on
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
    start_q: np.ndarray | None = None  # (n,) where the last servo run started (Back to start)
    race: dict = field(default_factory=dict)  # method -> ServoLog, in the order they ran
    tracking: dict = field(default_factory=dict)  # "tracking off"/"on" -> ServoLog, a drifting camera
    view_index: int | None = None  # timeline: the servo period shown, None = live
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
        self.start_q = None
        self.race = {}
        self.tracking = {}
        self.view_index = None

    def push(self, kind: CommandKind, payload: Any = None, client_id: int | None = None) -> None:
        with self.lock:
            self.commands.append(Command(kind, payload, client_id))

    def pop_all(self) -> list[Command]:
        with self.lock:
            out = list(self.commands)
            self.commands.clear()
        return out
