"""The servo on arms and rigs it was not built for: targets outside the images, markers that would
leave the images on the way, markers lost, and redundant (7-joint) arms."""

from __future__ import annotations

import json
from functools import lru_cache

import numpy as np
import pytest

from helpers.cli import run_projkin
from helpers.models import plant_model
from helpers.poe_arms import make_arm
from projkin import io
from projkin.geometry import kinematics
from projkin.control.image_ik import nearest_solution
from projkin.control.servo import Servo
from projkin.control.config import ServoConfig
from projkin.control.targets import outside_images


def test_a_target_outside_an_image_is_refused_naming_the_marker(tmp_path):
    model, rng = plant_model(3)
    tl, tr = kinematics.predict(model, 0.1 * rng.normal(size=6))
    bad = tl.copy()
    bad[2] = [model.image_size[0] + 40.0, 100.0]
    with pytest.raises(ValueError, match="target_left: marker 2 .* outside the 10000x10000 image"):
        Servo(model, bad, tr)
    few = tr.copy()
    few[1:] = np.nan
    with pytest.raises(ValueError, match="at least 3"):
        Servo(model, tl, few)
    # The command line: exit 2, one error line, before reading any input.
    io.save_model(model, tmp_path / "model.json")
    (tmp_path / "target.json").write_text(json.dumps({"left": bad.tolist(), "right": tr.tolist()}))
    r = run_projkin("servo", tmp_path / "model.json", "--target", tmp_path / "target.json", stdin="")
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.startswith("error:") and "outside" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def _plant_run(model, q0, tl, tr, config, steps=150):
    servo = Servo(model, tl, tr, config)
    q = q0.copy()
    trace = []
    for _ in range(steps):
        left, right = kinematics.predict(model, q)
        trace.append((q.copy(), np.stack([left, right])))
        cmd = servo.step(q, left, right)
        if cmd.converged:
            break
        q = q + config.dt * cmd.qdot
    return cmd, trace


def _boxed_case():
    """An exact plant whose images are cut to the box around the start and goal images: the
    straight joint-space path between them takes markers out of that box."""
    for seed in range(40):
        model, rng = plant_model(seed)
        q0 = 0.1 * rng.normal(size=6)
        q_goal = q0 + rng.uniform(-0.5, 0.5, size=6)
        s0 = np.stack(kinematics.predict(model, q0))
        s1 = np.stack(kinematics.predict(model, q_goal))
        pts = np.concatenate([s0.reshape(-1, 2), s1.reshape(-1, 2)])
        lo = pts.min(0) - 6.0
        T = np.array([[1.0, 0, -lo[0]], [0, 1.0, -lo[1]], [0, 0, 1.0]])
        model.P_left, model.P_right = T @ model.P_left, T @ model.P_right
        size = np.ceil(pts.max(0) - lo + 6.0).astype(int)
        model.image_size = (int(size[0]), int(size[1]))
        path = np.stack([np.stack(kinematics.predict(model, q0 + t * (q_goal - q0))) for t in np.linspace(0, 1, 41)])
        if outside_images(path.reshape(-1, model.n_markers, 2), model.image_size).any():
            return model, q0, q_goal
    raise AssertionError("no case found")


def test_markers_stay_inside_both_images_where_the_straight_path_would_leave_them():
    model, q0, q_goal = _boxed_case()
    tl, tr = kinematics.predict(model, q_goal)
    cmd, trace = _plant_run(model, q0, tl, tr, ServoConfig(tol_px=0.05))
    assert cmd.converged
    for _, s in trace:
        assert not outside_images(s, model.image_size).any()
    # Without the check, the same servo would have left the images on this case.
    cmd_free, trace_free = _plant_run(model, q0, tl, tr, ServoConfig(tol_px=0.05, keep_in_view=False))
    assert any(outside_images(s, model.image_size).any() for _, s in trace_free)


