"""Screenshots of the lab's default layout in headless Chromium (Debian's /usr/bin/chromium),
at 1280×800 and 1920×1080, for the README: ``python scripts/lab_screenshots.py [--out docs]``.

With ``--race`` it also runs trial motions, a fit, a random target and Race all methods in the
1920×1080 page and takes a second picture (the Race tab)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from helpers.browser import CHROMIUM, CHROMIUM_ARGS

from app.server import LabServer

SIZES = ((1280, 800), (1920, 1080))


def close_software_webgl_notice(page) -> None:
    """Close viser's "Software WebGL rendering detected" notice: headless Chromium has no GPU,
    a user's browser normally does, so it does not belong in the README's pictures."""
    notice = page.get_by_text("Software WebGL rendering detected")
    try:
        notice.wait_for(timeout=8000)  # it may come a while after the page
        notice.locator("xpath=ancestor::div[.//button][1]").locator("button").first.click(timeout=3000)
        notice.wait_for(state="hidden", timeout=3000)
    except Exception:  # not shown (a GPU), or a viser whose notice looks different: keep going
        pass


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    ap.add_argument("--race", action="store_true")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    args.out.mkdir(parents=True, exist_ok=True)
    srv = LabServer(port=0, verbose=False).start()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
            for w, h in SIZES:
                page = browser.new_context(viewport={"width": w, "height": h}).new_page()
                page.goto(srv.url, timeout=90_000)
                page.get_by_role("button", name="Run trial motions", exact=True).wait_for(timeout=90_000)
                page.wait_for_timeout(6000)  # meshes and images arrive, the notification fades
                close_software_webgl_notice(page)
                path = args.out / f"lab_{w}x{h}.png"
                page.screenshot(path=str(path))
                print(path)
                if args.race and (w, h) == SIZES[-1]:
                    def click(label, t):
                        page.get_by_role("button", name=label, exact=True).click(timeout=t)
                    click("Run trial motions", 60_000)
                    click("Fit model", 180_000)
                    click("Random target", 180_000)
                    click("Race all methods", 60_000)
                    page.get_by_text("Race done").first.wait_for(timeout=180_000)
                    page.get_by_role("tab", name="Race").click()
                    page.wait_for_timeout(3000)
                    close_software_webgl_notice(page)
                    path = args.out / f"lab_race_{w}x{h}.png"
                    page.screenshot(path=str(path))
                    print(path)
                page.context.close()
            browser.close()
    finally:
        srv.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
