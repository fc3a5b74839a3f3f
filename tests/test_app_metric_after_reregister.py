"""The metric report after Re-register cameras (GitHub issue 25, c): the report of the cameras as
they were goes stale the moment a camera is re-registered; it is dropped with the cameras it placed
in the robot's frame and recomputed, and the new one places the moved camera where it now is."""

from __future__ import annotations

import numpy as np
from helpers.lab import fitted_lab, wait_metric

from app.lab.preconditions import why_not
from app.lab_state import CommandKind

K = CommandKind


def camera_rows(md: str) -> dict[str, tuple[float, float]]:
    """The robot-frame table's ``error mm`` and ``error °`` per camera (against the simulator)."""
    section = md[md.index("Cameras in the robot's frame") :].splitlines()
    rows = [line.split("|")[1:-1] for line in section if line.startswith(("| left ", "| right "))]
    return {r[0].strip(): (float(r[4]), float(r[5])) for r in rows}


def pose_error(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(mm, °) between two camera poses (4, 4)."""
    R = T[:3, :3] @ truth[:3, :3].T
    deg = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))
    return 1000 * float(np.linalg.norm(T[:3, 3] - truth[:3, 3])), deg


def test_re_registering_a_camera_recomputes_the_metric_report():
    lab = fitted_lab()
    try:
        lab.push(K.METRIC)
        wait_metric(lab)
        old, old_frame = lab.state.metric_md, lab.fitter.robot_frame[1]
        assert max(camera_rows(old)["right"]) < 20.0, old
        lab.push(K.BUMP_CAMERA, "right")
        lab.push(K.RANDOM_TARGET)  # a second configuration to resect from
        lab.tick()
        lab.push(K.REREGISTER)
        lab.tick()
        assert "Re-registered camera right" in lab.state.status, lab.state.status
        # At once: the old report is gone, the cameras it placed with it (downloads disabled).
        md = lab.state.metric_md
        assert md != old and "camera right re-registered" in md and "recomputing" in md, md
        assert lab.fitter.robot_frame is None and lab.state.T_world_metric is None
        assert "press Metric upgrade first" in why_not(lab, (K.DOWNLOAD, "cameras_tf"))
        wait_metric(lab)
        new = lab.state.metric_md
        assert new != old and "Cameras in the robot's frame" in new, new
        # The moved camera where it now is (the simulator's camera, bumped by 3° and 3 cm); the
        # stale report's is where it was.
        truth = lab.scene.rig.T_world_right
        new_mm, new_deg = pose_error(lab.fitter.robot_frame[1].T_base_cam[1], truth)
        old_mm, old_deg = pose_error(old_frame.T_base_cam[1], truth)
        assert camera_rows(new)["right"] == (round(new_mm, 2), round(new_deg, 3)), new
        assert new_mm < 15.0 and new_deg < 2.0, (new_mm, new_deg)
        assert old_mm > 20.0 and old_deg > 2.0, (old_mm, old_deg)
    finally:
        lab.close()
