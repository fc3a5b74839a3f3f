"""Robust to real data: outliers, missing markers, heavy noise; a servo that fails safe."""

import numpy as np
import pytest
from helpers.sim_cases import Case, fitted, held_out_errors

from projkin.control.config import ServoConfig
from projkin.control.safety import Watchdog
from projkin.control.servo import Servo
from projkin.estimation.calibration import calibrate
from projkin.sim.faults import corrupt
from projkin.sim.scene import make_scene
from projkin.sim.trials import make_trials, random_configurations

# Scenes and seeds as benchmarks/robustness.py (scene index i, draw d: trial noise from seed
# [i, d, 1], faults from [i, d, 2]). Before the rigidity prior, the LMedS-started F and the
# circle RANSAC, the draws marked * ended 1.6-1.8x the clean held-out error with 6-30 good
# observations rejected; all are now within 1.25x with none rejected.
SCENES = [("rx90", 0, False), ("ur5", 0, False), ("random6r", 3, True)]
HALF_PIXEL_CASES = [(0, 0), (0, 5), (1, 0), (2, 0), (2, 1), (2, 2), (2, 5)]  # * (0,5) (2,1) (2,2) (2,5)


def scene_and_trials(i: int, draw: int, sigma: float):
    robot, seed, random_rig = SCENES[i]
    scene = make_scene(robot, rng=np.random.default_rng(seed), random_rig=random_rig)
    return scene, make_trials(scene, sigma=sigma, rng=np.random.default_rng([i, draw, 1]), truth=False)


@pytest.mark.slow
@pytest.mark.parametrize("i, draw", HALF_PIXEL_CASES)
def test_outliers_and_missing_markers_at_half_a_pixel(i, draw):
    sigma = 0.5
    scene, trials = scene_and_trials(i, draw, sigma)
    clean = calibrate(trials)
    injected = corrupt(trials, np.random.default_rng([i, draw, 2]), outliers=0.05, missing=0.05)
    model = calibrate(trials)
    found = {tuple(o) for o in model.outliers}
    truth = {(s, m, c) for s, c, m in zip(*np.nonzero(injected))}
    assert len(found & truth) >= 0.9 * len(truth)
    assert len(found - truth) <= 0.02 * injected.size
    assert model.n_outliers == len(model.outliers)
    rng = np.random.default_rng(0)
    e_clean = np.median(held_out_errors(Case(scene, clean, sigma, rng)))
    e_corrupt = np.median(held_out_errors(Case(scene, model, sigma, rng)))
    assert e_corrupt <= 1.5 * e_clean
    assert e_clean < 0.8  # and the clean fit itself is sound (noise floor σ√2 = 0.71 px)


def test_wrist_joint_stays_determined_with_outliers():
    # benchmarks/robustness.py's rx90 draw 0 at 5 % outliers: the forearm-roll operator slid
    # to a degenerate one (cond H_J 9e4) that fitted its trial arc and predicted held-out
    # configurations 4000 px off; the rigidity prior keeps it a rigid twist.
    scene, trials = scene_and_trials(0, 0, 0.5)
    corrupt(trials, np.random.default_rng([0, 0, 2]), outliers=0.05, missing=0.0)
    model = calibrate(trials)
    assert np.median(held_out_errors(Case(scene, model, 0.5, np.random.default_rng(0)))) < 1.0
    assert not any("rank-deficient" in w for w in model.warnings)
    from projkin.geometry.rotations import frame_of
    conds = [np.linalg.cond(frame_of(H)) for H in model.operators]
    assert max(conds) < 10 * min(conds)


@pytest.mark.parametrize("recover", [False, True])
def test_servo_stops_or_backs_off_when_markers_are_lost_mid_run_and_resumes(recover):
    # recover=False: the arm holds still while too few markers are seen; recover=True (default):
    # it moves back along its own path towards where they were all seen, within the speed cap.
    # (Without bridging: by default markers lost in fast motion are first predicted by the model
    # for a few periods, `test_short_losses_in_fast_motion_are_bridged_by_the_model`.)
    case = fitted("rx90", 0, False, 0.1)
    scene = case.scene
    rng = np.random.default_rng(1)
    q_goal = random_configurations(scene, 1, max_offset=0.4, rng=rng)[0]
    servo = Servo(case.model, *scene.observe(q_goal), ServoConfig(recover=recover, bridge_periods=0))
    q = scene.robot.q_reference.copy()
    lost = 0
    for k in range(100):
        left, right = scene.observe(q, 0.1, rng)
        if 3 <= k < 8:  # the arm hides two markers from the left camera
            left[:2] = np.nan
        cmd = servo.step(q, left, right)
        if 3 <= k < 8:
            assert not cmd.converged and "lost" in cmd.reason
            assert np.abs(cmd.qdot).max() <= servo.config.max_qdot + 1e-12
            if recover:
                assert "moving back" in cmd.reason or np.all(cmd.qdot == 0)
            else:
                assert np.all(cmd.qdot == 0)
            lost += 1
        if cmd.converged:
            break
        q = q + 0.1 * cmd.qdot
    assert lost == 5 and cmd.converged


