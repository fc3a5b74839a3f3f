"""Targets and the servo: a random or goal target (teach by showing), the chosen servo method run
period by period on the plant (paced at the plant's rate times the playback speed in the
browser lab), the race of every method from one start, back to the start, and the timeline's
replay of a finished run."""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from app.lab.more_cameras import MoreCamerasServo
from app.lab.plant import Plant
from app.lab.race import converged, race_summary
from app.lab.readout import camera_period
from app.lab_state import PLAYBACK, SERVO_METHODS, LabSettings, Phase, ServoLog
from projkin.baselines import BroydenConfig, BroydenUVS, CalibratedIBVS, IBVSConfig
from projkin.control.camera_watch import WINDOW, WatchedServo
from projkin.control.config import ServoConfig
from projkin.control.servo import Servo
from projkin.estimation.uncertainty import prediction_covariance

if TYPE_CHECKING:
    from app.lab.engine import Lab

# How `Lab.refusal`'s reasons are counted when no random goal is found.
REFUSAL_KINDS = (
    ("joint limits", "outside the joint limits"),
    ("behind a camera", "behind a camera"),
    ("target_left", "a marker outside the left image"),
    ("target_right", "a marker outside the right image"),
    ("apart", "markers too close together"),
    ("less than", "too near the current view"),
)
#: Servo periods one tick may run at most (fast playback on a slow loop), to keep it responsive.
MAX_SERVO_STEPS_PER_TICK = 10
#: Wall-clock time whose servo periods one display frame shows at most (s): at 1× one period.
MAX_FRAME_S = 0.1
#: Periods running a tracked servo holds the arm on image jumps while its tracker re-estimates
#: the camera that moved (the tracker's window) before the run stops.
TRACK_HOLD_PERIODS = WINDOW
#: How far (s) a paced servo may fall behind its clock and still catch up, one period per tick.
MAX_LAG_S = 0.5


@dataclass(frozen=True)
class RaceRun:
    """One run of a race: its label (the race's key), the settings it changes, and whether a
    projkin servo's cameras are watched without tracking (held still when one moved)."""

    label: str
    changes: dict = field(default_factory=dict)
    watch: bool = False


@dataclass
class Race:
    """Runs from one start on one target, one after the other, their logs in ``results`` (the
    lab's ``race`` or ``tracking``); ``before_run`` puts the world back before each run after the
    first; ``summary(results)`` is the status line at the end."""

    runs: list[RaceRun]
    results: dict
    summary: Callable[[dict], str]
    before_run: Callable[[], None] | None = None


def playback_factor(playback: str) -> float | None:
    """Simulated seconds per wall-clock second for a :data:`PLAYBACK` option; None = no pacing."""
    if playback not in PLAYBACK:
        raise ValueError(f"playback: {playback!r} is not one of {', '.join(PLAYBACK)}")
    if playback == "as fast as possible":
        return None
    return float(playback.split("×", maxsplit=1)[0])


def takes_times(controller) -> bool:
    """Whether ``controller.step`` takes the reading's and the images' times (``t``, ``t_image``:
    `projkin.servo.Servo`; the baselines' step takes only (q, left, right))."""
    try:
        params = inspect.signature(controller.step).parameters
    except (TypeError, ValueError):
        return False
    return "t" in params and "t_image" in params


def tracked(servo: Servo, move_targets: bool) -> WatchedServo:
    """``servo`` with its cameras tracked (``projkin servo --track-cameras``): each observation
    weighed by the model's prediction covariance when the model has one; ``move_targets``: the
    targets were recorded before a camera moved (they move with the re-estimated camera)."""
    u = servo.model.uncertainty
    covariance = None if u is None else functools.partial(prediction_covariance, u)
    return WatchedServo(servo, track=True, covariance=covariance, move_targets=move_targets)


def servo_config(s: LabSettings, q_lower: np.ndarray, q_upper: np.ndarray) -> ServoConfig:
    """ServoConfig from the lab's settings and the arm's joint limits."""
    return ServoConfig(
        gain=s.gain, lam=s.lam, lam_0=s.lam_0, lam_inf=min(2.5, s.lam_0), dt=s.dt, q_lower=q_lower, q_upper=q_upper
    )


