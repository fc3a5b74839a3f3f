"""The lab's camera pipeline: render both cameras (realistic or flat, here or in the lab's worker
process; through the real camera's lens, blurred while the arm moves) and detect the markers.

Every GL call of every lab's realistic renderer runs on one thread (:data:`GL_THREAD`); the
rendering level of a live lab follows its frame-time budget (:class:`app.render_policy.RenderPolicy`).
"""

from __future__ import annotations

import concurrent.futures
import threading
import time
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from app.lab_state import Frame
from app.lab_worker import RemoteController
from app.render import CameraView, RenderConfig, lens_warp, render_exposure_view, render_view
from app.render_policy import LEVELS, REDUCED_SCALE, RenderPolicy
from projkin.geometry.kinematics import predict_images  # lens included: windows land on the markers
from projkin.sim.real_camera import project as lens_project
from projkin.sim.render import make_renderer
from projkin.sim.render.marker_noise import MarkerNoise, calibrate_marker_noise
from projkin.sim.trials import random_configurations
from projkin.vision.blobs import detect_markers, local_threshold
from projkin.vision.discs import detect_discs

if TYPE_CHECKING:
    from app.lab.engine import Lab

#: Every GL call of every lab's realistic renderer runs on this one thread: a GL context is
#: current in one thread at a time (EGL refuses a second, EGL_BAD_ACCESS), while the loop steps
#: labs on a pool of threads; and the CPU rasteriser spreads one render over the cores itself.
GL_THREAD = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="gl")


