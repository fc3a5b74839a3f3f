"""The lab's engine: a simulated arm and stereo rig, the camera pipeline (render → detect), and
the state machine that runs trial motions, fits the projective model and servos.

It has no GUI: ``app.server`` draws it with Viser and ``app.headless`` scripts it, both by
pushing commands into :attr:`Lab.state` and calling :meth:`Lab.tick` in a loop, so a scripted
run and a browser session share every line of the pipeline.

:class:`Lab` is a facade over parts that own their state, each holding a reference to the lab:

- ``pipeline`` (:class:`app.lab.camera.CameraPipeline`): renderer, rendering level, capture;
- ``motions`` (:class:`app.lab.trials.TrialMotions`): trial motions and their planning;
- ``fitter`` (:class:`app.lab.fit.FitRun`): the fit and the metric upgrade;
- ``servo`` (:class:`app.lab.servo.ServoRun`): targets, the servo run on the plant, the race;
- ``transfer`` (:class:`app.lab.transfer.Transfers`): uploads and downloads;
- ``target_tools`` (:class:`app.lab.hand_targets.TargetTools`): the hand-set targets;
- ``bumps`` (:class:`app.lab.camera_bump.CameraBumps`): a bumped camera and its re-registration;
- ``drift`` (:class:`app.lab.drift.CameraDrift`): a camera drifting during the tracking comparison.

Every command passes :mod:`app.lab.preconditions` first, the table the GUI's disabled controls
read too.
"""

from __future__ import annotations

import os
import time
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from app.fit_pool import FitPool, OwnedPool
from app.lab import preconditions, world
from app.lab.camera import CameraPipeline
from app.lab.camera_bump import CameraBumps
from app.lab.drift import CameraDrift
from app.lab.fit import FitRun
from app.lab.hand_targets import TargetTools
from app.lab.more_cameras import EXTRA_NAMES, extra_images, make_extra, predicted
from app.lab.readout import camera_readout
from app.lab.servo import ServoRun
from app.lab.transfer import Transfers
from app.lab.trials import TrialMotions
from app.lab.world import VISIBILITY_MARGIN_PX
from app.lab_state import Command, CommandKind, Frame, LabSettings, LabState, Phase, TrialPlan
from app.render import CameraView, RenderConfig
from projkin.sim.real_camera import RealCamera
from projkin.sim.scene import make_scene
from projkin.vision.blobs import DetectorConfig

if TYPE_CHECKING:
    from app.lab_worker import LabWorker


