"""Latency: the servo measures how the arm follows its commands and plans from where the motion
in flight will put it, so it settles on a plant with dynamics and 1–2 periods of latency."""

import numpy as np
import pytest

from helpers.sim_cases import fitted
from projkin.baselines import run_loop
from projkin.control.latency import MotionResponse
from projkin.control.servo import Servo
from projkin.control.config import ServoConfig
from projkin.sim.dynamics import DynamicPlant
from projkin.sim.trials import random_configurations


@pytest.mark.parametrize("lag", [0, 1, 2, 3])
def test_a_pure_delay_is_measured_and_its_motion_in_flight_predicted(lag):
    rng = np.random.default_rng(lag)
    dt, n = 0.1, 6
    resp = MotionResponse(dt)
    q = np.zeros(n)
    sent = []
    for k in range(25):
        u = rng.uniform(-1, 1, n)
        resp.record(q, u)
        sent.append(u)
        q = q + (dt * sent[k - lag] if k >= lag else 0.0)  # what the robot does with them
    np.testing.assert_allclose(resp.weights, np.eye(4)[lag], atol=1e-9)
    expected = dt * sum(sent[-j] for j in range(1, lag + 1)) if lag else np.zeros(n)
    np.testing.assert_allclose(resp.in_flight(), expected, atol=1e-9)


def test_no_motion_keeps_the_immediate_response_and_a_known_lag_is_used_as_told():
    resp = MotionResponse(0.1)
    for _ in range(10):
        resp.record(np.zeros(3), np.zeros(3))
    np.testing.assert_array_equal(resp.weights, [1, 0, 0, 0])
    told = MotionResponse(0.1, fixed_lag=2)
    told.record(np.zeros(2), np.ones(2))
    told.record(np.zeros(2), 2 * np.ones(2))
    np.testing.assert_allclose(told.in_flight(), 0.1 * 3 * np.ones(2))
    with pytest.raises(ValueError, match="latency"):
        MotionResponse(0.1, fixed_lag=-1)
    with pytest.raises(ValueError, match="latency_periods"):
        ServoConfig(latency_periods=1.5)


def overshoot(e):
    low = np.flatnonzero(e < 0.1 * e[0])
    return 0.0 if not low.size else float(max(0.0, (e[low[0]:].max() - e[low[0]]) / e[0]))


@pytest.mark.parametrize("latency", [1, 2])
def test_servo_settles_on_a_dynamic_plant_with_latency_it_is_not_told(latency):
    case = fitted("ur5", 2, True, 0.1)
    sc = case.scene
    goal = random_configurations(sc, 1, max_offset=0.4, rng=np.random.default_rng(11))[0]
    tl, tr = sc.observe(goal)

    def run(config):
        plant = DynamicPlant(sc, sc.robot.q_reference.copy(), latency_periods=latency, rng=np.random.default_rng(3))
        return run_loop(Servo(case.model, tl, tr, config), plant, 40).error_px

    e = run(ServoConfig(tol_px=0.01))
    assert np.flatnonzero(e < 0.3)[0] <= 25
    assert np.sqrt(np.mean(e[-10:] ** 2)) < 0.3
    assert overshoot(e) < 0.2
    # Planning as if the arm followed at once (latency told as 0) is what fails.
    blind = run(ServoConfig(tol_px=0.01, latency_periods=0))
    assert np.sqrt(np.mean(blind[-10:] ** 2)) > 2 * np.sqrt(np.mean(e[-10:] ** 2))