def test_lost_markers_send_the_arm_back_along_its_path_until_they_are_seen():
    model, rng = plant_model(4)
    q0 = 0.1 * rng.normal(size=6)
    tl, tr = kinematics.predict(model, q0 + 0.3)
    servo = Servo(model, tl, tr, ServoConfig())
    q = q0.copy()
    for _ in range(3):
        cmd = servo.step(q, *kinematics.predict(model, q))
        q = q + 0.1 * cmd.qdot
    q_lost = q.copy()
    left, right = kinematics.predict(model, q)
    left[:2] = np.nan  # two markers out of the left image: 2 left, fewer than 3
    cmd = servo.step(q, left, right)
    assert "moving back" in cmd.reason and np.linalg.norm(cmd.qdot) > 0
    q_back = q + 0.1 * cmd.qdot
    assert np.linalg.norm(q_back - q0) < np.linalg.norm(q_lost - q0)  # back towards where it came from
    cmd = servo.step(q_back, *kinematics.predict(model, q_back))  # seen again: on towards the target
    assert cmd.reason.startswith("servoing")
    # Without a path to go back along, it holds still and says why.
    fresh = Servo(model, tl, tr, ServoConfig())
    cmd = fresh.step(q, left, right)
    assert np.all(cmd.qdot == 0) and "lost" in cmd.reason


@lru_cache(maxsize=None)
def _seven_joint_case():
    """A random 7R product-of-exponentials arm and its exact projective model (the arm's twists
    seen through a random homography: what a perfect calibration recovers)."""
    from projkin.model import ProjectiveModel

    rng = np.random.default_rng(11)
    arm = make_arm(["revolute"] * 7, rng)
    G = np.eye(4) + 0.2 * rng.normal(size=(4, 4))
    Gi = np.linalg.inv(G)
    X = arm.plate @ arm.flange0[:3, :3].T + arm.flange0[:3, 3]
    model = ProjectiveModel(operators=np.stack([Gi @ T @ G for T in arm.twists]), markers=np.c_[X, np.ones(len(X))] @ Gi.T,
                            P_left=arm.rig.P_left @ G, P_right=arm.rig.P_right @ G, image_size=arm.rig.image_size)
    return arm, model


def test_nearest_solution_walks_the_self_motion_to_the_reference():
    arm, model = _seven_joint_case()
    rng = np.random.default_rng(0)
    q_goal = arm.reference_q + rng.uniform(-0.3, 0.3, 7)
    s_goal = np.stack(kinematics.predict(model, q_goal))
    q_ref = arm.reference_q
    res = nearest_solution(model, s_goal, q_goal, q_ref)
    assert res.error_px < 1e-6
    assert np.linalg.norm(res.q - q_ref) < np.linalg.norm(q_goal - q_ref) - 1e-3
    # First-order optimality: what is left of q_ref - q lies in the images' directions.
    from projkin.geometry.jacobian import image_jacobian
    J = image_jacobian(model, res.q)[0].reshape(-1, 7)
    null = np.linalg.svd(J)[2][-1]
    assert abs(null @ (q_ref - res.q)) < 1e-5


@pytest.mark.parametrize("seed", [0, 1])
def test_a_7_joint_arm_servos_with_the_least_joint_motion(seed):
    arm, model = _seven_joint_case()
    rng = np.random.default_rng(seed)
    q0 = arm.reference_q.copy()
    q_goal = q0 + rng.uniform(-0.4, 0.4, 7)
    tl, tr = arm.observe(q_goal, 0.0, rng)
    cfg = ServoConfig(tol_px=0.3)
    servo = Servo(model, tl, tr, cfg)
    q, path = q0.copy(), 0.0
    for _ in range(100):
        left, right = arm.observe(q, 0.1, rng)
        cmd = servo.step(q, left, right)
        if cmd.converged:
            break
        path += np.linalg.norm(cfg.dt * cmd.qdot)
        q = q + cfg.dt * cmd.qdot
    assert cmd.converged and cmd.error_px < 0.3
    assert path <= 1.15 * np.linalg.norm(q_goal - q0)
    # A preferred posture instead: the goal moves along the self-motion towards it.
    posture = q_goal + 0.5 * np.linalg.svd(
        __import__("projkin.geometry.jacobian", fromlist=["x"]).image_jacobian(model, q_goal)[0].reshape(-1, 7))[2][-1]
    servo = Servo(model, tl, tr, ServoConfig(tol_px=0.3, posture=posture))
    q = q0.copy()
    for _ in range(100):
        left, right = arm.observe(q, 0.1, rng)
        cmd = servo.step(q, left, right)
        if cmd.converged:
            break
        q = q + cfg.dt * cmd.qdot
    assert cmd.converged
    assert np.linalg.norm(q - posture) < np.linalg.norm(q_goal - posture)