class Lab:
    """Simulated rig + pipeline + state machine.

    Args:
        settings: initial settings (robot, seed, noise, trial plan, servo gain).
        animate: frames drawn between two trial positions (0 for headless: no animation).
        pool: worker pool for fits and metric upgrades, shared by the labs of one server (by
            default the lab makes its own, one worker).
        paced: run the servo at the plant's rate times the playback speed (the browser lab);
            False runs one period per tick (headless, tests).
        renderer: this lab's "realistic" or "flat" camera images (default :attr:`renderer_kind`).
    """

    #: Renderer for the camera images: "realistic" (MuJoCo, the default; flat when no GL context
    #: can be made) or "flat". The PROJKIN_RENDERER environment variable sets the default.
    renderer_kind: str = os.environ.get("PROJKIN_RENDERER", "realistic")
    #: Frame-time budget of a stereo pair (s, running median) on the realistic renderer: slower
    #: pairs step the lab down to smaller realistic images, then to flat ones, with a notice, and
    #: back up when the server has room (:class:`app.render_policy.RenderPolicy`), so a crowded
    #: server stays responsive. The GUI sets it; None (scripted runs) never changes the images.
    render_budget_s: float | None = None
    #: Anti-aliasing samples on the realistic renderer's marker plate (4: accurate disc centroids).
    render_samples: int = 4
    #: The realistic renderer's resolution outside the plate: 1 (scripted runs) or 0.5 (the live
    #: GUI sets it: a quarter of the pixels, the plate still at full resolution).
    render_background_scale: float = 1.0
    #: This lab's share of the server's worker processes (:class:`app.lab_worker.LabWorker`):
    #: flat images, detection and the servo controller's step run there. The server sets it;
    #: None runs them here (scripted runs, tests).
    worker: LabWorker | None = None

    def __init__(
        self,
        settings: LabSettings | None = None,
        *,
        animate: int = 0,
        pool: FitPool | OwnedPool | None = None,
        paced: bool = False,
        renderer: str | None = None,
    ) -> None:
        if renderer is not None:
            if renderer not in ("realistic", "flat"):
                raise ValueError(f"renderer: expected 'realistic' or 'flat', got {renderer!r}")
            self.renderer_kind = renderer  # this lab's, not every lab's
        self.animate = int(animate)
        self.paced = bool(paced)
        self.render_config = RenderConfig()
        self.detector = DetectorConfig()
        self.state = LabState(settings=(settings or LabSettings()).check())
        self._own_pool = pool is None
        #: The worker pool of fits, plans and metric upgrades (shared by a server's labs).
        self.pool: FitPool | OwnedPool = pool if pool is not None else FitPool(1)
        self._notices: list[tuple[int | None, str, str]] = []
        self.pipeline = CameraPipeline(self)
        self.transfer = Transfers(self)
        self.motions = TrialMotions(self)
        self.fitter = FitRun(self)
        self.servo = ServoRun(self)
        self.bumps = CameraBumps(self)
        self.drift = CameraDrift(self)
        self._build()

    # --- World -------------------------------------------------------------------------------

    def _build(self) -> None:
        """(Re)load robot, plate and rig for the current settings; back to idle."""
        s = self.state.settings
        self.rng = np.random.default_rng(s.seed)
        # Setup ▸ Real camera: GitHub issue 28's camera (projkin.sim.real_camera), for every image
        # of this lab, trials included; None: the ideal cameras.
        self.camera: RealCamera | None = RealCamera() if s.real_camera else None
        # A random but sensible rig per seed: "two uncalibrated cameras" means any two.
        self.scene = make_scene(s.robot, np.random.default_rng(s.seed), random_rig=True)
        if self.camera is not None:  # both principal points off centre (the world is the same)
            self.scene = self.camera.scene(self.scene)
        self.robot = self.scene.robot
        rig = self.scene.rig
        self.views = (
            CameraView(rig.K_left, rig.T_world_left, rig.image_size),
            CameraView(rig.K_right, rig.T_world_right, rig.image_size),
        )
        # Setup ▸ Third camera: the cameras after the first two (app.lab.more_cameras).
        self.extra = make_extra(self.scene, s.seed, int(s.third_camera))
        self.extra_names = list(EXTRA_NAMES[: len(self.extra)])
        self.extra_views = tuple(CameraView(c.K, c.T_world_cam, rig.image_size) for c in self.extra)
        self.extra_rng = np.random.default_rng([s.seed, 34])  # their noise: the pair's stays the same
        st = self.state
        st.phase = Phase.IDLE
        st.q = self.robot.q_reference.copy()
        st.plan = None
        st.clear_results()
        st.progress = 0.0
        st.status = f"Ready ({s.robot}, seed {s.seed}): press Run trial motions"
        self.servo.reset()
        self.motions.reset()
        self.bumps.reset()
        self.drift.reset()
        self.pipeline.make_renderer()
        st.frame = self.capture(st.q)
        self.target_tools = TargetTools(self)  # hand-set targets: ghost, picks, workpiece, files
        self.changed()

    @property
    def n_joints(self) -> int:
        return self.robot.n_joints

    @property
    def image_size(self) -> tuple[int, int]:
        w, h = self.scene.rig.image_size
        return (w, h)

    def arm_polyline(self, q: np.ndarray) -> np.ndarray:
        """(n + 2, 3) base, joint origins and flange: the silhouette's skeleton."""
        return world.arm_polyline(self.robot, q)

    def feasible(self, q: np.ndarray) -> bool:
        """All markers well inside both images and apart from each other, q within limits."""
        return self.refusal(q) is None

    def refusal(self, q: np.ndarray, margin: float = VISIBILITY_MARGIN_PX) -> str | None:
        """Why q is no pose for a target or a trial, in words (None: it is); see
        :func:`app.lab.world.refusal`."""
        return world.refusal(self.scene, q, margin)

    # --- Commands ----------------------------------------------------------------------------

    def tick(self, now: float | None = None) -> None:
        """Carry out pending commands, then advance the current phase by one step.

        Args:
            now: wall-clock time (``time.perf_counter()``) for the paced servo.
        """
        if self.transfer.poll():
            return  # an upload is being parsed: commands wait (they stay queued)
        for cmd in self.state.pop_all():
            try:
                self.handle(cmd)
            except Exception as e:  # a bad upload or a failed fit must not kill the loop
                self.state.status = f"Error: {e}"
                self.notify(cmd.client_id, "Error", str(e))
                self.changed()
        st = self.state
        if st.phase == Phase.TRIALS:
            self.motions.step()
        elif st.phase == Phase.FITTING:
            self.fitter.poll()
        elif st.phase == Phase.SERVOING:
            self.servo.paced(time.perf_counter() if now is None else now)
        self.fitter.poll_metric()
        self.target_tools.poll()

    def push(self, kind: CommandKind, payload=None, client_id: int | None = None) -> None:
        self.state.push(kind, payload, client_id)

    def handle(self, cmd: Command) -> None:
        """Carry out one command if the preconditions of its row hold (:mod:`app.lab.preconditions`);
        else refuse it: a ValueError with the message the GUI shows on the disabled control, or
        nothing for a quiet refusal (Stop servo when nothing runs, a refused gizmo drag)."""
        refused = preconditions.refusal(self, preconditions.key_of(cmd), wait=True)
        if refused is None:
            self.carry_out(cmd)
        elif not refused.quiet:
            raise ValueError(refused.message)
        elif refused.row.on_quiet is not None:
            refused.row.on_quiet(self, refused.message)

    def carry_out(self, cmd: Command) -> None:
        """Do what a command asks, its preconditions checked (:meth:`handle`)."""
        st = self.state
        k = cmd.kind
        if k == CommandKind.RESET:
            if cmd.payload is not None:
                st.settings = replace(cmd.payload).check()
            self.fitter.cancel()
            self._build()
        elif k == CommandKind.RUN_TRIALS:
            self.motions.run()
        elif k == CommandKind.PLAN_TRIALS:
            self.motions.start_planning()
        elif k == CommandKind.FIT:
            self.fitter.start()
        elif k == CommandKind.RANDOM_TARGET:
            self.servo.set_target(self.servo.random_goal())
        elif k == CommandKind.TARGET_FROM_GOAL:
            self.servo.set_target(np.asarray(cmd.payload, float))
        elif k == CommandKind.START_SERVO:
            self.servo.start()
        elif k == CommandKind.STOP_SERVO:
            self.servo.stop()
        elif k == CommandKind.LOAD_TRIALS:
            name, content = cmd.payload
            self.transfer.load(name, content)
        elif k == CommandKind.BACK_TO_START:
            self.servo.back_to_start()
        elif k == CommandKind.RACE:
            self.servo.start_race()
        elif k == CommandKind.SCRUB:
            self.servo.scrub(cmd.payload)
        elif k == CommandKind.TARGET_TOOL:
            self.target_tools.handle(cmd.payload)
        elif k == CommandKind.METRIC:
            self.fitter.start_metric()
        elif k == CommandKind.DOWNLOAD:
            self.transfer.download(cmd.payload, cmd.client_id)
        elif k == CommandKind.BUMP_CAMERA:
            self.bumps.bump(cmd.payload)
        elif k == CommandKind.REREGISTER:
            self.bumps.reregister()
        elif k == CommandKind.COMPARE_TRACKING:
            self.drift.start(cmd.payload)
        else:
            raise ValueError(f"unknown command {k!r}")

    @property
    def has_pending_output(self) -> bool:
        """Downloads or notices wait to be delivered, or a metric upgrade or target check is running."""
        return bool(self.transfer.pending or self._notices or self.fitter.metric_running or self.target_tools.busy)

    # --- The parts' outside API --------------------------------------------------------------

    def capture(
        self,
        q: np.ndarray,
        *,
        windows: np.ndarray | None = None,
        step: bool = False,
        exposure: np.ndarray | None = None,
        times: tuple = (),
    ) -> Frame:
        """Render both cameras at q and detect the markers (:meth:`app.lab.camera.CameraPipeline.capture`)."""
        frame = self.pipeline.capture(q, windows=windows, step=step, exposure=exposure, times=times)
        self.pipeline.capture_extra(frame)
        self.bumps.note(frame)  # the views a re-registration is fitted from
        return frame

    def predict(self, q: np.ndarray) -> np.ndarray:
        """(2, M, 2) the model's predicted marker images at q (NaN without a model)."""
        return self.pipeline.predict(q)

    def predict_extra(self, q: np.ndarray) -> np.ndarray:
        """(E, M, 2) the model's predictions in the cameras after the first two (NaN without)."""
        model = self.state.model if self.on_this_rig else None
        return predicted(model, self.extra_names, q, self.scene.n_markers)

    def extra_true_images(self, q: np.ndarray) -> np.ndarray:
        """(E, M, 2) the simulator's noise-free marker images in the cameras after the first two."""
        return extra_images(self.extra, self.scene.markers_world(np.asarray(q, float)), self.image_size)

    def true_images(self, q: np.ndarray, lens: bool = False) -> np.ndarray:
        """(2, M, 2) the simulator's noise-free marker images at q, NaN outside an image; with
        ``lens``, through the real camera's lens (as its realistic images show them)."""
        return self.pipeline.true_images(q, lens)

    @property
    def renderer(self):
        """The camera images' renderer (``projkin.sim.render``)."""
        return self.pipeline.renderer

    @renderer.setter
    def renderer(self, renderer) -> None:
        self.pipeline.renderer = renderer

    @property
    def render_notice(self) -> str:
        """Why this lab's images are not full realistic ones now ("" when they are)."""
        return self.pipeline.render_notice

    @property
    def effective_sigma_px(self) -> float:
        """The markers' image noise the detector finds, px per coordinate: σ, or the realistic
        images' own floor when σ is below it (`app.lab.camera.CameraPipeline.effective_sigma_px`)."""
        return self.pipeline.effective_sigma_px

    @property
    def render_level(self) -> str:
        """The images made now: one of :data:`app.render_policy.LEVELS`."""
        return self.pipeline.render_level

    def make_plan(self) -> TrialPlan:
        """The trial motions' plan for the current settings."""
        return self.motions.make_plan()

    def held_out_errors(self) -> np.ndarray:
        """Pixel distances between model predictions and detections on the held-out views."""
        return self.fitter.held_out_errors()

    def target_region(self, fraction: float) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi): ``fraction`` of every trial motion's interval about the reference."""
        return self.servo.target_region(fraction)

    def random_goal(self, max_tries: int = 500) -> np.ndarray:
        """A reachable goal inside the region the trial motions covered (:meth:`ServoRun.random_goal`)."""
        return self.servo.random_goal(max_tries)

    def set_target(self, goal_q: np.ndarray) -> None:
        """Image targets = the markers detected in views of the arm at ``goal_q``."""
        self.servo.set_target(goal_q)

    def shown_q(self) -> np.ndarray:
        """The configuration on screen: the scrubbed period's, else the live one."""
        return self.servo.shown_q()

    def servo_due(self, now: float) -> bool:
        """A servo period is due by ``now`` (always, unpaced)."""
        return self.servo.due(now)

    def next_servo_time(self) -> float | None:
        """When the next period of a paced servo is due (``time.perf_counter()``), else None."""
        return self.servo.next_time()

    def image_times(self) -> tuple[float, float] | tuple[()]:
        """``(t, t_image)`` of this servo period (``()`` without the real camera)."""
        return self.servo.image_times()

    def camera_readout(self) -> str:
        """Markdown: what the real camera does and did to the servo ("" without it)."""
        return camera_readout(self)

    @property
    def uploading(self) -> bool:
        """An uploaded file is being read (commands wait)."""
        return self.transfer.uploading

    @property
    def on_this_rig(self) -> bool:
        """The trial data (simulated here, or an upload checked against it) are of this rig."""
        return self.transfer.on_this_rig

    @property
    def model_drives_arm(self) -> bool:
        """The model describes this simulated rig, so it can servo the arm."""
        return self.transfer.model_drives_arm

    @property
    def upload_mismatch(self) -> str:
        """Why the model of uploaded trials cannot drive this arm ("" when it can)."""
        return self.transfer.upload_mismatch

    def check_upload_rig(self) -> str:
        """Whether the loaded trial data were recorded on this lab's rig: "" if so, else why not."""
        return self.transfer.check_upload_rig()

    def model_json(self) -> bytes:
        return self.transfer.model_json()

    def trials_json(self) -> bytes:
        return self.transfer.trials_json()

    def servo_log_csv(self) -> bytes:
        return self.transfer.servo_log_csv()

    def report(self) -> dict:
        """The headless report (also downloadable from the GUI)."""
        return self.transfer.report()

    def report_json(self) -> bytes:
        return self.transfer.report_json()

    def pop_downloads(self) -> list[tuple[int | None, str, bytes]]:
        return self.transfer.pop_downloads()

    # --- Helpers for the GUI -----------------------------------------------------------------

    def notify(self, client_id: int | None, title: str, body: str) -> None:
        self._notices.append((client_id, title, body))

    def pop_notices(self) -> list[tuple[int | None, str, str]]:
        out, self._notices = self._notices, []
        return out

    def changed(self) -> None:
        """The state changed: the GUI redraws (:attr:`LabState.version`)."""
        self.state.version += 1

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()
            self.worker = None
        self.pipeline.close()
        self.fitter.close()
        if self._own_pool:
            self.pool.shutdown()
