"""The lab's parts without a server: renderer, detector on rendered images, trial planner,
projective-to-world alignment, overlays."""

from __future__ import annotations

import time

import numpy as np
import pytest

from app.align import align_projective_to_world, apply_h, line_segment
from app.lab_state import LabSettings
from app.planner import fixed_plan, plan_trials
from app.render import (
    CameraView,
    Overlay,
    RenderConfig,
    compose,
    epipolar_lines,
    fundamental_from_cameras,
    plot_convergence,
    render_view,
    roi_around,
)
from projkin.vision.blobs import detect_markers


def camera(f=1000.0, size=(640, 480)):
    K = np.array([[f, 0, (size[0] - 1) / 2], [0, f, (size[1] - 1) / 2], [0, 0, 1.0]])
    return CameraView(K, np.eye(4), size)


def test_markers_render_with_perspective_size_and_are_detected_sub_pixel():
    view = camera()
    X = np.array([[0.01, 0.02, 1.0], [-0.1, 0.05, 2.0], [0.2, -0.1, 1.5]])
    img = render_view(view, X, config=RenderConfig(sensor_noise=0.0), rng=np.random.default_rng(0))
    uv, z = view.project(X)
    found = detect_markers(img, uv + 1.0)
    assert np.abs(found - uv).max() < 0.05
    # Radius f R / z: the marker twice as far has a quarter of the bright pixels.
    def area(p):
        u, v = np.round(p).astype(int)
        return (img[v - 20 : v + 21, u - 20 : u + 21] > 128).sum()
    assert area(uv[1]) < 0.4 * area(uv[0])


def test_noise_jitter_is_the_measurement_noise():
    view = camera()
    X = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 0.1, 1.0]])
    uv, _ = view.project(X)
    rng = np.random.default_rng(1)
    errs = [detect_markers(render_view(view, X, jitter_px=0.5, rng=rng), uv) - uv for _ in range(30)]
    sd = np.std(np.concatenate(errs))
    assert 0.35 < sd < 0.7


def test_arm_silhouette_stays_below_the_detector_threshold():
    view = camera()
    arm = np.array([[-0.3, 0.2, 1.2], [0.3, 0.2, 1.2]])
    img = render_view(view, np.array([[0.0, 0.0, 1.0]]), arm_points_world=arm, rng=np.random.default_rng(0))
    assert img.max() > 200
    u, v = view.project(arm)[0].mean(axis=0).round().astype(int)
    assert 30 < img[v, u] < 110


def test_planner_widens_within_limits_and_visibility():
    ref = np.zeros(3)
    lo, hi = np.array([-1.0, -0.2, -3.0]), np.array([1.0, 3.0, 3.0])
    feasible = lambda q: abs(q[2]) < 0.3  # joint 3 loses a marker beyond ±0.3 rad
    plan = plan_trials(ref, lo, hi, feasible, max_span=1.0, n_steps=5, limit_margin=0.05)
    assert plan.intervals[0] == pytest.approx([-0.5, 0.5], abs=0.021)
    assert plan.intervals[1, 0] >= -0.15 - 1e-9 and plan.spans[1] == pytest.approx(1.0, abs=0.021)
    assert plan.spans[2] < 0.61 and plan.limited_by[2] == "visibility"
    assert all(feasible(q) for _, q in plan.samples())
    assert len(plan.samples()) == 15
    with pytest.raises(ValueError, match="reference"):
        plan_trials(ref, lo, hi, lambda q: False)


def test_fixed_plan_is_shifted_not_shrunk_at_a_limit():
    plan = fixed_plan(np.array([0.9]), np.array([-1.0]), np.array([1.0]), span=0.6, n_steps=4)
    assert plan.spans[0] == pytest.approx(0.6)
    assert 0.9 + plan.intervals[0, 1] <= 0.95 + 1e-12


def test_alignment_recovers_a_projective_frame():
    rng = np.random.default_rng(2)
    X_world = rng.uniform(-0.5, 0.5, (60, 3)) + [0.5, 0.0, 0.8]
    G = rng.normal(size=(4, 4))
    X_proj = np.c_[X_world, np.ones(60)] @ np.linalg.inv(G).T * rng.uniform(0.3, 3, (60, 1))
    H = align_projective_to_world(X_proj, X_world)
    assert np.abs(apply_h(H, X_proj) - X_world).max() < 1e-8
    # A line through two world points, handed over as projective points, comes back on them.
    a, b = X_world[0], X_world[1]
    line = np.c_[np.stack([a, b]), np.ones(2)] @ np.linalg.inv(G).T
    seg = line_segment(H, line, near=a, half_length=0.1)
    d = (b - a) / np.linalg.norm(b - a)
    assert np.allclose(seg.mean(axis=0), a, atol=1e-8)
    assert abs(abs(np.dot((seg[1] - seg[0]) / 0.2, d)) - 1) < 1e-8
    with pytest.raises(ValueError):
        align_projective_to_world(X_proj[:3], X_world[:3])


