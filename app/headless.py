"""Headless scripted lab: trial motions → fit → servo to a random reachable target, no browser.

It presses the same buttons as a user (commands into the lab's queue) and runs the same loop
step (:meth:`app.lab.Lab.tick`) as the server, then writes ``DIR/report.json``,
``DIR/left.png`` and ``DIR/right.png`` (final images with targets; ``DIR/third.png`` with a
third camera) and ``DIR/convergence.png``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np

from app.lab import Lab
from app.lab_state import CommandKind, LabSettings, Phase
from app.overlays import OverlayBuilder, ViewOptions
from app.render import plot_convergence


def run_until(lab: Lab, busy: set[Phase], timeout_s: float, what: str) -> None:
    """Tick ``lab`` until its phase leaves ``busy`` (TimeoutError after ``timeout_s``, naming
    ``what`` and the status): the loop step of the server, for scripts and tests."""
    t0 = time.perf_counter()
    lab.tick()
    while lab.state.phase in busy:
        if time.perf_counter() - t0 > timeout_s:
            raise TimeoutError(f"{what} did not finish in {timeout_s:.0f} s ({lab.state.status})")
        if lab.state.phase == Phase.FITTING:
            time.sleep(0.02)  # the fit runs in its worker thread; just poll
        lab.tick()


def run_lab_script(lab: Lab, *, timeout_s: float = 120.0) -> None:
    """Trial motions, fit, random target, servo: the four buttons, in order."""
    lab.push(CommandKind.RUN_TRIALS)
    run_until(lab, {Phase.TRIALS}, timeout_s, "trial motions")
    if lab.state.trials is None:
        raise RuntimeError(f"trial motions failed: {lab.state.status}")
    lab.push(CommandKind.FIT)
    run_until(lab, {Phase.FITTING}, timeout_s, "fit")
    if lab.state.model is None:
        raise RuntimeError(f"fit failed: {lab.state.status}")
    lab.push(CommandKind.RANDOM_TARGET)
    lab.tick()
    if lab.state.targets is None:
        raise RuntimeError(f"no target: {lab.state.status}")
    lab.push(CommandKind.START_SERVO)
    run_until(lab, {Phase.SERVOING}, timeout_s, "servo")


def run_headless(settings: LabSettings, out: Path | str, renderer: str | None = None) -> dict:
    """Run the scripted lab and write the report files; returns the report.

    ``renderer``: "realistic" or "flat" camera images (default: the lab's, see `Lab`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    lab = Lab(settings, animate=0, renderer=renderer)
    try:
        error = None
        try:
            run_lab_script(lab)
        except (RuntimeError, TimeoutError, ValueError) as e:
            error = str(e)
        report = lab.report()
        report["seconds"] = time.perf_counter() - t0
        if error:
            report["error"] = error
        if report["calibration"] is None:
            report["calibration"] = {"residual_rms_px": None, "held_out_median_px": None}
        (out / "report.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
        images = OverlayBuilder(lab).display_images(
            ViewOptions(zoom=True, scale=0.75, trails=False, epipolar_marker=None)
        )
        extra = OverlayBuilder(lab).extra_display_images(ViewOptions(scale=0.75))  # Setup ▸ Third camera
        for name, img in zip(("left", "right", *lab.extra_names), images + extra, strict=True):
            cv2.imwrite(str(out / f"{name}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        conv = plot_convergence(
            np.asarray(lab.state.log.error_px), title=f"{settings.robot}: servo image error, {settings.gain} gain"
        )
        cv2.imwrite(str(out / "convergence.png"), cv2.cvtColor(conv, cv2.COLOR_RGB2BGR))
        return report
    finally:
        lab.close()
