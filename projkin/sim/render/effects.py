"""Camera effects applied to a rendered pinhole image: lens distortion, blur, exposure, noise.

The renderer draws an ideal pinhole image with square pixels and a centred principal point
(``K0``) a little larger than the camera's image; one ``cv2.remap`` then produces the camera's
own image — its intrinsics ``K`` (any focal lengths, skew and principal point) and OpenCV's
polynomial lens distortion ``(k1, k2)`` — so the rendered image needs no GL projection tricks.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from projkin.sim.render.flat import sensor_noise  # a random crop of pre-drawn noise: ~free


@dataclass
class CameraEffects:
    """What a real camera adds to the ideal image.

    Attributes:
        blur_px: σ of a Gaussian blur (optics, focus), pixels; 0 for none.
        noise: σ of additive Gaussian sensor noise, gray levels; 0 for none.
        exposure: multiplies the intensities (1: as rendered).
        k1, k2: OpenCV radial distortion coefficients on normalised coordinates
            (``x_d = x (1 + k1 r² + k2 r⁴)``); 0 for a pinhole camera.
        vignetting: fraction of the light lost in the image corners, falling off as
            ``1 - vignetting · (r / r_corner)²`` from the image centre; 0 (default) for none.
    """

    blur_px: float = 0.7
    noise: float = 2.0
    exposure: float = 1.0
    k1: float = 0.0
    k2: float = 0.0
    vignetting: float = 0.0

    def __post_init__(self) -> None:
        for name in ("blur_px", "noise", "exposure"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"CameraEffects.{name}: expected a finite number >= 0, got {v!r}")
        for name in ("k1", "k2"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"CameraEffects.{name}: expected a finite number, got {getattr(self, name)!r}")
        if not (np.isfinite(self.vignetting) and 0.0 <= self.vignetting < 1.0):
            raise ValueError(f"CameraEffects.vignetting: expected a number in [0, 1), got {self.vignetting!r}")

    @property
    def distortion(self) -> np.ndarray:
        """(5,) OpenCV distortion vector (k1, k2, p1, p2, k3)."""
        return np.array([self.k1, self.k2, 0.0, 0.0, 0.0])


@dataclass
class LensMap:
    """Where each pixel of the camera's image comes from in the ideal render.

    Attributes:
        K0: (3, 3) intrinsics of the ideal render (square pixels, centred principal point).
        render_size: (width, height) of the ideal render.
        map_u, map_v: (H, W) float32 render coordinates of each camera pixel (for cv2.remap).
    """

    K0: np.ndarray
    render_size: tuple[int, int]
    map_u: np.ndarray
    map_v: np.ndarray


def lens_map(
    K: np.ndarray, image_size: tuple[int, int], effects: CameraEffects, *, margin_px: int = 4, max_render_px: int = 4096
) -> LensMap:
    """The remap from an ideal render to the camera ``K (3, 3)``, ``image_size (W, H)``.

    The ideal render's focal length is ``K[1, 1]`` (so its pixels are about the camera's) and it
    is made just large enough, plus ``margin_px``, to cover every ray the camera sees.
    """
    K = np.asarray(K, float)
    if K.shape != (3, 3):
        raise ValueError(f"K: expected (3, 3), got {K.shape}")
    W, H = int(image_size[0]), int(image_size[1])
    us, vs = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pix = np.stack([us.ravel(), vs.ravel()], axis=1).reshape(-1, 1, 2)
    if effects.k1 == 0.0 and effects.k2 == 0.0:
        x = np.linalg.solve(K, np.vstack([pix.reshape(-1, 2).T, np.ones(W * H)]))
        x = (x[:2] / x[2]).T
    else:
        x = cv2.undistortPoints(
            pix, K, effects.distortion, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
        ).reshape(-1, 2)
    f = float(K[1, 1])
    half_w = int(np.ceil(f * np.abs(x[:, 0]).max())) + margin_px
    half_h = int(np.ceil(f * np.abs(x[:, 1]).max())) + margin_px
    W0, H0 = 2 * half_w, 2 * half_h
    if max(W0, H0) > max_render_px:
        raise ValueError(
            f"lens distortion needs a {W0}x{H0} render (more than {max_render_px} px): "
            f"k1={effects.k1}, k2={effects.k2} bend the image too far"
        )
    # OpenGL's frustum spans pixel edges: the principal point sits between the two middle pixels.
    K0 = np.array([[f, 0.0, W0 / 2 - 0.5], [0.0, f, H0 / 2 - 0.5], [0.0, 0.0, 1.0]])
    map_u = (f * x[:, 0] + K0[0, 2]).reshape(H, W).astype(np.float32)
    map_v = (f * x[:, 1] + K0[1, 2]).reshape(H, W).astype(np.float32)
    return LensMap(K0=K0, render_size=(W0, H0), map_u=map_u, map_v=map_v)


def apply_effects(
    gray: np.ndarray,
    depth: np.ndarray | None,
    lens: LensMap | None,
    effects: CameraEffects,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Camera image and depth from an ideal render.

    Args:
        gray: (H0, W0) float32 ideal render, gray levels.
        depth: (H0, W0) float32 depth along the optical axis, metres, or None.
        lens: from :func:`lens_map`; None when ``gray`` is in the camera's pixels already.
        effects: blur, noise, exposure.
        rng: noise generator.

    Returns:
        ``(image (H, W) uint8, depth (H, W) float32 or None)``.
    """
    if lens is None:  # rendered in the camera's own pixels already
        img, z = gray, depth
    else:
        img = cv2.remap(gray, lens.map_u, lens.map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        z = (
            None
            if depth is None
            else cv2.remap(depth, lens.map_u, lens.map_v, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        )
    if effects.exposure != 1.0:
        img *= np.float32(effects.exposure)
    if effects.vignetting > 0:
        img = img * vignetting_gain(img.shape, effects.vignetting)
    if effects.blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), effects.blur_px)
    if effects.noise > 0:
        img += sensor_noise(img.shape, rng) * np.float32(effects.noise)
    return np.clip(img, 0, 255).astype(np.uint8), z


_VIGNETTING: dict[tuple, np.ndarray] = {}


def vignetting_gain(shape: tuple[int, int], vignetting: float) -> np.ndarray:
    """(H, W) float32 gain ``1 - vignetting · (r / r_corner)²`` about the image centre (cached)."""
    key = (int(shape[0]), int(shape[1]), float(vignetting))
    gain = _VIGNETTING.get(key)
    if gain is None:
        H, W = key[:2]
        v, u = np.mgrid[0:H, 0:W].astype(np.float32)
        r2 = ((u - (W - 1) / 2) ** 2 + (v - (H - 1) / 2) ** 2) / (((W - 1) / 2) ** 2 + ((H - 1) / 2) ** 2)
        gain = (1.0 - np.float32(vignetting) * r2).astype(np.float32)
        _VIGNETTING[key] = gain
    return gain
