"""Monte Carlo comparison: projkin's servo vs calibrated IK vs calibrated stereo IBVS vs Broyden UVS.

Every method servos the same random scenes (robots × rigs × targets, fixed seeds) on the same
plant: 10 Hz, the robot clips each joint at 1 rad/s (independently of each controller's own
limit), pixel noise σ on every image, targets drawn within ±offset rad of the reference
configuration, start at the reference. Methods:

- **projkin** — ``Servo(model, ...)`` with the default ``ServoConfig`` after ``calibrate`` on
  simulated trial motions (σ = 0.1 px, once per scene);
- **calibrated IK** — ``CalibratedIK``: the same ``Servo`` law and ``ServoConfig`` as projkin, on
  the metric model a calibrated system knows (exact or miscalibrated cameras and kinematics), so
  projkin vs calibrated IK measures the cost of not calibrating alone;
- **IBVS** — ``CalibratedIBVS`` with the exact (or a miscalibrated) calibration and the adaptive
  gain of ViSP's IBVS tutorials (λ₀ = 4, λ∞ = 0.4, λ'₀ = 30), evaluated on ‖e‖∞ of the
  normalised feature error (this project's variant);
- **IBVS x=‖J⁺e‖∞** — the same with the gain evaluated on ‖J⁺e‖∞, as ViSP's vpServo does;
- **Broyden** — ``BroydenUVS``: probe motions of each joint (n periods, counted), then rank-one
  updates, projkin's default gains.

No method stops at its own tolerance (tol_px = 0.01 for all): each runs the whole horizon and is
scored on the *true* (noise-free) RMS image error against the target. Sweeps: pixel noise σ,
target distance, miscalibration of the calibrated methods, and a race where every method runs
the same constant gain. Writes benchmarks/results/compare.md, compare.json and
PNG error envelopes; a progress bar on stderr.

    python benchmarks/compare.py [--quick] [--jobs 2] [--dask ADDRESS]
"""

from __future__ import annotations

import json
import os
import re
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from _common import RESULTS, Run, dumps, parser, write_markdown
from charts import rounded
from parallel import run_all
from projkin.baselines import (BroydenConfig, BroydenUVS, CalibratedIBVS, CalibratedIK, IBVSConfig, Miscalibration,
                               ScenePlant, run_loop)
from projkin.estimation.calibration import calibrate
from projkin.geometry.kinematics import predict
from projkin.control.servo import Servo
from projkin.control.config import ServoConfig
from projkin.sim.dynamics import DynamicPlant
from projkin.sim.scene import make_scene
from projkin.sim.trials import make_trials, observe_many, random_configurations
from projkin.threads import limit_process_blas

VISP_IBVS = "IBVS x=‖J⁺e‖∞"
METHODS = ("projkin", "calibrated IK", "IBVS", VISP_IBVS, "Broyden")
CALIBRATED = ("calibrated IK", "IBVS", VISP_IBVS)  # the methods a miscalibration changes
# Every method with the same constant gain λ = SAME_GAIN (1/s): λ·dt = 0.5 of the way per period.
SAME_GAIN = 5.0
SAME_GAIN_METHODS = tuple(f"{m} λ={SAME_GAIN:g}" for m in ("projkin", "calibrated IK", "IBVS", "Broyden"))
# Gain ablation on the main plant only: how much of the speed is the gain at the target?
ABLATION = ("projkin λ₀=4", "projkin λ∞=8", "IBVS λ₀=8")
# Noise sweep only: projkin with a stricter acceptance of the image-space IK (not the default).
NOISE_VARIANTS = ("projkin ik_accept_px=0.5",)
ALL_METHODS = METHODS + ABLATION + NOISE_VARIANTS + SAME_GAIN_METHODS
COLORS = {"projkin": (40, 110, 230), "calibrated IK": (30, 30, 30), "IBVS": (60, 160, 40),
          VISP_IBVS: (20, 200, 200), "Broyden": (200, 90, 150)}  # BGR
THRESHOLDS = (0.5, 0.2, 0.1)
TOL_PX = 0.01  # nobody stops early: every method servos the whole horizon
SUCCESS_PX = 1.0  # final true error (mean of the last 10 periods) below this
PLANT = {"dt": 0.1, "sigma": 0.1, "max_joint_speed": 1.0, "offset": 0.4}

# (robot, seed, random rig)
SCENES = [("rx90", 0, False), ("ur5", 0, False), ("rx90", 1, True), ("ur5", 2, True),
          ("random6r", 3, True), ("random6r", 4, True), ("random6r", 5, True), ("random6r", 6, True)]
QUICK_SCENES = [("rx90", 0, False), ("ur5", 2, True), ("random6r", 3, True)]

MISCAL = {
    "exact": Miscalibration(),
    "small": Miscalibration(focal_pct=0.5, cam_pos_mm=2, cam_rot_deg=0.2, dh_mm=0.5, dh_deg=0.1),
    "typical": Miscalibration(focal_pct=1, cam_pos_mm=5, cam_rot_deg=0.5, dh_mm=1, dh_deg=0.2),
    "large": Miscalibration(focal_pct=3, cam_pos_mm=10, cam_rot_deg=1, dh_mm=2, dh_deg=0.5),
    "focal 1% only": Miscalibration(focal_pct=1),
    "focal 3% only": Miscalibration(focal_pct=3),
    "camera 10 mm/1° only": Miscalibration(cam_pos_mm=10, cam_rot_deg=1),
    "DH 2 mm/0.5° only": Miscalibration(dh_mm=2, dh_deg=0.5),
}
QUICK_MISCAL = ("exact", "typical", "large")


