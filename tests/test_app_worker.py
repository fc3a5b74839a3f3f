"""The lab's worker processes (app.lab_worker): a lab's flat images, detections, servo controller
and display JPEGs made off the server's interpreter lock give what the lab makes in-process."""

from __future__ import annotations

import copy

import cv2
import numpy as np
import pytest

from app.lab import Lab
from app.lab_state import LabSettings
from app.lab_worker import Encoded, RemoteController, RemoteImages, WorkerPool
from app.overlays import ViewOptions
from app.render import compose


@pytest.fixture(scope="module")
def pool():
    p = WorkerPool(1).start()
    yield p
    p.shutdown()


@pytest.fixture
def lab(pool):
    """A lab whose flat images and servo controller are made in the pool's worker."""
    lab = Lab(LabSettings())
    lab.worker = pool.lab()
    yield lab
    lab.close()


def _decode(e: Encoded) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(e.data, np.uint8), cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def test_worker_captures_detects_and_encodes_what_the_lab_would(pool):
    here, there = Lab(LabSettings()), Lab(LabSettings())
    there.worker = pool.lab()
    try:
        q = here.robot.q_reference + 0.05
        a, b = here.capture(q), there.capture(q)
        assert isinstance(b.images, RemoteImages) and not isinstance(a.images, RemoteImages)
        # The same markers, each frame with its own noise (σ 0.1 px and sensor noise).
        assert np.isfinite(b.detections).all()
        assert np.abs(b.detections - a.detections).max() < 0.5
        images = np.asarray(b.images)  # copied out of the worker
        assert images.shape == a.images.shape and images.dtype == np.uint8
        u, v = np.round(b.detections[0, 0]).astype(int)
        assert images[0, v, u] > 150 and np.median(images) < 40  # a bright marker on the dark plate

        there.state.frame = b
        opts = ViewOptions()
        ovs = [o for o in _overlays(there, opts)]
        rois = [(0.0, 0.0, float(there.image_size[0]))] * 2
        shown, small = there.worker.display(b.images, ovs, opts.scale, rois, True)
        local = [compose(images[c], ovs[c], scale=opts.scale, roi=rois[c]) for c in range(2)]
        for c in range(2):
            got = _decode(shown[c])
            assert got.shape == local[c].shape == shown[c].shape
            assert np.abs(got.astype(float) - local[c]).mean() < 3.0  # JPEG's loss only
            assert _decode(small[c]).shape[:2] == local[c][::2, ::2].shape[:2]
        assert there.worker.display(b.images, ovs, opts.scale, rois, False)[1] is None
    finally:
        here.close()
        there.close()


def _overlays(lab, opts):
    from app.overlays import OverlayBuilder

    return OverlayBuilder(lab).overlays(opts)


def test_worker_follows_view_changes_and_redraws_a_capture_it_no_longer_keeps(lab):
    q = lab.robot.q_reference
    first = lab.capture(q)
    with_arm = np.asarray(first.images).astype(int)
    lab.render_config.draw_arm = False  # the View option, changed in place
    without = np.asarray(lab.capture(q).images).astype(int)
    # The silhouette (gray 58) is gone: far fewer mid-gray pixels.
    assert ((without > 45) & (without < 70)).sum() < 0.5 * ((with_arm > 45) & (with_arm < 70)).sum()
    for _ in range(5):
        lab.capture(q)  # the first capture drops out of the worker's few kept ones
    opts = ViewOptions(zoom=False)
    shown, _ = lab.worker.display(first.images, _overlays(lab, opts), opts.scale, [None, None], False)
    assert _decode(shown[0]).shape[:2] == (round(768 * opts.scale), round(1024 * opts.scale))


