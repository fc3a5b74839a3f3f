"""The lab's cameras that move (GitHub issue 25): Bump a camera drifts the model's predictions off
the detected markers; Re-register cameras resects the moved camera from the views seen since the
bump (`projkin.estimation.resection.reregister`) and puts them back; the servo converges after."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.lab import fitted_lab

from app.headless import run_until
from app.lab import Lab
from app.lab.camera_bump import prediction_error_px
from app.lab.preconditions import why_not
from app.lab_state import CommandKind, LabSettings, Phase
from app.lessons import MOVED_CAMERA_LESSON, LessonLog, step_markdown

K = CommandKind


def camera_errors(lab: Lab) -> np.ndarray:
    """(2,) median px distance between the current frame's predictions and detections, per camera."""
    f = lab.state.frame
    d = np.linalg.norm(f.predictions - f.detections, axis=-1)
    return np.array([np.nanmedian(d[c]) for c in range(2)])


def command(lab: Lab, kind: CommandKind, payload=None) -> None:
    """Push one command and carry it out; fail with the lab's status on an error."""
    lab.pop_notices()
    lab.push(kind, payload)
    lab.tick()
    errors = [body for _, title, body in lab.pop_notices() if title == "Error"]
    assert not errors, errors


@pytest.fixture(scope="module")
def lab():
    lab = fitted_lab()
    yield lab
    lab.close()


@pytest.mark.parametrize("camera", ["right", "left"])
def test_a_bumped_camera_drifts_and_re_registration_puts_the_predictions_back(lab: Lab, camera: str):
    st = lab.state
    before = camera_errors(lab)
    assert before.max() < 1.0, before  # the fitted model on the cameras it was fitted with
    true_before = lab.scene.rig.P_left.copy() if camera == "left" else lab.scene.rig.P_right.copy()
    command(lab, K.BUMP_CAMERA, camera)
    c = ("left", "right").index(camera)
    moved = lab.scene.rig.P_left if camera == "left" else lab.scene.rig.P_right
    assert not np.allclose(moved, true_before)  # the simulated camera moved ...
    assert lab.views[c].T_world_camera is getattr(lab.scene.rig, f"T_world_{camera}")  # ... and its images
    bumped = camera_errors(lab)
    assert bumped[c] > 5.0, bumped  # the predictions drift off the moved camera's markers
    assert bumped[1 - c] < 1.0, bumped  # the other camera still agrees with the model
    assert f"Camera {camera} bumped" in st.status, st.status
    # One configuration seen since the bump: refused, saying why.
    assert "1 configuration since camera" in why_not(lab, K.REREGISTER)
    command(lab, K.RANDOM_TARGET)  # the cameras see the arm at the goal: a second configuration
    assert why_not(lab, K.REREGISTER) == ""
    command(lab, K.REREGISTER)
    after = camera_errors(lab)
    assert after.max() < 1.0, (after, st.status)
    assert f"Re-registered camera {camera}:" in st.status, st.status
    other = "right" if camera == "left" else "left"
    assert f"camera {other}" not in st.status, st.status  # the other camera is kept
    assert prediction_error_px(lab.capture(st.goal_q)) < 1.0  # at the goal too, not only where it was fitted
    command(lab, K.START_SERVO)
    run_until(lab, {Phase.SERVOING}, 120, "the servo after the re-registration")
    assert st.phase == Phase.CONVERGED, st.status
    assert st.log.error_px[-1] < 1.0, st.status
    # The lesson's answers are this run's numbers.
    answers = [step_markdown(MOVED_CAMERA_LESSON, k, True, lab, LessonLog()) for k in range(3)]
    assert f"Camera {camera} moved: its markers are {bumped[c]:.1f} px" in answers[0], answers[0]
    assert f"camera {camera}: " in answers[1] and "at 2 joint readings" in answers[1], answers[1]
    assert f"the predictions are now {lab.bumps.last_fit.after:.2f} px off" in answers[1], answers[1]
    assert lab.bumps.last_fit.after < 1.0
    assert f"ended at {st.log.error_px[-1]:.2f} px" in answers[2], answers[2]


def test_a_target_set_before_the_bump_moves_with_the_re_registered_camera(lab: Lab):
    st = lab.state
    command(lab, K.RANDOM_TARGET)
    goal = st.goal_q.copy()
    command(lab, K.BUMP_CAMERA, "left")
    true_targets = lab.true_images(goal)  # the goal's markers in the bumped cameras (simulator)
    stale = np.linalg.norm(st.targets - true_targets, axis=-1)
    assert np.median(stale[0]) > 5.0 and np.median(stale[1]) < 1.0, stale  # the left camera's is stale
    lab.capture(goal)  # the cameras see the arm at the goal (a second configuration)
    command(lab, K.REREGISTER)
    moved = np.linalg.norm(st.targets - true_targets, axis=-1)
    assert moved.max() < 1.5 and np.median(moved) < 0.5, moved
    command(lab, K.START_SERVO)
    run_until(lab, {Phase.SERVOING}, 120, "the servo to the moved target")
    assert st.phase == Phase.CONVERGED, st.status
    # The markers where they were at the goal the target was set at (the simulator's images).
    there = np.linalg.norm(lab.true_images(st.q) - true_targets, axis=-1)
    assert np.median(there) < 0.5 and there.max() < 1.5, there


