"""Servo law: gains, damped pseudo-inverse, limits, safe stops, convergence on an exact plant."""

import numpy as np
import pytest

from helpers.models import plant_model
from projkin.geometry import kinematics
from projkin.control.servo import Servo
from projkin.control.config import ServoConfig
from projkin.control.law import damped_pinv


def test_adaptive_gain_schedule():
    cfg = ServoConfig(gain="adaptive", lam_0=8.0, lam_inf=2.0, lam_slope=0.5)
    assert cfg.gain_at(0.0) == pytest.approx(8.0)
    assert cfg.gain_at(1e6) == pytest.approx(2.0)
    # Slope at zero is -λ'₀.
    assert (cfg.gain_at(1e-6) - cfg.gain_at(0.0)) / 1e-6 == pytest.approx(-0.5, rel=1e-3)
    assert ServoConfig(gain="constant", lam=0.7).gain_at(123.0) == 0.7


@pytest.mark.parametrize("kw", [{"gain": "fast"}, {"lam": -1.0}, {"dt": 0.0}, {"max_qdot": np.nan}, {"lam_0": 1.0, "lam_inf": 2.0}])
def test_bad_config_raises(kw):
    with pytest.raises(ValueError):
        ServoConfig(**kw)


def test_damped_pinv_is_pinv_when_well_conditioned_and_bounded_when_singular():
    rng = np.random.default_rng(0)
    J = rng.normal(size=(16, 6))
    Jp, cond = damped_pinv(J)
    assert np.allclose(Jp, np.linalg.pinv(J)) and cond == pytest.approx(np.linalg.cond(J))
    J[:, 5] = J[:, 4] * (1 + 1e-12)
    Jp, cond = damped_pinv(J)
    assert cond > 1e10 and np.abs(Jp).max() < 1e3 * np.abs(np.linalg.pinv(J[:, :5])).max()


def test_servo_converges_to_machine_precision_on_an_exact_plant():
    model, rng = plant_model(1)
    q0 = 0.1 * rng.normal(size=6)
    q_goal = q0 + rng.uniform(-0.3, 0.3, size=6)
    tl, tr = kinematics.predict(model, q_goal)
    servo = Servo(model, tl, tr, ServoConfig(tol_px=1e-7, max_qdot=1.0))
    q = q0.copy()
    for _ in range(100):
        cmd = servo.step(q, *kinematics.predict(model, q))
        assert np.abs(cmd.qdot).max() <= 1.0 + 1e-12
        if cmd.converged:
            break
        q = q + 0.1 * cmd.qdot
    assert cmd.converged and cmd.error_px < 1e-7


def test_servo_stops_when_markers_are_lost_and_resumes():
    model, rng = plant_model(2)
    q = 0.1 * rng.normal(size=6)
    tl, tr = kinematics.predict(model, q + 0.2)
    servo = Servo(model, tl, tr)
    left, right = kinematics.predict(model, q)
    lost = left.copy()
    lost[:2] = np.nan
    cmd = servo.step(q, lost, right)
    assert not cmd.converged and np.all(cmd.qdot == 0) and "lost" in cmd.reason
    cmd = servo.step(q, left, right)
    assert np.any(cmd.qdot != 0) and cmd.reason == "servoing"


def test_servo_respects_joint_limits():
    model, rng = plant_model(3)
    q = np.zeros(6)
    tl, tr = kinematics.predict(model, q + 0.3)
    servo = Servo(model, tl, tr, ServoConfig(q_lower=np.full(6, -0.01), q_upper=np.full(6, 0.01)))
    for _ in range(20):
        cmd = servo.step(q, *kinematics.predict(model, q))
        q = q + 0.1 * cmd.qdot
        assert np.all(np.abs(q) <= 0.01 + 1e-12)


def test_servo_rejects_bad_input():
    model, _ = plant_model(4)
    with pytest.raises(ValueError, match="target_left"):
        Servo(model, np.zeros((3, 2)), np.zeros((4, 2)))
    servo = Servo(model, np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="q"):
        servo.step(np.zeros(5), np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="left"):
        servo.step(np.zeros(6), np.zeros((4, 3)), np.zeros((4, 2)))
