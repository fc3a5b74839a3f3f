"""Robustness sweep: calibration held-out error and servo success vs outliers, missing markers, noise.

One factor at a time around a base, on the simulator (fixed seeds, common random numbers):

- **outliers** — gross outliers (15–50 px, `projkin.sim.faults`) in 0, 2, 5, 10 % of the trial
  marker images, σ = 0.5 px, none missing;
- **missing** — 0, 5, 10, 20 % of the marker images lost (NaN), σ = 0.5 px, no outliers;
- **noise** — pixel noise σ = 0, 0.1, 0.3, 0.5, 1.0 px per coordinate, no outliers, none missing;
- **combined** — the issue's check: σ = 0.5 px, 5 % outliers and 5 % missing, against the base of
  the same data without faults.

Scenes: rx90 and ur5 with their default rigs, two random 6R arms with random rigs. Per scene and
data draw, the trial motions (9 positions per joint) are simulated with noise σ, corrupted, and
calibrated with `projkin.estimation.calibration.calibrate`; the model is scored on 100 random configurations
within ±0.5 rad of the reference against the noise-free simulator (the held-out definition of
``projkin.sim.trials.held_out_errors``), then servos to random targets within ±0.4 rad from the
reference configuration with the default ``ServoConfig`` except ``tol_px = max(0.3, 3σ)``, on
measurements with the same noise σ and the same missing fraction (and, in a second run of the
outlier sweep, the same outlier fraction). Writes ``benchmarks/results/robustness.md``,
``robustness.json`` and ``robustness_*.png``; a progress bar on stderr.

    python benchmarks/robustness.py [--quick] [--jobs 2] [--dask ADDRESS]

``--quick`` (rx90 only, 1 draw, 6 targets: 12 calibrations) runs in 1–2 minutes on 2 cores;
the full mode (4 scenes, 3 draws, 8 targets: 144 calibrations) in about 10–20.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from _common import RESULTS, Run, parser, source_version, write_json, write_markdown
from charts import line_chart, stack_images
from parallel import run_all
from projkin.estimation.calibration import calibrate
from projkin.control.servo import Servo
from projkin.control.config import ServoConfig
from projkin.sim.faults import corrupt, corrupt_images
from projkin.sim.scene import make_scene
from projkin.sim.trials import held_out_errors as sim_held_out_errors
from projkin.sim.trials import make_trials, random_configurations
from projkin.threads import limit_process_blas

# (robot, seed, random rig). Seeds of every draw derive from the index in SCENES, so the quick
# scenes see exactly the data of the full run's first draw.
SCENES = [("rx90", 0, False), ("ur5", 0, False), ("random6r", 3, True), ("random6r", 4, True)]
QUICK_SCENES = [("rx90", 0, False)]

BASE_SIGMA = 0.5
OUTLIER_FRACTIONS = (0.0, 0.02, 0.05, 0.10)
MISSING_FRACTIONS = (0.0, 0.05, 0.10, 0.20)
SIGMAS = (0.0, 0.1, 0.3, 0.5, 1.0)

HELD_OUT_N, HELD_OUT_OFFSET, HELD_OUT_SEED = 100, 0.5, 123  # projkin.sim.trials.held_out_errors' defaults
TARGET_OFFSET = 0.4  # rad, servo targets around the reference (the start)
SERVO_STEPS = 100  # control periods (10 s at the default 10 Hz)
MIN_TOL_PX = 0.3
STALL_PERIODS, STALL_FACTOR = 20, 10.0  # see run_servo
LATCH_PERIODS = 10  # a run that ends with this many image-jump stops in a row never resumed
BROKEN_PX = 10.0  # a fit whose held-out median exceeds this is counted as broken


@dataclass(frozen=True, order=True)
class Setting:
    """One point of a sweep: trial and servo pixel noise σ, outlier and missing fractions."""

    sigma: float = BASE_SIGMA
    outliers: float = 0.0
    missing: float = 0.0

    @property
    def tol_px(self) -> float:
        """The servo's convergence threshold on the measured RMS error."""
        return max(MIN_TOL_PX, 3.0 * self.sigma)

    @property
    def label(self) -> str:
        return f"σ={self.sigma:g} px, {100 * self.outliers:g} % outliers, {100 * self.missing:g} % missing"


BASE = Setting()
COMBINED = Setting(BASE_SIGMA, 0.05, 0.05)
SWEEPS = {
    "outliers": [Setting(BASE_SIGMA, f, 0.0) for f in OUTLIER_FRACTIONS],
    "missing": [Setting(BASE_SIGMA, 0.0, f) for f in MISSING_FRACTIONS],
    "noise": [Setting(s, 0.0, 0.0) for s in SIGMAS],
    "combined": [BASE, COMBINED],
}
SWEEP_X = {"outliers": ("outliers", 100, "gross outliers in the trial images [%]"),
           "missing": ("missing", 100, "missing marker images [%]"),
           "noise": ("sigma", 1, "pixel noise sigma [px]")}


def scene_name(key) -> str:
    return f"{key[0]}/{key[1]}/{'random' if key[2] else 'default'} rig"


