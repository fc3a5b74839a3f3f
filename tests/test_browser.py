"""Real-browser tests: headless Chromium (Debian's package) driven by Playwright opens the lab,
clicks Run trial motions, Fit model, Random target, Start servo, and waits for Converged; two
browser contexts (two students) each get their own lab, and one races all servo methods.

SwiftShader WebGL is slow, so every wait is generous: each step has its own timeout, each test
its pytest-timeout.
No browser is downloaded: only /usr/bin/chromium is used.
"""

from __future__ import annotations

import os
import re
import shutil
import time

import pytest
from helpers.browser import CHROMIUM, CHROMIUM_ARGS

pytestmark = [pytest.mark.browser, pytest.mark.slow]

IN_CI = os.environ.get("CI", "").lower() == "true"


def _need(condition: bool, reason: str) -> None:
    """Skip on a developer machine without the browser; in CI a missing browser is a failure."""
    if condition:
        return
    if IN_CI:
        pytest.fail(f"{reason} (CI=true: the test set-up must install it)")
    pytest.skip(reason)


def _launch(p):
    return p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)


def _need_browser():
    _need(CHROMIUM.exists(), f"{CHROMIUM} is not installed (run scripts/install_chromium.sh)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _need(False, "the playwright Python package is not installed")
    return sync_playwright


def _open(browser, srv, width: int = 1600, height: int = 1000):
    """A page on the lab and the list its JavaScript errors go to."""
    page = browser.new_page(viewport={"width": width, "height": height})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(srv.url, timeout=90_000)
    return page, errors


def _poll(page, predicate, timeout_s: float, what: str) -> None:
    """Wait, letting the page run, until the lab's state says so."""
    t0 = time.perf_counter()
    while not predicate():
        assert time.perf_counter() - t0 < timeout_s, f"timed out waiting for {what}"
        page.wait_for_timeout(100)


def _new_session(srv, known: set, timeout_s: float = 60.0):
    """The lab the server built for the page that just opened."""
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout_s:
        fresh = [s for s in srv.sessions() if s.gui is not None and s.token not in known]
        if fresh:
            known.add(fresh[0].token)
            return fresh[0]
        time.sleep(0.1)
    raise AssertionError("no lab was built for the new page")


@pytest.mark.timeout(300)
def test_two_browsers_have_their_own_labs_and_race(tmp_path):
    """Two browser contexts (two students): A's trial motions leave B's lab as it was, B runs
    its own; A fits, sets a target, races all methods and sees Race done with four curves; B
    never sees A's race; Back to start puts A's arm back where the race started."""
    sync_playwright = _need_browser()
    import numpy as np

    from app.server import LabServer

    srv = LabServer(port=0, verbose=False).start()
    known: set = set()
    try:
        with sync_playwright() as p:
            browser = _launch(p)
            try:
                pages, errors = [], []
                for _ in range(2):
                    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
                    page = ctx.new_page()
                    page.on("pageerror", lambda e: errors.append(str(e)))
                    page.goto(srv.url, timeout=90_000)
                    page.get_by_role("button", name="Run trial motions", exact=True).wait_for(timeout=90_000)
                    pages.append((page, _new_session(srv, known)))
                (pa, sa), (pb, sb) = pages
                assert sa.lab is not sb.lab

                def button(page, label):
                    return page.get_by_role("button", name=label, exact=True)

                button(pa, "Run trial motions").click(timeout=30_000)
                # Running or already done: a loaded machine's browser can miss the few seconds
                # the running status shows (the server sends the latest state, not every one).
                try:
                    pa.get_by_text(re.compile(r"Trial motions(: joint| done)")).first.wait_for(timeout=30_000)
                except Exception as e:  # say where lab A stood, for a failure seen once in CI
                    pa.screenshot(path=str(tmp_path / "a.png"))
                    raise AssertionError(f"A's status after 30 s: {sa.gui.status.content!r} "
                                         f"(phase {sa.lab.state.phase})") from e
                # B, meanwhile: its status and buttons are those of an untouched lab.
                t0 = time.perf_counter()
                while pb.get_by_text("Ready (rx90").count() == 0:
                    if time.perf_counter() - t0 > 30:
                        pb.screenshot(path=str(tmp_path / "b.png"))
                        raise AssertionError(f"B's status changed: {sb.gui.status.content}")
                    pb.wait_for_timeout(200)
                assert button(pb, "Fit model").is_disabled()
                assert button(pb, "Run trial motions").is_enabled()
                assert pb.get_by_text("Trial motions: joint").count() == 0
                # B runs its own.
                button(pb, "Run trial motions").click(timeout=30_000)
                pb.get_by_text("Trial motions: joint").first.wait_for(timeout=30_000)
                button(pa, "Fit model").click(timeout=120_000)
                button(pa, "Random target").click(timeout=180_000)
                button(pa, "Race all methods").click(timeout=60_000)
                pa.get_by_text("Race done").first.wait_for(timeout=150_000)
                race = sa.lab.state.race
                assert list(race) == ["projkin (model)", "projkin (eq 25)", "calibrated IBVS", "Broyden UVS"]
                assert all(log.iterations > 1 for log in race.values())
                assert len(sa.gui.plot_race.data) == 6  # period, four curves, tolerance
                assert pb.get_by_text("Race done").count() == 0 and not sb.lab.state.race
                pb.get_by_text("Trial motions done").first.wait_for(timeout=90_000)  # B's own ran
                assert sb.lab.state.trials is not None and not sb.lab.state.race

                start = next(iter(race.values())).detections[0]
                button(pa, "Back to start").click(timeout=30_000)
                pa.get_by_text("Back at the start").first.wait_for(timeout=30_000)
                # RMS over the markers: two noisy detections differ by σ√2 per coordinate
                err = np.linalg.norm(sa.lab.state.frame.detections - start, axis=-1)
                assert np.sqrt(np.nanmean(err ** 2)) < 0.5, err
                assert srv.loop_error is None
                assert not errors, f"JavaScript errors in the page: {errors[:3]}"
            finally:
                browser.close()
    finally:
        srv.stop()


@pytest.mark.timeout(240)
def test_lab_in_a_real_browser_converges(tmp_path):
    sync_playwright = _need_browser()

    from app.lab_state import Phase
    from app.server import LabServer

    srv = LabServer(port=0, verbose=False).start()
    try:
        with sync_playwright() as p:
            browser = _launch(p)
            try:
                page, errors = _open(browser, srv)

                def click(label: str, timeout_ms: int) -> None:
                    # Playwright waits until the button exists and is enabled: the lab enables
                    # each button only when its step makes sense.
                    page.get_by_role("button", name=label, exact=True).click(timeout=timeout_ms)

                click("Run trial motions", 90_000)
                click("Fit model", 120_000)  # enabled once the trial motions are done
                click("Random target", 120_000)  # enabled once the model is fitted
                click("Start servo", 60_000)
                page.get_by_text("Converged").first.wait_for(timeout=120_000)
                assert srv.lab.state.phase == Phase.CONVERGED, srv.lab.state.status  # the one lab
                assert srv.loop_error is None
                page.wait_for_timeout(1000)  # let the last frame arrive before the picture
                shot = tmp_path / "lab.png"
                page.screenshot(path=str(shot))
                assert shot.stat().st_size > 10_000
                keep = os.environ.get("PROJKIN_SCREENSHOT")
                if keep:
                    shutil.copy(shot, keep)
                assert not errors, f"JavaScript errors in the page: {errors[:3]}"
            finally:
                browser.close()
    finally:
        srv.stop()


@pytest.mark.timeout(180)
def test_ghost_plate_posed_in_the_gui_and_servoed_to():
    """A student fits the model, shows the ghost plate, types a new height into its pose
    fields, sees the verdict, and servos the real plate onto the ghost; then picks two target
    points by clicking on the left camera frustum's image in the 3-D view."""
    sync_playwright = _need_browser()
    import numpy as np

    from app.lab_state import LabSettings, Phase
    from app.server import LabServer

    t = {"start": time.perf_counter()}
    srv = LabServer(port=0, verbose=False, animate=0,
                    settings=LabSettings(playback="as fast as possible")).start()
    try:
        with sync_playwright() as p:
            browser = _launch(p)
            try:
                page, errors = _open(browser, srv)
                page.get_by_role("button", name="Run trial motions", exact=True).click(timeout=90_000)
                t["page"] = time.perf_counter()
                page.get_by_role("button", name="Fit model", exact=True).click(timeout=90_000)
                # Enabled once the model is fitted.
                page.get_by_role("button", name="Ghost to the plate", exact=True).click(timeout=90_000)
                tools = srv.lab.target_tools
                page.get_by_text("target from the ghost plate").first.wait_for(timeout=30_000)
                t["fitted"] = time.perf_counter()
                z0 = float(tools.T_ghost[2, 3])
                page.get_by_text("Ghost pose", exact=True).first.click()
                # A text field (checked by the lab): its label is not tied to the input.
                field = page.locator("label", has_text=re.compile(r"^Ghost z \(m\)$")).locator(
                    "xpath=ancestor::div[.//input][1]//input")
                field.fill(f"{z0 - 0.04:.3f}")
                # The typed height reaches the lab, then its verdict.
                _poll(page, lambda: abs(tools.T_ghost[2, 3] - (z0 - 0.04)) < 2e-3 and tools.verdict.level != "checking",
                      30, "the typed pose")
                assert tools.verdict.reachable, tools.verdict.summary()
                page.get_by_text("reachable (best IK error").first.wait_for(timeout=30_000)
                page.get_by_role("button", name="Start servo", exact=True).click(timeout=30_000)
                page.get_by_text("Converged").first.wait_for(timeout=60_000)
                t["converged"] = time.perf_counter()
                print({k: round(v - t["start"], 1) for k, v in t.items()})
                st = srv.lab.state
                assert st.phase == Phase.CONVERGED, st.status
                d = np.linalg.norm(srv.lab.scene.markers_world(st.q) - tools.ghost_markers_world(), axis=1)
                assert d.max() < 3e-3, d

                # Picking on the left frustum's image: the lab turns the view down the left
                # camera's axis (app.gui.view.pick_view), upright: the image's centre is where
                # the browser's camera projects it, up-left is up-left.
                page.get_by_role("button", name="Pick target points", exact=True).click(timeout=30_000)
                _poll(page, lambda: tools.pick_camera == 0, 10, "picking to start")
                page.wait_for_timeout(2000)
                cam = srv._only().api.camera
                T, half_h, depth, aspect = srv.gui.hand.scene.image_plane(0)
                f = np.asarray(cam.look_at) - np.asarray(cam.position)
                f /= np.linalg.norm(f)
                assert f @ T[:3, 2] > 0.999  # looking down the left camera
                box = page.locator("canvas").first.bounding_box()
                r, u = T[:3, 0], -T[:3, 1]
                D = T[:3, :3] @ [0.0, 0.0, depth] + T[:3, 3] - np.asarray(cam.position)
                fpx = 0.5 * box["height"] / np.tan(float(cam.fov) / 2)
                cx = box["x"] + box["width"] / 2 + fpx * (D @ r) / (D @ f)
                cy = box["y"] + box["height"] / 2 - fpx * (D @ u) / (D @ f)
                assert box["x"] < cx < box["x"] + box["width"] - 300  # in the free part, not under the controls
                u0, v0, rw = srv.gui.hand.rois_shown[0]
                W, H = srv.lab.image_size
                for k, (dx, dy) in enumerate(((0, 0), (-60, -40))):
                    page.mouse.click(cx + dx, cy + dy)
                    _poll(page, lambda: tools.pick_next > k, 10, "the click on the frustum")
                centre = tools.picks[0, 0]
                assert np.abs(centre - [u0 + rw / 2, v0 + rw * H / W / 2]).max() < 0.02 * rw, centre
                assert (tools.picks[0, 1] < centre - 5).all(), tools.picks[0, :2]
                assert srv.loop_error is None
                assert not errors, f"JavaScript errors in the page: {errors[:3]}"
            finally:
                browser.close()
    finally:
        srv.stop()


@pytest.mark.timeout(180)
def test_newcomer_layout_at_1280x800_and_disabled_buttons_say_why_on_hover():
    """At 1280×800 the status, the four steps and Stop servo are in view without scrolling, with
    Lessons right under them; hovering a disabled button shows why (an overlay's title: Viser's
    buttons show no hint), and the overlay leaves once the button is enabled."""
    sync_playwright = _need_browser()

    from app.server import LabServer

    srv = LabServer(port=0, verbose=False, animate=0).start()
    try:
        with sync_playwright() as p:
            browser = _launch(p)
            try:
                page, errors = _open(browser, srv, 1280, 800)
                page.get_by_role("button", name="Run trial motions", exact=True).wait_for(timeout=90_000)
                for label in ("Run trial motions", "Fit model", "Random target", "Start servo", "Stop servo"):
                    box = page.get_by_role("button", name=label, exact=True).bounding_box()
                    assert box is not None and 0 <= box["y"] and box["y"] + box["height"] <= 800, (label, box)
                lessons = page.get_by_text("Lessons", exact=True).first.bounding_box()
                assert lessons is not None and lessons["y"] + lessons["height"] <= 800, lessons

                def hovered(label: str) -> str:
                    box = page.get_by_role("button", name=label, exact=True).bounding_box()
                    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
                    page.mouse.move(x, y)
                    return page.evaluate(f"document.elementFromPoint({x}, {y}).title || ''")

                _poll(page, lambda: "no trial data" in hovered("Fit model"), 20, "the Fit model overlay")
                assert hovered("Fit model").startswith("Disabled: ")
                assert "no model" in hovered("Start servo")
                assert "not running" in hovered("Stop servo")
                assert hovered("Run trial motions") == ""  # enabled: nothing over it
                page.get_by_text("Stop servo — the servo is not running").first.wait_for(timeout=10_000)
                page.get_by_role("button", name="Run trial motions", exact=True).click()
                _poll(page, lambda: hovered("Fit model") == "", 90, "Fit model enabled, its overlay gone")
                assert srv.loop_error is None
                assert not errors, f"JavaScript errors in the page: {errors[:3]}"
            finally:
                browser.close()
    finally:
        srv.stop()
