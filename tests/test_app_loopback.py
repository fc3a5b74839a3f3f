"""Loopback tests of the lab server: start it on a free port in-process, connect scripted
browsers (websocket clients that register as browsers do), press the buttons of each browser's
own lab, and follow its state machine; browsers drop and reconnect meanwhile, send values no
widget allows, and upload files too big to take."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

pytest.importorskip("viser")
pytest.importorskip("websockets.sync.client")

from fake_browser import FakeBrowser, upload
from helpers.lab import open_lab, rss_mb, wait_for

from app.lab_state import Phase
from app.server import LabServer


def test_each_browser_has_its_own_lab_to_converged(server: LabServer):
    srv = server
    a, sa = open_lab(srv, storage={})
    b, sb = open_lab(srv)
    gui, st = sa.gui, sa.lab.state
    assert sa.lab is not sb.lab and sa.gui is not sb.gui
    assert st.phase == Phase.IDLE
    assert gui.fit.disabled and gui.start.disabled and gui.random_target.disabled
    assert "Disabled" in gui.fit.hint  # a disabled button says why
    labels = {h.label for h in (gui.run_trials, gui.fit, gui.random_target, gui.start, gui.stop, gui.reset,
                                gui.back, gui.race)}
    assert labels == {"Run trial motions", "Fit model", "Random target", "Start servo", "Stop servo", "Reset",
                      "Back to start", "Race all methods"}

    a.click(gui.run_trials)  # a click, as the browser sends it
    wait_for(lambda: st.phase == Phase.TRIALS, 5, "trials to start", srv, sa.lab)
    status_b, version_b = sb.gui.status.content, sb.lab.state.version
    wait_for(lambda: st.phase == Phase.TRIALS_DONE, 60, "trials to finish", srv, sa.lab)
    # B's lab did not move while A's ran.
    assert sb.lab.state.phase == Phase.IDLE and sb.gui.status.content == status_b
    assert sb.lab.state.version == version_b and sb.gui.fit.disabled
    assert st.trials is not None and st.trials.n_samples == 6 * st.settings.n_steps
    wait_for(lambda: not gui.fit.disabled, 5, "Fit model to be enabled", srv, sa.lab)

    # A's browser drops and comes back (same localStorage): it finds its own lab again.
    lab_a = sa.lab
    a.close()
    wait_for(lambda: sa.gui is None, 10, "A's GUI to be released", srv)
    assert lab_a in [s.lab for s in srv.sessions()]  # kept for the grace period
    a, sa = open_lab(srv, storage=a.storage)
    assert sa.lab is lab_a and sa.lab.state.trials is not None
    gui, st = sa.gui, sa.lab.state

    a.click(gui.fit)
    wait_for(lambda: st.phase == Phase.FITTING, 5, "fit to start", srv, sa.lab)
    wait_for(lambda: st.phase == Phase.FITTED, 90, "fit to finish", srv, sa.lab)
    assert st.fit is not None and st.fit.residual_rms_px < 1.0
    wait_for(lambda: not gui.random_target.disabled, 5, "Random target to be enabled", srv, sa.lab)
    assert "| joint |" in gui.table.content

    a.click(gui.random_target)
    wait_for(lambda: st.targets is not None, 10, "a target", srv, sa.lab)
    assert st.targets.shape == (2, st.model.n_markers, 2) and np.isfinite(st.targets).all()
    wait_for(lambda: not gui.start.disabled, 5, "Start servo to be enabled", srv, sa.lab)

    a.set_value(gui.playback, "as fast as possible")
    wait_for(lambda: st.settings.playback == "as fast as possible", 5, "the playback speed", srv)
    a.click(gui.start)
    wait_for(lambda: st.phase in (Phase.SERVOING, Phase.CONVERGED), 5, "servo to start", srv, sa.lab)
    wait_for(lambda: st.phase != Phase.SERVOING, 60, "servo to stop", srv, sa.lab)
    assert st.phase == Phase.CONVERGED, st.status
    wait_for(lambda: gui.status.content.endswith("Converged"), 5, "status line", srv)
    assert st.log.iterations > 1 and st.log.error_px[-1] < st.log.error_px[0]
    assert sb.lab.state.phase == Phase.IDLE and sb.lab.state.model is None

    # Metric upgrade: runs beside the loop, then shows the recovered geometry beside the truth.
    wait_for(lambda: not gui.metric.disabled, 5, "Metric upgrade to be enabled", srv)
    a.click(gui.metric)
    wait_for(lambda: "Metric self-calibration" in gui.metric_md.content or "failed" in gui.metric_md.content, 60,
             "the metric report", srv)
    assert "failed" not in gui.metric_md.content and "true" in gui.metric_md.content.lower()
    wait_for(lambda: sa.scene.metric_axes_nodes is not None, 10, "the recovered axes", srv)
    scale, R, t = st.T_world_metric
    p_true, d_true = sa.lab.robot.joint_axes(st.q)
    p_rec, d_rec = st.metric.axes_at(st.q)
    d_rec = d_rec @ R.T
    assert np.all(np.abs(np.sum(d_rec * d_true, axis=1)) > np.cos(np.deg2rad(2.0)))
    assert srv.loop_error is None
    a.close(), b.close()


def test_out_of_range_values_are_refused_and_memory_stays_bounded(server: LabServer):
    srv = server
    a, sa = open_lab(srv)
    gui, st = sa.gui, sa.lab.state
    before = (st.settings.n_steps, st.settings.sigma_px, st.settings.span)
    # The process's growth, not its size: on a pytest worker the earlier test files' memory stays.
    rss_start = rss_mb()
    for handle, value in ((gui.steps, 1e6), (gui.sigma, float("nan")), (gui.sigma, -5.0), (gui.sigma, 1e9),
                          (gui.span, 100.0), (gui.seed, -1), (gui.lam, 0.0), (gui.method, "magic")):
        gui.refused = ""
        a.set_value(handle, value)
        wait_for(lambda: gui.refused, 5, f"{handle.label} = {value} to be refused", srv)
        assert handle.label in gui.refused and "refused" in gui.refused
        wait_for(lambda: handle.value != value, 5, "the widget to go back", srv)
    assert (st.settings.n_steps, st.settings.sigma_px, st.settings.span) == before
    wait_for(lambda: "refused" in gui.why.content, 5, "the message under the status", srv)
    # Reset still works (the seed −1 never reached the settings).
    a.click(gui.reset)
    wait_for(lambda: st.status.startswith("Ready"), 20, "reset", srv, sa.lab)

    # A 50 MB upload: refused by its size, with a message naming the file; no loop stall.
    big = b"[" + b"0," * (25 * 2**20) + b"0]"
    upload(a, gui.upload, "huge.json", big)
    wait_for(lambda: "huge.json" in gui.refused, 60, "the upload to be refused", srv, sa.lab)
    assert "upload limit" in gui.refused
    del big

    # The lab is still usable: the trial motions run with the positions it kept.
    a.click(gui.run_trials)
    wait_for(lambda: st.phase == Phase.TRIALS_DONE, 60, "trials", srv, sa.lab)
    assert st.trials.n_samples == 6 * before[0]
    grown = rss_mb() - rss_start
    assert grown < 300, f"server RSS grew {grown:.0f} MB over a refused 50 MB upload and a trial run"
    assert srv.loop_error is None
    a.close()


def test_stop_back_to_start_race_and_reset(server: LabServer):
    srv = server
    a, s = open_lab(srv)
    gui, st = s.gui, s.lab.state
    a.click(gui.start)  # out of order: reported, not fatal
    wait_for(lambda: "no model" in st.status, 5, "an error message", srv, s.lab)

    a.click(gui.run_trials)
    wait_for(lambda: st.phase == Phase.TRIALS_DONE, 60, "trials", srv, s.lab)
    a.click(gui.fit)
    wait_for(lambda: st.phase == Phase.FITTED, 90, "fit", srv, s.lab)
    a.click(gui.random_target)
    wait_for(lambda: st.targets is not None, 10, "a target", srv, s.lab)
    start_det = st.frame.detections.copy()
    # The plant's own rate: 10 periods per second of wall-clock time.
    a.set_value(gui.gain, "constant")
    a.set_value(gui.lam, 0.3)
    wait_for(lambda: st.settings.lam == 0.3, 5, "the gain", srv)
    t0 = time.perf_counter()
    a.click(gui.start)
    wait_for(lambda: st.phase == Phase.SERVOING and st.log.iterations >= 2, 10, "servoing", srv, s.lab)
    time.sleep(max(0.0, t0 + 2.0 - time.perf_counter()))
    n, elapsed = st.log.iterations, time.perf_counter() - t0
    # Never ahead of the plant's clock (a late period is caught up, never run early). A rate over
    # a short window can exceed 10 /s while a late period is caught up, so the count is checked
    # against the time since the start. How far behind a loaded machine falls is not checked here
    # (it depends on the load); the catching up is, on given clock times, in
    # test_app_parts.py::test_a_paced_servo_has_no_work_between_its_periods.
    assert 2 <= n <= 10.0 * elapsed + 2, f"{n} periods in {elapsed:.2f} s at 1× (plant: 10 Hz)"
    a.click(gui.stop)
    wait_for(lambda: st.phase == Phase.FITTED, 5, "servo to stop", srv, s.lab)
    assert "stopped by the user" in st.status

    a.click(gui.back)
    wait_for(lambda: st.status.startswith("Back at the start"), 5, "back to start", srv, s.lab)
    # Two noisy detections of the same image differ by σ√2 per coordinate: the RMS over the
    # markers is the images' match (a max over 2×M markers exceeds 0.5 px in ~3 % of draws).
    err = np.linalg.norm(st.frame.detections - start_det, axis=-1)
    assert np.sqrt(np.nanmean(err ** 2)) < 0.5, err

    a.set_value(gui.playback, "as fast as possible")
    a.set_value(gui.gain, "adaptive")
    wait_for(lambda: st.settings.gain == "adaptive", 5, "the gain", srv)
    a.click(gui.race)
    wait_for(lambda: st.status.endswith("Race done"), 90, "the race", srv, s.lab)
    assert list(st.race) == ["projkin (model)", "projkin (eq 25)", "calibrated IBVS", "Broyden UVS"]
    starts = [log.detections[0] for log in st.race.values()]
    for d in starts[1:]:  # every method started from the same place
        assert np.sqrt(np.nanmean(np.linalg.norm(d - starts[0], axis=-1) ** 2)) < 0.5
    wait_for(lambda: "Broyden UVS" in gui.race_md.content, 5, "the race table", srv)
    assert len(gui.plot_race.data) == 1 + 4 + 1  # x, four curves, the tolerance line

    # The timeline replays the last run: the arm goes to that period's configuration.
    log = st.log
    a.set_value(gui.timeline, 0)
    wait_for(lambda: st.view_index == 0, 5, "the replay", srv, s.lab)
    assert np.allclose(s.lab.shown_q(), log.q[0])

    # Reset to the other robot: a new scene, sliders for its joints, back to idle.
    a.set_value(gui.robot, "ur5")
    wait_for(lambda: gui.pending["robot"] == "ur5", 5, "the robot choice", srv)
    a.click(gui.reset)
    wait_for(lambda: st.phase == Phase.IDLE and s.lab.robot.name == "ur5", 20, "reset", srv, s.lab)
    wait_for(lambda: len(gui.goal_sliders) == s.lab.n_joints, 5, "goal sliders", srv)
    assert st.model is None and st.targets is None
    assert srv.loop_error is None
    a.close()


def test_upload_and_downloads(server: LabServer):
    from projkin import io as pio
    from projkin.sim.scene import make_scene
    from projkin.sim.trials import make_trials

    srv = server
    a, s = open_lab(srv)
    gui, st = s.gui, s.lab.state
    trials = make_trials(make_scene("rx90"), span=0.5, n_positions=7, sigma=0.1, rng=np.random.default_rng(3))
    content = json.dumps(pio.trials_to_json(trials)).encode()
    upload(a, gui.upload, "recorded.json", content)
    wait_for(lambda: st.phase == Phase.TRIALS_DONE and st.data_source == "recorded.json", 20, "upload", srv, s.lab)
    a.click(gui.fit)
    wait_for(lambda: st.phase == Phase.FITTED, 90, "fit of the uploaded data", srv, s.lab)
    # Made on another rig (the default one, not this lab's seed-0 rig): it says exactly why not.
    wait_for(lambda: gui.random_target.disabled and "recorded.json" in (gui.random_target.hint or ""), 5,
             "the reason on the disabled button", srv)
    assert "another rig" in gui.random_target.hint and "another rig" in st.status
    downloads = []
    s.api.send_file_download = lambda name, data, **kw: downloads.append((name, data))
    a.click(gui.dl_model)
    wait_for(lambda: downloads, 5, "a download", srv)
    name, data = downloads[0]
    assert name.endswith(".json")
    model = pio.model_from_json(json.loads(data))
    assert model.n_joints == 6

    upload(a, gui.upload, "broken.json", b"{not json")
    wait_for(lambda: "broken.json" in st.status, 10, "an error naming the file", srv, s.lab)
    assert srv.loop_error is None
    a.close()


def test_max_labs_and_presenter_mode():
    srv = LabServer(port=0, verbose=False, animate=0, rate_hz=60.0, max_labs=1).start()
    try:
        a, _ = open_lab(srv)
        b = FakeBrowser(srv.port)
        wait_for(lambda: srv.refused_clients == 1, 10, "the second browser to be turned away", srv)
        assert len(srv.sessions()) == 1
        a.close(), b.close()
    finally:
        srv.stop()

    srv = LabServer(port=0, verbose=False, animate=0, rate_hz=60.0, presenter=True).start()
    try:
        presenter, s = open_lab(srv)
        watcher, s2 = open_lab(srv)
        assert s is s2  # one lab, everyone sees it
        wait_for(lambda: srv.presenter_id is not None, 5, "a presenter", srv)
        st = s.lab.state
        refusals = []
        notify = s.lab.notify

        def counted(client_id, title, body):
            refusals.append(title)
            notify(client_id, title, body)

        s.lab.notify = counted
        watcher.click(s.gui.run_trials)
        watcher.set_value(s.gui.steps, 4)
        # Both were dropped before Viser applied them (a fixed sleep passed whether they had arrived
        # or not), and the watcher was told once (tests/test_app_access.py forges the rest).
        wait_for(lambda: srv.guard.dropped >= 2, 10, "the watcher's click and change to be dropped", srv)
        wait_for(lambda: refusals.count("Read-only") == 1, 10, "the watcher to be told", srv)
        assert st.phase == Phase.IDLE and st.settings.n_steps == 9 and s.gui.steps.value == 9  # read-only
        presenter.click(s.gui.run_trials)
        wait_for(lambda: st.phase == Phase.TRIALS, 5, "the presenter's click", srv, s.lab)
        presenter.close(), watcher.close()
    finally:
        srv.stop()
