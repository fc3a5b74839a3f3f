"""The lab's real camera (Setup ▸ Real camera, GitHub issue 28): GitHub issue 28's lens, principal
points off centre and sensor noise in every image (vignetting too on the realistic renderer);
while servoing, images motion-blurred over the end of each period, commands acting one period
late, and projkin's servo told the reading's and the images' times. Applied by Reset; off, the
lab is exactly as before. Flat images (tests/conftest.py) unless a test is about the realistic
renderer."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO
from helpers.gl import needs_gl
from helpers.lab import open_lab, wait_for

import app.lab.servo as servo_module
from app.headless import run_lab_script
from app.lab import Lab, blur_lag, camera_period, camera_summary, first_motion, periods_to
from app.lab_state import CommandKind, LabSettings, Phase, ServoLog
from app.lessons import REAL_CAMERA_LESSON, LessonLog, step_markdown
from projkin.control.servo import Servo
from projkin.sim.real_camera import RealCamera


def timed_servo(calls: list):
    """projkin's Servo, recording the times each step is given."""

    class TimedServo(Servo):
        def step(self, q, left, right, t=None, t_image=None):
            calls.append((t, t_image))
            return super().step(q, left, right, t=t, t_image=t_image)

    return TimedServo


def test_the_real_camera_is_a_checked_setting_that_reset_applies():
    lab = Lab(LabSettings(robot="rx90", seed=1))
    try:
        assert lab.camera is None and lab.report()["real_camera"] is False
        K = lab.scene.rig.K_left.copy()
        lab.push(CommandKind.RESET, replace(lab.state.settings, real_camera=True))
        lab.tick()
        assert isinstance(lab.camera, RealCamera) and lab.state.phase == Phase.IDLE
        # the same rig, both principal points moved by the camera's offset
        np.testing.assert_allclose(lab.scene.rig.K_left[:2, 2] - K[:2, 2], RealCamera().principal_offset)
        np.testing.assert_allclose(lab.scene.rig.K_left[:2, :2], K[:2, :2])
        report = lab.report()
        assert report["real_camera"] is True and report["camera"]["exposure"] == 0.3
        assert "exposed over the last 30 % of each period" in lab.camera_readout()
        lab.push(CommandKind.RESET, replace(lab.state.settings, real_camera=False))
        lab.tick()
        assert lab.camera is None and lab.camera_readout() == ""
        np.testing.assert_array_equal(lab.scene.rig.K_left, K)
    finally:
        lab.close()
    with pytest.raises(ValueError, match="real_camera"):
        LabSettings(real_camera="yes").check()


def test_the_toggle_waits_for_reset_in_the_browsers_lab(server):
    srv = server
    browser, session = open_lab(srv)
    try:
        gui, lab = session.gui, session.lab

        def wait(pred, what):
            wait_for(pred, 20, what, srv, lab)

        assert gui.real_camera.label == "Real camera" and gui.real_camera.value is False
        browser.set_value(gui.real_camera, True)
        wait(lambda: "*Reset* applies the new real camera setting (on)" in gui.why.content, "the Reset hint")
        assert lab.camera is None and lab.state.settings.real_camera is False  # not before Reset
        browser.click(gui.reset)
        wait(lambda: lab.camera is not None, "Reset to apply the real camera")
        wait(lambda: "Real camera" in gui.camera_md.content and "Real camera" in gui.camera_md_cameras.content,
             "the camera readout")
        assert "real camera" not in gui.why.content
    finally:
        browser.close()


