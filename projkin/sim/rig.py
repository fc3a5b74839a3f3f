"""A simulated stereo rig: two pinhole cameras in OpenCV convention.

Camera frames: z forward (optical axis), x right, y down. ``T_world_cam`` maps camera
coordinates to world coordinates; the camera matrix is ``P = K [R | t]`` with
``[R | t] = inverse(T_world_cam)[:3]``. Pixels: x right, y down, origin at the centre of the
top-left pixel, so a ``(W, H)`` image spans ``[0, W-1] x [0, H-1]`` pixel centres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_IMAGE_SIZE = (1024, 768)
NEAR = 0.01  # metres: points closer to (or behind) a camera are not seen


def intrinsics(fx: float, fy: float, cx: float, cy: float, skew: float = 0.0) -> np.ndarray:
    """(3, 3) camera intrinsics ``[[fx, skew, cx], [0, fy, cy], [0, 0, 1]]``."""
    if not (fx > 0 and fy > 0):
        raise ValueError(f"focal lengths must be positive, got fx={fx!r}, fy={fy!r}")
    return np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=float)


def look_at_pose(position, target, up=(0.0, 0.0, 1.0), roll: float = 0.0) -> np.ndarray:
    """(4, 4) camera-to-world pose of a camera at ``position (3,)`` looking at ``target (3,)``.

    Image "up" (-y) is as close to the world ``up (3,)`` as possible, then the camera is
    turned by ``roll`` radians about its optical axis.
    """
    c = _vec3(position, "position")
    z = _vec3(target, "target") - c
    if np.linalg.norm(z) < 1e-9:
        raise ValueError("position and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, _vec3(up, "up"))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("viewing direction is parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    cr, sr = np.cos(roll), np.sin(roll)
    x, y = cr * x + sr * y, -sr * x + cr * y
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = c
    return T


def projection_matrix(K, T_world_cam) -> np.ndarray:
    """(3, 4) camera matrix ``K [R | t]`` of a camera with pose ``T_world_cam (4, 4)``."""
    K = _mat(K, (3, 3), "K")
    T = _mat(T_world_cam, (4, 4), "T_world_cam")
    R = T[:3, :3]
    return K @ np.hstack([R.T, -R.T @ T[:3, 3:]])


def distort_pixels(uv: np.ndarray, K: np.ndarray, k1: float) -> np.ndarray:
    """OpenCV's radial distortion x_d = x (1 + k1 r²) on normalised coordinates x = K⁻¹ (u, v, 1)
    of pinhole pixels uv (..., 2) (k1 < 0: barrel, the usual webcam lens)."""
    if k1 == 0.0:
        return uv
    Ki = np.linalg.inv(K)
    x = uv @ Ki[:2, :2].T + Ki[:2, 2]
    x = x * (1.0 + k1 * np.sum(x * x, axis=-1, keepdims=True))
    return x @ K[:2, :2].T + K[:2, 2]


def project_points(P, points, image_size, margin: float = 0.0, K=None, k1: float = 0.0) -> np.ndarray:
    """Pixels of world points seen by camera ``P (3, 4)``.

    ``P``'s last row must give the depth along the optical axis (``K[2] = [0, 0, 1]``, as
    from :func:`projection_matrix`).

    Args:
        points: (..., 3) world points.
        image_size: (width, height).
        margin: pixels a point must keep from the image border to count as seen.
        K, k1: with k1 ≠ 0, the lens's radial distortion (`distort_pixels`, K the intrinsics).

    Returns:
        (..., 2) pixels, NaN for points closer than ``NEAR`` or outside the image.
    """
    P = _mat(P, (3, 4), "P")
    X = np.asarray(points, dtype=float)
    if X.ndim < 1 or X.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {X.shape}")
    w, h = _image_size(image_size)
    m = X @ P[:, :3].T + P[:, 3]
    depth = m[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = m[..., :2] / depth[..., None]
        if k1 != 0.0:
            uv = distort_pixels(uv, _mat(K, (3, 3), "K"), float(k1))
    seen = (
        (depth > NEAR)
        & (uv[..., 0] >= margin)
        & (uv[..., 0] <= w - 1 - margin)
        & (uv[..., 1] >= margin)
        & (uv[..., 1] <= h - 1 - margin)
    )
    uv[~seen] = np.nan
    return uv


@dataclass
class StereoRig:
    """Two calibrated pinhole cameras (the ground truth the method never sees).

    Attributes:
        K_left, K_right: (3, 3) intrinsics.
        T_world_left, T_world_right: (4, 4) camera-to-world poses (OpenCV camera frames).
        image_size: (width, height) in pixels.
        k1: (left, right) OpenCV radial distortion coefficients (0: pinhole lenses).
    """

    K_left: np.ndarray
    K_right: np.ndarray
    T_world_left: np.ndarray
    T_world_right: np.ndarray
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE
    k1: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        self.K_left = _mat(self.K_left, (3, 3), "K_left")
        self.K_right = _mat(self.K_right, (3, 3), "K_right")
        self.T_world_left = _pose(self.T_world_left, "T_world_left")
        self.T_world_right = _pose(self.T_world_right, "T_world_right")
        self.image_size = _image_size(self.image_size)
        for name, K in (("K_left", self.K_left), ("K_right", self.K_right)):
            if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0 or K[0, 0] <= 0 or K[1, 1] <= 0:
                raise ValueError(f"{name} must be upper triangular with positive focal lengths and last row [0, 0, 1]")

    @property
    def P_left(self) -> np.ndarray:
        """(3, 4) left camera matrix."""
        return projection_matrix(self.K_left, self.T_world_left)

    @property
    def P_right(self) -> np.ndarray:
        """(3, 4) right camera matrix."""
        return projection_matrix(self.K_right, self.T_world_right)

    @property
    def P_world(self) -> np.ndarray:
        """(2, 3, 4) camera matrices (left, right) acting on world points."""
        return np.stack([self.P_left, self.P_right])

    @property
    def centers(self) -> np.ndarray:
        """(2, 3) optical centres (left, right) in the world."""
        return np.stack([self.T_world_left[:3, 3], self.T_world_right[:3, 3]])

    @property
    def baseline(self) -> float:
        """Distance between the optical centres in metres."""
        return float(np.linalg.norm(self.centers[1] - self.centers[0]))

    def project(self, points_world, margin: float = 0.0) -> np.ndarray:
        """(2, N, 2) pixels of ``points_world (N, 3)`` in (left, right); NaN where not seen.

        A point is not seen when it is behind (or nearly at) a camera or outside the image
        (less than ``margin`` pixels from the border).
        """
        return np.stack(
            [
                project_points(P, points_world, self.image_size, margin, K, k)
                for P, K, k in zip(self.P_world, (self.K_left, self.K_right), self.k1, strict=True)
            ]
        )


def rig_center_direction(azimuth: float, elevation: float) -> np.ndarray:
    """(3,) unit vector from the look-at point towards the rig (z up, azimuth from +x)."""
    ce = np.cos(elevation)
    return np.array([ce * np.cos(azimuth), ce * np.sin(azimuth), np.sin(elevation)])


def verging_rig(
    look_at,
    K_left,
    K_right,
    *,
    distance: float = 2.0,
    baseline: float = 0.4,
    azimuth: float = 0.0,
    elevation: float = np.deg2rad(25.0),
    aim_left=None,
    aim_right=None,
    roll_left: float = 0.0,
    roll_right: float = 0.0,
    image_size=DEFAULT_IMAGE_SIZE,
) -> StereoRig:
    """A stereo pair ``distance`` from ``look_at (3,)``, both cameras aimed at it.

    The rig centre is at ``look_at + distance * rig_center_direction(azimuth, elevation)``,
    the cameras ``baseline`` apart along the horizontal perpendicular to the viewing
    direction, left camera on the left. ``aim_left``/``aim_right (3,)`` override the points
    the cameras look at.
    """
    target = _vec3(look_at, "look_at")
    if not distance > 0 or not baseline > 0:
        raise ValueError(f"distance and baseline must be positive, got {distance!r}, {baseline!r}")
    back = rig_center_direction(azimuth, elevation)
    center = target + distance * back
    right = np.cross(-back, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("the rig cannot look straight down or up (|elevation| = 90°)")
    right /= np.linalg.norm(right)
    aim_left = target if aim_left is None else _vec3(aim_left, "aim_left")
    aim_right = target if aim_right is None else _vec3(aim_right, "aim_right")
    T_left = look_at_pose(center - baseline / 2 * right, aim_left, roll=roll_left)
    T_right = look_at_pose(center + baseline / 2 * right, aim_right, roll=roll_right)
    return StereoRig(K_left, K_right, T_left, T_right, image_size)


def default_rig(
    look_at,
    *,
    distance: float = 2.0,
    baseline: float = 0.4,
    focal: float = 1200.0,
    azimuth: float = 0.0,
    elevation: float = np.deg2rad(25.0),
    image_size=DEFAULT_IMAGE_SIZE,
) -> StereoRig:
    """A fixed, symmetric verging pair looking at ``look_at (3,)`` (principal points centred)."""
    w, h = _image_size(image_size)
    K = intrinsics(focal, focal, (w - 1) / 2, (h - 1) / 2)
    return verging_rig(
        look_at,
        K,
        K.copy(),
        distance=distance,
        baseline=baseline,
        azimuth=azimuth,
        elevation=elevation,
        image_size=(w, h),
    )


def random_rig(
    rng: np.random.Generator,
    look_at,
    distance=2.0,
    baseline=0.4,
    *,
    focal_range=(800.0, 1500.0),
    azimuth=None,
    elevation=None,
    principal_offset: float = 5.0,
    aspect_jitter: float = 0.01,
    roll_deg: float = 2.0,
    aim_jitter: float = 0.03,
    image_size=DEFAULT_IMAGE_SIZE,
) -> StereoRig:
    """A random but sensible verging stereo pair looking at ``look_at (3,)``.

    Each camera draws its focal length from ``focal_range``, an aspect ratio within
    ``1 ± aspect_jitter``, a principal point within ``principal_offset`` px of the image
    centre, zero skew, a roll within ``± roll_deg`` and an aim point within ``aim_jitter``
    metres of ``look_at``.

    Args:
        rng: random generator.
        distance, baseline: metres; a number, or a ``(low, high)`` range to draw from.
        azimuth, elevation: radians (see :func:`rig_center_direction`); drawn uniformly from
            (-pi, pi) and (10°, 40°) when None.
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError("rng must be a numpy.random.Generator")
    target = _vec3(look_at, "look_at")
    w, h = _image_size(image_size)
    lo, hi = (float(v) for v in focal_range)
    if not 0 < lo <= hi:
        raise ValueError(f"focal_range must be 0 < low <= high, got {focal_range!r}")

    def draw(v, what):
        if np.ndim(v) == 0:
            return float(v)
        if np.shape(v) != (2,) or not v[0] <= v[1]:
            raise ValueError(f"{what} must be a number or a (low, high) range, got {v!r}")
        return float(rng.uniform(v[0], v[1]))

    def camera():
        f = rng.uniform(lo, hi)
        aspect = 1.0 + rng.uniform(-aspect_jitter, aspect_jitter)
        c = np.array([(w - 1) / 2, (h - 1) / 2]) + rng.uniform(-principal_offset, principal_offset, 2)
        return intrinsics(f, f * aspect, c[0], c[1])

    roll = np.deg2rad(roll_deg)
    return verging_rig(
        target,
        camera(),
        camera(),
        distance=draw(distance, "distance"),
        baseline=draw(baseline, "baseline"),
        azimuth=rng.uniform(-np.pi, np.pi) if azimuth is None else float(azimuth),
        elevation=(rng.uniform(np.deg2rad(10), np.deg2rad(40)) if elevation is None else float(elevation)),
        aim_left=target + rng.normal(0.0, aim_jitter, 3),
        aim_right=target + rng.normal(0.0, aim_jitter, 3),
        roll_left=rng.uniform(-roll, roll),
        roll_right=rng.uniform(-roll, roll),
        image_size=(w, h),
    )


def _vec3(v, what) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{what} must be a finite (3,) vector, got shape {v.shape}")
    return v.copy()


def _mat(A, shape, what) -> np.ndarray:
    A = np.asarray(A, dtype=float)
    if A.shape != shape:
        raise ValueError(f"{what} must have shape {shape}, got {A.shape}")
    if not np.all(np.isfinite(A)):
        raise ValueError(f"{what} contains non-finite values")
    return A


def _pose(T, what) -> np.ndarray:
    T = _mat(T, (4, 4), what)
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{what} must be a rigid transform (rotation and translation)")
    return T


def _image_size(size) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"image_size must be (width, height), got {size!r}") from None
    if w < 2 or h < 2 or (w, h) != tuple(size):
        raise ValueError(f"image_size must be two positive integers, got {size!r}")
    return w, h
