"""The GUI's tables and live plots: the fit's per-joint table, the servo's image error, cond(J)
and joint angles per period (the timeline's period when replaying), and the race."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from app.lab.drift import DRIFT_DEG, DRIFT_M, DRIFT_PERIODS, TRACKING_RUNS, TRACKING_SERVO, outcome
from app.lab.race import RACE_THRESHOLDS_PX, race_note, race_rows
from app.lab_state import SERVO_METHODS, Phase
from projkin.control.config import ServoConfig

if TYPE_CHECKING:
    from app.gui.panel import LabGui
    from app.lab import Lab

RACE_COLORS = ("#c83232", "#e08a00", "#3050c0", "#2a9d4b")
TRACKING_COLORS = ("#c83232", "#2a9d4b")  # tracking off, on
TRACKING_PROMPT = (
    "Press **Compare tracking (drifting camera)** (Model ▸ Cameras that move) once a target is set: "
    "one camera drifts while projkin's servo runs, without and with camera tracking."
)
#: While the servo runs, the plots are redrawn at most this often (s): 2 Hz (each redraw resends
#: whole curves and the model's predicted 1σ along the path, which costs more than the rest of
#: an update).
PLOT_PERIOD_S = 0.5
#: While the servo runs, the model's predicted 1σ along the path (the error plot's band) is
#: computed for this many new periods at a time (its cost is mostly fixed per computation).
PATH_STD_BATCH = 20
#: The servo's convergence threshold (RMS image error), drawn as a line on the error plots.
TOL_PX = ServoConfig().tol_px


def fit_table_md(lab: Lab) -> str:
    """The fit's summary: per joint, positions, span and RMS fixed/free, then the residual."""
    st = lab.state
    fit = st.fit
    if fit is None:
        return ""
    spans = st.plan.spans if st.plan is not None else None
    rows = ["| joint | positions | span | RMS fixed (px) | RMS free (px) |", "|---:|---:|---:|---:|---:|"]
    for j, n, rf, rr in fit.per_joint:
        span = f"{np.degrees(spans[j]):.0f}°" if spans is not None else "–"
        rows.append(f"| {j + 1} | {n} | {span} | {rf:.3f} | {rr:.3f} |")
    held = "n/a" if not np.isfinite(fit.held_out_median_px) else f"{fit.held_out_median_px:.3f} px"
    lines = [
        "\n".join(rows),
        "",
        f"Residual **{fit.residual_rms_px:.3f} px** RMS, held-out median **{held}**, "
        f"{fit.n_outliers} outliers, {fit.seconds:.1f} s. (Paper, Table 1: 0.09–0.16 px free, "
        f"0.14–0.55 px fixed.)",
    ]
    for w in fit.warnings:
        lines.append(f"\n⚠ {w}")
    return "\n".join(lines)