def test_servo_controller_steps_in_the_worker_as_in_the_server(lab):
    from projkin.control.servo import Servo
    from helpers.models import true_model

    model = true_model(lab.scene)
    goal = lab.robot.q_reference + 0.1
    uv = lab.scene.rig.project(lab.scene.markers_world(goal))
    local = Servo(model, uv[0], uv[1])
    remote = lab.worker.controller(copy.deepcopy(local))
    assert isinstance(remote, RemoteController)
    q = lab.robot.q_reference.copy()
    commands = []
    for _ in range(4):  # its state (gain, settle phase) lives on in the worker
        seen = lab.scene.rig.project(lab.scene.markers_world(q))
        a, b = local.step(q, seen[0], seen[1]), remote.step(q, seen[0], seen[1])
        assert np.allclose(a.qdot, b.qdot, atol=1e-12) and a.error_px == pytest.approx(b.error_px)
        assert a.converged == b.converged and a.reason == b.reason
        commands.append(a)
        q = q + 0.1 * np.asarray(a.qdot)
    assert np.abs(commands[0].qdot).max() > 0.01 and commands[0].error_px > 5.0  # it moved
    # A controller that cannot cross to the worker steps where it is.
    unpicklable = Servo(model, uv[0], uv[1])
    unpicklable.hook = lambda: None
    assert lab.worker.controller(unpicklable) is unpicklable


def test_a_servo_period_captures_and_steps_in_one_round_trip(lab, monkeypatch):
    """capture(step=True) steps the lab's controller in the worker on the capture's own
    detections: the command the controller gives on those detections, one request not two."""
    from projkin.control.servo import Servo
    from helpers.models import true_model

    model = true_model(lab.scene)
    goal = lab.robot.q_reference + 0.1
    uv = lab.scene.rig.project(lab.scene.markers_world(goal))
    local = Servo(model, uv[0], uv[1])
    lab.servo.controller = lab.worker.controller(copy.deepcopy(local))
    ops = []
    call = lab.worker.call
    monkeypatch.setattr(lab.worker, "call", lambda op, *a: ops.append(op) or call(op, *a))
    q = lab.robot.q_reference.copy()
    for _ in range(3):
        ops.clear()
        frame = lab.capture(q, step=True)
        cmd = lab.pipeline.captured_cmd
        assert ops[-1:] == ["capture_step"] and "capture" not in ops and "step" not in ops
        a = local.step(q, frame.detections[0], frame.detections[1])
        assert np.allclose(a.qdot, cmd.qdot, atol=1e-12) and a.error_px == pytest.approx(cmd.error_px)
        q = q + 0.1 * np.asarray(a.qdot)
    assert np.abs(a.qdot).max() > 0.001
    lab.capture(q)
    assert lab.pipeline.captured_cmd is None  # a plain capture steps nothing


def test_a_controllers_error_in_the_worker_is_raised_in_the_lab_as_it_is(lab):
    remote = lab.worker.controller(_Refuses())
    with pytest.raises(ValueError, match="markers lost: 2 of 4"):
        remote.step(lab.robot.q_reference, np.zeros((4, 2)), np.zeros((4, 2)))
    assert lab.capture(lab.robot.q_reference).detections.shape == (2, 4, 2)  # it serves on


class _Refuses:
    def step(self, q, left, right):
        raise ValueError("markers lost: 2 of 4")


def test_a_lab_whose_worker_process_stopped_moves_to_a_new_one():
    p = WorkerPool(1).start()
    lab = Lab(LabSettings())
    lab.worker = p.lab()
    try:
        q = lab.robot.q_reference
        before = lab.capture(q).detections
        proc = lab.worker.process
        proc.kill()
        proc.join(5)
        after = lab.capture(q)  # set up again in a new process, same markers
        assert p.replaced == 1 and np.abs(after.detections - before).max() < 0.5
        assert np.asarray(after.images).shape == (2, 768, 1024)
    finally:
        lab.close()
        p.shutdown()


def test_worker_pool_checks_its_size_and_refuses_labs_once_shut_down():
    with pytest.raises(ValueError, match="workers must be >= 1"):
        WorkerPool(0)
    p = WorkerPool(1)
    p.shutdown()
    with pytest.raises(RuntimeError, match="shut down"):
        p.lab()
