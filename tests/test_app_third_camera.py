"""Setup ▸ Third camera (GitHub issue 25, a): the simulated rig gets a third camera; its images
are captured with the pair's, the trial motions record them, the fit resects it and refines the
arm on every camera's images, projkin's servo runs on every pair, a bumped camera is still
re-registered."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers.lab import fitted_lab, run_metric

from app.headless import run_until
from app.lab import Lab
from app.lab_state import CommandKind, LabSettings, Phase

K = CommandKind


def fitted(third: bool, seed: int = 0) -> Lab:
    return fitted_lab(seed, fit_timeout_s=120.0, third_camera=third)


@pytest.fixture(scope="module")
def lab3():
    lab = fitted(True)
    yield lab
    lab.close()


def test_the_third_camera_is_fitted_and_the_first_two_are_judged_no_worse(lab3: Lab):
    st = lab3.state
    assert st.model.camera_names == ["left", "right", "third"]
    assert st.trials.camera_names == ["left", "right", "third"]
    seen = np.isfinite(st.trials.points("third")).all(-1)
    assert seen.mean() > 0.8, seen.mean()  # the third camera sees the plate through the motions
    # The third camera's predictions land on its detected markers ...
    f = st.frame
    assert f.extra_images.shape == (1, *lab3.image_size[::-1])
    d = np.linalg.norm(f.extra_detections - f.extra_predictions, axis=-1)
    assert np.nanmedian(d) < 1.0, d
    # ... and its fitted camera projects like the simulator's (up to the model's frame: the
    # predictions at configurations it never saw).
    rng = np.random.default_rng(5)
    lo, hi = lab3.target_region(0.5)
    qs = [q for q in rng.uniform(lo, hi, (20, lab3.n_joints)) if lab3.feasible(q)][:8]
    err = [np.nanmedian(np.linalg.norm(lab3.predict_extra(q) - lab3.extra_true_images(q), axis=-1)) for q in qs]
    assert len(qs) >= 4 and max(err) < 1.0, err
    # The first two cameras' held-out error no worse than the stereo pair's alone (same seed:
    # the same trial motions, the same images of the pair).
    lab2 = fitted(False)
    try:
        assert np.array_equal(lab2.state.trials.left, st.trials.left, equal_nan=True)
        two, three = lab2.state.fit.held_out_median_px, st.fit.held_out_median_px
        assert three <= 1.05 * two, (two, three)
    finally:
        lab2.close()


def test_the_servo_runs_on_every_pair_and_the_scene_has_three_cameras(lab3: Lab):
    from app.lab.more_cameras import MoreCamerasServo

    st = lab3.state
    lab3.push(K.RANDOM_TARGET)
    lab3.tick()
    lab3.push(K.START_SERVO)
    run_until(lab3, {Phase.SERVOING}, 120, "servo")
    assert isinstance(lab3.servo.controller, MoreCamerasServo)
    assert st.phase == Phase.CONVERGED, st.status
    there = np.linalg.norm(lab3.true_images(st.q) - lab3.true_images(st.goal_q), axis=-1)
    assert np.median(there) < 0.5, there
    # The third camera's markers at its (transferred) target too.
    third = np.linalg.norm(lab3.extra_true_images(st.q) - lab3.extra_true_images(st.goal_q), axis=-1)
    assert np.nanmedian(third) < 0.5, third
    # The scene draws the third camera's frustum where the simulated camera is.
    viser = pytest.importorskip("viser")
    from app.scene import LabScene

    server = viser.ViserServer(port=0, verbose=False)
    try:
        scene = LabScene(server, lab3)
        assert len(scene.frustums) == 3
        assert np.allclose(scene.frustums[2].position, lab3.extra[0].T_world_cam[:3, 3])
    finally:
        server.stop()


def test_a_bumped_camera_is_re_registered_with_three_cameras(lab3: Lab):
    st = lab3.state
    P_third = st.model.camera("third").copy()
    lab3.push(K.BUMP_CAMERA, "right")
    lab3.tick()
    lab3.push(K.RANDOM_TARGET)
    lab3.tick()
    f = st.frame
    assert np.nanmedian(np.linalg.norm(f.predictions[1] - f.detections[1], axis=-1)) > 5.0
    lab3.push(K.REREGISTER)
    lab3.tick()
    assert "Re-registered camera right" in st.status, st.status
    assert st.model.camera_names == ["left", "right", "third"]
    assert np.array_equal(st.model.camera("third"), P_third)  # the third camera did not move
    f = lab3.capture(st.q)
    assert np.nanmedian(np.linalg.norm(f.predictions - f.detections, axis=-1)) < 1.0
    assert np.nanmedian(np.linalg.norm(f.extra_predictions - f.extra_detections, axis=-1)) < 1.0
    lab3.push(K.START_SERVO)
    run_until(lab3, {Phase.SERVOING}, 120, "servo after the re-registration")
    assert st.phase == Phase.CONVERGED, st.status


def test_the_third_camera_is_not_with_the_real_camera_and_a_reset_turns_it_off():
    with pytest.raises(ValueError, match="Third camera: not with Real camera"):
        LabSettings(third_camera=True, real_camera=True).check()
    with pytest.raises(ValueError, match="third_camera: expected true or false"):
        LabSettings(third_camera=1).check()  # type: ignore[arg-type]
    lab = Lab(LabSettings(third_camera=True, n_steps=3, n_held_out=0), animate=0)
    try:
        assert len(lab.extra_views) == 1 and lab.state.frame.extra_detections.shape[0] == 1
        lab.push(K.RESET, LabSettings(third_camera=False))
        lab.tick()
        assert lab.extra_views == () and lab.state.frame.extra_detections.shape[0] == 0
    finally:
        lab.close()


def test_headless_has_a_third_camera_option(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "run"
    r = subprocess.run(
        [sys.executable, "-m", "app", "--headless", "--third-camera", "--renderer", "flat", "--out", str(out)],
        capture_output=True, text=True, timeout=240,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads((out / "report.json").read_text())
    assert report["servo"]["converged"], report
    assert (out / "third.png").exists()
    assert report["cameras"] == ["left", "right", "third"]


@pytest.mark.slow  # a metric upgrade in the lab: 10–20 s on a shared machine
def test_the_metric_report_and_camera_downloads_place_the_third_camera(lab3: Lab):
    import io
    import zipfile

    run_metric(lab3)
    assert lab3.fitter.robot_frame is not None, lab3.state.metric_md[-400:]
    _, frame, _ = lab3.fitter.robot_frame
    assert len(frame.T_base_cam) == 3
    truth = lab3.extra[0].T_world_cam
    assert np.linalg.norm(frame.T_base_cam[2][:3, 3] - truth[:3, 3]) < 0.05  # metres
    table = lab3.state.metric_md.split("Cameras in the robot's frame")[1]
    assert "| third |" in table, table
    for kind in ("cameras_tf", "cameras_opencv"):
        lab3.transfer.download(kind, None)
    files = {name: content for _, name, content in lab3.transfer.pop_downloads()}
    tf = json.loads(files["cameras_tf.json"])
    assert [f["child"] for f in tf] == ["left_optical_frame", "right_optical_frame", "third_optical_frame"]
    with zipfile.ZipFile(io.BytesIO(files["cameras_opencv.zip"])) as z:
        assert sorted(z.namelist()) == ["left.yaml", "right.yaml", "third.yaml"]