def test_short_losses_in_fast_motion_are_bridged_by_the_model():
    # The same hidden markers with the default bridge: predicted from the joint readings for a few
    # periods (the motion goes on), then, the loss lasting longer, the way back as above.
    case = fitted("rx90", 0, False, 0.1)
    scene = case.scene
    rng = np.random.default_rng(1)
    q_goal = random_configurations(scene, 1, max_offset=0.4, rng=rng)[0]
    servo = Servo(case.model, *scene.observe(q_goal), ServoConfig())
    q = scene.robot.q_reference.copy()
    reasons = []
    for k in range(100):
        left, right = scene.observe(q, 0.1, rng)
        if 3 <= k < 12:
            left[:2] = np.nan
        cmd = servo.step(q, left, right)
        if 3 <= k < 12:
            reasons.append(cmd.reason)
            assert not cmd.converged and np.abs(cmd.qdot).max() <= servo.config.max_qdot + 1e-12
        if cmd.converged:
            break
        q = q + 0.1 * cmd.qdot
    bridged = ["predicted by the model" in r for r in reasons]
    assert bridged[0] and sum(bridged) <= servo.config.bridge_periods + 1  # bounded in time
    assert any("lost" in r for r in reasons)  # then lost, as without the bridge
    assert cmd.converged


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
    # A single gross outlier mid-run is left out of that period, and said so; the servo goes on.
    # The arm is held at q: told it follows at once (no latency), the servo does not count its
    # first command (0.1 rad per joint, the whole way to the goal) as still in flight, so every
    # period it accepts moves. (With the latency prior the goal is "already reached" after one
    # period and the commands are rounding noise, 1e-16 rad/s, that `qdot != 0` cannot judge.)
    servo = Servo(case.model, *scene.observe(q + 0.1), ServoConfig(latency_periods=0))
    assert np.any(servo.step(q, left, right).qdot != 0)
    bad = left.copy()
    bad[2] += 30.0
    cmd = servo.step(q, bad, right)
    assert np.abs(cmd.qdot).max() > 0.1 and "without marker 2 left" in cmd.reason and cmd.n_visible == (3, 4)
    # Two in one camera: stop. With max_ignored=0, any jump stops.
    bad[0] -= 25.0
    assert np.all(servo.step(q, bad, right).qdot == 0)
    strict = Servo(case.model, *scene.observe(q + 0.1), ServoConfig(max_ignored=0))
    strict.step(q, left, right)
    assert np.all(strict.step(q, left + np.r_[0, 0, 30.0, 0][:, None] * [1, 0], right).qdot == 0)
    # The clean image after a corrupted one is accepted again (a bad reference cannot latch).
    cmd = servo.step(q, left, right)
    assert np.abs(cmd.qdot).max() > 0.1 and cmd.reason == "servoing", cmd


def test_servo_does_not_latch_on_an_outlier_below_the_jump_threshold():
    # An outlier just under jump_px becomes the reference; a later image 5 px the other way is
    # 23 px off that reference. Against the reference alone every following period would stop
    # (the reference never renews: latched); it agrees with the model's absolute prediction.
    case = fitted("rx90", 0, False, 0.0)
    scene = case.scene
    q = scene.robot.q_reference.copy()
    # The arm is held at q while the servo runs: told it follows at once (no latency), the servo
    # does not wait for its earlier commands to act, so every period that is not stopped moves.
    servo = Servo(case.model, *scene.observe(q + 0.1), ServoConfig(max_ignored=0, latency_periods=0))
    left, right = scene.observe(q)
    sneaky = left.copy()
    sneaky[1] += [18.0, 0.0]
    assert np.any(servo.step(q, sneaky, right).qdot != 0)
    other_way = left.copy()
    other_way[1] -= [5.0, 0.0]
    for _ in range(3):
        cmd = servo.step(q, other_way, right)
        assert np.any(cmd.qdot != 0) and cmd.reason == "servoing"


def test_servo_does_not_settle_on_a_look_alike_configuration():
    # benchmarks/robustness.py, random6r/3 draw 1, target 4, σ = 0.5 px: a configuration 1 rad
    # away puts the markers within 2.1 px of the target images. The cold IK accepted it (below
    # ik_accept_px = 2 px with the noise) and the servo wandered there for 100 periods.
    sigma = 0.5
    scene, trials = scene_and_trials(2, 1, sigma)
    model = calibrate(trials)
    goal = random_configurations(scene, 8, max_offset=0.4, rng=np.random.default_rng([2, 1, 4]))[4]
    tl, tr = scene.observe(goal)
    servo = Servo(model, tl, tr, ServoConfig(tol_px=3 * sigma))
    rng = np.random.default_rng([2, 1, 4, 5])
    q = scene.robot.q_reference.copy()
    for _ in range(40):
        cmd = servo.step(q, *scene.observe(q, sigma, rng))
        if cmd.converged:
            break
        q = q + servo.config.dt * cmd.qdot
    assert cmd.converged and np.abs(q - goal).max() < 0.05


def test_servo_does_not_creep_away_when_no_step_lowers_the_error():
    # benchmarks/compare.py, random6r/4/random rig, target 5, σ = 1 px: once at the target, the
    # warm IK goal stopped lowering the predicted error, the line search shrank every step to
    # 1/256 and the arm crept away for 70 periods (true error 0.4 -> 3.8 px).
    from projkin.baselines.plant import ScenePlant, run_loop

    scene = make_scene("random6r", rng=np.random.default_rng(4), random_rig=True)
    model = calibrate(make_trials(scene, sigma=0.1, rng=np.random.default_rng(1004)))
    goal = random_configurations(scene, 6, max_offset=0.4, rng=np.random.default_rng(5000 + 97 * 5 + 40))[5]
    tl, tr = scene.observe(goal)
    plant = ScenePlant(scene, scene.robot.q_reference.copy(), dt=0.1, sigma=1.0, max_joint_speed=1.0,
                       rng=np.random.default_rng([5, 5, 1000, 40]))
    log = run_loop(Servo(model, tl, tr, ServoConfig(tol_px=0.01)), plant, 100)
    assert np.sqrt(np.mean(log.error_px[-10:] ** 2)) < 1.0
