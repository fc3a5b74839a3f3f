"""Real-browser test: headless Chromium (Debian's package) driven by Playwright opens the lab,
clicks Run trial motions, Fit model, Random target, Start servo, and waits for Converged.

SwiftShader WebGL is slow, so every wait is generous; the whole test stays under 4 minutes.
No browser is downloaded: only /usr/bin/chromium is used.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import pytest

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
IN_CI = os.environ.get("CI", "").lower() == "true"


def _need(condition: bool, reason: str) -> None:
    """Skip on a developer machine without the browser; in CI a missing browser is a failure."""
    if condition:
        return
    if IN_CI:
        pytest.fail(f"{reason} (CI=true: the test set-up must install it)")
    pytest.skip(reason)


@pytest.mark.timeout(240)
def test_lab_in_a_real_browser_converges(tmp_path):
    _need(CHROMIUM.exists(), f"{CHROMIUM} is not installed (run scripts/install_chromium.sh)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _need(False, "the playwright Python package is not installed")

    from app.lab_state import Phase
    from app.server import LabServer

    t_start = time.perf_counter()
    srv = LabServer(port=0, verbose=False).start()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
            try:
                page = browser.new_page(viewport={"width": 1600, "height": 1000})
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.goto(srv.url, timeout=90_000)

                def click(label: str, timeout_ms: int) -> None:
                    # Playwright waits until the button exists and is enabled: the lab enables
                    # each button only when its step makes sense.
                    page.get_by_role("button", name=label, exact=True).click(timeout=timeout_ms)

                click("Run trial motions", 90_000)
                click("Fit model", 120_000)  # enabled once the trial motions are done
                click("Random target", 120_000)  # enabled once the model is fitted
                click("Start servo", 60_000)
                page.get_by_text("Converged").first.wait_for(timeout=120_000)
                assert srv.lab.state.phase == Phase.CONVERGED, srv.lab.state.status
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
    assert time.perf_counter() - t_start < 240