class ServoRun:
    """Targets, the servo run and the race of one lab (phase ``SERVOING``).

    Attributes:
        controller: the running servo method (``step(q, left, right) -> ServoCommand``; a
            ``RemoteController`` when it steps in the lab's worker process), None before a run.
        takes_times: the controller's step takes ``t`` and ``t_image`` (projkin's Servo with
            the real camera).
        next_t: when the next period of a paced servo is due (``time.perf_counter()``; 0: at once).
        race_queue: the race's runs still to run, the running one first ([] outside a race).
        plant: the arm's joint controller (:class:`app.lab.plant.Plant`).
    """

    def __init__(self, lab: Lab) -> None:
        self.lab = lab
        self.next_t = 0.0
        self.race_queue: list[RaceRun] = []
        self.race: Race | None = None
        self.plant = Plant(lab)
        self.controller: Any = None  # a Servo, CalibratedIBVS, BroydenUVS or the worker's stand-in
        self.takes_times = False
        self.held = 0  # periods running a tracked servo held the arm on image jumps
        self.since_update: int | None = None  # periods since a tracker replaced a camera (None: never)
        self.tracking = False  # the running servo tracks its cameras (the settings', or a race run's)

    def reset(self) -> None:
        """No controller, the plant at rest (a new world)."""
        self.controller = None
        self.takes_times = False  # the servo's step takes t, t_image (projkin's Servo)
        self.plant.reset()

    # --- Targets -------------------------------------------------------------------------------

    def target_region(self, fraction: float) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi), each (n,): ``fraction`` of every trial motion's interval about the reference
        (the region the model was fitted on), or ±fraction/2 rad about it before any plan."""
        st, r = self.lab.state, self.lab.robot
        if st.plan is not None:
            return (
                st.plan.reference_q + fraction * st.plan.intervals[:, 0],
                st.plan.reference_q + fraction * st.plan.intervals[:, 1],
            )
        return r.q_reference - fraction / 2, r.q_reference + fraction / 2

    def random_goal(self, max_tries: int = 500) -> np.ndarray:
        """A reachable goal: inside the region the trial motions covered, all markers visible,
        and far enough (in the images) from where the markers are now to be worth servoing."""
        lab = self.lab
        st = lab.state
        lo, hi = self.target_region(0.6)
        now = lab.scene.rig.project(lab.scene.markers_world(st.q))
        refused: dict[str, int] = {}
        for _ in range(max_tries):
            q = lab.rng.uniform(lo, hi)
            why = lab.refusal(q)
            if why is None:
                uv = lab.scene.rig.project(lab.scene.markers_world(q))
                if np.nanmean(np.linalg.norm(uv - now, axis=-1)) >= 25.0:
                    return q
                why = "the markers would move less than 25 px"
            kind = next((label for key, label in REFUSAL_KINDS if key in why), why)
            refused[kind] = refused.get(kind, 0) + 1
        common = ", ".join(f"{n}× {k}" for k, n in sorted(refused.items(), key=lambda kv: -kv[1])[:3])
        raise ValueError(f"found no reachable goal with all markers visible in {max_tries} tries ({common}); try Reset")

    def set_target(self, goal_q: np.ndarray) -> None:
        """Image targets = the markers detected in views of the arm at ``goal_q`` (teach by
        showing: the arm visits the goal once, the cameras record where the markers are)."""
        lab = self.lab
        st = lab.state
        goal_q = lab.robot.check_q(goal_q)
        if not lab.robot.within_limits(goal_q):
            raise ValueError("goal configuration is outside the joint limits")
        # The servo's own check, with the margin its steps keep: a target it would refuse, or
        # could not keep in view, is refused here, saying why.
        why = lab.refusal(goal_q, margin=ServoConfig().image_margin_px)
        if why is not None:
            raise ValueError(f"target refused: {why}")
        frame = lab.capture(goal_q)
        if not np.isfinite(frame.detections).all():
            lost = int((~np.isfinite(frame.detections).all(-1)).sum())
            raise ValueError(f"{lost} target markers are not visible at that goal configuration")
        st.goal_q = goal_q.copy()
        st.targets = frame.detections.copy()
        lab.target_tools.forget()
        st.log = ServoLog()
        st.race = {}
        st.tracking = {}
        st.view_index = None
        st.phase = Phase.FITTED
        assert st.frame is not None  # the arm's images, captured since the reset
        err = np.linalg.norm(st.frame.detections - st.targets, axis=-1)
        st.status = f"Target set: image error {np.nanmean(err):.1f} px. Press Start servo"
        lab.changed()

    # --- The run -------------------------------------------------------------------------------

    def start(self, method: str | None = None, run: RaceRun | None = None) -> None:
        """Start servoing to the target with ``method`` (default: the settings' method, which
        ends any race), or as a race's ``run``."""
        lab = self.lab
        st = lab.state
        s = st.settings if method is None else replace(st.settings, method=method)
        if run is not None:
            s = replace(st.settings, **run.changes)
        elif method is None:
            self.race_queue = []  # a single run ends any race
        assert st.targets is not None  # refused without a target (preconditions)
        self.controller = self.make_controller(s, st.targets[0], st.targets[1], watch=run is not None and run.watch)
        self.takes_times = lab.camera is not None and takes_times(self.controller)
        self.tracking = isinstance(self.controller, WatchedServo) and self.controller.watch.track
        self.since_update = None
        # It steps in the lab's worker process (app.lab_worker); a tracked servo here, since the
        # cameras it re-estimates are the lab's model's.
        if lab.worker is not None and not isinstance(self.controller, WatchedServo):
            self.controller = lab.worker.controller(self.controller)
        if st.start_q is None or (method is None and run is None) or method == SERVO_METHODS[0]:
            st.start_q = st.q.copy()
        self.plant.reset()  # the arm at rest where the run starts, no command in flight
        self.held = 0
        st.log = ServoLog(method=s.method, real_camera=lab.camera is not None)
        st.view_index = None
        st.phase = Phase.SERVOING
        st.status = f"Servoing ({s.method})…"
        self.next_t = 0.0  # the first period at once
        lab.changed()

    def stop(self) -> None:
        """Stop servo (the command; a race ends too)."""
        st = self.lab.state
        self.race_queue = []  # Stop ends a race too
        st.phase = Phase.FITTED
        st.status = f"Servo stopped by the user after {st.log.iterations} servo periods"
        self.lab.changed()

    def paced(self, now: float) -> None:
        """Servo periods due by ``now``: one per ``dt / speed`` of wall-clock time when paced."""
        lab = self.lab
        factor = playback_factor(lab.state.settings.playback) if lab.paced else None
        if factor is None:
            self.step()
            return
        period = lab.state.settings.dt / factor
        # Every period a display frame can show, at most MAX_FRAME_S of them: a loop that falls
        # behind (a crowded server) slows the servo down rather than run periods nobody sees.
        max_steps = int(np.clip(round(MAX_FRAME_S / period), 1, MAX_SERVO_STEPS_PER_TICK))
        # A late period is caught up (the next one is due at once: one more update, so every
        # period is still shown) while the loop is at most MAX_LAG_S behind; beyond that the
        # servo restarts its clock rather than run a long catch-up.
        if self.next_t == 0.0 or now - self.next_t > max(MAX_LAG_S, max_steps * period):
            self.next_t = now  # first period, or the loop fell far behind
        steps = 0
        while lab.state.phase == Phase.SERVOING and now >= self.next_t and steps < max_steps:
            self.step()
            self.next_t += period
            steps += 1

    def due(self, now: float) -> bool:
        """A servo period is due by ``now`` (always, unpaced): between periods of a paced servo
        the loop has nothing to do for this lab."""
        lab = self.lab
        if lab.state.phase != Phase.SERVOING:
            return False
        if not lab.paced or playback_factor(lab.state.settings.playback) is None:
            return True
        return self.next_t == 0.0 or now >= self.next_t

    def next_time(self) -> float | None:
        """When the next period of a paced servo is due (``time.perf_counter()``), else None: the
        loop sleeps until then rather than a whole loop period (a late period is a slower plant)."""
        lab = self.lab
        if lab.state.phase != Phase.SERVOING or not lab.paced:
            return None
        if playback_factor(lab.state.settings.playback) is None:
            return 0.0  # as fast as possible: always due
        return self.next_t

    def ended(self) -> None:
        """After a run stopped (converged, gave up, safe stop): the race's next method, if any."""
        lab = self.lab
        st = lab.state
        if not self.race_queue or self.race is None:
            return
        race = self.race
        race.results[self.race_queue[0].label] = st.log
        if len(self.race_queue) == 1:
            self.race_queue = []
            st.status = race.summary(race.results) + " Race done"
            st.phase = Phase.CONVERGED if all(converged(l) for l in race.results.values()) else Phase.FITTED
            lab.changed()
            return
        self.race_queue.pop(0)
        assert st.start_q is not None  # where the race's runs start
        st.q = st.start_q.copy()
        if race.before_run is not None:
            race.before_run()
        st.frame = lab.capture(st.q)
        self.start(run=self.race_queue[0])
        self._race_status()

    def _race_status(self) -> None:
        n_done = len(self.race.results) if self.race is not None else 0
        what = "method" if self.race is not None and self.race.results is self.lab.state.race else "run"
        self.lab.state.status = (
            f"Race: {what} {n_done + 1} of {n_done + len(self.race_queue)} ({self.race_queue[0].label}) "
            "from the same start…"
        )

    def run_race(self, race: Race) -> None:
        """Run ``race``'s runs one after the other from the same start (where the last run
        started, if there was one) on the same target."""
        st = self.lab.state
        if st.start_q is not None and st.log.iterations:
            st.q = st.start_q.copy()  # the race starts where the last run started
        st.start_q = st.q.copy()
        race.results.clear()
        self.race = race
        self.race_queue = list(race.runs)
        self.start(run=self.race_queue[0])
        self._race_status()

    def start_race(self) -> None:
        """Race all methods: every servo method from the same start on the same target."""
        st = self.lab.state
        st.race = {}
        self.run_race(Race([RaceRun(m, {"method": m}) for m in SERVO_METHODS], st.race, race_summary))

    def back_to_start(self) -> None:
        """The arm back to where the last servo run started."""
        lab = self.lab
        st = lab.state
        assert st.start_q is not None  # refused without a run (preconditions)
        st.q = st.start_q.copy()
        st.frame = lab.capture(st.q)
        st.view_index = None
        st.phase = Phase.FITTED
        assert st.frame is not None  # the arm's images, captured since the reset
        err = np.linalg.norm(st.frame.detections - st.targets, axis=-1) if st.targets is not None else None
        err_txt = "" if err is None else f", image error {np.nanmean(err):.1f} px"
        st.status = f"Back at the start of the last run{err_txt}. Press Start servo or Race all methods"
        lab.changed()

    def scrub(self, index) -> None:
        """Show servo period ``index`` of the last run (arm, images, trails, plots), or live."""
        lab = self.lab
        st = lab.state
        n = st.log.iterations
        if index is None or n == 0:
            st.view_index = None
        else:
            k = int(index)
            if not 0 <= k < n:
                raise ValueError(f"timeline: period {k} is outside 0..{n - 1}")
            st.view_index = k
        q = st.q if st.view_index is None else st.log.q[st.view_index]
        st.frame = lab.capture(q)  # re-rendered at that period's configuration
        lab.changed()

    def shown_q(self) -> np.ndarray:
        """The configuration on screen: the scrubbed period's, else the live one."""
        st = self.lab.state
        if st.view_index is not None and st.view_index < st.log.iterations:
            return st.log.q[st.view_index]
        return st.q

    def make_controller(self, s: LabSettings, target_left: np.ndarray, target_right: np.ndarray, watch: bool = False):
        """The chosen servo method; every one answers step(q, left, right) -> ServoCommand.
        ``watch``: projkin's servo watches its cameras without tracking (it holds the arm still,
        naming a camera that moved, as ``projkin servo`` does)."""
        lab = self.lab
        cfg = lab.target_tools.servo_config(servo_config(s, lab.robot.q_lower, lab.robot.q_upper))
        if s.method in ("projkin (model)", "projkin (eq 25)"):
            law = cfg if s.method == "projkin (model)" else replace(cfg, law="jacobian")
            if len(lab.state.model.camera_names) > 2:  # Setup ▸ Third camera: every pair
                return MoreCamerasServo(
                    lab,
                    lab.state.model,
                    target_left,
                    target_right,
                    law,
                    track=s.track_cameras,
                    move_targets=not lab.bumps.target_after_bump,
                )
            servo = Servo(lab.state.model, target_left, target_right, law)
            if s.track_cameras:
                return tracked(servo, not lab.bumps.target_after_bump)
            return WatchedServo(servo, track=False) if watch else servo
        common: dict[str, Any] = dict(
            dt=s.dt, max_qdot=cfg.max_qdot, tol_px=cfg.tol_px, q_lower=cfg.q_lower, q_upper=cfg.q_upper
        )
        if s.method == "calibrated IBVS":
            return CalibratedIBVS.from_scene(lab.scene, target_left, target_right, IBVSConfig(**common))
        if s.gain == "planned":  # no model to plan a goal from: Broyden's own default schedule
            broyden = BroydenConfig(**common)
        else:  # the paper's Fig 6 comparison: the same gains for every method
            broyden = BroydenConfig(gain=s.gain, lam=s.lam, lam_0=s.lam_0, lam_inf=cfg.lam_inf, **common)
        return BroydenUVS(lab.robot.n_joints, target_left, target_right, broyden)

    def image_times(self) -> tuple[float, float] | tuple[()]:
        """``(t, t_image)`` of this period for the servo: the joint reading's time and the images'
        (mid-exposure); ``()`` without the real camera or for a servo whose step takes no times."""
        return self.plant.times() if self.takes_times else ()

    def step(self) -> None:
        """One servo period: capture, the controller's command, the log, then the plant moves."""
        lab = self.lab
        st = lab.state
        s = st.settings
        lab.pipeline.captured_cmd = None
        lab.drift.advance(st.log.iterations)  # the tracking comparison's drifting camera
        times = self.image_times()
        frame = lab.capture(st.q, step=True, exposure=self.plant.exposure(), times=times)
        st.frame = frame
        cmd = lab.pipeline.captured_cmd  # stepped in the worker with the capture, else here
        if cmd is None:
            cmd = self.controller.step(
                st.q, frame.detections[0], frame.detections[1], **dict(zip(("t", "t_image"), times, strict=False))
            )  # times: () or (t, t_image)
        qdot = np.asarray(cmd.qdot, float)
        if isinstance(self.controller, WatchedServo) and "re-estimated" in str(cmd.reason):
            # The tracker replaced a camera of the model (in place) and moved its targets: the lab's follow.
            watched = self.controller.servo
            names = str(cmd.reason).rsplit("camera ", 1)[-1].removesuffix(" re-estimated").split(", ")
            lab.bumps.tracked(np.stack([watched.target_left, watched.target_right]), names)
        truth = lab.true_images(st.q, lens=True)
        lost = int((np.isfinite(truth).all(-1) & ~np.isfinite(frame.detections).all(-1)).sum())
        st.log.error_px.append(float(cmd.error_px))
        st.log.cond.append(float(cmd.cond))
        st.log.q.append(st.q.copy())
        st.log.qdot.append(qdot.copy())
        st.log.reason.append(str(cmd.reason))
        st.log.detections.append(frame.detections.copy())
        st.log.lost.append(lost)
        st.log.bridged.append(int(getattr(cmd, "bridged", 0)))
        st.log.image_speed_px.append(float(getattr(cmd, "image_speed_px", float("inf"))))
        it = st.log.iterations
        if cmd.converged:
            st.log.converged = True
            st.phase = Phase.CONVERGED
            settled = str(cmd.reason)[len("converged") :] if str(cmd.reason).startswith("converged (") else ""
            st.status = f"Servo: {cmd.error_px:.2f} px after {it} servo periods{settled}. Converged"
            lab.changed()
            self.ended()
            return
        moving_on = any(w in str(cmd.reason) for w in ("probing", "settling"))  # a zero step that goes on
        if self.tracking and "re-estimated" in str(cmd.reason):
            self.since_update = 0
        elif self.since_update is not None:
            self.since_update += 1
        if self.tracking and str(cmd.reason).startswith("image jump"):
            # A camera that moved: the tracker re-estimates it from these readings (the arm held).
            self.held += 1
            moving_on = self.held <= TRACK_HOLD_PERIODS
        else:
            self.held = 0
        if self.since_update is not None and self.since_update <= TRACK_HOLD_PERIODS:
            # Just after the tracker replaced a camera (its targets moved) the servo may hold the
            # arm while its readings catch up: not yet a stop.
            moving_on = True
        if not np.any(qdot) and not moving_on:  # a safe stop: markers lost, jump, ...
            st.phase = Phase.FITTED
            st.status = f"Servo stopped after {it} servo periods: {cmd.reason}"
            lab.changed()
            self.ended()
            return
        if it >= s.max_iterations:
            st.phase = Phase.FITTED
            why = "" if str(cmd.reason) in ("servoing", "") else f" ({cmd.reason})"
            st.status = (
                f"Servo gave up after {it} periods (Max servo periods) still {cmd.error_px:.2f} px from the target{why}"
            )
            lab.changed()
            self.ended()
            return
        # Integrate the velocity command over one servo period (the robot's joint controller).
        self.plant.integrate(qdot)
        st.status = f"Servoing: servo period {it}, image error {cmd.error_px:.2f} px, cond(J) {cmd.cond:.0f}"
        if str(cmd.reason).startswith("settling"):
            st.status += f", {cmd.reason}"
        if lab.camera is not None:
            st.status += "; camera: " + camera_period(st.log, it - 1)
        lab.changed()