@pytest.mark.parametrize(("camera", "target"), [("left", "before"), ("right", "before"), ("left", "after")])
def test_a_tracked_servo_re_estimates_the_bumped_camera_as_it_runs(lab: Lab, camera: str, target: str):
    """Setup ▸ Track cameras while servoing: no Re-register; the servo's readings are the data.
    A target set before the bump moves with the camera; one set after it already shows the goal
    where the moved camera sees it (it is kept)."""
    st = lab.state
    if target == "before":
        command(lab, K.RANDOM_TARGET)
    command(lab, K.BUMP_CAMERA, camera)
    if target == "after":
        command(lab, K.RANDOM_TARGET)
    assert lab.bumps.target_after_bump == (target == "after")
    goal = st.goal_q.copy()
    true_targets = lab.true_images(goal)
    st.settings.track_cameras = True
    try:
        command(lab, K.START_SERVO)
        run_until(lab, {Phase.SERVOING}, 120, "the tracked servo")
    finally:
        st.settings.track_cameras = False
    assert st.phase == Phase.CONVERGED, st.status
    assert any(f"camera {camera} re-estimated" in r for r in st.log.reason), st.log.reason[:5]
    there = np.linalg.norm(lab.true_images(st.q) - true_targets, axis=-1)
    assert np.median(there) < 0.5 and there.max() < 1.5, there  # at the goal the target was set at
    # The lab's model, targets and drawing followed the tracker.
    assert lab.bumps.moved is None
    assert np.nanmedian(np.linalg.norm(st.targets - true_targets, axis=-1)) < 0.5
    assert camera_errors(lab).max() < 1.0


def test_re_registering_cameras_that_did_not_move_keeps_the_model():
    # Its own lab, with the cameras as calibrated: the module's lab carries cameras re-estimated
    # by the tracked servos above from a window of periods near their goals, which can be several
    # px off at the configurations further away (a camera the views then rightly re-register,
    # 3 px -> 0.14 px RMS; how far off depends on the path each servo took).
    lab = fitted_lab()
    try:
        st = lab.state
        for _ in range(2):
            command(lab, K.RANDOM_TARGET)  # the cameras see the arm at two more configurations
        P = st.model.P_left.copy(), st.model.P_right.copy()
        command(lab, K.REREGISTER)
        assert st.status.startswith("No camera moved"), st.status
        assert np.array_equal(st.model.P_left, P[0]) and np.array_equal(st.model.P_right, P[1])
        rms = lab.bumps.last_fit.residual_px
        assert max(before for before, _ in rms.values()) < 0.5, rms  # where the model predicts: the noise
    finally:
        lab.close()


def test_bump_and_re_register_need_a_model_of_this_rig_and_an_idle_lab():
    lab = Lab(LabSettings(n_steps=3, n_held_out=0), animate=0)
    try:
        for kind in (K.BUMP_CAMERA, K.REREGISTER):
            assert why_not(lab, kind) == "no model: press Fit model first"
            lab.push(kind)
            lab.tick()
            assert lab.state.status == "Error: no model: press Fit model first"
        assert lab.bumps.moved is None
        lab.push(K.RUN_TRIALS)
        lab.tick()
        assert lab.state.phase == Phase.TRIALS
        assert why_not(lab, K.BUMP_CAMERA) == "cannot bump a camera while trial motions are running"
        assert why_not(lab, K.REREGISTER) == "cannot re-register the cameras while trial motions are running"
    finally:
        lab.close()


def test_a_bump_of_no_such_camera_is_refused(lab: Lab):
    with pytest.raises(ValueError, match="expected 'left' or 'right'"):
        lab.bumps.bump("middle")
    assert lab.bumps.moved is None


def test_moved_targets_keeps_an_unmoved_cameras_targets_and_checks_shapes(lab: Lab):
    from projkin.estimation.resection import moved_targets

    model, T = lab.state.model, lab.state.frame.detections
    left, right = moved_targets(model, model, T[0], T[1])
    assert np.array_equal(left, T[0]) and np.array_equal(right, T[1])
    with pytest.raises(ValueError, match="targets: expected two"):
        moved_targets(model, model, T[0][:-1], T[1])
