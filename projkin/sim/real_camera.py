"""A real camera in the simulator: lens, sensor, shutter and command latency of a servo's images.

``RealCamera`` says what the camera does — a barrel lens with an off-centre principal point,
sensor noise, vignetting, JPEG, and in motion a shutter open over the end of each control period
with commands acting late. ``CameraPlant`` plays a plant (the interface of
`projkin.baselines.plant.ScenePlant`) on a simulated scene with it: kinematic joints, rendered
images motion-blurred by averaging the ideal renders over the exposure before the sensor effects,
and the markers detected in them, NaN where the detector loses them. ``camera_trials`` records
sharp trial motions through the same camera and detects them, as a real rig's calibration would.
"""

from __future__ import annotations

import tempfile
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from projkin.sim.rig import NEAR
from projkin.sim.scene import SimScene

ARUCO = ("DICT_4X4_50", (3, 7, 21, 42))  # as projkin.sim.recording.ARUCO_TAGS


@dataclass
class RealCamera:
    """What a real camera does to a servo's images (the defaults: GitHub issue 28's rig).

    Attributes:
        exposure: fraction of each control period the shutter is open, at the end of the
            period's motion (0: a sharp instantaneous image at the joint reading).
        latency_periods: control periods between a command and its action.
        sub_frames: ideal renders averaged over the exposure (motion blur).
        k1, k2: OpenCV radial lens distortion (barrel for k1 < 0).
        principal_offset: (du, dv) pixels of both principal points from the image centre.
        noise: σ of the sensor noise, gray levels.
        optics_blur_px: σ of the optics' Gaussian blur, pixels.
        vignetting: fraction of the light lost in the image corners.
        jpeg_quality: JPEG quality of the servo's images (None: lossless).
        trial_jpeg_quality: JPEG quality of recorded trial images (None: PNG).
    """

    exposure: float = 0.3
    latency_periods: int = 1
    sub_frames: int = 6
    k1: float = -0.15
    k2: float = 0.02
    principal_offset: tuple[float, float] = (12.0, -8.0)
    noise: float = 2.0
    optics_blur_px: float = 0.7
    vignetting: float = 0.25
    jpeg_quality: int | None = None
    trial_jpeg_quality: int | None = 85

    def __post_init__(self) -> None:
        if not (np.isfinite(self.exposure) and 0.0 <= self.exposure <= 1.0):
            raise ValueError(f"RealCamera.exposure: expected a fraction of the period in [0, 1], got {self.exposure!r}")
        for name in ("latency_periods", "sub_frames"):
            v = getattr(self, name)
            low = 1 if name == "sub_frames" else 0
            if not (isinstance(v, (int, np.integer)) and v >= low):
                raise ValueError(f"RealCamera.{name}: expected an integer >= {low}, got {v!r}")
        for name in ("noise", "optics_blur_px"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"RealCamera.{name}: expected a finite number >= 0, got {v!r}")
        if not (np.isfinite(self.vignetting) and 0.0 <= self.vignetting < 1.0):
            raise ValueError(f"RealCamera.vignetting: expected a number in [0, 1), got {self.vignetting!r}")
        if not np.isfinite([self.k1, self.k2]).all():
            raise ValueError(f"RealCamera.k1, k2: expected finite numbers, got {self.k1!r}, {self.k2!r}")
        offset = np.asarray(self.principal_offset, float)
        if offset.shape != (2,) or not np.isfinite(offset).all():
            raise ValueError(f"RealCamera.principal_offset: expected (du, dv) pixels, got {self.principal_offset!r}")
        for name in ("jpeg_quality", "trial_jpeg_quality"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, np.integer)) and 1 <= v <= 100):
                raise ValueError(f"RealCamera.{name}: expected None or an integer in 1..100, got {v!r}")

    def sharp(self) -> RealCamera:
        """The same camera taking sharp instantaneous images, commands acting at once."""
        return replace(self, exposure=0.0, latency_periods=0)

    def effects(self):
        """The renderer's `projkin.sim.render.CameraEffects` of this lens and sensor."""
        from projkin.sim.render import CameraEffects

        return CameraEffects(blur_px=self.optics_blur_px, noise=self.noise, k1=self.k1, k2=self.k2,
                             vignetting=self.vignetting)

    def scene(self, scene: SimScene) -> SimScene:
        """``scene`` seen through this camera: both principal points moved by ``principal_offset``."""
        du, dv = (float(v) for v in self.principal_offset)
        shift = np.array([[0.0, 0.0, du], [0.0, 0.0, dv], [0.0, 0.0, 0.0]])
        rig = replace(scene.rig, K_left=scene.rig.K_left + shift, K_right=scene.rig.K_right + shift)
        return replace(scene, rig=rig)

    def exposure_offsets(self, dt: float) -> np.ndarray:
        """(S,) times of the sub-frames within a period of ``dt``, from its start (midpoint rule
        over the last ``exposure · dt``; one sub-frame at ``dt`` when the exposure is 0)."""
        if self.exposure == 0.0:
            return np.array([dt])
        k = (np.arange(self.sub_frames) + 0.5) / self.sub_frames
        return dt - self.exposure * dt * (1.0 - k)


