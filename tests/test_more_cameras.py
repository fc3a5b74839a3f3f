"""More than two cameras (docs/interface.md): the ``cameras`` key in trial data and models, a
third camera resected after the first two's fit, predict with ``<name>_cov``, and the servo going
on when one camera loses all its markers. Ground truth from the simulator (random 6R arms and
rigs, a third camera looking from above and to the side)."""

from __future__ import annotations

import dataclasses
import json
from functools import cache

import numpy as np
import pytest
from helpers.cli import assert_error, run_projkin
from helpers.three_cameras import SIGMA, three_cameras

from projkin import io as pio
from projkin.control.config import ServoConfig
from projkin.control.more_cameras import MultiCameraServo
from projkin.control.servo import Servo
from projkin.estimation.calibration import calibrate
from projkin.geometry.kinematics import predict_all_images
from projkin.sim.trials import held_out_errors, random_configurations


@cache
def three(seed: int):
    """A scene, its third camera, trials seen by all three, the model fitted to the first two's
    images and the model fitted to all three (`helpers.three_cameras`)."""
    rig = three_cameras(seed)
    trials2 = dataclasses.replace(rig.trials, camera_names=["left", "right"], more={})
    return rig.scene, rig.top, rig.trials, calibrate(trials2), rig.model


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_a_third_camera_in_the_bundle_leaves_the_first_two_no_worse(seed):
    scene, top, trials3, model2, model3 = three(seed)
    assert model3.camera_names == ["left", "right", "top"] and model3.uncertainty is not None
    e2 = np.nanmedian(held_out_errors(scene, model2, n=60), axis=(0, 2))
    e3 = np.nanmedian(held_out_errors(scene, model3, n=60), axis=(0, 2))
    # The first two cameras' held-out error, averaged: no worse than with two (within 10 %;
    # better on most arms: the third camera's images pin the markers and operators down too).
    assert e3.mean() <= 1.1 * e2.mean(), (e2, e3)
    q = random_configurations(scene, 40, rng=np.random.default_rng(4))
    truth = np.stack([top.observe(scene, qk) for qk in q])
    pred = predict_all_images(model3, q)["top"]
    assert np.nanmedian(np.linalg.norm(pred - truth, axis=-1)) < 1.5 * SIGMA


def test_files_with_named_cameras_round_trip_and_files_without_read_as_before(tmp_path):
    _, _, trials3, model2, model3 = three(3)
    pio.save_trials(trials3, tmp_path / "t.json")
    doc = json.loads((tmp_path / "t.json").read_text())
    assert doc["cameras"] == ["left", "right", "top"] and "top" in doc["samples"][0]
    back = pio.load_trials(tmp_path / "t.json")
    np.testing.assert_array_equal(back.points("top"), trials3.points("top"))
    pio.save_model(model3, tmp_path / "m.json")
    m = pio.load_model(tmp_path / "m.json")
    np.testing.assert_array_equal(m.camera("top"), model3.camera("top"))
    # A two-camera file without "cameras" (as written before) reads as before.
    pio.save_model(model2, tmp_path / "m2.json")
    old = json.loads((tmp_path / "m2.json").read_text())
    old.pop("cameras")
    (tmp_path / "m2.json").write_text(json.dumps(old))
    assert pio.load_model(tmp_path / "m2.json").camera_names == ["left", "right"]
    doc["cameras"] = ["left", "left"]
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match='camera "left" is named twice'):
        pio.load_trials(tmp_path / "bad.json")
    doc["cameras"] = ["left", "right", "Top"]
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"cameras\[2\]: expected a camera name"):
        pio.load_trials(tmp_path / "bad.json")
    doc["cameras"] = ["left", "right", "side"]
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"samples\[0\].side: missing"):
        pio.load_trials(tmp_path / "bad.json")


def test_calibrate_and_predict_commands_with_three_cameras(tmp_path):
    scene, top, trials3, _, _ = three(5)
    pio.save_trials(trials3, tmp_path / "t.json")
    r = run_projkin("calibrate", tmp_path / "t.json", "-o", tmp_path / "m.json", "-q")
    assert r.returncode == 0, r.stderr
    q = random_configurations(scene, 3, rng=np.random.default_rng(1))
    (tmp_path / "q.json").write_text(json.dumps({"q": q.tolist()}))
    r = run_projkin("predict", tmp_path / "m.json", "--q-file", tmp_path / "q.json", "--covariance")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) == {"left", "right", "top", "left_cov", "right_cov", "top_cov"}
    truth = np.stack([top.observe(scene, qk) for qk in q])
    assert np.nanmax(np.linalg.norm(np.asarray(out["top"], float) - truth, axis=-1)) < 1.0
    C = np.asarray(out["top_cov"], float)
    assert C.shape == (3, 4, 2, 2) and np.all(np.linalg.eigvalsh(C) > 0)
    # A third camera the trials cannot determine: a clear error.
    doc = json.loads((tmp_path / "t.json").read_text())
    for s in doc["samples"][1:]:
        s["top"] = [None] * 4
    (tmp_path / "few.json").write_text(json.dumps(doc))
    assert_error(run_projkin("calibrate", tmp_path / "few.json", "-o", tmp_path / "m2.json", "-q"),
                 "camera top: 4 marker observations, need at least 6")


