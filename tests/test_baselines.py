"""Baselines (calibrated stereo IBVS, Broyden UVS) on the simulator: kinematics, Jacobians,
convergence, the sanity match with projkin's servo, miscalibration, bad input."""

import numpy as np
import pytest

from helpers.sim_cases import fitted
from projkin.baselines import (BroydenConfig, BroydenUVS, CalibratedIBVS, IBVSConfig, MetricKinematics,
                               Miscalibration, Plant, ScenePlant, StereoCalibration, interaction_matrix,
                               run_loop)
from projkin.baselines.common import adaptive_gain
from projkin.control.servo import Servo
from projkin.control.config import ServoCommand, ServoConfig
from projkin.sim.scene import make_scene
from projkin.sim.trials import random_configurations

EASY = [("rx90", 0, False), ("ur5", 0, False), ("random6r", 3, True)]


def scene(name, seed, random_rig):
    return make_scene(name, rng=np.random.default_rng(seed), random_rig=random_rig)


def targets(sc, n, offset, seed):
    return random_configurations(sc, n, max_offset=offset, rng=np.random.default_rng(seed))


def first_below(e, x):
    hit = np.flatnonzero(np.asarray(e) < x)
    return int(hit[0]) if hit.size else None


def run(ctrl, sc, steps=60, sigma=0.0, seed=1):
    plant = ScenePlant(sc, sc.robot.q_reference.copy(), sigma=sigma, rng=np.random.default_rng(seed))
    return run_loop(ctrl, plant, steps)


@pytest.mark.parametrize("name, seed, random_rig", EASY)
def test_metric_kinematics_match_the_simulator(name, seed, random_rig):
    sc = scene(name, seed, random_rig)
    kin = MetricKinematics.from_robot(sc.robot)
    rng = np.random.default_rng(0)
    for q in rng.uniform(-2, 2, (5, 6)):
        assert np.allclose(kin.forward(q), sc.robot.T_world_flange(q), atol=1e-12)
        assert np.allclose(kin.flange_jacobian(q), sc.robot.flange_jacobian(q), atol=1e-12)


def test_ibvs_feature_jacobian_is_exact_with_exact_calibration():
    sc = scene("ur5", 2, True)
    q = sc.robot.q_reference
    left, right = sc.observe(q)
    ibvs = CalibratedIBVS.from_scene(sc, left, right)
    x = ibvs._normalise(np.stack([left, right]))
    J = ibvs.feature_jacobian(q, x, ibvs._depths(left, right), np.ones((2, 4), bool))
    num = np.zeros_like(J)
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = 1e-6
        num[..., i] = (ibvs._normalise(np.stack(sc.observe(q + dq)))
                       - ibvs._normalise(np.stack(sc.observe(q - dq)))) / 2e-6
    assert np.abs(J - num).max() < 1e-6 * np.abs(num).max()
    # The interaction matrix itself: a point on the optical axis at depth 2 moves opposite to the camera.
    L = interaction_matrix(np.zeros(1), np.zeros(1), np.full(1, 2.0))[0]
    assert np.allclose(L[:, :3], [[-0.5, 0, 0], [0, -0.5, 0]])


def test_visp_adaptive_gain():
    cfg = IBVSConfig()
    assert (cfg.lam_0, cfg.lam_inf, cfg.lam_slope) == (4.0, 0.4, 30.0)
    assert cfg.gain_at(0.0) == pytest.approx(4.0) and cfg.gain_at(1e3) == pytest.approx(0.4)
    assert (cfg.gain_at(1e-7) - cfg.gain_at(0.0)) / 1e-7 == pytest.approx(-30.0, rel=1e-4)
    assert adaptive_gain(0.1, 4.0, 0.4, 30.0) == pytest.approx(3.6 * np.exp(-30 * 0.1 / 3.6) + 0.4)
    # Broyden uses projkin's adaptive schedule with λ₀ = 8: its linear law needs the larger gain
    # near the target, where projkin's λ₀ = 4 only filters the noise after its IK goal.
    b, s = BroydenConfig(), ServoConfig(gain="adaptive", lam_0=8.0)
    assert b.lam_0 == 8.0 and ServoConfig().lam_0 == 4.0
    assert all(b.gain_at(x) == pytest.approx(s.gain_at(x)) for x in (0.0, 1.0, 50.0))