def test_epipolar_line_passes_through_the_correspondence():
    rng = np.random.default_rng(3)
    K = np.array([[900.0, 0, 320], [0, 900, 240], [0, 0, 1]])
    R = np.array([[np.cos(0.2), 0, np.sin(0.2)], [0, 1, 0], [-np.sin(0.2), 0, np.cos(0.2)]])
    P_left = K @ np.c_[np.eye(3), np.zeros(3)]
    P_right = K @ np.c_[R, [-0.3, 0.0, 0.05]]
    F = fundamental_from_cameras(P_left, P_right)
    X = np.r_[rng.uniform(-0.3, 0.3, 2), 2.0, 1.0]
    xl, xr = P_left @ X, P_right @ X
    xl, xr = xl[:2] / xl[2], xr[:2] / xr[2]
    in_right, in_left = epipolar_lines(F, xl, xr)
    assert abs(in_right @ np.r_[xr, 1]) < 1e-6 and abs(in_left @ np.r_[xl, 1]) < 1e-6
    assert epipolar_lines(F, np.array([np.nan, 1.0]), None) == (None, None)


def test_compose_and_plot_sizes():
    img = np.zeros((480, 640), np.uint8)
    pts = np.array([[100.0, 100.0], [300.0, 200.0]])
    ov = Overlay(detections=pts, predictions=pts + 1, targets=pts + 5, trails=[np.stack([pts, pts + 3])],
                 circles=[pts], epipolar=np.array([0.0, 1.0, -150.0]), selected=0, caption="left")
    out = compose(img, ov, scale=0.5)
    assert out.shape == (240, 320, 3) and out.max() > 0
    roi = roi_around(pts, (640, 480))
    zoomed = compose(img, ov, scale=0.5, roi=roi)
    assert zoomed.shape == (240, 320, 3)
    assert plot_convergence(np.geomspace(100, 0.1, 20)).shape == (400, 640, 3)
    assert plot_convergence(np.array([])).shape == (400, 640, 3)


def test_settings_are_checked():
    with pytest.raises(ValueError, match="robot"):
        LabSettings(robot="puma").check()
    with pytest.raises(ValueError, match="gain"):
        LabSettings(gain="fast").check()
    with pytest.raises(ValueError, match="span"):
        LabSettings(span=10.0).check()


@pytest.mark.parametrize("size", [(1280, 800), (1600, 1000), (1920, 1080)])
def test_framed_view_shows_arm_cameras_and_plate_clear_of_the_panels(size):
    from app.lab import Lab
    from app.scene import framed_camera_pose, scene_points

    lab = Lab()
    try:
        W, H = size
        canvas_w, controls, fov = W - 440, 400, 1.309  # Viser's default vertical field of view
        P, L = framed_camera_pose(lab, fov_rad=fov, width_px=canvas_w, height_px=H, right_px=controls)
        f = (L - P) / np.linalg.norm(L - P)
        r = np.cross(f, [0.0, 0.0, 1.0])
        r /= np.linalg.norm(r)
        u = np.cross(r, f)
        X = scene_points(lab) - P
        z = X @ f
        assert (z > 0).all()  # everything in front of the viewer
        fpx = 0.5 * H / np.tan(fov / 2)
        uu, vv = canvas_w / 2 + fpx * (X @ r) / z, H / 2 - fpx * (X @ u) / z
        assert uu.min() >= 0 and uu.max() <= canvas_w - controls  # clear of the control panel
        assert vv.min() >= 0 and vv.max() <= H
        assert uu.max() - uu.min() > 0.5 * (canvas_w - controls)  # and not lost in a corner
    finally:
        lab.close()
    with pytest.raises(ValueError, match="viewport"):
        framed_camera_pose(lab, fov_rad=0.0, width_px=100, height_px=100)


