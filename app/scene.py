"""The lab's 3D scene in Viser: the arm (posed by Pinocchio), its marker plate, the two camera
frustums with their live images, and the reconstructed projective frame.

One source of truth: every link is placed with ``SimRobot.geometry_placements(q)`` — Pinocchio's
placements of the URDF's visual geometry — and the cameras with the rig's ``T_world_camera``.

The projective frame (triangulated markers, the joint axes as kernel lines ``ker Ĥᵢ(q)``, the
model's predicted markers ``H(q) M₀``) is drawn through one 4×4 ``T_draw_proj``: the fitted
alignment to the world (so it sits on the real arm when the model is good) or, with the "raw"
toggle, a mere similarity that shows the frame as reconstructed, beside the arm.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import trimesh
import viser

from app import viser_compat
from app.align import apply_h, line_segment
from app.lab import Lab
from app.lab_worker import Encoded
from projkin.geometry.joints import REVOLUTE, exponentials_of
from projkin.geometry.kinematics import chain_constants, markers_at
from projkin.geometry.rotations import axis_line
from projkin.geometry.stereo import triangulate

if TYPE_CHECKING:
    from projkin.geometry.kinematics import ChainConstants
    from projkin.model import ProjectiveModel
    from projkin.sim.robot import SimRobot
    from projkin.sim.scene import SimScene

# RGB colours shared with the image overlays (app.render) where they mean the same thing.
COLOR_TRIANGULATED = (80, 255, 80)
COLOR_PREDICTED = (60, 200, 255)
COLOR_TARGET = (255, 70, 200)
COLOR_AXIS = (255, 140, 0)
COLOR_TRUE_AXIS = (120, 120, 120)
COLOR_METRIC_AXIS = (200, 40, 200)  # the metric upgrade's recovered axes
COLOR_TRIAL = (255, 210, 60)

#: Where the raw projective frame is drawn (world metres), when shown raw.
RAW_FRAME_SIZE = 0.35


def _pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz, position) of a 4×4 pose, as Viser scene nodes take them."""
    return quaternion_wxyz(T[:3, :3]), T[:3, 3].copy()


def set_pose(handle, T: np.ndarray) -> None:
    """Pose a scene node from a 4×4, sending only the parts that changed.

    The arm's links move at every servo period, for every lab: Viser's own setters compare each
    value with ``np.allclose`` and cast it again, which costs more than the message itself. Here
    the comparison is on plain floats and the node's messages are queued directly (the public
    setters stand in if this Viser's handles differ).
    """
    wxyz, pos = _pose(T)
    viser_compat.set_transform(handle, wxyz, pos)


def set_position(handle, position: np.ndarray) -> None:
    """Move a scene node (e.g. a label) to ``position`` (3,), as :func:`set_pose` does."""
    viser_compat.set_transform(handle, None, np.asarray(position, float))


def set_points(handle, points: np.ndarray) -> None:
    """Assign a scene node's ``points`` array (point cloud, line segments), sending it only when
    it changed.

    Several nodes per lab change at every servo period: Viser's generic setter works out each
    value's cast from the type hints anew (``npt.NDArray[...]`` subscripted per assignment),
    which costs more than the message. Here the value is cast to the stored array's dtype and
    the node's update is queued as that setter would (the setter stands in if this Viser's
    handles differ; `app.viser_compat.set_points`).
    """
    viser_compat.set_points(handle, points)


