"""`projkin trials-from-bag` on bags written by rosbags' own writers (ROS 1, ROS 2 sqlite3 and MCAP)
from the simulator's images: header stamps, one-to-one pairing, interpolated joint readings, the
reference configuration, the markers found; and the pure sync rules (projkin.io.bags)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers.bags import EXTRA_JOINT, image_events, joint_trajectory, recording, write_bag
from helpers.cli import assert_error, run_projkin

from projkin import io as pio
from projkin.io.bags import decode_images, interpolate_joints, read_bag, reference_configuration, sync_frames


def test_sync_frames_pairs_one_to_one_nearest_first():
    left = np.array([0.0, 1.0, 1.005, 3.0])
    right = np.array([0.004, 1.003, 2.0])
    s = sync_frames([left, right], 0.01)
    # Left 1.0 and 1.005 both want right 1.003: the nearer (2 ms) wins, each image is used once.
    assert s.index.tolist() == [[0, 0], [2, 1]] and s.dropped == [2, 1] and np.allclose(s.t, [0.002, 1.004])
    none = sync_frames([left, right + 0.5], 0.01)
    assert len(none.t) == 0 and none.dropped == [4, 3] and abs(none.nearest_s - 0.496) < 1e-9  # left 1.0, right 0.504


def test_interpolation_and_reference():
    t = np.array([0.0, 1.0, 2.0])
    q = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 3.0]])
    qi, inside = interpolate_joints(t, q, np.array([-0.1, 0.5, 1.5, 2.5]))
    assert inside.tolist() == [False, True, True, False] and np.allclose(qi[1:3], [[0.5, 1.0], [1.0, 2.0]])
    samples = np.array([[0, 0], [0.0004, 0], [0.2, 0], [0, -0.2], [0.2, 0.2], [0, 0.0002]])
    ref, joint = reference_configuration(samples, np.array([1e-3, 1e-3]))
    assert np.allclose(ref, 0.0, atol=1e-3) and joint.tolist() == [-1, -1, 0, 1, -1, -1]


@pytest.fixture(scope="module")
def rec():
    return recording()


def _run(bag, topics, *extra):
    names = ",".join(recording().scene.robot.joint_names)
    seeds = recording().truth[0]
    markers = json.dumps({"blobs": {"left": seeds[0].tolist(), "right": seeds[1].tolist()}})
    return run_projkin("trials-from-bag", bag, "--joints", topics["joints"], "--camera", f"left={topics['left']}",
                       "--camera", f"right={topics['right']}", "--markers", markers, "--joint-names", names, *extra)


@pytest.mark.parametrize("storage", ["ros1", "sqlite3", "mcap"])
def test_each_storage_kind_reads_by_header_stamps(tmp_path, rec, storage):
    """Each kind (mono8 Image, rgb8 Image, PNG CompressedImage): the joint readings and the images
    as written, the stamps from the headers (the log times are 5–80 ms later)."""
    bag = tmp_path / ("rec.bag" if storage == "ros1" else "rec")
    topics = write_bag(bag, storage, rec)
    cams = {c: topics[c] for c in ("left", "right")}
    names = rec.scene.robot.joint_names
    s = read_bag(bag, topics["joints"], cams, names)
    assert s.joint_names == names and s.skipped_joint_messages == 0
    events = image_events(rec)
    for c in cams:
        assert np.allclose(s.camera_t[c], [t for cam, t, _ in events if cam == c], atol=1e-9)
    assert np.allclose(s.joint_q, joint_trajectory(rec, s.joint_t), atol=1e-12)
    wanted = {"left": {0, 5}, "right": {3}}
    got = {(cam, i): img for cam, i, img in decode_images(bag, cams, wanted)}
    assert set(got) == {("left", 0), ("left", 5), ("right", 3)}
    for (cam, i), img in got.items():
        k = [e for e in events if e[0] == cam][i][2]
        assert np.array_equal(img, rec.images[k, 0 if cam == "left" else 1])
    with_finger = read_bag(bag, topics["joints"], cams)  # default: all the message's joints
    assert with_finger.joint_names == names + [EXTRA_JOINT]


@pytest.mark.slow  # about 10 s on a loaded machine: 50 images through the blob finder
def test_trials_from_bag(tmp_path, rec):
    bag = tmp_path / "rec"
    topics = write_bag(bag, "mcap", rec)
    r = _run(bag, topics, "-o", tmp_path / "trials.json")
    assert r.returncode == 0, r.stderr
    assert f"{len(rec.q_holds)} samples" in r.stdout and "frames dropped: left 1, right 2" in r.stdout, r.stdout
    trials = pio.load_trials(tmp_path / "trials.json")
    assert trials.n_samples == len(rec.q_holds) and trials.n_joints == 6
    assert np.allclose(trials.q, rec.q_holds, atol=1e-9)  # at rest: the readings held
    assert trials.joint.tolist() == rec.joints.tolist()
    assert np.allclose(trials.reference_q, rec.scene.robot.q_reference, atol=1e-9)
    found = np.stack([trials.left, trials.right], axis=1)  # (S, 2, M, 2)
    assert np.isfinite(found).all() and np.abs(found - rec.truth).max() < 0.5
    assert trials.meta["joint_names"] == rec.scene.robot.joint_names


def test_trials_from_bag_with_a_third_camera(tmp_path, rec):
    """A third camera is named like the others; its markers land under its name (here it sees what
    the left one sees: its images are the left ones), the first two as before."""
    from projkin.sim.bag import write_bag as write_any_bag

    images = np.stack([rec.images[:, 0], rec.images[:, 1], rec.images[:, 0]], axis=1)  # (K, 3, H, W)
    names = rec.scene.robot.joint_names
    topics = write_any_bag(tmp_path / "rec", "mcap", names, rec.q_holds, images, cameras=("left", "right", "top"))
    seeds = rec.truth[0]
    markers = json.dumps({"blobs": {"left": seeds[0].tolist(), "right": seeds[1].tolist(), "top": seeds[0].tolist()}})
    r = run_projkin("trials-from-bag", tmp_path / "rec", "--joints", topics["joints"], *(
        a for c in ("left", "right", "top") for a in ("--camera", f"{c}={topics[c]}")),
        "--markers", markers, "-o", tmp_path / "trials.json")
    assert r.returncode == 0, r.stderr
    total = len(rec.q_holds) * rec.truth.shape[2]
    assert f"top {total}/{total}" in r.stdout, r.stdout
    trials = pio.load_trials(tmp_path / "trials.json")
    assert trials.camera_names == ["left", "right", "top"]
    np.testing.assert_array_equal(trials.points("top"), trials.left)
    assert np.abs(np.stack([trials.left, trials.right], axis=1) - rec.truth).max() < 0.5


def test_trials_from_bag_errors(tmp_path, rec):
    bag = tmp_path / "rec.bag"
    topics = write_bag(bag, "ros1", rec)
    assert_error(_run(bag, topics | {"joints": "/nope"}, "-o", tmp_path / "t.json"), "--joints /nope", "no such topic",
                 "/joint_states")
    assert_error(_run(bag, topics | {"joints": topics["left"]}, "-o", tmp_path / "t.json"), "sensor_msgs/msg/Image",
                 "expected sensor_msgs/msg/JointState")
    assert_error(_run(bag, topics | {"left": "/cam"}, "-o", tmp_path / "t.json"), "left=", "/cam", "no such topic")
    assert_error(_run(bag, topics, "--sync-ms", "1", "-o", tmp_path / "t.json"), "no synced frames", "3 ms apart")
    bad = _run(bag, topics, "--joint-names", "joint1,elbow", "-o", tmp_path / "t.json")
    assert_error(bad, "--joint-names", "elbow", EXTRA_JOINT)
    assert_error(run_projkin("trials-from-bag", tmp_path / "none.bag", "--joints", "/j", "--camera", "left=/l",
                             "--camera", "right=/r", "--markers", '{"aruco": "DICT_4X4_50", "ids": [1, 2, 3]}', "-o",
                             tmp_path / "t.json"), "no such bag")
    # A third camera is a camera like the others (its topic must exist); names as in the trial data.
    assert_error(_run(bag, topics, "--camera", "top=/x", "-o", tmp_path / "t.json"), "top=", "/x", "no such topic")
    assert_error(_run(bag, topics, "--camera", "Top=/x", "-o", tmp_path / "t.json"), "--camera", "Top")
    assert not (tmp_path / "t.json").exists()


def test_the_simulators_bag_holds_its_image_recording(tmp_path):
    """`python -m projkin.sim --bag`: the bag's images are those of images/, the joint readings at
    their stamps the index's configurations, robot.urdf the arm's chain; a second run replaces the bag."""
    import cv2

    from projkin.geometry.urdf import parse_urdf
    from projkin.sim import load_robot
    from projkin.sim.__main__ import write_demo
    from projkin.sim.bag import TOPICS

    for _ in range(2):
        paths = write_demo(str(tmp_path), sigma=0.0, positions=3, images="discs", bag="sqlite3")
    bag = tmp_path / "trials_bag"
    assert paths["trials_bag"] == str(bag) and not list(tmp_path.glob(".bag-*"))
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", "trials_bag.db3"]
    samples = json.loads((tmp_path / "images" / "index.json").read_text())["samples"]
    cams = {c: TOPICS[c] for c in ("left", "right")}
    s = read_bag(bag, TOPICS["joints"], cams)
    names = load_robot("rx90").joint_names
    assert s.joint_names == names and all(len(s.camera_t[c]) == len(samples) == 18 for c in cams)
    for c in cams:
        q, inside = interpolate_joints(s.joint_t, s.joint_q, s.camera_t[c])
        assert inside.all() and np.allclose(q, [x["q"] for x in samples], atol=1e-12)
    got = list(decode_images(bag, cams, {"left": {0, 7}, "right": {17}}))
    assert len(got) == 3
    for cam, i, img in got:
        assert np.array_equal(img, cv2.imread(str(tmp_path / "images" / samples[i][cam]), cv2.IMREAD_GRAYSCALE))
    assert parse_urdf((tmp_path / "robot.urdf").read_text()).joint_names == names


def test_decode_image_encodings():
    from types import SimpleNamespace

    import cv2

    from projkin.io.bags import COMPRESSED, IMAGE, decode_image

    rng = np.random.default_rng(0)
    gray = rng.integers(0, 256, (5, 7), dtype=np.uint8)
    pad = 3  # bytes of padding at the end of each row (step > width × pixel size)

    def msg(enc, rows, big=0):
        data = np.concatenate([rows.reshape(rows.shape[0], -1), np.zeros((rows.shape[0], pad), np.uint8)], axis=1)
        return SimpleNamespace(encoding=enc, height=rows.shape[0], width=7, step=data.shape[1], is_bigendian=big,
                               data=data.ravel())

    assert np.array_equal(decode_image(msg("mono8", gray), IMAGE, "t"), gray)
    wide = gray.astype(np.uint16) * 257
    for big in (0, 1):
        raw = wide.astype(">u2" if big else "<u2").view(np.uint8).reshape(5, 14)
        assert np.array_equal(decode_image(msg("mono16", raw, big), IMAGE, "t"), gray)
    bgr = np.repeat(gray[..., None], 3, axis=2)
    assert np.array_equal(decode_image(msg("bgr8", bgr.reshape(5, 21)), IMAGE, "t"), gray)
    jpeg = SimpleNamespace(format="jpeg", data=np.frombuffer(cv2.imencode(".png", gray)[1], np.uint8))
    assert np.array_equal(decode_image(jpeg, COMPRESSED, "t"), gray)
    with pytest.raises(ValueError, match="encoding 'yuv422'"):
        decode_image(msg("yuv422", gray), IMAGE, "/cam[3]")
    with pytest.raises(ValueError, match="cannot decode"):
        decode_image(SimpleNamespace(format="jpeg", data=np.zeros(10, np.uint8)), COMPRESSED, "t")