# ----------------------------------------------------------------------------- per process caches

@lru_cache(maxsize=None)
def scene_of(key):
    name, seed, random_rig = key
    return make_scene(name, rng=np.random.default_rng(seed), random_rig=random_rig)


@lru_cache(maxsize=None)
def targets_of(key, draw: int, n: int) -> np.ndarray:
    idx = SCENES.index(key)
    return random_configurations(scene_of(key), n, max_offset=TARGET_OFFSET,
                                 rng=np.random.default_rng([idx, draw, 4]))


def held_out_errors(model, key) -> np.ndarray:
    """Per marker image pixel errors (N, 2, M) of the model vs the noise-free simulator (NaN
    where the model puts a marker behind a camera)."""
    return sim_held_out_errors(scene_of(key), model, HELD_OUT_N, HELD_OUT_OFFSET, HELD_OUT_SEED)


# ----------------------------------------------------------------------------- one servo run

def run_servo(model, key, q_goal, setting: Setting, rng: np.random.Generator,
              outliers: float = 0.0) -> dict:
    """Closed loop on the simulator from the reference configuration to ``q_goal``.

    Each period: the simulator's images at q with noise σ, then the same missing fraction (and
    ``outliers`` gross outliers) per marker image; the servo's command is applied for dt.

    A run also ends early, as failed and ``stalled``, when the measured error stays above
    ``STALL_FACTOR`` × the tolerance without improving by 5 % over ``STALL_PERIODS`` periods
    (a broken model: the servo barely moves there, and each period costs a multistart solve).
    """
    scene = scene_of(key)
    tl, tr = scene.observe(q_goal)
    cfg = ServoConfig(tol_px=setting.tol_px)
    servo = Servo(model, tl, tr, cfg)
    q = scene.robot.q_reference.copy()
    target = np.stack([tl, tr])

    def true_error(q):
        e = np.linalg.norm(np.stack(scene.observe(q)) - target, axis=-1)
        return float(np.sqrt(np.nanmean(e**2)))

    start = true_error(q)
    lost = jump = other = trailing_jump = 0
    converged, stalled, steps, measured, peak_qdot, error = False, False, 0, float("nan"), 0.0, ""
    history: list[float] = []
    for k in range(SERVO_STEPS):
        left, right = scene.observe(q, setting.sigma, rng)
        if setting.missing > 0 or outliers > 0:
            left = corrupt_images(left, rng, outliers, setting.missing)[0]
            right = corrupt_images(right, rng, outliers, setting.missing)[0]
        try:
            cmd = servo.step(q, left, right)
        except Exception as exc:  # a servo that raises is a failed run, recorded with its reason
            error = f"{type(exc).__name__}: {exc}"
            break
        steps = k + 1
        measured = cmd.error_px
        if cmd.reason.startswith("markers lost"):
            lost += 1
        elif cmd.reason.startswith("image jump"):
            jump += 1
        elif cmd.reason not in ("servoing", "converged") and not cmd.reason.startswith(("settling (", "converged (")):
            other += 1  # the settle's periods (ServoConfig.settle_periods) are servoing too
        trailing_jump = trailing_jump + 1 if cmd.reason.startswith("image jump") else 0
        if cmd.converged:
            converged = True
            break
        history.append(measured if np.isfinite(measured) else np.inf)
        if len(history) > STALL_PERIODS and min(history[-STALL_PERIODS:]) > STALL_FACTOR * setting.tol_px \
                and min(history[-STALL_PERIODS:]) > 0.95 * min(history[:-STALL_PERIODS]):
            stalled = True
            break
        peak_qdot = max(peak_qdot, float(np.max(np.abs(cmd.qdot))))
        q = q + cfg.dt * cmd.qdot
    final = true_error(q)
    return {"converged": converged, "stalled": stalled, "steps": steps, "start_px": start, "final_true_px": final,
            "final_measured_px": measured, "true_ok": bool(converged and final < setting.tol_px),
            "lost_steps": lost, "jump_steps": jump, "other_stops": other, "peak_qdot": peak_qdot,
            "jump_latched": bool(not converged and trailing_jump >= LATCH_PERIODS),
            "error": error}


# ----------------------------------------------------------------------------- one task

