"""examples/real_rig.py on video files the simulator renders: a trial-motion recording becomes
trial data, and the servo closes the loop through camera frames and a simulated robot adapter."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from helpers import REPO
from helpers.gl import gl
from helpers.models import true_model
from projkin.vision.images import MarkerSpec
from projkin.control.config import ServoConfig
from projkin.sim.render import camera_views, make_renderer
from projkin.sim.scene import make_scene

spec = importlib.util.spec_from_file_location("real_rig", REPO / "examples" / "real_rig.py")
real_rig = importlib.util.module_from_spec(spec)
sys.modules["real_rig"] = real_rig  # dataclasses look their module up
spec.loader.exec_module(real_rig)


@pytest.fixture(scope="module")
def scene():
    return make_scene("rx90")


@pytest.fixture(scope="module")
def renderer(scene):
    r = make_renderer(scene, rng=np.random.default_rng(0), notice=lambda m: None)
    yield r
    r.close()


def write_video(path: Path, frames) -> None:
    H, W = frames[0].shape
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (W, H))
    assert w.isOpened()
    w.set(cv2.VIDEOWRITER_PROP_QUALITY, 95)
    for f in frames:
        w.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    w.release()


@gl  # the renderer fixture: realistic when a GL context can be made
def test_trial_motion_videos_to_trial_data(tmp_path, scene, renderer):
    views = camera_views(scene.rig)
    qs, joints = [], []
    for j in (0, 4):
        for d in np.linspace(-0.3, 0.3, 4):
            q = scene.robot.q_reference.copy()
            q[j] += d
            qs.append(q)
            joints.append(j)
    frames = {c: [renderer.render(q, views[i])[0] for q in qs] for i, c in enumerate(("left", "right"))}
    for c in frames:
        write_video(tmp_path / f"{c}.avi", frames[c])
    truth = np.array([scene.rig.project(scene.markers_world(q)) for q in qs])  # (S, 2, M, 2)
    markers = MarkerSpec("blobs", seeds={"left": truth[0, 0], "right": truth[0, 1]})
    t = real_rig.record_trials(real_rig.open_source(str(tmp_path / "left.avi")),
                               real_rig.open_source(str(tmp_path / "right.avi")), qs, joints, markers,
                               scene.rig.image_size)
    err = np.linalg.norm(np.stack([t.left, t.right], axis=1) - truth, axis=-1)
    assert np.isfinite(err).all() and err.max() < 0.5, err.max()
    with pytest.raises(ValueError, match="ended after"):
        real_rig.record_trials(real_rig.open_source(str(tmp_path / "left.avi")),
                               real_rig.open_source(str(tmp_path / "right.avi")), qs + qs[:1], joints + [0],
                               markers, scene.rig.image_size)


def test_open_source_errors(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        real_rig.open_source(str(tmp_path / "missing.avi"))


class SimRobot:
    """Robot adapter over the simulator: integrates qdot; counts the commands."""

    def __init__(self, q0):
        self.q = np.array(q0, float)
        self.sent = 0

    def read_q(self):
        return self.q.copy()

    def send_qdot(self, qdot, dt):
        self.q = self.q + np.asarray(qdot) * dt
        self.sent += 1


class RenderedCamera:
    """A camera looking at the simulated robot, its frames JPEG-compressed like a webcam's."""

    def __init__(self, renderer, view, robot):
        self.renderer, self.view, self.robot = renderer, view, robot

    def read(self):
        img, _ = self.renderer.render(self.robot.q, self.view)
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
        return ok, cv2.imdecode(buf, cv2.IMREAD_COLOR)


@gl  # the renderer fixture: realistic when a GL context can be made
def test_servo_closes_the_loop_through_frames(scene, renderer):
    model = true_model(scene)
    q_goal = scene.robot.q_reference + np.array([0.08, -0.06, 0.05, 0.1, -0.08, 0.1])
    target = dict(zip(("left", "right"), scene.rig.project(scene.markers_world(q_goal))))
    robot = SimRobot(scene.robot.q_reference)
    views = camera_views(scene.rig)
    cams = [RenderedCamera(renderer, v, robot) for v in views]
    from projkin.geometry.kinematics import predict

    pl, pr = predict(model, robot.q)
    log = real_rig.run_servo(cams[0], cams[1], robot, model, target,
                             MarkerSpec("blobs", seeds={"left": pl, "right": pr}),
                             config=ServoConfig(dt=0.1), max_steps=40)
    assert log[-1].converged, [round(s.error_px, 3) for s in log]
    assert len(log) <= 25
    assert np.abs(robot.q - q_goal).max() < 0.01
    assert log[0].error_px > 10 * log[-1].error_px