@pytest.mark.parametrize("name, seed, random_rig", EASY)
def test_baselines_converge_on_easy_scenes(name, seed, random_rig):
    sc = scene(name, seed, random_rig)
    for k, q_goal in enumerate(targets(sc, 2, 0.2, 10 + seed)):
        tl, tr = sc.observe(q_goal)
        for ctrl in (CalibratedIBVS.from_scene(sc, tl, tr, IBVSConfig(tol_px=0.05)),
                     BroydenUVS(6, tl, tr, BroydenConfig(tol_px=0.05))):
            log = run(ctrl, sc, steps=80, sigma=0.1, seed=k)
            assert all(isinstance(c, ServoCommand) for c in log.commands)
            assert max(np.abs(c.qdot).max() for c in log.commands) <= 1.0 + 1e-9
            final = np.sqrt(np.mean(log.error_px[-10:] ** 2))
            assert final < 0.3, f"{ctrl.name}, {name} target {k}: {final:.2f} px"


def test_broyden_probes_run_on_the_plant():
    sc = scene("rx90", 0, False)
    q_goal = targets(sc, 1, 0.2, 3)[0]
    uvs = BroydenUVS(6, *sc.observe(q_goal), BroydenConfig(probe_rad=0.04))
    plant = ScenePlant(sc, sc.robot.q_reference.copy(), sigma=0.0)
    assert isinstance(plant, Plant) and uvs.probing
    assert uvs.initialise(plant) == 6 and not uvs.probing
    assert np.isclose(plant.q[5] - sc.robot.q_reference[5], 0.04)  # last probe: joint 6 out by 0.04 rad
    # The probed Jacobian is the simulator's, to first order in the probe size.
    q = sc.robot.q_reference
    num = np.zeros((2, 4, 2, 6))
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = 1e-6
        num[..., i] = (np.stack(sc.observe(q + dq)) - np.stack(sc.observe(q - dq))) / 2e-6
    assert np.linalg.norm(uvs.jacobian - num) < 0.1 * np.linalg.norm(num)
    assert uvs.initialise(plant) == 0


def test_exact_ibvs_and_projkin_both_reach_the_target_without_noise():
    case = fitted("rx90", 0, False, 0.0)  # projkin fitted on noise-free trials
    sc = case.scene
    for q_goal in targets(sc, 2, 0.3, 21):
        tl, tr = sc.observe(q_goal)
        ours = run(Servo(case.model, tl, tr, ServoConfig(tol_px=1e-6)), sc, steps=50)
        ibvs = run(CalibratedIBVS.from_scene(sc, tl, tr, IBVSConfig(tol_px=1e-6)), sc, steps=80)
        assert ours.error_px[-1] < 1e-4 and ibvs.error_px[-1] < 1e-4
        # Same place in joint space (the images pin down the configuration).
        assert np.abs(ours.q[-1] - q_goal).max() < 1e-4 and np.abs(ibvs.q[-1] - q_goal).max() < 1e-4


def test_miscalibration_degrades_ibvs():
    sc = scene("rx90", 0, False)
    large = Miscalibration(focal_pct=3, cam_pos_mm=10, cam_rot_deg=1, dh_mm=2, dh_deg=0.5)
    exact_it, mis_it, mis_final = [], [], []
    for k, q_goal in enumerate(targets(sc, 3, 0.3, 31)):
        tl, tr = sc.observe(q_goal)
        e_exact = run(CalibratedIBVS.from_scene(sc, tl, tr, IBVSConfig(tol_px=1e-3)), sc).error_px
        mis = Miscalibration(**{**large.__dict__, "seed": k})
        e_mis = run(CalibratedIBVS.from_scene(sc, tl, tr, IBVSConfig(tol_px=1e-3), miscalibration=mis), sc).error_px
        exact_it.append(first_below(e_exact, 0.1))
        mis_it.append(first_below(e_mis, 0.1))
        mis_final.append(e_mis[-1])
    assert None not in exact_it
    cap = 61  # never reached within the run
    slower = sum((cap if m is None else m) > e for m, e in zip(mis_it, exact_it))
    assert slower >= 2 and np.mean([cap if m is None else m for m in mis_it]) > 1.2 * np.mean(exact_it)
    # The calibration the controller believes in really differs from the rig.
    ibvs = CalibratedIBVS.from_scene(sc, tl, tr, miscalibration=large)
    assert abs(ibvs.calibration.K[0, 0, 0] / sc.rig.K_left[0, 0] - 1) == pytest.approx(0.03)
    assert np.linalg.norm(ibvs.calibration.T_base_cam[0, :3, 3] - sc.rig.T_world_left[:3, 3]) == pytest.approx(0.01)