def run_task(task) -> dict:
    """Simulate, corrupt, calibrate, score and servo one (scene, draw, setting)."""
    key, draw, setting, n_targets = task
    idx = SCENES.index(key)
    scene = scene_of(key)
    trials = make_trials(scene, sigma=setting.sigma, rng=np.random.default_rng([idx, draw, 1]), truth=False)
    injected = corrupt(trials, np.random.default_rng([idx, draw, 2]), setting.outliers, setting.missing)
    n_obs = int(np.isfinite(trials.left).all(-1).sum() + np.isfinite(trials.right).all(-1).sum())
    rec = {"scene": scene_name(key), "robot": key[0], "draw": draw, **asdict(setting),
           "observations": n_obs, "injected": int(injected.sum()),
           "images": int(2 * trials.left.shape[0] * trials.left.shape[1]),
           "missing_images": int(2 * trials.left.shape[0] * trials.left.shape[1] - n_obs)}
    # The robust fundamental matrix (OpenCV USAC) draws from OpenCV's global RNG, whose state
    # carries over from fit to fit within a process: without a reset, a fit would depend on the
    # fits its worker ran before. Seed 0 is the state of a fresh process (its first fit).
    cv2.setRNGSeed(0)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        model = calibrate(trials)
    except Exception as exc:
        rec.update(fit_ok=False, fit_error=f"{type(exc).__name__}: {exc}", fit_s=time.perf_counter() - t0,
                   fit_cpu_s=time.process_time() - c0)
        return rec
    rec["fit_s"] = time.perf_counter() - t0
    rec["fit_cpu_s"] = time.process_time() - c0  # single-threaded BLAS: ≈ the fit's compute time
    rec["fit_ok"] = True
    rec["residual_px"] = float(model.residual_rms_px)
    # The model's warnings other than its note on the outliers it removed (e.g. rank deficiency).
    rec["warnings"] = [w for w in model.warnings if "rejected as outliers" not in w]
    found = {tuple(o) for o in model.outliers}
    truth = {(int(s), int(m), int(c)) for s, c, m in zip(*np.nonzero(injected))}
    rec.update(found=len(found), true_positives=len(found & truth), false_positives=len(found - truth))
    rec["recall"] = len(found & truth) / len(truth) if truth else None

    e = held_out_errors(model, key)
    fin = e[np.isfinite(e)]
    if fin.size == 0:  # the model puts every held-out marker behind a camera
        fin = np.array([np.inf])
    rec["held_out"] = {"median": float(np.median(fin)), "p90": float(np.percentile(fin, 90)),
                       "max": float(fin.max()), "unpredicted": int(np.sum(~np.isfinite(e)))}
    rec["broken"] = bool(rec["held_out"]["median"] > BROKEN_PX)
    rec["_errors"] = fin.astype(np.float32)  # for percentiles pooled over the fits of a setting

    runs = []
    goals = targets_of(key, draw, n_targets)
    for t, q_goal in enumerate(goals):
        r = run_servo(model, key, q_goal, setting, np.random.default_rng([idx, draw, t, 5]))
        r["target"] = t
        runs.append(r)
        if setting.outliers > 0:
            r2 = run_servo(model, key, q_goal, setting, np.random.default_rng([idx, draw, t, 6]),
                           outliers=setting.outliers)
            r["with_outliers"] = r2
    rec["servo"] = runs
    return rec


# ----------------------------------------------------------------------------- aggregation

def _pct(x, p):
    x = [v for v in x if v is not None and np.isfinite(v)]
    return float(np.percentile(x, p)) if x else None


def _servo_summary(runs: list[dict]) -> dict:
    if not runs:
        return {"runs": 0}
    conv_steps = [r["steps"] for r in runs if r["converged"]]
    total_steps = sum(r["steps"] for r in runs)
    return {
        "runs": len(runs),
        "success": float(np.mean([r["converged"] for r in runs])),
        "true_success": float(np.mean([r["true_ok"] for r in runs])),
        "false_convergence": int(sum(r["converged"] and not r["true_ok"] for r in runs)),
        "final_true_median_px": _pct([r["final_true_px"] for r in runs], 50),
        "final_true_p90_px": _pct([r["final_true_px"] for r in runs], 90),
        "final_true_max_px": _pct([r["final_true_px"] for r in runs], 100),
        "steps_median": _pct(conv_steps, 50),
        "lost_step_fraction": sum(r["lost_steps"] for r in runs) / max(total_steps, 1),
        "jump_runs": int(sum(r["jump_steps"] > 0 for r in runs)),
        "jump_steps": int(sum(r["jump_steps"] for r in runs)),
        "errors": int(sum(bool(r["error"]) for r in runs)),
        "stalled": int(sum(r["stalled"] for r in runs)),
        "jump_latched": int(sum(r.get("jump_latched", False) for r in runs)),
        "peak_qdot": max(r["peak_qdot"] for r in runs),
    }


