"""Any arm in the simulator: URDFs with prismatic and continuous joints, example-robot-data arms."""

from __future__ import annotations

import numpy as np
import pytest

from projkin.estimation.calibration import calibrate
from projkin.sim.robot import EXAMPLE_ROBOTS, ROBOT_NAMES, load_robot, robot_from_urdf
from projkin.sim.scene import make_scene
from projkin.sim.trials import held_out_errors, make_trials

URDF = """<?xml version="1.0"?>
<robot name="slider_arm">
  <link name="base"/>
  <link name="link1"/><link name="link2"/><link name="link3"/><link name="link4"/>
  <link name="hand"/><link name="finger_l"/><link name="finger_r"/>
  <joint name="j1" type="continuous">
    <parent link="base"/><child link="link1"/><origin xyz="0 0 0.3"/><axis xyz="0 0 1"/>
  </joint>
  <joint name="j2" type="prismatic">
    <parent link="link1"/><child link="link2"/><origin xyz="0.1 0 0.1" rpy="0.2 0 0"/><axis xyz="1 0 0.3"/>
    <limit lower="-0.2" upper="0.25" effort="10" velocity="0.5"/>
  </joint>
  <joint name="j3" type="revolute">
    <parent link="link2"/><child link="link3"/><origin xyz="0.25 0 0.05"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="10" velocity="1"/>
  </joint>
  <joint name="j4" type="revolute">
    <parent link="link3"/><child link="link4"/><origin xyz="0.15 0.02 0" rpy="0 0.5 0"/><axis xyz="0 0.2 1"/>
    <limit lower="-2.5" upper="2.5" effort="10" velocity="1"/>
  </joint>
  <joint name="hand_mount" type="fixed"><parent link="link4"/><child link="hand"/><origin xyz="0 0 0.05"/></joint>
  <joint name="finger_joint_l" type="prismatic">
    <parent link="hand"/><child link="finger_l"/><axis xyz="0 1 0"/><limit lower="0" upper="0.04" effort="1" velocity="1"/>
  </joint>
  <joint name="finger_joint_r" type="prismatic">
    <parent link="hand"/><child link="finger_r"/><axis xyz="0 -1 0"/><limit lower="0" upper="0.04" effort="1" velocity="1"/>
  </joint>
</robot>
"""


@pytest.fixture()
def urdf_file(tmp_path):
    path = tmp_path / "slider_arm.urdf"
    path.write_text(URDF)
    return path


def test_a_urdf_gives_joint_types_limits_and_the_arm_without_its_gripper(urdf_file):
    robot = robot_from_urdf(urdf_file)
    assert robot.name == "slider_arm" and robot.n_joints == 4
    assert robot.joint_types == ["revolute", "prismatic", "revolute", "revolute"]
    assert robot.flange_frame == "link4"  # the fingers are tool joints, locked
    assert np.allclose(robot.q_lower, [-np.pi, -0.2, -2, -2.5]) and np.allclose(robot.q_upper, [np.pi, 0.25, 2, 2.5])
    assert robot.within_limits(robot.q_reference)
    # The slide moves the flange on a straight line along its axis, linearly in metres.
    q = robot.q_reference.copy()
    p = []
    for d in (-0.1, 0.0, 0.1):
        q[1] = d
        p.append(robot.T_world_flange(q)[:3, 3])
    assert np.allclose(p[2] - p[1], p[1] - p[0], atol=1e-12)
    assert np.isclose(np.linalg.norm(p[2] - p[1]), 0.1)
    _, dirs = robot.joint_axes(q)
    assert np.allclose(np.cross(dirs[1], p[2] - p[1]), 0, atol=1e-12)
    # Another link carries the plate on request; a wrong one is named with the choices.
    assert robot_from_urdf(urdf_file, ee="link3").n_joints == 3
    with pytest.raises(ValueError, match="no such link.*link2"):
        robot_from_urdf(urdf_file, ee="tool0")
    with pytest.raises(ValueError, match="no such URDF"):
        robot_from_urdf(urdf_file.with_name("missing.urdf"))


def test_a_urdf_arm_with_a_slide_calibrates_end_to_end(urdf_file):
    rng = np.random.default_rng(0)
    scene = make_scene(urdf=str(urdf_file), rng=rng, distance=1.5)
    trials = make_trials(scene, sigma=0.1, rng=rng)
    assert trials.joint_types == ["revolute", "prismatic", "revolute", "revolute"]
    span = np.ptp(trials.q[trials.joint == 1, 1])
    assert 0.15 < span <= 0.2 + 1e-12  # the default ±0.1 m stroke
    model = calibrate(trials)
    assert model.joint_types == trials.joint_types
    assert model.residual_rms_px < 1.15 * 0.1 * np.sqrt(2)
    e = held_out_errors(scene, model, 60, 0.4)
    e = e[np.isfinite(e)]
    assert np.median(e) < 0.15 and np.percentile(e, 95) < 0.5


def test_example_robot_data_arms_are_offered_and_load():
    assert set(EXAMPLE_ROBOTS) <= set(ROBOT_NAMES)
    robot = load_robot("talos_arm")
    assert robot.n_joints == 6 and robot.joint_types == ["revolute"] * 6
    assert np.isfinite(robot.q_lower).all() and robot.within_limits(robot.q_reference)
    with pytest.raises(ValueError, match="valid names.*panda"):
        load_robot("iiwa")
