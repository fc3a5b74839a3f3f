"""The realistic renderer: MuJoCo offscreen (EGL, or OSMesa) as a renderer only.

Pinocchio stays the kinematics: every visual geometry of the arm is a MuJoCo mocap body placed at
Pinocchio's placement of that geometry, as is the marker plate. The scene has a floor, two lights,
the arm's meshes (``.dae`` converted once to ``.obj`` with trimesh and cached, as MuJoCo cannot
read COLLADA) or its shaded primitives, and the plate: white discs on black, or ArUco tags (black
modules on white). MuJoCo renders an ideal pinhole image and its depth; the camera's own
intrinsics, lens distortion, blur, exposure and noise are an OpenCV post-process
(:mod:`projkin.sim.render.effects`). A marker hidden by the arm, or seen from the plate's back, is
reported invisible by the depth buffer.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import cv2
import numpy as np

from projkin.sim.render.effects import CameraEffects, LensMap, apply_effects, lens_map
from projkin.sim.render.flat import CameraView
from projkin.sim.render.mjcf import fmt, geom_xml, plate_extent, plate_xml

if TYPE_CHECKING:
    from projkin.sim.scene import SimScene

#: Below these a marker is too foreshortened to be seen at all, as on a real camera: a tag's bits
#: cannot be read under 2 px per module (Nyquist, before the 0.7 px optics blur), a disc under
#: 3 px across is a few pixels above threshold, indistinguishable from noise or a highlight.
MIN_TAG_MODULE_PX = 2.0
MIN_DISC_PX = 3.0

_GL_ERROR: str | None = None
_GL_CONTEXT_CLS = None


def _gl_context_class():
    """MuJoCo's GLContext for EGL (the default), else OSMesa; RuntimeError when neither works.

    ``MUJOCO_GL`` set by the user is honoured. PyOpenGL fixes its platform at first import, so
    the OSMesa fallback re-imports it after a failed EGL attempt.
    """
    global _GL_CONTEXT_CLS, _GL_ERROR
    if _GL_CONTEXT_CLS is not None:
        return _GL_CONTEXT_CLS
    if _GL_ERROR is not None:
        raise RuntimeError(_GL_ERROR)
    wanted = os.environ.get("MUJOCO_GL", "").lower().strip()
    backends = [wanted] if wanted in ("egl", "osmesa", "glfw") else ["egl", "osmesa"]
    errors = []
    for backend in backends:
        for name in [m for m in sys.modules if m == "OpenGL" or m.startswith("OpenGL.")]:
            del sys.modules[name]
        os.environ["PYOPENGL_PLATFORM"] = backend if backend != "glfw" else ""
        os.environ["MUJOCO_GL"] = backend
        try:
            if backend == "egl":
                from mujoco.egl import GLContext
            elif backend == "osmesa":
                from mujoco.osmesa import GLContext
            else:
                from mujoco.glfw import GLContext
            ctx = GLContext(16, 16)  # proves that a context can be made
            ctx.make_current()
            ctx.free()
            _GL_CONTEXT_CLS = GLContext
            return GLContext
        except Exception as e:  # missing libraries or no display: try the next backend
            errors.append(f"{backend}: {type(e).__name__}: {' '.join(str(e).split())[:160]}")
    _GL_ERROR = "no OpenGL context for MuJoCo (" + "; ".join(errors) + ")"
    raise RuntimeError(_GL_ERROR)


def gl_available() -> tuple[bool, str]:
    """Whether an offscreen GL context can be made, and a one-line reason if not."""
    try:
        _gl_context_class()
        return True, ""
    except RuntimeError as e:
        return False, str(e)


@dataclass
class Look:
    """Materials of the realistic scene (RGBA in 0–1)."""

    floor: tuple = (0.42, 0.42, 0.40, 1.0)
    plate_black: tuple = (0.03, 0.03, 0.03, 1.0)
    disc_white: tuple = (0.97, 0.97, 0.97, 1.0)
    tag_white: tuple = (0.95, 0.95, 0.95, 1.0)
    tag_black: tuple = (0.03, 0.03, 0.03, 1.0)


@dataclass
class PlateLook:
    """The marker plate as drawn.

    Attributes:
        kind: ``"discs"`` (white discs on a black plate) or ``"aruco"`` (tags on a white plate).
        disc_radius_m: disc radius.
        tag_size_m: outer edge of a tag (black border included); ≥ 50 mm keeps ≥ 5 px per module.
        aruco_dictionary, aruco_ids: the tags' dictionary and ids (marker i is tag ids[i]).
        margin_m: plate border around the outermost marker.
    """

    kind: str = "discs"
    disc_radius_m: float = 0.012
    tag_size_m: float = 0.05
    aruco_dictionary: str = "DICT_4X4_50"
    aruco_ids: tuple = (3, 7, 21, 42)
    margin_m: float = 0.02

    def __post_init__(self) -> None:
        if self.kind not in ("discs", "aruco"):
            raise ValueError(f"PlateLook.kind: expected 'discs' or 'aruco', got {self.kind!r}")


def aruco_modules(dictionary: str) -> int:
    """Modules across one tag of ``dictionary``, its black border included."""
    from projkin.vision.tags import aruco_dictionary

    return int(aruco_dictionary(dictionary).markerSize) + 2


def _quat(R: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) of a rotation matrix."""
    import mujoco

    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).ravel())
    return q