def project(scene: SimScene, q, k1: float = 0.0, k2: float = 0.0) -> np.ndarray:
    """(2, M, 2) noise-free marker images at ``q (n,)`` through the lens ``(k1, k2)`` (both
    cameras); NaN behind a camera or outside the image."""
    X = scene.markers_world(q)
    rig = scene.rig
    W, H = rig.image_size
    out = np.full((2, len(X), 2), np.nan)
    for c, (P, K) in enumerate(zip(rig.P_world, (rig.K_left, rig.K_right))):
        m = X @ P[:, :3].T + P[:, 3]
        front = m[:, 2] > NEAR
        x = np.linalg.solve(K, m[front].T).T  # normalised pinhole coordinates
        x = x[:, :2] / x[:, 2:]
        r2 = np.sum(x * x, axis=1, keepdims=True)
        xd = x * (1.0 + k1 * r2 + k2 * r2 * r2)
        out[c, front] = xd @ K[:2, :2].T + K[:2, 2]
    inside = (out[..., 0] >= 0) & (out[..., 0] <= W - 1) & (out[..., 1] >= 0) & (out[..., 1] <= H - 1)
    out[~inside] = np.nan
    return out


def detect(image: np.ndarray, predicted: np.ndarray, markers: str, window_px: float) -> np.ndarray:
    """(M, 2) markers found in ``image (H, W)`` near ``predicted (M, 2)`` (NaN rows: not looked
    for): tags by id in the predictions' box, discs in windows; a detection farther than
    ``window_px`` from its prediction is rejected (NaN), as a tracker's gate."""
    from projkin.vision.blobs import DetectorConfig, local_threshold
    from projkin.vision.discs import detect_discs
    from projkin.vision.tags import detect_tags

    predicted = np.asarray(predicted, float)
    out = np.full(predicted.shape, np.nan)
    ok = np.isfinite(predicted).all(axis=1)
    if not ok.any():
        return out
    H, W = image.shape
    if markers == "aruco":
        reach = 3.0 * window_px  # the tags' own size and their motion
        x0, y0 = np.maximum(np.floor(predicted[ok].min(axis=0) - reach).astype(int), 0)
        x1, y1 = np.ceil(predicted[ok].max(axis=0) + reach).astype(int) + 1
        found = detect_tags(image[y0:min(y1, H), x0:min(x1, W)], *ARUCO) + [x0, y0]
    else:
        window = int(np.ceil(window_px))
        level = local_threshold(image, predicted, window)
        if level is None:
            return out
        found = detect_discs(image, predicted, DetectorConfig(threshold=level, window_px=window))
    near = ok & (np.hypot(*(found - predicted).T) <= window_px)
    out[near] = found[near]
    return out