def _servo_run(seed: int, servo, scene, top, q0, lose_right_from: int, steps: int = 80):
    rng = np.random.default_rng(seed)
    q, log = q0.copy(), []
    for k in range(steps):
        left, right = scene.observe(q, SIGMA, rng)
        if k >= lose_right_from:
            right = np.full_like(right, np.nan)  # a hand in front of the right camera
        if isinstance(servo, MultiCameraServo):
            cmd = servo.step(q, {"left": left, "right": right, "top": top.observe(scene, q, SIGMA, rng)})
        else:
            cmd = servo.step(q, left, right)
        log.append(cmd)
        if cmd.converged:
            break
        q = q + 0.1 * cmd.qdot
    return q, log


@pytest.mark.parametrize("seed", [3, 5])
def test_the_servo_goes_on_with_two_cameras_when_one_loses_all_its_markers(seed):
    scene, top, _, _, model3 = three(seed)
    q0, qg = random_configurations(scene, 2, max_offset=0.3, rng=np.random.default_rng(seed))
    tl, tr = scene.observe(qg)
    cfg = ServoConfig(dt=0.1)
    q, log = _servo_run(seed, MultiCameraServo(model3, {"left": tl, "right": tr}, cfg), scene, top, q0, 3)
    assert log[-1].converged, [c.reason for c in log[-3:]]
    assert any("(cameras left and top)" in c.reason for c in log)
    assert np.nanmax(np.linalg.norm(np.stack(scene.observe(q)) - np.stack(scene.observe(qg)), axis=-1)) < 1.0
    # Two cameras only: the servo stops when the right one loses its markers.
    two = dataclasses.replace(model3, camera_names=["left", "right"], more_cameras={})
    _, log2 = _servo_run(seed, Servo(two, tl, tr, cfg), scene, top, q0, 3)
    assert not log2[-1].converged and "markers lost" in log2[-1].reason


def test_servo_command_with_three_cameras_goes_on_when_a_line_leaves_a_camera_out(tmp_path):
    scene, top, _, _, model3 = three(3)
    q0, qg = random_configurations(scene, 2, max_offset=0.3, rng=np.random.default_rng(3))
    tl, tr = scene.observe(qg)
    pio.save_model(model3, tmp_path / "m.json")
    (tmp_path / "target.json").write_text(json.dumps({"left": tl.tolist(), "right": tr.tolist()}))
    left, _ = scene.observe(q0)
    lines = [json.dumps({"q": q0.tolist(), "left": left.tolist(), "top": top.observe(scene, q0).tolist()}),
             json.dumps({"q": q0.tolist(), "left": left.tolist(), "right": None, "top": None})]
    r = run_projkin("servo", tmp_path / "m.json", "--target", tmp_path / "target.json", stdin="\n".join(lines) + "\n")
    assert r.returncode == 0, r.stderr
    a, b = (json.loads(s) for s in r.stdout.splitlines())
    assert "error" not in a and np.any(np.asarray(a["qdot"]) != 0) and "(cameras left and top)" in a["reason"]
    assert b["qdot"] == [0.0] * 6 and "markers lost" in b["reason"]


def test_trials_from_images_with_a_third_camera(tmp_path):
    from projkin.sim.recording import record_images
    from projkin.vision.images import load_index, trials_from_images

    scene, _, _, _, _ = three(3)
    qs = random_configurations(scene, 3, max_offset=0.2, rng=np.random.default_rng(0))
    index, _ = record_images(tmp_path / "rec", scene, qs, [None] * 3, renderer="flat", rng=np.random.default_rng(0))
    doc = json.loads(index.read_text())
    # A third camera that sees what the left one sees (its images are the left ones).
    doc["cameras"] = ["left", "right", "top"]
    for s in doc["samples"]:
        s["top"] = s["left"]
    doc["markers"]["blobs"]["top"] = doc["markers"]["blobs"]["left"]
    index.write_text(json.dumps(doc))
    t = trials_from_images(load_index(index))
    assert t.camera_names == ["left", "right", "top"]
    np.testing.assert_array_equal(t.points("top"), t.left)
    assert np.isfinite(t.left).all()
    del doc["samples"][1]["top"]
    index.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"samples\[1\].top: missing"):
        load_index(index)


