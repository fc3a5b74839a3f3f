"""The lab's engine: a simulated arm and stereo rig, the camera pipeline (render → detect), and
the state machine that runs trial motions, fits the projective model and servos.

It has no GUI: ``app.server`` draws it with Viser and ``app.headless`` scripts it, both by
pushing commands into :attr:`Lab.state` and calling :meth:`Lab.tick` in a loop, so a scripted
run and a browser session share every line of the pipeline.
"""

from __future__ import annotations

import concurrent.futures
import inspect
import json
import os
import threading
import time
from collections import deque
from dataclasses import asdict, replace

import cv2
import numpy as np

from app.align import align_projective_to_world
from app.fit_pool import FitPool
from app.lab_state import (
    Command,
    CommandKind,
    FitSummary,
    Frame,
    LabSettings,
    PLAYBACK,
    SERVO_METHODS,
    LabState,
    Phase,
    ServoLog,
    TrialPlan,
)
from app.lab_worker import RemoteController
from app.planner import PlanningRun, fit_and_plan, fixed_plan, plan_trials, planned_plan, probe_plan
from app.render_policy import LEVELS, REDUCED_SCALE, RenderPolicy
from app.render import (
    CameraView,
    RenderConfig,
    fundamental_from_cameras,
    lens_warp,
    render_exposure_view,
    render_view,
)
from app.target_tools import TargetTools
from projkin import io as pio
from projkin.baselines import BroydenConfig, BroydenUVS, CalibratedIBVS, IBVSConfig
from projkin.estimation.calibration import calibrate
from projkin.metric import align_similarity, report_markdown, self_calibrate
from projkin.vision.blobs import DetectorConfig, detect_markers, local_threshold
from projkin.vision.discs import detect_discs
from projkin.geometry.kinematics import markers_at
from projkin.geometry.kinematics import predict_images  # lens included: windows land on the markers
from projkin.control.servo import Servo
from projkin.control.config import ServoConfig
from projkin.control.targets import target_refusal
from projkin.sim.real_camera import RealCamera
from projkin.sim.real_camera import project as lens_project
from projkin.sim.render import make_renderer
from projkin.sim.scene import make_scene
from projkin.sim.trials import ground_truth
from projkin.geometry.stereo import fundamental_from_points
from projkin.trials import TrialData
from projkin.metric.std import safe_metric_std

#: Pixels every marker keeps from the image border in planned and target configurations.
VISIBILITY_MARGIN_PX = 30.0
#: Markers closer than this in an image would merge into one blob.
MIN_MARKER_SEPARATION_PX = 14.0
# How `Lab.refusal`'s reasons are counted when no random goal is found.
_REFUSAL_KINDS = (("joint limits", "outside the joint limits"), ("behind a camera", "behind a camera"),
                  ("target_left", "a marker outside the left image"),
                  ("target_right", "a marker outside the right image"),
                  ("apart", "markers too close together"), ("less than", "too near the current view"))
#: Largest trials file a lab accepts (a projkin-trials/1 file of thousands of samples is < 5 MB).
MAX_UPLOAD_BYTES = 20 * 2**20
#: Uploads are parsed here, off the loop thread, so a big file never stalls any lab's loop.
_UPLOADS = concurrent.futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="upload")
#: Every GL call of every lab's realistic renderer runs on this one thread: a GL context is
#: current in one thread at a time (EGL refuses a second, EGL_BAD_ACCESS), while the loop steps
#: labs on a pool of threads; and the CPU rasteriser spreads one render over the cores itself.
_GL_THREAD = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="gl")


