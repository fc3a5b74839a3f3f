"""The race table: every servo method from one start on one target, counted in periods to the
image-error thresholds, with its final error and joint path."""

from __future__ import annotations

import numpy as np

from app.lab_state import ServoLog
from projkin.control.config import ServoConfig

#: Image errors (px) the race table counts periods to: 0.5 px, and the servo's own convergence
#: tolerance (RMS, 0.25 px by default; a threshold below it is never reached: the servo stops).
RACE_THRESHOLDS_PX = (0.5, ServoConfig().tol_px)


def converged(log: ServoLog) -> bool:
    return log.converged


def periods_to(log: ServoLog, threshold_px: float) -> int | None:
    """First servo period (1-based count) whose image error is at or below the threshold."""
    for k, e in enumerate(log.error_px):
        if e <= threshold_px:
            return k + 1
    return None


def joint_path_length(log: ServoLog) -> float:
    """Σ‖q(k+1) − q(k)‖ over the run (rad; metres count as they are for prismatic joints)."""
    if len(log.q) < 2:
        return 0.0
    Q = np.stack(log.q)
    return float(np.linalg.norm(np.diff(Q, axis=0), axis=1).sum())


def race_rows(race: dict) -> list[dict]:
    """One row per method: periods to each threshold, final error, joint path length."""
    rows = []
    for method, log in race.items():
        rows.append(
            {
                "method": method,
                "periods_to_px": {f"{t:g}": periods_to(log, t) for t in RACE_THRESHOLDS_PX},
                "final_error_px": log.error_px[-1] if log.error_px else None,
                "joint_path": joint_path_length(log),
                "periods": log.iterations,
                "converged": log.converged,
                "end": log.reason[-1] if log.reason else "",
            }
        )
    return rows


def race_summary(race: dict) -> str:
    """One sentence for the status line."""
    parts = []
    for r in race_rows(race):
        p = r["periods_to_px"][f"{RACE_THRESHOLDS_PX[0]:g}"]
        parts.append(f"{r['method']} {'–' if p is None else p}")
    return f"Race from one start, periods to {RACE_THRESHOLDS_PX[0]:g} px: " + ", ".join(parts) + "."


def curves_coincide(a: ServoLog, b: ServoLog, decades: float = 0.1) -> bool:
    """Whether two runs' image-error curves lie on each other on the race plot's log axis: over
    the periods both ran, their median gap under ``decades`` (0.1: ~25 %), their lengths within a
    fifth of each other. Drawn alike, one would hide the other."""
    ea, eb = (np.maximum(np.asarray(log.error_px, float), 1e-3) for log in (a, b))
    n = min(len(ea), len(eb))
    if n == 0 or abs(len(ea) - len(eb)) > max(2, 0.2 * n):
        return False
    return bool(np.median(np.abs(np.log10(ea[:n] / eb[:n]))) <= decades)


def race_note(race: dict, gain: str) -> str:
    """What the race table says under it: the gains raced, the curves that hide each other, and
    how to race the other gains."""
    if gain == "planned":
        text = (
            "Same start, same target. Gain: planned for projkin (the library's default); the "
            "baselines, which have no model to plan a goal from, their own adaptive schedules."
        )
    else:
        text = f"Same start, same target, the same {gain} gain for every method (the paper's Fig 6)."
    a, b = (race.get(m) for m in ("projkin (model)", "projkin (eq 25)"))
    if a is not None and b is not None and curves_coincide(a, b):
        text += (
            " projkin (model) and projkin (eq 25) take nearly the same steps with this gain: their "
            "curves lie on each other (eq 25 is drawn dashed over the model's)."
        )
    others = [g for g in ("planned", "adaptive", "constant") if g != gain]
    return (
        text + f" Other gains: Servo ▸ Gain mode ({', '.join(others)}), then Race all methods again. – = never reached."
    )
