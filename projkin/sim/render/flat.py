"""The flat renderer: the *measurement* image a detector sees, drawn with OpenCV.

Dark background, white markers whose radius follows the perspective (``f R / depth``), an
optional dim silhouette of the arm, sensor noise. Markers are anti-aliased discs with analytic
pixel coverage, so their intensity centroid is the projected centre (up to noise): detection error
then comes from the noise we add, not from rendering artefacts. No shading, no occlusion by the
arm: the fast fallback of the realistic renderer (:mod:`projkin.sim.render.realistic`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class CameraView:
    """A pinhole camera as the renderer needs it.

    Attributes:
        K: (3, 3) intrinsics.
        T_world_camera: (4, 4) pose of the camera in the world (OpenCV axes: z forward, y down).
        image_size: (width, height) in pixels.
    """

    K: np.ndarray
    T_world_camera: np.ndarray
    image_size: tuple[int, int]

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) and depths (N,) of world points (N, 3); NaN pixels behind the camera."""
        points_world = np.asarray(points_world, dtype=float).reshape(-1, 3)
        T_camera_world = np.linalg.inv(self.T_world_camera)
        X = points_world @ T_camera_world[:3, :3].T + T_camera_world[:3, 3]
        z = X[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (X @ self.K.T)[:, :2] / z[:, None]
        uv[z <= 1e-6] = np.nan
        return uv, z


@dataclass
class RenderConfig:
    """Look of the virtual images (gray levels 0–255)."""

    background: float = 16.0
    marker_level: float = 245.0
    arm_level: float = 58.0  # below the detector's threshold: the arm is context, not a marker
    sensor_noise: float = 3.0  # σ of additive Gaussian noise per pixel, gray levels
    marker_radius_m: float = 0.012
    arm_radius_m: float = 0.035
    draw_arm: bool = True


def draw_disc(img: np.ndarray, u: float, v: float, r: float, level: float) -> None:
    """Anti-aliased disc: pixel coverage ≈ clip(r + ½ − distance, 0, 1), composited by max."""
    H, W = img.shape
    x0, x1 = max(int(np.floor(u - r - 2)), 0), min(int(np.ceil(u + r + 2)) + 1, W)
    y0, y1 = max(int(np.floor(v - r - 2)), 0), min(int(np.ceil(v + r + 2)) + 1, H)
    if x0 >= x1 or y0 >= y1:
        return
    ys, xs = np.mgrid[y0:y1, x0:x1]
    d = np.hypot(xs - u, ys - v)
    cover = np.clip(r + 0.5 - d, 0.0, 1.0)
    patch = img[y0:y1, x0:x1]
    np.maximum(patch, cover * level, out=patch)


def render_view(
    view: CameraView,
    markers_world: np.ndarray,
    *,
    arm_points_world: np.ndarray | None = None,
    config: RenderConfig | None = None,
    jitter_px: float = 0.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """The measurement image of one camera.

    Args:
        view: the camera.
        markers_world: (M, 3) marker centres in the world.
        arm_points_world: (L, 3) polyline through the arm's joint origins, drawn as a dim
            silhouette (consecutive points joined by thick lines), or None.
        config: look of the image.
        jitter_px: σ (pixels) of a random displacement of each marker's drawn centre, the
            simulated measurement noise (e.g. marker printing, blur, lens effects).
        rng: random generator for jitter and sensor noise.

    Returns:
        (H, W) uint8 image.
    """
    config = config or RenderConfig()
    rng = rng or np.random.default_rng()
    W, H = view.image_size
    f = 0.5 * (view.K[0, 0] + view.K[1, 1])
    # Only a box around the arm and the markers differs from background + noise, which comes
    # ready-made from a cached bank (_background): the pixel arithmetic below runs in that box
    # alone, with the same operations per pixel as over the whole image.
    box = None  # (x0, y0, x1, y1)
    arm = None
    if config.draw_arm and arm_points_world is not None and len(arm_points_world) > 1:
        uv, z = view.project(arm_points_world)
        segments = []
        for a in range(len(uv) - 1):
            if not (np.isfinite(uv[a]).all() and np.isfinite(uv[a + 1]).all()):
                continue
            depth = max(0.5 * (z[a] + z[a + 1]), 1e-3)
            thick = int(np.clip(2 * f * config.arm_radius_m / depth, 1, 200))
            p0 = tuple(int(round(c * 16)) for c in uv[a])
            p1 = tuple(int(round(c * 16)) for c in uv[a + 1])
            segments.append((p0, p1, thick))
        if segments:
            # The lines are drawn on a canvas of their own bounding box (whole pixels: the
            # same pixels as on a canvas of the whole image), clipped to the image.
            ends = np.array([p for p0, p1, _ in segments for p in (p0, p1)], float) / 16.0
            reach = max(t for _, _, t in segments) / 2.0 + 3.0
            ax0, ay0 = (max(int(np.floor(v - reach)), 0) for v in ends.min(axis=0))
            ax1, ay1 = (int(np.ceil(v + reach)) + 1 for v in ends.max(axis=0))
            ax1, ay1 = min(ax1, W), min(ay1, H)
            if ax0 < ax1 and ay0 < ay1:
                canvas = np.zeros((ay1 - ay0, ax1 - ax0), dtype=np.uint8)
                for (u0, v0), (u1, v1), thick in segments:
                    cv2.line(
                        canvas,
                        (u0 - 16 * ax0, v0 - 16 * ay0),
                        (u1 - 16 * ax0, v1 - 16 * ay0),
                        255,
                        thick,
                        cv2.LINE_AA,
                        shift=4,
                    )
                x, y, w, h = cv2.boundingRect(canvas)
                if w > 0 and h > 0:
                    box = (ax0 + x, ay0 + y, ax0 + x + w, ay0 + y + h)
                    arm = (canvas, ax0, ay0)

    uv, z = view.project(markers_world)
    if jitter_px > 0:
        uv = uv + rng.normal(0.0, jitter_px, uv.shape)
    discs = []
    # Far markers first so that near ones are drawn over them (a crude z-buffer).
    for m in np.argsort(-np.nan_to_num(z, nan=-np.inf)):
        if not np.isfinite(uv[m]).all() or z[m] <= 0:
            continue
        r = max(f * config.marker_radius_m / z[m], 0.8)
        d = _disc_box(uv[m, 0], uv[m, 1], r, W, H)
        if d is None:
            continue
        discs.append((uv[m, 0], uv[m, 1], r))
        box = d if box is None else (min(box[0], d[0]), min(box[1], d[1]), max(box[2], d[2]), max(box[3], d[3]))

    window = _noise_window((H, W), rng) if config.sensor_noise > 0 else None
    out = _background((H, W), config.background, config.sensor_noise, window)
    if box is None:
        return out
    x0, y0, x1, y1 = box
    img = np.full((y1 - y0, x1 - x0), config.background, dtype=np.float32)
    if arm is not None:
        canvas, ax0, ay0 = arm
        layer = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
        ch, cw = canvas.shape
        # The canvas's part inside the box (the box holds the arm's pixels and the markers').
        sx0, sy0 = max(x0 - ax0, 0), max(y0 - ay0, 0)
        sx1, sy1 = min(x1 - ax0, cw), min(y1 - ay0, ch)
        if sx0 < sx1 and sy0 < sy1:
            layer[ay0 + sy0 - y0 : ay0 + sy1 - y0, ax0 + sx0 - x0 : ax0 + sx1 - x0] = canvas[sy0:sy1, sx0:sx1]
        img = np.maximum(img, layer.astype(np.float32) * (config.arm_level / 255.0))
    for u, v, r in discs:
        draw_disc(img, u - x0, v - y0, r, config.marker_level)
    if window is not None:
        k, dy, dx = window
        img += _NOISE_BANK[(H, W)][k, dy + y0 : dy + y1, dx + x0 : dx + x1] * np.float32(config.sensor_noise)
    out[y0:y1, x0:x1] = np.clip(img, 0, 255).astype(np.uint8)
    return out


def _disc_box(u: float, v: float, r: float, W: int, H: int) -> tuple[int, int, int, int] | None:
    """The pixels :func:`draw_disc` touches, ``(x0, y0, x1, y1)``, or None (off the image)."""
    x0, x1 = max(int(np.floor(u - r - 2)), 0), min(int(np.ceil(u + r + 2)) + 1, W)
    y0, y1 = max(int(np.floor(v - r - 2)), 0), min(int(np.ceil(v + r + 2)) + 1, H)
    return None if x0 >= x1 or y0 >= y1 else (x0, y0, x1, y1)


_BACKGROUND_BANK: dict[tuple, np.ndarray] = {}


def _background(shape: tuple[int, int], level: float, noise: float, window: tuple[int, int, int] | None) -> np.ndarray:
    """(H, W) uint8 background + noise: the noise bank's ``window`` at ``level``, cached."""
    H, W = shape
    if window is None:
        return np.full(shape, np.clip(level, 0, 255), np.float32).astype(np.uint8)
    key = (shape, float(level), float(noise))
    bank = _BACKGROUND_BANK.get(key)
    if bank is None:
        sensor_noise(shape, np.random.default_rng(0))  # makes the noise bank
        bank = np.clip(np.float32(level) + _NOISE_BANK[shape] * np.float32(noise), 0, 255).astype(np.uint8)
        _BACKGROUND_BANK[key] = bank
    k, dy, dx = window
    return bank[k, dy : dy + H, dx : dx + W].copy()


_NOISE_BANK: dict[tuple[int, int], np.ndarray] = {}
_NOISE_PAD = 64


def sensor_noise(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """Unit Gaussian noise of ``shape``: a random window of a few pre-drawn frames.

    Drawing 800k normals per image per camera costs ~20 ms, more than the rest of a frame; a
    random crop of a pre-drawn bank is free and, for a detector, just as random.
    """
    H, W = shape
    k, dy, dx = _noise_window(shape, rng)
    return _NOISE_BANK[shape][k, dy : dy + H, dx : dx + W]


def _noise_window(shape: tuple[int, int], rng: np.random.Generator) -> tuple[int, int, int]:
    """(frame, dy, dx) of the next noise window; makes the bank of ``shape`` on first use."""
    H, W = shape
    if shape not in _NOISE_BANK:
        _NOISE_BANK[shape] = (
            np.random.default_rng(0).standard_normal((4, H + _NOISE_PAD, W + _NOISE_PAD)).astype(np.float32)
        )
    return int(rng.integers(0, 4)), int(rng.integers(0, _NOISE_PAD)), int(rng.integers(0, _NOISE_PAD))