def on_gl_thread(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` on :data:`_GL_THREAD` (at once when called there); its result."""
    if threading.current_thread().name.startswith("gl_"):
        return fn(*args, **kwargs)
    return _GL_THREAD.submit(fn, *args, **kwargs).result()


def _render_pair(renderer, q: np.ndarray, views) -> list[np.ndarray]:
    """Both views' images (the renderer makes its own GL context current, also when it frees
    buffers it outgrew)."""
    return [renderer.render(q, v, with_depth=False)[0] for v in views]


def _render_exposure_pair(renderer, qs: np.ndarray, views) -> list[np.ndarray]:
    """Both views' motion-blurred images: the renders at configurations ``qs (S, n)`` averaged."""
    return [renderer.render_exposure(qs, v) for v in views]


def takes_times(controller) -> bool:
    """Whether ``controller.step`` takes the reading's and the images' times (``t``, ``t_image``:
    `projkin.servo.Servo`; the baselines' step takes only (q, left, right))."""
    try:
        params = inspect.signature(controller.step).parameters
    except (TypeError, ValueError):
        return False
    return "t" in params and "t_image" in params


#: Uploaded trials are of this rig when its cameras see the markers within this of the file's
#: image points (median, px) at the recorded joint readings.
UPLOAD_MATCH_PX = 2.0
#: Servo periods one tick may run at most (fast playback on a slow loop), to keep it responsive.
MAX_SERVO_STEPS_PER_TICK = 10
#: Wall-clock time whose servo periods one display frame shows at most (s): at 1× one period.
MAX_FRAME_S = 0.1
#: How far (s) a paced servo may fall behind its clock and still catch up, one period per tick.
MAX_LAG_S = 0.5
#: Image errors (px) the race table counts periods to: 0.5 px, and the servo's own convergence
#: tolerance (RMS, 0.25 px by default; a threshold below it is never reached: the servo stops).
RACE_THRESHOLDS_PX = (0.5, ServoConfig().tol_px)


def playback_factor(playback: str) -> float | None:
    """Simulated seconds per wall-clock second for a :data:`PLAYBACK` option; None = no pacing."""
    if playback not in PLAYBACK:
        raise ValueError(f"playback: {playback!r} is not one of {', '.join(PLAYBACK)}")
    if playback == "as fast as possible":
        return None
    return float(playback.split("×")[0])


class Lab:
    """Simulated rig + pipeline + state machine.

    Args:
        settings: initial settings (robot, seed, noise, trial plan, servo gain).
        animate: frames drawn between two trial positions (0 for headless: no animation).
        pool: worker pool for fits and metric upgrades, shared by the labs of one server (by
            default the lab makes its own, one worker).
        paced: run the servo at the plant's rate times the playback speed (the browser lab);
            False runs one period per tick (headless, tests).
    """

    def __init__(self, settings: LabSettings | None = None, *, animate: int = 0,
                 pool: FitPool | None = None, paced: bool = False, renderer: str | None = None) -> None:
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
        self._pool = pool if pool is not None else FitPool(1)
        self._load_future: concurrent.futures.Future | None = None
        self._upload_mismatch = ""  # why uploaded trials are not of this rig ("" = they are)
        self._next_servo_t = 0.0
        self._race_queue: list[str] = []
        self._fit_future: concurrent.futures.Future | None = None
        self._metric_future: concurrent.futures.Future | None = None
        self._fit_progress: tuple[str, float] = ("", 0.0)
        self._fit_started = 0.0
        self._servo = None
        self._captured_cmd = None  # the servo command of the last capture(step=True), if any
        self._downloads: list[tuple[int | None, str, bytes]] = []
        self._notices: list[tuple[int | None, str, str]] = []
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
        st = self.state
        st.phase = Phase.IDLE
        st.q = self.robot.q_reference.copy()
        st.plan = None
        st.clear_results()
        st.progress = 0.0
        st.status = f"Ready ({s.robot}, seed {s.seed}): press Run trial motions"
        self._servo = None
        self._servo_times = False  # the servo's step takes t, t_image (projkin's Servo)
        self._reset_plant()
        self._trial_rows: list[tuple[int, np.ndarray, np.ndarray]] = []
        self._planning: PlanningRun | None = None  # "Plan trial motions" under way
        self._trial_label = "Trial motions"
        self._make_renderer()
        st.frame = self.capture(st.q)
        self.target_tools = TargetTools(self)  # hand-set targets: ghost, picks, workpiece, files
        self._changed()

    @property
    def n_joints(self) -> int:
        return self.robot.n_joints

    @property
    def image_size(self) -> tuple[int, int]:
        return tuple(self.scene.rig.image_size)

    def arm_polyline(self, q: np.ndarray) -> np.ndarray:
        """(n + 2, 3) base, joint origins and flange: the silhouette's skeleton."""
        T = self.robot.joint_placements(q)
        return np.vstack([[0.0, 0.0, 0.0], T[:, :3, 3], self.robot.T_world_flange(q)[:3, 3]])

    def feasible(self, q: np.ndarray) -> bool:
        """All markers well inside both images and apart from each other, q within limits."""
        return self.refusal(q) is None

    def refusal(self, q: np.ndarray, margin: float = VISIBILITY_MARGIN_PX) -> str | None:
        """Why q is no pose for a target or a trial, in words (None: it is): the joint limits, the
        servo's own visibility check (`target_refusal`, every marker ``margin`` px inside both
        images, where the cameras see them), markers apart from each other."""
        if not self.robot.within_limits(q):
            return "the configuration is outside the joint limits"
        uv = self.scene.rig.project(self.scene.markers_world(q), margin=-np.inf)  # NaN: behind a camera
        if not np.isfinite(uv).all():
            return f"{int((~np.isfinite(uv).all(-1)).sum())} marker image(s) behind a camera"
        why = target_refusal(uv, self.scene.rig.image_size, min_markers=self.scene.n_markers, margin=margin)
        if why is not None:
            return why
        for c in range(2):
            d = np.linalg.norm(uv[c][:, None] - uv[c][None], axis=-1)
            d[np.diag_indices_from(d)] = np.inf
            if d.min() < MIN_MARKER_SEPARATION_PX:
                i, j = np.unravel_index(np.argmin(d), d.shape)
                return (f"markers {i} and {j} are {d.min():.0f} px apart in the {('left', 'right')[c]} image "
                        f"(under {MIN_MARKER_SEPARATION_PX:g} px the detector cannot tell them apart)")
        return None

    # --- Camera pipeline -----------------------------------------------------------------------

    def predict(self, q: np.ndarray) -> np.ndarray:
        """(2, M, 2) the model's predicted marker images at q (NaN without a model)."""
        M = self.scene.n_markers
        if self.state.model is None or not self.on_this_rig:
            return np.full((2, M, 2), np.nan)
        left, right = predict_images(self.state.model, np.asarray(q, float))
        return np.stack([left, right])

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
    worker = None

    def _renderer_key(self) -> tuple:
        return self.renderer_kind, self.render_samples, self.render_background_scale

    def _make_renderer(self) -> None:
        old = getattr(self, "renderer", None)
        if old is not None:
            on_gl_thread(old.close)
        # Its own noise generator: targets and plans (self.rng) stay those of the flat renderer.
        effects = None if self.camera is None else self.camera.effects()  # lens, noise, vignetting
        self.renderer = on_gl_thread(make_renderer, self.scene, self.renderer_kind, effects=effects,
                                     rng=np.random.default_rng([self.state.settings.seed, 7]),
                                     notice=lambda m: self.notify(None, "Renderer", m),
                                     samples=self.render_samples, background_scale=self.render_background_scale)
        self._renderer_built = self._renderer_key()
        self._render_policy: RenderPolicy | None = None
        self._small_views: tuple[CameraView, ...] | None = None

    def _policy(self) -> RenderPolicy | None:
        """The rendering level's policy of a live lab on the realistic renderer, else None."""
        if self.render_budget_s is None or self.renderer.name != "realistic":
            return None
        if self._render_policy is None or self._render_policy.budget_s != self.render_budget_s:
            self._render_policy = RenderPolicy(self.render_budget_s)
        return self._render_policy

    @property
    def render_notice(self) -> str:
        """Why this lab's images are not full realistic ones now ("" when they are)."""
        policy = self._render_policy if self.renderer.name == "realistic" else None
        return "" if policy is None or self.render_budget_s is None else policy.notice

    @property
    def render_level(self) -> str:
        """The images made now: one of :data:`app.render_policy.LEVELS`."""
        if self.renderer.name != "realistic":
            return "flat"
        policy = self._policy()
        return LEVELS[0] if policy is None else policy.name

    def _reduced_views(self) -> tuple[CameraView, ...]:
        """The cameras at :data:`REDUCED_SCALE` of their size (pixel centres kept in place)."""
        if self._small_views is None:
            s = REDUCED_SCALE
            out = []
            for v in self.views:
                K = v.K.copy()
                K[:2] *= s
                K[:2, 2] += 0.5 * s - 0.5  # (u + ½)·s − ½: the same pixel-centre convention
                W, H = v.image_size
                out.append(CameraView(K, v.T_world_camera, (int(round(W * s)), int(round(H * s)))))
            self._small_views = tuple(out)
        return self._small_views

    def true_images(self, q: np.ndarray, lens: bool = False) -> np.ndarray:
        """(2, M, 2) the simulator's noise-free marker images at q, NaN outside an image; with
        ``lens``, through the real camera's lens (as its realistic images show them)."""
        if lens and self.camera is not None:
            return lens_project(self.scene, np.asarray(q, float), self.camera.k1, self.camera.k2)
        return self.scene.rig.project(self.scene.markers_world(np.asarray(q, float)))

    def _flat_exposure(self, q: np.ndarray, exposure: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The real camera's flat images' input: per camera and sub-frame (the reading alone when
        the image is sharp), the markers (2, S, M, 3) and the arm's polyline (2, S, K, 3) moved
        to where the pinhole flat renderer draws them through the lens (`app.render.lens_warp`)."""
        qs = np.asarray(q, float)[None] if exposure is None else np.asarray(exposure, float)
        X = np.stack([self.scene.markers_world(qk) for qk in qs])
        arm = np.stack([self.arm_polyline(qk) for qk in qs])
        k1, k2 = self.camera.k1, self.camera.k2
        return (np.stack([lens_warp(v, X, k1, k2) for v in self.views]),
                np.stack([lens_warp(v, arm, k1, k2) for v in self.views]))

    def _flat_config(self) -> RenderConfig:
        """The flat images' look: the real camera's sensor noise when it is on."""
        if self.camera is None:
            return self.render_config
        return replace(self.render_config, sensor_noise=self.camera.noise)

    def capture(self, q: np.ndarray, *, windows: np.ndarray | None = None, step: bool = False,
                exposure: np.ndarray | None = None, times: tuple = ()) -> Frame:
        """Render both cameras at q and detect the markers.

        With ``step``, a servo controller running in the same worker process as the flat images
        steps there on this capture's detections (one round trip per servo period): its command
        is left in ``self._captured_cmd`` (None when it did not step there); ``times``
        (``(t, t_image)`` or ``()``) go to its step.

        ``exposure`` (S, n): the configurations the arm passed through while the shutter was
        open (the real camera in motion); the images are their renders averaged (motion blur),
        the joint reading is still ``q``.

        Search windows are centred on ``windows`` when given, else on the model's prediction
        once a model exists (docs/method.md §7), else on the simulator's projection. The last stands in
        for the operator (or the blob tracker) that labels the markers on a real rig before any
        model exists; the measurement itself is always the centroid detected in the image.
        """
        q = np.asarray(q, dtype=float)
        X = self.scene.markers_world(q)
        if self._renderer_key() != self._renderer_built:  # the View option changed
            self._make_renderer()
        policy = self._policy()
        level = policy.level if policy is not None else 0
        realistic = self.renderer.name == "realistic" and LEVELS[level] != "flat"
        lens = self.camera is not None  # the images show the real camera's lens (both renderers)
        blurred = exposure is not None and len(exposure) > 1
        t0 = time.perf_counter()
        if realistic:
            views = self.views if level == 0 else self._reduced_views()
            if blurred:
                images = on_gl_thread(_render_exposure_pair, self.renderer, np.asarray(exposure, float), views)
            else:
                images = on_gl_thread(_render_pair, self.renderer, q, views)
            if level:  # back to the cameras' size: detector and overlays work in their pixels
                W, H = self.image_size
                images = [cv2.resize(im, (W, H), interpolation=cv2.INTER_LINEAR) for im in images]
            images = np.stack(images)
        elif self.worker is None and self.camera is not None:
            Xs, arms = self._flat_exposure(q, exposure)
            images = np.stack([
                render_exposure_view(v, Xs[c], arms[c], config=self._flat_config(),
                                     jitter_px=self.state.settings.sigma_px, rng=self.rng)
                for c, v in enumerate(self.views)
            ])
        elif self.worker is None:
            arm = self.arm_polyline(q)
            images = np.stack([
                render_view(v, X, arm_points_world=arm, config=self._flat_config(),
                            jitter_px=self.state.settings.sigma_px, rng=self.rng)
                for v in self.views
            ])
        if policy is not None:
            notice = policy.observe(time.perf_counter() - t0, time.perf_counter())
            if notice:
                self.notify(None, "Camera images", notice)
                self._changed()
        predictions = self.predict(q)
        if windows is None:
            windows = predictions
            if not np.isfinite(windows).all():
                windows = np.where(np.isfinite(windows), windows, self.true_images(q, lens))
        if not realistic and self.worker is not None:
            # Flat images drawn and searched in a worker process (app.lab_worker): they stay
            # there, for the display images (Frame.images copies them out when read).
            remote = step and isinstance(self._servo, RemoteController) and self._servo.worker is self.worker
            if self.camera is not None:  # per camera, through the lens; the sub-frames averaged there
                Xw, arm = self._flat_exposure(q, exposure)
            else:
                Xw, arm = X, self.arm_polyline(q)
            detections, images, self._captured_cmd = self.worker.capture(
                self.views, self._flat_config(), self.detector, self.state.settings.seed, Xw,
                arm, self.state.settings.sigma_px, np.asarray(windows, float),
                step_q=q if remote else None, step_times=times)
            return Frame(q=q.copy(), images=images, detections=detections, predictions=predictions,
                         markers_world=X)
        if realistic:  # shaded discs: perspective-corrected centres (one plate, docs/method.md §7)
            detections = np.stack([
                detect_discs(images[c], windows[c], replace(self.detector, threshold=local_threshold(
                    images[c], windows[c], self.detector.window_px) or self.detector.threshold))
                for c in range(2)])
        else:
            detections = np.stack([detect_markers(images[c], windows[c], self.detector) for c in range(2)])
        return Frame(q=q.copy(), images=images, detections=detections, predictions=predictions,
                     markers_world=X)

    # --- Commands ----------------------------------------------------------------------------

    def tick(self, now: float | None = None) -> None:
        """Carry out pending commands, then advance the current phase by one step.

        Args:
            now: wall-clock time (``time.perf_counter()``) for the paced servo.
        """
        if self._load_future is not None:
            if not self._load_future.done():
                return  # an upload is being parsed: commands wait (they stay queued)
            self._finish_load()
        for cmd in self.state.pop_all():
            try:
                self._handle(cmd)
            except Exception as e:  # a bad upload or a failed fit must not kill the loop
                self.state.status = f"Error: {e}"
                self.notify(cmd.client_id, "Error", str(e))
                self._changed()
        st = self.state
        if st.phase == Phase.TRIALS:
            self._trial_step()
        elif st.phase == Phase.FITTING:
            self._poll_fit()
        elif st.phase == Phase.SERVOING:
            self._paced_servo(time.perf_counter() if now is None else now)
        if self._metric_future is not None and self._metric_future.done():
            self._finish_metric()
        self.target_tools.poll()

    def push(self, kind: CommandKind, payload=None, client_id: int | None = None) -> None:
        self.state.push(kind, payload, client_id)

    def _handle(self, cmd: Command) -> None:
        st = self.state
        k = cmd.kind
        if k == CommandKind.RESET:
            if cmd.payload is not None:
                st.settings = replace(cmd.payload).check()
            self._cancel_fit()
            self._build()
        elif k == CommandKind.RUN_TRIALS:
            if st.phase in (Phase.TRIALS, Phase.FITTING, Phase.SERVOING):
                raise ValueError(f"cannot run trial motions while {st.phase.value}")
            self._planning = None
            self._start_trials()
        elif k == CommandKind.PLAN_TRIALS:
            if st.phase in (Phase.TRIALS, Phase.FITTING, Phase.SERVOING):
                raise ValueError(f"cannot plan trial motions while {st.phase.value}")
            self._start_planning()
        elif k == CommandKind.FIT:
            if st.trials is None:
                raise ValueError("no trial data: press Run trial motions (or upload a trials file)")
            if st.phase in (Phase.TRIALS, Phase.FITTING, Phase.SERVOING):
                raise ValueError(f"cannot fit while {st.phase.value}")
            self._start_fit()
        elif k in (CommandKind.RANDOM_TARGET, CommandKind.TARGET_FROM_GOAL):
            self._require_model_for_servo()
            if st.phase == Phase.SERVOING:
                raise ValueError("stop the servo before changing the target")
            goal = self.random_goal() if k == CommandKind.RANDOM_TARGET else np.asarray(cmd.payload, float)
            self.set_target(goal)
        elif k == CommandKind.START_SERVO:
            self._require_model_for_servo()
            if st.targets is None:
                raise ValueError("no target: press Random target (or set a goal configuration)")
            if st.phase != Phase.SERVOING:
                self._refuse_unreachable()
                self._start_servo()
        elif k == CommandKind.STOP_SERVO:
            if st.phase == Phase.SERVOING:
                self._race_queue = []  # Stop ends a race too
                st.phase = Phase.FITTED
                st.status = f"Servo stopped by the user after {st.log.iterations} iterations"
                self._changed()
        elif k == CommandKind.LOAD_TRIALS:
            name, content = cmd.payload
            if st.phase in (Phase.TRIALS, Phase.FITTING, Phase.SERVOING):
                raise ValueError(f"cannot load trial data while {st.phase.value}")
            check_upload_size(name, len(content))
            st.status = f"Reading {name} ({len(content) / 2**20:.1f} MB)…"
            self._load_name = name
            self._upload_mismatch = f"{name} is still being read and checked"
            self._load_future = _UPLOADS.submit(self._load_named, name, content)
            self._changed()
        elif k == CommandKind.BACK_TO_START:
            self._back_to_start()
        elif k == CommandKind.RACE:
            self._start_race()
        elif k == CommandKind.SCRUB:
            self._scrub(cmd.payload)
        elif k == CommandKind.TARGET_TOOL:
            self.target_tools.handle(cmd.payload)
        elif k == CommandKind.METRIC:
            if st.model is None:
                raise ValueError("no model yet: press Fit model first")
            if self._metric_future is None:
                self._start_metric()
        elif k == CommandKind.DOWNLOAD:
            name, content = {
                "model": ("projkin-model.json", self.model_json),
                "trials": ("projkin-trials.json", self.trials_json),
                "log": ("servo-log.csv", self.servo_log_csv),
                "report": ("report.json", self.report_json),
                "target": ("target.json", self.target_tools.target_json),
            }[cmd.payload]
            self._downloads.append((cmd.client_id, name, content()))

    def _load_named(self, name: str, content: bytes) -> None:
        """:meth:`_load_trials` in the upload worker; every error names the file."""
        try:
            self._load_trials(name, content)
        except Exception as e:
            msg = str(e)
            raise ValueError(msg if name in msg else f"{name}: {msg}") from e

    def _finish_load(self) -> None:
        fut, self._load_future = self._load_future, None
        try:
            fut.result()
        except Exception as e:
            self.state.status = f"Error: {e}"
            self.notify(None, "Upload refused", str(e))
            self._changed()
            return
        self._upload_mismatch = self.check_upload_rig()
        st = self.state
        if self._upload_mismatch:
            st.status += f". Fit and download only: {self._upload_mismatch}"
        else:
            st.status += " (recorded on this rig: the fitted model can servo the arm)"
        self._changed()

    @property
    def has_pending_output(self) -> bool:
        """Downloads or notices wait to be delivered, or a metric upgrade or target check is running."""
        return bool(self._downloads or self._notices or self._metric_future is not None
                    or self.target_tools.busy)

    @property
    def uploading(self) -> bool:
        """An uploaded file is being read (commands wait)."""
        return self._load_future is not None

    @property
    def on_this_rig(self) -> bool:
        """The trial data (simulated here, or an upload checked against it) are of this rig."""
        return self.state.data_source == "simulated" or not self._upload_mismatch

    @property
    def model_drives_arm(self) -> bool:
        """The model describes this simulated rig, so it can servo the arm."""
        return self.state.model is not None and self.on_this_rig

    @property
    def upload_mismatch(self) -> str:
        """Why the model of uploaded trials cannot drive this arm ("" when it can)."""
        return "" if self.state.data_source == "simulated" else self._upload_mismatch

    def check_upload_rig(self) -> str:
        """Whether the loaded trial data were recorded on this lab's rig: "" if so, else why not.

        Judged on the data, not on the file's labels: at the recorded joint readings, this rig's
        cameras must see the markers where the file says they were seen (a file downloaded from
        a lab with the same robot and seed passes; any other rig or seed does not).
        """
        t, name = self.state.trials, self.state.data_source
        if t.n_joints != self.n_joints:
            return (f"{name} has {t.n_joints} joints, this lab's {self.robot.name} has {self.n_joints}: "
                    "it was recorded on another arm")
        if t.n_markers != self.scene.n_markers:
            return f"{name} has {t.n_markers} markers, this lab's plate has {self.scene.n_markers}"
        if tuple(t.image_size) != tuple(self.image_size):
            return (f"{name} has {t.image_size[0]}×{t.image_size[1]} images, this lab's cameras "
                    f"{self.image_size[0]}×{self.image_size[1]}")
        idx = np.unique(np.linspace(0, t.n_samples - 1, min(t.n_samples, 12)).astype(int))
        seen = np.stack([t.left[idx], t.right[idx]], axis=1)  # (K, 2, M, 2)
        here = np.stack([self.scene.rig.project(self.scene.markers_world(t.q[k])) for k in idx])
        d = np.linalg.norm(seen - here, axis=-1)
        med = float(np.nanmedian(d)) if np.isfinite(d).any() else float("inf")
        if not med <= UPLOAD_MATCH_PX:
            return (f"{name} was recorded on another rig: at its joint readings this lab's cameras "
                    f"see the markers {med:.0f} px (median) from where the file has them (Reset to "
                    "the robot and seed it came from, or fit it and download the model)")
        return ""

    def _refuse_unreachable(self) -> None:
        """A hand-set target (ghost, picks, workpiece, file) the check found unreachable."""
        why = self.target_tools.refusal()
        if why:
            raise ValueError(f"Start servo refused: {why}")

    def _require_model_for_servo(self) -> None:
        st = self.state
        if st.model is None:
            raise ValueError("no model: press Fit model first")
        if not self.on_this_rig:
            raise ValueError(self._upload_mismatch)

    # --- Trial motions -----------------------------------------------------------------------

    def make_plan(self) -> TrialPlan:
        s = self.state.settings
        r = self.robot
        if s.auto_plan:
            return plan_trials(r.q_reference, r.q_lower, r.q_upper, self.feasible,
                               max_span=s.span, n_steps=s.n_steps)
        return fixed_plan(r.q_reference, r.q_lower, r.q_upper, s.span, s.n_steps)

    def _start_trials(self, plan: TrialPlan | None = None, label: str = "Trial motions") -> None:
        st = self.state
        st.plan = self.make_plan() if plan is None else plan
        self._trial_label = label
        st.clear_results()
        self._trial_rows = []
        self._samples = st.plan.samples()
        # The path: every trial position, with `animate` in-between frames before each.
        self._path: list[tuple[int, np.ndarray, bool]] = []
        q_prev, j_prev = st.q.copy(), -1
        for j, q in self._samples:
            # In-between frames belong to the motion only within it; the moves from one motion
            # to the next (joint -1) are not part of any arc.
            j_mid = j if j == j_prev else -1
            for a in range(1, self.animate + 1):
                self._path.append((j_mid, q_prev + (q - q_prev) * a / (self.animate + 1), False))
            self._path.append((j, q, True))
            q_prev, j_prev = q, j
        for a in range(1, self.animate + 1):  # and back to the reference
            self._path.append((-1, q_prev + (st.plan.reference_q - q_prev) * a / (self.animate + 1), False))
        self._path_index = 0
        self._track_joint = None
        st.phase = Phase.TRIALS
        spans = ", ".join(f"{np.degrees(v):.0f}°" for v in st.plan.spans)
        st.status = f"{label}: joint 1 of {self.n_joints} (spans {spans})"
        self._changed()

    def _trial_step(self) -> None:
        st = self.state
        if self._path_index >= len(self._path):
            self._finish_trials()
            return
        j, q, record = self._path[self._path_index]
        self._path_index += 1
        if j != self._track_joint:
            self._track_joint = j
            if st.trail:
                st.trail_history.append(np.array(st.trail))
            st.trail = []
        frame = self.capture(q)
        st.q = q.copy()
        st.frame = frame
        if record:
            self._trial_rows.append((j, q.copy(), frame.detections.copy()))
        if j >= 0:  # every frame of a motion, in-between ones too: the trail is the arc
            st.trail.append(frame.detections.copy())
        done = len(self._trial_rows)
        st.trial_index = done
        st.progress = 100.0 * self._path_index / max(len(self._path), 1)
        if j >= 0:
            st.status = (f"{self._trial_label}: joint {j + 1} of {self.n_joints}, position {done} of "
                         f"{len(self._samples)}")
        self._changed()

    def _finish_trials(self) -> None:
        st = self.state
        if st.trail:
            st.trail_history.append(np.array(st.trail))
        st.trail = []
        rows = self._trial_rows
        q = np.stack([r[1] for r in rows])
        det = np.stack([r[2] for r in rows])  # (S, 2, M, 2)
        st.trials = TrialData(
            image_size=self.image_size, q=q, joint=np.array([r[0] for r in rows], dtype=int),
            left=det[:, 0], right=det[:, 1], reference_q=st.plan.reference_q.copy(),
            meta={"source": "projkin lab", "robot": self.robot.name,
                  "seed": st.settings.seed, "sigma_px": st.settings.sigma_px})
        if self._planning is not None and self._planning.stage == "probe":
            self._submit_planning()
            return
        st.held_out = self._record_held_out()
        st.q = st.plan.reference_q.copy()
        st.frame = self.capture(st.q)
        st.F = self._fundamental_from_trials()
        st.phase = Phase.TRIALS_DONE
        st.progress = 100.0
        lost = int((~st.trials.visible()).sum())
        st.status = (f"{self._trial_label} done: {st.trials.n_samples} samples, {lost} markers lost; "
                     f"{len(st.held_out[0])} held-out views. Press Fit model")
        if self._planning is not None:
            st.status += f" ({self._planning.summary()})"
            self._planning = None
        self._changed()

    # --- Planned trial motions (app/planner.py: probe, fit, projkin.plan, planned motions) ---

    def _start_planning(self) -> None:
        r = self.robot
        self._planning = PlanningRun()
        self._start_trials(probe_plan(r.q_reference, r.q_lower, r.q_upper, self.feasible),
                           label="Plan trial motions: probe motion")

    def _submit_planning(self) -> None:
        st, run, r = self.state, self._planning, self.robot
        st.q = st.plan.reference_q.copy()
        st.frame = self.capture(st.q)
        run.stage = "fitting"
        run.future = self._pool.submit(fit_and_plan, st.trials, r.q_lower, r.q_upper, st.settings.n_steps,
                                       VISIBILITY_MARGIN_PX, progress=run.set_progress)
        st.phase = Phase.FITTING
        st.progress = 0.0
        st.status = "Plan trial motions: fitting the probe motion…"
        self._changed()

    def _poll_planning(self) -> None:
        st, run = self.state, self._planning
        if not run.future.done():
            stage, frac = run.progress
            new = 100.0 * min(max(frac, 0.0), 1.0)
            if new != st.progress or (stage and stage not in st.status):
                st.progress = new
                st.status = f"Plan trial motions: {stage or 'queued'} ({new:.0f}%)"
                self._changed()
            return
        try:
            run.probe_model, run.design = run.future.result()
        except Exception as e:  # nothing lost: the probe's trials stay, to fit or to run again
            self._planning = None
            st.held_out = self._record_held_out()
            st.phase = Phase.TRIALS_DONE
            st.status = (f"Planning failed: {e}. The probe motion's {st.trials.n_samples} samples are "
                         "kept: press Fit model, or Run trial motions")
            self._changed()
            return
        run.stage = "planned"
        self._start_trials(planned_plan(run.design), label="Planned trial motions")
        st.status += f"; {run.summary()}"

    def _record_held_out(self) -> tuple[np.ndarray, np.ndarray]:
        """Random configurations inside the planned box, to judge the model on data it never saw."""
        st = self.state
        n = st.settings.n_held_out
        lo = st.plan.reference_q + st.plan.intervals[:, 0]
        hi = st.plan.reference_q + st.plan.intervals[:, 1]
        qs, dets = [], []
        for _ in range(200 * max(n, 1)):
            if len(qs) >= n:
                break
            q = self.rng.uniform(lo, hi)
            if not self.feasible(q):
                continue
            f = self.capture(q)
            qs.append(q)
            dets.append(f.detections)
        M = self.scene.n_markers
        if not qs:
            return np.zeros((0, self.n_joints)), np.zeros((0, 2, M, 2))
        return np.stack(qs), np.stack(dets)

    def _fundamental_from_trials(self) -> np.ndarray | None:
        t = self.state.trials
        vis = t.visible()
        try:
            F, _ = fundamental_from_points(t.left[vis], t.right[vis])
        except ValueError:
            return None
        return F

    def _load_trials(self, name: str, content: bytes) -> None:
        st = self.state
        if st.phase in (Phase.TRIALS, Phase.FITTING, Phase.SERVOING):
            raise ValueError(f"cannot load trial data while {st.phase.value}")
        trials = pio.trials_from_bytes(content, name)  # the CLI's loader: same BOM handling and messages
        st.trials = trials
        st.held_out = None
        st.model = None
        st.fit = None
        st.T_world_proj = None
        st.targets = None
        st.plan = None
        st.trail_history = []
        st.data_source = name
        st.phase = Phase.TRIALS_DONE
        st.F = self._fundamental_from_trials()
        st.status = (f"Loaded {name}: {trials.n_samples} samples, {trials.n_joints} joints, "
                     f"{trials.n_markers} markers. Press Fit model")
        self._changed()

    # --- Fit ---------------------------------------------------------------------------------

    def _start_fit(self) -> None:
        st = self.state
        st.phase = Phase.FITTING
        st.progress = 0.0
        st.status = "Fitting the projective model…"
        self._fit_progress = ("start", 0.0)
        self._fit_started = time.perf_counter()
        trials = st.trials

        def progress(stage: str, fraction: float) -> None:
            # Called from the worker thread: a tuple assignment is atomic, the loop reads it.
            self._fit_progress = (str(stage), float(fraction))

        self._fit_future = self._pool.submit(calibrate, trials, progress=progress)
        self._changed()

    def _cancel_fit(self) -> None:
        if self._planning is not None and self._planning.future is not None:
            self._planning.future.cancel()  # as a fit: a running one finishes, its result dropped
        if self._fit_future is not None:
            self._fit_future.cancel()  # a running fit finishes in the background; its result is dropped
            self._fit_future = None

    def _start_metric(self) -> None:
        """Self-calibration (docs/method.md §6) in the worker pool: the loop keeps running."""
        model, trials = self.state.model, self.state.trials
        self.state.metric_md = "*Metric upgrade running…*"
        self._metric_future = self._pool.submit(_metric_with_std, model, trials)
        self._changed()

    def _finish_metric(self) -> None:
        st = self.state
        fut, self._metric_future = self._metric_future, None
        try:
            result, std = fut.result()
        except Exception as e:
            st.metric_md = f"Metric upgrade failed: {e}"
        else:
            truth = ground_truth(self.scene) if self.on_this_rig else None
            st.metric_md = report_markdown(st.model, result, truth=truth, source=st.data_source, std=std)
            st.metric = result
            if self.on_this_rig:
                # Only to draw the recovered robot over the real one: markers at q = 0 and the two
                # camera centres fix the similarity the metric frame is defined up to.
                n = self.robot.n_joints
                src = np.r_[result.markers_at(np.zeros(n)), result.T_world_left[None, :3, 3],
                            result.T_world_right[None, :3, 3]]
                dst = np.r_[self.scene.markers_world(np.zeros(n)), self.scene.rig.centers]
                st.T_world_metric = align_similarity(src, dst)
        self._changed()

    def _poll_fit(self) -> None:
        st = self.state
        if self._planning is not None and self._planning.stage == "fitting":
            self._poll_planning()
            return
        fut = self._fit_future
        if fut is None:
            st.phase = Phase.TRIALS_DONE
            return
        stage, frac = self._fit_progress
        ahead = self._pool.ahead(fut)
        if ahead is not None:
            status = f"Fit queued, {ahead} fit{'s' if ahead != 1 else ''} ahead (one shared worker pool)"
            if status != st.status:
                st.status = status
                self._fit_started = time.perf_counter()  # the fit's own time starts when it runs
                self._changed()
            return
        if not fut.done():
            new = 100.0 * min(max(frac, 0.0), 1.0)
            if new != st.progress or stage not in st.status:
                st.progress = new
                st.status = f"Fitting the projective model: {stage} ({new:.0f}%)"
                self._changed()
            return
        self._fit_future = None
        try:
            model = fut.result()
        except Exception as e:
            st.phase = Phase.TRIALS_DONE
            st.status = f"Fit failed: {e}"
            self._changed()
            return
        self._accept_model(model, time.perf_counter() - self._fit_started)

    def _accept_model(self, model, seconds: float) -> None:
        st = self.state
        st.model = model
        held = self.held_out_errors()
        st.T_world_proj = self._alignment() if self.on_this_rig else None
        st.fit = FitSummary(
            residual_rms_px=float(model.residual_rms_px),
            held_out_median_px=float(np.median(held)) if held.size else float("nan"),
            per_joint=[(r.joint, r.n_positions, r.rms_fixed_px, r.rms_free_px) for r in model.joints],
            n_outliers=int(model.n_outliers),
            warnings=list(model.warnings),
            seconds=seconds,
            aligned=st.T_world_proj is not None,
            lens=getattr(model, "distortion", None) is not None,
        )
        st.F = fundamental_from_cameras(model.P_left, model.P_right)
        st.progress = 100.0
        st.frame = self.capture(st.q)
        held_txt = "n/a" if not held.size else f"{st.fit.held_out_median_px:.2f} px"
        st.status = (f"Model fitted in {seconds:.1f} s: residual {st.fit.residual_rms_px:.3f} px RMS, "
                     f"held-out median {held_txt}. "
                     + ("Press Random target" if self.on_this_rig else
                        f"Download the model (Model ▸ Download): it cannot servo this arm, {self._upload_mismatch}"))
        st.phase = Phase.FITTED  # last: other threads polling the phase see a complete state
        self._changed()

    def held_out_errors(self) -> np.ndarray:
        """Pixel distances between model predictions and detections on the held-out views."""
        st = self.state
        if st.held_out is None or len(st.held_out[0]) == 0 or st.model is None:
            return np.zeros(0)
        q, det = st.held_out
        left, right = predict_images(st.model, q)
        err = np.linalg.norm(np.stack([left, right], axis=1) - det, axis=-1)
        return err[np.isfinite(err)]

    def _alignment(self) -> np.ndarray | None:
        """4×4 from the projective frame to the world, fitted on the trial configurations.

        Only for drawing: the model's marker points H(q) M₀ against the simulator's true marker
        positions. A real rig has no such ground truth; the method never uses it.
        """
        st = self.state
        q = st.trials.q
        X_proj = markers_at(st.model.operators, st.model.markers, q).reshape(-1, 4)
        X_world = np.stack([self.scene.markers_world(qk) for qk in q]).reshape(-1, 3)
        try:
            return align_projective_to_world(X_proj, X_world)
        except ValueError:
            return None

    # --- Targets and servo -------------------------------------------------------------------

    def target_region(self, fraction: float) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi), each (n,): ``fraction`` of every trial motion's interval about the reference
        (the region the model was fitted on), or ±fraction/2 rad about it before any plan."""
        st, r = self.state, self.robot
        if st.plan is not None:
            return (st.plan.reference_q + fraction * st.plan.intervals[:, 0],
                    st.plan.reference_q + fraction * st.plan.intervals[:, 1])
        return r.q_reference - fraction / 2, r.q_reference + fraction / 2

    def random_goal(self, max_tries: int = 500) -> np.ndarray:
        """A reachable goal: inside the region the trial motions covered, all markers visible,
        and far enough (in the images) from where the markers are now to be worth servoing."""
        st = self.state
        lo, hi = self.target_region(0.6)
        now = self.scene.rig.project(self.scene.markers_world(st.q))
        refused: dict[str, int] = {}
        for _ in range(max_tries):
            q = self.rng.uniform(lo, hi)
            why = self.refusal(q)
            if why is None:
                uv = self.scene.rig.project(self.scene.markers_world(q))
                if np.nanmean(np.linalg.norm(uv - now, axis=-1)) >= 25.0:
                    return q
                why = "the markers would move less than 25 px"
            kind = next((label for key, label in _REFUSAL_KINDS if key in why), why)
            refused[kind] = refused.get(kind, 0) + 1
        common = ", ".join(f"{n}× {k}" for k, n in sorted(refused.items(), key=lambda kv: -kv[1])[:3])
        raise ValueError(f"found no reachable goal with all markers visible in {max_tries} tries ({common}); try Reset")

    def set_target(self, goal_q: np.ndarray) -> None:
        """Image targets = the markers detected in views of the arm at ``goal_q`` (teach by
        showing: the arm visits the goal once, the cameras record where the markers are)."""
        st = self.state
        goal_q = self.robot.check_q(goal_q)
        if not self.robot.within_limits(goal_q):
            raise ValueError("goal configuration is outside the joint limits")
        # The servo's own check, with the margin its steps keep: a target it would refuse, or
        # could not keep in view, is refused here, saying why.
        why = self.refusal(goal_q, margin=ServoConfig().image_margin_px)
        if why is not None:
            raise ValueError(f"target refused: {why}")
        frame = self.capture(goal_q)
        if not np.isfinite(frame.detections).all():
            lost = int((~np.isfinite(frame.detections).all(-1)).sum())
            raise ValueError(f"{lost} target markers are not visible at that goal configuration")
        st.goal_q = goal_q.copy()
        st.targets = frame.detections.copy()
        self.target_tools.forget()
        st.log = ServoLog()
        st.race = {}
        st.view_index = None
        st.phase = Phase.FITTED
        err = np.linalg.norm(st.frame.detections - st.targets, axis=-1)
        st.status = f"Target set: image error {np.nanmean(err):.1f} px. Press Start servo"
        self._changed()

    def _start_servo(self, method: str | None = None) -> None:
        st = self.state
        s = st.settings if method is None else replace(st.settings, method=method)
        if method is None:
            self._race_queue = []  # a single run ends any race
        self._servo = self._make_controller(s, st.targets[0], st.targets[1])
        self._servo_times = self.camera is not None and takes_times(self._servo)
        if self.worker is not None:  # it steps in the lab's worker process (app.lab_worker)
            self._servo = self.worker.controller(self._servo)
        if st.start_q is None or method is None or method == SERVO_METHODS[0]:
            st.start_q = st.q.copy()
        self._reset_plant()  # the arm at rest where the run starts, no command in flight
        st.log = ServoLog(method=s.method, real_camera=self.camera is not None)
        st.view_index = None
        st.phase = Phase.SERVOING
        st.status = f"Servoing ({s.method})…"
        self._next_servo_t = 0.0  # the first period at once
        self._changed()

    def _paced_servo(self, now: float) -> None:
        """Servo periods due by ``now``: one per ``dt / speed`` of wall-clock time when paced."""
        factor = playback_factor(self.state.settings.playback) if self.paced else None
        if factor is None:
            self._servo_step()
            return
        period = self.state.settings.dt / factor
        # Every period a display frame can show, at most MAX_FRAME_S of them: a loop that falls
        # behind (a crowded server) slows the servo down rather than run periods nobody sees.
        max_steps = int(np.clip(round(MAX_FRAME_S / period), 1, MAX_SERVO_STEPS_PER_TICK))
        # A late period is caught up (the next one is due at once: one more update, so every
        # period is still shown) while the loop is at most MAX_LAG_S behind; beyond that the
        # servo restarts its clock rather than run a long catch-up.
        if self._next_servo_t == 0.0 or now - self._next_servo_t > max(MAX_LAG_S, max_steps * period):
            self._next_servo_t = now  # first period, or the loop fell far behind
        steps = 0
        while (self.state.phase == Phase.SERVOING and now >= self._next_servo_t
               and steps < max_steps):
            self._servo_step()
            self._next_servo_t += period
            steps += 1

    def servo_due(self, now: float) -> bool:
        """A servo period is due by ``now`` (always, unpaced): between periods of a paced servo
        the loop has nothing to do for this lab."""
        if self.state.phase != Phase.SERVOING:
            return False
        if not self.paced or playback_factor(self.state.settings.playback) is None:
            return True
        return self._next_servo_t == 0.0 or now >= self._next_servo_t

    def next_servo_time(self) -> float | None:
        """When the next period of a paced servo is due (``time.perf_counter()``), else None: the
        loop sleeps until then rather than a whole loop period (a late period is a slower plant)."""
        if self.state.phase != Phase.SERVOING or not self.paced:
            return None
        if playback_factor(self.state.settings.playback) is None:
            return 0.0  # as fast as possible: always due
        return self._next_servo_t

    def _servo_ended(self) -> None:
        """After a run stopped (converged, gave up, safe stop): the race's next method, if any."""
        st = self.state
        if not self._race_queue:
            return
        st.race[st.log.method] = st.log
        if len(self._race_queue) == 1:
            self._race_queue = []
            st.status = race_summary(st.race) + " Race done"
            st.phase = Phase.CONVERGED if all(_converged(l) for l in st.race.values()) else Phase.FITTED
            self._changed()
            return
        self._race_queue.pop(0)
        st.q = st.start_q.copy()
        st.frame = self.capture(st.q)
        self._start_servo(self._race_queue[0])
        n_done = len(st.race)
        st.status = (f"Race: method {n_done + 1} of {n_done + len(self._race_queue)} "
                     f"({self._race_queue[0]}) from the same start…")

    def _start_race(self) -> None:
        st = self.state
        self._require_model_for_servo()
        if st.targets is None:
            raise ValueError("no target: press Random target (or set a goal configuration)")
        if st.phase == Phase.SERVOING:
            raise ValueError("stop the servo before starting a race")
        self._refuse_unreachable()
        if st.start_q is not None and st.log.iterations:
            st.q = st.start_q.copy()  # the race starts where the last run started
        st.start_q = st.q.copy()
        st.race = {}
        self._race_queue = list(SERVO_METHODS)
        self._start_servo(self._race_queue[0])
        st.status = f"Race: method 1 of {len(SERVO_METHODS)} ({SERVO_METHODS[0]}) from the same start…"

    def _back_to_start(self) -> None:
        st = self.state
        if st.phase == Phase.SERVOING:
            raise ValueError("stop the servo first: Back to start moves the arm")
        if st.start_q is None:
            raise ValueError("no servo run yet: Back to start returns to where the last run started")
        st.q = st.start_q.copy()
        st.frame = self.capture(st.q)
        st.view_index = None
        st.phase = Phase.FITTED
        err = np.linalg.norm(st.frame.detections - st.targets, axis=-1) if st.targets is not None else None
        err_txt = "" if err is None else f", image error {np.nanmean(err):.1f} px"
        st.status = f"Back at the start of the last run{err_txt}. Press Start servo or Race all methods"
        self._changed()

    def _scrub(self, index) -> None:
        """Show servo period ``index`` of the last run (arm, images, trails, plots), or live."""
        st = self.state
        if st.phase == Phase.SERVOING:
            raise ValueError("the timeline replays a finished run: stop the servo first")
        n = st.log.iterations
        if index is None or n == 0:
            st.view_index = None
        else:
            k = int(index)
            if not 0 <= k < n:
                raise ValueError(f"timeline: period {k} is outside 0..{n - 1}")
            st.view_index = k
        q = st.q if st.view_index is None else st.log.q[st.view_index]
        st.frame = self.capture(q)  # re-rendered at that period's configuration
        self._changed()

    def shown_q(self) -> np.ndarray:
        """The configuration on screen: the scrubbed period's, else the live one."""
        st = self.state
        if st.view_index is not None and st.view_index < st.log.iterations:
            return st.log.q[st.view_index]
        return st.q

    def _make_controller(self, s: LabSettings, target_left: np.ndarray, target_right: np.ndarray):
        """The chosen servo method; every one answers step(q, left, right) -> ServoCommand."""
        cfg = self.target_tools.servo_config(_servo_config(s, self.robot.q_lower, self.robot.q_upper))
        if s.method == "projkin (model)":
            return Servo(self.state.model, target_left, target_right, cfg)
        if s.method == "projkin (eq 25)":
            return Servo(self.state.model, target_left, target_right, replace(cfg, law="jacobian"))
        common = dict(dt=s.dt, max_qdot=cfg.max_qdot, tol_px=cfg.tol_px, q_lower=cfg.q_lower, q_upper=cfg.q_upper)
        if s.method == "calibrated IBVS":
            return CalibratedIBVS.from_scene(self.scene, target_left, target_right, IBVSConfig(**common))
        return BroydenUVS(self.robot.n_joints, target_left, target_right,
                          BroydenConfig(gain=s.gain, lam=s.lam, lam_0=s.lam_0, lam_inf=cfg.lam_inf, **common))

    # --- The plant: the arm's joint controller, seen through the cameras ----------------------

    def _reset_plant(self) -> None:
        """The arm at rest at the current configuration, no command in flight, the clock at 0."""
        n = self.robot.n_joints
        latency = 0 if self.camera is None else self.camera.latency_periods
        self._in_flight: deque = deque(np.zeros(n) for _ in range(latency))
        self._motion = (self.state.q.copy(), np.zeros(n))  # the last period's start and velocity
        self._servo_clock = 0.0  # the joint reading's time (s)

    def _exposure(self) -> np.ndarray | None:
        """(S, n) configurations the arm passed through while the real camera's shutter was open
        (the end of the last period's motion), or None: a sharp image at the reading."""
        if self.camera is None:
            return None
        q0, v = self._motion
        if not np.any(v):
            return None
        offsets = self.camera.exposure_offsets(self.state.settings.dt)
        return np.clip(q0 + offsets[:, None] * v, self.robot.q_lower, self.robot.q_upper)

    def image_times(self) -> tuple[float, float] | tuple[()]:
        """``(t, t_image)`` of this period for the servo: the joint reading's time and the images'
        (mid-exposure); ``()`` without the real camera or for a servo whose step takes no times."""
        if self.camera is None or not self._servo_times:
            return ()
        dt = self.state.settings.dt
        t = self._servo_clock
        return t, t - dt + float(self.camera.exposure_offsets(dt).mean())

    def _integrate(self, qdot: np.ndarray) -> None:
        """One servo period of the robot's joint controller: the velocity command integrated
        (the real camera's: the command of ``latency_periods`` periods ago)."""
        st, dt = self.state, self.state.settings.dt
        if self.camera is None:
            st.q = np.clip(st.q + qdot * dt, self.robot.q_lower, self.robot.q_upper)
            return
        self._in_flight.append(np.array(qdot, float))
        v = self._in_flight.popleft()
        self._motion = (st.q.copy(), v)
        st.q = np.clip(st.q + v * dt, self.robot.q_lower, self.robot.q_upper)
        self._servo_clock += dt

    def _servo_step(self) -> None:
        st = self.state
        s = st.settings
        self._captured_cmd = None
        times = self.image_times()
        frame = self.capture(st.q, step=True, exposure=self._exposure(), times=times)
        st.frame = frame
        cmd = self._captured_cmd  # stepped in the worker with the capture, else here
        if cmd is None:
            cmd = self._servo.step(st.q, frame.detections[0], frame.detections[1],
                                   **dict(zip(("t", "t_image"), times)))
        qdot = np.asarray(cmd.qdot, float)
        truth = self.true_images(st.q, lens=True)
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
            settled = str(cmd.reason)[len("converged"):] if str(cmd.reason).startswith("converged (") else ""
            st.status = f"Servo: {cmd.error_px:.2f} px after {it} iterations{settled}. Converged"
            self._changed()
            self._servo_ended()
            return
        moving_on = any(w in str(cmd.reason) for w in ("probing", "settling"))  # a zero step that goes on
        if not np.any(qdot) and not moving_on:  # a safe stop: markers lost, jump, ...
            st.phase = Phase.FITTED
            st.status = f"Servo stopped after {it} iterations: {cmd.reason}"
            self._changed()
            self._servo_ended()
            return
        if it >= s.max_iterations:
            st.phase = Phase.FITTED
            why = "" if str(cmd.reason) in ("servoing", "") else f" ({cmd.reason})"
            st.status = (f"Servo gave up after {it} periods (Max servo periods) still {cmd.error_px:.2f} px "
                         f"from the target{why}")
            self._changed()
            self._servo_ended()
            return
        # Integrate the velocity command over one servo period (the robot's joint controller).
        self._integrate(qdot)
        st.status = f"Servoing: iteration {it}, image error {cmd.error_px:.2f} px, cond(J) {cmd.cond:.0f}"
        if str(cmd.reason).startswith("settling"):
            st.status += f", {cmd.reason}"
        if self.camera is not None:
            st.status += "; camera: " + camera_period(st.log, it - 1)
        self._changed()

    def camera_readout(self) -> str:
        """Markdown: what the real camera does and did to the servo (the period on screen and
        the run so far); "" without the real camera."""
        cam = self.camera
        if cam is None:
            return ""
        dt = self.state.settings.dt
        lag_ms = 1e3 * (dt - float(cam.exposure_offsets(dt).mean()))
        du, dv = cam.principal_offset
        text = (f"**Real camera** — lens k1 {cam.k1:g}, k2 {cam.k2:g}, principal points ({du:+g}, {dv:+g}) px "
                f"off centre, sensor noise σ {cam.noise:g}, vignetting {100 * cam.vignetting:.0f} %. Servo images "
                f"exposed over the last {100 * cam.exposure:.0f} % of each period (motion blur; stamped "
                f"mid-exposure, {lag_ms:.0f} ms before the joint reading); commands act {cam.latency_periods} "
                f"period{'s' if cam.latency_periods != 1 else ''} late.")
        log = self.state.log
        if log.iterations and len(log.lost) == log.iterations:
            k = log.iterations - 1 if self.state.view_index is None else min(self.state.view_index, log.iterations - 1)
            run = camera_summary(log)
            text += (f"\n\nPeriod {k + 1}: {camera_period(log, k)}. Run so far: {run['markers_lost']} marker(s) "
                     f"lost in {run['periods_with_losses']} period(s), {run['bridged']} bridged by the model.")
        return text

    # --- Results out -------------------------------------------------------------------------

    def model_json(self) -> bytes:
        if self.state.model is None:
            raise ValueError("no model yet: press Fit model first")
        return (pio.dumps(pio.model_to_json(self.state.model)) + "\n").encode()

    def trials_json(self) -> bytes:
        if self.state.trials is None:
            raise ValueError("no trial data yet: press Run trial motions first")
        return (pio.dumps(pio.trials_to_json(self.state.trials)) + "\n").encode()

    def servo_log_csv(self) -> bytes:
        if not self.state.log.iterations:
            raise ValueError("no servo log yet: press Start servo first")
        return self.state.log.to_csv().encode()

    def report(self) -> dict:
        """The headless report (also downloadable from the GUI)."""
        st = self.state
        fit = st.fit
        return {
            "note": "joint indices in this file are 0-based (the GUI numbers joints from 1)",
            "robot": st.settings.robot,
            "seed": st.settings.seed,
            "sigma_px": st.settings.sigma_px,
            "real_camera": self.camera is not None,
            "camera": None if self.camera is None else asdict(self.camera),
            "calibration": None if fit is None else {
                "residual_rms_px": fit.residual_rms_px,
                "held_out_median_px": fit.held_out_median_px,
                "n_outliers": fit.n_outliers,
                "seconds": fit.seconds,
                "spans_rad": None if st.plan is None else [float(v) for v in st.plan.spans],
                "per_joint": [
                    {"joint": j, "positions": n, "rms_fixed_px": f, "rms_free_px": r}
                    for j, n, f, r in fit.per_joint
                ],
                "warnings": fit.warnings,
                "lens": fit.lens,
            },
            "servo": {
                "converged": st.phase == Phase.CONVERGED,
                "iterations": st.log.iterations,
                "final_error_px": st.log.error_px[-1] if st.log.error_px else None,
                "periods_to_px": {f"{t:g}": periods_to(st.log, t) for t in RACE_THRESHOLDS_PX},
                "camera": camera_summary(st.log),
                "method": st.settings.method,
                "gain": st.settings.gain,
                "lam": st.settings.lam,
                "goal_q": None if st.goal_q is None else [float(v) for v in st.goal_q],
                "final_q": [float(v) for v in st.q],
            },
            "race": race_rows(st.race) if st.race else None,
            "status": st.status,
        }

    def report_json(self) -> bytes:
        return (json.dumps(self.report(), indent=2, default=float) + "\n").encode()

    # --- Helpers for the GUI -----------------------------------------------------------------

    def notify(self, client_id: int | None, title: str, body: str) -> None:
        self._notices.append((client_id, title, body))

    def pop_downloads(self) -> list[tuple[int | None, str, bytes]]:
        out, self._downloads = self._downloads, []
        return out

    def pop_notices(self) -> list[tuple[int | None, str, str]]:
        out, self._notices = self._notices, []
        return out

    def _changed(self) -> None:
        self.state.version += 1

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()
            self.worker = None
        if getattr(self, "renderer", None) is not None:
            on_gl_thread(self.renderer.close)
        self._cancel_fit()
        if self._metric_future is not None:
            self._metric_future.cancel()
        if self._own_pool:
            self._pool.shutdown()


def _metric_with_std(model, trials):
    """Self-calibration and its standard deviations from the fit's covariance (in the pool)."""
    return self_calibrate(model, trials), safe_metric_std(model)


def _servo_config(s: LabSettings, q_lower: np.ndarray, q_upper: np.ndarray) -> ServoConfig:
    """ServoConfig from the lab's settings and the arm's joint limits."""
    return ServoConfig(gain=s.gain, lam=s.lam, lam_0=s.lam_0, lam_inf=min(2.5, s.lam_0), dt=s.dt,
                       q_lower=q_lower, q_upper=q_upper)


def check_upload_size(name: str, n_bytes: int) -> None:
    """Raise ValueError naming the file when it is over :data:`MAX_UPLOAD_BYTES`."""
    if n_bytes > MAX_UPLOAD_BYTES:
        raise ValueError(f"{name}: {n_bytes / 2**20:.1f} MB is over the lab's upload limit of "
                         f"{MAX_UPLOAD_BYTES / 2**20:.0f} MB")


def _converged(log: ServoLog) -> bool:
    return log.converged


def periods_to(log: ServoLog, threshold_px: float) -> int | None:
    """First servo period (1-based count) whose image error is at or below the threshold."""
    for k, e in enumerate(log.error_px):
        if e <= threshold_px:
            return k + 1
    return None


def joint_path_length(log: ServoLog) -> float:
    """Σ‖q(k+1) − q(k)‖ over the run (rad; metres count as they are for prismatic joints)."""
    if len(log.q) < 2:
        return 0.0
    Q = np.stack(log.q)
    return float(np.linalg.norm(np.diff(Q, axis=0), axis=1).sum())


def race_rows(race: dict) -> list[dict]:
    """One row per method: periods to each threshold, final error, joint path length."""
    rows = []
    for method, log in race.items():
        rows.append({
            "method": method,
            "periods_to_px": {f"{t:g}": periods_to(log, t) for t in RACE_THRESHOLDS_PX},
            "final_error_px": log.error_px[-1] if log.error_px else None,
            "joint_path": joint_path_length(log),
            "periods": log.iterations,
            "converged": log.converged,
            "end": log.reason[-1] if log.reason else "",
        })
    return rows


def race_summary(race: dict) -> str:
    """One sentence for the status line."""
    parts = []
    for r in race_rows(race):
        p = r["periods_to_px"][f"{RACE_THRESHOLDS_PX[0]:g}"]
        parts.append(f"{r['method']} {'–' if p is None else p}")
    return f"Race from one start, periods to {RACE_THRESHOLDS_PX[0]:g} px: " + ", ".join(parts) + "."


def camera_period(log: ServoLog, k: int) -> str:
    """What the camera did to servo period ``k`` (0-based), in words: markers lost, bridged,
    and the image-speed limit in force (learned from markers lost at speed)."""
    lost, bridged = log.lost[k], log.bridged[k]
    text = f"{lost} marker{'s' if lost != 1 else ''} lost, {bridged} bridged"
    limit = log.image_speed_px[k]
    if np.isfinite(limit):
        text += f", image speed limited to {limit:.0f} px per period (markers lost at speed)"
    return text


def camera_summary(log: ServoLog) -> dict:
    """What the camera did over a run: markers lost and bridged in all, the periods with losses,
    the image-speed limit at the end (None: never limited) and the period it was first learned."""
    limits = np.asarray(log.image_speed_px, float)
    limited = np.flatnonzero(np.isfinite(limits))
    return {
        "markers_lost": int(sum(log.lost)),
        "periods_with_losses": int(sum(1 for v in log.lost if v)),
        "bridged": int(sum(log.bridged)),
        "image_speed_px": float(limits[limited[-1]]) if limited.size else None,
        "image_speed_first_period": int(limited[0]) + 1 if limited.size else None,
    }


def first_motion(log: ServoLog) -> tuple[int | None, int | None]:
    """(the first period whose command moves, the first period whose joint reading differs
    from the run's start), 1-based: one apart on an ideal plant, more with command latency."""
    cmd = next((k + 1 for k, v in enumerate(log.qdot) if np.any(v)), None)
    moved = next((k + 1 for k, q in enumerate(log.q) if k and np.any(q != log.q[0])), None)
    return cmd, moved


def blur_lag(lab: Lab, log: ServoLog) -> dict | None:
    """How far behind the joint reading a run's images showed the arm, in its fastest period:
    the markers' image motion since the last reading (px, simulator truth), and the median
    distance of the detections from the true images at the reading and at mid-exposure
    (``q`` interpolated between the two readings, as the lab's plant moves at constant velocity
    through a period). None before two periods, or with no marker seen while moving."""
    if log.iterations < 2 or lab.camera is None:
        return None
    truth = [lab.true_images(q, lens=True) for q in log.q]
    speed = [float(np.nanmax(np.linalg.norm(truth[k] - truth[k - 1], axis=-1)))
             if np.isfinite(truth[k] - truth[k - 1]).any() else 0.0 for k in range(1, log.iterations)]
    k = 1 + int(np.argmax(speed))
    if speed[k - 1] <= 0.0:
        return None
    mid = 1.0 - 0.5 * lab.camera.exposure  # the exposure's middle, as a fraction of the period
    q_mid = log.q[k - 1] + mid * (log.q[k] - log.q[k - 1])
    det = log.detections[k]
    d_read = np.linalg.norm(det - truth[k], axis=-1)
    d_mid = np.linalg.norm(det - lab.true_images(q_mid, lens=True), axis=-1)
    ok = np.isfinite(d_read) & np.isfinite(d_mid)
    if not ok.any():
        return None
    return {"period": k + 1, "speed_px": speed[k - 1], "from_reading_px": float(np.median(d_read[ok])),
            "from_mid_exposure_px": float(np.median(d_mid[ok]))}