def on_gl_thread(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` on :data:`GL_THREAD` (at once when called there); its result."""
    if threading.current_thread().name.startswith("gl_"):
        return fn(*args, **kwargs)
    return GL_THREAD.submit(fn, *args, **kwargs).result()


def _render_pair(renderer, q: np.ndarray, views) -> list[np.ndarray]:
    """Both views' images (the renderer makes its own GL context current, also when it frees
    buffers it outgrew)."""
    return [renderer.render(q, v, with_depth=False)[0] for v in views]


def _render_exposure_pair(renderer, qs: np.ndarray, views) -> list[np.ndarray]:
    """Both views' motion-blurred images: the renders at configurations ``qs (S, n)`` averaged."""
    return [renderer.render_exposure(qs, v) for v in views]


class CameraPipeline:
    """Renderer, rendering level and capture of one lab.

    The renderer's settings are the lab's (``Lab.renderer_kind``, ``render_samples``,
    ``render_background_scale``, ``render_budget_s``, ``worker``: class attributes a lab or a
    test may override), read at each capture.

    Attributes:
        renderer: the renderer of the camera images (``projkin.sim.render.make_renderer``).
        captured_cmd: the servo command of the last ``capture(step=True)`` that stepped the
            controller in the worker process with the capture, else None.
    """

    def __init__(self, lab: Lab) -> None:
        self.lab = lab
        self.renderer: Any = None  # a FlatRenderer or RealisticRenderer, made by make_renderer
        self.captured_cmd: Any = None  # the worker's servo command stepped with the capture
        self._renderer_built: tuple | None = None
        self._render_policy: RenderPolicy | None = None
        self._small_views: tuple[CameraView, ...] | None = None
        self._marker_noise: MarkerNoise | None = None

    def predict(self, q: np.ndarray) -> np.ndarray:
        """(2, M, 2) the model's predicted marker images at q (NaN without a model)."""
        lab = self.lab
        M = lab.scene.n_markers
        if lab.state.model is None or not lab.on_this_rig:
            return np.full((2, M, 2), np.nan)
        left, right = predict_images(lab.state.model, np.asarray(q, float))
        return np.stack([left, right])

    def _renderer_key(self) -> tuple:
        lab = self.lab
        return lab.renderer_kind, lab.render_samples, lab.render_background_scale

    def make_renderer(self) -> None:
        """(Re)make the renderer for the lab's scene and settings (the old one closed)."""
        lab = self.lab
        old = self.renderer
        if old is not None:
            on_gl_thread(old.close)
        # Its own noise generator: targets and plans (lab.rng) stay those of the flat renderer.
        effects = None if lab.camera is None else lab.camera.effects()  # lens, noise, vignetting
        self.renderer = on_gl_thread(
            make_renderer,
            lab.scene,
            lab.renderer_kind,
            effects=effects,
            rng=np.random.default_rng([lab.state.settings.seed, 7]),
            notice=lambda m: lab.notify(None, "Renderer", m),
            samples=lab.render_samples,
            background_scale=lab.render_background_scale,
        )
        self._renderer_built = self._renderer_key()
        self._render_policy = None
        self._small_views = None
        self._marker_noise = None

    def views_changed(self) -> None:
        """A camera of the lab moved (``Lab.views`` replaced): the reduced views follow."""
        self._small_views = None

    def _detect_realistic(self, image: np.ndarray, windows: np.ndarray) -> np.ndarray:
        """(M, 2) perspective-corrected disc centres in one realistic image, searched at
        ``windows (M, 2)`` with a threshold from the image around them (docs/method.md §7)."""
        detector = self.lab.detector
        threshold = local_threshold(image, windows, detector.window_px) or detector.threshold
        return detect_discs(image, windows, replace(detector, threshold=threshold))

    @property
    def marker_noise(self) -> MarkerNoise | None:
        """The detector's own noise on the realistic images (measured once per renderer, at the
        reference and two other configurations), None on flat images, whose disc centroids are
        the drawn centres to ~0.01 px (σ is then the drawn displacement itself)."""
        if self.renderer is None or self.renderer.name != "realistic" or not hasattr(self.renderer, "jitter_px"):
            return None  # flat, or a stand-in renderer that cannot displace its markers
        if self._marker_noise is None:
            lab = self.lab
            try:
                others = random_configurations(lab.scene, 2, max_offset=0.3, rng=np.random.default_rng(0))
            except RuntimeError:  # an arm whose markers leave the images around its reference
                others = np.empty((0, lab.n_joints))
            qs = np.vstack([lab.robot.q_reference, others])
            lens = lab.camera is not None
            self._marker_noise = on_gl_thread(
                calibrate_marker_noise,
                self.renderer,
                lab.views,
                qs,
                lambda q: self.true_images(q, lens),
                lambda image, _c, true: self._detect_realistic(image, true),
            )
        return self._marker_noise

    def _policy(self) -> RenderPolicy | None:
        """The rendering level's policy of a live lab on the realistic renderer, else None."""
        budget = self.lab.render_budget_s
        if budget is None or self.renderer.name != "realistic":
            return None
        if self._render_policy is None or self._render_policy.budget_s != budget:
            self._render_policy = RenderPolicy(budget)
        return self._render_policy

    @property
    def render_notice(self) -> str:
        """Why the lab's images are not full realistic ones now, or why their markers' noise is
        not σ ("" when neither)."""
        policy = self._render_policy if self.renderer.name == "realistic" else None
        notices = [] if policy is None or self.lab.render_budget_s is None else [policy.notice]
        noise = self._marker_noise if self.renderer.name == "realistic" else None
        if noise is not None:
            notices.append(noise.notice(self.lab.state.settings.sigma_px))
        return "; ".join(n for n in notices if n)

    @property
    def effective_sigma_px(self) -> float:
        """The markers' image noise (per coordinate) the detector finds: σ, or the realistic
        images' floor when σ is below it."""
        sigma = float(self.lab.state.settings.sigma_px)
        noise = self.marker_noise
        return sigma if noise is None else noise.effective_px(sigma)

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
            for v in self.lab.views:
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
        lab = self.lab
        if lens and lab.camera is not None:
            return lens_project(lab.scene, np.asarray(q, float), lab.camera.k1, lab.camera.k2)
        return lab.scene.rig.project(lab.scene.markers_world(np.asarray(q, float)))

    def _flat_exposure(self, q: np.ndarray, exposure: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The real camera's flat images' input: per camera and sub-frame (the reading alone when
        the image is sharp), the markers (2, S, M, 3) and the arm's polyline (2, S, K, 3) moved
        to where the pinhole flat renderer draws them through the lens (`app.render.lens_warp`)."""
        lab = self.lab
        qs = np.asarray(q, float)[None] if exposure is None else np.asarray(exposure, float)
        X = np.stack([lab.scene.markers_world(qk) for qk in qs])
        arm = np.stack([lab.arm_polyline(qk) for qk in qs])
        assert lab.camera is not None  # the real camera's images
        k1, k2 = lab.camera.k1, lab.camera.k2
        return (
            np.stack([lens_warp(v, X, k1, k2) for v in lab.views]),
            np.stack([lens_warp(v, arm, k1, k2) for v in lab.views]),
        )

    def _flat_config(self) -> RenderConfig:
        """The flat images' look: the real camera's sensor noise when it is on."""
        lab = self.lab
        if lab.camera is None:
            return lab.render_config
        return replace(lab.render_config, sensor_noise=lab.camera.noise)

    def capture(
        self,
        q: np.ndarray,
        *,
        windows: np.ndarray | None = None,
        step: bool = False,
        exposure: np.ndarray | None = None,
        times: tuple = (),
    ) -> Frame:
        """Render both cameras at q and detect the markers.

        With ``step``, a servo controller running in the same worker process as the flat images
        steps there on this capture's detections (one round trip per servo period): its command
        is left in :attr:`captured_cmd` (None when it did not step there); ``times``
        (``(t, t_image)`` or ``()``) go to its step.

        ``exposure`` (S, n): the configurations the arm passed through while the shutter was
        open (the real camera in motion); the images are their renders averaged (motion blur),
        the joint reading is still ``q``.

        Search windows are centred on ``windows`` when given, else on the model's prediction
        once a model exists (docs/method.md §7), else on the simulator's projection. The last stands in
        for the operator (or the blob tracker) that labels the markers on a real rig before any
        model exists; the measurement itself is always the centroid detected in the image.
        """
        lab = self.lab
        q = np.asarray(q, dtype=float)
        X = lab.scene.markers_world(q)
        if self._renderer_key() != self._renderer_built:  # the View option changed
            self.make_renderer()
        policy = self._policy()
        level = policy.level if policy is not None else 0
        realistic = self.renderer.name == "realistic" and LEVELS[level] != "flat"
        lens = lab.camera is not None  # the images show the real camera's lens (both renderers)
        blurred = exposure is not None and len(exposure) > 1
        t0 = time.perf_counter()
        if realistic:
            views = lab.views if level == 0 else self._reduced_views()
            noise = self.marker_noise
            if noise is not None:  # σ in the cameras' pixels; the smaller level's are REDUCED_SCALE of them
                scale = 1.0 if level == 0 else REDUCED_SCALE
                self.renderer.jitter_px = noise.jitter_px(lab.state.settings.sigma_px) * scale
            if blurred:
                images = on_gl_thread(_render_exposure_pair, self.renderer, np.asarray(exposure, float), views)
            else:
                images = on_gl_thread(_render_pair, self.renderer, q, views)
            if level:  # back to the cameras' size: detector and overlays work in their pixels
                W, H = lab.image_size
                images = [cv2.resize(im, (W, H), interpolation=cv2.INTER_LINEAR) for im in images]
            images = np.stack(images)
        elif lab.worker is None and lab.camera is not None:
            Xs, arms = self._flat_exposure(q, exposure)
            images = np.stack(
                [
                    render_exposure_view(
                        v,
                        Xs[c],
                        arms[c],
                        config=self._flat_config(),
                        jitter_px=lab.state.settings.sigma_px,
                        rng=lab.rng,
                    )
                    for c, v in enumerate(lab.views)
                ]
            )
        elif lab.worker is None:
            arm = lab.arm_polyline(q)
            images = np.stack(
                [
                    render_view(
                        v,
                        X,
                        arm_points_world=arm,
                        config=self._flat_config(),
                        jitter_px=lab.state.settings.sigma_px,
                        rng=lab.rng,
                    )
                    for v in lab.views
                ]
            )
        if policy is not None:
            notice = policy.observe(time.perf_counter() - t0, time.perf_counter())
            if notice:
                lab.notify(None, "Camera images", notice)
                lab.changed()
        predictions = self.predict(q)
        if windows is None:
            # A bumped camera's markers are off the model's prediction: the tracker's stand-in
            # finds them, as before a model (the predictions are drawn, not searched at).
            windows = predictions if lab.bumps.moved is None else np.full_like(predictions, np.nan)
            if not np.isfinite(windows).all():
                windows = np.where(np.isfinite(windows), windows, self.true_images(q, lens))
        if not realistic and lab.worker is not None:
            # Flat images drawn and searched in a worker process (app.lab_worker): they stay
            # there, for the display images (Frame.images copies them out when read).
            controller = lab.servo.controller
            remote = step and isinstance(controller, RemoteController) and controller.worker is lab.worker
            if lab.camera is not None:  # per camera, through the lens; the sub-frames averaged there
                Xw, arm = self._flat_exposure(q, exposure)
            else:
                Xw, arm = X, lab.arm_polyline(q)
            detections, images, self.captured_cmd = lab.worker.capture(
                lab.views,
                self._flat_config(),
                lab.detector,
                lab.state.settings.seed,
                Xw,
                arm,
                lab.state.settings.sigma_px,
                np.asarray(windows, float),
                step_q=q if remote else None,
                step_times=times,
            )
            return Frame(q=q.copy(), images=images, detections=detections, predictions=predictions, markers_world=X)
        if realistic:  # shaded discs: perspective-corrected centres (one plate, docs/method.md §7)
            detections = np.stack([self._detect_realistic(images[c], windows[c]) for c in range(2)])
        else:
            detections = np.stack([detect_markers(images[c], windows[c], lab.detector) for c in range(2)])
        return Frame(q=q.copy(), images=images, detections=detections, predictions=predictions, markers_world=X)

    def capture_extra(self, frame: Frame) -> None:
        """The cameras after the first two (``Lab.extra_views``) at ``frame.q``: their images,
        detections and the model's predictions into the frame. Drawn here on the renderer's full
        level (one more view), their noise from their own generator (the pair's stays the same)."""
        lab = self.lab
        views = lab.extra_views
        if not views:
            return
        q = frame.q
        predictions = lab.predict_extra(q)
        truth = lab.extra_true_images(q)
        # Search at the prediction, else (before a model, or a camera that moved) at the truth:
        # the tracker's stand-in, as for the pair.
        windows = np.where(np.isfinite(predictions), predictions, truth) if lab.bumps.moved is None else truth
        sigma = lab.state.settings.sigma_px
        if self.renderer.name == "realistic":
            noise = self.marker_noise
            if noise is not None:
                self.renderer.jitter_px = noise.jitter_px(sigma)
            images = np.stack(on_gl_thread(_render_pair, self.renderer, q, views))
            detections = np.stack([self._detect_realistic(images[e], windows[e]) for e in range(len(views))])
        else:
            arm = lab.arm_polyline(q)
            images = np.stack(
                [
                    render_view(
                        v,
                        frame.markers_world,
                        arm_points_world=arm,
                        config=lab.render_config,
                        jitter_px=sigma,
                        rng=lab.extra_rng,
                    )
                    for v in views
                ]
            )
            detections = np.stack([detect_markers(images[e], windows[e], lab.detector) for e in range(len(views))])
        frame.extra_images, frame.extra_detections, frame.extra_predictions = images, detections, predictions

    def close(self) -> None:
        if self.renderer is not None:
            on_gl_thread(self.renderer.close)
