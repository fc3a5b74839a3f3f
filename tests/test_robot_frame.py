"""The cameras in the robot's frame (projkin.metric.robot_frame, `metric --urdf`, `export`) against
the simulator's truth, the URDF parser against Pinocchio, and each export read back by the library
that owns its format (cv2.FileStorage, PyYAML in ROS's camera_calibration layout, Pinocchio)."""

from __future__ import annotations

import dataclasses
import json
import warnings
from functools import cache

import cv2
import numpy as np
import pinocchio as pin
import pytest
import yaml
from helpers.cli import assert_error, run_projkin
from scipy.spatial.transform import Rotation

from projkin import io as pio
from projkin.estimation.calibration import calibrate
from projkin.geometry.urdf import matrix_rpy, parse_urdf, rpy_matrix
from projkin.metric import self_calibrate
from projkin.metric.robot_frame import RobotFrame, pose_spread, robot_bundle, robot_frame, urdf_start
from projkin.metric.std import robot_frame_std
from projkin.sim.robot import load_robot
from projkin.sim.scene import make_scene
from projkin.sim.trials import make_trials

SIGMA = 0.1


@cache
def case(robot: str, seed: int, random_rig: bool, k1: tuple[float, float] = (0.0, 0.0)):
    rng = np.random.default_rng(seed)
    scene = make_scene(robot, rng=rng, random_rig=random_rig)
    scene.rig.k1 = k1
    trials = make_trials(scene, sigma=SIGMA, rng=rng)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = calibrate(trials)
        result = self_calibrate(model)
    return scene, trials, model, result


def pose_error(T, T_true) -> tuple[float, float]:
    """(mm, deg) between two camera-to-base poses."""
    d = np.linalg.norm(T[:3, 3] - T_true[:3, 3]) * 1000.0
    return d, float(np.degrees(Rotation.from_matrix(T[:3, :3] @ T_true[:3, :3].T).magnitude()))


def true_poses(scene) -> np.ndarray:
    return np.stack([scene.rig.T_world_left, scene.rig.T_world_right])


# ------------------------------------------------------------------------------------------------
# The URDF's chain


@pytest.mark.parametrize("name", ["rx90", "ur5", "panda", "xarm7"])
def test_urdf_chain_matches_pinocchio(name):
    robot = load_robot(name)
    chain = parse_urdf(robot.urdf_xml, n_joints=robot.n_joints)
    assert chain.joint_names == robot.joint_names and chain.joint_types == robot.joint_types
    rng = np.random.default_rng(0)
    for q in rng.uniform(-1.5, 1.5, (5, robot.n_joints)):
        p, d = chain.axis_lines(q)
        P, D = robot.joint_axes(q)
        assert np.allclose(d, D, atol=1e-12) and np.allclose(p, P, atol=1e-12)
        tip = chain.tip_poses(q[None])[0]
        assert np.allclose(tip, robot.link_placements(q)[chain.tip_link], atol=1e-12)


def test_rpy_round_trip_and_urdf_convention():
    rng = np.random.default_rng(1)
    for rpy in rng.uniform(-3, 3, (20, 3)) * [1, 0.5, 1]:
        R = rpy_matrix(rpy)
        assert np.allclose(R, pin.rpy.rpyToMatrix(*rpy), atol=1e-12)  # the URDF's (Pinocchio's) rpy
        assert np.allclose(rpy_matrix(matrix_rpy(R)), R, atol=1e-12)


def test_urdf_base_link_and_errors():
    xml = load_robot("ur5").urdf_xml  # root "world", base_link fixed below it
    world = parse_urdf(xml)
    base = parse_urdf(xml, base_link="base_link")
    q = np.array([0.3, -1.0, 1.2, 0.2, 0.5, 0.1])
    T_world_base = load_robot("ur5").link_placements(q)["base_link"]
    assert np.allclose(T_world_base @ base.tip_poses(q[None])[0], world.tip_poses(q[None])[0], atol=1e-12)
    with pytest.raises(ValueError, match="moves with joint"):
        parse_urdf(xml, base_link="wrist_1_link")
    with pytest.raises(ValueError, match="no such link"):
        parse_urdf(xml, base_link="nope")
    with pytest.raises(ValueError, match="6 actuated joints.*the model has 7"):
        parse_urdf(xml, n_joints=7)
    with pytest.raises(ValueError, match="not a URDF"):
        parse_urdf("<robot><link name='a'/>")
    with pytest.raises(ValueError, match="expected <robot>"):
        parse_urdf("<sdf/>")
    with pytest.raises(ValueError, match="one root link"):
        parse_urdf("<robot name='r'><link name='a'/><link name='b'/></robot>")


