"""Trial-motion planner: how far each joint swings during its trial motion.

A wider trial motion makes a longer arc of marker positions, which pins down the joint's
projective rotation much better (in our measurements, twice the span roughly halves the held-out
error). So each joint's interval is widened, from the reference configuration outwards, until it
reaches the requested span, a joint limit (with a margin), or a configuration where some marker
would leave an image, come too close to its border, or merge with another marker.

The planner only needs a ``feasible(q) -> bool`` predicate: in the lab that is the simulator's
visibility check (the equivalent of jogging a real arm while watching the images).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from app.lab_state import TrialPlan


def plan_trials(
    reference_q: np.ndarray,
    q_lower: np.ndarray,
    q_upper: np.ndarray,
    feasible: Callable[[np.ndarray], bool],
    *,
    max_span: float = 1.0,
    n_steps: int = 9,
    limit_margin: float = 0.05,
    resolution: float = 0.02,
) -> TrialPlan:
    """Widest trial motions, one per joint, up to ``max_span`` radians each.

    Args:
        reference_q: (n,) configuration shared by the trial motions (must be feasible).
        q_lower, q_upper: (n,) joint limits.
        feasible: predicate on a configuration (n,).
        max_span: target width of each joint's interval.
        n_steps: positions per motion.
        limit_margin: distance kept from the joint limits.
        resolution: step of the outward search.

    Returns:
        TrialPlan with intervals (n, 2) of offsets from the reference.
    """
    reference_q = np.asarray(reference_q, dtype=float)
    if not feasible(reference_q):
        raise ValueError("trial planner: markers are not all visible at the reference configuration")
    n = len(reference_q)
    intervals = np.zeros((n, 2))
    limited_by = []
    for j in range(n):
        lo_room = reference_q[j] - (q_lower[j] + limit_margin)
        hi_room = (q_upper[j] - limit_margin) - reference_q[j]
        lo, hi = 0.0, 0.0
        blocked = {"lo": lo_room <= 0, "hi": hi_room <= 0}
        why = {"lo": "limits" if blocked["lo"] else "", "hi": "limits" if blocked["hi"] else ""}
        # Grow the side that is behind, so a free joint ends up symmetric about the reference.
        while hi - lo < max_span - 1e-9 and not (blocked["lo"] and blocked["hi"]):
            side = "lo" if (-lo <= hi and not blocked["lo"]) or blocked["hi"] else "hi"
            step = min(resolution, max_span - (hi - lo))
            cand = (lo - step) if side == "lo" else (hi + step)
            room = lo_room if side == "lo" else hi_room
            if abs(cand) > room:
                blocked[side], why[side] = True, "limits"
                continue
            q = reference_q.copy()
            q[j] += cand
            if not feasible(q):
                blocked[side], why[side] = True, "visibility"
                continue
            if side == "lo":
                lo = cand
            else:
                hi = cand
        intervals[j] = (lo, hi)
        if hi - lo >= max_span - 1e-9:
            limited_by.append("span")
        else:
            limited_by.append(why["lo"] or why["hi"] or "span")
    return TrialPlan(reference_q=reference_q.copy(), intervals=intervals, n_steps=int(n_steps),
                     limited_by=limited_by)


def fixed_plan(reference_q: np.ndarray, q_lower: np.ndarray, q_upper: np.ndarray, span: float,
               n_steps: int, limit_margin: float = 0.05) -> TrialPlan:
    """The user's override: every joint swings ``span`` radians centred on the reference (shifted,
    not shrunk, where a joint limit is in the way)."""
    reference_q = np.asarray(reference_q, dtype=float)
    n = len(reference_q)
    intervals = np.tile([-span / 2, span / 2], (n, 1))
    for j in range(n):
        lo_room = reference_q[j] - (q_lower[j] + limit_margin)
        hi_room = (q_upper[j] - limit_margin) - reference_q[j]
        if intervals[j, 0] < -lo_room:
            intervals[j] += -lo_room - intervals[j, 0]
        if intervals[j, 1] > hi_room:
            intervals[j] -= intervals[j, 1] - hi_room
        intervals[j, 0] = max(intervals[j, 0], -lo_room)
    return TrialPlan(reference_q=reference_q.copy(), intervals=intervals, n_steps=int(n_steps),
                     limited_by=["user"] * n)