def test_uploaded_trials_lead_on_only_when_recorded_on_this_rig():
    """Trials downloaded from a lab lead on in a lab with the same robot and seed (checked on
    the data: the rig's cameras see the markers where the file has them); another seed's lab
    says exactly why not."""
    from app.headless import run_until
    from app.lab import Lab
    from app.lab_state import CommandKind, LabSettings, Phase

    src = Lab(LabSettings(n_steps=3, n_held_out=0))
    same, other = Lab(LabSettings(n_steps=3)), Lab(LabSettings(seed=1))
    try:
        src.push(CommandKind.RUN_TRIALS)
        run_until(src, {Phase.TRIALS}, 120, "trials")
        data = src.trials_json()
        for lab in (same, other):
            lab.push(CommandKind.LOAD_TRIALS, ("mine.json", data))
            t0 = time.perf_counter()
            lab.tick()
            while lab.uploading and time.perf_counter() - t0 < 30:
                time.sleep(0.02)
                lab.tick()
            assert lab.state.phase == Phase.TRIALS_DONE, lab.state.status
        assert same.on_this_rig and same.upload_mismatch == ""
        assert "recorded on this rig" in same.state.status
        assert not other.on_this_rig and "another rig" in other.upload_mismatch
        assert "mine.json" in other.upload_mismatch and "Fit and download only" in other.state.status
        # Uploads over the size limit are refused before anything is parsed.
        other.push(CommandKind.LOAD_TRIALS, ("big.json", b" " * (21 * 2**20)))
        other.tick()
        assert "big.json" in other.state.status and "upload limit" in other.state.status
    finally:
        for lab in (src, same, other):
            lab.close()


def test_a_refused_upload_after_a_good_one_leaves_the_good_data_in_charge():
    """Good trials uploaded, then a malformed file (refused): the good data still lead on — Fit
    model fits them and Random target is allowed (before: "… is still being read and checked"
    blocked both until new trial motions were run)."""
    from app.headless import run_until
    from app.lab import Lab
    from app.lab.preconditions import why_not
    from app.lab_state import CommandKind, LabSettings, Phase

    src = Lab(LabSettings(n_held_out=0), animate=0, renderer="flat")
    lab = Lab(LabSettings(n_held_out=0), animate=0, renderer="flat")

    def upload(name, content):
        lab.push(CommandKind.LOAD_TRIALS, (name, content))
        t0 = time.perf_counter()
        lab.tick()
        while lab.uploading and time.perf_counter() - t0 < 30:
            time.sleep(0.02)
            lab.tick()

    try:
        src.push(CommandKind.RUN_TRIALS)
        run_until(src, {Phase.TRIALS}, 120, "trials")
        upload("good.json", src.trials_json())
        assert lab.on_this_rig and lab.state.data_source == "good.json", lab.state.status
        upload("broken.json", b"{not json")
        assert "broken.json" in lab.state.status and lab.state.data_source == "good.json"
        assert lab.on_this_rig and lab.upload_mismatch == "", lab.upload_mismatch
        lab.push(CommandKind.FIT)
        run_until(lab, {Phase.FITTING}, 120, "fit")
        assert lab.state.model is not None and "still being read" not in lab.state.status, lab.state.status
        assert why_not(lab, CommandKind.RANDOM_TARGET) == ""
    finally:
        src.close()
        lab.close()


def test_the_labs_gain_is_the_librarys_and_the_first_race_shows_the_readmes_claim():
    """The lab's gain default is ServoConfig's (planned), and a race at the defaults shows what the
    README and docs/benchmarks/index.md say: projkin ~4 periods to 0.5 px, calibrated IBVS ~16,
    Broyden ~26 (before: the lab's adaptive gain, projkin 19, IBVS 17, Broyden 30). With the
    adaptive gain the two projkin laws coincide, and the race's note says so."""
    from app.headless import run_until
    from app.lab import Lab
    from app.lab.race import race_note, race_rows
    from app.lab_state import GAIN_MODES, CommandKind, LabSettings, Phase
    from projkin.control.config import ServoConfig

    assert LabSettings().gain == ServoConfig().gain == "planned" == GAIN_MODES[0]

    def race(gain):
        lab = Lab(LabSettings(seed=0) if gain is None else LabSettings(seed=0, gain=gain), animate=0, renderer="flat")
        try:
            for kind, busy in ((CommandKind.RUN_TRIALS, {Phase.TRIALS}), (CommandKind.FIT, {Phase.FITTING})):
                lab.push(kind)
                run_until(lab, busy, 120, kind.value)
            lab.push(CommandKind.RANDOM_TARGET)
            lab.tick()
            lab.push(CommandKind.RACE)
            run_until(lab, {Phase.SERVOING}, 300, "race")
            periods = {r["method"]: r["periods_to_px"]["0.5"] for r in race_rows(lab.state.race)}
            return periods, race_note(lab.state.race, lab.state.settings.gain)
        finally:
            lab.close()

    periods, note = race(None)
    assert periods["projkin (model)"] <= 6, periods
    assert periods["calibrated IBVS"] >= 2 * periods["projkin (model)"], periods
    assert periods["Broyden UVS"] >= 2 * periods["projkin (model)"], periods
    assert "planned" in note and "coincide" not in note and "lie on each other" not in note
    assert "Gain mode (adaptive, constant)" in note
    _periods, note = race("adaptive")
    assert "lie on each other" in note and "dashed" in note, note


