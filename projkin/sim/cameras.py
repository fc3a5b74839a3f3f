"""More cameras and cameras that move: a third (fourth, ...) camera beside the stereo rig, a
bumped tripod, a camera drifting during a run — the ground truth of `projkin reregister` and
the servo's camera tracking (docs/interface.md, "More than two cameras", "Cameras that move")."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from projkin.sim.rig import intrinsics, look_at_pose, project_points, projection_matrix
from projkin.sim.scene import SimScene


@dataclass
class SimCamera:
    """One more pinhole camera of a scene (OpenCV frame, ``T_world_cam`` camera to world)."""

    K: np.ndarray
    T_world_cam: np.ndarray

    @property
    def P(self) -> np.ndarray:
        """(3, 4) camera matrix on world points."""
        return projection_matrix(self.K, self.T_world_cam)

    def observe(self, scene: SimScene, q, sigma: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
        """(M, 2) marker images at configuration ``q (n,)`` (NaN where not seen), noise σ px."""
        uv = project_points(self.P, scene.markers_world(q), scene.image_size)
        if sigma > 0:
            uv = uv + (np.random.default_rng() if rng is None else rng).normal(0.0, sigma, uv.shape)
        return uv


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about the unit ``axis (3,)`` (Rodrigues)."""
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    W = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * W + (1 - np.cos(angle)) * W @ W


def bump_pose(T_world_cam: np.ndarray, angle_deg: float, shift_m: float, rng: np.random.Generator) -> np.ndarray:
    """(4, 4) the pose turned by ``angle_deg`` about a random axis through the camera centre and
    moved ``shift_m`` metres in a random direction (a knocked tripod)."""
    R = rotation(rng.normal(size=3), np.deg2rad(angle_deg))
    d = rng.normal(size=3)
    T = np.array(T_world_cam, dtype=float)
    out = T.copy()
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + shift_m * d / np.linalg.norm(d)
    return out


def bumped(scene: SimScene, camera: str, angle_deg: float, shift_m: float, rng: np.random.Generator) -> SimScene:
    """A copy of ``scene`` whose ``camera`` ("left" or "right") was bumped (`bump_pose`)."""
    if camera not in ("left", "right"):
        raise ValueError(f"camera: expected 'left' or 'right', got {camera!r}")
    rig = dataclasses.replace(scene.rig)
    key = f"T_world_{camera}"
    setattr(rig, key, bump_pose(getattr(scene.rig, key), angle_deg, shift_m, rng))
    return dataclasses.replace(scene, rig=rig)


def extra_camera(
    scene: SimScene,
    rng: np.random.Generator,
    *,
    distance: float = 1.8,
    focal: float = 1100.0,
    elevation_deg: float = 55.0,
    azimuth_offset_deg: float = 60.0,
) -> SimCamera:
    """A camera looking at the plate (at the reference configuration) from higher up and to the
    side of the stereo pair: another view of the same markers."""
    look_at = scene.markers_world(scene.robot.q_reference).mean(axis=0)
    rig_dir = scene.rig.centers.mean(axis=0) - look_at
    az = np.arctan2(rig_dir[1], rig_dir[0]) + np.deg2rad(azimuth_offset_deg + rng.uniform(-10, 10))
    el = np.deg2rad(elevation_deg + rng.uniform(-5, 5))
    position = look_at + distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    w, h = scene.image_size
    K = intrinsics(focal, focal, (w - 1) / 2, (h - 1) / 2)
    return SimCamera(K, look_at_pose(position, look_at + rng.normal(0.0, 0.02, 3)))
