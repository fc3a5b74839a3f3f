"""The hand-target objects of the lab's 3-D scene: a translucent ghost of the marker plate on a
transform gizmo (drag it: its markers, projected through the simulated cameras, are the
target), coloured by the target check (green reachable, amber nearly, red not); an optional
workpiece with its alignment marks (the paper's Fig 3 task); and clicks on the camera frustums'
images, which pick target points in the images.

Callbacks only queue commands (``app.lab.hand_targets.TargetAction``); the loop does the work and
:meth:`GhostScene.update` shows the result.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import viser.transforms as vtf

from app.lab.hand_targets import TargetAction
from app.lab_state import CommandKind

LEVEL_COLORS = {"green": (40, 200, 80), "amber": (255, 170, 0), "red": (230, 40, 40), "checking": (160, 160, 170)}
GHOST_OPACITY = 0.45
#: Heights of the ghost's label above its plate and of a mark's label (m, along their normals).
GHOST_LABEL_Z_M, MARK_LABEL_Z_M = 0.08, 0.0
#: While picking, the frustums' images are drawn this many times larger: a click on a few
#: centimetres of image in the 3-D view would be too coarse.
PICK_ZOOM = 2.5


def _pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return vtf.SO3.from_matrix(T[:3, :3]).wxyz, T[:3, 3].copy()


def pose_matrix(wxyz, position) -> np.ndarray:
    """(4, 4) from a Viser (wxyz, position) pair."""
    T = np.eye(4)
    T[:3, :3] = vtf.SO3(np.asarray(wxyz, float)).as_matrix()
    T[:3, 3] = np.asarray(position, float)
    return T


def _image_plane(fov: float, aspect: float, scale: float) -> tuple[float, float]:
    """(half height, depth) of a Viser camera frustum's image plane, in its own frame (Viser's
    client draws the frustum with unit volume, then scales it)."""
    y = np.tan(fov / 2.0)
    x = y * aspect
    s = np.cbrt(x * y / 3.0)
    return y / s * scale, 1.0 / s * scale


def frustum_click_to_pixel(
    T_world_camera: np.ndarray,
    fov: float,
    aspect: float,
    scale: float,
    ray_origin,
    ray_direction,
    roi: tuple[float, float, float],
    image_size: tuple[int, int],
) -> np.ndarray | None:
    """(2,) full-resolution pixel that a click ray hits on a frustum's image, or None.

    Args:
        T_world_camera: (4, 4) the frustum's pose (x right, y down, z forward).
        fov, aspect, scale: the frustum's.
        ray_origin, ray_direction: (3,) the click's ray, world frame.
        roi: ``(u0, v0, width)`` the window of the image shown on the frustum (the zoom).
        image_size: (W, H) of the camera.
    """
    R, t = T_world_camera[:3, :3], T_world_camera[:3, 3]
    o = R.T @ (np.asarray(ray_origin, float) - t)
    d = R.T @ np.asarray(ray_direction, float)
    half_h, depth = _image_plane(fov, aspect, scale)
    if abs(d[2]) < 1e-12:
        return None
    p = o + d * (depth - o[2]) / d[2]
    a = 0.5 * (p[0] / (aspect * half_h) + 1.0)  # 0..1 across the image shown
    b = 0.5 * (p[1] / half_h + 1.0)
    if not (0.0 <= a <= 1.0 and 0.0 <= b <= 1.0):
        return None
    W, H = image_size
    u0, v0, rw = roi
    return np.array([u0 + a * rw, v0 + b * rw * H / W])


def pixel_to_frustum_point(
    T_world_camera: np.ndarray,
    fov: float,
    aspect: float,
    scale: float,
    uv,
    roi: tuple[float, float, float],
    image_size: tuple[int, int],
) -> np.ndarray:
    """(3,) world point on a frustum's image where pixel ``uv`` is shown (the inverse of
    :func:`frustum_click_to_pixel`; for scripted clicks)."""
    W, H = image_size
    u0, v0, rw = roi
    a = (uv[0] - u0) / rw
    b = (uv[1] - v0) / (rw * H / W)
    half_h, depth = _image_plane(fov, aspect, scale)
    p = np.array([(2 * a - 1) * aspect * half_h, (2 * b - 1) * half_h, depth])
    return T_world_camera[:3, :3] @ p + T_world_camera[:3, 3]


def mark_anchor(k: int, wp) -> str:
    """Where mark ``k``'s label stands: right of the marks left of the workpiece's centre line,
    left of the others, below the mark (the ghost's label is above and to the left of the ghost):
    the labels of neighbouring marks and of a ghost on a mark do not overlap."""
    x = np.array([T[0, 3] for T in wp.T_workpiece_plate])
    order = np.argsort(x)
    rank = int(np.flatnonzero(order == k)[0])
    if rank == 0:
        return "top-right"  # the leftmost mark: its label to its left
    if rank == len(x) - 1:
        return "top-left"
    return "bottom-left" if rank % 2 else "top-center"


class GhostScene:
    """The ghost plate, the workpiece and the frustum clicks of one lab's scene.

    Args:
        api: the browser's ``ClientHandle`` or the ``ViserServer`` (``.scene``).
        lab: the lab.
        lab_scene: its :class:`app.scene.LabScene` (the camera frustums).
        rois: ``rois()`` gives the zoom window ``(u0, v0, width)`` shown on each frustum.
        allowed: ``allowed(event)`` says whether that browser may change the lab.
    """

    def __init__(self, api, lab, lab_scene, rois, allowed) -> None:
        self.api = api
        self.lab = lab
        self.lab_scene = lab_scene
        self.rois = rois
        self.allowed = allowed
        self._world = None
        self._frustums: list = []
        self._pose_version = -1
        self._level: str | None = None
        self._wp = None
        #: Called with the camera whose frustum takes the picks (None: picking ended): the GUI
        #: points the browsers' views down that camera (``LabGui.look_down_camera``).
        self.on_pick_camera: Callable[[int | None], None] | None = None
        self._build()

    def _push(self, event, kind: str, value=None) -> None:
        if self.allowed(event):
            cid = None if event is None or event.client is None else int(event.client.client_id)
            self.lab.push(CommandKind.TARGET_TOOL, TargetAction(kind, value), client_id=cid)

    def _build(self) -> None:
        """(Re)create the nodes for the lab's current scene (robot, plate and rig)."""
        s = self.api.scene
        lab = self.lab
        for name in ("ghost", "wp_nodes"):
            for h in getattr(self, name, []) or []:
                h.remove()
        plate = lab.scene.plate
        w = max(float(plate.width), 0.05)
        self.gizmo = s.add_transform_controls("/ghost", scale=0.22, line_width=3.0, visible=False, depth_test=False)
        self.box = s.add_box(
            "/ghost/plate", dimensions=(w, w, 0.006), color=LEVEL_COLORS["checking"], opacity=GHOST_OPACITY
        )
        # The markers in the plate's own frame: points_flange seen from the plate.
        T_plate_flange = np.linalg.inv(plate.T_flange_plate)
        pts = plate.points_flange @ T_plate_flange[:3, :3].T + T_plate_flange[:3, 3]
        r = lab.render_config.marker_radius_m
        self.marker_nodes = [
            s.add_icosphere(f"/ghost/marker_{m}", radius=r, color=(255, 70, 200), opacity=0.7, position=p)
            for m, p in enumerate(pts)
        ]
        # Above the plate, reading leftwards from it; the workpiece's marks read rightwards from
        # theirs and stand lower (``_build_workpiece``): the labels never meet.
        self.label = s.add_label(
            "/ghost/label", "ghost plate: the target", position=(0.0, 0.0, GHOST_LABEL_Z_M), anchor="bottom-right"
        )
        self.ghost = [self.gizmo]  # children go with it

        @self.gizmo.on_update
        def _(event) -> None:
            if event.client is None:
                return  # our own pose update coming back
            self._push(event, "ghost_drag", pose_matrix(self.gizmo.wxyz, self.gizmo.position))

        self.wp_nodes: list = []
        self._wp = None
        self._world = lab.scene
        self._pose_version = -1
        self._level = None
        self._hook_frustums()

    def _hook_frustums(self) -> None:
        """Clicks on the two frustums' images pick target points (when picking)."""
        self._frustums = list(self.lab_scene.frustums)
        self.frustum_scale = [float(np.atleast_1d(f.scale)[0]) for f in self._frustums]
        self._zoomed: int | None = None
        for c, f in enumerate(self._frustums):

            def on_click(event, c=c, f=f) -> None:
                tools = self.lab.target_tools
                if tools.pick_camera is None:
                    return
                view = self.lab.views[c]
                uv = frustum_click_to_pixel(
                    view.T_world_camera,
                    float(f.fov),
                    float(f.aspect),
                    float(np.atleast_1d(f.scale)[0]),
                    event.ray_origin,
                    event.ray_direction,
                    self.rois()[c],
                    self.lab.image_size,
                )
                if uv is not None:
                    self._push(event, "pick", (c, (float(uv[0]), float(uv[1]))))

            f.on_click(on_click)

    def image_plane(self, c: int) -> tuple[np.ndarray, float, float, float]:
        """Camera ``c``'s frustum image as drawn now: (T_world_camera (4, 4), half height and
        depth of the image plane in the camera's frame (m), aspect)."""
        f = self._frustums[c]
        half_h, depth = _image_plane(float(f.fov), float(f.aspect), float(np.atleast_1d(f.scale)[0]))
        return self.lab.views[c].T_world_camera, half_h, depth, float(f.aspect)

    def _build_workpiece(self, wp) -> None:
        s = self.api.scene
        for h in self.wp_nodes:
            h.remove()
        wxyz, pos = _pose(wp.T_world_workpiece)
        root = s.add_frame("/workpiece", show_axes=False, wxyz=wxyz, position=pos)
        box = s.add_box(
            "/workpiece/box", dimensions=tuple(wp.size), color=(150, 110, 70), position=(0.0, 0.0, -wp.size[2] / 2)
        )
        nodes = [root, box]
        # What the letters are, once, under the box's front edge.
        nodes.append(
            s.add_label(
                "/workpiece/label",
                f"workpiece: alignment marks {', '.join(wp.marks)}",
                position=(0.0, -wp.size[1] / 2, -wp.size[2]),
                anchor="top-center",
            )
        )
        w = max(float(self.lab.scene.plate.width), 0.05)
        for k, name in enumerate(wp.marks):
            wxyz, pos = _pose(wp.T_workpiece_plate[k])
            nodes.append(
                s.add_frame(f"/workpiece/mark_{name}", axes_length=0.05, axes_radius=0.003, wxyz=wxyz, position=pos)
            )
            nodes.append(
                s.add_box(
                    f"/workpiece/mark_{name}/outline", dimensions=(w, w, 0.004), color=(120, 80, 40), wireframe=True
                )
            )
            nodes.append(
                s.add_label(
                    f"/workpiece/mark_{name}/label",
                    name,  # one letter: neighbouring marks' labels stay apart; the box's label names them
                    position=(0.0, 0.0, MARK_LABEL_Z_M),
                    anchor=mark_anchor(k, wp),
                )
            )
            # A post from the workpiece's top face up to the mark: the fixture it stands for.
            top = np.array([pos[0], pos[1], 0.0])
            nodes.append(
                s.add_spline_catmull_rom(
                    f"/workpiece/post_{name}", np.stack([top, pos]), color=(150, 110, 70), thickness=0.004
                )
            )
        self.wp_nodes = nodes
        self._wp = wp

    def update(self) -> None:
        lab = self.lab
        if self._world is not lab.scene:
            self._build()
        if self._frustums != list(self.lab_scene.frustums):
            self._hook_frustums()  # the frustums were rebuilt (Reset)
        tools = lab.target_tools
        zoom = tools.pick_camera
        if zoom != self._zoomed:
            # Only the camera taking the picks is enlarged: the other one's image stays small and
            # out of the way (both enlarged, the left one covered the right one).
            self._zoomed = zoom
            for c, (f, s0) in enumerate(zip(self._frustums, self.frustum_scale, strict=True)):
                f.scale = s0 * (PICK_ZOOM if c == zoom else 1.0)
                # The other camera stands in front of the view down this one: hidden meanwhile,
                # it neither covers the image nor takes its clicks.
                f.visible = zoom is None or c == zoom
            # So do the labels floating over the image (HTML on top of the canvas).
            self.label.visible = zoom is None
            self.lab_scene.frame_label.visible = zoom is None
            if self.on_pick_camera is not None:
                self.on_pick_camera(zoom)
        show = tools.ghost_visible and tools.T_ghost is not None
        self.gizmo.visible = show
        if show and self._pose_version != tools.pose_version:
            # Moved by the fields, the workpiece or a refusal: put the gizmo there too (a drag
            # moves it in the browser already; sending its own pose back would fight the hand).
            self._pose_version = tools.pose_version
            self.gizmo.wxyz, self.gizmo.position = _pose(tools.T_ghost)
        level = tools.verdict.level if tools.verdict is not None and tools.source else "checking"
        if level != self._level:
            self._level = level
            self.box.color = LEVEL_COLORS[level]
            self.label.text = {
                "green": "ghost plate: reachable",
                "amber": "ghost plate: nearly reachable",
                "red": "ghost plate: not reachable",
                "checking": "ghost plate: checking…",
            }[level]
        wp = tools.workpiece
        if wp is not None and wp is not self._wp:
            self._build_workpiece(wp)
        for h in self.wp_nodes[:1]:
            h.visible = bool(tools.workpiece_visible)