def test_fit_pool_queues_and_says_how_many_fits_are_ahead():
    import threading

    from app.fit_pool import FitPool

    pool = FitPool(1)
    gate = threading.Event()
    try:
        first = pool.submit(gate.wait, 10)
        second = pool.submit(lambda: 2)
        third = pool.submit(lambda: 3)
        t0 = time.perf_counter()
        while pool.ahead(first) is not None and time.perf_counter() - t0 < 5:
            time.sleep(0.01)
        assert pool.ahead(first) is None  # running
        assert pool.ahead(second) == 1 and pool.ahead(third) == 2
        gate.set()
        assert third.result(timeout=5) == 3 and pool.queued == 0
    finally:
        gate.set()
        pool.shutdown()
    with pytest.raises(ValueError, match="workers"):
        FitPool(0)


def test_paced_servo_runs_at_the_plants_rate_times_the_playback_speed():
    from app.lab import playback_factor

    assert playback_factor("1× (real time)") == 1.0 and playback_factor("0.1×") == 0.1
    assert playback_factor("10×") == 10.0 and playback_factor("as fast as possible") is None
    with pytest.raises(ValueError, match="playback"):
        playback_factor("warp")


def test_settings_check_names_the_field_and_its_limits():
    from app.lab_state import LIMITS, LabSettings

    for kwargs, match in (({"n_steps": 10**6}, "Positions per motion"), ({"sigma_px": float("nan")}, "finite"),
                          ({"seed": -1}, "Seed"), ({"span": 100.0}, r"\[0.2, 2\]"), ({"n_steps": 4.5}, "whole"),
                          ({"lam": "fast"}, "number"), ({"playback": "warp"}, "playback")):
        with pytest.raises(ValueError, match=match):
            LabSettings(**kwargs).check()
    s = LabSettings()
    for name, (lo, hi) in LIMITS.items():  # the limits themselves are allowed
        LabSettings(**{name: lo}).check()
        LabSettings(**{name: hi}).check()
    assert s.check() is s


def test_lessons_reveal_answers_measured_in_the_lab():
    from app.lab import Lab
    from app.lab_state import FitSummary, ServoLog
    from app.lessons import LESSONS, LessonLog, step_markdown

    lab = Lab()
    log = LessonLog()
    try:
        assert len(LESSONS) == 3 and all(len(l.steps) >= 2 for l in LESSONS)
        b = LESSONS[1]
        assert "Not measured yet" in step_markdown(b, 0, True, lab, log)
        assert "Answer" not in step_markdown(b, 0, False, lab, log)  # hidden until revealed

        def fit(sigma, free, fixed):
            lab.state.settings.sigma_px = sigma
            lab.state.fit = FitSummary(free, 0.2, [(j, 9, fixed, free) for j in range(6)], 0, [], 1.0, True)
            assert log.observe(lab)

        fit(0.1, 0.14, 0.30)
        text = step_markdown(b, 0, True, lab, log)
        assert "σ√2 = 0.141 px" in text and "free residual 0.140 px" in text and "fixed 0.300 px" in text
        assert "0.140 px (markers re-estimated, step 3, eq 28) — at the floor" in text
        assert "0.300 px (markers held at their first estimate, eq 26–27) — above the floor" in text
        fit(0.5, 0.70, 1.2)
        assert "ratio 5.0" in step_markdown(b, 1, True, lab, log)
        assert "follows the noise" in step_markdown(b, 1, True, lab, log)
        assert "joint 1: 1.20 px" in step_markdown(LESSONS[0], 1, True, lab, log)  # joints from 1
        fit(0.5, 0.14, 0.3)  # a residual that did not follow σ is not said to
        assert "does not follow σ" in step_markdown(b, 1, True, lab, log)
        assert "below the floor" in step_markdown(b, 0, True, lab, log)

        def race(gain, periods):
            lab.state.settings.gain = gain
            lab.state.race = {}
            for m, p in periods.items():
                lg = ServoLog(method=m)
                lg.error_px = [100.0] * (p - 1) + [0.4]  # reaches 0.5 px at period p
                lg.q = [np.zeros(6)] * p
                lab.state.race[m] = lg
            lab.state.status = "… Race done"
            assert log.observe(lab)

        c = LESSONS[2]
        race("constant", {"projkin (model)": 40, "Broyden UVS": 60})
        assert "projkin (model): 40 periods" in step_markdown(c, 0, True, lab, log)
        race("adaptive", {"projkin (model)": 12, "Broyden UVS": 30})
        assert "40 → 12 periods" in step_markdown(c, 1, True, lab, log)
        assert not log.observe(lab)  # nothing new
    finally:
        lab.close()