def test_metric_recovers_the_third_cameras_intrinsics():
    from projkin.cli.metric import more_cameras_metric
    from projkin.metric import self_calibrate

    _, top, _, _, model3 = three(3)
    out = more_cameras_metric(model3, self_calibrate(model3))
    assert set(out) == {"K_top", "T_world_top"}
    K = np.asarray(out["K_top"])
    assert K[0, 0] == pytest.approx(top.K[0, 0], rel=0.02) and K[1, 1] == pytest.approx(top.K[1, 1], rel=0.02)
    assert np.allclose(K[:2, 2], top.K[:2, 2], atol=15.0)
    R = np.asarray(out["T_world_top"])[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)


def test_detect_command_with_a_third_camera(tmp_path):
    from projkin.sim.recording import record_images

    scene, _, _, model2, _ = three(3)
    q = random_configurations(scene, 1, max_offset=0.2, rng=np.random.default_rng(0))
    index, _ = record_images(tmp_path / "rec", scene, q, [None], renderer="flat", rng=np.random.default_rng(0))
    doc = json.loads(index.read_text())
    left, right = (index.parent / doc["samples"][0][c] for c in ("left", "right"))
    # A third camera where the left one is (its images the left ones): found where the left finds them.
    same = dataclasses.replace(model2, camera_names=["left", "right", "top"], more_cameras={"top": model2.P_left})
    pio.save_model(same, tmp_path / "m.json")
    qs = ",".join(f"{v:.9f}" for v in q[0])
    r = run_projkin("detect", left, right, "--n-markers", 4, "--model", tmp_path / "m.json", f"--q={qs}",
                    "--camera", f"top={left}")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) == {"left", "right", "top"} and out["top"] == out["left"]
    assert all(p is not None for p in out["left"])
    assert_error(run_projkin("detect", left, right, "--n-markers", 4, "--model", tmp_path / "m.json", f"--q={qs}",
                             "--camera", f"side={left}"), "has no camera 'side'")
    assert_error(run_projkin("detect", left, right, "--n-markers", 4, "--aruco", "DICT_4X4_50", "--ids", "1,2,3,4",
                             "--camera", "Top=x.png"), "--camera", "expected a camera name")


@pytest.mark.parametrize("track", [True, False])
def test_three_cameras_with_one_drifting(track):
    from projkin.control.camera_watch import CameraWatch
    from projkin.sim.cameras import rotation

    scene, top, _, _, model3 = three(3)
    scene = dataclasses.replace(scene, rig=dataclasses.replace(scene.rig))
    q0, qg = random_configurations(scene, 2, max_offset=0.3, rng=np.random.default_rng(3))
    tl, tr = scene.observe(qg)
    servo = MultiCameraServo(dataclasses.replace(model3, more_cameras=dict(model3.more_cameras)),
                             {"left": tl, "right": tr}, ServoConfig(dt=0.1))
    watch = CameraWatch(servo, track=track)
    rng = np.random.default_rng(5)
    axis, q, reasons, cmd = rng.normal(size=3), q0.copy(), [], None
    for k in range(140):
        if k < 50:  # the right camera turns 0.5°/s and moves 5 mm/s
            T = scene.rig.T_world_right.copy()
            T[:3, :3] = rotation(axis, np.deg2rad(0.05)) @ T[:3, :3]
            T[:3, 3] += np.array([0.0005, 0.0, 0.0])
            scene.rig.T_world_right = T
        left, right = scene.observe(q, SIGMA, rng)
        pts = {"left": left, "right": right, "top": top.observe(scene, q, SIGMA, rng)}
        reason = watch.observe(q, pts)
        if reason is not None:
            reasons.append(reason)
            continue
        cmd = servo.step(q, pts)
        q = q + 0.1 * cmd.qdot
    if track:
        assert not reasons and cmd is not None and cmd.converged and watch.updates["right"] > 0
        assert watch.updates["top"] == 0 and watch.updates["left"] == 0
        assert np.nanmax(np.linalg.norm(np.stack(scene.observe(q)) - np.stack(scene.observe(qg)), axis=-1)) < 1.0
        # Every pair with the right camera follows it.
        np.testing.assert_array_equal(servo.pairs[("right", "top")].model.P_left, servo.model.P_right)
    else:
        assert reasons and reasons[-1].startswith("camera right moved?")
