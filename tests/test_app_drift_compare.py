"""Compare tracking (GitHub issue 25, b): one camera drifts a few degrees and centimetres while
projkin's servo runs, twice from the same start on the same target (the race's machinery):
without camera tracking the servo holds the arm still naming the drifting camera; with tracking
it re-estimates the camera as it goes and reaches the goal."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.lab import fitted_lab

from app.headless import run_until
from app.lab.drift import DRIFT_DEG, DRIFT_M, DRIFT_PERIODS, drift_pose
from app.lab.preconditions import why_not
from app.lab_state import CommandKind, LabSettings, Phase

K = CommandKind


def angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def test_the_drifting_camera_holds_the_untracked_servo_and_the_tracked_one_converges():
    lab = fitted_lab()
    try:
        st = lab.state
        assert why_not(lab, K.COMPARE_TRACKING) == (
            "no target: press Random target (or set a goal configuration)"
        )
        lab.push(K.RANDOM_TARGET)
        lab.tick()
        goal = st.goal_q.copy()
        start = st.q.copy()
        T0 = {c: getattr(lab.scene.rig, f"T_world_{c}").copy() for c in ("left", "right")}
        lab.push(K.COMPARE_TRACKING)
        run_until(lab, {Phase.SERVOING}, 240, "the tracking comparison")
        camera = lab.drift.camera
        other = "right" if camera == "left" else "left"
        off, on = st.tracking["tracking off"], st.tracking["tracking on"]
        # The same start and target (both runs' first image error alike), the same servo.
        assert np.array_equal(off.q[0], start) and np.array_equal(on.q[0], start)
        assert abs(off.error_px[0] - on.error_px[0]) < 1.0, (off.error_px[0], on.error_px[0])
        # Without tracking: held still, the drifting camera named.
        assert not off.converged
        assert off.reason[-1].startswith(f"camera {camera} moved?"), off.reason[-1]
        assert not np.any(off.qdot[-1]) and off.error_px[-1] > 1.0
        # With tracking: re-estimated as it drifts, converged at the goal the target was set at.
        assert on.converged, (on.iterations, on.reason[-3:], st.status)
        assert any(f"camera {camera} re-estimated" in r for r in on.reason)
        assert on.iterations > DRIFT_PERIODS  # the camera drifted all the way during the run
        there = np.linalg.norm(lab.true_images(st.q) - lab.true_images(goal), axis=-1)
        assert np.median(there) < 0.5 and there.max() < 1.5, there
        # The camera drifted DRIFT_DEG and DRIFT_M; the other stayed.
        T = getattr(lab.scene.rig, f"T_world_{camera}")
        assert angle_deg(T[:3, :3] @ T0[camera][:3, :3].T) == pytest.approx(DRIFT_DEG, abs=1e-6)
        assert np.linalg.norm(T[:3, 3] - T0[camera][:3, 3]) == pytest.approx(DRIFT_M, abs=1e-9)
        assert np.array_equal(getattr(lab.scene.rig, f"T_world_{other}"), T0[other])
        # The status says each run's outcome.
        assert "tracking off: held still after" in st.status and f"camera {camera} moved?" in st.status
        assert "tracking on: converged" in st.status and st.status.endswith("Race done"), st.status
        # The race of all methods keeps its own results.
        assert st.race == {}
        # Lesson (e)'s last answer is this comparison's.
        from app.lessons import MOVED_CAMERA_LESSON, LessonLog, step_markdown

        answer = step_markdown(MOVED_CAMERA_LESSON, 3, True, lab, LessonLog())
        assert f"held the arm still after {off.iterations} periods" in answer, answer
        assert f"converged after {on.iterations} periods, camera {camera} re-estimated" in answer, answer
    finally:
        lab.close()


def test_drift_pose_goes_from_the_pose_to_the_drifted_one_and_checks_its_fraction():
    T0 = np.eye(4)
    T0[:3, 3] = [1.0, 2.0, 3.0]
    axis, d = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    assert np.allclose(drift_pose(T0, axis, d, 0.0), T0)
    T = drift_pose(T0, axis, d, 0.5)
    assert angle_deg(T[:3, :3]) == pytest.approx(DRIFT_DEG / 2)
    assert np.allclose(T[:3, 3], [1.0 + DRIFT_M / 2, 2.0, 3.0])
    with pytest.raises(ValueError, match="fraction"):
        drift_pose(T0, axis, d, 1.5)


def test_compare_tracking_needs_a_target_and_an_idle_lab():
    from app.lab import Lab

    lab = Lab(LabSettings(n_steps=3, n_held_out=0), animate=0)
    try:
        assert why_not(lab, K.COMPARE_TRACKING) == "no model: press Fit model first"
        lab.push(K.COMPARE_TRACKING)
        lab.tick()
        assert lab.state.status == "Error: no model: press Fit model first" and not lab.state.tracking
    finally:
        lab.close()
