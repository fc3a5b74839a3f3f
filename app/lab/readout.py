"""What the real camera (Setup ▸ Real camera) did to the servo: per period (markers lost, bridged,
the image-speed limit), over a run, the latency seen in the joint readings and the motion blur's
lag; the readout the GUI shows and the measurements lesson (d) quotes."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from app.lab_state import ServoLog

if TYPE_CHECKING:
    from app.lab.engine import Lab


def camera_readout(lab: Lab) -> str:
    """Markdown: what the real camera does and did to the servo (the period on screen and
    the run so far); "" without the real camera."""
    cam = lab.camera
    if cam is None:
        return ""
    dt = lab.state.settings.dt
    lag_ms = 1e3 * (dt - float(cam.exposure_offsets(dt).mean()))
    du, dv = cam.principal_offset
    text = (
        f"**Real camera** — lens k1 {cam.k1:g}, k2 {cam.k2:g}, principal points ({du:+g}, {dv:+g}) px "
        f"off centre, sensor noise σ {cam.noise:g}, vignetting {100 * cam.vignetting:.0f} %. Servo images "
        f"exposed over the last {100 * cam.exposure:.0f} % of each period (motion blur; stamped "
        f"mid-exposure, {lag_ms:.0f} ms before the joint reading); commands act {cam.latency_periods} "
        f"period{'s' if cam.latency_periods != 1 else ''} late."
    )
    log = lab.state.log
    if log.iterations and len(log.lost) == log.iterations:
        k = log.iterations - 1 if lab.state.view_index is None else min(lab.state.view_index, log.iterations - 1)
        run = camera_summary(log)
        text += (
            f"\n\nPeriod {k + 1}: {camera_period(log, k)}. Run so far: {run['markers_lost']} marker(s) "
            f"lost in {run['periods_with_losses']} period(s), {run['bridged']} bridged by the model."
        )
    return text


def camera_period(log: ServoLog, k: int) -> str:
    """What the camera did to servo period ``k`` (0-based), in words: markers lost, bridged,
    and the image-speed limit in force (learned from markers lost at speed)."""
    lost, bridged = log.lost[k], log.bridged[k]
    text = f"{lost} marker{'s' if lost != 1 else ''} lost, {bridged} bridged"
    limit = log.image_speed_px[k]
    if np.isfinite(limit):
        text += f", image speed limited to {limit:.0f} px per period (markers lost at speed)"
    return text


def camera_summary(log: ServoLog) -> dict:
    """What the camera did over a run: markers lost and bridged in all, the periods with losses,
    the image-speed limit at the end (None: never limited) and the period it was first learned."""
    limits = np.asarray(log.image_speed_px, float)
    limited = np.flatnonzero(np.isfinite(limits))
    return {
        "markers_lost": int(sum(log.lost)),
        "periods_with_losses": int(sum(1 for v in log.lost if v)),
        "bridged": int(sum(log.bridged)),
        "image_speed_px": float(limits[limited[-1]]) if limited.size else None,
        "image_speed_first_period": int(limited[0]) + 1 if limited.size else None,
    }


def first_motion(log: ServoLog) -> tuple[int | None, int | None]:
    """(the first period whose command moves, the first period whose joint reading differs
    from the run's start), 1-based: one apart on an ideal plant, more with command latency."""
    cmd = next((k + 1 for k, v in enumerate(log.qdot) if np.any(v)), None)
    moved = next((k + 1 for k, q in enumerate(log.q) if k and np.any(q != log.q[0])), None)
    return cmd, moved


def blur_lag(lab: Lab, log: ServoLog) -> dict | None:
    """How far behind the joint reading a run's images showed the arm, in its fastest period:
    the markers' image motion since the last reading (px, simulator truth), and the median
    distance of the detections from the true images at the reading and at mid-exposure
    (``q`` interpolated between the two readings, as the lab's plant moves at constant velocity
    through a period). None before two periods, or with no marker seen while moving."""
    if log.iterations < 2 or lab.camera is None:
        return None
    truth = [lab.true_images(q, lens=True) for q in log.q]
    speed = [
        float(np.nanmax(np.linalg.norm(truth[k] - truth[k - 1], axis=-1)))
        if np.isfinite(truth[k] - truth[k - 1]).any()
        else 0.0
        for k in range(1, log.iterations)
    ]
    k = 1 + int(np.argmax(speed))
    if speed[k - 1] <= 0.0:
        return None
    mid = 1.0 - 0.5 * lab.camera.exposure  # the exposure's middle, as a fraction of the period
    q_mid = log.q[k - 1] + mid * (log.q[k] - log.q[k - 1])
    det = log.detections[k]
    d_read = np.linalg.norm(det - truth[k], axis=-1)
    d_mid = np.linalg.norm(det - lab.true_images(q_mid, lens=True), axis=-1)
    ok = np.isfinite(d_read) & np.isfinite(d_mid)
    if not ok.any():
        return None
    return {
        "period": k + 1,
        "speed_px": speed[k - 1],
        "from_reading_px": float(np.median(d_read[ok])),
        "from_mid_exposure_px": float(np.median(d_mid[ok])),
    }
