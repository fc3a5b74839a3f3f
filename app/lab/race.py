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
