"""Loopback test of the lab server: start it on a free port in-process, press the buttons through
Viser's GUI handles and follow the state machine to Converged; several websocket clients connect,
drop and reconnect meanwhile."""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("viser")
websockets_sync = pytest.importorskip("websockets.sync.client")

from app.lab_state import Phase  # noqa: E402
from app.server import LabServer  # noqa: E402


def wait_for(predicate, timeout: float, what: str, srv: LabServer) -> float:
    t0 = time.perf_counter()
    while not predicate():
        if srv.loop_error is not None:
            raise AssertionError(f"loop error while waiting for {what}: {srv.loop_error!r}")
        if time.perf_counter() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}; status: {srv.lab.state.status}")
        time.sleep(0.02)
    return time.perf_counter() - t0


def connect(srv: LabServer):
    import viser

    ws = websockets_sync.connect(f"ws://127.0.0.1:{srv.port}", subprotocols=[f"viser-v{viser.__version__}"],
                                 max_size=None, open_timeout=10)
    ws.recv(timeout=10)  # the server streams its persistent scene and GUI state at once
    # A browser counts as connected once it reports its camera: send what the viewer sends.
    import msgspec.msgpack
    from viser import _messages

    hello = _messages.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(3.0, 0.0, 1.0), fov=1.0, near=0.01, far=100.0,
        image_height=600, image_width=800, look_at=(0.0, 0.0, 0.5), up_direction=(0.0, 0.0, 1.0))
    ws.send(msgspec.msgpack.encode(hello.as_serializable_dict()))
    return ws


def drain(ws, seconds: float = 0.3) -> int:
    """Receive for a while; returns bytes received (the client must keep up or be dropped)."""
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        try:
            n += len(ws.recv(timeout=0.05))
        except TimeoutError:
            pass
    return n


@pytest.fixture
def server():
    srv = LabServer(port=0, verbose=False, animate=1, rate_hz=60.0).start()
    try:
        yield srv
    finally:
        srv.stop()


def test_buttons_drive_the_state_machine_to_converged(server: LabServer):
    srv, gui, st = server, server.gui, server.lab.state
    assert st.phase == Phase.IDLE
    assert gui.fit.disabled and gui.start.disabled and gui.random_target.disabled
    labels = {h.label for h in (gui.run_trials, gui.fit, gui.random_target, gui.start, gui.stop, gui.reset)}
    assert labels == {"Run trial motions", "Fit model", "Random target", "Start servo", "Stop servo", "Reset"}

    a, b = connect(srv), connect(srv)
    wait_for(lambda: len(srv.server.get_clients()) == 2, 10, "two clients", srv)

    gui.run_trials.value = True  # a click, as Viser delivers it to the server
    wait_for(lambda: st.phase == Phase.TRIALS, 5, "trials to start", srv)
    drain(a), drain(b)
    wait_for(lambda: st.phase == Phase.TRIALS_DONE, 60, "trials to finish", srv)
    assert st.trials is not None and st.trials.n_samples == 6 * st.settings.n_steps
    wait_for(lambda: not gui.fit.disabled, 5, "Fit model to be enabled", srv)

    # A browser drops and comes back in the middle of the session.
    a.close()
    wait_for(lambda: len(srv.server.get_clients()) == 1, 10, "a client to leave", srv)
    a = connect(srv)
    wait_for(lambda: len(srv.server.get_clients()) == 2, 10, "a client to come back", srv)

    gui.fit.value = True
    wait_for(lambda: st.phase == Phase.FITTING, 5, "fit to start", srv)
    # The fit runs in a worker thread: the loop keeps sending updates meanwhile.
    drain(a), drain(b)
    wait_for(lambda: st.phase == Phase.FITTED, 90, "fit to finish", srv)
    assert st.fit is not None and st.fit.residual_rms_px < 1.0
    wait_for(lambda: not gui.random_target.disabled, 5, "Random target to be enabled", srv)
    assert "| joint |" in gui.table.content

    gui.random_target.value = True
    wait_for(lambda: st.targets is not None, 10, "a target", srv)
    assert st.targets.shape == (2, st.model.n_markers, 2) and np.isfinite(st.targets).all()
    wait_for(lambda: not gui.start.disabled, 5, "Start servo to be enabled", srv)

    gui.start.value = True
    wait_for(lambda: st.phase in (Phase.SERVOING, Phase.CONVERGED), 5, "servo to start", srv)
    drain(a), drain(b)
    wait_for(lambda: st.phase != Phase.SERVOING, 60, "servo to stop", srv)
    assert st.phase == Phase.CONVERGED, st.status
    wait_for(lambda: gui.status.content.endswith("Converged"), 5, "status line", srv)
    assert st.log.iterations > 1 and st.log.error_px[-1] < st.log.error_px[0]

    # Metric upgrade: runs beside the loop, then shows the recovered geometry beside the truth.
    wait_for(lambda: not gui.metric.disabled, 5, "Metric upgrade to be enabled", srv)
    gui.metric.value = True
    wait_for(lambda: "Metric self-calibration" in gui.metric_md.content or "failed" in gui.metric_md.content, 60,
             "the metric report", srv)
    assert "failed" not in gui.metric_md.content and "true" in gui.metric_md.content.lower()
    # The recovered axes are drawn over the real ones, through the fitted similarity.
    wait_for(lambda: srv.scene.metric_axes_nodes is not None, 10, "the recovered axes", srv)
    scale, R, t = st.T_world_metric
    p_true, d_true = srv.lab.robot.joint_axes(st.q)
    p_rec, d_rec = st.metric.axes_at(st.q)
    d_rec = d_rec @ R.T
    assert np.all(np.abs(np.sum(d_rec * d_true, axis=1)) > np.cos(np.deg2rad(2.0)))
    assert srv.loop_error is None
    a.close(), b.close()


