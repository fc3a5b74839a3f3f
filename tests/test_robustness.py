"""Robust to real data: outliers, missing markers, heavy noise; a servo that fails safe."""

import numpy as np
import pytest

from projkin.calibration import calibrate
from projkin.servo import Servo, ServoConfig, Watchdog
from projkin.sim.faults import corrupt
from projkin.sim.scene import make_scene
from projkin.sim.trials import make_trials, random_configurations
from sim_cases import Case, fitted, held_out_errors


@pytest.mark.parametrize("robot, seed, random_rig", [("rx90", 0, False), ("ur5", 0, False), ("random6r", 3, True)])
def test_outliers_and_missing_markers_at_half_a_pixel(robot, seed, random_rig):
    sigma = 0.5
    rng = np.random.default_rng(seed)
    scene = make_scene(robot, rng=rng, random_rig=random_rig)
    trials = make_trials(scene, sigma=sigma, rng=rng)
    clean = calibrate(trials)
    corrupt_trials = make_trials(scene, sigma=sigma, rng=np.random.default_rng(seed))
    corrupt_trials.left, corrupt_trials.right = trials.left.copy(), trials.right.copy()
    injected = corrupt(corrupt_trials, rng)
    model = calibrate(corrupt_trials)
    found = {tuple(o) for o in model.outliers}
    truth = {(s, m, c) for s, c, m in zip(*np.nonzero(injected))}
    assert len(found & truth) >= 0.9 * len(truth)
    assert len(found - truth) <= 0.02 * injected.size
    assert model.n_outliers == len(model.outliers)
    e_clean = np.median(held_out_errors(Case(scene, clean, sigma, rng)))
    e_corrupt = np.median(held_out_errors(Case(scene, model, sigma, rng)))
    assert e_corrupt <= 1.5 * e_clean


def test_servo_stops_when_markers_are_lost_mid_run_and_resumes():
    case = fitted("rx90", 0, False, 0.1)
    scene = case.scene
    rng = np.random.default_rng(1)
    q_goal = random_configurations(scene, 1, max_offset=0.4, rng=rng)[0]
    servo = Servo(case.model, *scene.observe(q_goal), ServoConfig())
    q = scene.robot.q_reference.copy()
    stopped = 0
    for k in range(100):
        left, right = scene.observe(q, 0.1, rng)
        if 3 <= k < 8:  # the arm hides two markers from the left camera
            left[:2] = np.nan
        cmd = servo.step(q, left, right)
        if 3 <= k < 8:
            assert np.all(cmd.qdot == 0) and not cmd.converged and "lost" in cmd.reason
            stopped += 1
        if cmd.converged:
            break
        q = q + 0.1 * cmd.qdot
    assert stopped == 5 and cmd.converged


def test_servo_never_leaves_joint_limits_or_exceeds_speed():
    case = fitted("ur5", 0, False, 0.1)
    robot = case.scene.robot
    rng = np.random.default_rng(2)
    # Tight limits around the start: the goal lies outside them, so the servo must push against them.
    lo, hi = robot.q_reference - 0.15, robot.q_reference + 0.15
    cfg = ServoConfig(q_lower=lo, q_upper=hi, max_qdot=0.5)
    q_goal = robot.q_reference + rng.uniform(-0.4, 0.4, 6)
    servo = Servo(case.model, *case.scene.observe(q_goal), cfg)
    q = robot.q_reference.copy()
    for _ in range(60):
        cmd = servo.step(q, *case.scene.observe(q, 0.1, rng))
        assert np.abs(cmd.qdot).max() <= 0.5 + 1e-12
        q = q + cfg.dt * cmd.qdot
        assert np.all(q >= lo - 1e-12) and np.all(q <= hi + 1e-12)


def test_servo_stops_on_an_implausible_jump():
    case = fitted("rx90", 0, False, 0.0)
    scene = case.scene
    q_goal = scene.robot.q_reference + 0.1
    servo = Servo(case.model, *scene.observe(q_goal), ServoConfig())
    q = scene.robot.q_reference.copy()
    cmd = servo.step(q, *scene.observe(q))
    left, right = scene.observe(q)
    swapped = left[[1, 0, 2, 3]] + 200.0  # mislabelled, displaced blobs
    cmd = servo.step(q, swapped, right)
    assert np.all(cmd.qdot == 0) and "jump" in cmd.reason


def test_watchdog_never_applies_a_stale_command():
    dog = Watchdog(period=0.1)
    assert dog.applied(0.0, 6).tolist() == [0.0] * 6
    dog.command(np.ones(6), t=1.0)
    assert np.all(dog.applied(1.05) == 1.0)
    assert np.all(dog.applied(1.1) == 1.0)
    assert np.all(dog.applied(1.11) == 0.0)
    assert np.all(dog.applied(0.99) == 0.0)  # a clock going backwards is not trusted either
    with pytest.raises(ValueError):
        Watchdog(period=0.0)


def test_servo_checks_the_first_image_and_single_outliers():
    case = fitted("rx90", 0, False, 0.0)
    scene = case.scene
    q = scene.robot.q_reference.copy()
    servo = Servo(case.model, *scene.observe(q + 0.1), ServoConfig())
    left, right = scene.observe(q)
    swapped = left[[1, 0, 2, 3]]  # mislabelled from the very first image
    cmd = servo.step(q, swapped, right)
    assert np.all(cmd.qdot == 0) and "jump" in cmd.reason
    servo.accept_images()  # the operator overrides: the next image is taken as it is
    assert np.any(servo.step(q, swapped, right).qdot != 0)
    # A single gross outlier mid-run stops one period, then the servo goes on.
    servo = Servo(case.model, *scene.observe(q + 0.1), ServoConfig())
    assert np.any(servo.step(q, left, right).qdot != 0)
    bad = left.copy()
    bad[2] += 30.0
    assert np.all(servo.step(q, bad, right).qdot == 0)
    assert np.any(servo.step(q, left, right).qdot != 0)