def quaternion_wxyz(R: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) of a (3, 3) rotation matrix, w >= 0.

    Shepperd's method: the largest of 1 + trace and the 1 ± 2 R_ii − trace terms under the
    square root, so it stays accurate near 180°. Per scene update it runs once per link: the
    generic ``SO3.from_matrix`` costs ~20× as much.
    """
    R = np.asarray(R, float)
    m00, m11, m22 = R[0, 0], R[1, 1], R[2, 2]
    tr = m00 + m11 + m22
    if tr > 0.0:
        w = 0.5 * np.sqrt(1.0 + tr)
        k = 0.25 / w
        q = (w, (R[2, 1] - R[1, 2]) * k, (R[0, 2] - R[2, 0]) * k, (R[1, 0] - R[0, 1]) * k)
    elif m00 >= m11 and m00 >= m22:
        x = 0.5 * np.sqrt(max(1.0 + m00 - m11 - m22, 0.0))
        k = 0.25 / x
        q = ((R[2, 1] - R[1, 2]) * k, x, (R[0, 1] + R[1, 0]) * k, (R[0, 2] + R[2, 0]) * k)
    elif m11 >= m22:
        y = 0.5 * np.sqrt(max(1.0 - m00 + m11 - m22, 0.0))
        k = 0.25 / y
        q = ((R[0, 2] - R[2, 0]) * k, (R[0, 1] + R[1, 0]) * k, y, (R[1, 2] + R[2, 1]) * k)
    else:
        z = 0.5 * np.sqrt(max(1.0 - m00 - m11 + m22, 0.0))
        k = 0.25 / z
        q = ((R[1, 0] - R[0, 1]) * k, (R[0, 2] + R[2, 0]) * k, (R[1, 2] + R[2, 1]) * k, z)
    wxyz = np.array(q)
    wxyz /= np.linalg.norm(wxyz)
    return -wxyz if wxyz[0] < 0 else wxyz


@functools.lru_cache(maxsize=64)
def _load_mesh(path: str) -> trimesh.Trimesh | None:
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception:  # a missing or unreadable mesh: draw the link without it
        return None
    return mesh if isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) else None


def geometry_mesh(geometry_object) -> trimesh.Trimesh | None:
    """A trimesh for one Pinocchio visual GeometryObject (mesh file or primitive shape)."""
    shape = geometry_object.geometry
    kind = type(shape).__name__
    if kind == "Cylinder":
        return trimesh.creation.cylinder(radius=shape.radius, height=2 * shape.halfLength, sections=24)
    if kind == "Box":
        return trimesh.creation.box(extents=2 * np.asarray(shape.halfSide))
    if kind == "Sphere":
        return trimesh.creation.icosphere(subdivisions=2, radius=shape.radius)
    if kind == "Capsule":
        return trimesh.creation.capsule(radius=shape.radius, height=2 * shape.halfLength)
    path = str(getattr(geometry_object, "meshPath", "") or "")
    if path and path.upper() not in ("BOX", "CYLINDER", "SPHERE", "CAPSULE"):
        mesh = _load_mesh(path)
        if mesh is not None:
            mesh = mesh.copy()
            mesh.apply_scale(np.asarray(geometry_object.meshScale, float))
            return mesh
    return None


@dataclass
class _RobotNodes:
    name: str
    meshes: dict  # geometry name -> MeshHandle (a child of its link's frame)
    links: dict  # geometry name whose pose moves the link -> FrameHandle of that link


class LabScene:
    """Creates and updates the Viser scene of a :class:`~app.lab.Lab`."""

    def __init__(self, server: viser.ViserServer, lab: Lab) -> None:
        self.server = server
        self.lab = lab
        self.show_projective = True
        self.raw_frame = False
        self.show_true_axes = True
        self.show_trial_points = True
        s = server.scene
        s.set_up_direction("+z")
        s.add_grid(
            "/ground",
            width=4.0,
            height=4.0,
            cell_size=0.25,
            plane="xy",
            cell_color=(200, 200, 200),
            section_color=(150, 150, 150),
        )
        self._robot: _RobotNodes | None = None
        self.frustums: list = []
        self._world: SimScene | None = None  # the SimScene drawn (held, not its id(): ids get reused)
        self._build_world()
        # The projective frame: all under one node so the toggle hides it at once.
        self.proj_root = s.add_frame("/projective", show_axes=False)

        def cloud(name: str, colors, size: float, shape: str):
            return s.add_point_cloud(
                f"/projective/{name}",
                np.zeros((0, 3), np.float32),
                colors=colors,
                point_size=size,
                point_shape=shape,  # type: ignore[arg-type]
                precision="float32",
            )

        self.pc_triangulated = cloud("triangulated", COLOR_TRIANGULATED, 0.018, "circle")
        self.pc_predicted = cloud("predicted", COLOR_PREDICTED, 0.03, "diamond")
        self.pc_targets = cloud("targets", COLOR_TARGET, 0.03, "square")
        self.pc_trials = cloud("trial_points", COLOR_TRIAL, 0.008, "circle")
        # Reads leftwards from above the plate: the arm stands on the canvas's right, next to
        # the controls, which would cut a label centred on it.
        self.frame_label = s.add_label("/projective/label", "projective frame", anchor="bottom-right")
        self.axes_nodes: viser.LineSegmentsHandle | None = None
        self.true_axes_nodes: viser.LineSegmentsHandle | None = None
        self.metric_axes_nodes: viser.LineSegmentsHandle | None = None
        self._model: ProjectiveModel | None = None  # the model whose cached drawings we hold
        # (chain constants, (n, 2, 4) joint axes at zero) of the model drawn
        self._axes0: tuple[ChainConstants, np.ndarray] | None = None
        # (robot, q bytes, the arm's joint axes there)
        self._true_axes_at: tuple[SimRobot, bytes, tuple[np.ndarray, np.ndarray]] | None = None
        self._raw_T: np.ndarray | None = None
        self._trial_points_proj: np.ndarray | None = None
        self._static_key: tuple | None = None  # (targets, T_draw_proj bytes) that pc_targets / pc_trials show

    # --- World (rebuilt on Reset when robot or rig change) -----------------------------------

    def _build_world(self) -> None:
        lab, s = self.lab, self.server.scene
        robot = lab.robot
        if self._robot is not None:
            for h in list(self._robot.meshes.values()) + list(self._robot.links.values()):
                h.remove()
        meshes, links = {}, {}
        palette = [(230, 230, 235), (255, 150, 40)]
        if robot.visual_model is not None:
            # The meshes of one link move together: one frame per link (posed at every update),
            # its meshes fixed in it, so a link of several meshes costs one pose, not several.
            placements = robot.geometry_placements(robot.q_reference)
            first: dict[int, str] = {}  # parent joint -> the geometry that poses its link
            for k, g in enumerate(robot.visual_model.geometryObjects):
                mesh = geometry_mesh(g)
                if mesh is None:
                    continue
                name, joint = str(g.name), int(getattr(g, "parentJoint", k))
                if joint not in first:
                    first[joint] = name
                    links[name] = s.add_frame(f"/robot/link{joint}", show_axes=False)
                    set_pose(links[name], placements[name])
                T_local = np.linalg.inv(placements[first[joint]]) @ placements[name]
                rgba = np.asarray(g.meshColor, float)
                default_color = np.allclose(rgba[:3], 0.9) or rgba[3] <= 0
                red, green, blue = (int(255 * c) for c in rgba[:3])
                color = palette[k % 2] if default_color else (red, green, blue)
                wxyz, pos = _pose(T_local)
                meshes[name] = s.add_mesh_simple(
                    f"/robot/link{joint}/{name}",
                    mesh.vertices.astype(np.float32),
                    mesh.faces.astype(np.uint32),
                    color=color,
                    opacity=None,
                    flat_shading=False,
                    wxyz=wxyz,
                    position=pos,
                )
        self._robot = _RobotNodes(robot.name, meshes, links)
        plate = lab.scene.plate
        w = max(float(plate.width), 0.05)
        self.plate_node = s.add_box("/plate", dimensions=(w, w, 0.004), color=(60, 60, 70))
        r = lab.render_config.marker_radius_m
        # The markers are children of the plate (fixed on it): one pose per update moves them all.
        q0 = robot.q_reference
        T_plate = robot.T_world_flange(q0) @ plate.T_flange_plate
        X = lab.scene.markers_world(q0)
        local = (X - T_plate[:3, 3]) @ T_plate[:3, :3]
        self.marker_nodes = [
            s.add_icosphere(
                f"/plate/markers/{m}", radius=r, color=(250, 250, 250), subdivisions=2, position=tuple(local[m])
            )
            for m in range(lab.scene.n_markers)
        ]
        for f in self.frustums:
            f.remove()
        W, H = lab.image_size
        self.frustums = []
        cameras = [*zip(lab.views, ("left", "right"), strict=True), *zip(lab.extra_views, lab.extra_names, strict=True)]
        for c, (view, name) in enumerate(cameras):
            fy = view.K[1, 1]
            wxyz, pos = _pose(view.T_world_camera)
            self.frustums.append(
                s.add_camera_frustum(
                    f"/cameras/{name}",
                    fov=float(2 * np.arctan2(H / 2, fy)),
                    aspect=W / H,
                    scale=0.18,
                    color=((40, 120, 255), (255, 80, 80), (60, 170, 90))[min(c, 2)],
                    wxyz=wxyz,
                    position=pos,
                    thickness=0.004,
                )
            )
            # Left camera's label to its left, the right one's to its right (camera x points
            # right): the two never overlap, however short the baseline.
            side = -1.0 if c == 0 else 1.0
            s.add_label(
                f"/cameras/{name}/label",
                f"{name} camera",
                position=(0.06 * side, -0.10, 0.0),
                anchor="bottom-right" if c == 0 else "bottom-left",
            )
        self._world = lab.scene

    # --- Per-frame update --------------------------------------------------------------------

    def T_draw_proj(self) -> np.ndarray | None:
        """The 4×4 that draws projective points: aligned to the world, or raw beside the arm."""
        st = self.lab.state
        if st.model is None:
            return None
        if not self.raw_frame and st.T_world_proj is not None:
            return st.T_world_proj
        return self._raw_similarity()

    def _raw_similarity(self) -> np.ndarray:
        """Scale and shift only: the model's own frame as reconstructed (projectively distorted,
        as the fit left it), sized to fit and put beside the arm."""
        st = self.lab.state
        if self._model is not st.model or self._raw_T is None:
            q = st.trials.q if st.trials is not None else np.asarray(st.q)[None]
            X = markers_at(st.model.operators, st.model.markers, q).reshape(-1, 4)
            x = X[:, :3] / X[:, 3:]
            c = np.nanmean(x, axis=0)
            spread = np.sqrt(np.nanmean(np.sum((x - c) ** 2, axis=1)))
            s = RAW_FRAME_SIZE / max(spread, 1e-12)
            # Beside the arm, as seen from the default viewpoint (which looks from the side).
            plate = self.lab.scene.markers_world(self.lab.robot.q_reference).mean(axis=0)
            view_pos, _ = default_camera_pose(self.lab)
            side = np.cross(view_pos - plate, [0.0, 0.0, 1.0])
            side[2] = 0.0
            side /= max(np.linalg.norm(side), 1e-9)
            anchor = plate + 0.9 * side + np.array([0.0, 0.0, 0.3])
            T = np.eye(4)
            T[:3, :3] *= s
            T[:3, 3] = anchor - s * c
            self._raw_T = T
        return self._raw_T

    def update(self, frame_images: list[np.ndarray] | None = None) -> None:
        """Pose everything for the lab's current state; ``frame_images`` go on the frustums."""
        lab = self.lab
        if self._world is not None and self._world is not lab.scene and self._world.robot is lab.scene.robot:
            for f, view in zip(self.frustums, (*lab.views, *lab.extra_views), strict=True):
                f.wxyz, f.position = _pose(view.T_world_camera)  # a camera moved (bumped, drifting)
            self._world = lab.scene
        if self._world is not lab.scene:
            self._model = None
            self._build_world()
        assert self._robot is not None  # made by _build_world
        q = lab.shown_q()  # the timeline's period when scrubbing, else the live configuration
        for name, T in lab.robot.geometry_placements(q).items():
            h = self._robot.links.get(name)
            if h is not None:
                set_pose(h, T)
        T_flange = lab.robot.T_world_flange(q)
        set_pose(self.plate_node, T_flange @ lab.scene.plate.T_flange_plate)
        if frame_images is not None:
            for f, img in zip(self.frustums, frame_images, strict=True):
                if isinstance(img, Encoded):  # encoded in the lab's worker process: sent as they are
                    viser_compat.set_frustum_jpeg(f, img.data)
                else:
                    f.image = img
        self._update_true_axes(q)
        self._update_metric_axes(q)
        self._update_projective(q)

    def _update_true_axes(self, q: np.ndarray) -> None:
        show = self.show_true_axes and not self.raw_frame
        if not show:
            if self.true_axes_nodes is not None:
                self.true_axes_nodes.visible = False
            return
        p, d = self._true_axes(q)
        segs = np.stack([p - 0.15 * d, p + 0.15 * d], axis=1).astype(np.float32)
        if self.true_axes_nodes is None or len(self.true_axes_nodes.points) != len(segs):
            if self.true_axes_nodes is not None:
                self.true_axes_nodes.remove()
            self.true_axes_nodes = self.server.scene.add_line_segments(
                "/truth/axes", segs, colors=COLOR_TRUE_AXIS, thickness=0.005
            )
        else:
            set_points(self.true_axes_nodes, segs)
        self.true_axes_nodes.visible = True

    def _update_metric_axes(self, q: np.ndarray) -> None:
        """The robot recovered by the metric upgrade (its joint axes), drawn over the real one."""
        st = self.lab.state
        if st.metric is None or st.T_world_metric is None:
            if self.metric_axes_nodes is not None:
                self.metric_axes_nodes.visible = False
            return
        scale, R, t = st.T_world_metric
        p, d = st.metric.axes_at(q)
        p, d = scale * p @ R.T + t, d @ R.T
        segs = np.stack([p - 0.2 * d, p + 0.2 * d], axis=1).astype(np.float32)
        if self.metric_axes_nodes is None or len(self.metric_axes_nodes.points) != len(segs):
            if self.metric_axes_nodes is not None:
                self.metric_axes_nodes.remove()
            self.metric_axes_nodes = self.server.scene.add_line_segments(
                "/metric/axes", segs, colors=COLOR_METRIC_AXIS, thickness=0.008
            )
        else:
            set_points(self.metric_axes_nodes, segs)
        self.metric_axes_nodes.visible = True

    def _update_projective(self, q: np.ndarray) -> None:
        st = self.lab.state
        T = self.T_draw_proj() if self.show_projective else None
        self.proj_root.visible = T is not None
        if T is None:
            return
        model = st.model
        sim = self.lab.on_this_rig  # uploaded trials of another rig: the arm says nothing about them
        if not sim:
            # A model of another rig (uploaded trials): draw it at its own reference
            # configuration; the simulated arm's joints and images say nothing about it.
            q = model.reference_q if model.reference_q is not None else np.zeros(model.n_joints)
        if self._model is not model:
            self._model = model
            self._raw_T = None
            self._trial_points_proj = None
            self._static_key = None
            T = self.T_draw_proj()
            assert T is not None  # the same model
            if st.trials is not None:
                vis = st.trials.visible()
                if vis.any():
                    self._trial_points_proj = triangulate(
                        model.P_left, model.P_right, st.trials.left[vis], st.trials.right[vis]
                    )

        def tri(uv: np.ndarray | None) -> np.ndarray:
            if uv is None:
                return np.zeros((0, 3), np.float32)
            ok = np.isfinite(uv[0]).all(-1) & np.isfinite(uv[1]).all(-1)
            if not ok.any():
                return np.zeros((0, 3), np.float32)
            X = triangulate(model.P_left, model.P_right, uv[0][ok], uv[1][ok])
            return _finite(apply_h(T, X))

        set_points(self.pc_triangulated, tri(st.frame.detections if st.frame is not None and sim else None))
        # Targets and trial points only move when the target, the model or the drawing map
        # change: triangulated and mapped once, not at every servo period.
        targets = st.targets if sim else None
        key = (None if targets is None else np.asarray(targets).tobytes(), T.tobytes())
        if key != self._static_key:
            self._static_key = key
            self.pc_targets.points = tri(targets)
            if self._trial_points_proj is not None:
                self.pc_trials.points = _finite(apply_h(T, self._trial_points_proj))
        markers_q, axes_q = self._chain_at(model, q)
        set_points(self.pc_predicted, _finite(apply_h(T, markers_q)))
        if len(self.pc_predicted.points):
            set_position(self.frame_label, self.pc_predicted.points.mean(axis=0) + np.array([0.0, 0.0, 0.15]))
        raw = self.raw_frame or st.T_world_proj is None
        text = "projective frame (raw)" if raw else "projective frame (aligned by a fitted 4×4)"
        if self.frame_label.text != text:  # read back cheaply; the setter's casts are not
            self.frame_label.text = text
        if self.show_trial_points and self._trial_points_proj is not None:
            self.pc_trials.visible = True
        else:
            self.pc_trials.visible = False

        # Joint axes: the kernel of each operator at q, a projective line; draw 0.3 m of it near
        # the matching true joint (aligned) or near the raw frame's marker centroid (raw).
        if self.raw_frame or st.T_world_proj is None or not sim:
            pts = self.pc_predicted.points
            near = np.repeat(pts.mean(axis=0, keepdims=True) if len(pts) else np.zeros((1, 3)), len(axes_q), 0)
        else:
            near = self._true_axes(q)[0]
        found = []
        for i, line in enumerate(axes_q):
            seg = line_segment(T, line, near[i], 0.3 if not self.raw_frame else RAW_FRAME_SIZE)
            if seg is not None and np.isfinite(seg).all():
                found.append(seg)
        segs = np.asarray(found, np.float32).reshape(-1, 2, 3)
        if self.axes_nodes is None or len(self.axes_nodes.points) != len(segs):
            if self.axes_nodes is not None:
                self.axes_nodes.remove()
            self.axes_nodes = self.server.scene.add_line_segments(
                "/projective/axes", segs, colors=COLOR_AXIS, thickness=0.010
            )
        else:
            set_points(self.axes_nodes, segs)

    def _true_axes(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The simulated arm's joint axes at q (points, directions), once per update (the true
        axes and the projective axes' anchors both need them)."""
        robot, key = self.lab.robot, np.asarray(q, float).tobytes()
        held = self._true_axes_at
        if held is None or held[0] is not robot or held[1] != key:
            held = self._true_axes_at = (robot, key, robot.joint_axes(q))
        return held[2]

    def _chain_at(self, model, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model's marker points H(q) M₀ (M, 4) and joint axes (n, 2, 4) at q, from one
        chain product: the axis of Ĥ_i(q) = L Ĥ_i L⁻¹ (eq 16, L = H_{<i}(q)) is L ker Ĥ_i, so the
        kernels are found once per model (an SVD each) rather than at every servo period. A
        prismatic joint's kernel is larger than a line: its axis is taken from Ĥ_i(q) itself."""
        c = chain_constants(model)
        if self._axes0 is None or self._axes0[0] is not c:
            self._axes0 = (c, np.stack([axis_line(H) for H in c.ops]))
        E = exponentials_of(c.kinds, c.ops, c.ops2, np.asarray(q, float))  # (n, 4, 4)
        L = np.eye(4)
        axes = np.empty((len(E), 2, 4))
        for i, k in enumerate(c.kinds):
            if k.name == REVOLUTE:
                axes[i] = self._axes0[1][i] @ L.T
            else:
                axes[i] = axis_line(L @ c.ops[i] @ np.linalg.inv(L))
            L = L @ E[i]
        return (L @ c.markers_T).T, axes


def _finite(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float32).reshape(-1, 3)
    return x[np.isfinite(x).all(axis=1)]


def default_camera_pose(lab: Lab) -> tuple[np.ndarray, np.ndarray]:
    """(position, look_at) for a browser's initial view: from the side, so that the arm, the
    rig and the space between them (the cameras' lines of sight) are all in view."""
    plate = lab.scene.markers_world(lab.robot.q_reference).mean(axis=0)
    c = lab.scene.rig.centers.mean(axis=0)
    look = 0.5 * (0.6 * plate + 0.4 * c) + 0.5 * np.array([0.0, 0.0, 0.5 * plate[2]])
    d = c - plate
    d[2] = 0.0
    d = d / max(np.linalg.norm(d), 1e-9)
    side = np.cross([0.0, 0.0, 1.0], d)
    position = look + 2.5 * side + 0.3 * d + np.array([0.0, 0.0, 1.2])
    return position, look


def scene_points(lab: Lab) -> np.ndarray:
    """(K, 3) what the 3-D view must show: the arm over its trial region, the plate, the cameras."""
    q = lab.robot.q_reference
    pts = [lab.arm_polyline(q), lab.scene.markers_world(q), lab.scene.rig.centers, np.zeros((1, 3))]
    pts += [v.T_world_camera[None, :3, 3] for v in lab.extra_views]  # Setup ▸ Third camera
    # Room for the camera labels, which stand outside their frustums (left of the left camera,
    # right of the right one, about a label's width).
    for c, view in enumerate(lab.views):
        T = view.T_world_camera
        pts.append((T[:3, 3] + (-1.0 if c == 0 else 1.0) * LABEL_WIDTH_M * T[:3, 0])[None])
    return np.vstack(pts)


#: About the width of a camera label in the scene at the framed view's distance (metres).
LABEL_WIDTH_M = 0.35


#: The framed view's direction: turned this far about the vertical from the plate→cameras line,
#: and raised this far above the horizontal.
VIEW_AZIMUTH_DEG, VIEW_ELEVATION_DEG = 35.0, 25.0


def framed_camera_pose(
    lab: Lab,
    *,
    fov_rad: float,
    width_px: float,
    height_px: float,
    left_px: float = 0.0,
    right_px: float = 0.0,
    margin: float = 1.3,
) -> tuple[np.ndarray, np.ndarray]:
    """(position, look_at) of a view that frames :func:`scene_points` in the part of a browser's
    viewport that panels leave free.

    Args:
        fov_rad: the viewer's vertical field of view.
        width_px, height_px: its viewport.
        left_px, right_px: viewport width covered by panels on the left and on the right.
        margin: room around the scene (1 = touching the edges).
    """
    if not (0 < fov_rad < np.pi) or width_px <= 0 or height_px <= 0:
        raise ValueError(f"bad viewport: fov {fov_rad}, {width_px}×{height_px}")
    pts = scene_points(lab)
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    # From behind and above the cameras, a little to one side, towards the arm: the cameras in
    # front, their lines of sight to the plate and the arm behind them fit a narrow view (the
    # part between the two panels) far better than a side view of the whole baseline.
    plate = lab.scene.markers_world(lab.robot.q_reference).mean(axis=0)
    d = lab.scene.rig.centers.mean(axis=0) - plate
    d[2] = 0.0
    d /= max(np.linalg.norm(d), 1e-9)
    a = np.deg2rad(VIEW_AZIMUTH_DEG)
    d = np.array([np.cos(a) * d[0] - np.sin(a) * d[1], np.sin(a) * d[0] + np.cos(a) * d[1], 0.0])
    e = np.deg2rad(VIEW_ELEVATION_DEG)
    back = np.cos(e) * d + np.array([0.0, 0.0, np.sin(e)])
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(-back, up)
    right /= np.linalg.norm(right)
    up_v = np.cross(right, -back)
    free_w = max(width_px - left_px - right_px, 0.25 * width_px)
    target_x = left_px + 0.5 * free_w - 0.5 * width_px  # free part's centre, px from the centre
    f_px = 0.5 * height_px / np.tan(fov_rad / 2)  # focal length in pixels (vertical fov)
    rel = pts - centre
    x, y, z = rel @ right, rel @ up_v, rel @ back
    d = 3.0 * float(np.max(np.linalg.norm(rel, axis=1))) + 1e-3
    shift, lift = 0.0, 0.0
    # A pinhole view of the points: fit their image into the free part, centred (perspective
    # makes near points move more than far ones, so solve it rather than shift once).
    for _ in range(60):
        depth = d - z
        u = f_px * (x - shift) / depth
        v = f_px * (y - lift) / depth
        span_u, span_v = (u.max() - u.min()) * margin, (v.max() - v.min()) * margin
        scale = max(span_u / free_w, span_v / height_px)
        d = max(d * scale**0.5, float(z.max()) + 0.05)  # closer or farther to fill the free part
        mid = 0.5 * (u.max() + u.min())
        shift += 0.5 * (mid - target_x) / f_px * float(np.median(d - z))  # damped: no overshoot
        lift += 0.5 * 0.5 * (v.max() + v.min()) / f_px * float(np.median(d - z))
    look = centre + shift * right + lift * up_v
    return look + d * back, look


__all__ = ["LabScene", "default_camera_pose", "framed_camera_pose", "geometry_mesh", "scene_points"]
