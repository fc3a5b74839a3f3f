"""Screenshots of setting a target by hand, for the README, in headless Chromium
(Debian's /usr/bin/chromium): ``python scripts/target_screenshots.py [--out docs/img]``.

It runs trial motions and a fit, then takes ``ghost_plate.png`` (the translucent ghost plate on
its gizmo beside the real plate, green: reachable; the camera panels show its markers' images as
the target) and ``ghost_unreachable.png`` (the ghost out of reach: red, Start servo says why),
and ``epipolar_guides.png`` (the camera panel while picking: four points picked in the left
image, their epipolar lines drawn as guides in the right one, one right point picked)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from app.lab_state import CommandKind, LabSettings  # noqa: E402
from app.server import LabServer  # noqa: E402
from app.lab.hand_targets import TargetAction  # noqa: E402
from helpers.browser import CHROMIUM, CHROMIUM_ARGS  # noqa: E402


def _wait(predicate, timeout: float, what: str) -> None:
    t0 = time.perf_counter()
    while not predicate():
        if time.perf_counter() - t0 > timeout:
            raise TimeoutError(f"timed out waiting for {what}")
        time.sleep(0.1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    args.out.mkdir(parents=True, exist_ok=True)
    srv = LabServer(port=0, verbose=False, settings=LabSettings(playback="as fast as possible")).start()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
            page = browser.new_context(viewport={"width": 1600, "height": 1000}).new_page()
            page.goto(srv.url, timeout=90_000)
            page.get_by_role("button", name="Run trial motions", exact=True).click(timeout=90_000)
            page.get_by_role("button", name="Fit model", exact=True).click(timeout=180_000)
            page.get_by_role("button", name="Ghost to the plate", exact=True).click(timeout=180_000)
            (session,) = [s for s in srv.sessions() if s.gui is not None]
            lab, tools = session.lab, session.lab.target_tools

            def act(kind, value=None):
                lab.push(CommandKind.TARGET_TOOL, TargetAction(kind, value))
                time.sleep(0.3)
                _wait(lambda: not tools.busy and not lab.state.commands, 30, kind)
                time.sleep(1.0)

            _wait(lambda: tools.T_ghost is not None, 30, "the ghost")
            T = tools.T_ghost.copy()
            c, s = np.cos(np.radians(20)), np.sin(np.radians(20))
            T[:3, :3] = T[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
            T[:3, 3] += [0.0, 0.10, 0.06]
            act("ghost_pose", T)
            # A close view of the plate and its ghost, from the cameras' side.
            plate = lab.scene.markers_world(lab.state.q).mean(axis=0)
            towards = lab.scene.rig.centers.mean(axis=0) - plate
            towards /= np.linalg.norm(towards)
            cam = session.api.camera
            side = np.cross([0.0, 0.0, 1.0], towards)
            cam.up_direction = (0.0, 0.0, 1.0)
            position = plate + 0.75 * towards + 0.35 * side + np.array([0.0, 0.0, 0.2])
            view = plate - position
            right = np.cross(view, [0.0, 0.0, 1.0])
            right /= np.linalg.norm(right)
            cam.position = position
            # The plate left of the centre: the controls cover the viewport's right side.
            cam.look_at = plate + 0.12 * right
            session.scene.show_projective = False  # the ghost alone, not the projective frame's points
            lab.state.version += 1
            close = page.locator(".mantine-Notification-closeButton")
            if close.count():
                close.first.click()
            page.wait_for_timeout(4000)
            page.screenshot(path=str(args.out / "ghost_plate.png"))
            print(args.out / "ghost_plate.png")

            T_far = T.copy()
            T_far[:3, 3] += [0.0, 0.0, 0.5]
            act("ghost_pose", T_far)
            # Farther back, both in view: the plate and its ghost out of reach above it.
            middle = 0.5 * (plate + T_far[:3, 3])
            cam.position = middle + 2.0 * (position - plate)
            cam.look_at = middle + 0.25 * right
            page.wait_for_timeout(3000)
            page.screenshot(path=str(args.out / "ghost_unreachable.png"))
            print(args.out / "ghost_unreachable.png")

            # Picking: the left points near the first ghost's markers, then one right point.
            act("ghost_pose", T)
            # The guides alone: no selected marker's line, no uncertainty ellipses.
            session.gui.options.epipolar_marker = None
            session.gui.options.ellipses = False
            act("pick_start")
            target = lab.state.targets.copy()
            rng = np.random.default_rng(2)
            for m in range(target.shape[1]):
                act("pick", (0, target[0, m] + rng.uniform(-3, 3, 2)))
            act("pick", (1, target[1, 0] + rng.uniform(-3, 3, 2)))
            page.wait_for_timeout(3000)
            page.screenshot(path=str(args.out / "epipolar_guides.png"), clip={"x": 0, "y": 0, "width": 445,
                                                                              "height": 900})
            print(args.out / "epipolar_guides.png")
            browser.close()
    finally:
        srv.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