def test_lab_targets_pass_the_servos_visibility_check_and_refusals_say_why():
    """Goal sliders and random targets are checked by the servo's own code (`target_refusal`):
    a goal whose markers leave an image is refused naming the marker and camera, as `Servo`
    would; random goals keep every marker the lab's margin inside both images."""
    from types import SimpleNamespace

    from helpers.models import true_model

    from app.lab import VISIBILITY_MARGIN_PX, Lab
    from projkin.control.servo import Servo

    lab = Lab(LabSettings())
    try:
        q_out = lab.robot.q_reference + np.array([-1.25, -1.25, -1.0, 0.0, 0.0, 0.0])
        uv = lab.scene.rig.project(lab.scene.markers_world(q_out), margin=-np.inf)
        with pytest.raises(ValueError) as by_servo:
            Servo(true_model(lab.scene), uv[0], uv[1])
        with pytest.raises(ValueError, match=r"target refused: target_right: marker 0 .* outside the 1024x768") as by_lab:
            lab.set_target(q_out)
        assert str(by_servo.value).split(" is outside")[0] in str(by_lab.value)
        assert lab.state.targets is None and lab.state.goal_q is None
        w, h = lab.scene.rig.image_size
        for _ in range(3):
            q = lab.random_goal()
            uv = lab.scene.rig.project(lab.scene.markers_world(q))
            assert np.isfinite(uv).all()
            assert uv.min() >= VISIBILITY_MARGIN_PX - 0.5
            assert (uv[..., 0] <= w - 1 - VISIBILITY_MARGIN_PX + 0.5).all()
            assert (uv[..., 1] <= h - 1 - VISIBILITY_MARGIN_PX + 0.5).all()
        lab.set_target(q)
        assert lab.state.targets is not None and np.allclose(lab.state.goal_q, q)
        # No goal in the box passes: the failure counts the reasons.
        lab.state.plan = SimpleNamespace(reference_q=q_out, intervals=np.zeros((lab.n_joints, 2)))
        with pytest.raises(ValueError, match=r"in 5 tries \(5× a marker outside the right image\)"):
            lab.random_goal(max_tries=5)
    finally:
        lab.close()


def test_render_policy_steps_down_to_smaller_then_flat_and_back_up():
    from app.render_policy import LEVELS, RenderPolicy

    p = RenderPolicy(budget_s=0.1, window=3, hold_s=2.0)
    t = 0.0

    def feed(seconds, n):
        """Pairs of ``seconds`` every 0.1 s, ``n`` of them or up to the first change of level."""
        nonlocal t
        for _ in range(n):
            t += 0.1
            note = p.observe(seconds, t)
            if note:
                return [note]
        return []

    assert feed(0.05, 10) == [] and p.name == LEVELS[0] and p.notice == ""  # within the budget
    notes = feed(0.4, 3)  # crowded: full-size pairs take 4x the budget
    assert p.name == "realistic, smaller" and "half size" in notes[0] and "0.40 s" in notes[0]
    feed(0.2, 3)  # smaller pairs (measured: 2x cheaper) still over the budget
    assert p.name == "flat" and "flat images" in p.notice
    assert feed(0.02, 60) == [] and p.name == "flat"  # 10x cheaper: smaller would take 0.2 s
    notes = feed(0.002, 60)  # the load drops: smaller pairs would take 0.02 s
    assert p.name == "realistic, smaller" and "room again" in notes[0]
    feed(0.01, 60)  # full pairs would take 0.02 s
    assert p.name == "realistic" and p.notice == ""
    with pytest.raises(ValueError, match="budget_s"):
        RenderPolicy(budget_s=0.0)


