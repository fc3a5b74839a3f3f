"""Trial-motion planners: how far each joint swings during its trial motion, and where it stops.

A wider trial motion makes a longer arc of marker positions, which pins down the joint's
projective rotation much better (in our measurements, twice the span roughly halves the held-out
error). So each joint's interval is widened, from the reference configuration outwards, until it
reaches the requested span, a joint limit (with a margin), or a configuration where some marker
would leave an image, come too close to its border, or merge with another marker.

The widening planner only needs a ``feasible(q) -> bool`` predicate: in the lab that is the
simulator's visibility check (the equivalent of jogging a real arm while watching the images).

"Plan trial motions" goes further, as ``projkin plan`` does (docs/method.md §11): a short probe
motion (`probe_plan`) is fitted, and projkin.plan chooses each joint's positions from that model's
uncertainty (`fit_and_plan`, run in the lab's worker pool); `PlanningRun` is the lab's record of
where that sequence is.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.lab_state import TrialPlan
from projkin.estimation.calibration import calibrate
from projkin.estimation.plan import PlanConfig
from projkin.estimation.plan import plan_trials as plan_design

#: The probe motion: 5 positions over at most 0.6 rad per joint (±0.3 rad, as `projkin plan`
#: expects its first model), within the limits and visibility.
PROBE_SPAN = 0.6
PROBE_STEPS = 5
#: Share of the fit in the progress of "fit the probe, then plan".
FIT_SHARE = 0.85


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
    return TrialPlan(reference_q=reference_q.copy(), intervals=intervals, n_steps=int(n_steps), limited_by=limited_by)


def fixed_plan(
    reference_q: np.ndarray,
    q_lower: np.ndarray,
    q_upper: np.ndarray,
    span: float,
    n_steps: int,
    limit_margin: float = 0.05,
) -> TrialPlan:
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
    return TrialPlan(reference_q=reference_q.copy(), intervals=intervals, n_steps=int(n_steps), limited_by=["user"] * n)


@dataclass
class PlannedTrialPlan(TrialPlan):
    """Trial motions at positions projkin.plan chose (``intervals`` span them, for the boxes the
    lab draws held-out views and targets from).

    Attributes:
        positions: [(joint, q (n,))] in recording order.
        design: the projkin.plan.TrialPlan they came from (its predictions and travel).
    """

    positions: list[tuple[int, np.ndarray]] = field(default_factory=list)
    design: Any = None

    def samples(self) -> list[tuple[int, np.ndarray]]:
        return [(j, q.copy()) for j, q in self.positions]


def probe_plan(
    reference_q: np.ndarray, q_lower: np.ndarray, q_upper: np.ndarray, feasible: Callable[[np.ndarray], bool]
) -> TrialPlan:
    """The short first motion a plan starts from: `plan_trials` up to `PROBE_SPAN`, `PROBE_STEPS`."""
    plan = plan_trials(reference_q, q_lower, q_upper, feasible, max_span=PROBE_SPAN, n_steps=PROBE_STEPS)
    plan.limited_by = [f"probe ({why})" for why in plan.limited_by]
    return plan


def fit_and_plan(
    trials,
    q_lower: np.ndarray,
    q_upper: np.ndarray,
    positions: int,
    margin_px: float,
    criterion: str = "A",
    limit_margin: float = 0.05,
    progress: Callable[[str, float], None] | None = None,
):
    """Fit the probe's trials and plan ``positions`` per joint from that model (projkin.plan).

    Args:
        trials: the probe motion's TrialData.
        q_lower, q_upper: (n,) joint limits (``limit_margin`` is kept from them).
        positions: positions per joint of the planned motions.
        margin_px: every marker predicted at least this far inside both images.
        criterion: "A" or "D" (projkin.plan.PlanConfig).
        progress: (stage, fraction in [0, 1]) callback, from the worker thread.

    Returns:
        (model of the probe, projkin.plan.TrialPlan).
    """
    report = progress or (lambda stage, fraction: None)
    model = calibrate(trials, progress=lambda stage, f: report(f"fitting the probe motion: {stage}", FIT_SHARE * f))
    report(f"planning {positions} positions per joint ({criterion}-optimal)", FIT_SHARE)
    lo = np.asarray(q_lower, dtype=float) + limit_margin
    hi = np.asarray(q_upper, dtype=float) - limit_margin
    design = plan_design(model, lo, hi, PlanConfig(positions=int(positions), margin_px=margin_px, criterion=criterion))
    report("planned", 1.0)
    return model, design


def planned_plan(design) -> PlannedTrialPlan:
    """The lab's TrialPlan of a projkin.plan design (samples in its recording order)."""
    Q = np.asarray(design.reference_q, dtype=float)
    n = len(Q)
    intervals = np.zeros((n, 2))
    for i in range(n):
        v = design.q[design.joint == i, i] - Q[i]
        intervals[i] = (min(v.min(), 0.0), max(v.max(), 0.0)) if v.size else (0.0, 0.0)
    counts = np.bincount(design.joint, minlength=n)
    return PlannedTrialPlan(
        reference_q=Q.copy(),
        intervals=intervals,
        n_steps=int(counts.max()),
        limited_by=["plan"] * n,
        positions=[(int(j), q.copy()) for j, q in zip(design.joint, design.q, strict=True)],
        design=design,
    )


@dataclass
class PlanningRun:
    """Where "Plan trial motions" is: "probe" (recording it), "fitting" (fit and plan in the
    worker pool), "planned" (recording the planned motions)."""

    stage: str = "probe"
    future: Any = None
    progress: tuple[str, float] = ("", 0.0)
    probe_model: Any = None
    design: Any = None

    def set_progress(self, stage: str, fraction: float) -> None:
        self.progress = (str(stage), float(fraction))  # from the worker thread: one atomic store

    def summary(self) -> str:
        """The predicted held-out RMS before (the probe's model) and after (the plan), in words."""
        d = self.design
        if d is None:
            return ""
        txt = (
            f"predicted held-out RMS {_px(d.model_predicted_rms_px)} px with the probe's model, "
            f"{_px(d.predicted_rms_px)} px after the planned motions ({d.criterion}-optimal; uniform "
            f"spacing of the same spans: {_px(d.uniform_predicted_rms_px)} px); joint travel {d.travel:.1f}"
        )
        return txt


def _px(v: float) -> str:
    return "n/a" if not np.isfinite(v) else (f"{v:.3f}" if v >= 0.01 else f"{v:.4f}")