@dataclass(frozen=True)
class Setting:
    """One point of a sweep: plant noise, target distance, miscalibration, plant dynamics.

    ``latency`` None is the kinematic plant; an integer N is ``DynamicPlant`` (rigid-body
    dynamics under 20 Hz PI velocity loops, torque limits, encoder steps) with N periods of
    command latency.
    """

    sigma: float = PLANT["sigma"]
    offset: float = PLANT["offset"]
    miscal: str = "exact"
    latency: int | None = None

    @property
    def label(self) -> str:
        plant = "kinematic plant" if self.latency is None else f"dynamic plant, latency {self.latency}"
        return f"σ={self.sigma:g} px, ±{self.offset:g} rad, calibration {self.miscal}, {plant}"


# ----------------------------------------------------------------------------- scenes and runs

@lru_cache(maxsize=None)
def scene_of(name: str, seed: int, random_rig: bool):
    return make_scene(name, rng=np.random.default_rng(seed), random_rig=random_rig)


def fit(scene_key) -> dict:
    """Calibrate projkin on simulated trial motions of a scene; model + fit quality."""
    name, seed, rr = scene_key
    scene = scene_of(*scene_key)
    t0 = time.perf_counter()
    model = calibrate(make_trials(scene, sigma=PLANT["sigma"], rng=np.random.default_rng(1000 + seed)))
    seconds = time.perf_counter() - t0
    q = random_configurations(scene, 50, max_offset=0.5, rng=np.random.default_rng(77))
    err = np.linalg.norm(np.stack(predict(model, q)) - np.stack(observe_many(scene, q)), axis=-1)
    return {"model": model, "fit_s": seconds, "residual_px": float(model.residual_rms_px),
            "held_out_px": float(np.sqrt(np.nanmean(err**2)))}


@lru_cache(maxsize=None)
def goals(scene_key, offset: float, n: int) -> np.ndarray:
    idx = SCENES.index(scene_key)
    return random_configurations(scene_of(*scene_key), n, max_offset=offset,
                                 rng=np.random.default_rng(5000 + 97 * idx + int(round(100 * offset))))


def make_controller(method: str, scene, model, tl, tr, miscal: Miscalibration):
    same = ServoConfig(tol_px=TOL_PX, gain="constant", lam=SAME_GAIN)
    if method == f"projkin λ={SAME_GAIN:g}":
        return Servo(model, tl, tr, same)
    if method == f"calibrated IK λ={SAME_GAIN:g}":
        return CalibratedIK.from_scene(scene, tl, tr, same, miscalibration=miscal)
    if method == f"IBVS λ={SAME_GAIN:g}":
        return CalibratedIBVS.from_scene(scene, tl, tr, IBVSConfig(tol_px=TOL_PX, gain="constant", lam=SAME_GAIN),
                                         miscalibration=miscal)
    if method == f"Broyden λ={SAME_GAIN:g}":
        return BroydenUVS(scene.robot.n_joints, tl, tr, BroydenConfig(tol_px=TOL_PX, gain="constant", lam=SAME_GAIN))
    if method == "calibrated IK":
        return CalibratedIK.from_scene(scene, tl, tr, ServoConfig(tol_px=TOL_PX), miscalibration=miscal)
    if method == VISP_IBVS:
        return CalibratedIBVS.from_scene(scene, tl, tr, IBVSConfig(tol_px=TOL_PX, gain_input="visp"),
                                         miscalibration=miscal)
    if method == "projkin":
        return Servo(model, tl, tr, ServoConfig(tol_px=TOL_PX))
    if method == "projkin λ₀=4":
        return Servo(model, tl, tr, ServoConfig(tol_px=TOL_PX, lam_0=4.0))
    if method == "projkin λ∞=8":  # flat gain 8: 0.8 of the way per period at every error
        return Servo(model, tl, tr, ServoConfig(tol_px=TOL_PX, lam_0=8.0, lam_inf=8.0))
    if method == "projkin ik_accept_px=0.5":
        return Servo(model, tl, tr, ServoConfig(tol_px=TOL_PX, ik_accept_px=0.5))
    if method == "IBVS":
        return CalibratedIBVS.from_scene(scene, tl, tr, IBVSConfig(tol_px=TOL_PX), miscalibration=miscal)
    if method == "IBVS λ₀=8":
        return CalibratedIBVS.from_scene(scene, tl, tr, IBVSConfig(tol_px=TOL_PX, lam_0=8.0), miscalibration=miscal)
    if method == "Broyden":
        return BroydenUVS(scene.robot.n_joints, tl, tr, BroydenConfig(tol_px=TOL_PX))
    raise ValueError(f"unknown method {method!r}")