# ------------------------------------------------------------------------------------------------
# The cameras in the robot's frame against the truth and the maximum-likelihood bundle


@pytest.mark.slow  # a fit, a self-calibration and two bundles per arm: 5–15 s on a shared machine
@pytest.mark.parametrize("robot, seed, random_rig", [("rx90", 0, False), ("ur5", 2, True)])
def test_robot_frame_near_the_maximum_likelihood_bundle(robot, seed, random_rig):
    """Within 1.2× the error of the best fit to the same points given the URDF (σ = 0.1 px), and
    the spread from the model's covariance is that of the ML bundle's own (fresh noise)."""
    scene, trials, model, result = case(robot, seed, random_rig)
    chain = parse_urdf(scene.robot.urdf_xml, n_joints=model.n_joints)
    frame = robot_frame(model, result, chain)
    assert frame.warnings == [] and frame.alignment.direction_rms_deg < 0.5
    obs = np.stack([trials.left, trials.right])
    T, K, X, rms, J, used = robot_bundle(chain, trials.q, obs, frame.T_base_cam, frame.K, frame.markers_tip)
    assert rms < 1.6 * SIGMA  # the ML fit reaches the noise (√2 σ per point)
    std = robot_frame_std(model, frame, n=30, rng=np.random.default_rng(0))
    ml = RobotFrame(T, K, X, rms, int(used.sum()), frame.aligned, frame.alignment, [], J, used, trials.q, obs)
    rng = np.random.default_rng(1)
    ml_std = pose_spread(ml, [obs + rng.normal(0.0, SIGMA, obs.shape) for _ in range(40)])
    for c, T_true in enumerate(true_poses(scene)):
        mm, deg = pose_error(frame.T_base_cam[c], T_true)
        mm_ml, deg_ml = pose_error(T[c], T_true)
        assert mm <= 1.2 * mm_ml + 0.2 and deg <= 1.2 * deg_ml + 0.005, (c, mm, mm_ml, deg, deg_ml)
        assert mm < 10.0 and deg < 0.3
        a_mm, a_deg = pose_error(frame.aligned[c], T_true)
        assert deg < a_deg  # the refinement is what makes the rotation good
        # The uncertainty one can trust: the true error within 3 σ, σ near the ML bundle's.
        assert mm < 3 * std["position_mm"][c] and deg < 3 * std["rotation_deg"][c]
        assert 0.5 < std["position_mm"][c] / ml_std["position_mm"][c] < 2.0
        assert 0.5 < std["rotation_deg"][c] / ml_std["rotation_deg"][c] < 2.0


def test_urdf_start_needs_no_self_calibration():
    """The URDF's own upgrade of the model's frame (H Ĥ = T H) is a start near the truth, and the
    fit from it alone lands where the fit from the aligned axes does."""
    scene, trials, model, result = case("ur5", 2, True)
    chain = parse_urdf(scene.robot.urdf_xml, n_joints=model.n_joints)
    T0, K0, X0 = urdf_start(model, chain)
    both = robot_frame(model, result, chain)
    alone = robot_frame(model, None, chain)
    assert alone.start == "URDF upgrade" and alone.alignment is None
    for c, T_true in enumerate(true_poses(scene)):
        mm, deg = pose_error(T0[c], T_true)
        assert mm < 100 and deg < 2
        assert np.allclose(alone.T_base_cam[c], both.T_base_cam[c], atol=1e-5)
    with pytest.raises(ValueError, match="joint types"):
        robot_frame(model, None, dataclasses.replace(chain, joint_types=["prismatic"] + chain.joint_types[1:]))


