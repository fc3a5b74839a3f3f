"""The marker plate bolted to the robot's flange (docs/method.md §7).

A plate perpendicular to the last joint axis and centred on it leaves joint 6 partly
unobservable (its markers only turn in their own plane about their centroid), so the default
plate is tilted about an axis perpendicular to the tool axis and pushed off that axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_TILT_DEG = 35.0


@dataclass
class MarkerPlate:
    """Markers rigidly attached to the flange.

    Attributes:
        points_flange: (M, 3) marker centres in the flange frame (z = tool axis), metres.
        T_flange_plate: (4, 4) pose of the plate (its z = plate normal) in the flange frame,
            for drawing.
        width: edge length of the square plate in metres (for drawing).
    """

    points_flange: np.ndarray
    T_flange_plate: np.ndarray = None  # type: ignore[assignment]  # None: the flange frame (set in __post_init__)
    width: float = 0.0

    def __post_init__(self):
        p = np.asarray(self.points_flange, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
            raise ValueError(f"points_flange must have shape (M, 3), got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError("points_flange contains non-finite values")
        self.points_flange = p
        T = np.eye(4) if self.T_flange_plate is None else np.asarray(self.T_flange_plate, float)
        if T.shape != (4, 4):
            raise ValueError(f"T_flange_plate must have shape (4, 4), got {T.shape}")
        self.T_flange_plate = T

    @property
    def n_markers(self) -> int:
        return int(self.points_flange.shape[0])

    def points_world(self, T_world_flange) -> np.ndarray:
        """(M, 3) marker positions for a flange pose ``T_world_flange (4, 4)``."""
        T = np.asarray(T_world_flange, dtype=float)
        if T.shape != (4, 4):
            raise ValueError(f"T_world_flange must have shape (4, 4), got {T.shape}")
        return self.points_flange @ T[:3, :3].T + T[:3, 3]


def default_plate_normal() -> np.ndarray:
    """(3,) unit normal (the markers' side) of the default plate in the flange frame."""
    return rotation_y(np.deg2rad(DEFAULT_TILT_DEG))[:, 2]


def rotation_y(angle: float) -> np.ndarray:
    """(3, 3) rotation about y by ``angle`` radians."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def default_plate(
    n_markers: int = 4,
    rng: np.random.Generator | None = None,
    *,
    width: float = 0.11,
    standoff: float = 0.07,
    tilt_deg: float = DEFAULT_TILT_DEG,
    off_axis: float = 0.03,
    non_coplanar: bool = False,
    jitter: float = 0.003,
    side: int = 1,
) -> MarkerPlate:
    """A square marker plate, tilted and off the last joint axis.

    The plate centre sits ``standoff`` along the tool axis (flange z) and ``off_axis`` along
    flange x; the plate is turned by ``tilt_deg`` about flange y. Markers lie on the circle
    through the square's corners (so 4 markers are the corners and no 3 are collinear).

    Args:
        n_markers: number of markers M >= 3.
        rng: when given, each marker is moved by up to ``jitter`` metres within the plate and
            the marker circle turned at random, so the plate is not perfectly symmetric.
        width: plate edge in metres (~0.10–0.12).
        standoff: distance of the plate centre from the flange along the tool axis.
        tilt_deg: tilt of the plate about the flange y axis in degrees.
        off_axis: distance of the plate centre from the tool axis.
        non_coplanar: raise every other marker by ``width / 4`` out of the plate plane.
        side: +1 mounts the plate on the flange's +z side (the usual tool axis), -1 on its -z
            side (flanges whose z points back into the arm), turned half a turn about x.

    Returns:
        MarkerPlate with ``points_flange (M, 3)``.
    """
    if int(n_markers) != n_markers or n_markers < 3:
        raise ValueError(f"n_markers must be an integer >= 3, got {n_markers!r}")
    if not width > 0:
        raise ValueError(f"width must be positive, got {width!r}")
    n = int(n_markers)
    phase = np.pi / 4 if rng is None else np.pi / 4 + rng.uniform(-0.2, 0.2)
    angles = phase + 2 * np.pi * np.arange(n) / n
    radius = width / 2 * (np.sqrt(2.0) if n == 4 else 0.95)
    p = np.stack([radius * np.cos(angles), radius * np.sin(angles), np.zeros(n)], axis=1)
    if rng is not None and jitter > 0:
        p[:, :2] += rng.uniform(-jitter, jitter, (n, 2))
    if non_coplanar:
        p[1::2, 2] = width / 4
    if side not in (1, -1):
        raise ValueError(f"side must be +1 or -1, got {side!r}")
    T = np.eye(4)
    T[:3, :3] = rotation_y(np.deg2rad(tilt_deg))
    T[:3, 3] = [off_axis, 0.0, standoff]
    if side == -1:
        T = np.diag([1.0, -1.0, -1.0, 1.0]) @ T
    points = p @ T[:3, :3].T + T[:3, 3]
    return MarkerPlate(points_flange=points, T_flange_plate=T, width=float(width))