def test_lab_renders_smaller_then_flat_images_under_load_with_a_notice(monkeypatch):
    """A fake realistic renderer whose pairs cost load × pixels on a fake clock: a crowded server
    (load up) steps the lab down to half-size images, then flat, with a notice in its status;
    a quiet one (load down) brings realistic images back."""
    import app.lab.camera as camera_module
    from app.lab import Lab

    clock = {"t": 0.0, "load": 1.0}

    class Clock:
        @staticmethod
        def perf_counter():
            return clock["t"]

    class SlowRealistic:
        name = "realistic"

        def render(self, q, view, with_depth=False):
            W, H = view.image_size
            clock["t"] += clock["load"] * 1e-7 * W * H  # 0.08 s per full-size image at load 1
            img = render_view(view, np.zeros((0, 3)), rng=np.random.default_rng(0))
            return img, None

        def close(self):
            pass

    flat = camera_module.render_view

    def timed_flat(*args, **kwargs):
        clock["t"] += clock["load"] * 2e-3
        return flat(*args, **kwargs)

    monkeypatch.setattr(camera_module, "time", Clock)
    monkeypatch.setattr(camera_module, "render_view", timed_flat)
    lab = Lab(LabSettings(robot="rx90", seed=1))
    try:
        lab.renderer = SlowRealistic()
        lab.render_budget_s = 0.5
        q = lab.robot.q_reference
        seen = []
        for load in (1.0, 5.0, 20.0, 20.0, 1.0, 1.0, 1.0):
            clock["load"] = load
            for _ in range(40):
                clock["t"] += 0.1  # one servo period between captures
                frame = lab.capture(q)
                assert frame.images.shape == (2, lab.image_size[1], lab.image_size[0])
                if not seen or seen[-1][0] != lab.render_level:
                    seen.append((lab.render_level, lab.render_notice))
        levels = [s[0] for s in seen]
        assert levels == ["realistic", "realistic, smaller", "flat", "realistic, smaller", "realistic"], seen
        assert seen[-1][1] == ""
        assert "half size" in seen[1][1] and "flat images" in seen[2][1]
        bodies = [body for _, title, body in lab.pop_notices() if title == "Camera images"]
        assert any("half size" in b for b in bodies) and any("room again" in b for b in bodies)
    finally:
        lab.close()


def test_a_paced_servo_has_no_work_between_its_periods():
    """The loop skips a lab servoing at 1× until its next period is due (no CPU in between),
    and a loop that fell behind shows every period rather than running a burst of them."""
    from dataclasses import replace

    from app.lab import MAX_LAG_S, Lab
    from app.lab_state import Phase
    from app.server import LabServer, LabSession

    lab = Lab(LabSettings(robot="rx90", seed=1), paced=True)
    try:
        session = LabSession(lab, None, None, None, None, "t", version=lab.state.version)
        st = lab.state
        assert not LabServer._has_work(session, 0.0)  # idle
        st.phase = Phase.SERVOING
        lab.servo.next_t = 5.0
        assert not lab.servo_due(4.95) and not LabServer._has_work(session, 4.95)
        assert lab.servo_due(5.0) and LabServer._has_work(session, 5.0)
        st.settings = replace(st.settings, playback="as fast as possible")
        assert lab.servo_due(4.95)  # unpaced: always due
        st.settings = replace(st.settings, playback="1× (real time)")
        steps = []
        lab.servo.step = lambda: steps.append(1)
        lab.servo.paced(5.35)  # 3.5 periods late at 1×: one period per tick, caught up
        assert len(steps) == 1 and lab.servo.next_t == pytest.approx(5.1)
        assert lab.next_servo_time() == pytest.approx(5.1) and lab.servo_due(5.35)
        lab.servo.paced(5.35 + MAX_LAG_S + 0.01)  # further behind than MAX_LAG_S: on from now
        assert len(steps) == 2 and lab.servo.next_t == pytest.approx(5.35 + MAX_LAG_S + 0.11)
        st.settings = replace(st.settings, playback="10×")
        t = lab.servo.next_t
        lab.servo.paced(t + 0.085)  # 10× = 100 periods/s: the periods due in one frame
        assert 8 <= len(steps) - 2 <= 10
    finally:
        lab.close()