def test_robot_frame_refuses_another_robots_urdf():
    scene, trials, model, result = case("rx90", 0, False)
    with pytest.raises(ValueError, match="the URDF.s chain 8"):
        robot_frame(model, result, parse_urdf(load_robot("panda").urdf_xml))
    with pytest.raises(ValueError, match="not this arm"):
        robot_frame(model, result, parse_urdf(load_robot("ur5").urdf_xml))  # six revolute joints, another arm


# ------------------------------------------------------------------------------------------------
# The commands


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("robot_frame")
    scene, trials, model, _ = case("ur5", 0, False, k1=(-0.15, -0.08))
    assert model.distortion is not None
    pio.save_trials(trials, d / "trials.json")
    pio.save_model(model, d / "model.json")
    (d / "robot.urdf").write_text(scene.robot.urdf_xml)
    return d, scene, trials


@pytest.fixture(scope="module")
def metric_out(files):
    d, _, _ = files
    r = run_projkin("metric", d / "model.json", "--urdf", d / "robot.urdf")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_metric_urdf_command(files, metric_out):
    d, scene, _ = files
    out = metric_out
    assert {"axis_angles_deg", "K_left", "T_base_left", "T_base_right", "robot_frame"} <= set(out)
    rf = out["robot_frame"]
    assert rf["base_link"] == "world" and rf["tip_link"] == "wrist_3_link"
    for c, T_true in enumerate(true_poses(scene)):
        name = ("left", "right")[c]
        T = np.array(out[f"T_base_{name}"])
        assert np.allclose(T[3], [0, 0, 0, 1]) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
        mm, deg = pose_error(T, T_true)
        cam = rf["cameras"][name]
        assert mm < 3 * cam["position_std_mm"] + 1.0 and deg < 3 * cam["rotation_std_deg"] + 0.02
        assert 0.3 < cam["position_std_mm"] < 20
    assert rf["fitted_to"] == "model predictions"
    table = run_projkin("metric", d / "model.json", "--urdf", d / "robot.urdf", "--base-link", "base_link", "--table")
    assert table.returncode == 0 and "base link base_link" in table.stdout and "± " in table.stdout
    # With the trials: the maximum-likelihood fit to their images (through the model's lens).
    r = run_projkin("metric", d / "model.json", "--urdf", d / "robot.urdf", "--trials", d / "trials.json")
    assert r.returncode == 0, r.stderr
    ml = json.loads(r.stdout)
    assert ml["robot_frame"]["fitted_to"] == "image points" and ml["robot_frame"]["rms_px"] < 1.6 * SIGMA
    for c, T_true in enumerate(true_poses(scene)):
        name = ("left", "right")[c]
        mm, deg = pose_error(np.array(ml[f"T_base_{name}"]), T_true)
        cam = ml["robot_frame"]["cameras"][name]
        assert mm < 3 * cam["position_std_mm"] + 1.0 and deg < 3 * cam["rotation_std_deg"] + 0.02


def test_metric_urdf_errors(files, tmp_path):
    d, _, _ = files
    assert_error(run_projkin("metric", d / "model.json", "--urdf", tmp_path / "none.urdf"), "none.urdf", "cannot read")
    assert_error(run_projkin("metric", d / "model.json", "--urdf", d / "robot.urdf", "--base-link", "forearm_link"),
                 "--base-link", "moves with joint")
    (tmp_path / "panda.urdf").write_text(load_robot("panda").urdf_xml)
    assert_error(run_projkin("metric", d / "model.json", "--urdf", tmp_path / "panda.urdf"), "7 actuated joints")
    assert_error(run_projkin("export", d / "model.json", "--to", "tf", "-o", tmp_path / "x.json"), "--urdf")


