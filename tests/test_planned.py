"""The planned servo (default gain): straight to the verified IK goal at the robot's limits — as
few periods as the plant allows, within the speed and acceleration limits, settling after."""

import numpy as np
import pytest

from helpers.sim_cases import fitted
from projkin.baselines import ScenePlant, run_loop
from projkin.control.servo import Servo
from projkin.control.config import ServoConfig
from projkin.sim.trials import random_configurations


def plant_bound(q0, goal, dt=0.1, speed=1.0):
    """Fewest periods any controller needs: the largest joint motion at full speed."""
    return int(np.ceil(np.abs(goal - q0).max() / (speed * dt) - 1e-9))


@pytest.mark.parametrize("robot, seed, rr", [("rx90", 0, False), ("ur5", 2, True)])
def test_planned_servo_reaches_the_target_at_the_plant_bound(robot, seed, rr):
    case = fitted(robot, seed, rr, 0.1)
    sc = case.scene
    q0 = sc.robot.q_reference.copy()
    for k, goal in enumerate(random_configurations(sc, 3, max_offset=0.4, rng=np.random.default_rng(40 + seed))):
        tl, tr = sc.observe(goal)
        plant = ScenePlant(sc, q0, sigma=0.1, rng=np.random.default_rng(k))
        log = run_loop(Servo(case.model, tl, tr, ServoConfig(tol_px=0.01)), plant, 30)
        reached = np.flatnonzero(log.error_px < 0.2)
        assert reached.size and reached[0] <= plant_bound(q0, goal) + 1, (k, log.error_px[:10])
        assert np.sqrt(np.mean(log.error_px[-10:] ** 2)) < 0.15  # and it settles there
        # The adaptive schedule (the paper's Fig 6) is slower: the planned default's reason to be.
        slow = run_loop(Servo(case.model, tl, tr, ServoConfig(tol_px=0.01, gain="adaptive")),
                        ScenePlant(sc, q0, sigma=0.1, rng=np.random.default_rng(k)), 30).error_px
        assert np.flatnonzero(slow < 0.2)[0] > reached[0]


def test_acceleration_limit_shapes_the_planned_motion():
    case = fitted("ur5", 2, True, 0.1)
    sc = case.scene
    q0 = sc.robot.q_reference.copy()
    goal = random_configurations(sc, 1, max_offset=0.4, rng=np.random.default_rng(3))[0]
    tl, tr = sc.observe(goal)
    a = 4.0
    cfg = ServoConfig(tol_px=0.01, max_qddot=a)
    log = run_loop(Servo(case.model, tl, tr, cfg), ScenePlant(sc, q0, sigma=0.1, rng=np.random.default_rng(0)), 40)
    qdot = np.array([c.qdot for c in log.commands])
    steps = np.abs(np.diff(np.vstack([np.zeros(6), qdot]), axis=0)).max(axis=1)
    moving = np.flatnonzero(log.error_px[:-1] > 1.0)  # the planned leg (near the goal: λ₀, no plan)
    assert steps[moving].max() <= a * cfg.dt + 1e-9
    assert np.abs(qdot).max() <= cfg.max_qdot + 1e-12
    assert np.flatnonzero(log.error_px < 0.2)[0] <= plant_bound(q0, goal) + 6
    assert np.sqrt(np.mean(log.error_px[-10:] ** 2)) < 0.15
    with pytest.raises(ValueError, match="max_qddot"):
        ServoConfig(max_qddot=0.0)
    with pytest.raises(ValueError, match="gain"):
        ServoConfig(gain="fast")


def test_the_lab_offers_the_planned_gain_and_it_is_faster_there(tmp_path):
    from app.headless import run_headless
    from app.lab_state import GAIN_MODES, LabSettings

    assert "planned" in GAIN_MODES
    fast = run_headless(LabSettings(robot="rx90", seed=1, gain="planned"), tmp_path / "planned", renderer="flat")
    slow = run_headless(LabSettings(robot="rx90", seed=1, gain="adaptive"), tmp_path / "adaptive", renderer="flat")
    assert fast["servo"]["converged"] and slow["servo"]["converged"]
    assert fast["servo"]["iterations"] < slow["servo"]["iterations"]