def test_stop_reset_and_errors_keep_the_loop_alive(server: LabServer):
    srv, gui, st = server, server.gui, server.lab.state
    # Pressing buttons out of order is reported, not fatal.
    gui.start.value = True
    wait_for(lambda: "no model" in st.status, 5, "an error message", srv)
    gui.fit.value = True
    wait_for(lambda: "no trial data" in st.status, 5, "an error message", srv)

    gui.run_trials.value = True
    wait_for(lambda: st.phase == Phase.TRIALS_DONE, 60, "trials", srv)
    gui.fit.value = True
    wait_for(lambda: st.phase == Phase.FITTED, 90, "fit", srv)
    gui.random_target.value = True
    wait_for(lambda: st.targets is not None, 10, "a target", srv)
    # A smaller constant gain so the servo is still running when we stop it.
    gui.gain.value = "constant"
    gui.lam.value = 0.3
    gui.start.value = True
    wait_for(lambda: st.phase == Phase.SERVOING and st.log.iterations >= 2, 10, "servoing", srv)
    gui.stop.value = True
    wait_for(lambda: st.phase == Phase.FITTED, 5, "servo to stop", srv)
    assert "stopped by the user" in st.status

    # Reset to the other robot: a new scene, sliders for its joints, back to idle.
    gui.robot.value = "ur5"
    gui.reset.value = True
    wait_for(lambda: st.phase == Phase.IDLE and srv.lab.robot.name == "ur5", 20, "reset", srv)
    wait_for(lambda: len(gui.goal_sliders) == srv.lab.n_joints, 5, "goal sliders", srv)
    assert st.model is None and st.targets is None
    assert srv.loop_error is None


def test_upload_and_downloads(server: LabServer, tmp_path):
    import json

    from projkin import io as pio
    from projkin.sim.scene import make_scene
    from projkin.sim.trials import make_trials

    srv, gui, st = server, server.gui, server.lab.state
    trials = make_trials(make_scene("rx90"), span=0.5, n_positions=7, sigma=0.1, rng=np.random.default_rng(3))
    content = json.dumps(pio.trials_to_json(trials)).encode()
    from viser._gui_handles import GuiEvent, UploadedFile

    def upload(name: str, data: bytes) -> None:
        # What Viser does when a browser's upload completes: store the file, run the callbacks.
        gui.upload._impl.value = UploadedFile(name, data)
        for cb in gui.upload._impl.update_cb:
            cb(GuiEvent(client=None, client_id=None, target=gui.upload))

    upload("recorded.json", content)
    wait_for(lambda: st.phase == Phase.TRIALS_DONE and st.data_source == "recorded.json", 10, "upload", srv)
    gui.fit.value = True
    wait_for(lambda: st.phase == Phase.FITTED, 90, "fit of the uploaded data", srv)
    time.sleep(0.2)
    assert gui.random_target.disabled  # another rig's model cannot drive the simulated arm
    downloads = []
    srv.server.send_file_download = lambda name, data, **kw: downloads.append((name, data))
    gui.dl_model.value = True
    wait_for(lambda: downloads, 5, "a download", srv)
    name, data = downloads[0]
    assert name.endswith(".json")
    model = pio.model_from_json(json.loads(data))
    assert model.n_joints == 6

    upload("broken.json", b"{not json")
    wait_for(lambda: "broken.json" in st.status, 10, "an error naming the file", srv)
    assert srv.loop_error is None