def test_a_servo_through_the_real_camera_converges_late_and_blurred(monkeypatch):
    """Latency: the first command shows in the joint reading one period later than on the ideal
    plant. Blur: in the fastest period the detections lag the markers at the reading and sit at
    their mid-exposure images. The servo is told both times; the status and the readout say
    what the camera did; the lesson's answer quotes these measurements."""
    calls: list = []
    monkeypatch.setattr(servo_module, "Servo", timed_servo(calls))
    s = LabSettings(robot="rx90", seed=1, real_camera=True, gain="planned")
    lab = Lab(s)
    lessons = LessonLog()
    try:
        run_lab_script(lab)
        lessons.observe(lab)
        st, log = lab.state, lab.state.log
        assert log.converged and st.phase == Phase.CONVERGED, st.status
        assert log.iterations <= s.max_iterations and log.error_px[-1] < 0.5
        assert log.error_px[0] > 20.0  # a real motion
        reach = periods_to(log, 0.5)
        assert reach is not None and reach <= 30

        # latency: the command of period 1 has not acted by the reading of period 2; it has by period 3
        dt = s.dt
        assert np.abs(log.qdot[0]).max() > 0.1
        np.testing.assert_array_equal(log.q[1], log.q[0])
        np.testing.assert_allclose(log.q[2], np.clip(log.q[1] + log.qdot[0] * dt, lab.robot.q_lower,
                                                     lab.robot.q_upper), atol=1e-12)
        assert first_motion(log) == (1, 3)

        # the reading's time and the images' (mid-exposure, 0.15 period before it) every period
        assert len(calls) == log.iterations
        for k, (t, t_image) in enumerate(calls):
            assert t == pytest.approx(k * dt) and t_image == pytest.approx(k * dt - 0.5 * 0.3 * dt)

        # blur: the detections lag the markers at the reading by ~0.15 of the period's image motion
        lag = blur_lag(lab, log)
        assert lag is not None and lag["speed_px"] > 15.0
        assert lag["from_reading_px"] > 0.08 * lag["speed_px"]
        assert lag["from_mid_exposure_px"] < 0.3 * lag["from_reading_px"]

        # what the camera did: per period in the log, in the report, the readout and the CSV
        assert len(log.lost) == len(log.bridged) == len(log.image_speed_px) == log.iterations
        report = lab.report()
        assert report["real_camera"] is True
        assert report["servo"]["periods_to_px"]["0.5"] == reach
        assert report["servo"]["camera"] == camera_summary(log)
        assert f"Period {log.iterations}: " in lab.camera_readout()
        assert log.to_csv().splitlines()[0].endswith("reason,markers_lost,bridged,image_speed_px")

        # the lesson's answer: this run's numbers
        text = step_markdown(REAL_CAMERA_LESSON, 2, True, lab, lessons)
        assert f"Real camera: {reach} periods to 0.5 px" in text
        assert "(period 1) shows in the joint reading of period 3, 1 period later" in text
        assert f"the markers moved {lag['speed_px']:.0f} px" in text
        assert f"{lag['from_reading_px']:.1f} px from where the markers were at the joint reading" in text
        fit = step_markdown(REAL_CAMERA_LESSON, 1, True, lab, lessons)
        assert f"residual {st.fit.residual_rms_px:.3f} px" in fit
        assert ("kept a lens model" in fit) == st.fit.lens

        # while servoing the status says what the camera did this period
        lab.push(CommandKind.BACK_TO_START)
        lab.push(CommandKind.START_SERVO)
        lab.tick()
        lab.tick()
        assert re.search(r"; camera: \d+ markers? lost, \d+ bridged", st.status), st.status
    finally:
        lab.close()


def test_the_camera_readout_says_what_the_camera_did():
    log = ServoLog(real_camera=True)
    log.lost, log.bridged, log.image_speed_px = [0, 2, 1], [0, 2, 0], [np.inf, np.inf, 18.2]
    assert camera_period(log, 0) == "0 markers lost, 0 bridged"
    assert camera_period(log, 2) == ("1 marker lost, 0 bridged, image speed limited to 18 px per period "
                                     "(markers lost at speed)")
    assert camera_summary(log) == {"markers_lost": 3, "periods_with_losses": 2, "bridged": 2,
                                   "image_speed_px": 18.2, "image_speed_first_period": 3}
    log.lost = log.bridged = []
    log.image_speed_px = []
    assert camera_summary(log)["image_speed_px"] is None