def summarise(recs: list[dict]) -> dict:
    """Statistics of one setting over its fits and servo runs."""
    ok = [r for r in recs if r["fit_ok"]]
    s: dict = {"fits": len(recs), "fit_failures": len(recs) - len(ok),
               "fit_errors": [r["fit_error"] for r in recs if not r["fit_ok"]]}
    if not ok:
        return s
    pooled = np.concatenate([r["_errors"] for r in ok])
    inj = sum(r["injected"] for r in ok)
    tp = sum(r["true_positives"] for r in ok)
    recalls = [r["recall"] for r in ok if r["recall"] is not None]
    s.update({
        "held_out_median_px": float(np.median(pooled)),
        "held_out_p90_px": float(np.percentile(pooled, 90)),
        "held_out_worst_fit_median_px": max(r["held_out"]["median"] for r in ok),
        "held_out_worst_fit_p90_px": max(r["held_out"]["p90"] for r in ok),
        "held_out_max_px": max(r["held_out"]["max"] for r in ok),
        "unpredicted": int(sum(r["held_out"]["unpredicted"] for r in ok)),
        "residual_median_px": _pct([r["residual_px"] for r in ok], 50),
        "injected": inj, "found": sum(r["found"] for r in ok), "true_positives": tp,
        "false_positives": sum(r["false_positives"] for r in ok),
        "images_per_fit": ok[0]["images"],
        "false_positive_mean_fraction": float(np.mean([r["false_positives"] / r["images"] for r in ok])),
        "false_positive_max_fraction": max(r["false_positives"] / max(r["observations"], 1) for r in ok),
        "recall": tp / inj if inj else None,
        "recall_min": min(recalls) if recalls else None,
        "fit_s_median": _pct([r["fit_s"] for r in ok], 50),
        "fit_s_max": _pct([r["fit_s"] for r in ok], 100),
        "fit_cpu_s_median": _pct([r["fit_cpu_s"] for r in ok], 50),
        "warned": int(sum(bool(r["warnings"]) for r in ok)),
        "broken": int(sum(r["broken"] for r in ok)),
        "broken_warned": int(sum(r["broken"] and bool(r["warnings"]) for r in ok)),
        "false_positive_fits_over_2pct": int(sum(r["false_positives"] > 0.02 * r["images"] for r in ok)),
        "servo": _servo_summary([x for r in ok for x in r["servo"]]),
    })
    with_out = [x["with_outliers"] for r in ok for x in r["servo"] if "with_outliers" in x]
    if with_out:
        s["servo_with_outliers"] = _servo_summary(with_out)
    return s


def combined_check(recs: list[dict]) -> list[dict]:
    """The issue's criterion per scene and draw: recall ≥ 90 %, false positives ≤ 2 % of the
    observations, held-out median ≤ 1.5 × the same data without outliers and missing markers."""
    by = {(r["scene"], r["draw"], Setting(r["sigma"], r["outliers"], r["missing"])): r for r in recs}
    rows = []
    for (scene, draw, s), r in sorted(by.items(), key=lambda kv: (kv[0][0], kv[0][1])):
        if s != COMBINED:
            continue
        base = by.get((scene, draw, BASE))
        row = {"scene": scene, "draw": draw, "fit_ok": r["fit_ok"]}
        if r["fit_ok"] and base and base["fit_ok"]:
            ratio = r["held_out"]["median"] / base["held_out"]["median"]
            fp_frac = r["false_positives"] / r["images"]  # of all marker images, as the test
            row.update(recall=r["recall"], false_positive_fraction=fp_frac,
                       base_median_px=base["held_out"]["median"], median_px=r["held_out"]["median"],
                       ratio=ratio, passed=bool(r["recall"] is not None and r["recall"] >= 0.9
                                                and fp_frac <= 0.02 and ratio <= 1.5))
        else:
            row["passed"] = False
        rows.append(row)
    return rows


# ----------------------------------------------------------------------------- main

def _pool_run(task):
    return run_task(task)


def main(quick: bool = False, jobs: int = 2, out: Path = RESULTS, dask: str | None = None) -> dict:
    run = Run(__file__)
    limit_process_blas()  # one BLAS thread, whatever the import order (projkin.threads)
    scenes = QUICK_SCENES if quick else SCENES
    draws = 1 if quick else 3
    n_targets = 6 if quick else 8
    settings = sorted({s for items in SWEEPS.values() for s in items})
    # Slow tasks first (outliers fit twice, heavy noise iterates longer) so the pool ends evenly.
    tasks = [(k, d, s, n_targets) for s in settings for k in scenes for d in range(draws)]
    tasks.sort(key=lambda t: (-(t[2].outliers > 0), -t[2].sigma, -t[2].missing))

    version = source_version("projkin")  # the library's files only, in the report's library line
    t_start = time.perf_counter()
    load_start = os.getloadavg()[0]
    recs = run_all(_pool_run, tasks, "robustness: fits + servo runs", jobs=jobs, dask=dask)
    wall = time.perf_counter() - t_start

    def select(s: Setting):
        return [r for r in recs if Setting(r["sigma"], r["outliers"], r["missing"]) == s]

    summaries = {s: summarise(select(s)) for s in settings}
    per_scene = {scene_name(k): {s.label: {"held_out_median_px": _pct([r["held_out"]["median"] for r in select(s)
                                                                         if r["fit_ok"] and r["scene"] == scene_name(k)], 50),
                                           "servo_success": _servo_summary([x for r in select(s) if r["fit_ok"]
                                                                            and r["scene"] == scene_name(k)
                                                                            for x in r["servo"]]).get("success")}
                                 for s in settings} for k in scenes}
    meta = run.meta()
    results = {
        "meta": meta,
        "machine": meta["machine"],
        "load_average": [load_start, os.getloadavg()[0]], "workers": "dask" if dask else jobs, "library": version,
        "quick": quick, "wall_s": wall, "scenes": [list(k) for k in scenes], "draws": draws,
        "targets_per_fit": n_targets, "servo_steps": SERVO_STEPS, "target_offset_rad": TARGET_OFFSET,
        "held_out": {"n": HELD_OUT_N, "max_offset_rad": HELD_OUT_OFFSET, "seed": HELD_OUT_SEED},
        "servo_config": {k: getattr(ServoConfig(), k) for k in ("law", "gain", "lam_0", "lam_inf", "dt",
                                                                 "max_qdot", "jump_px", "min_markers")},
        "sweeps": {name: [{"setting": asdict(s), "tol_px": s.tol_px, "summary": summaries[s]} for s in items]
                   for name, items in SWEEPS.items()},
        "combined_check": combined_check(recs),
        "per_scene": per_scene,
        "fits": [{k: v for k, v in r.items() if k != "_errors"} for r in
                 sorted(recs, key=lambda r: (r["scene"], r["draw"], r["sigma"], r["outliers"], r["missing"]))],
    }
    out.mkdir(parents=True, exist_ok=True)
    plots(results, out)
    write_report(results, out)
    write_json(out / "robustness.json", results, one_line="fits")  # a compact line per fit (its servo runs)
    if quick and wall > 180:
        print(f"warning: the quick run took {wall:.0f} s (> 180 s; 1-min load average {os.getloadavg()[0]:.1f})",
              file=sys.stderr)
    return results


