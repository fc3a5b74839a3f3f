"""The lab as a newcomer meets it: the panels sized to the browser's viewport, the 3-D view framed
at start and again after a Reset to another robot, the view down a camera while picking target
points, typed values that are not numbers refused and put back with a message, every disabled
control named with its reason, and replay captions that say the period shown."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from helpers.lab import fitted_lab, open_lab, wait_for

from app.gui.view import PANEL_MAX_PX, PANEL_MIN_PX, layout_for, pick_view
from app.lab_state import CommandKind, Phase


def _project(position, look_at, up, fov, w, h, X):
    """Pixel coordinates (K, 2) of world points in a viewer camera (canvas w × h)."""
    f = np.asarray(look_at, float) - np.asarray(position, float)
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    D = np.asarray(X, float) - position
    z = D @ f
    fpx = 0.5 * h / np.tan(fov / 2)
    return np.c_[w / 2 + fpx * (D @ r) / z, h / 2 - fpx * (D @ u) / z]


def test_layout_gives_the_images_the_room_the_viewport_has():
    small, big = layout_for(1280, 800, (1024, 768)), layout_for(1920, 1080, (1024, 768))
    assert PANEL_MIN_PX <= small.panel_px < big.panel_px <= PANEL_MAX_PX
    assert big.panel_px >= 540  # 420 px images stayed above empty space at 1920×1080
    assert small.control_width == "medium" and big.control_width == "large"  # room for the 3-D view
    # Two stacked images fit the height (status, labels and legend take ~190 px).
    for layout, h in ((small, 800), (big, 1080)):
        assert 2 * layout.image_scale * 768 + 190 <= h + 1
    with pytest.raises(ValueError, match="viewport"):
        layout_for(0, 800, (1024, 768))


def test_pick_view_looks_down_the_camera_onto_its_image_in_the_free_part():
    from app.lab import Lab

    lab = Lab()
    try:
        T = lab.views[0].T_world_camera
        half_h, depth, aspect = 0.3, 0.5, 4 / 3
        fov, w, h, right = 1.309, 850.0, 800.0, 350.0
        P, L, up, (cx, cy) = pick_view(T, half_h, depth, aspect, fov_rad=fov, width_px=w, height_px=h, right_px=right)
        assert np.allclose((L - P) / np.linalg.norm(L - P), T[:3, 2])  # along the camera's axis
        assert np.allclose(up, -T[:3, 1])  # upright as the camera sees it
        R, t = T[:3, :3], T[:3, 3]
        corners = np.array([[sx * half_h * aspect, sy * half_h, depth] for sx in (-1, 1) for sy in (-1, 1)])
        uv = _project(P, L, up, fov, w, h, corners @ R.T + t)
        centre = _project(P, L, up, fov, w, h, (R @ [0, 0, depth] + t)[None])[0]
        assert np.allclose(centre, (cx, cy), atol=1.0)
        assert uv[:, 0].min() >= 0 and uv[:, 0].max() <= w - right  # clear of the controls
        assert uv[:, 1].min() >= 0 and uv[:, 1].max() <= h
        assert uv[:, 0].max() - uv[:, 0].min() > 0.7 * (w - right)  # and large: clicks land
        # The image's left (camera x < 0) is on the screen's left, its top (y < 0) at the top.
        assert uv[0, 0] < uv[2, 0] and uv[0, 1] < uv[1, 1]
    finally:
        lab.close()


def _framed_ok(session, canvas) -> bool:
    """Whether the browser's view shows the lab's arm, plate and cameras in the canvas part the
    controls leave free."""
    from app.scene import scene_points

    cam = session.api.camera
    w, h = canvas
    uv = _project(cam.position, cam.look_at, (0.0, 0.0, 1.0), float(cam.fov), w, h, scene_points(session.lab))
    free = w - session.gui.layout.controls_px
    return bool(uv[:, 0].min() >= 0 and uv[:, 0].max() <= free + 1 and uv[:, 1].min() >= 0 and uv[:, 1].max() <= h)


def test_view_is_framed_at_start_after_a_reset_to_another_robot_and_on_frame_view(server):
    srv = server
    a, s = open_lab(srv)
    gui = s.gui
    canvas = gui.canvas_of(s.api)  # the fake browser reports 1280×800 before any panel
    assert canvas is not None and canvas[0] == pytest.approx(1280 - gui.layout.panel_px - 4)
    wait_for(lambda: _framed_ok(s, canvas), 5, "the framed view", srv)
    a.set_value(gui.robot, "ur5")
    wait_for(lambda: gui.pending["robot"] == "ur5", 5, "the robot choice", srv)
    moved_from = np.array(s.api.camera.position)
    a.click(gui.reset)
    wait_for(lambda: s.lab.robot.name == "ur5" and s.lab.state.phase == Phase.IDLE, 20, "reset", srv, s.lab)
    wait_for(lambda: not np.allclose(s.api.camera.position, moved_from), 5, "the view framed again", srv)
    assert _framed_ok(s, canvas)
    s.api.camera.position = (9.0, 9.0, 9.0)  # the student orbited away
    a.click(gui.frame_button)
    wait_for(lambda: _framed_ok(s, canvas), 5, "Frame view", srv)
    assert srv.loop_error is None
    a.close()


def test_typed_values_that_are_not_numbers_are_put_back_with_a_message(server):
    srv = server
    a, s = open_lab(srv)
    gui = s.gui
    for text, says in (("abc", "'abc' is not a number"), ("NaN", "not a finite number"),
                       ("99999999999", "99999999999 is outside [0, 1000000]"), ("", "not a number")):
        gui.refused = ""
        a.set_value(gui.seed, text)
        wait_for(lambda: gui.refused, 5, f"Seed = {text!r} to be refused", srv)
        assert gui.refused.startswith("Seed: refused") and says in gui.refused and "kept 0" in gui.refused
        wait_for(lambda: gui.seed.value == "0", 5, "the field back to 0", srv)
    wait_for(lambda: "not a number" in gui.why.content, 5, "the message under the status", srv)
    # Typing passes through values that are not numbers yet: only the pause judges the field.
    for partial in ("1", "1e", "1e3"):
        a.set_value(gui.seed, partial)
    wait_for(lambda: gui.pending["seed"] == 1000, 5, "the typed seed", srv)
    assert "Seed" not in gui.refused
    assert srv.loop_error is None
    a.close()


def test_ghost_pose_fields_are_bounded_and_checked(server):
    srv = server
    lab_browser, s = open_lab(srv)
    gui, lab = s.gui, s.lab
    lab.push(CommandKind.RUN_TRIALS)
    wait_for(lambda: lab.state.phase == Phase.TRIALS_DONE, 60, "trials", srv, lab)
    lab.push(CommandKind.FIT)
    wait_for(lambda: lab.state.phase == Phase.FITTED, 90, "fit", srv, lab)
    lab_browser.set_value(gui.hand.ghost, True)
    tools = lab.target_tools
    wait_for(lambda: tools.T_ghost is not None, 10, "the ghost", srv, lab)
    z0 = float(tools.T_ghost[2, 3])
    z_field = gui.hand.pose[2]
    wait_for(lambda: abs(float(z_field.value) - z0) < 1e-3, 5, "the fields showing the ghost's pose", srv)
    for text, says in (("1e9", "z (m): 1e+09 is outside [-3, 3]"), ("abc", "z (m): 'abc' is not a number")):
        gui.refused = ""
        lab_browser.set_value(z_field, text)
        wait_for(lambda: gui.refused, 5, f"Ghost z = {text!r} to be refused", srv)
        assert gui.refused.startswith("Ghost pose: refused") and says in gui.refused, gui.refused
        wait_for(lambda: z_field.value != text, 5, "the field back to the ghost's z", srv)
        assert float(z_field.value) == pytest.approx(z0, abs=1e-3)
        assert float(tools.T_ghost[2, 3]) == pytest.approx(z0)  # the ghost did not fly away
    lab_browser.set_value(z_field, f"{z0 - 0.02:.4f}")
    wait_for(lambda: abs(tools.T_ghost[2, 3] - (z0 - 0.02)) < 1e-3, 5, "the typed height", srv, lab)
    assert srv.loop_error is None
    lab_browser.close()


def test_disabled_lines_name_every_disabled_control_and_overlays_say_why(server):
    srv = server
    a, s = open_lab(srv)
    gui = s.gui
    wait_for(lambda: gui.main_why.content, 5, "the Disabled line", srv)
    why = gui.disabled_reasons()
    for name in ("Fit model", "Random target", "Start servo", "Stop servo"):
        assert name in gui.main_why.content
    assert "*Run trial motions" not in gui.main_why.content  # enabled: not named
    for name in ("Race all methods", "Stop servo", "Start servo", "Back to start", "Timeline"):
        assert name in gui.servo_why.content, name
    assert why["Stop servo"] in gui.servo_why.content
    # No log, no download (it answered "Error: no servo log yet").
    assert gui.dl_log.disabled and gui.dl_model.disabled and not gui.dl_report.disabled
    # Every disabled button has its reason over it (Viser shows no hint on a button); enabled
    # ones have none.
    for label, handle in gui.controls().items():
        overlay = gui.reason_html.get(label)
        if overlay is None:
            continue
        if why[label]:
            assert overlay.visible and "Disabled: " in overlay.content and 'title="' in overlay.content
        else:
            assert not overlay.visible, label
    assert "no trial data" in gui.reason_html["Fit model"].content
    assert srv.loop_error is None
    a.close()


def test_metric_report_headings_are_bold_lines_in_the_narrow_panel():
    from app.gui.panel import narrow_headings

    md = "# projkin calibration report\n\n## Residuals per joint (Table 1)\n\n| a |\n\n### Intrinsics\nK = …\n#x"
    out = narrow_headings(md)
    assert "projkin calibration report" not in out  # the folder names it
    assert "**Residuals per joint (Table 1)**" in out and "**Intrinsics**" in out and "K = …" in out
    assert not any(line.startswith("# ") or line.startswith("## ") for line in out.splitlines())
    assert out.endswith("#x")  # not a heading: kept


def test_replay_captions_say_the_period_shown_and_fit_a_narrow_image():
    from app.gui.view import layout_for
    from app.headless import run_until
    from app.overlays import OverlayBuilder, ViewOptions

    lab = fitted_lab()
    try:
        lab.state.settings.playback = "as fast as possible"
        lab.push(CommandKind.RANDOM_TARGET)
        lab.tick()
        lab.push(CommandKind.START_SERVO)
        run_until(lab, {Phase.SERVOING, Phase.FITTED}, 60, "the servo")
        st = lab.state
        assert st.phase == Phase.CONVERGED, st.status
        n = st.log.iterations
        assert n > 10
        lab.push(CommandKind.SCRUB, 9)
        lab.tick()
        assert st.view_index == 9
        ov = OverlayBuilder(lab).overlays(ViewOptions())
        first = ov[0].caption.splitlines()[0]
        assert f"replay: period 10 of {n}" in first and f"{st.log.error_px[9]:.2f} px" in first
        assert "converged" not in first and "servoing" in first  # that period's state, not the end's
        # The whole first line fits the image at the narrowest layout (1280 px wide browser).
        width = layout_for(1280, 800, lab.image_size).image_scale * lab.image_size[0]
        assert cv2.getTextSize(ov[1].caption.splitlines()[0], cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0] < width - 12
        lab.push(CommandKind.SCRUB, n - 1)  # the last period: the run's end state
        lab.tick()
        last = OverlayBuilder(lab).overlays(ViewOptions())[0].caption
        assert f"period {n} of {n}" in last and "converged" in last
    finally:
        lab.close()