class Plots:
    """Keeps the plots and the race table of a :class:`LabGui` in sync with its lab's servo log.

    Redraws only when the log shown changed (each redraw resends whole curves to every browser).
    """

    def __init__(self, g: LabGui) -> None:
        self.g = g
        self._seen: dict = {}

    def update_race(self) -> None:
        """The race table and plot, when a race run changed."""
        race = self.g.lab.state.race
        key = tuple((m, log.iterations) for m, log in race.items())
        if self._seen.get("race") == key:
            return
        self._seen["race"] = key
        if not race:
            self.g.race_md.content = (
                "Press **Race all methods** (Servo folder) once a target is set: "
                "every method from the same start, one after the other."
            )
            self.g.plot_race.data = (np.zeros(1),) + tuple(np.ones(1) for _ in SERVO_METHODS) + (np.full(1, TOL_PX),)
            return
        n = max(log.iterations for log in race.values())
        x = np.arange(1, n + 1, dtype=float)
        ys = []
        for m in SERVO_METHODS:
            y = np.full(n, np.nan)  # NaN after a method stopped: its curve ends there
            if m in race and race[m].iterations:
                e = np.maximum(np.asarray(race[m].error_px, float), 1e-3)
                y[: len(e)] = e
            ys.append(y)
        self.g.plot_race.data = (x,) + tuple(ys) + (np.full(n, TOL_PX),)
        t1, t2 = RACE_THRESHOLDS_PX
        rows = [
            f"| method | periods to {t1:g} px | to {t2:g} px | final error (px) | joint path (rad) |",
            "|:---|---:|---:|---:|---:|",
        ]
        for r in race_rows(race):
            p1, p2 = (r["periods_to_px"][f"{t:g}"] for t in RACE_THRESHOLDS_PX)
            end = "" if r["converged"] else " (did not converge)"
            rows.append(
                f"| {r['method']}{end} | {'–' if p1 is None else p1} | {'–' if p2 is None else p2} | "
                f"{r['final_error_px']:.2f} | {r['joint_path']:.2f} |"
            )
        self.g.race_md.content = "\n".join(rows) + "\n\n" + race_note(race, self.g.lab.state.settings.gain)

    def update_tracking(self) -> None:
        """The tracking comparison's plot (both runs' image error) and each run's outcome."""
        lab = self.g.lab
        runs = lab.state.tracking
        key = tuple((m, log.iterations) for m, log in runs.items())
        if self._seen.get("tracking") == key:
            return
        self._seen["tracking"] = key
        if not runs:
            self.g.tracking_md.content = TRACKING_PROMPT
            self.g.plot_tracking.data = (np.zeros(1), np.ones(1), np.ones(1), np.full(1, TOL_PX))
            return
        n = max(log.iterations for log in runs.values())
        ys = []
        for r in TRACKING_RUNS:
            y = np.full(max(n, 1), np.nan)
            log = runs.get(r.label)
            if log is not None and log.iterations:
                y[: log.iterations] = np.maximum(np.asarray(log.error_px, float), 1e-3)
            ys.append(y)
        self.g.plot_tracking.data = (np.arange(1, max(n, 1) + 1, dtype=float), *ys, np.full(max(n, 1), TOL_PX))
        rows = ["| run | outcome |", "|:---|:---|"]
        rows += [f"| {r['method']} | {outcome(r)} |" for r in race_rows(runs)]
        camera = lab.drift.camera or "?"
        self.g.tracking_md.content = "\n".join(rows) + (
            f"\n\nCamera {camera} drifts {DRIFT_DEG:g}° and {100 * DRIFT_M:g} cm over {DRIFT_PERIODS} servo "
            f"periods of each run; same start, same target, projkin (model) with the {TRACKING_SERVO['gain']} gain "
            f"λ = {TRACKING_SERVO['lam']:g}."
        )

    def update_plots(self) -> None:
        """The servo's plots: image error (with the model's 1σ), cond(J), joint angles."""
        st = self.g.lab.state
        log = st.log
        n = log.iterations if st.view_index is None else min(st.view_index + 1, log.iterations)
        if self._seen.get("plot_n") == n and self._seen.get("plot_log") is log:
            return
        # While the servo runs, the plots (whole curves, resent each time) follow at
        # PLOT_PERIOD_S: the arm and the images show every period; the curves are complete at
        # the run's end, and a replay follows the timeline at once.
        now = time.monotonic()
        if (
            st.phase == Phase.SERVOING
            and self._seen.get("plot_log") is log
            and now - self._seen.get("plot_t", 0.0) < PLOT_PERIOD_S
        ):
            return
        self._seen["plot_t"] = now
        self._seen["plot_n"], self._seen["plot_log"] = n, log
        if n == 0:
            x = np.zeros(1)
            self.g.plot_error.data = (x, np.ones(1), np.full(1, TOL_PX), np.full(1, np.nan))
            self.g.plot_cond.data = (x, np.ones(1))
            self.g.plot_joints.data = (x,) + tuple(np.zeros(1) for _ in range(self.g.plot_joints_n))
            return
        x = np.arange(1, n + 1, dtype=float)
        err = np.maximum(np.asarray(log.error_px[:n], float), 1e-3)  # log scale: no zeros
        cond = np.asarray(log.cond[:n], float)
        cond = np.where(np.isfinite(cond) & (cond > 0), cond, np.nan)
        if np.isnan(cond).all():
            cond = np.ones(n)
        else:
            cond = np.where(np.isnan(cond), np.nanmax(cond), cond)
        batch = PATH_STD_BATCH if st.phase == Phase.SERVOING else 1  # complete once the run stops
        self.g.plot_error.data = (x, err, np.full(n, TOL_PX), self.g.overlays.path_std(n, batch))
        self.g.plot_cond.data = (x, cond)
        Q = np.stack(log.q[:n])
        self.g.plot_joints.data = (x,) + tuple(Q[:, i] for i in range(Q.shape[1]))