@gl  # the renderer fixture: realistic when a GL context can be made
def test_servo_stops_when_the_frames_end(scene, renderer, tmp_path):
    """A camera that runs out of frames: the loop sends zero velocity and returns."""
    model = true_model(scene)
    q0 = scene.robot.q_reference
    frames = [renderer.render(q0, v)[0] for v in camera_views(scene.rig)]
    for c, f in zip(("left", "right"), frames):
        write_video(tmp_path / f"{c}.avi", [f, f])
    target = dict(zip(("left", "right"), scene.rig.project(scene.markers_world(q0 + 0.05))))
    robot = SimRobot(q0)
    from projkin.geometry.kinematics import predict

    pl, pr = predict(model, q0)
    log = real_rig.run_servo(real_rig.open_source(str(tmp_path / "left.avi")),
                             real_rig.open_source(str(tmp_path / "right.avi")), robot, model, target,
                             MarkerSpec("blobs", seeds={"left": pl, "right": pr}), max_steps=10)
    assert len(log) == 2 and robot.sent == 3  # two commands, then zero on the missing third frame


class DiscCamera:
    """A camera of a distorting lens: bright discs on black where the lens puts the markers."""

    def __init__(self, points_at, robot, image_size):
        self.points_at, self.robot, self.size = points_at, robot, image_size

    def read(self):
        img = np.zeros(self.size[::-1], np.uint8)
        for u, v in self.points_at(self.robot.q):
            cv2.circle(img, (int(round(u * 16)), int(round(v * 16))), 6 * 16, 255, -1, cv2.LINE_AA, shift=4)
        return True, cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)


def test_search_windows_are_distorted_predictions_and_land_on_the_markers(scene, monkeypatch):
    # A strong barrel lens (division λ = -0.3) and the plate off the image centre: the model's
    # pinhole points are ~29 px from where the cameras see the markers. The loop's search windows
    # must be the measured (distorted) predictions, and the detections the markers.
    from projkin.geometry import camera
    from projkin.geometry.kinematics import predict, predict_images

    model = true_model(scene)
    lenses = camera.LensPair(camera.Lens.for_image(scene.rig.image_size, -0.3),
                             camera.Lens.for_image(scene.rig.image_size, -0.3))
    model.distortion = lenses.to_json()

    def measured(q, c):
        return lenses.lenses[c].distort(scene.rig.project(scene.markers_world(q))[c])

    q0 = scene.robot.q_reference + np.array([0.6, 0.3, 0.0, 0.0, 0.0, 0.0])
    pinhole_offset = np.linalg.norm(np.stack(predict(model, q0)) - np.stack(predict_images(model, q0)), axis=-1)
    assert pinhole_offset.max() > 20.0
    windows = []
    find = real_rig.MarkerFinder.find
    monkeypatch.setattr(real_rig.MarkerFinder, "find",
                        lambda self, image, predicted=None: windows.append(predicted) or find(self, image, predicted))
    robot = SimRobot(q0)
    cams = [DiscCamera(lambda q, c=c: measured(q, c), robot, scene.rig.image_size) for c in (0, 1)]
    q_goal = q0 + np.array([0.08, -0.06, 0.05, 0.1, -0.08, 0.1])
    target = {"left": measured(q_goal, 0), "right": measured(q_goal, 1)}
    seeds = dict(zip(("left", "right"), predict_images(model, q0)))
    qs = []
    log = real_rig.run_servo(cams[0], cams[1], robot, model, target, MarkerSpec("blobs", seeds=seeds),
                             config=ServoConfig(dt=0.1), max_steps=6,
                             on_step=lambda s: qs.append(s.q.copy()))
    assert len(log) >= 2 and len(windows) == 2 * len(log)
    for k, (entry, q) in enumerate(zip(log, qs)):
        for c, found in enumerate((entry.left, entry.right)):
            assert np.abs(windows[2 * k + c] - measured(q, c)).max() < 1e-6  # the true model: exact
            assert np.isfinite(found).all()
            assert np.abs(found - measured(q, c)).max() < 0.3
    assert log[-1].converged and log[0].error_px > 10 * log[-1].error_px  # and the servo gets there
    assert np.abs(robot.q - q_goal).max() < 0.01
