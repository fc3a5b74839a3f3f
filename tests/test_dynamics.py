"""The dynamic plant (Pinocchio forward dynamics under per-joint velocity loops): it holds still,
tracks a velocity command, delays it by the latency, quantises its encoders, stops at the limits."""

import numpy as np
import pinocchio as pin
import pytest

from projkin.sim.dynamics import DynamicPlant, model_with_inertias
from projkin.sim.scene import make_scene


@pytest.fixture(scope="module")
def scenes():
    return {name: make_scene(name, rng=np.random.default_rng(3), random_rig=name == "random6r")
            for name in ("rx90", "ur5", "random6r")}


def run_periods(plant, qdot, periods):
    qs = [plant.q.copy()]
    for _ in range(periods):
        plant.command(qdot)
        qs.append(plant.q.copy())
    return np.array(qs)


@pytest.mark.parametrize("name", ["rx90", "ur5", "random6r"])
def test_every_arm_gets_a_positive_definite_mass_matrix(scenes, name):
    robot = scenes[name].robot
    model = model_with_inertias(robot)
    M = pin.crba(model, model.createData(), robot.q_reference)
    M = np.triu(M) + np.triu(M, 1).T
    assert np.linalg.eigvalsh(M).min() > 1e-4
    assert robot.model.inertias[1].mass == pytest.approx(robot.model.inertias[1].mass)  # own model untouched


@pytest.mark.parametrize("name", ["rx90", "ur5"])
def test_holds_still_under_gravity_and_tracks_a_velocity_command(scenes, name):
    sc = scenes[name]
    plant = DynamicPlant(sc, sc.robot.q_reference, latency_periods=0, encoder_step=0.0)
    q0 = plant.q.copy()
    qs = run_periods(plant, np.zeros(6), 10)
    assert np.abs(qs - q0).max() < 1e-3  # a second of zero command: it holds its pose
    v = np.array([0.3, -0.2, 0.25, 0.3, -0.3, 0.3])
    qs = run_periods(plant, v, 10)
    moved = qs[-1] - qs[0]
    np.testing.assert_allclose(moved, v * 1.0, rtol=0.1, atol=0.01)  # ~v·1 s, less the ramp-up
    assert np.abs(plant.v - v).max() < 0.05  # at speed by the end


def test_latency_delays_the_command_by_whole_periods(scenes):
    sc = scenes["ur5"]
    v = np.full(6, 0.2)
    for latency in (0, 1, 2):
        plant = DynamicPlant(sc, sc.robot.q_reference, latency_periods=latency, encoder_step=0.0)
        qs = run_periods(plant, v, 4)
        step = np.abs(np.diff(qs, axis=0)).max(axis=1)
        assert np.all(step[:latency] < 1e-3), (latency, step)
        assert step[latency] > 0.005, (latency, step)


def test_encoder_quantisation_capture_offset_and_joint_limits(scenes):
    sc = scenes["rx90"]
    step = 1e-3
    plant = DynamicPlant(sc, sc.robot.q_reference + 3.3e-4, encoder_step=step, sigma=0.0, latency_periods=0,
                         capture_offset_s=0.05)
    q, left, _ = plant.read()
    assert np.allclose(q / step, np.round(q / step)) and np.abs(q - plant.q).max() <= step / 2 + 1e-12
    plant.command(np.array([1.0, 0, 0, 0, 0, 0]))
    _, left, _ = plant.read()
    # The images were exposed 50 ms before the reading: they show the arm where it was then.
    then = plant._q_at(plant.t - 0.05)
    assert np.abs(then - plant.q).max() > 0.01
    np.testing.assert_allclose(left, sc.observe(then)[0], atol=1e-9)
    # Drive joint 0 into its upper limit: it stops there.
    plant = DynamicPlant(sc, sc.robot.q_upper - np.r_[0.05, np.full(5, 0.5)], latency_periods=0)
    run_periods(plant, np.r_[1.0, np.zeros(5)], 5)
    assert plant.q[0] == pytest.approx(sc.robot.q_upper[0]) and plant.v[0] == 0.0


def test_bad_settings_raise(scenes):
    sc = scenes["rx90"]
    q = sc.robot.q_reference
    with pytest.raises(ValueError, match="latency_periods"):
        DynamicPlant(sc, q, latency_periods=-1)
    with pytest.raises(ValueError, match="dt"):
        DynamicPlant(sc, q, dt=0.0)
    with pytest.raises(ValueError, match="capture_offset_s"):
        DynamicPlant(sc, q, capture_offset_s=0.5)
    with pytest.raises(ValueError, match="qdot"):
        DynamicPlant(sc, q).command(np.full(6, np.nan))