def test_cli_servo_takes_a_posture_file(tmp_path):
    arm, model = _seven_joint_case()
    io.save_model(model, tmp_path / "model.json")
    tl, tr = kinematics.predict(model, arm.reference_q + 0.1)
    (tmp_path / "target.json").write_text(json.dumps({"left": tl.tolist(), "right": tr.tolist()}))
    (tmp_path / "posture.json").write_text(json.dumps({"q": [0.0] * 7}))
    left, right = kinematics.predict(model, arm.reference_q)
    line = json.dumps({"q": arm.reference_q.tolist(), "left": left.tolist(), "right": right.tolist()})
    base = ["servo", tmp_path / "model.json", "--target", tmp_path / "target.json"]
    r = run_projkin(*base, "--posture", tmp_path / "posture.json", stdin=line + "\n")
    assert r.returncode == 0, r.stderr
    assert np.linalg.norm(json.loads(r.stdout)["qdot"]) > 0
    (tmp_path / "bad.json").write_text(json.dumps({"q": [0.0] * 6}))
    r = run_projkin(*base, "--posture", tmp_path / "bad.json", stdin="")
    assert r.returncode == 2 and "bad.json" in r.stderr and "7" in r.stderr


def test_a_warm_ik_with_max_rank_keeps_off_the_self_motion():
    # Noisy goal images, solved from the noise-free goal: the minimum-norm steps reach the same
    # error without moving along the self-motion (J's null direction), which the images do not see.
    from projkin.control.image_ik import solve_image_ik
    from projkin.geometry.jacobian import image_jacobian

    arm, model = _seven_joint_case()
    rng = np.random.default_rng(3)
    q_goal = arm.reference_q + rng.uniform(-0.3, 0.3, 7)
    s_goal = np.stack(kinematics.predict(model, q_goal)) + rng.normal(0.0, 0.1, (2, model.n_markers, 2))
    null = np.linalg.svd(image_jacobian(model, q_goal)[0].reshape(-1, 7))[2][-1]
    free = solve_image_ik(model, s_goal, q_goal, mu0=1e-6)
    kept = solve_image_ik(model, s_goal, q_goal, mu0=1e-6, max_rank=6)
    assert kept.error_px <= free.error_px + 1e-6
    assert abs(null @ (kept.q - q_goal)) < 1e-5 < abs(null @ (free.q - q_goal))
    with pytest.raises(ValueError):
        solve_image_ik(model, s_goal, q_goal, max_rank=0)


def test_a_fitted_xarm7_servos_with_the_least_joint_motion():
    # A calibrated model's self-motion is only nearly invisible: a warm solve free to slide on it
    # drifted by tenths of a radian a period, and the arm moved 1.4x the straight way (goal 3).
    from projkin.estimation.calibration import calibrate
    from projkin.sim.scene import make_scene
    from projkin.sim.trials import make_trials, random_configurations

    rng = np.random.default_rng([2, 0, 7])
    scene = make_scene("xarm7", rng=rng)
    model = calibrate(make_trials(scene, sigma=0.1, rng=rng))
    q0 = scene.robot.q_reference.copy()
    for q_goal in random_configurations(scene, 4, max_offset=0.4, rng=rng):
        servo = Servo(model, *scene.observe(q_goal), ServoConfig(tol_px=0.3))
        q, path = q0.copy(), 0.0
        for _ in range(60):
            cmd = servo.step(q, *scene.observe(q, 0.1, rng))
            if cmd.converged:
                break
            path += np.linalg.norm(servo.config.dt * cmd.qdot)
            q = q + servo.config.dt * cmd.qdot
        assert cmd.converged
        assert path <= 1.15 * np.linalg.norm(q_goal - q0)