def overshoot(e: np.ndarray) -> float:
    """Largest rise of the error after it first fell below 10 % of its start, relative to that
    start error (0: it never came back up) — the image-error overshoot of a run."""
    low = np.flatnonzero(e < 0.1 * e[0])
    if not low.size:
        return 0.0
    after = e[low[0]:]
    return float(max(0.0, (after.max() - e[low[0]]) / e[0]))


def first_below(e: np.ndarray, x: float) -> int | None:
    hit = np.flatnonzero(e < x)
    return int(hit[0]) if hit.size else None


def run_one(task) -> dict:
    """One closed-loop run; metrics and the true-error curve."""
    scene_key, target, method, setting, steps, model = task
    scene = scene_of(*scene_key)
    q_goal = goals(scene_key, setting.offset, target + 1)[target]
    tl, tr = scene.observe(q_goal)
    idx = SCENES.index(scene_key)
    miscal = MISCAL[setting.miscal]
    if not miscal.exact:  # a different (fixed) draw of the error directions per scene and target
        miscal = Miscalibration(**{**miscal.__dict__, "seed": 100 * idx + target})
    ctrl = make_controller(method, scene, model, tl, tr, miscal)
    q0 = scene.robot.q_reference.copy()
    # Common random numbers: every method sees the same noise sequence on a given run.
    rng = np.random.default_rng([idx, target, int(round(1000 * setting.sigma)), int(round(100 * setting.offset))])
    if setting.latency is None:
        plant = ScenePlant(scene, q0, dt=PLANT["dt"], sigma=setting.sigma,
                           max_joint_speed=PLANT["max_joint_speed"], rng=rng)
    else:
        plant = DynamicPlant(scene, q0, dt=PLANT["dt"], sigma=setting.sigma,
                             max_joint_speed=PLANT["max_joint_speed"], latency_periods=setting.latency, rng=rng)
    log = run_loop(ctrl, plant, steps)
    e = log.error_px
    conds = [c.cond for c in log.commands if np.isfinite(c.cond)]
    reasons = sorted({c.reason.split(":")[0] for c in log.commands if c.reason not in ("servoing", "converged")
                      and not c.reason.startswith("probing")})
    final = float(np.sqrt(np.mean(e[-10:] ** 2)))
    steps_rad = np.linalg.norm(np.diff(log.q, axis=0), axis=1)
    reach = first_below(e, 0.2)
    reach = len(steps_rad) if reach is None else reach
    return {
        "scene": f"{scene_key[0]}/{scene_key[1]}/{'random' if scene_key[2] else 'default'} rig",
        "target": target, "method": method, "sigma": setting.sigma, "offset": setting.offset,
        "miscal": setting.miscal, "latency": setting.latency, "start_px": float(e[0]),
        "overshoot": overshoot(e),
        **{f"it_{x:g}": first_below(e, x) for x in THRESHOLDS},
        "final_px": final, "success": bool(final < SUCCESS_PX),
        "path_rad": float(np.sum(steps_rad[:reach])),
        "travel_rad": float(np.sum(steps_rad)),
        "straight_rad": float(np.linalg.norm(q_goal - q0)),
        "worst_cond": float(max(conds)) if conds else float("nan"),
        "step_ms": [float(1e3 * np.median(log.step_s)), float(1e3 * np.max(log.step_s))],
        "stops": reasons,
        "probe_periods": scene.robot.n_joints if method == "Broyden" else 0,
        "curve": e.tolist(),
    }


# ----------------------------------------------------------------------------- aggregation

def summarise(runs: list[dict]) -> dict:
    """Per-method statistics of a list of runs."""
    out = {}
    for m in ALL_METHODS:
        rs = [r for r in runs if r["method"] == m]
        if not rs:
            continue
        s = {"runs": len(rs), "success": float(np.mean([r["success"] for r in rs]))}
        for x in THRESHOLDS:
            its = [r[f"it_{x:g}"] for r in rs if r[f"it_{x:g}"] is not None]
            s[f"reached_{x:g}"] = len(its)
            s[f"median_it_{x:g}"] = float(np.median(its)) if its else None
            s[f"mean_it_{x:g}"] = float(np.mean(its)) if its else None
        s["median_final_px"] = float(np.median([r["final_px"] for r in rs]))
        s["median_overshoot"] = float(np.median([r["overshoot"] for r in rs]))
        s["max_overshoot"] = float(np.max([r["overshoot"] for r in rs]))
        s["median_path_rad"] = float(np.median([r["path_rad"] for r in rs]))
        s["median_travel_rad"] = float(np.median([r["travel_rad"] for r in rs]))
        s["median_path_ratio"] = float(np.median([r["path_rad"] / max(r["straight_rad"], 1e-9) for r in rs]))
        conds = [r["worst_cond"] for r in rs if np.isfinite(r["worst_cond"])]
        s["median_worst_cond"] = float(np.median(conds)) if conds else None
        s["max_cond"] = float(np.max(conds)) if conds else None
        s["step_ms_median"] = float(np.median([r["step_ms"][0] for r in rs]))
        s["step_ms_max"] = float(np.max([r["step_ms"][1] for r in rs]))
        curves = np.array([r["curve"] for r in rs])
        s["envelope"] = {p: np.percentile(curves, p, axis=0).round(5).tolist() for p in (10, 50, 90)}
        out[m] = s
    return out