@pytest.mark.parametrize("prismatic", [False, True])
def test_scene_draws_the_models_markers_and_joint_axes_at_q_from_one_chain_product(prismatic):
    """The projective frame's markers and joint axes (the kernels found once per model, moved by
    the chain) are those of markers_at and axis_line(operators_at) at every q, prismatic joints
    included."""
    import types
    from dataclasses import replace

    from helpers.models import true_model

    from app.scene import LabScene
    from projkin.geometry.kinematics import markers_at, operators_at
    from projkin.geometry.rotations import axis_line
    from projkin.sim.scene import make_scene

    scene = make_scene("rx90")
    model = true_model(scene)
    if prismatic:  # joint 2 slides along x instead
        ops = model.operators.copy()
        ops[1] = 0.0
        ops[1][0, 3] = 1.0
        model = replace(model, operators=ops,
                        joint_types=["revolute", "prismatic"] + ["revolute"] * (len(ops) - 2))
    holder = types.SimpleNamespace(_axes0=None)
    rng = np.random.default_rng(4)
    T = np.eye(4) + 0.05 * rng.normal(size=(4, 4))  # a drawing map that is not the identity
    for _ in range(3):
        q = scene.robot.q_reference + rng.uniform(-0.5, 0.5, scene.robot.n_joints)
        X, axes = LabScene._chain_at(holder, model, q)
        assert np.allclose(X, markers_at(model.operators, model.markers, q, model.joint_types), atol=1e-10)
        for i, H in enumerate(operators_at(model.operators, q, model.joint_types)):
            near = rng.normal(size=3)
            a, b = line_segment(T, axes[i], near, 0.3), line_segment(T, axis_line(H), near, 0.3)
            assert (a is None) == (b is None)
            if a is not None:  # the same line: the same segment (up to its direction's sign)
                assert np.allclose(a, b, atol=1e-7) or np.allclose(a, b[::-1], atol=1e-7)


def test_scene_setters_send_a_nodes_points_and_position_only_when_they_change(monkeypatch):
    import viser

    from app.scene import set_points, set_position

    server = viser.ViserServer(port=0, verbose=False)
    try:
        pc = server.scene.add_point_cloud("/p", points=np.zeros((3, 3), np.float32), colors=(255, 0, 0))
        segs = server.scene.add_line_segments("/s", np.zeros((2, 2, 3), np.float32), colors=(0, 0, 255))
        sent = []
        monkeypatch.setattr(server.scene, "_queue_scene_message", sent.append)
        set_points(pc, np.zeros((3, 3)))
        assert sent == []  # unchanged
        new = np.arange(9.0).reshape(3, 3)
        set_points(pc, new)
        assert len(sent) == 1 and sent[0].updates["points"].dtype == pc.points.dtype  # viser's precision
        assert np.array_equal(pc.points, new) and np.array_equal(sent[0].updates["points"], new)
        new[:] = -1.0  # the caller's array, then the stored one, change later: the message does not
        pc.points[:] = 7.0
        assert np.array_equal(sent[0].updates["points"], np.arange(9.0).reshape(3, 3))
        set_points(pc, np.ones((5, 3)))  # another size
        assert len(sent) == 2 and pc.points.shape == (5, 3)
        set_points(segs, np.ones((4, 2, 3)))
        assert len(sent) == 3 and segs.points.shape == (4, 2, 3)
        label = server.scene.add_label("/l", "x")
        sent.clear()
        set_position(label, np.array([1.0, 2.0, 3.0]))
        set_position(label, np.array([1.0, 2.0, 3.0]))
        assert len(sent) == 1 and np.allclose(label.position, [1.0, 2.0, 3.0])
        pc.remove()
        with pytest.raises(RuntimeError, match="removed"):
            set_points(pc, np.zeros((3, 3)))
    finally:
        server.stop()


def test_the_loop_steps_each_lab_when_it_is_due_not_after_the_slowest_lab(monkeypatch):
    """LabServer.run(): a lab whose step is slow (a crowded worker) does not hold back another
    lab's periods, and a lab's next period starts when due, not at the next loop tick."""
    from app.server import LabServer, LabSession

    class FakeLab:
        def __init__(self, seconds):
            self.seconds, self.next_t, self.steps = seconds, time.perf_counter(), []

        def next_servo_time(self):
            return self.next_t

        def close(self):
            pass

    def has_work(s, now):
        return now >= s.lab.next_t

    def step(self, s, now):
        due, start = s.lab.next_t, time.perf_counter()
        s.lab.next_t += 0.1  # 10 periods/s wanted
        time.sleep(s.lab.seconds)
        s.lab.steps.append((due, start, time.perf_counter()))
        return 1

    monkeypatch.setattr(LabServer, "_has_work", staticmethod(has_work))
    monkeypatch.setattr(LabServer, "_safe_step", step)
    srv = LabServer(port=0, verbose=False, worker_processes=0, rate_hz=4.0)  # a slow loop tick
    fast, slow = FakeLab(0.0), FakeLab(0.35)
    for name, lab in (("fast", fast), ("slow", slow)):
        srv._sessions[name] = LabSession(lab, None, None, None, None, name)
    # The loop sleeps until the earliest period due among the labs it is not stepping, not a
    # whole tick (0.25 s here): the clock times are given, so this holds at any load.
    t = time.perf_counter()
    fast.next_t, slow.next_t = t + 0.03, t + 0.2
    assert srv._dispatch(t) == t + 0.03 and not srv._in_flight
    fast.next_t = slow.next_t = t
    srv.start()
    try:
        time.sleep(1.6)
    finally:
        srv.stop()
    # Orderings on the loop's clock, not rates (a loaded machine runs fewer periods, never
    # different ones): no period starts before it is due, ...
    assert all(start >= due for due, start, _ in fast.steps + slow.steps)
    # ... the slow lab is stepped no more often than its steps allow, ...
    assert len(slow.steps) <= 6
    # ... and the fast lab's periods start while a slow step runs: a loop that waited for the
    # slowest lab would start them with the slow steps or between them, never inside (~3 per
    # slow step when idle).
    inside = [start for _, start, _ in fast.steps if any(a + 0.05 < start < b for _, a, b in slow.steps)]
    assert len(slow.steps) >= 2 and len(inside) >= len(slow.steps), (len(inside), len(fast.steps), len(slow.steps))


