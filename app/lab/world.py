"""The simulated world's checks: where a configuration is no pose for a target or a trial (the
joint limits, the servo's own visibility check, markers the detector could tell apart), and the
arm's skeleton that the flat images draw."""

from __future__ import annotations

import numpy as np

from projkin.control.targets import target_refusal

#: Pixels every marker keeps from the image border in planned and target configurations.
VISIBILITY_MARGIN_PX = 30.0
#: Markers closer than this in an image would merge into one blob.
MIN_MARKER_SEPARATION_PX = 14.0


def arm_polyline(robot, q: np.ndarray) -> np.ndarray:
    """(n + 2, 3) base, joint origins and flange: the silhouette's skeleton."""
    T = robot.joint_placements(q)
    return np.vstack([[0.0, 0.0, 0.0], T[:, :3, 3], robot.T_world_flange(q)[:3, 3]])


def refusal(scene, q: np.ndarray, margin: float = VISIBILITY_MARGIN_PX) -> str | None:
    """Why q is no pose for a target or a trial, in words (None: it is): the joint limits, the
    servo's own visibility check (`target_refusal`, every marker ``margin`` px inside both
    images, where the cameras see them), markers apart from each other."""
    if not scene.robot.within_limits(q):
        return "the configuration is outside the joint limits"
    uv = scene.rig.project(scene.markers_world(q), margin=-np.inf)  # NaN: behind a camera
    if not np.isfinite(uv).all():
        return f"{int((~np.isfinite(uv).all(-1)).sum())} marker image(s) behind a camera"
    why = target_refusal(uv, scene.rig.image_size, min_markers=scene.n_markers, margin=margin)
    if why is not None:
        return why
    for c in range(2):
        d = np.linalg.norm(uv[c][:, None] - uv[c][None], axis=-1)
        d[np.diag_indices_from(d)] = np.inf
        if d.min() < MIN_MARKER_SEPARATION_PX:
            i, j = np.unravel_index(np.argmin(d), d.shape)
            return (
                f"markers {i} and {j} are {d.min():.0f} px apart in the {('left', 'right')[c]} image "
                f"(under {MIN_MARKER_SEPARATION_PX:g} px the detector cannot tell them apart)"
            )
    return None
