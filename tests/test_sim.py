"""Tests of the simulator: robots (Pinocchio vs DH), marker plate, stereo rig, scenes, trials."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from projkin.sim import (
    ROBOT_NAMES, MarkerPlate, StereoRig, default_plate, default_rig, load_robot, make_scene,
    make_trials, random_configurations, random_rig,
)
from projkin.sim.dh import dh_frames, dh_static, matrix_to_rpy, urdf_from_dh
from projkin.sim.rig import intrinsics, look_at_pose, project_points
from projkin.sim.robot import RX90_DH, RX90_Q_LOWER, RX90_Q_UPPER, RX90_URDF
from projkin.trials import TrialData


@pytest.fixture(scope="module")
def rx90():
    return load_robot("rx90")


@pytest.fixture(scope="module")
def ur5():
    return load_robot("ur5")


def _random_q(robot, rng, n=20):
    return rng.uniform(np.maximum(robot.q_lower, -3.0), np.minimum(robot.q_upper, 3.0),
                       (n, robot.n_joints))


# ---------------------------------------------------------------- robots


def test_rx90_pinocchio_matches_dh_chain(rx90):
    rng = np.random.default_rng(0)
    assert rx90.n_joints == 6 and rx90.flange_frame == "flange"
    for q in _random_q(rx90, rng):
        frames = dh_frames(RX90_DH, q)
        joints = rx90.joint_placements(q)
        # Joint i turns about z of DH frame i-1 (same origin, same axis).
        np.testing.assert_allclose(joints[:, :3, 3], frames[:-2, :3, 3], atol=1e-9)
        points, axes = rx90.joint_axes(q)
        np.testing.assert_allclose(axes, frames[:-2, :3, 2], atol=1e-9)
        np.testing.assert_allclose(rx90.T_world_flange(q), frames[-1], atol=1e-9)


def test_rx90_geometry_is_the_published_one(rx90):
    rng = np.random.default_rng(1)
    for q in _random_q(rx90, rng, 10):
        points, axes = rx90.joint_axes(q)
        # Joint 2 and 3 axes are parallel and a2 = 0.45 m apart.
        assert abs(abs(axes[1] @ axes[2]) - 1) < 1e-9
        np.testing.assert_allclose(np.linalg.norm(points[2] - points[1]), 0.45, atol=1e-9)
        # Spherical wrist: axes 4, 5, 6 meet in the wrist centre, d4 = 0.45 m past joint 3.
        wrist = points[4]
        for k in (3, 5):
            off = wrist - points[k]
            assert np.linalg.norm(off - (off @ axes[k]) * axes[k]) < 1e-9
        np.testing.assert_allclose(np.linalg.norm(wrist - points[2]), 0.45, atol=1e-9)
        # Flange 0.085 m along joint 6 from the wrist centre; shoulder 0.42 m up.
        flange = rx90.T_world_flange(q)
        np.testing.assert_allclose(flange[:3, 3], wrist + 0.085 * axes[5], atol=1e-9)
        np.testing.assert_allclose(points[1], [0, 0, 0.42], atol=1e-9)
    # q = 0 is the arm pointing straight up.
    np.testing.assert_allclose(rx90.T_world_flange(np.zeros(6))[:3, 3], [0, 0, 1.405],
                               atol=1e-9)
    np.testing.assert_allclose(rx90.q_lower, RX90_Q_LOWER)
    np.testing.assert_allclose(rx90.q_upper, RX90_Q_UPPER)
    np.testing.assert_allclose(np.rad2deg(rx90.q_upper[[0, 4]]), [160, 120.5])


def test_rx90_committed_urdf_is_up_to_date(rx90):
    assert rx90.urdf_path == str(RX90_URDF)
    assert RX90_URDF.read_text() == urdf_from_dh("rx90", RX90_DH, RX90_Q_LOWER, RX90_Q_UPPER)


def test_link_and_geometry_placements(rx90, ur5):
    for robot, flange in ((rx90, "flange"), (ur5, "tool0")):
        q = robot.q_reference
        links = robot.link_placements(q)
        assert flange in links
        np.testing.assert_allclose(links[flange], robot.T_world_flange(q))
        for T in links.values():
            assert T.shape == (4, 4)
            np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
        geoms = robot.geometry_placements(q)
        assert len(geoms) == robot.visual_model.ngeoms > 0
    assert {"base_link", "link1", "link6"} <= set(rx90.link_placements(rx90.q_reference))
    assert {"shoulder_link", "wrist_3_link"} <= set(ur5.link_placements(ur5.q_reference))


def test_ur5_flange_moves_with_every_joint(ur5):
    assert ur5.n_joints == 6 and ur5.flange_frame == "tool0"
    assert ur5.package_dirs and ur5.urdf_path.endswith(".urdf")
    q0 = ur5.q_reference
    T0 = ur5.T_world_flange(q0)
    for i in range(6):
        q = q0.copy()
        q[i] += 0.2
        T = ur5.T_world_flange(q)
        assert np.abs(T - T0).max() > 1e-3, f"joint {i} does not move the flange"
    # The last joint turns the flange about its own axis: origin fixed, orientation changes.
    q = q0.copy()
    q[5] += 0.2
    np.testing.assert_allclose(ur5.T_world_flange(q)[:3, 3], T0[:3, 3], atol=1e-9)


@pytest.mark.parametrize("robot_name", ["ur5", "rx90", "random6r"])
def test_reference_is_inside_limits_and_well_conditioned(robot_name):
    robot = load_robot(robot_name, rng=np.random.default_rng(3))
    assert robot.within_limits(robot.q_reference)
    s = np.linalg.svd(robot.flange_jacobian(robot.q_reference), compute_uv=False)
    assert s[-1] > 0.02 and s[0] / s[-1] < 100


def test_random6r_is_reproducible_and_not_degenerate():
    a = load_robot("random6r", rng=np.random.default_rng(5))
    b = load_robot("random6r", rng=np.random.default_rng(5))
    c = load_robot("random6r", rng=np.random.default_rng(6))
    np.testing.assert_array_equal(a.dh, b.dh)
    np.testing.assert_array_equal(a.q_reference, b.q_reference)
    assert not np.allclose(a.dh, c.dh)
    assert a.urdf_path is None and "<robot" in a.urdf_xml
    for seed in range(10):
        robot = load_robot("random6r", rng=np.random.default_rng(seed))
        q = robot.q_reference
        np.testing.assert_allclose(robot.T_world_flange(q), dh_frames(robot.dh, q)[-1],
                                   atol=1e-9)
        _, axes = robot.joint_axes(q)
        # Consecutive axes are never parallel (twists 30–90°).
        assert np.all(np.abs(np.einsum("ij,ij->i", axes[:-1], axes[1:])) < np.cos(np.deg2rad(25)))
        lengths = np.hypot(robot.dh[:, 0], robot.dh[:, 1])
        assert np.all((lengths[:3] > 0.2) & (lengths[:3] < 0.5))
        assert np.all(lengths <= 0.5)


def test_load_robot_rejects_unknown_names_and_bad_q(rx90):
    with pytest.raises(ValueError, match="ur5, rx90, random6r"):
        load_robot("puma560")
    with pytest.raises(ValueError, match="unknown robot"):
        load_robot(3)
    with pytest.raises(ValueError, match="shape"):
        rx90.T_world_flange(np.zeros(5))
    with pytest.raises(ValueError, match="non-finite"):
        rx90.T_world_flange(np.full(6, np.nan))
    assert set(ROBOT_NAMES) == {"ur5", "rx90", "random6r", "panda", "xarm7", "ur3", "ur10", "z1", "kinova",
                                "bravo7", "talos_arm"}


def test_dh_helpers():
    rng = np.random.default_rng(2)
    for _ in range(20):
        d, a, alpha, off = rng.uniform(-2, 2, 4)
        R = dh_static(d, a, alpha, off)[:3, :3]
        r, p, y = matrix_to_rpy(R)
        Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
        Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
        Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
        np.testing.assert_allclose(Rz @ Ry @ Rx, R, atol=1e-12)
    with pytest.raises(ValueError, match=r"\(n, 4\)"):
        dh_frames(np.zeros((6, 3)), np.zeros(6))
    with pytest.raises(ValueError, match="q must have shape"):
        dh_frames(RX90_DH, np.zeros(5))
    with pytest.raises(ValueError, match="lower joint limit"):
        urdf_from_dh("x", RX90_DH, RX90_Q_UPPER, RX90_Q_LOWER)


# ---------------------------------------------------------------- marker plate


def test_default_plate_is_tilted_and_off_axis():
    plate = default_plate()
    p = plate.points_flange
    assert p.shape == (4, 3)
    # ~11 cm square.
    edges = np.linalg.norm(p - np.roll(p, 1, axis=0), axis=1)
    np.testing.assert_allclose(edges, 0.11, atol=1e-12)
    # Coplanar, tilted 35° w.r.t. the flange (normal not along the tool axis).
    centred = p - p.mean(0)
    normal = np.linalg.svd(centred)[2][-1]
    assert np.linalg.svd(centred, compute_uv=False)[-1] < 1e-12
    assert 30 < np.rad2deg(np.arccos(abs(normal[2]))) < 40
    # In front of the flange, off the last joint axis: distances to the axis differ.
    assert np.all(p[:, 2] > 0.02)
    radii = np.hypot(p[:, 0], p[:, 1])
    assert np.ptp(radii) > 0.02 and np.hypot(*p.mean(0)[:2]) > 0.01


def test_plate_options_and_checks():
    rng = np.random.default_rng(0)
    a = default_plate(6, rng=rng)
    assert a.n_markers == 6
    # No three markers collinear.
    p = a.points_flange
    for i in range(6):
        for j in range(i + 1, 6):
            for k in range(j + 1, 6):
                assert np.linalg.norm(np.cross(p[j] - p[i], p[k] - p[i])) > 1e-4
    nc = default_plate(4, non_coplanar=True).points_flange
    assert np.linalg.svd(nc - nc.mean(0), compute_uv=False)[-1] > 0.005
    assert not np.allclose(default_plate(rng=rng).points_flange, default_plate().points_flange)
    with pytest.raises(ValueError, match="n_markers"):
        default_plate(2)
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        MarkerPlate(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="T_world_flange"):
        default_plate().points_world(np.eye(3))


# ---------------------------------------------------------------- stereo rig


def test_point_on_optical_axis_lands_on_principal_point():
    rng = np.random.default_rng(4)
    for _ in range(5):
        rig = random_rig(rng, rng.uniform(-1, 1, 3))
        for K, T in ((rig.K_left, rig.T_world_left), (rig.K_right, rig.T_world_right)):
            X = T[:3, 3] + 1.7 * T[:3, 2]
            uv = project_points(np.hstack([K, np.zeros((3, 1))]) @ np.linalg.inv(T), X[None],
                                rig.image_size)
            np.testing.assert_allclose(uv[0], K[:2, 2], atol=1e-9)
        X = rig.T_world_left[:3, 3] + 2.0 * rig.T_world_left[:3, 2]
        np.testing.assert_allclose(rig.project(X[None])[0, 0], rig.K_left[:2, 2], atol=1e-9)


def test_P_world_matches_opencv_project_points():
    rng = np.random.default_rng(5)
    rig = random_rig(rng, np.array([0.6, 0.1, 0.7]))
    assert rig.P_world.shape == (2, 3, 4)
    X = np.array([0.6, 0.1, 0.7]) + rng.uniform(-0.3, 0.3, (50, 3))
    uv = rig.project(X)
    assert uv.shape == (2, 50, 2) and np.isfinite(uv).all()
    for c, (K, T) in enumerate(((rig.K_left, rig.T_world_left),
                                (rig.K_right, rig.T_world_right))):
        R = T[:3, :3].T
        t = -R @ T[:3, 3]
        np.testing.assert_allclose(rig.P_world[c], K @ np.hstack([R, t[:, None]]), atol=1e-9)
        ref, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, K, np.zeros(5))
        np.testing.assert_allclose(uv[c], ref[:, 0], atol=1e-6)


def test_rig_geometry_and_visibility():
    look = np.array([0.5, 0.2, 0.8])
    rig = default_rig(look)
    assert rig.image_size == (1024, 768)
    np.testing.assert_allclose(rig.baseline, 0.4)
    np.testing.assert_allclose(np.linalg.norm(rig.centers.mean(0) - look), 2.0, atol=1e-3)
    # Both cameras look at the target; OpenCV frames: y down (image up is world up).
    for T in (rig.T_world_left, rig.T_world_right):
        z = look - T[:3, 3]
        np.testing.assert_allclose(T[:3, 2], z / np.linalg.norm(z), atol=1e-12)
        assert T[2, 1] < 0
    uv = rig.project(look[None])
    np.testing.assert_allclose(uv[:, 0], [rig.K_left[:2, 2], rig.K_right[:2, 2]], atol=1e-9)
    # Left camera on the left: the target is seen right of the left camera's... its x < 0.
    x_left = (np.linalg.inv(rig.T_world_right) @ np.append(rig.centers[0], 1))[0]
    assert x_left < 0
    # Behind a camera, or outside the image -> NaN.
    behind = rig.T_world_left[:3, 3] - rig.T_world_left[:3, 2]
    far_side = look + 5.0 * rig.T_world_left[:3, 0]
    uv = rig.project(np.stack([behind, far_side, look]))
    assert np.isnan(uv[0, 0]).all() and np.isnan(uv[0, 1]).all() and np.isfinite(uv[:, 2]).all()
    # Random rigs are sensible.
    rng = np.random.default_rng(6)
    for _ in range(10):
        r = random_rig(rng, look)
        for K in (r.K_left, r.K_right):
            assert 800 <= K[0, 0] <= 1500 * 1.01 and K[0, 1] == 0
            assert np.all(np.abs(K[:2, 2] - [511.5, 383.5]) <= 5)
        assert np.isfinite(r.project(look[None])).all()


def test_rig_checks():
    rig = default_rig(np.zeros(3))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        rig.project(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="T_world_left"):
        StereoRig(rig.K_left, rig.K_right, np.eye(3), rig.T_world_right)
    with pytest.raises(ValueError, match="rigid"):
        StereoRig(rig.K_left, rig.K_right, 2 * np.eye(4), rig.T_world_right)
    with pytest.raises(ValueError, match="image_size"):
        StereoRig(rig.K_left, rig.K_right, rig.T_world_left, rig.T_world_right, (1024,))
    with pytest.raises(ValueError, match="look_at"):
        random_rig(np.random.default_rng(0), np.zeros(2))
    with pytest.raises(ValueError, match="rng"):
        random_rig(0, np.zeros(3))
    with pytest.raises(ValueError, match="focal"):
        intrinsics(-1, 1, 0, 0)
    with pytest.raises(ValueError, match="coincide"):
        look_at_pose(np.zeros(3), np.zeros(3))


# ---------------------------------------------------------------- scenes


def _plate_span_px(scene, q):
    left, right = scene.observe(q)
    return min(np.ptp(left, axis=0).max(), np.ptp(right, axis=0).max())


def _scenes():
    for name in ("ur5", "rx90"):
        yield name, make_scene(name)
        for k in range(3):
            yield name, make_scene(name, rng=np.random.default_rng(k), random_rig=True)
    for seed in range(4):
        robot = load_robot("random6r", rng=np.random.default_rng(100 + seed))
        yield "random6r", make_scene(robot=robot)
        for k in range(3):
            yield "random6r", make_scene(robot=robot, rng=np.random.default_rng(k),
                                         random_rig=True)


def test_markers_visible_at_reference_and_around_it():
    rng = np.random.default_rng(7)
    for name, scene in _scenes():
        q0 = scene.robot.q_reference
        assert scene.visible(q0, margin=20).all(), name
        assert 40 <= _plate_span_px(scene, q0) <= 150, name
        # All joints moved by up to ±0.5 rad: (almost) always all markers in both images.
        qs = np.clip(q0 + rng.uniform(-0.5, 0.5, (60, 6)), scene.robot.q_lower,
                     scene.robot.q_upper)
        seen = np.mean([scene.visible(q).all() for q in qs])
        assert seen >= 0.9, f"{name}: only {seen:.0%} of the configurations fully visible"


def test_markers_world_and_observe(rx90):
    scene = make_scene(robot=rx90)
    q = rx90.q_reference
    X = scene.markers_world(q)
    T = rx90.T_world_flange(q)
    np.testing.assert_allclose(X, scene.plate.points_flange @ T[:3, :3].T + T[:3, 3])
    left, right = scene.observe(q)
    assert left.shape == right.shape == (4, 2)
    np.testing.assert_allclose(np.stack([left, right]), scene.rig.project(X))
    # The plate faces the rig at the reference; seen from behind it would be culled.
    scene_culled = make_scene(robot=rx90, max_view_angle_deg=80)
    assert scene_culled.visible(q).all()
    q_back = q.copy()
    q_back[0] += np.pi  # turn the robot around: the rig sees the plate's back (or nothing)
    assert not scene_culled.visible(q_back).any()
    with pytest.raises(ValueError, match="sigma"):
        scene.observe(q, sigma=-1)


def test_noise_statistics(rx90):
    scene = make_scene(robot=rx90)
    q = rx90.q_reference
    clean = np.stack(scene.observe(q))
    rng = np.random.default_rng(8)
    noisy = np.stack([np.stack(scene.observe(q, sigma=0.1, rng=rng)) for _ in range(2000)])
    err = noisy - clean
    assert abs(err.mean()) < 0.005
    np.testing.assert_allclose(err.reshape(-1, 16).std(axis=0), 0.1, rtol=0.1)
    np.testing.assert_allclose(err.std(), 0.1, rtol=0.02)
    a = scene.observe(q, sigma=0.3, rng=np.random.default_rng(1))
    b = scene.observe(q, sigma=0.3, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(a[0], b[0])


# ---------------------------------------------------------------- trials


def test_make_trials_shapes_and_motions(rx90):
    scene = make_scene(robot=rx90)
    t = make_trials(scene, span=0.6, n_positions=9, sigma=0.1, rng=np.random.default_rng(9))
    assert isinstance(t, TrialData)
    assert t.q.shape == (54, 6) and t.joint.shape == (54,)
    assert t.left.shape == t.right.shape == (54, 4, 2)
    assert t.image_size == (1024, 768)
    np.testing.assert_array_equal(t.joint, np.repeat(np.arange(6), 9))
    ref = rx90.q_reference
    np.testing.assert_allclose(t.reference_q, ref)
    for i in range(6):
        qi = t.q[t.joint == i]
        others = np.delete(qi, i, axis=1)
        np.testing.assert_array_equal(others, np.tile(np.delete(ref, i), (9, 1)))
        steps = np.diff(qi[:, i])
        np.testing.assert_allclose(steps, steps[0])  # evenly spread
        assert steps[0] > 0
        assert qi[:, i].min() >= rx90.q_lower[i] and qi[:, i].max() <= rx90.q_upper[i]
        np.testing.assert_allclose([qi[0, i], qi[-1, i]],
                                   np.clip([ref[i] - 0.6, ref[i] + 0.6],
                                           rx90.q_lower[i], rx90.q_upper[i]))
    assert t.visible().mean() > 0.95
    t.reference_q = None
    np.testing.assert_allclose(t.infer_reference_q(), ref)
    # Observations are noisy versions of the clean images.
    clean = make_trials(scene, sigma=0.0)
    ok = np.isfinite(clean.left)
    assert 0.05 < np.abs(t.left[ok] - clean.left[ok]).mean() < 0.15


def test_make_trials_clips_to_limits_and_checks_input(rx90):
    scene = make_scene(robot=rx90)
    ref = rx90.q_reference.copy()
    ref[4] = rx90.q_upper[4] - 0.1  # near the wrist limit
    t = make_trials(scene, reference_q=ref, span=0.5, n_positions=5, sigma=0.0, joints=[4, 1])
    np.testing.assert_array_equal(t.joint, [4] * 5 + [1] * 5)
    np.testing.assert_allclose(t.q[:5, 4], np.linspace(ref[4] - 0.5, rx90.q_upper[4], 5))
    with pytest.raises(ValueError, match="span"):
        make_trials(scene, span=-0.1)
    with pytest.raises(ValueError, match="joints"):
        make_trials(scene, joints=[6])
    with pytest.raises(ValueError, match="n_positions"):
        make_trials(scene, n_positions=1)
    with pytest.raises(ValueError, match="shape"):
        make_trials(scene, reference_q=np.zeros(5))
    bad = ref.copy()
    bad[0] = 10.0
    with pytest.raises(ValueError, match="limits"):
        make_trials(scene, reference_q=bad)


def test_make_trials_marks_invisible_markers_nan(rx90):
    scene = make_scene(robot=rx90)
    # The shoulder swung by ±2.4 rad takes the plate out of the images.
    t = make_trials(scene, span=2.5, n_positions=11, sigma=0.1, rng=np.random.default_rng(0),
                    joints=[1])
    vis = t.visible()
    assert vis.any() and not vis.all()
    assert np.isnan(t.left[~np.isfinite(t.left).all(-1)]).all()


@pytest.mark.parametrize("robot_name", ["ur5", "rx90", "random6r"])
def test_random_configurations(robot_name):
    rng = np.random.default_rng(10)
    scene = make_scene(robot_name, rng=rng)
    qs = random_configurations(scene, 30, max_offset=0.5, rng=rng, max_tries=45)
    assert qs.shape == (30, 6)
    assert np.all(np.abs(qs - scene.robot.q_reference) <= 0.5 + 1e-12)
    assert scene.robot.within_limits(qs).all()
    assert all(scene.visible(q).all() for q in qs)
    with pytest.raises(RuntimeError, match="found"):
        random_configurations(scene, 3, max_offset=3.0, rng=rng, margin=400, max_tries=20)
    with pytest.raises(ValueError, match="max_offset"):
        random_configurations(scene, 3, max_offset=-1.0, rng=rng)