# ----------------------------------------------------------------------------- plots

def plots(res: dict, out: Path) -> None:
    import cv2

    size = (640, 400)
    for name, (field, scale, xlabel) in SWEEP_X.items():
        items = res["sweeps"][name]
        x = [scale * it["setting"][field] for it in items]
        S = [it["summary"] for it in items]

        def get(key, sub=None, f=1.0):
            vals = []
            for s in S:
                d = s.get(sub, {}) if sub else s
                v = d.get(key)
                vals.append(None if v is None else f * v)
            return vals

        panels = [line_chart(None, "calibration: held-out error (100 configs, +-0.5 rad)", xlabel, "px", {
            "held-out median": (x, get("held_out_median_px")),
            "held-out p90": (x, get("held_out_p90_px")),
            "worst fit's median": (x, get("held_out_worst_fit_median_px")),
            "fit residual RMS": (x, get("residual_median_px")),
        }, logy=True, styles={"worst fit's median": {"thickness": 1}, "fit residual RMS": {"dashed": True}},
            ylim=(0.01, None), size=size)]
        servo = {"converged (measured < tol)": (x, get("success", "servo", 100)),
                 "converged, true error < tol": (x, get("true_success", "servo", 100))}
        if name == "outliers":
            servo["same outliers in servo images"] = (x, get("success", "servo_with_outliers", 100))
        panels.append(line_chart(None, f"servo success in {res['servo_steps']} periods (targets +-0.4 rad)",
                                 xlabel, "% of runs", servo, ylim=(0, 105), size=size,
                                 styles={"same outliers in servo images": {"dashed": True}}))
        panels.append(line_chart(None, "servo: true (noise-free) final image error", xlabel, "px", {
            "median": (x, get("final_true_median_px", "servo")),
            "p90": (x, get("final_true_p90_px", "servo")),
            "tolerance max(0.3, 3 sigma)": (x, [it["tol_px"] for it in items]),
        }, logy=True, styles={"tolerance max(0.3, 3 sigma)": {"dashed": True, "color": (120, 120, 120)}},
            size=size))
        if name == "outliers":
            recall = ", ".join("-" if s.get("recall") is None else f"{100 * s['recall']:.0f}" for s in S[1:])
            panels.append(line_chart(None, f"false positives (recall of injected: {recall} %)", xlabel,
                                     "% of the marker images per fit", {
                                         "mean over fits": (x, get("false_positive_mean_fraction", None, 100)),
                                         "worst fit": (x, get("false_positive_max_fraction", None, 100)),
                                     }, hlines=[(2.0, "issue's limit 2 %")], size=size))
        else:
            panels.append(line_chart(None, "fit time (shared machine: wall times noisy)", xlabel, "s", {
                "wall median": (x, get("fit_s_median")), "wall max": (x, get("fit_s_max")),
                "CPU median": (x, get("fit_cpu_s_median"))}, styles={"CPU median": {"dashed": True}},
                size=size))
        cv2.imwrite(str(out / f"robustness_{name}.png"), stack_images(panels, ncols=2))


# ----------------------------------------------------------------------------- report

def _f(v, fmt="{:.3f}"):
    return "–" if v is None else fmt.format(v)


def _pc(v):
    return "–" if v is None else f"{100 * v:.0f} %"


CALIB_HEADER = ("| setting | fits (failed) | held-out median [px] | p90 [px] | worst fit median / p90 [px] "
                f"| broken fits (> {BROKEN_PX:g} px) / with a warning | fits with a warning "
                "| fit residual [px] | outliers found / injected (recall) | false positives (fits > 2 %, max % of obs.) "
                "| fit time wall median / max, CPU median [s] |\n|---|---|---|---|---|---|---|---|---|---|---|")
SERVO_HEADER = ("| setting | tol [px] | runs | success | converged & true error < tol | true final error median / p90 / max [px] "
                "| periods to converge (median) | periods stopped: markers lost | runs (periods) stopped: image jump "
                "| runs stalled far from the target | of them latched in image-jump stops | max abs(q̇) [rad/s] |\n"
                "|---|---|---|---|---|---|---|---|---|---|---|---|")