@dataclass
class RealisticRenderer:
    """Renders a :class:`projkin.sim.scene.SimScene` with MuJoCo.

    Args:
        scene: robot (Pinocchio model with visuals), marker plate, rig.
        plate: how the plate looks (discs or ArUco).
        effects: camera effects (the same for both cameras).
        rng: noise generator.
        samples: anti-aliasing samples per pixel on the marker plate: its image region is
            rendered again ``round(√samples)`` times finer and averaged down (4: 2×2, disc
            centroids within ~0.03 px at 2 m; 9: 3×3; 0 or 1: none, aliased edges, ~0.07 px). The
            rest of the image is never supersampled: multisampling the whole frame doubled a
            CPU rasteriser's time for pixels no detector looks at.
        background_scale: resolution of the image outside the plate relative to the camera's
            (1: full; 0.5, the live mode: a quarter of the pixels, upsampled; the plate is always
            rendered at full resolution).
        jitter_px: σ (pixels, per image coordinate) of a random displacement of each marker's
            image, drawn afresh for each image, as the flat renderer's ``jitter_px``: the marker is
            moved in the plate's plane so that its image moves by that much. The detector's own
            noise on these images adds to it (:mod:`projkin.sim.render.marker_noise` calibrates it).

    Raises:
        RuntimeError: when no GL context can be made (see :func:`gl_available`).
    """

    scene: SimScene
    plate: PlateLook = field(default_factory=PlateLook)
    effects: CameraEffects = field(default_factory=CameraEffects)
    rng: np.random.Generator = field(default_factory=np.random.default_rng)
    colors: Look = field(default_factory=Look)
    samples: int = 4
    background_scale: float = 1.0
    jitter_px: float = 0.0
    name: str = "realistic"

    def __post_init__(self) -> None:
        import mujoco

        if not (isinstance(self.samples, (int, np.integer)) and 0 <= self.samples <= 64):
            raise ValueError(f"samples: expected an integer in 0..64, got {self.samples!r}")
        if not (np.isfinite(self.background_scale) and 0.1 <= self.background_scale <= 1.0):
            raise ValueError(f"background_scale: expected a number in [0.1, 1], got {self.background_scale!r}")

        self._ctx_cls = _gl_context_class()
        self._mujoco = mujoco
        robot, plate = self.scene.robot, self.scene.plate
        T = plate.T_flange_plate
        # Markers in the plate's frame (z along the plate normal).
        self._points_plate = (plate.points_flange - T[:3, 3]) @ T[:3, :3]
        lo, hi = plate_extent(self._points_plate, self.plate)
        # the plate's outline with its thickness (both faces), for the supersampled region
        self._plate_outline = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (0.0, -0.004)], float
        )
        assets: list[str] = []
        bodies: list[str] = []
        self._geom_names: list[str] = []
        vm = robot.visual_model
        for i, g in enumerate([] if vm is None else vm.geometryObjects):
            xml = geom_xml(g, i, assets)
            if xml is None:
                continue
            self._geom_names.append(str(g.name))
            bodies.append(f'<body name="g{i}" mocap="true">{xml}</body>')
        bodies.append(
            f'<body name="plate" mocap="true">{plate_xml(self._points_plate, self.plate, self.colors)}</body>'
        )
        self._lens: dict[tuple, LensMap] = {}
        self._size = (16, 16)
        self._xml_parts = (assets, bodies)
        self._build((16, 16))

    def _build(self, size: tuple[int, int]) -> None:
        mujoco = self._mujoco
        assets, bodies = self._xml_parts
        W0, H0 = size
        xml = f"""<mujoco model="projkin">
  <compiler angle="radian"/>
  <visual>
    <global offwidth="{W0}" offheight="{H0}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.35 0.35 0.35" specular="0.05 0.05 0.05"/>
    <map znear="0.01" zfar="50"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256"
             rgb1="{fmt(self.colors.floor[:3])}" rgb2="{fmt(np.array(self.colors.floor[:3]) * 0.8)}"/>
    <material name="floor" texture="grid" texrepeat="8 8" reflectance="0"/>
    <material name="arm" specular="0.3" shininess="0.4"/>
    <material name="matte" specular="0" shininess="0"/>
    {chr(10).join(assets)}
  </asset>
  <worldbody>
    <light directional="true" pos="1 1 4" dir="-0.3 -0.3 -1" diffuse="0.6 0.6 0.6" castshadow="false"/>
    <light directional="true" pos="-2 1 3" dir="0.5 -0.2 -0.6" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <geom name="floor" type="plane" size="6 6 0.1" material="floor"/>
    <camera name="cam" pos="0 0 1" quat="1 0 0 0" fovy="45"/>
    {chr(10).join(bodies)}
  </worldbody>
</mujoco>"""
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self._size = (W0, H0)
        if getattr(self, "_gl", None) is not None:
            self._free_gl()
        self._gl = self._ctx_cls(W0, H0)
        self._gl.make_current()
        self._mjr = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_100.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._mjr)
        self._mjr.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._mjv = mujoco.MjvScene(self.model, maxgeom=2000)
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = 0
        # each marker's geoms (named by mjcf.plate_xml) and their places on the plate
        names = [mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(self.model.ngeom)]
        self._marker_geoms = [
            np.array([g for g, nm in enumerate(names) if nm == f"marker{i}" or nm.startswith(f"marker{i}_")], int)
            for i in range(len(self._points_plate))
        ]
        self._geom_pos0 = self.model.geom_pos.copy()

    def _free_gl(self) -> None:
        # GL names are per context and alike across contexts: freeing with another renderer's
        # context current would delete that renderer's objects, so make this one's current first.
        try:
            self._gl.make_current()
            self._mjr.free()
            self._gl.free()
        except Exception:
            pass
        self._gl = None

    def close(self) -> None:
        if getattr(self, "_gl", None) is not None:
            self._free_gl()

    def _place(self, q: np.ndarray) -> None:
        robot, plate = self.scene.robot, self.scene.plate
        placements = robot.geometry_placements(q)
        d = self.data
        for k, name in enumerate(self._geom_names):
            T = placements[name]
            d.mocap_pos[k] = T[:3, 3]
            d.mocap_quat[k] = _quat(T[:3, :3])
        T = robot.T_world_flange(q) @ plate.T_flange_plate
        d.mocap_pos[len(self._geom_names)] = T[:3, 3]
        d.mocap_quat[len(self._geom_names)] = _quat(T[:3, :3])

    def lens(self, camera: CameraView) -> LensMap:
        key = (camera.K.tobytes(), tuple(camera.image_size), self.effects.k1, self.effects.k2)
        if key not in self._lens:
            self._lens[key] = lens_map(camera.K, camera.image_size, self.effects)
        return self._lens[key]

    def _setup(self, camera: CameraView) -> tuple[LensMap | None, np.ndarray, tuple[int, int]]:
        """``(lens or None, K0 (3, 3), (W0, H0))`` of the ideal render for ``camera``, the GL buffer
        grown to hold it."""
        K = np.asarray(camera.K, float)
        # A pinhole camera without skew is drawn straight into its own pixels (the GL frustum
        # takes any fx, fy, cx, cy); skew or lens distortion go through the ideal render and a remap.
        direct = self.effects.k1 == 0.0 and self.effects.k2 == 0.0 and K[0, 1] == 0.0
        lens = None if direct else self.lens(camera)
        (W0, H0), K0 = (tuple(camera.image_size), K) if lens is None else (lens.render_size, lens.K0)
        if self._size[0] < W0 or self._size[1] < H0:
            # twice the frame: room for the plate's finer rendering close up (only the viewport is drawn)
            self._build((max(2 * W0, self._size[0]), max(2 * H0, self._size[1])))
        return lens, K0, (W0, H0)

    def _pose(self, q: np.ndarray, camera: CameraView) -> None:
        """Place the arm and plate at ``q (n,)`` and the camera, and update MuJoCo's scene."""
        mujoco = self._mujoco
        self._place(np.asarray(q, float))
        m, d = self.model, self.data
        # MuJoCo's camera looks along its -z with y up; OpenCV's along +z with y down.
        T = np.asarray(camera.T_world_camera, float)
        m.cam_pos[0] = T[:3, 3]
        m.cam_quat[0] = _quat(T[:3, :3] @ np.diag([1.0, -1.0, -1.0]))
        m.cam_fovy[0] = 45.0  # unused: _draw sets the frustum itself
        # Mocap bodies move with mj_kinematics; the camera and lights follow with mj_camlight.
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        self._gl.make_current()
        mujoco.mjv_updateScene(m, d, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL.value, self._mjv)

    def render(
        self, q: np.ndarray, camera: CameraView, *, with_depth: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The camera's image at configuration ``q (n,)``.

        Args:
            with_depth: also read back the depth buffer (~25% of the time on a CPU rasteriser);
                without it the depth returned is None.

        Returns:
            ``(image (H, W) uint8 gray, depth (H, W) float32 metres along the optical axis)``.
        """
        lens, K0, (W0, H0) = self._setup(camera)
        self._jitter(q, camera)
        self._pose(q, camera)
        # the whole frame, at background_scale of the camera's resolution
        if self.background_scale < 1.0:
            w, h = max(int(round(W0 * self.background_scale)), 1), max(int(round(H0 * self.background_scale)), 1)
            gray, zbuf = self._draw((0, 0, W0, H0), (w, h), K0, with_depth)
            gray = cv2.resize(gray, (W0, H0), interpolation=cv2.INTER_LINEAR)
            zbuf = None if zbuf is None else cv2.resize(zbuf, (W0, H0), interpolation=cv2.INTER_NEAREST)
        else:
            gray, zbuf = self._draw((0, 0, W0, H0), (W0, H0), K0, with_depth)
        # the plate again, finer (anti-aliased marker edges) or at full resolution over a coarse frame
        box = self._plate_box(q, camera, K0, (W0, H0))
        factor = int(round(np.sqrt(self.samples))) if self.samples > 1 else 1
        if box is not None:
            x0, y0, bw, bh = box
            # at most the buffer, and at most two frames' pixels (a plate filling the view close up)
            factor = max(
                1, min(factor, self._size[0] // bw, self._size[1] // bh, int(np.sqrt(2.0 * W0 * H0 / (bw * bh))))
            )
            if factor > 1 or self.background_scale < 1.0:
                fine, fz = self._draw(box, (bw * factor, bh * factor), K0, with_depth)
                if factor > 1:
                    fine = cv2.resize(fine, (bw, bh), interpolation=cv2.INTER_AREA)
                    fz = None if fz is None else fz[factor // 2 :: factor, factor // 2 :: factor]
                gray[y0 : y0 + bh, x0 : x0 + bw] = fine
                if zbuf is not None and fz is not None:  # both with_depth
                    zbuf[y0 : y0 + bh, x0 : x0 + bw] = fz
        depth = None if zbuf is None else self._linear_depth(zbuf)
        return apply_effects(gray, depth, lens, self.effects, self.rng)

    def render_exposure(self, qs: np.ndarray, camera: CameraView) -> np.ndarray:
        """A motion-blurred image: the ideal renders at configurations ``qs (S, n)`` (spread over
        the exposure) averaged, then the camera's effects (lens, blur, noise) applied once.

        Only the plate's region (the union of its boxes over ``qs``) is rendered at each
        configuration, finer as in :meth:`render`; the rest of the frame once, at the middle
        configuration, at ``background_scale``. No depth is read back.

        Returns:
            (H, W) uint8 gray image.
        """
        qs = np.atleast_2d(np.asarray(qs, float))
        if qs.ndim != 2 or not len(qs):
            raise ValueError(f"qs: expected (S, n) configurations, S >= 1, got shape {qs.shape}")
        lens, K0, (W0, H0) = self._setup(camera)
        self._jitter(qs[len(qs) // 2], camera)  # one displacement over the exposure
        self._pose(qs[len(qs) // 2], camera)
        s = self.background_scale
        w, h = max(int(round(W0 * s)), 1), max(int(round(H0 * s)), 1)
        gray, _ = self._draw((0, 0, W0, H0), (w, h), K0, False)
        if (w, h) != (W0, H0):
            gray = cv2.resize(gray, (W0, H0), interpolation=cv2.INTER_LINEAR)
        boxes = [b for b in (self._plate_box(q, camera, K0, (W0, H0)) for q in qs) if b is not None]
        if boxes:
            x0, y0 = min(b[0] for b in boxes), min(b[1] for b in boxes)
            x1, y1 = max(b[0] + b[2] for b in boxes), max(b[1] + b[3] for b in boxes)
            box = (x0, y0, x1 - x0, y1 - y0)
            factor = int(round(np.sqrt(self.samples))) if self.samples > 1 else 1
            factor = max(
                1,
                min(
                    factor,
                    self._size[0] // box[2],
                    self._size[1] // box[3],
                    int(np.sqrt(2.0 * W0 * H0 / (box[2] * box[3]))),
                ),
            )
            acc = np.zeros((box[3], box[2]), np.float32)
            for q in qs:
                self._pose(q, camera)
                fine, _ = self._draw(box, (box[2] * factor, box[3] * factor), K0, False)
                acc += fine if factor == 1 else cv2.resize(fine, box[2:], interpolation=cv2.INTER_AREA)
            gray[y0:y1, x0:x1] = acc / np.float32(len(qs))
        return apply_effects(gray, None, lens, self.effects, self.rng)[0]

    def _jitter(self, q: np.ndarray, camera: CameraView) -> None:
        """Move each marker's geoms in the plate's plane so that its image in ``camera`` at ``q``
        moves by a fresh N(0, jitter_px²) per coordinate (none when jitter_px is 0)."""
        pos = self.model.geom_pos
        pos[:] = self._geom_pos0
        if not self.jitter_px > 0:
            return
        T = self.scene.robot.T_world_flange(np.asarray(q, float)) @ self.scene.plate.T_flange_plate
        h = 1e-3  # metres: the plate-to-image map is affine to well under a pixel over this
        eps = self.rng.normal(0.0, self.jitter_px, (len(self._points_plate), 2))
        reach = self.plate.disc_radius_m if self.plate.kind == "discs" else 0.25 * self.plate.tag_size_m
        for m, p in enumerate(self._points_plate):
            pts = np.array([p, p + [h, 0.0, 0.0], p + [0.0, h, 0.0]])
            uv, z = camera.project(pts @ T[:3, :3].T + T[:3, 3])
            if not (np.isfinite(uv).all() and (z > 0).all()):
                continue
            J = np.c_[uv[1] - uv[0], uv[2] - uv[0]] / h  # (2, 2) pixels per metre of plate x, y
            if abs(np.linalg.det(J)) < 1e-9:
                continue
            d = np.linalg.solve(J, eps[m])
            n = np.linalg.norm(d)
            if n > reach:  # nearly edge-on: a marker moved off its place would be another plate
                d *= reach / n
            pos[self._marker_geoms[m], :2] += d

    def _draw(
        self, box: tuple[int, int, int, int], size: tuple[int, int], K0: np.ndarray, with_depth: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Render the pixels ``box (x0, y0, w, h)`` of the pinhole ``K0 (3, 3)`` (no skew) into
        ``size (w', h')`` pixels.

        The GL frustum is set to exactly that window of ``K0`` (pixel edges at half-integers), so
        a window is the same picture as the same pixels of the whole frame.

        Returns:
            ``(gray (h', w') float32, zbuf (h', w') float32 or None)``, rows top-down.
        """
        mujoco = self._mujoco
        x0, y0, bw, bh = box
        fx, fy, cx, cy = K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2]
        for cam in (self._mjv.camera[0], self._mjv.camera[1]):
            n = cam.frustum_near
            left, right = (x0 - 0.5 - cx) / fx * n, (x0 + bw - 0.5 - cx) / fx * n
            cam.frustum_center = 0.5 * (left + right)
            cam.frustum_width = 0.5 * (right - left)
            cam.frustum_top = -(y0 - 0.5 - cy) / fy * n
            cam.frustum_bottom = -(y0 + bh - 0.5 - cy) / fy * n
        rect = mujoco.MjrRect(0, 0, int(size[0]), int(size[1]))
        mujoco.mjr_render(rect, self._mjv, self._mjr)
        rgb = np.empty((rect.height, rect.width, 3), np.uint8)
        zbuf = np.empty((rect.height, rect.width), np.float32) if with_depth else None
        mujoco.mjr_readPixels(rgb, zbuf, rect, self._mjr)
        # GL rows run bottom-up: flip once, in the gray conversion's output
        gray = cv2.flip(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), 0).astype(np.float32)
        return gray, (None if zbuf is None else np.ascontiguousarray(zbuf[::-1]))

    def _plate_box(
        self, q: np.ndarray, camera: CameraView, K0: np.ndarray, size: tuple[int, int]
    ) -> tuple[int, int, int, int] | None:
        """The ideal image's pixel window ``(x0, y0, w, h)`` holding the plate (a few pixels of
        margin for blur and the lens remap), or None when the plate is not in front of the camera."""
        T = self.scene.robot.T_world_flange(q) @ self.scene.plate.T_flange_plate
        world = self._plate_outline @ T[:3, :3].T + T[:3, 3]
        Tc = np.asarray(camera.T_world_camera, float)
        pc = (world - Tc[:3, 3]) @ Tc[:3, :3]
        if (pc[:, 2] <= 0.02).any():
            return None
        uv = pc[:, :2] / pc[:, 2:] * np.diag(K0)[:2] + K0[:2, 2]
        pad = 4
        x0, y0 = np.floor(uv.min(axis=0)).astype(int) - pad
        x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + pad + 1
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, size[0]), min(y1, size[1])
        if x1 - x0 < 2 or y1 - y0 < 2:
            return None
        return int(x0), int(y0), int(x1 - x0), int(y1 - y0)

    def _linear_depth(self, zbuf: np.ndarray) -> np.ndarray:
        # Reversed-Z buffer (mjDEPTH_ZEROFAR) back to metres, as mujoco.Renderer does.
        extent = self.model.stat.extent
        near = np.float32(self.model.vis.map.znear * extent)
        far = np.float32(self.model.vis.map.zfar * extent)
        c = -(far + near) / (far - near)
        dd = -(np.float32(2) * far * near) / (far - near)
        c = np.float32(-0.5) * c - np.float32(0.5)
        dd = np.float32(-0.5) * dd
        return (dd / (zbuf.astype(np.float64) + c)).astype(np.float32)

    def visible(self, q: np.ndarray, camera: CameraView, depth: np.ndarray) -> np.ndarray:
        """(M,) bool: each marker's centre and rim in front of everything else in ``depth``
        (so a marker hidden by the arm, or on the plate's far side, is not visible)."""
        plate = self.scene.plate
        T = self.scene.robot.T_world_flange(q) @ plate.T_flange_plate
        r = self.plate.disc_radius_m if self.plate.kind == "discs" else 0.5 * self.plate.tag_size_m
        offsets = np.array([[0, 0], [r, 0], [-r, 0], [0, r], [0, -r]], float) * 0.9
        normal = T[:3, 2]
        W, H = camera.image_size
        out = np.zeros(len(self._points_plate), bool)
        centre_cam = camera.T_world_camera[:3, 3]
        for m, p in enumerate(self._points_plate):
            pts = np.c_[p[None, :2] + offsets, np.full(len(offsets), p[2] + 0.0006)]
            world = pts @ T[:3, :3].T + T[:3, 3]
            to_cam = centre_cam - world[0]
            cos = normal @ to_cam / np.linalg.norm(to_cam)
            if cos <= 0:  # the plate's back
                continue
            uv, z = camera.project(world)
            uv = self._distort(uv, camera)
            f = float(camera.K[1, 1])
            # Seen at a grazing angle the plate's depth changes by (z/f)·tan(angle) per pixel: the
            # nearest pixel's depth may lie that much in front of the point itself.
            slope = min(np.sqrt(max(1.0 - cos * cos, 0.0)) / max(cos, 1e-6), 30.0)
            ok = True
            for (u, v), zz in zip(uv, z, strict=True):
                iu, iv = int(round(u)), int(round(v))
                if not (np.isfinite(u) and 0 <= iu < W and 0 <= iv < H):
                    ok = False
                    break
                if depth[iv, iu] < zz - max(0.004, 0.002 * zz) - 1.5 * zz / f * slope:
                    ok = False
                    break
            out[m] = ok
        return out

    def marker_size_px(self, q: np.ndarray, camera: CameraView) -> np.ndarray:
        """(M,) how large each marker's finest feature is in the image, in pixels, foreshortening
        included: a disc's minor axis, a tag's module side in the tag's narrowest direction
        (the smallest singular value of the local plate-to-image map times the module's side).
        NaN for a marker not wholly inside the image (its rim or corners) or behind the camera."""
        T = self.scene.robot.T_world_flange(q) @ self.scene.plate.T_flange_plate
        out = np.full(len(self._points_plate), np.nan)
        if self.plate.kind == "discs":
            a = np.linspace(0.0, 2 * np.pi, 32, endpoint=False)
            ring = self.plate.disc_radius_m * np.c_[np.cos(a), np.sin(a)]
        else:
            h = 0.5 * self.plate.tag_size_m
            ring = np.array([[-h, -h], [h, -h], [h, h], [-h, h]], float)
        for m, p in enumerate(self._points_plate):
            pts = np.c_[p[None, :2] + ring, np.full(len(ring), p[2])]
            uv, z = camera.project(pts @ T[:3, :3].T + T[:3, 3])
            uv = self._distort(uv, camera)
            W, H = camera.image_size
            inside = (uv[:, 0] >= 1) & (uv[:, 0] <= W - 2) & (uv[:, 1] >= 1) & (uv[:, 1] <= H - 2)
            if not (np.isfinite(uv).all() and (z > 0).all() and inside.all()):
                continue
            if self.plate.kind == "discs":
                # points evenly spread in angle on an ellipse: variance a²/2 along each axis
                out[m] = 2.0 * np.sqrt(2.0 * max(np.linalg.eigvalsh(np.cov(uv.T))[0], 0.0))
            else:
                # local affine map plate → image at the tag: its smallest singular value is the
                # tag's narrowest image extent per metre (an edge-on tag is a segment: ~0)
                c = uv
                J = np.c_[0.5 * (c[1] - c[0] + c[2] - c[3]), 0.5 * (c[3] - c[0] + c[2] - c[1])] / (2 * h)
                cell = self.plate.tag_size_m / aruco_modules(self.plate.aruco_dictionary)
                out[m] = np.linalg.svd(J, compute_uv=False)[-1] * cell
        return out

    def detectable(self, q: np.ndarray, camera: CameraView, depth: np.ndarray) -> np.ndarray:
        """(M,) bool: markers a camera can see: not hidden (:meth:`visible`: inside the image,
        in front of the arm, the plate's front) and not foreshortened below
        :data:`MIN_TAG_MODULE_PX` per tag module or :data:`MIN_DISC_PX` of disc minor axis,
        and wholly inside the image (:meth:`marker_size_px`)."""
        size = self.marker_size_px(q, camera)
        minimum = MIN_DISC_PX if self.plate.kind == "discs" else MIN_TAG_MODULE_PX
        return self.visible(q, camera, depth) & (np.nan_to_num(size, nan=0.0) >= minimum)

    def _distort(self, uv: np.ndarray, camera: CameraView) -> np.ndarray:
        if self.effects.k1 == 0.0 and self.effects.k2 == 0.0:
            return uv
        return distort_pixels(uv, camera.K, self.effects.distortion)


def distort_pixels(uv: np.ndarray, K: np.ndarray, distortion: np.ndarray) -> np.ndarray:
    """(N, 2) pinhole pixels → the pixels a lens with OpenCV ``distortion`` puts them at."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    x = np.linalg.solve(K, np.vstack([uv.T, np.ones(len(uv))]))
    x = (x / x[2]).T
    out, _ = cv2.projectPoints(
        x.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), np.asarray(K, float), np.asarray(distortion, float)
    )
    return out.reshape(-1, 2)