def test_without_the_real_camera_the_lab_is_as_before(monkeypatch):
    """The ideal cameras and plant: sharp images at the reading, each command acting in its own
    period, the servo given no times; the numbers of the lab before the real camera existed
    (rx90, seed 1, flat images, the `python -m app --headless --robot rx90 --seed 1` run:
    measured at 13d98a6 and with this lab's code at the same projkin; a change of projkin's
    servo moves them)."""
    calls: list = []
    monkeypatch.setattr(servo_module, "Servo", timed_servo(calls))
    lab = Lab(LabSettings(robot="rx90", seed=1, gain="adaptive"))  # the lab's gain then (planned now)
    try:
        run_lab_script(lab)
        log = lab.state.log
        assert lab.camera is None and not log.real_camera
        assert log.converged and (log.iterations, periods_to(log, 0.5)) == (29, 19)
        assert set(calls) == {(None, None)}
        np.testing.assert_allclose(log.q[1], np.clip(log.q[0] + log.qdot[0] * lab.state.settings.dt,
                                                     lab.robot.q_lower, lab.robot.q_upper), atol=1e-12)
        assert "markers_lost" not in log.to_csv().splitlines()[0]
        assert "camera:" not in lab.state.status and lab.camera_readout() == ""
        assert lab.report()["real_camera"] is False and lab.report()["camera"] is None
    finally:
        lab.close()


