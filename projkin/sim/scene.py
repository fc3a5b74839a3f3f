"""A simulated scene: a robot carrying a marker plate, watched by a stereo rig."""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import numpy as np

from projkin.sim import rig as _rig
from projkin.sim.markers import MarkerPlate, default_plate
from projkin.sim.rig import StereoRig, default_rig
from projkin.sim.robot import SimRobot, load_robot, robot_from_urdf


@dataclass
class SimScene:
    """Robot + marker plate + stereo rig; ``observe`` plays the cameras and the tracker.

    Attributes:
        robot, plate, rig: the parts.
        max_view_angle_deg: when set, a marker is not seen by a camera that looks at the plate
            more than this angle away from the plate normal (the plate's back or grazing
            views); None (default) sees markers from every side, as bright spheres.
    """

    robot: SimRobot
    plate: MarkerPlate
    rig: StereoRig
    max_view_angle_deg: float | None = None

    @property
    def n_markers(self) -> int:
        return self.plate.n_markers

    @property
    def image_size(self) -> tuple[int, int]:
        return self.rig.image_size

    def markers_world(self, q) -> np.ndarray:
        """(M, 3) world marker positions at configuration ``q (n,)``."""
        return self.plate.points_world(self.robot.T_world_flange(q))

    def observe(
        self, q, sigma: float = 0.0, rng: np.random.Generator | None = None, margin: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Marker images at configuration ``q (n,)``.

        Args:
            sigma: standard deviation in pixels of Gaussian noise added to each coordinate.
            rng: generator for the noise (a fresh one when None and ``sigma > 0``).
            margin: pixels a marker must keep from the border to count as seen.

        Returns:
            ``(left (M, 2), right (M, 2))`` pixels, NaN for markers not seen (behind a camera
            or outside the image; visibility is decided before the noise is added).
        """
        if not (isinstance(sigma, (int, float, np.number)) and np.isfinite(sigma) and sigma >= 0):
            raise ValueError(f"sigma must be a non-negative number, got {sigma!r}")
        T = self.robot.T_world_flange(q)
        points = self.plate.points_world(T)
        uv = self.rig.project(points, margin=margin)
        if self.max_view_angle_deg is not None:
            normal = T[:3, :3] @ self.plate.T_flange_plate[:3, 2]
            to_cam = self.rig.centers[:, None, :] - points[None]  # (2, M, 3)
            cos = to_cam @ normal / np.linalg.norm(to_cam, axis=-1)
            uv[cos < np.cos(np.deg2rad(self.max_view_angle_deg))] = np.nan
        if sigma > 0:
            rng = np.random.default_rng() if rng is None else rng
            uv = uv + rng.normal(0.0, sigma, uv.shape)  # NaN stays NaN
        return uv[0], uv[1]

    def visible(self, q, margin: float = 0.0) -> np.ndarray:
        """(M,) bool: marker seen in both images at ``q (n,)``."""
        left, right = self.observe(q, margin=margin)
        return np.isfinite(left).all(-1) & np.isfinite(right).all(-1)


def rig_view_direction(robot: SimRobot, plate: MarkerPlate, q=None) -> tuple[float, float]:
    """``(azimuth, elevation)`` radians of a rig the plate faces at ``q`` (default reference).

    The rig looks along the plate normal, seen 15–35° from above; when the normal is
    nearly vertical, it stands in front of the robot (along the flange's direction from the
    base axis).
    """
    q = robot.q_reference if q is None else q
    T = robot.T_world_flange(q)
    normal = T[:3, :3] @ plate.T_flange_plate[:3, 2]
    horizontal = normal[:2] if np.hypot(*normal[:2]) > 0.3 else T[:2, 3]
    if np.hypot(*horizontal) < 1e-3:  # flange above the base: any direction; take +x
        horizontal = np.array([1.0, 0.0])
    azimuth = float(np.arctan2(horizontal[1], horizontal[0]))
    elevation = float(np.clip(np.arcsin(np.clip(normal[2], -1, 1)), np.deg2rad(15), np.deg2rad(35)))
    return azimuth, elevation


def tool_side(robot: SimRobot, *, margin: float = 0.05) -> int:
    """+1 when the flange's z is the tool axis (the usual case), -1 for a flange frame whose z
    points back into the arm: the arm's other joints lie on average more than ``margin`` metres
    along +z and what the last link carries (a hand, a gripper) reaches ``margin`` farther along
    -z than along +z (the Kinova's and Talos' wrists), at the reference pose."""
    q = robot.q_reference
    T_inv = np.linalg.inv(robot.T_world_flange(q))
    J = robot.joint_placements(q)
    if len(J) < 2:
        return 1
    z = np.array([(T_inv @ T)[2, 3] for T in J[:-1]])
    if z.mean() > margin and flange_clearance(robot, -1) > flange_clearance(robot, 1) + margin:
        return -1
    return 1


def flange_clearance(robot: SimRobot, side: int = 1) -> float:
    """How far (metres, along ``side`` times the flange's z) the visual geometry carried by the
    last joint reaches beyond the flange: a hand, a gripper's fingers, a tool. 0 without visuals.

    Meshes are measured by their vertices, primitives by their extent along that axis.
    """
    vm = robot.visual_model
    if vm is None:
        return 0.0
    q = robot.q_reference
    T_inv = np.linalg.inv(robot.T_world_flange(q))
    placements = robot.geometry_placements(q)
    joint = robot.model.frames[robot.flange_frame_id].parentJoint
    reach = 0.0
    for g in vm.geometryObjects:
        if g.parentJoint != joint:
            continue
        T = np.diag([1.0, 1.0, float(side), 1.0]) @ T_inv @ placements[g.name]
        points = _geometry_points(g)
        if points is None:  # a primitive: its extent along the flange's z
            z = T[2, 3] + _extent_along(g.geometry, T[2, :3])
        else:
            z = float((points @ T[2, :3] + T[2, 3]).max())
        reach = max(reach, z)
    return float(reach)


def _geometry_points(g) -> np.ndarray | None:
    """(N, 3) vertices of a mesh geometry in its own frame (as loaded, scale applied), None for
    a primitive."""
    if not type(g.geometry).__name__.startswith("BVH"):
        return None
    vertices = getattr(g.geometry, "vertices", None)
    if vertices is not None:  # the mesh Pinocchio already loaded (scaled)
        return np.asarray(vertices(), float).reshape(-1, 3)
    path = getattr(g, "meshPath", "")
    try:
        import trimesh

        mesh = cast("trimesh.Trimesh", trimesh.load(path, force="mesh"))  # force="mesh": one Trimesh
        return np.asarray(mesh.vertices, float) * np.asarray(g.meshScale, float)
    except (ValueError, OSError):  # an unreadable mesh: fall back to nothing rather than fail the scene
        return None


def _extent_along(geometry, d: np.ndarray) -> float:
    """Half-extent of a primitive (centred, axis along its own z) along unit direction ``d`` (3,)
    given in its own frame; a sphere's radius for an unknown kind's ``radius``, else 0."""
    kind = type(geometry).__name__
    dz = abs(float(d[2]))
    if kind == "Sphere":
        return float(geometry.radius)
    if kind == "Cylinder":
        return float(geometry.halfLength * dz + geometry.radius * np.sqrt(max(1.0 - dz * dz, 0.0)))
    if kind == "Capsule":
        return float(geometry.halfLength * dz + geometry.radius)
    if kind == "Box":
        return float(np.abs(d) @ np.asarray(geometry.halfSide, float))
    return float(getattr(geometry, "radius", 0.0))


def plate_standoff(
    robot: SimRobot,
    *,
    side: int = 1,
    width: float = 0.11,
    tilt_deg: float | None = None,
    default: float = 0.07,
    clearance: float = 0.01,
) -> float:
    """Distance of the plate's centre from the flange along the tool axis: ``default`` unless the
    tilted plate's nearest corner would then come within ``clearance`` of what the last link
    carries (:func:`flange_clearance`: a hand, a gripper's fingers) — which would hide its
    markers —, then as far out as needed."""
    from projkin.sim.markers import DEFAULT_TILT_DEG

    tilt = np.deg2rad(DEFAULT_TILT_DEG if tilt_deg is None else tilt_deg)
    half_depth = 0.5 * width * np.sqrt(2.0) * abs(np.sin(tilt))  # the square's corner, tilted
    return float(max(default, flange_clearance(robot, side) + half_depth + clearance))


def make_scene(
    robot_name: str = "rx90",
    rng: np.random.Generator | None = None,
    random_rig: bool = False,
    *,
    n_markers: int = 4,
    non_coplanar: bool = False,
    distance: float = 2.0,
    robot: SimRobot | None = None,
    plate: MarkerPlate | None = None,
    max_view_angle_deg: float | None = None,
    urdf: str | None = None,
    ee: str | None = None,
) -> SimScene:
    """A scene whose rig looks at the marker plate at the robot's reference configuration.

    The rig stands ``distance`` from the plate centre, on the side the plate faces
    (:func:`rig_view_direction`).

    Args:
        robot_name: one of ``ROBOT_NAMES`` (``"rx90"``, ``"ur5"``, ``"random6r"`` and the
            example-robot-data arms; ignored when ``robot`` or ``urdf`` is given).
        rng: generator for the random robot, the random rig and a jittered plate; with None,
            the rx90/ur5 scene with the default rig is deterministic.
        random_rig: draw the rig with :func:`projkin.sim.rig.random_rig` (focal 800–1500 px,
            view direction within ±0.4 rad of the default one, baseline 0.3–0.5 m) instead
            of the fixed :func:`projkin.sim.rig.default_rig` (focal 1200 px, baseline 0.4 m).
        n_markers, non_coplanar: passed to :func:`default_plate`.
        distance: metres from the rig to the plate.
        robot, plate: use these instead of loading/making them.
        max_view_angle_deg: see :class:`SimScene`.
        urdf, ee: a URDF file and the link carrying the plate (`robot_from_urdf`).
    """
    if robot is None and urdf is not None:
        robot = robot_from_urdf(urdf, ee=ee)
    if robot is None:
        if robot_name == "random6r" and rng is None:
            rng = np.random.default_rng()
        robot = load_robot(robot_name, rng=rng)
    if plate is None:
        # on the tool's side of the flange, clear of a hand or tool the last link carries
        # (decided from the arm's geometry)
        side = tool_side(robot)
        plate = default_plate(
            n_markers,
            rng=rng if random_rig else None,
            non_coplanar=non_coplanar,
            standoff=plate_standoff(robot, side=side),
            side=side,
        )
    look_at = plate.points_world(robot.T_world_flange(robot.q_reference)).mean(axis=0)
    azimuth, elevation = rig_view_direction(robot, plate)
    if random_rig:
        rng = np.random.default_rng() if rng is None else rng
        rig = _rig.random_rig(
            rng,
            look_at,
            distance=distance,
            baseline=(0.3, 0.5),
            azimuth=azimuth + rng.uniform(-0.4, 0.4),
            elevation=np.clip(elevation + rng.uniform(-0.2, 0.2), np.deg2rad(5), np.deg2rad(45)),
        )
    else:
        rig = default_rig(look_at, distance=distance, azimuth=azimuth, elevation=elevation)
    return SimScene(robot=robot, plate=plate, rig=rig, max_view_angle_deg=max_view_angle_deg)