def paired(runs: list[dict], a: str, b: str, x: float) -> dict:
    """Run-by-run comparison of iterations to x px between methods a and b (same scene+target)."""
    key = lambda r: (r["scene"], r["target"])  # noqa: E731
    A = {key(r): r[f"it_{x:g}"] for r in runs if r["method"] == a}
    B = {key(r): r[f"it_{x:g}"] for r in runs if r["method"] == b}
    both = [(A[k], B[k]) for k in A if k in B and A[k] is not None and B[k] is not None]
    only_a = sum(1 for k in A if k in B and A[k] is not None and B[k] is None)
    only_b = sum(1 for k in A if k in B and A[k] is None and B[k] is not None)
    d = np.array([u - v for u, v in both]) if both else np.zeros(0)
    return {"pairs": len(both), "a_not_more": int(np.sum(d <= 0)), "a_fewer": int(np.sum(d < 0)),
            "mean_diff": float(d.mean()) if d.size else None, "only_a_reached": only_a, "only_b_reached": only_b,
            "a_mean": float(np.mean([u for u, _ in both])) if both else None,
            "b_mean": float(np.mean([v for _, v in both])) if both else None}


# ----------------------------------------------------------------------------- plots (OpenCV)

def plot_envelopes(path: Path, panels: list[tuple[str, dict]], steps: int, ncols: int = 1) -> None:
    """Error-vs-iteration envelopes (median line, 10–90 % band), log error axis, one panel per
    (title, {label: (summary with envelope, BGR colour)})."""
    import cv2

    W, H = 620, 380
    L, R, T, B = 70, 150, 34, 46
    nrows = (len(panels) + ncols - 1) // ncols
    img = np.full((nrows * H, ncols * W, 3), 255, np.uint8)
    lo, hi = -2.0, 3.0  # log10 px
    font = cv2.FONT_HERSHEY_SIMPLEX
    for k, (title, series) in enumerate(panels):
        ox, oy = (k % ncols) * W, (k // ncols) * H
        x0, x1, y0, y1 = ox + L, ox + W - R, oy + T, oy + H - B

        def X(i):
            return x0 + (x1 - x0) * i / steps

        def Y(v):
            v = np.log10(np.clip(v, 10**lo, 10**hi))
            return y1 - (y1 - y0) * (v - lo) / (hi - lo)

        for d in range(int(lo), int(hi) + 1):
            y = int(round(Y(10.0**d)))
            cv2.line(img, (x0, y), (x1, y), (225, 225, 225), 1)
            cv2.putText(img, f"{10.0**d:g}", (ox + 8, y + 4), font, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
        for x in THRESHOLDS:
            y = int(round(Y(x)))
            for xs in range(x0, x1, 8):
                cv2.line(img, (xs, y), (min(xs + 4, x1), y), (180, 180, 255), 1)
        for i in range(0, steps + 1, 10):
            x = int(round(X(i)))
            cv2.line(img, (x, y1), (x, y1 + 4), (60, 60, 60), 1)
            cv2.putText(img, str(i), (x - 8, y1 + 18), font, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
        cv2.rectangle(img, (x0, y0), (x1, y1), (60, 60, 60), 1)
        cv2.putText(img, "iteration (10 Hz)", (x0 + (x1 - x0) // 2 - 60, y1 + 36), font, 0.45, (30, 30, 30), 1, cv2.LINE_AA)
        cv2.putText(img, "px", (ox + 8, y0 - 10), font, 0.45, (30, 30, 30), 1, cv2.LINE_AA)
        cv2.putText(img, title, (x0, y0 - 12), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        for j, (label, (summary, colour)) in enumerate(series.items()):
            env = summary["envelope"]
            n = len(env[50])
            xs = [X(i) for i in range(n)]
            band = np.array([[xs[i], Y(env[90][i])] for i in range(n)] +
                            [[xs[i], Y(env[10][i])] for i in reversed(range(n))], np.int32)
            overlay = img.copy()
            cv2.fillPoly(overlay, [band], colour)
            cv2.addWeighted(overlay, 0.18, img, 0.82, 0, img)
            line = np.array([[xs[i], Y(env[50][i])] for i in range(n)], np.int32)
            cv2.polylines(img, [line], False, colour, 2, cv2.LINE_AA)
            ly = y0 + 16 + 20 * j
            cv2.line(img, (x1 + 10, ly - 4), (x1 + 30, ly - 4), colour, 2)
            cv2.putText(img, label, (x1 + 36, ly), font, 0.42, (30, 30, 30), 1, cv2.LINE_AA)
        cv2.putText(img, "median, 10-90%", (x1 + 10, y1 - 4), font, 0.38, (90, 90, 90), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), img)



# ----------------------------------------------------------------------------- main

def _pool_fit(key):
    return key, fit(key)


def _pool_run(task):
    return run_one(task)


def main(quick: bool = False, jobs: int = 1, steps: int | None = None, out: Path = RESULTS,
         dask: str | None = None) -> dict:
    run = Run(__file__)
    limit_process_blas()  # one BLAS thread, whatever the import order (projkin.threads)
    scenes = QUICK_SCENES if quick else SCENES
    n_targets = 2 if quick else 8
    steps = (60 if quick else 100) if steps is None else steps
    noise = (0.0, 0.1, 0.3, 0.5, 1.0)
    offsets = (0.1, 0.2, 0.4, 0.6)
    miscal = QUICK_MISCAL if quick else tuple(MISCAL)
    main_setting = Setting()
    sweeps = {
        "noise": [Setting(sigma=s) for s in noise],
        "distance": [Setting(offset=o) for o in offsets],
        "miscalibration": [Setting(miscal=m) for m in miscal],
        "dynamics": [Setting(latency=n) for n in (0, 1, 2)],
    }
    # The unique (setting, method) pairs to run: miscalibration only changes the calibrated methods.
    pairs = {(main_setting, m) for m in ALL_METHODS}
    for name, settings in sweeps.items():
        for s in settings:
            for m in METHODS + (NOISE_VARIANTS if name == "noise" else ()):
                pairs.add((s if (name != "miscalibration" or m in CALIBRATED) else main_setting, m))
    pairs = sorted(pairs, key=lambda j: (j[0].sigma, j[0].offset, j[0].miscal, -1 if j[0].latency is None else j[0].latency, j[1]))

    t_start = time.perf_counter()
    load_start = os.getloadavg()[0]
    fits = dict(run_all(_pool_fit, scenes, "calibrating", jobs=jobs, dask=dask))
    tasks = [(key, t, m, s, steps, fits[key]["model"]) for (s, m) in pairs for key in scenes for t in range(n_targets)]
    runs = run_all(_pool_run, tasks, "servoing  ", jobs=jobs, dask=dask)
    wall = time.perf_counter() - t_start

    def select(s: Setting):
        # projkin and Broyden use no calibration: they only ran with miscal "exact".
        return [r for r in runs if r["sigma"] == s.sigma and r["offset"] == s.offset and r["latency"] == s.latency
                and r["miscal"] == (s.miscal if r["method"] in CALIBRATED else "exact")]

    meta = run.meta()
    results = {
        "meta": meta,
        "machine": meta["machine"],
        "load_average": [load_start, os.getloadavg()[0]],
        "quick": quick, "steps": steps, "plant": PLANT, "tol_px": TOL_PX, "success_px": SUCCESS_PX,
        "scenes": [list(k) for k in scenes], "targets_per_scene": n_targets, "wall_s": wall,
        "fits": {f"{k[0]}/{k[1]}/{'random' if k[2] else 'default'} rig":
                 {kk: v for kk, v in f.items() if kk != "model"} for k, f in fits.items()},
        "ibvs_gain": {"lam_0": IBVSConfig.lam_0, "lam_inf": IBVSConfig.lam_inf, "lam_slope": IBVSConfig.lam_slope},
        "same_gain": SAME_GAIN,
        "projkin_config": {k: getattr(ServoConfig(), k) for k in ("law", "gain", "lam_0", "lam_inf", "lam_slope", "max_qdot")},
        "main": summarise(select(main_setting)),
        "paired_main": {f"{a} vs {b} @{x:g}px": paired(select(main_setting), a, b, x)
                        for a, b in (("projkin", "calibrated IK"), ("projkin", "IBVS"), ("projkin", VISP_IBVS),
                                     ("projkin", "Broyden"), ("calibrated IK", "IBVS"), ("IBVS", "Broyden"))
                        for x in THRESHOLDS},
        "paired_ablation": {f"{a} vs {b} @0.2px": paired(select(main_setting), a, b, 0.2)
                            for a, b in (("projkin", "IBVS λ₀=8"), ("projkin λ₀=4", "IBVS"),
                                         ("projkin λ∞=8", "IBVS λ₀=8"), ("projkin λ∞=8", "IBVS"))},
        "paired_same_gain": {f"{a} vs {b} @0.2px": paired(select(main_setting), a, b, 0.2)
                             for a, b in zip(SAME_GAIN_METHODS[:1] * 3, SAME_GAIN_METHODS[1:])},
        "sweeps": {name: [{"setting": s.__dict__, "summary": summarise(select(s))} for s in settings]
                   for name, settings in sweeps.items()},
        "runs": [{k: v for k, v in r.items() if k != "curve"} for r in runs],
    }
    out.mkdir(parents=True, exist_ok=True)
    write_report(results, out, quick)
    plots(results, out, steps)
    write_json(results, out / "compare.json")
    return results


def write_json(results: dict, path: Path) -> None:
    """compare.json: the summaries indented, the runs as a column table (one line per run)."""
    body = dict(results)
    runs = body.pop("runs")
    cols = list(runs[0]) if runs else []
    text = dumps(body).rstrip("\n")
    # Lists of numbers (the envelopes) on one line each.
    text = re.sub(r"\[\s+([-0-9.eE,\s]+?)\s+\]", lambda m: "[" + re.sub(r"\s+", "", m.group(1)) + "]", text)
    rows = ",\n  ".join(json.dumps(rounded([r[c] for c in cols]), separators=(",", ":"), ensure_ascii=False)
                        for r in runs)
    text = (text[:-2] + ',\n "runs": {"columns": ' + json.dumps(cols) + ', "rows": [\n  ' + rows + "\n ]}\n}\n")
    json.loads(text)  # well-formed
    path.write_text(text, encoding="utf-8")


def plots(results: dict, out: Path, steps: int) -> None:
    main_panel = ("main plant: sigma 0.1 px, +-0.4 rad targets, exact calibration",
                  {m: (results["main"][m], COLORS[m]) for m in METHODS})
    plot_envelopes(out / "compare.main.png", [main_panel], steps)
    panels = []
    for item in results["sweeps"]["noise"]:
        s = item["setting"]
        panels.append((f"pixel noise sigma = {s['sigma']:g} px", {m: (item["summary"][m], COLORS[m]) for m in METHODS}))
    plot_envelopes(out / "compare.noise.png", panels, steps, ncols=2)
    shades = [(60, 160, 40), (200, 160, 0), (0, 170, 200), (40, 40, 210), (160, 60, 160), (40, 80, 140),
              (120, 120, 120), (200, 80, 40)]
    panels = []
    for method in ("calibrated IK", "IBVS"):
        series = {"projkin": (results["main"]["projkin"], COLORS["projkin"])}
        for item, colour in zip(results["sweeps"]["miscalibration"], shades):
            series[f"{method.split()[-1]} {item['setting']['miscal']}"[:22]] = (item["summary"][method], colour)
        panels.append((f"{method} with miscalibrated cameras and kinematics", series))
    plot_envelopes(out / "compare.miscal.png", panels, steps)


def _fmt(v, f="{:.0f}"):
    return "–" if v is None else f.format(v)


def _row(label: str, s: dict, n: int) -> str:
    it = lambda x: f"{_fmt(s[f'median_it_{x:g}'])} ({_fmt(s[f'mean_it_{x:g}'], '{:.1f}')}) [{s[f'reached_{x:g}']}/{n}]"  # noqa: E731
    return (f"| {label} | {100 * s['success']:.0f} % | {it(0.5)} | {it(0.2)} | {it(0.1)} | "
            f"{s['median_final_px']:.3f} | {s['median_path_rad']:.2f} ({s['median_path_ratio']:.2f}×) | {s['median_travel_rad']:.2f} | "
            f"{_cond(s['median_worst_cond'])} / {_cond(s['max_cond'])} | {s['step_ms_median']:.2f} / {s['step_ms_max']:.1f} |")


def _cond(v):
    """A condition number: whole numbers up to a million, then as a power of ten."""
    return _fmt(v, "{:.0f}" if v is None or v < 1e6 else "{:.1e}")


HEADER = ("| method | success | it → 0.5 px | it → 0.2 px | it → 0.1 px | final error [px] | joint path to 0.2 px [rad] "
          "| total travel [rad] | worst cond(J) median / max | step [ms] median / max |\n|---|---|---|---|---|---|---|---|---|---|")


def _paired_table(pairs: dict) -> list[str]:
    """Markdown lines: run-by-run iterations to 0.2 px of method pairs (see `paired`)."""
    lines = ["", "| comparison | pairs | mean it → 0.2 px (first / second) | first ≤ second | only first / only second reached |",
             "|---|---|---|---|---|"]
    for key, p in pairs.items():
        lines.append(f"| {key.split(' @')[0]} | {p['pairs']} | {_fmt(p['a_mean'], '{:.1f}')} / {_fmt(p['b_mean'], '{:.1f}')} | "
                     f"{p['a_not_more']} | {p['only_a_reached']} / {p['only_b_reached']} |")
    return lines


def write_report(res: dict, out: Path, quick: bool) -> None:
    n = res["main"]["projkin"]["runs"]
    lines = [
        "# projkin vs calibrated IK vs calibrated IBVS vs Broyden UVS",
        "",
        f"Generated by `benchmarks/compare.py{' --quick' if quick else ''}` on {res['machine']} "
        f"({res['wall_s']:.0f} s wall; 1-min load average {res['load_average'][0]:.1f} at start, "
        f"{res['load_average'][1]:.1f} at the end — step times are wall times on a shared machine). {len(res['scenes'])} scenes (robot/seed/rig) × "
        f"{res['targets_per_scene']} targets, the same for every method; {res['steps']} control periods per run.",
        "",
        "**Plant** (identical for all): 10 Hz; the robot clips each joint at 1 rad/s (independently of "
        "each controller's own 1 rad/s limit, which scales the whole command); Gaussian pixel noise σ per "
        "coordinate on every measurement; start at the robot's reference configuration, targets drawn "
        "uniformly within ±offset rad per joint (all markers visible at start and target); noise-free target images.",
        "",
        "**Methods.** *projkin*: `Servo` with the default `ServoConfig` "
        f"(law `{res['projkin_config']['law']}`, gain `{res['projkin_config']['gain']}`, "
        f"λ₀ = {res['projkin_config']['lam_0']:g}, λ∞ = {res['projkin_config']['lam_inf']:g}, "
        f"λ'₀ = {res['projkin_config']['lam_slope']:g} /px) after `calibrate` on simulated trial motions "
        "(9 positions per joint, σ = 0.1 px, once per scene). *calibrated IK*: `CalibratedIK` — the same `Servo` "
        "law and `ServoConfig` as projkin on the metric model a calibrated system knows (true K, camera poses, "
        "kinematics and the plate on the flange): projkin vs calibrated IK is the cost of not calibrating, "
        "nothing else. *IBVS*: `CalibratedIBVS` — known K, camera poses "
        "and metric kinematics, point features in normalised coordinates, depth from stereo triangulation, "
        f"the adaptive gain of ViSP's IBVS tutorials (λ₀ = {res['ibvs_gain']['lam_0']:g}, λ∞ = {res['ibvs_gain']['lam_inf']:g}, "
        f"λ'₀ = {res['ibvs_gain']['lam_slope']:g}; `vpAdaptiveGain`'s own defaults are 1.666, 0.1666, 1.666) on "
        f"‖e‖∞ in normalised units (this project's variant); *{VISP_IBVS}*: the same gain on ‖J⁺e‖∞, as ViSP's "
        "`vpServo` evaluates it. *Broyden*: `BroydenUVS` — "
        "6 probe periods (0.05 rad per joint, **counted** in its iterations), then rank-one updates, "
        "projkin's default gains on the RMS pixel error.",
        "",
        f"**Scoring.** No method stops early (tolerance {res['tol_px']} px for all); every number is on the "
        "*true*, noise-free RMS image error (all markers, both cameras) against the target. "
        "*it → x px*: periods until the true error first falls below x — median (mean) over the runs that got "
        "there [runs that got there / runs]. *Final error*: RMS of the true error over the last 10 periods, "
        f"median over runs. *Success*: final error < {res['success_px']:g} px. *Joint path to 0.2 px*: joint "
        "travel Σ‖Δq‖ until the true error first falls below 0.2 px (the whole run if never), median (and its "
        "ratio to the straight joint-space distance start → goal); *total travel*: Σ‖Δq‖ over the whole run, "
        "including the motion the noise causes once there. *cond(J)*: of the "
        "Jacobian each method inverts (its own units). *Step*: controller wall time per period, median of "
        "per-run medians / worst single step (projkin's first step solves the goal configuration cold).",
        "",
        "## Main plant: σ = 0.1 px, targets within ±0.4 rad, exact calibration",
        "",
        HEADER,
    ]
    for m in METHODS:
        lines.append(_row(m, res["main"][m], n))
    lines += ["", "Run by run, iterations to the threshold on the runs where both methods reached it:", "",
              "| comparison | threshold | pairs | first ≤ second | first < second | mean it (first / second) | only first / only second reached |",
              "|---|---|---|---|---|---|---|"]
    for key, p in res["paired_main"].items():
        pair, x = key.split(" @")
        a, b = pair.split(" vs ")
        lines.append(f"| {a} vs {b} | {x} | {p['pairs']} | {p['a_not_more']} | {p['a_fewer']} | "
                     f"{_fmt(p['a_mean'], '{:.1f}')} / {_fmt(p['b_mean'], '{:.1f}')} | {p['only_a_reached']} / {p['only_b_reached']} |")
    pi, pb = res["paired_main"]["projkin vs IBVS @0.2px"], res["paired_main"]["projkin vs Broyden @0.2px"]
    holds_i = pi["pairs"] > 0 and pi["a_mean"] <= pi["b_mean"] and pi["only_b_reached"] == 0
    holds_b = pb["pairs"] > 0 and pb["a_mean"] < pb["b_mean"] and pb["only_b_reached"] == 0
    lines += ["", f"**Check — iterations to 0.2 px on the main plant, default `ServoConfig` gains:** projkin "
              f"{pi['a_mean']:.1f} vs calibrated IBVS {pi['b_mean']:.1f} (mean over the {pi['pairs']} runs both reached; "
              f"projkin ≤ IBVS on {pi['a_not_more']} of them; reached by projkin only: {pi['only_a_reached']}, by IBVS "
              f"only: {pi['only_b_reached']}) — {'holds' if holds_i else 'DOES NOT HOLD'}; projkin {pb['a_mean']:.1f} vs "
              f"Broyden {pb['b_mean']:.1f} ({pb['pairs']} runs; projkin fewer on {pb['a_fewer']}) — "
              f"{'holds' if holds_b else 'DOES NOT HOLD'}."]
    lines += ["", "![error envelopes, main plant](compare.main.png)", ""]
    lines += ["", "## Gain ablation (main plant): how much of the speed is the gain at the target?", "",
              "projkin's default `planned` gain goes straight to its goal at the speed limit and uses λ₀ only near the "
              "target (within 1 px or 3× the noise): there each period moves λ₀·dt of the remaining way, so λ₀ = 8 "
              f"is 0.8 per period, λ₀ = 4 (ViSP's tutorial value) 0.4; the default is λ₀ = "
              f"{res['projkin_config']['lam_0']:g}. λ∞ (default 2.5) only enters "
              "projkin's fallback eq-25 steps; for IBVS λ₀ is its gain at zero error. Same runs, only the named gain "
              "changed; the variants other than the default's own λ₀ are not defaults.", "",
              HEADER]
    for m in ("projkin", "projkin λ₀=4", "projkin λ∞=8", "IBVS", "IBVS λ₀=8"):
        lines.append(_row(m, res["main"][m], n))
    lines += _paired_table(res["paired_ablation"])
    lines += ["", f"## Same gain for all: constant λ = {res['same_gain']:g} /s (main plant)", "",
              f"Every method with `gain=\"constant\"`, λ = {res['same_gain']:g} /s (λ·dt = "
              f"{res['same_gain'] * res['plant']['dt']:g} of the remaining way per period); nothing else changed.", "",
              HEADER]
    for m in SAME_GAIN_METHODS:
        lines.append(_row(m, res["main"][m], n))
    lines += _paired_table(res["paired_same_gain"])
    titles = {"noise": "## Pixel noise sweep (targets ±0.4 rad, exact calibration)",
              "distance": "## Target distance sweep (σ = 0.1 px, exact calibration)",
              "miscalibration": "## Miscalibration sweep of the calibrated methods (σ = 0.1 px, targets ±0.4 rad)",
              "dynamics": "## Plant with dynamics and command latency (σ = 0.1 px, targets ±0.4 rad, exact calibration)"}
    for name, items in res["sweeps"].items():
        lines += ["", titles[name], ""]
        if name == "miscalibration":
            lines += ["Miscalibration magnitudes (directions and signs drawn per scene and target): "
                      + "; ".join(f"*{k}*: {MISCAL[k].label()}" for k in (i["setting"]["miscal"] for i in items)) + ".",
                      "projkin and Broyden use no calibration; their main-plant rows are repeated for reference.", ""]
        lines.append(HEADER.replace("| method |", "| setting | method |").replace("|---|", "|---|---|", 1))
        for item in items:
            s = item["setting"]
            tag = {"noise": f"σ = {s['sigma']:g} px", "distance": f"±{s['offset']:g} rad",
                   "miscalibration": s["miscal"], "dynamics": f"latency {s['latency']}"}[name]
            methods = {"miscalibration": CALIBRATED, "noise": METHODS + NOISE_VARIANTS}.get(name, METHODS)
            for m in methods:
                lines.append(_row(f"{tag} | {m}", item["summary"][m], item["summary"][m]["runs"]))
        if name == "miscalibration":
            for m in ("projkin", "Broyden"):
                lines.append(_row(f"(no calibration) | {m}", res["main"][m], n))
        if name == "dynamics":
            lines += ["", "The dynamic plant (`projkin.sim.dynamics.DynamicPlant`): Pinocchio forward dynamics (ABA) of "
                      "the arm (links without inertial data get rod inertias) under per-joint PI velocity loops on "
                      "torque at 1 kHz (20 Hz bandwidth, gravity feed-forward, effort limits), encoders quantised to "
                      "2π/2¹⁷ rad, each command applied *latency* periods after it was sent. No controller is told "
                      "the latency. Image-error overshoot (rise after the error first fell below 10 % of its start, "
                      "relative to the start; median / max over runs): "
                      + "; ".join(f"latency {item['setting']['latency']}: " + ", ".join(
                          f"{m} {item['summary'][m]['median_overshoot']:.2f}/{item['summary'][m]['max_overshoot']:.2f}"
                          for m in METHODS) for item in items) + "."]
        if name == "noise":
            lines += ["", "*projkin ik_accept_px=0.5* is not the default: the same servo with "
                      "`ServoConfig(ik_accept_px=0.5)` (the default is 2 px). A cold image-space IK solve that "
                      "ends above this error is taken for a local minimum and retried from random starts; at "
                      "0.5 px noise and more the measured goal is inconsistent by about that much, so the strict "
                      "setting rejects good solutions and a few runs stall.",
                      "", "![error envelopes vs noise](compare.noise.png)"]
        if name == "miscalibration":
            lines += ["", "![miscalibration](compare.miscal.png)"]
    lines += ["", "## projkin's calibrations", "", "| scene | fit time [s] | residual RMS [px] | held-out RMS [px] |",
              "|---|---|---|---|"]
    for k, f in res["fits"].items():
        lines.append(f"| {k} | {f['fit_s']:.1f} | {f['residual_px']:.3f} | {f['held_out_px']:.3f} |")
    stops = {}
    for r in res["runs"]:
        for s in r["stops"]:
            stops[(r["method"], s)] = stops.get((r["method"], s), 0) + 1
    if stops:
        lines += ["", "Safety stops seen (runs with at least one period stopped): "
                  + ", ".join(f"{m}: {s} ({c})" for (m, s), c in sorted(stops.items())) + "."]
    write_markdown(out / "compare.md", lines, res.get("meta"))


def cli() -> None:
    p = parser(__doc__, quick="3 scenes × 2 targets, 60 periods, 3 miscalibration levels (< 2 min)",
               jobs=min(2, os.cpu_count() or 1))
    p.add_argument("--steps", type=int, default=None, help="control periods per run (100; 60 with --quick)")
    a = p.parse_args()
    main(a.quick, a.jobs, a.steps, a.out, a.dask)
    print((a.out / "compare.md").read_text())


if __name__ == "__main__":
    # Run as the module 'compare', not as __main__, so the worker processes of --jobs/--dask import
    # its functions by name instead of unpickling copies of them.
    import compare

    compare.cli()