@pytest.mark.slow
def test_headless_real_camera_flag_records_it_in_the_report(tmp_path: Path):
    out = tmp_path / "rc"
    proc = subprocess.run(
        [sys.executable, "-m", "app", "--headless", "--out", str(out), "--robot", "rx90", "--seed", "1",
         "--renderer", "flat", "--real-camera"],
        cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    assert "real camera: image speed" in proc.stdout and "to 0.5 px" in proc.stdout
    report = json.loads((out / "report.json").read_text())
    servo = report["servo"]
    assert report["real_camera"] is True and report["camera"]["latency_periods"] == 1
    assert servo["converged"] is True and servo["final_error_px"] < 0.5
    assert 1 <= servo["periods_to_px"]["0.5"] <= servo["iterations"] <= 300
    assert set(servo["camera"]) >= {"markers_lost", "bridged", "image_speed_px"}


def test_the_worker_processes_draw_the_blurred_images_and_step_with_the_times():
    """A browser lab's flat images and servo step run in its worker process: the real camera's
    blurred, distorted images there are the ones the lab draws itself, and the servo is given
    the times there too."""
    from app.lab_worker import RemoteController, WorkerPool

    pool = WorkerPool(1).start()
    here = Lab(LabSettings(robot="rx90", seed=1, real_camera=True, gain="planned"))
    there = Lab(LabSettings(robot="rx90", seed=1, real_camera=True, gain="planned"))
    there.worker = pool.lab()
    try:
        q0 = here.robot.q_reference
        qs = q0 + np.linspace(0.0, 0.015, 6)[:, None] * np.ones(here.n_joints)
        a, b = here.capture(qs[-1], exposure=qs), there.capture(qs[-1], exposure=qs)
        assert np.isfinite(a.detections).all() and np.abs(b.detections - a.detections).max() < 0.5
        end = here.true_images(qs[-1], lens=True)
        assert np.median(np.linalg.norm(a.detections - end, axis=-1)) > 1.0  # blurred: behind the end
        run_lab_script(there)
        assert isinstance(there.servo.controller, RemoteController)
        log = there.state.log
        assert log.converged and log.error_px[-1] < 0.5, there.state.status
        assert first_motion(log) == (1, 3)
    finally:
        here.close()
        there.close()
        pool.shutdown()


def far_goal(lab: Lab, tries: int = 3000) -> np.ndarray:
    """The trial region's goal whose markers are farthest (in the images) from where they are now."""
    lo, hi = lab.target_region(1.0)
    now = lab.true_images(lab.state.q)
    rng = np.random.default_rng(5)
    best, far = None, 0.0
    for _ in range(tries):
        q = rng.uniform(lo, hi)
        if lab.refusal(q, margin=40.0) is None:
            d = float(np.nanmean(np.linalg.norm(lab.true_images(q) - now, axis=-1)))
            if d > far:
                best, far = q, d
    assert far > 250.0, far
    return best


@pytest.mark.slow
@needs_gl
def test_realistic_images_through_the_lens_and_markers_lost_at_speed(monkeypatch):
    """The realistic renderer with the real camera's lens, noise and vignetting: the detections
    are the lens's images of the markers and the trial images make calibrate keep a lens model.
    Servoing to a far goal at full speed, the blurred discs are lost: the lab counts them, the
    servo bridges them and learns an image-speed limit, and the status says so; it converges."""
    from app.headless import run_until

    monkeypatch.setattr(Lab, "renderer_kind", "realistic")
    lab = Lab(LabSettings(robot="rx90", seed=1, real_camera=True, gain="planned"))
    try:
        assert lab.renderer.name == "realistic"
        assert (lab.renderer.effects.k1, lab.renderer.effects.vignetting) == (-0.15, 0.25)
        q = lab.robot.q_reference
        err = np.linalg.norm(lab.capture(q).detections - lab.true_images(q, lens=True), axis=-1)
        assert np.isfinite(err).all() and np.median(err) < 0.15, err
        lab.push(CommandKind.RUN_TRIALS)
        run_until(lab, {Phase.TRIALS}, 300, "trials")
        lab.push(CommandKind.FIT)
        run_until(lab, {Phase.FITTING}, 300, "fit")
        assert lab.state.fit.lens, lab.state.fit.warnings
        lab.push(CommandKind.TARGET_FROM_GOAL, far_goal(lab))
        lab.push(CommandKind.START_SERVO)
        statuses = []
        lab.tick()
        while lab.state.phase == Phase.SERVOING:
            statuses.append(lab.state.status)
            lab.tick()
        log = lab.state.log
        assert log.converged and log.error_px[-1] < 0.5, lab.state.status
        assert first_motion(log) == (1, 3)
        run = camera_summary(log)
        assert run["markers_lost"] > 0 and run["bridged"] > 0 and run["image_speed_px"] is not None, run
        assert any(re.search(r"\d+ bridged, image speed limited to \d+ px per period \(markers lost at speed\)", s)
                   for s in statuses), statuses
        lag = blur_lag(lab, log)
        assert lag is not None and lag["from_mid_exposure_px"] < lag["from_reading_px"]
    finally:
        lab.close()


def test_flat_images_are_drawn_through_the_lens():
    """The flat renderer draws pinhole images; with the real camera its markers are moved to
    where the lens images them, so a lab that falls back to flat images keeps its lens."""
    lab = Lab(LabSettings(robot="rx90", seed=1, real_camera=True))
    try:
        lo, hi = lab.target_region(1.0)
        rng = np.random.default_rng(3)
        qs = [q for q in rng.uniform(lo, hi, (300, lab.n_joints)) if lab.refusal(q) is None]
        shift = [np.nanmedian(np.linalg.norm(lab.true_images(q, lens=True) - lab.true_images(q), axis=-1)) for q in qs]
        q = qs[int(np.argmax(shift))]  # markers far from the principal point: the lens shows
        det = lab.capture(q).detections
        to_lens = np.linalg.norm(det - lab.true_images(q, lens=True), axis=-1)
        to_pinhole = np.linalg.norm(det - lab.true_images(q), axis=-1)
        assert np.isfinite(to_lens).all() and np.median(to_lens) < 0.5, to_lens
        assert np.median(to_pinhole) > 2.0, to_pinhole
    finally:
        lab.close()
