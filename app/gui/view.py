"""Where a browser's 3-D view looks, and how wide its panels are: the framed view of the arm,
the plate and the cameras (at start, after every Reset or robot change, and on **Frame view**),
the view down a camera while target points are picked on its frustum's image, and the widths of
the image panel and the controls for the browser's viewport.

The images' panel is docked on the left and takes its own room: the 3-D canvas starts beside it
(the browser reports the window's width, not the canvas's). The controls float over the canvas's
right side.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from app.scene import default_camera_pose, framed_camera_pose

if TYPE_CHECKING:
    from app.lab import Lab

#: Width of the controls (px) per Viser theme preset (24 or 20 em of 16 px), with their margins.
CONTROL_PX = {"large": 384.0 + 30.0, "medium": 320.0 + 30.0}
#: The image panel's width (px): at least this, more on wide screens (its images fill it).
PANEL_MIN_PX, PANEL_MAX_PX = 400.0, 640.0
#: The docked panel's border (px): the canvas beside it is this much narrower again.
PANEL_BORDER_PX = 4.0
#: Below this viewport width the controls take the narrower preset: the 3-D view keeps room.
NARROW_PX = 1500


@dataclass(frozen=True)
class Layout:
    """The panels of one browser's viewport.

    Attributes:
        panel_px: the docked image panel's width.
        control_width: Viser's preset for the controls ("large" or "medium").
        image_scale: display image width / camera image width (the images fill the panel).
    """

    panel_px: float
    control_width: str
    image_scale: float

    @property
    def controls_px(self) -> float:
        return CONTROL_PX[self.control_width]


def layout_for(width_px: float, height_px: float, image_size: tuple[int, int]) -> Layout:
    """The panels for a ``width_px`` × ``height_px`` viewport and camera images of ``image_size``.

    The image panel is as wide as two stacked images (with the status, labels and legend, about
    190 px) fit its height, within [PANEL_MIN_PX, PANEL_MAX_PX] and never more than a third of
    the width: at 1280×800 400 px, at 1920×1080 about 560 px.
    """
    if width_px <= 0 or height_px <= 0:
        raise ValueError(f"bad viewport: {width_px}×{height_px}")
    W, H = image_size
    fit_h = (height_px - 190.0) / 2.0 * W / H + 24.0  # images' height fills the column
    panel = float(np.clip(min(fit_h, width_px / 3.0), PANEL_MIN_PX, PANEL_MAX_PX))
    control = "medium" if width_px < NARROW_PX else "large"
    return Layout(round(panel), control, (panel - 24.0) / W)


def aim(camera, lab: Lab, layout: Layout, canvas: tuple[float, float] | None) -> None:
    """Frame the arm, the cameras and the plate in the part of a browser's 3-D ``canvas``
    (width, height px, beside the image panel) that the controls leave free; ``camera``: its
    ``viser.CameraHandle``. The plain side view when no canvas is known yet."""
    try:
        if canvas is None:
            raise ValueError("no canvas yet")
        position, look_at = framed_camera_pose(
            lab,
            fov_rad=float(camera.fov),
            width_px=max(canvas[0], 200),
            height_px=canvas[1],
            right_px=layout.controls_px,
        )
    except (AssertionError, ValueError):  # no viewport reported yet: the plain side view
        position, look_at = default_camera_pose(lab)
    camera.up_direction = (0.0, 0.0, 1.0)
    camera.position = position
    camera.look_at = look_at


def pick_view(
    T_world_camera: np.ndarray,
    image_half_height_m: float,
    image_depth_m: float,
    aspect: float,
    *,
    fov_rad: float,
    width_px: float,
    height_px: float,
    right_px: float,
    fill: float = 0.85,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, float]]:
    """A view straight down a camera's axis onto its frustum's image, the image filling the
    part of the canvas the controls leave free (``fill`` of it), upright as the camera sees it.

    Args:
        T_world_camera: (4, 4) the camera (x right, y down, z forward).
        image_half_height_m, image_depth_m: the frustum's image plane in the camera's frame.
        aspect: the image's width / height.
        fov_rad, width_px, height_px: the viewer's vertical field of view and its canvas.
        right_px: canvas width covered by the controls on the right.

    Returns:
        (position, look_at, up_direction, (x_px, y_px)): the viewer's pose, and where on the
        canvas the image's centre is.
    """
    if not (0 < fov_rad < np.pi) or width_px <= 0 or height_px <= 0:
        raise ValueError(f"bad viewport: fov {fov_rad}, {width_px}×{height_px}")
    R, t = T_world_camera[:3, :3], T_world_camera[:3, 3]
    x_axis, y_axis, z_axis = R[:, 0], R[:, 1], R[:, 2]
    free_w = max(width_px - right_px, 0.3 * width_px)
    f_px = 0.5 * height_px / np.tan(fov_rad / 2)
    # Distance from the image plane so that the image spans fill × the free part.
    half_w_m = image_half_height_m * aspect
    dist = f_px * max(half_w_m / (0.5 * fill * free_w), image_half_height_m / (0.5 * fill * height_px))
    centre = t + image_depth_m * z_axis  # the image's centre
    eye_x = 0.5 * free_w - 0.5 * width_px  # the free part's centre, px right of the canvas centre
    # Look at a point beside the image so that the image lands in the free part's centre.
    shift = -eye_x * dist / f_px
    position = centre - dist * z_axis + shift * x_axis
    look_at = position + z_axis
    return position, look_at, -y_axis, (0.5 * width_px + eye_x, 0.5 * height_px)
