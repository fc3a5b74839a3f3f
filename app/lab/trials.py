"""Trial motions: each joint moved alone about the reference through its planned positions, the
markers detected at every one, then random held-out views to judge the model on; and *Plan trial
motions* (app/planner.py): a probe motion, fitted, then the positions that make the next fit
predict best."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from app.lab.world import VISIBILITY_MARGIN_PX
from app.lab_state import Phase, TrialPlan
from app.planner import PlanningRun, fit_and_plan, fixed_plan, plan_trials, planned_plan, probe_plan
from projkin.geometry.stereo import fundamental_from_points
from projkin.trials import TrialData

if TYPE_CHECKING:
    from app.lab.engine import Lab


class TrialMotions:
    """The trial motions of one lab, planned or not (phase ``TRIALS``).

    Attributes:
        planning: the "Plan trial motions" run under way (probe, fitting, planned), else None.
        label: what the motions are, for the status ("Trial motions", "Planned trial motions", …).
    """

    def __init__(self, lab: Lab) -> None:
        self.lab = lab
        self.reset()

    def reset(self) -> None:
        """No motions recorded, no planning (a new world)."""
        self._rows: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []
        self.planning: PlanningRun | None = None  # "Plan trial motions" under way
        self.label = "Trial motions"

    def make_plan(self) -> TrialPlan:
        lab = self.lab
        s = lab.state.settings
        r = lab.robot
        if s.auto_plan:
            return plan_trials(r.q_reference, r.q_lower, r.q_upper, lab.feasible, max_span=s.span, n_steps=s.n_steps)
        return fixed_plan(r.q_reference, r.q_lower, r.q_upper, s.span, s.n_steps)

    def run(self) -> None:
        """Run trial motions (the command): the planned spans, no probe."""
        self.planning = None
        self.start()

    def start(self, plan: TrialPlan | None = None, label: str = "Trial motions") -> None:
        lab = self.lab
        st = lab.state
        st.plan = self.make_plan() if plan is None else plan
        self.label = label
        st.clear_results()
        self._rows = []
        self._samples = st.plan.samples()
        # The path: every trial position, with `animate` in-between frames before each.
        self._path: list[tuple[int, np.ndarray, bool]] = []
        q_prev, j_prev = st.q.copy(), -1
        for j, q in self._samples:
            # In-between frames belong to the motion only within it; the moves from one motion
            # to the next (joint -1) are not part of any arc.
            j_mid = j if j == j_prev else -1
            for a in range(1, lab.animate + 1):
                self._path.append((j_mid, q_prev + (q - q_prev) * a / (lab.animate + 1), False))
            self._path.append((j, q, True))
            q_prev, j_prev = q, j
        for a in range(1, lab.animate + 1):  # and back to the reference
            self._path.append((-1, q_prev + (st.plan.reference_q - q_prev) * a / (lab.animate + 1), False))
        self._path_index = 0
        self._track_joint: int | None = None
        st.phase = Phase.TRIALS
        spans = ", ".join(f"{np.degrees(v):.0f}°" for v in st.plan.spans)
        st.status = f"{label}: joint 1 of {lab.n_joints} (spans {spans})"
        lab.changed()

    def step(self) -> None:
        """The next frame of the motions (the loop's step in phase ``TRIALS``)."""
        lab = self.lab
        st = lab.state
        if self._path_index >= len(self._path):
            self.finish()
            return
        j, q, record = self._path[self._path_index]
        self._path_index += 1
        if j != self._track_joint:
            self._track_joint = j
            if st.trail:
                st.trail_history.append(np.array(st.trail))
            st.trail = []
        frame = lab.capture(q)
        st.q = q.copy()
        st.frame = frame
        if record:
            self._rows.append((j, q.copy(), frame.detections.copy(), frame.extra_detections.copy()))
        if j >= 0:  # every frame of a motion, in-between ones too: the trail is the arc
            st.trail.append(frame.detections.copy())
        done = len(self._rows)
        st.trial_index = done
        st.progress = 100.0 * self._path_index / max(len(self._path), 1)
        if j >= 0:
            st.status = f"{self.label}: joint {j + 1} of {lab.n_joints}, position {done} of {len(self._samples)}"
        lab.changed()

    def finish(self) -> None:
        lab = self.lab
        st = lab.state
        assert st.plan is not None  # the motions ran on it
        if st.trail:
            st.trail_history.append(np.array(st.trail))
        st.trail = []
        rows = self._rows
        q = np.stack([r[1] for r in rows])
        det = np.stack([r[2] for r in rows])  # (S, 2, M, 2)
        extra = np.stack([r[3] for r in rows])  # (S, E, M, 2): the cameras after the first two
        names = lab.extra_names
        st.trials = TrialData(
            image_size=lab.image_size,
            q=q,
            joint=np.array([r[0] for r in rows], dtype=int),
            left=det[:, 0],
            right=det[:, 1],
            camera_names=["left", "right", *names],
            more={name: extra[:, e] for e, name in enumerate(names)},
            reference_q=st.plan.reference_q.copy(),
            meta={
                "source": "projkin lab",
                "robot": lab.robot.name,
                "seed": st.settings.seed,
                "sigma_px": st.settings.sigma_px,
            },
        )
        if self.planning is not None and self.planning.stage == "probe":
            self.submit_planning()
            return
        st.held_out = self.record_held_out()
        st.q = st.plan.reference_q.copy()
        st.frame = lab.capture(st.q)
        st.F = self.fundamental_from_trials()
        st.phase = Phase.TRIALS_DONE
        st.progress = 100.0
        lost = int((~st.trials.visible()).sum())
        st.status = (
            f"{self.label} done: {st.trials.n_samples} samples, {lost} markers lost; "
            f"{len(st.held_out[0])} held-out views. Press Fit model"
        )
        if self.planning is not None:
            st.status += f" ({self.planning.summary()})"
            self.planning = None
        lab.changed()

    # --- Planned trial motions (app/planner.py: probe, fit, projkin.plan, planned motions) ---

    def start_planning(self) -> None:
        r = self.lab.robot
        self.planning = PlanningRun()
        self.start(
            probe_plan(r.q_reference, r.q_lower, r.q_upper, self.lab.feasible), label="Plan trial motions: probe motion"
        )

    @property
    def fitting(self) -> bool:
        """The planning's fit of the probe motion runs (phase ``FITTING``)."""
        return self.planning is not None and self.planning.stage == "fitting"

    def submit_planning(self) -> None:
        lab = self.lab
        st, run, r = lab.state, self.planning, lab.robot
        assert run is not None and st.plan is not None  # the probe motion of a planning run
        st.q = st.plan.reference_q.copy()
        st.frame = lab.capture(st.q)
        run.stage = "fitting"
        run.future = lab.pool.submit(
            fit_and_plan,
            st.trials,
            r.q_lower,
            r.q_upper,
            st.settings.n_steps,
            VISIBILITY_MARGIN_PX,
            progress=run.set_progress,
        )
        st.phase = Phase.FITTING
        st.progress = 0.0
        st.status = "Plan trial motions: fitting the probe motion…"
        lab.changed()

    def poll_planning(self) -> None:
        lab = self.lab
        st, run = lab.state, self.planning
        assert run is not None  # polled while its fit runs
        if not run.future.done():
            stage, frac = run.progress
            new = 100.0 * min(max(frac, 0.0), 1.0)
            if new != st.progress or (stage and stage not in st.status):
                st.progress = new
                st.status = f"Plan trial motions: {stage or 'queued'} ({new:.0f}%)"
                lab.changed()
            return
        try:
            run.probe_model, run.design = run.future.result()
        except Exception as e:  # nothing lost: the probe's trials stay, to fit or to run again
            self.planning = None
            st.held_out = self.record_held_out()
            st.phase = Phase.TRIALS_DONE
            st.status = (
                f"Planning failed: {e}. The probe motion's {st.trials.n_samples} samples are "
                "kept: press Fit model, or Run trial motions"
            )
            lab.changed()
            return
        run.stage = "planned"
        self.start(planned_plan(run.design), label="Planned trial motions")
        st.status += f"; {run.summary()}"

    def cancel(self) -> None:
        """Drop the planning's fit (as a fit: a running one finishes, its result dropped)."""
        if self.planning is not None and self.planning.future is not None:
            self.lab.pool.cancel(self.planning.future)

    def record_held_out(self) -> tuple[np.ndarray, np.ndarray]:
        """Random configurations inside the planned box, to judge the model on data it never saw."""
        lab = self.lab
        st = lab.state
        n = st.settings.n_held_out
        assert st.plan is not None  # inside the planned box
        lo = st.plan.reference_q + st.plan.intervals[:, 0]
        hi = st.plan.reference_q + st.plan.intervals[:, 1]
        qs: list[np.ndarray] = []
        dets: list[np.ndarray] = []
        for _ in range(200 * max(n, 1)):
            if len(qs) >= n:
                break
            q = lab.rng.uniform(lo, hi)
            if not lab.feasible(q):
                continue
            f = lab.capture(q)
            qs.append(q)
            dets.append(f.detections)
        M = lab.scene.n_markers
        if not qs:
            return np.zeros((0, lab.n_joints)), np.zeros((0, 2, M, 2))
        return np.stack(qs), np.stack(dets)

    def fundamental_from_trials(self) -> np.ndarray | None:
        t = self.lab.state.trials
        vis = t.visible()
        try:
            F, _ = fundamental_from_points(t.left[vis], t.right[vis])
        except ValueError:
            return None
        return F