def test_projkin_reaches_0p2_px_no_slower_than_ibvs_and_faster_than_broyden():
    # The comparison plant (benchmarks/compare.py): 10 Hz, σ = 0.1 px, joints clipped at 1 rad/s,
    # targets within ±0.4 rad; default gains everywhere (no early stop).
    case = fitted("rx90", 0, False, 0.1)
    sc = case.scene
    its = {"projkin": [], "IBVS": [], "Broyden": []}
    for k, q_goal in enumerate(targets(sc, 3, 0.4, 41)):
        tl, tr = sc.observe(q_goal)
        for name, ctrl in (("projkin", Servo(case.model, tl, tr, ServoConfig(tol_px=0.01))),
                           ("IBVS", CalibratedIBVS.from_scene(sc, tl, tr, IBVSConfig(tol_px=0.01))),
                           ("Broyden", BroydenUVS(6, tl, tr, BroydenConfig(tol_px=0.01)))):
            its[name].append(first_below(run(ctrl, sc, steps=60, sigma=0.1, seed=k).error_px, 0.2))
    assert None not in its["projkin"]
    cap = lambda v: 61 if v is None else v  # noqa: E731
    assert all(p <= cap(i) for p, i in zip(its["projkin"], its["IBVS"])), its
    assert all(p < cap(b) for p, b in zip(its["projkin"], its["Broyden"])), its


def test_plant_clips_each_joint_independently():
    sc = scene("rx90", 0, False)
    plant = ScenePlant(sc, sc.robot.q_reference.copy(), dt=0.1, max_joint_speed=1.0)
    q0 = plant.q.copy()
    plant.command(np.array([3.0, -0.5, 0.0, -2.0, 0.0, 0.0]))
    assert np.allclose(plant.q - q0, [0.1, -0.05, 0, -0.1, 0, 0])


def test_bad_input_raises():
    sc = scene("rx90", 0, False)
    tl, tr = sc.observe(sc.robot.q_reference)
    q = sc.robot.q_reference
    ibvs = CalibratedIBVS.from_scene(sc, tl, tr)
    uvs = BroydenUVS(6, tl, tr)
    for ctrl in (ibvs, uvs):
        with pytest.raises(ValueError, match="q"):
            ctrl.step(np.zeros(5), tl, tr)
        with pytest.raises(ValueError, match="q"):
            ctrl.step(np.full(6, np.nan), tl, tr)
        with pytest.raises(ValueError, match="left"):
            ctrl.step(q, np.zeros((3, 2)), tr)
        with pytest.raises(ValueError, match="right"):
            ctrl.step(q, tl, np.full((4, 2), np.inf))
    with pytest.raises(ValueError, match="target_left"):
        CalibratedIBVS.from_scene(sc, np.zeros((4, 3)), tr)
    with pytest.raises(ValueError, match="differ"):
        BroydenUVS(6, tl, tr[:3])
    with pytest.raises(ValueError, match="no marker"):
        BroydenUVS(6, np.full((4, 2), np.nan), np.full((4, 2), np.nan))
    with pytest.raises(ValueError, match="n_joints"):
        BroydenUVS(0, tl, tr)
    with pytest.raises(ValueError, match="jacobian"):
        BroydenUVS(6, tl, tr, jacobian=np.zeros((2, 4, 2, 5)))
    with pytest.raises(ValueError, match="miscalibration"):
        CalibratedIBVS.from_scene(sc, tl, tr, miscalibration={"focal_pct": 1})
    for kw in ({"gain": "fast"}, {"lam_0": -1.0}, {"depth": "guess"}, {"lam_0": 0.1, "lam_inf": 0.4}, {"tol_px": 0}):
        with pytest.raises(ValueError):
            IBVSConfig(**kw)
    for kw in ({"update_rate": 0.0}, {"update_rate": 1.5}, {"probe_rad": -0.1}, {"probe_rad": 0.5}, {"dt": np.nan}):
        with pytest.raises(ValueError):
            BroydenConfig(**kw)
    for kw in ({"focal_pct": -1}, {"cam_rot_deg": np.inf}, {"focal_pct": 100}):
        with pytest.raises(ValueError, match="miscalibration"):
            Miscalibration(**kw)
    with pytest.raises(ValueError, match="axis_dirs"):
        MetricKinematics(np.zeros((6, 3)), np.zeros((6, 3)), np.eye(4))
    with pytest.raises(ValueError, match="q"):
        MetricKinematics.from_robot(sc.robot).forward(np.zeros(7))
    with pytest.raises(ValueError, match="K"):
        StereoCalibration(np.zeros((2, 3, 3)), np.stack([np.eye(4)] * 2))
    with pytest.raises(ValueError, match="T_base_cam"):
        StereoCalibration(np.stack([sc.rig.K_left] * 2), np.stack([2 * np.eye(4)] * 2))
    plant = ScenePlant(sc, q)
    with pytest.raises(ValueError, match="qdot"):
        plant.command(np.zeros(5))
    with pytest.raises(ValueError, match="sigma"):
        ScenePlant(sc, q, sigma=-1.0)