def _calib_row(label: str, s: dict) -> str:
    if "held_out_median_px" not in s:
        return f"| {label} | {s['fits']} ({s['fit_failures']}) | – | – | – | – | – | – | – | – | – |"
    rec = f"{s['true_positives']} / {s['injected']} ({_pc(s['recall'])})" if s["injected"] else f"{s['found']} / 0"
    return (f"| {label} | {s['fits']} ({s['fit_failures']}) | {s['held_out_median_px']:.3f} | {s['held_out_p90_px']:.3f} | "
            f"{s['held_out_worst_fit_median_px']:.3f} / {s['held_out_worst_fit_p90_px']:.3f} | "
            f"{'**' if s['broken'] else ''}{s['broken']} / {s['broken_warned']}{'**' if s['broken'] else ''} | {s['warned']} | "
            f"{_f(s['residual_median_px'])} | "
            f"{rec} | {s['false_positives']} ({s['false_positive_fits_over_2pct']}, {100 * s['false_positive_max_fraction']:.1f} %) | "
            f"{s['fit_s_median']:.1f} / {s['fit_s_max']:.1f}, {s['fit_cpu_s_median']:.1f} |")


def _servo_row(label: str, tol: float, v: dict) -> str:
    if not v or not v.get("runs"):
        return f"| {label} | {tol:g} | 0 | – | – | – | – | – | – | – | – | – |"
    return (f"| {label} | {tol:g} | {v['runs']} | {_pc(v['success'])} | {_pc(v['true_success'])} | "
            f"{_f(v['final_true_median_px'])} / {_f(v['final_true_p90_px'])} / {_f(v['final_true_max_px'])} | "
            f"{_f(v['steps_median'], '{:.0f}')} | {100 * v['lost_step_fraction']:.1f} % | "
            f"{v['jump_runs']} ({v['jump_steps']}) | {v['stalled']} | {v.get('jump_latched', '–')} | {v['peak_qdot']:.2f} |")


def findings(res: dict) -> list[str]:
    """Automatic notes: where the calibration or the servo degrades (each setting once)."""
    notes, seen = [], set()
    base = next(it for it in res["sweeps"]["noise"] if it["setting"] == asdict(BASE))["summary"]
    false_conv = []
    for name in ("outliers", "missing", "noise", "combined"):
        for it in res["sweeps"][name]:
            st = Setting(**it["setting"])
            if st in seen:
                continue
            seen.add(st)
            s, lab = it["summary"], st.label
            if s.get("fit_failures"):
                notes.append(f"{lab}: {s['fit_failures']} of {s['fits']} calibrations failed "
                             f"({'; '.join(sorted(set(e.split(':')[0] for e in s['fit_errors'])))}).")
            if "held_out_median_px" not in s:
                continue
            if st.sigma == BASE.sigma and s["held_out_median_px"] > 1.5 * base["held_out_median_px"]:
                notes.append(f"{lab}: held-out median {s['held_out_median_px']:.3f} px is "
                             f"{s['held_out_median_px'] / base['held_out_median_px']:.1f}× the fault-free "
                             f"{base['held_out_median_px']:.3f} px.")
            if s["broken"]:
                notes.append(f"{lab}: **{s['broken']} of {s['fits']} fits broken** (held-out median > "
                             f"{BROKEN_PX:g} px; worst {s['held_out_worst_fit_median_px']:.0f} px) with a fit residual "
                             f"as small as the others' (median {s['residual_median_px']:.3f} px); "
                             f"{s['broken_warned']} of them carried a warning in the model ({s['warned']} fits of "
                             "this setting did).")
            elif s["held_out_worst_fit_median_px"] > 3 * s["held_out_median_px"]:
                notes.append(f"{lab}: one fit breaks away — worst fit's held-out median "
                             f"{s['held_out_worst_fit_median_px']:.3f} px vs {s['held_out_median_px']:.3f} px pooled "
                             f"({s['warned']} fits with a warning).")
            if s["false_positive_fits_over_2pct"]:
                notes.append(f"{lab}: {s['false_positive_fits_over_2pct']} of {s['fits']} fits rejected "
                             f"more than 2 % of the marker images wrongly (up to "
                             f"{100 * s['false_positive_max_fraction']:.1f} %; {s['false_positives']} false positives "
                             f"against {s['injected']} injected in all).")
            if s["injected"] and s["recall"] is not None and s["recall"] < 0.9:
                notes.append(f"{lab}: only {100 * s['recall']:.0f} % of the injected outliers found.")
            v = s["servo"]
            if v["success"] < 0.95:
                notes.append(f"{lab}: servo success {100 * v['success']:.0f} % ({v['stalled']} runs stalled; "
                             f"max abs(q̇) over all runs {v['peak_qdot']:.2f} rad/s).")
            if v["false_convergence"]:
                false_conv.append((lab, v["false_convergence"], v["runs"]))
            w = s.get("servo_with_outliers")
            if w and w["runs"]:
                notes.append(f"{lab}: with the same outliers in the servo's images, success "
                             f"{100 * w['success']:.0f} %; {w['jump_runs']} of {w['runs']} runs stopped on an image "
                             f"jump at least once ({w['jump_steps']} periods), {w.get('jump_latched', '?')} stayed stopped "
                             f"(latched); true final error median {_f(w['final_true_median_px'])} px, "
                             f"max {_f(w['final_true_max_px'], '{:.1f}')} px.")
    if false_conv:
        n = sum(k for _, k, _ in false_conv)
        notes.append(f"False convergence (the servo stopped on a lucky measurement below max(0.3, 3σ) while the "
                     f"true error was still above it): {n} runs in all, at most {max(k for _, k, _ in false_conv)} "
                     f"of {false_conv[0][2]} per setting ({'; '.join(lab for lab, _, _ in false_conv)}).")
    rows = res["combined_check"]
    failed = [r for r in rows if not r["passed"]]
    if failed:
        notes.append(f"The issue's check (σ = 0.5 px, 5 % outliers, 5 % missing) fails on {len(failed)} of {len(rows)} "
                     "scene draws: " + "; ".join(
                         f"{r['scene']} draw {r['draw']}" + (f" (ratio {r['ratio']:.2f}, false positives "
                                                            f"{100 * r['false_positive_fraction']:.1f} %)" if "ratio" in r else
                                                            " (fit failed)") for r in failed) + ".")
    else:
        notes.append(f"The issue's check (σ = 0.5 px, 5 % outliers, 5 % missing) holds on all {len(rows)} scene draws.")
    return notes