def test_export_tf_and_urdf_read_back(files, metric_out, tmp_path):
    d, scene, _ = files
    metric = metric_out
    r = run_projkin("export", d / "model.json", "--urdf", d / "robot.urdf", "--to", "tf", "-o", tmp_path / "tf.json")
    assert r.returncode == 0, r.stderr
    frames = json.loads((tmp_path / "tf.json").read_text())
    assert [f["child"] for f in frames] == ["left_optical_frame", "right_optical_frame"]
    for f, name in zip(frames, ("left", "right")):
        assert f["parent"] == "world" and set(f) == {"parent", "child", "translation", "rotation_xyzw"}
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = Rotation.from_quat(f["rotation_xyzw"]).as_matrix(), f["translation"]
        assert np.allclose(T, metric[f"T_base_{name}"], atol=1e-9)

    r = run_projkin("export", d / "model.json", "--urdf", d / "robot.urdf", "--to", "urdf", "-o", tmp_path / "c.urdf")
    assert r.returncode == 0, r.stderr
    fragment = (tmp_path / "c.urdf").read_text()
    assert '<robot name="projkin_cameras">' in fragment and 'name="left_optical_joint"' in fragment
    # Merged into the robot's URDF, Pinocchio places the optical frames at the poses.
    body = fragment.split('<robot name="projkin_cameras">')[1].split("</robot>")[0]
    merged = scene.robot.urdf_xml.replace("</robot>", body + "</robot>")
    model = pin.buildModelFromXML(merged)
    data = model.createData()
    q = pin.neutral(model)
    pin.framesForwardKinematics(model, data, q)
    for name in ("left", "right"):
        M = data.oMf[model.getFrameId(f"{name}_optical_frame")].homogeneous
        assert np.allclose(M, metric[f"T_base_{name}"], atol=1e-9)


@pytest.mark.parametrize("kind", ["opencv", "ros"])
def test_export_camera_files_reproduce_the_true_cameras(files, metric_out, tmp_path, kind):
    """Read back by their owners' readers, the intrinsics and plumb_bob distortion with the exported
    poses reproduce the simulator's distorted images over the trial motions (0.3 px)."""
    d, scene, trials = files
    metric = metric_out
    out = tmp_path / kind
    r = run_projkin("export", d / "model.json", "--urdf", d / "robot.urdf", "--to", kind, "-o", out)
    assert r.returncode == 0, r.stderr
    assert "extrapolated" in r.stderr  # the markers covered the middle of the image only
    for c, name in enumerate(("left", "right")):
        if kind == "opencv":
            fs = cv2.FileStorage(str(out / f"{name}.yaml"), cv2.FILE_STORAGE_READ)
            K, dist = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat().ravel()
            assert (int(fs.getNode("image_width").real()), int(fs.getNode("image_height").real())) == (1024, 768)
        else:
            y = yaml.safe_load((out / f"{name}.yaml").read_text())
            assert y["distortion_model"] == "plumb_bob" and y["camera_name"] == name
            assert (y["image_width"], y["image_height"]) == (1024, 768)
            K = np.reshape(y["camera_matrix"]["data"], (3, 3))
            dist = np.array(y["distortion_coefficients"]["data"])
            assert np.allclose(np.reshape(y["projection_matrix"]["data"], (3, 4))[:, :3], K)
        assert dist.shape == (5,) and dist[0] < -0.05  # barrel, as simulated
        T_cb = np.linalg.inv(np.array(metric[f"T_base_{name}"]))
        errs = []
        for q in trials.q:
            X = scene.markers_world(q)
            uv, _ = cv2.projectPoints(X, cv2.Rodrigues(T_cb[:3, :3])[0], T_cb[:3, 3], K, dist)
            errs.append(np.linalg.norm(uv[:, 0] - scene.rig.project(X)[c], axis=1))
        assert np.nanmax(np.concatenate(errs)) < 0.3


def test_export_refuses_a_file_for_a_folder(files, tmp_path):
    d, _, _ = files
    (tmp_path / "f").write_text("x")
    assert_error(run_projkin("export", d / "model.json", "--urdf", d / "robot.urdf", "--to", "ros", "-o",
                             tmp_path / "f"), "writes a folder")
    assert (tmp_path / "f").read_text() == "x"