# ------------------------------------------------------------------------------------------------
# Calibrated IK (projkin's law on the metric model) and the ViSP-faithful gain input

@pytest.mark.parametrize("name, seed, random_rig", EASY)
def test_metric_projective_model_reproduces_the_simulator(name, seed, random_rig):
    from projkin.baselines import metric_projective_model
    from projkin.geometry.kinematics import predict
    from projkin.sim.trials import observe_many

    sc = scene(name, seed, random_rig)
    model = metric_projective_model(StereoCalibration.from_rig(sc.rig), MetricKinematics.from_robot(sc.robot),
                                    sc.plate.points_flange, sc.rig.image_size)
    q = targets(sc, 8, 0.5, 0)
    np.testing.assert_allclose(np.stack(predict(model, q)), np.stack(observe_many(sc, q)), atol=1e-8)
    # With joint-zero offsets and moved axes, the model still equals the believed metric kinematics.
    cal, kin = Miscalibration(dh_mm=2, dh_deg=0.5, focal_pct=1, seed=4).apply(
        StereoCalibration.from_rig(sc.rig), MetricKinematics.from_robot(sc.robot))
    bad = metric_projective_model(cal, kin, sc.plate.points_flange, sc.rig.image_size)
    X = np.einsum("kij,mj->kmi", np.stack([kin.forward(qk) for qk in q]), np.c_[sc.plate.points_flange, np.ones(4)])
    x = np.einsum("ij,kmj->kmi", cal.P[0], X)
    np.testing.assert_allclose(predict(bad, q)[0], x[..., :2] / x[..., 2:], atol=1e-8)
    assert np.abs(predict(bad, q)[0] - observe_many(sc, q)[0]).max() > 1.0  # the error is real


def test_calibrated_ik_reaches_the_target_with_projkins_gains():
    from projkin.baselines import CalibratedIK

    sc = scene("ur5", 2, True)
    goal = targets(sc, 1, 0.4, 7)[0]
    tl, tr = sc.observe(goal)
    ctrl = CalibratedIK.from_scene(sc, tl, tr, ServoConfig(tol_px=0.01))
    assert isinstance(ctrl, Servo) and ctrl.config.lam_0 == ServoConfig().lam_0
    e = run(ctrl, sc, steps=40).error_px
    assert first_below(e, 0.2) is not None and e[-1] < 0.05
    with pytest.raises(ValueError, match="miscalibration"):
        CalibratedIK.from_scene(sc, tl, tr, miscalibration="large")


def test_ibvs_visp_gain_input_is_the_joint_velocity_norm():
    sc = scene("rx90", 0, False)
    goal = targets(sc, 1, 0.3, 3)[0]
    tl, tr = sc.observe(goal)
    q0 = sc.robot.q_reference
    left, right = sc.observe(q0)
    a = CalibratedIBVS.from_scene(sc, tl, tr, IBVSConfig(gain_input="error", max_qdot=1e9)).step(q0, left, right)
    b = CalibratedIBVS.from_scene(sc, tl, tr, IBVSConfig(gain_input="visp", max_qdot=1e9)).step(q0, left, right)
    # Same direction (J⁺e), gains from different inputs: b's input is ‖qdot / λ‖∞.
    assert np.allclose(a.qdot / a.gain, b.qdot / b.gain, atol=1e-12)
    cfg = IBVSConfig()
    assert b.gain == pytest.approx(cfg.gain_at(float(np.abs(b.qdot / b.gain).max())))
    assert a.gain != pytest.approx(b.gain)
    e = run(CalibratedIBVS.from_scene(sc, tl, tr, IBVSConfig(gain_input="visp", tol_px=0.01)), sc, steps=120).error_px
    assert e[-1] < 0.2
    with pytest.raises(ValueError, match="gain_input"):
        IBVSConfig(gain_input="norm")