def _version_line(v: dict | None) -> str:
    if not v:
        return "Library version: not recorded."
    changed = ", ".join(f"`{c}`" for c in v["changed"]) or "none"
    return (f"Library: projkin at commit `{v['commit']}`, files changed in the working tree: {changed}; "
            f"sources digest `{v['sources_sha256']}` (sha256 of projkin/**/*.py). Every fit starts from the same "
            "OpenCV RNG state (`cv2.setRNGSeed(0)`, that of a fresh process): the robust fundamental matrix "
            "draws from it, so without the reset a fit depends on the fits run before it in the same process.")


def write_report(res: dict, out: Path) -> None:
    n_sc = len(res["scenes"])
    lines = [
        "# Robustness: outliers, missing markers, pixel noise",
        "",
        f"Generated by `benchmarks/robustness.py{' --quick' if res['quick'] else ''}` on {res['machine']}, "
        f"{res['workers']} worker process(es): {res['wall_s']:.0f} s wall; 1-min load average "
        f"{res['load_average'][0]:.1f} at the start, {res['load_average'][1]:.1f} at the end — the machine is "
        "shared with other processes, so fit times are noisy wall times (the CPU column is steadier).",
        "",
        _version_line(res.get("library")),
        "",
        f"**Scenes**: {', '.join(scene_name(k) for k in res['scenes'])}; {res['draws']} data draw(s) each "
        f"({n_sc * res['draws']} calibrations per setting), {res['targets_per_fit']} servo targets per calibration. "
        "Every seed is fixed and derived from (scene, draw, target): all settings see the same trial noise "
        "(scaled by σ), targets and servo noise.",
        "",
        "**Calibration**: trial motions of each joint alone about the reference (9 positions over ±0.6 rad, "
        "54 samples, 4 markers, 2 cameras = 432 marker images), Gaussian pixel noise σ per coordinate, then "
        "`projkin.sim.faults.corrupt`: each marker image independently becomes a gross outlier (moved 15–50 px "
        "in a random direction) or missing (NaN) with the given probability. `calibrate(trials)` with its defaults. "
        f"*Held-out error*: Euclidean pixel error of every marker image predicted at {res['held_out']['n']} random "
        f"configurations within ±{res['held_out']['max_offset_rad']} rad of the reference (seed "
        f"{res['held_out']['seed']}, as `projkin.sim.trials.held_out_errors`) against the noise-free simulator; "
        "median and 90th percentile pooled over all fits of the setting, and the worst single fit's. "
        "*Outliers found / injected*: rejected observations `model.outliers` that match an injected outlier "
        "(still seen) / injected; false positives are rejected observations that were not injected.",
        "",
        f"**Servo**: from the reference configuration to random targets within ±{res['target_offset_rad']} rad "
        f"(all markers visible; noise-free target images), default `ServoConfig` (law `{res['servo_config']['law']}`, "
        f"{res['servo_config']['dt']:g} s period, max {res['servo_config']['max_qdot']:g} rad/s, stops below "
        f"{res['servo_config']['min_markers']} markers per camera or on an image jump > {res['servo_config']['jump_px']:g} px) "
        "except `tol_px` = max(0.3, 3σ) px on the *measured* RMS error. Every period the simulator's images get the "
        "same noise σ and the same missing fraction (independently each period: flicker, not a lasting occlusion); "
        "no gross outliers, except in the second servo run of the outlier sweep. *Success*: the servo declared "
        f"convergence within {res['servo_steps']} periods. *True final error*: RMS over all markers and both cameras "
        "of the noise-free image at the final configuration against the target (runs that did not converge "
        "included, at their last configuration). A run whose measured error stays above "
        f"{STALL_FACTOR:g} × the tolerance without a 5 % improvement for {STALL_PERIODS} periods is ended early as "
        "*stalled* (a failure; this happens with broken models, where the servo barely moves, and when the servo "
        f"stays stopped on image jumps — *latched*: the run ended with ≥ {LATCH_PERIODS} image-jump stops in a row).",
        "",
    ]
    titles = {"outliers": "## Gross outliers in the trial images (σ = 0.5 px, none missing)",
              "missing": "## Missing marker images (σ = 0.5 px, no outliers)",
              "noise": "## Pixel noise (no outliers, none missing)"}
    for name in ("outliers", "missing", "noise"):
        items = res["sweeps"][name]
        lines += [titles[name], "", "Calibration:", "", CALIB_HEADER]
        for it in items:
            lines.append(_calib_row(Setting(**it["setting"]).label, it["summary"]))
        lines += ["", "Servo (measurements with the same noise and missing fraction):", "", SERVO_HEADER]
        for it in items:
            lines.append(_servo_row(Setting(**it["setting"]).label, it["tol_px"], it["summary"].get("servo", {})))
        if name == "outliers":
            lines += ["", "Servo with the same fraction of gross outliers in its images too (the servo's jump "
                      "check stops on implausible image motion):", "", SERVO_HEADER]
            for it in items[1:]:
                lines.append(_servo_row(Setting(**it["setting"]).label, it["tol_px"],
                                        it["summary"].get("servo_with_outliers", {})))
        lines += ["", f"![{name}](robustness_{name}.png)", ""]

    lines += ["## The issue's check: σ = 0.5 px, 5 % gross outliers, 5 % missing", "",
              "Per scene and draw: calibration succeeds, ≥ 90 % of the injected outliers found, false positives ≤ 2 % "
              "of the 432 marker images, held-out median ≤ 1.5 × that of the same data without faults.", "",
              "| scene | draw | recall | false positives | held-out median without / with faults [px] | ratio | passed |",
              "|---|---|---|---|---|---|---|"]
    for row in res["combined_check"]:
        if "ratio" in row:
            lines.append(f"| {row['scene']} | {row['draw']} | {_pc(row['recall'])} | "
                         f"{100 * row['false_positive_fraction']:.1f} % | {row['base_median_px']:.3f} / "
                         f"{row['median_px']:.3f} | {row['ratio']:.2f} | {'yes' if row['passed'] else '**no**'} |")
        else:
            lines.append(f"| {row['scene']} | {row['draw']} | – | – | – | – | **no** (fit failed) |")
    comb = res["sweeps"]["combined"][1]["summary"]
    lines += ["", CALIB_HEADER, _calib_row(COMBINED.label, comb), "", SERVO_HEADER,
              _servo_row(COMBINED.label, COMBINED.tol_px, comb.get("servo", {})),
              _servo_row(COMBINED.label + ", same outliers and missing in the servo's images", COMBINED.tol_px,
                         comb.get("servo_with_outliers", {})), ""]

    lines += ["## Per scene: held-out median [px] (median over draws) / servo success", "",
              "| setting | " + " | ".join(res["per_scene"]) + " |", "|---|" + "---|" * len(res["per_scene"])]
    labels = list(next(iter(res["per_scene"].values())))
    for lab in labels:
        cells = []
        for sc in res["per_scene"].values():
            c = sc[lab]
            cells.append(f"{_f(c['held_out_median_px'])} / {_pc(c['servo_success'])}")
        lines.append(f"| {lab} | " + " | ".join(cells) + " |")
    notes = findings(res)
    lines += ["", "## Findings (automatic)", "",
              "Thresholds: held-out median > 1.5× the fault-free base, a broken fit (held-out median > "
              f"{BROKEN_PX:g} px), a fit > 3× the pooled median, > 2 % false positives, < 90 % recall, servo "
              "success < 95 %.", ""] + ([f"- {n}" for n in notes] or ["- nothing degraded past the thresholds"]) + [""]
    write_markdown(out / "robustness.md", lines)  # its header names the machine, and the library line the commit


def cli() -> None:
    ap = parser(__doc__, quick="rx90 only, 1 draw, 6 targets (< 3 min on 2 cores)", jobs=2)
    ap.add_argument("--from-json", type=Path, default=None, metavar="FILE",
                    help="only rebuild the report and plots in --out from a robustness.json")
    a = ap.parse_args()
    if a.from_json:
        res = json.loads(a.from_json.read_text(encoding="utf-8"))
        a.out.mkdir(parents=True, exist_ok=True)
        plots(res, a.out)
        write_report(res, a.out)
    else:
        main(quick=a.quick, jobs=a.jobs, out=a.out, dask=a.dask)


if __name__ == "__main__":
    # Run as the module 'robustness', not as __main__, so the worker processes of --jobs/--dask import
    # its functions by name instead of unpickling copies of them.
    import robustness

    robustness.cli()
