"""Renderers of the simulated cameras: one interface, two implementations.

``renderer.render(q, camera) → (image (H, W) uint8, depth (H, W) float32)`` (``with_depth=False``:
depth None, faster), ``renderer.render_exposure(qs, camera) → image`` (renders at ``qs (S, n)``
averaged: motion blur) and
``renderer.visible(q, camera, depth) → (M,) bool`` (not hidden) and
``renderer.detectable(q, camera, depth) → (M,) bool`` (visible and large enough to be seen), for

- :class:`~projkin.sim.render.realistic.RealisticRenderer` — MuJoCo offscreen: meshes, floor,
  lights, a disc or ArUco plate, occlusion, then blur, noise, exposure and lens distortion;
- :class:`FlatRenderer` — OpenCV discs on black (:func:`~projkin.sim.render.flat.render_view`),
  fast and needing no GL; it sees every marker in front of the camera.

:func:`make_renderer` picks the realistic one and falls back to the flat one, with a notice,
when no GL context can be made.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from projkin.sim.render.effects import CameraEffects, lens_map
from projkin.sim.render.flat import CameraView, RenderConfig, render_view

if TYPE_CHECKING:
    from projkin.sim.scene import SimScene

__all__ = [
    "CameraView",
    "CameraEffects",
    "RenderConfig",
    "FlatRenderer",
    "make_renderer",
    "render_view",
    "camera_views",
    "lens_map",
    "RENDERER_KINDS",
]

RENDERER_KINDS = ("realistic", "flat")


def camera_views(rig) -> tuple[CameraView, CameraView]:
    """The (left, right) cameras of a :class:`projkin.sim.rig.StereoRig`."""
    return (
        CameraView(rig.K_left, rig.T_world_left, rig.image_size),
        CameraView(rig.K_right, rig.T_world_right, rig.image_size),
    )


@dataclass
class FlatRenderer:
    """The flat renderer behind the common interface.

    Args:
        scene: a :class:`projkin.sim.scene.SimScene`.
        config: look of the image.
        jitter_px: σ of the simulated marker measurement noise (see :func:`render_view`).
        rng: noise generator.
    """

    scene: SimScene
    config: RenderConfig = field(default_factory=RenderConfig)
    jitter_px: float = 0.0
    rng: np.random.Generator = field(default_factory=np.random.default_rng)
    name: str = "flat"

    def arm_polyline(self, q: np.ndarray) -> np.ndarray:
        robot = self.scene.robot
        T = robot.joint_placements(q)
        return np.vstack([[0.0, 0.0, 0.0], T[:, :3, 3], robot.T_world_flange(q)[:3, 3]])

    def render(
        self, q: np.ndarray, camera: CameraView, *, with_depth: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        X = self.scene.markers_world(q)
        img = render_view(
            camera, X, arm_points_world=self.arm_polyline(q), config=self.config, jitter_px=self.jitter_px, rng=self.rng
        )
        depth = np.full(img.shape, np.inf, np.float32) if with_depth else None  # nothing hides anything
        return img, depth

    def render_exposure(self, qs: np.ndarray, camera: CameraView) -> np.ndarray:
        """A motion-blurred image: the noise-free disc images at configurations ``qs (S, n)``
        averaged, then the sensor noise added once. Returns (H, W) uint8."""
        from dataclasses import replace

        from projkin.sim.render.flat import sensor_noise

        qs = np.atleast_2d(np.asarray(qs, float))
        if qs.ndim != 2 or not len(qs):
            raise ValueError(f"qs: expected (S, n) configurations, S >= 1, got shape {qs.shape}")
        clean = replace(self.config, sensor_noise=0.0)
        acc = np.zeros(tuple(camera.image_size)[::-1], np.float32)
        for q in qs:
            acc += render_view(
                camera,
                self.scene.markers_world(q),
                arm_points_world=self.arm_polyline(q),
                config=clean,
                jitter_px=self.jitter_px,
                rng=self.rng,
            )
        acc /= np.float32(len(qs))
        if self.config.sensor_noise > 0:
            H, W = acc.shape
            acc += sensor_noise((H, W), self.rng) * np.float32(self.config.sensor_noise)
        return np.clip(acc, 0, 255).astype(np.uint8)

    def visible(self, q: np.ndarray, camera: CameraView, depth: np.ndarray | None = None) -> np.ndarray:
        uv, z = camera.project(self.scene.markers_world(q))
        W, H = camera.image_size
        return (
            np.isfinite(uv).all(axis=1)
            & (z > 0)
            & (uv[:, 0] >= 0)
            & (uv[:, 0] <= W - 1)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] <= H - 1)
        )

    def detectable(self, q: np.ndarray, camera: CameraView, depth: np.ndarray | None = None) -> np.ndarray:
        """The flat renderer draws every marker at full size: detectable where visible."""
        return self.visible(q, camera, depth)

    def close(self) -> None:
        pass


def make_renderer(
    scene,
    kind: str = "realistic",
    *,
    plate=None,
    effects: CameraEffects | None = None,
    rng: np.random.Generator | None = None,
    notice=None,
    samples: int = 4,
    background_scale: float = 1.0,
):
    """A renderer for ``scene``.

    Args:
        scene: a :class:`projkin.sim.scene.SimScene`.
        kind: ``"realistic"`` (MuJoCo; the flat one when no GL context can be made) or ``"flat"``.
        plate: :class:`~projkin.sim.render.realistic.PlateLook` (realistic only).
        effects: camera effects (realistic only).
        rng: noise generator.
        notice: called with a one-line message when falling back; default: a ``RuntimeWarning``.
        samples: anti-aliasing samples per pixel on the realistic renderer's marker plate (4: 2×2
            supersampling, accurate centroids; 0: none).
        background_scale: the realistic renderer's resolution outside the plate (1 full; 0.5, the
            live mode, renders a quarter of those pixels).

    Returns:
        An object with ``render(q, camera)``, ``visible(q, camera, depth)``, ``name``.
    """
    if kind not in RENDERER_KINDS:
        raise ValueError(f"renderer kind: expected one of {', '.join(RENDERER_KINDS)}, got {kind!r}")
    rng = np.random.default_rng() if rng is None else rng
    if kind == "realistic":
        try:
            from projkin.sim.render.realistic import PlateLook, RealisticRenderer

            return RealisticRenderer(
                scene,
                plate=plate or PlateLook(),
                effects=effects or CameraEffects(),
                rng=rng,
                samples=samples,
                background_scale=background_scale,
            )
        except (RuntimeError, ImportError, OSError, AttributeError) as e:  # AttributeError: an old MuJoCo
            message = f"realistic renderer unavailable, using the flat renderer: {' '.join(str(e).split())[:300]}"
            if notice is not None:
                notice(message)
            else:
                warnings.warn(message, RuntimeWarning, stacklevel=2)
    return FlatRenderer(scene, rng=rng)