def test_fit_pool_is_fair_between_labs():
    """Lab A queues three fits, lab B one: B's starts second, not fourth."""
    import threading

    from app.fit_pool import FitPool

    pool = FitPool(1)
    gate = threading.Event()
    order: list[str] = []
    try:
        a, b = pool.for_owner("A"), pool.for_owner("B")
        first = a.submit(gate.wait, 10)
        a_jobs = [a.submit(order.append, f"A{i}") for i in range(2)]
        b_job = b.submit(order.append, "B0")
        t0 = time.perf_counter()
        while pool.ahead(first) is not None and time.perf_counter() - t0 < 5:
            time.sleep(0.01)
        assert pool.ahead(b_job) == 2 and pool.ahead(a_jobs[1]) == 3  # A1, B0 take turns after A0
        gate.set()
        a_jobs[1].result(timeout=5)
        assert order == ["A0", "B0", "A1"]
    finally:
        gate.set()
        pool.shutdown()


def test_one_labs_running_fit_never_holds_another_labs():
    """Two workers; lab A submits two long fits, then lab B one: B's runs beside A's first, and A's
    second waits for A's first although a worker would be free once B's ends."""
    import threading

    from app.fit_pool import FitPool

    pool = FitPool(2)
    gate_a, gate_b = threading.Event(), threading.Event()
    try:
        a, b = pool.for_owner("A"), pool.for_owner("B")
        a0 = a.submit(gate_a.wait, 10)
        a1 = a.submit(lambda: "A1")
        b0 = b.submit(lambda: (gate_b.set(), "B0")[1])
        assert b0.result(timeout=5) == "B0" and gate_b.is_set()  # ran while A's first still runs
        assert a0.running() and not a1.done() and not a1.running()  # one job of a lab at a time
        gate_a.set()
        assert a1.result(timeout=5) == "A1"
        jobs = [pool.submit(gate_a.wait, 1) for _ in range(2)]  # jobs without an owner: not limited
        assert [j.result(timeout=5) for j in jobs] == [True, True]
    finally:
        gate_a.set()
        pool.shutdown()


def test_fits_in_worker_processes_report_progress_and_stop_at_their_limits():
    import concurrent.futures

    from helpers import jobs

    from app.fit_pool import FitPool

    pool = FitPool(2, processes=True, timeout_s=2.0, memory_bytes=3 * 2**30)
    try:
        seen: list[tuple] = []
        assert pool.submit(jobs.reporting, progress=lambda *a: seen.append(a)).result(timeout=60) == 42
        assert seen == [("stage", 0.5), ("stage", 1.0)]  # reported in the process, called here
        with pytest.raises(ValueError, match=r"samples\[3\]"):  # its own error, as raised
            pool.submit(jobs.failing).result(timeout=60)
        with pytest.raises(TimeoutError, match="time limit of 2 s"):
            pool.submit(jobs.sleeping, 30).result(timeout=60)
        with pytest.raises(MemoryError, match="memory limit"):
            pool.submit(jobs.allocating, 4 * 2**30).result(timeout=60)
        running = pool.submit(jobs.sleeping, 30)
        t0 = time.perf_counter()
        while pool.ahead(running) is not None or not running.running():
            assert time.perf_counter() - t0 < 30
            time.sleep(0.01)
        assert pool.cancel(running)  # a running fit is killed, not left to finish
        with pytest.raises(RuntimeError, match="cancelled"):
            running.result(timeout=10)
        queued_behind = [pool.submit(jobs.sleeping, 30) for _ in range(3)]
        assert pool.cancel(queued_behind[2])
        with pytest.raises(concurrent.futures.CancelledError):
            queued_behind[2].result(timeout=1)
    finally:
        pool.shutdown()
