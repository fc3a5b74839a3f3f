"""The servo with what a real camera does in motion: blur that loses markers at speed, images behind
their readings, one period of command latency (`projkin.sim.blur_plant.BlurPlant`)."""

import numpy as np
import pytest

from helpers.sim_cases import fitted
from projkin.baselines.plant import rms_error
from projkin.geometry.kinematics import predict
from projkin.control.servo import Servo
from projkin.control.config import ServoConfig
from projkin.sim.blur_plant import BlurPlant
from projkin.sim.trials import random_configurations

PERIODS = 60


def _run(case, goal, config, *, exposure, latency, detect_max_px=12.0, stamps=True):
    tl, tr = case.scene.observe(goal)
    plant = BlurPlant(case.scene, case.scene.robot.q_reference.copy(), exposure=exposure, latency_periods=latency,
                      detect_max_px=detect_max_px, rng=np.random.default_rng(3))
    servo = Servo(case.model, tl, tr, config)
    errors = []
    for _ in range(PERIODS):
        errors.append(rms_error(*plant.true_images(), tl, tr))
        q, left, right = plant.read()
        if stamps:
            cmd = servo.step(q, left, right, t=plant.t, t_image=plant.t_image)
        else:
            cmd = servo.step(q, left, right)
        plant.command(cmd.qdot)
    errors.append(rms_error(*plant.true_images(), tl, tr))
    return np.array(errors), plant.lost


def _reached(errors, px=0.5):
    hit = np.flatnonzero(errors < px)
    return (int(hit[0]), float(errors[hit[0]:].max())) if hit.size else (None, None)


@pytest.fixture(scope="module")
def case():
    return fitted("ur5", 2, True, 0.1)


@pytest.fixture(scope="module")
def goals(case):
    return random_configurations(case.scene, 3, max_offset=0.8, rng=np.random.default_rng(7002))


def test_blur_and_latency_cost_at_most_2_5x_the_sharp_periods_and_no_overshoot(case, goals):
    for goal in goals:
        sharp, _ = _run(case, goal, ServoConfig(), exposure=0.0, latency=0)
        n_sharp, _ = _reached(sharp)
        assert n_sharp is not None
        for stamps in (True, False):  # images stamped mid-exposure, or the lag learned from them
            blurred, lost = _run(case, goal, ServoConfig(), exposure=0.3, latency=1, stamps=stamps)
            n, after = _reached(blurred)
            assert n is not None and n <= 2.5 * n_sharp, (n, n_sharp, stamps)
            assert after <= 1.0, (after, stamps)


def test_without_the_image_speed_limit_the_blurred_servo_never_arrives(case, goals):
    """The defect the limit and the bridge fix: full speed blurs every marker away, the arm goes
    back to where they were seen, sharp again, full speed again: a limit cycle."""
    old = ServoConfig(learn_image_speed=False, bridge_periods=0)
    stuck = 0
    for goal in goals:
        blurred, lost = _run(case, goal, old, exposure=0.3, latency=1)
        stuck += _reached(blurred)[0] is None and lost > 0
    assert stuck >= 1


def test_told_image_speed_is_a_hard_bound_on_the_predicted_motion(case, goals):
    cfg = ServoConfig(max_image_speed_px=5.0)
    tl, tr = case.scene.observe(goals[0])
    servo = Servo(case.model, tl, tr, cfg)
    q = case.scene.robot.q_reference.copy()
    for _ in range(5):
        cmd = servo.step(q, *case.scene.observe(q))
        moved = np.linalg.norm(np.stack(predict(case.model, q + cfg.dt * cmd.qdot)) - np.stack(predict(case.model, q)),
                               axis=-1)
        assert np.nanmax(moved) <= 5.0 * 1.05  # first order: within a few per cent
        q = q + cfg.dt * cmd.qdot


def test_recovery_is_planned_from_the_motion_in_flight(case, goals):
    """Markers lost while a command is still in flight (one period of latency): the way back cancels
    the motion to come instead of assuming the arm is where it reads."""
    tl, tr = case.scene.observe(goals[0])
    servo = Servo(case.model, tl, tr, ServoConfig(latency_periods=1))
    q = case.scene.robot.q_reference.copy()
    first = servo.step(q, *case.scene.observe(q))
    assert np.abs(first.qdot).max() > 0.1
    lost = np.full((case.model.n_markers, 2), np.nan)
    back = servo.step(q, lost, lost)  # the arm has not moved yet: the command acts next period
    assert "moving back" in back.reason
    np.testing.assert_allclose(back.qdot, -first.qdot, atol=1e-9)


def test_images_behind_their_reading_are_matched_with_the_configuration_they_show(case, goals):
    """The same images and readings, with t_image or without: the step from t_image is the one a
    servo whose reading was the image's configuration takes."""
    tl, tr = case.scene.observe(goals[0])
    q0 = case.scene.robot.q_reference.copy()
    q1 = q0 + 0.05
    q_mid = 0.5 * (q0 + q1)
    images = case.scene.observe(q_mid)
    stamped = Servo(case.model, tl, tr, ServoConfig(learn_image_lag=False, latency_periods=0))
    stamped.step(q0, *case.scene.observe(q0), t=0.0)
    cmd = stamped.step(q1, *images, t=0.1, t_image=0.05)
    plain = Servo(case.model, tl, tr, ServoConfig(learn_image_lag=False, latency_periods=0))
    plain.step(q0, *case.scene.observe(q0), t=0.0)
    unstamped = plain.step(q1, *images, t=0.1)
    # Both plan from the reading q1 (no latency); the stamped one knows the images show q_mid.
    assert np.linalg.norm(q1 + 0.1 * cmd.qdot - goals[0]) < np.linalg.norm(q1 + 0.1 * unstamped.qdot - goals[0])
    with pytest.raises(ValueError, match="t_image"):
        stamped.step(q1, *images, t=0.2, t_image=0.3)
    with pytest.raises(ValueError, match="t_image"):
        stamped.step(q1, *images, t=0.3, t_image=float("nan"))