@dataclass
class CameraPlant:
    """A plant (`projkin.baselines.plant.ScenePlant`'s interface) seen through a `RealCamera`.

    Joints are kinematic: during each period the command of ``camera.latency_periods`` periods
    before acts at constant velocity, each joint clipped at ``max_joint_speed`` and stopped at
    its limits. ``read()`` renders both images over the exposure window (the end of the last
    period), detects the markers and returns the joint reading at the period's end.

    Args:
        scene: the simulator's SimScene (the world; the camera's principal points are applied).
        q: (n,) start configuration.
        camera: what the cameras do.
        dt: control period (s).
        max_joint_speed: per-joint speed cap (rad/s).
        markers: "aruco" (needs the realistic renderer) or "discs".
        renderer: "realistic" (the flat one when no GL context can be made) or "flat" (no lens).
        window_px: gate of the detection around each prediction (pixels).
        track_blur: tags the decoder loses to motion blur are found by their dark mass near
            the prediction (`projkin.vision.tags.TagTracker`); False: the decoder alone.
        background_scale: the realistic renderer's resolution outside the plate.
        rng: the sensor noise's generator.
        notice: called with a message when the renderer falls back.

    Attributes (after each read): ``t`` the reading's time, ``t_image`` the image's (mid-exposure),
    ``q_image`` the true configuration then, ``images`` the (left, right) images, ``lost`` the
    markers inside an image that were not found; ``lost_total`` over all reads.
    """

    scene: SimScene
    q: np.ndarray
    camera: RealCamera = field(default_factory=RealCamera)
    dt: float = 0.1
    max_joint_speed: float = 1.0
    markers: str = "aruco"
    renderer: str = "realistic"
    window_px: float = 30.0
    track_blur: bool = False
    background_scale: float = 0.5
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    notice: Callable[[str], None] | None = None

    def __post_init__(self) -> None:
        from projkin.sim.render import camera_views, make_renderer
        from projkin.sim.render.realistic import PlateLook

        robot = self.scene.robot
        self.q = np.array(robot.check_q(self.q), dtype=float)
        for name in ("dt", "max_joint_speed", "window_px"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.number)) and np.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be a positive number, got {v!r}")
        if self.markers not in ("aruco", "discs"):
            raise ValueError(f"markers: expected 'aruco' or 'discs', got {self.markers!r}")
        if not isinstance(self.camera, RealCamera):
            raise ValueError(f"camera: expected a RealCamera, got {type(self.camera).__name__}")
        self.view_scene = self.camera.scene(self.scene)
        self._renderer = make_renderer(self.view_scene, self.renderer, plate=PlateLook(kind=self.markers),
                                       effects=self.camera.effects(), rng=self.rng, notice=self.notice,
                                       background_scale=self.background_scale)
        if self._renderer.name == "flat":
            if self.markers == "aruco":
                self._renderer.close()
                raise ValueError("markers 'aruco' need the realistic renderer (no GL context could be made): use 'discs'")
            self._renderer.config.sensor_noise = self.camera.noise
        # the flat renderer draws pinhole images: its truth has no lens
        self.lens = (self.camera.k1, self.camera.k2) if self._renderer.name == "realistic" else (0.0, 0.0)
        self._views = camera_views(self.view_scene.rig)
        self._lo = np.asarray(robot.q_lower, dtype=float)
        self._hi = np.asarray(robot.q_upper, dtype=float)
        n = self.q.size
        self._pending: deque[np.ndarray] = deque(np.zeros(n) for _ in range(self.camera.latency_periods))
        self._q_start, self._v = self.q.copy(), np.zeros(n)  # the last period's start and velocity
        self.t = 0.0
        self.t_image, self.q_image = float("nan"), self.q.copy()
        self.images: tuple | None = None
        self.lost, self.lost_total, self.reads = 0, 0, 0
        if self.track_blur and self.markers == "aruco":
            from projkin.vision.tags import TagTracker

            self._trackers: list | None = [TagTracker(*ARUCO) for _ in self._views]
        else:
            self._trackers = None
        self._windows_before: np.ndarray | None = None

    @property
    def renderer_name(self) -> str:
        return self._renderer.name

    def q_at(self, s) -> np.ndarray:
        """(n,) or (S, n): the true configuration ``s`` seconds (0 … dt, scalar or (S,)) into the
        last period (constant velocity, stopped at the joint limits)."""
        s = np.asarray(s, float)
        q = self._q_start + s[..., None] * self._v
        return np.clip(q, self._lo, self._hi)

    def true_images_at(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free marker images ``(left (M, 2), right (M, 2))`` at ``q (n,)``, lens included."""
        uv = project(self.view_scene, q, *self.lens)
        return uv[0], uv[1]

    def true_images(self) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free marker images at the current configuration (for scoring)."""
        return self.true_images_at(self.q)

    def read(self, predicted=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The joint reading q (n,) and the markers detected in this period's images,
        ``(q, left (M, 2), right (M, 2))``, NaN where not found.

        Args:
            predicted: ``(left (M, 2), right (M, 2))`` where to look for the markers (e.g. the
                servo model's prediction); default their true images at the reading (a tracker).
        """
        offsets = self.camera.exposure_offsets(self.dt)
        qs = self.q_at(offsets)
        if np.ptp(qs, axis=0).max() == 0.0:  # at rest: every sub-frame is the same render
            qs = qs[:1]
        self.t_image = self.t - self.dt + float(offsets.mean())
        self.q_image = self.q_at(float(offsets.mean()))
        truth = np.stack(self.true_images())
        windows = truth if predicted is None else np.stack([np.asarray(p, float) for p in predicted])
        if windows.shape != truth.shape:
            raise ValueError(f"predicted: expected (left, right) of shape {truth.shape[1:]}, got {windows.shape}")
        found, images = [], []
        for c, view in enumerate(self._views):
            img = self._renderer.render_exposure(qs, view)
            if self.camera.jpeg_quality is not None:
                ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(self.camera.jpeg_quality)])
                img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
            images.append(img)
            if self._trackers is not None:
                found.append(self._tracked(c, img, windows[c]))
            else:
                found.append(detect(img, windows[c], self.markers, self.window_px))
        self._windows_before = windows
        self.images = tuple(images)
        self.lost = int((np.isfinite(truth).all(-1) & ~np.isfinite(np.stack(found)).all(-1)).sum())
        self.lost_total += self.lost
        self.reads += 1
        return self.q.copy(), found[0], found[1]

    def _tracked(self, c: int, image: np.ndarray, windows: np.ndarray) -> np.ndarray:
        """(M, 2) tags decoded or, blurred, found by the camera's tracker near ``windows``; the
        blur's length taken from the windows' motion since the last read over the exposure."""
        motion = np.zeros_like(windows)
        if self._windows_before is not None:
            motion = self.camera.exposure * (windows - self._windows_before[c])
        # The windows are at the reading, the exposure's end: mid-exposure is half a blur back.
        found = self._trackers[c].find(image, windows - 0.5 * np.nan_to_num(motion), motion)
        near = np.isfinite(windows).all(axis=1) & (np.hypot(*(found - windows).T) <= self.window_px)
        return np.where(near[:, None], found, np.nan)

    def place(self, q) -> None:
        """Put the arm at ``q (n,)``, at rest, with no commands in flight."""
        self.q = np.array(self.scene.robot.check_q(q), dtype=float)
        self._q_start, self._v = self.q.copy(), np.zeros(self.q.size)
        self._pending = deque(np.zeros(self.q.size) for _ in range(self.camera.latency_periods))
        self._windows_before = None

    def command(self, qdot) -> None:
        """Queue the command; run one period of the command ``latency_periods`` back."""
        qdot = np.asarray(qdot, dtype=float)
        if qdot.shape != self.q.shape or not np.isfinite(qdot).all():
            raise ValueError(f"qdot: expected {self.q.size} finite numbers, got shape {qdot.shape}")
        self._pending.append(qdot.copy())
        self._q_start = self.q.copy()
        self._v = np.clip(self._pending.popleft(), -self.max_joint_speed, self.max_joint_speed)
        self.q = self.q_at(self.dt)
        self.t += self.dt

    def close(self) -> None:
        self._renderer.close()


def camera_trials(scene: SimScene, camera: RealCamera, *, markers: str = "aruco", span: float = 0.6,
                  n_positions: int = 9, rng: np.random.Generator | None = None, renderer: str = "realistic",
                  notice=None):
    """Trial motions recorded through ``camera`` (sharp images, `camera.trial_jpeg_quality`) and
    detected, as a real rig's calibration: `projkin.sim.recording.record_images` then
    `projkin.vision.images.trials_from_images`.

    Returns:
        ``(TrialData, true images (S, 2, M, 2))`` — the truth is pinhole (the recorder's).
    """
    from projkin.sim.recording import record_images
    from projkin.sim.trials import trial_angles
    from projkin.vision.images import load_index, trials_from_images

    robot = scene.robot
    q, joint = trial_angles(robot.q_reference, robot.q_lower, robot.q_upper, span, n_positions)
    with tempfile.TemporaryDirectory() as tmp:
        path, truth = record_images(Path(tmp), camera.scene(scene), q, joint, kind=markers, effects=camera.effects(),
                                    rng=rng or np.random.default_rng(0), notice=notice, renderer=renderer,
                                    jpeg_quality=camera.trial_jpeg_quality)
        trials = trials_from_images(load_index(path))
    return trials, truth
