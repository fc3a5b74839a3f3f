"""Servo at the robot's limit: periods to 0.2 px against the plant's bound, and step times.

The fewest periods any controller can need is the plant's bound, ceil(max|Δq| / (v_max · dt)):
the largest joint motion at full speed. For every run this script divides the periods projkin's
servo needed to bring the true (noise-free) RMS image error below 0.2 px by that bound, for the
default gain ("planned": straight to the verified IK goal at the speed limit) and the adaptive
schedule it replaced, on three plants: the kinematic one (each joint clipped at 1 rad/s) and the
dynamic one (`projkin.sim.dynamics.DynamicPlant`: rigid-body dynamics under PI velocity loops)
with 1 and 2 periods of command latency that the servo is not told. Image-error overshoot (the
rise after the error first fell below 10 % of its start, relative to the start) and the success
at σ = 0.5 and 1 px are reported beside it, and the controller's CPU time per step measured
inside these loops (``time.thread_time``, one BLAS thread: steady on a shared machine; the first,
cold step apart from the warm ones). ``--lam-0`` sets λ₀ of both gains.

    python benchmarks/speed_limit.py [--quick] [--jobs 2] [--dask ADDRESS]

Writes benchmarks/results/speed_limit.md and speed_limit.json.
"""

from __future__ import annotations

import os
import time
from functools import lru_cache
from pathlib import Path

import numpy as np

from _common import RESULTS, Run, parser, write_json, write_markdown
from parallel import run_all
from projkin.baselines import ScenePlant, run_loop
from projkin.estimation.calibration import calibrate
from projkin.control.servo import Servo
from projkin.control.config import ServoConfig
from projkin.sim.dynamics import DynamicPlant
from projkin.sim.scene import make_scene
from projkin.sim.trials import make_trials, random_configurations
from projkin.threads import limit_process_blas

SCENES = [("rx90", 0, False), ("ur5", 2, True), ("random6r", 3, True)]
GAINS = ("planned", "adaptive")
PLANTS = ("kinematic", "dynamic, latency 1", "dynamic, latency 2")
DT, SPEED, REACH_PX, SUCCESS_PX, STEPS = 0.1, 1.0, 0.2, 1.0, 80


@lru_cache(maxsize=None)
def scene_and_model(key):
    name, seed, rr = key
    scene = make_scene(name, rng=np.random.default_rng(seed), random_rig=rr)
    model = calibrate(make_trials(scene, sigma=0.1, rng=np.random.default_rng(1000 + seed)))
    return scene, model


def overshoot(e: np.ndarray) -> float:
    low = np.flatnonzero(e < 0.1 * e[0])
    if not low.size:
        return 0.0
    return float(max(0.0, (e[low[0]:].max() - e[low[0]]) / e[0]))


def run_one(task) -> dict:
    key, offset, target, gain, plant_name, sigma, lam_0 = task
    scene, model = scene_and_model(key)
    idx = SCENES.index(key)
    goal = random_configurations(scene, target + 1, max_offset=offset,
                                 rng=np.random.default_rng(7000 + 31 * idx + int(100 * offset)))[target]
    tl, tr = scene.observe(goal)
    q0 = scene.robot.q_reference.copy()
    rng = np.random.default_rng([idx, target, int(100 * offset), int(1000 * sigma)])
    if plant_name == "kinematic":
        plant = ScenePlant(scene, q0, dt=DT, sigma=sigma, max_joint_speed=SPEED, rng=rng)
    else:
        plant = DynamicPlant(scene, q0, dt=DT, sigma=sigma, max_joint_speed=SPEED,
                             latency_periods=int(plant_name[-1]), rng=rng)
    cfg = ServoConfig(tol_px=0.01, gain=gain) if lam_0 is None else ServoConfig(tol_px=0.01, gain=gain, lam_0=lam_0)
    log = run_loop(Servo(model, tl, tr, cfg), plant, STEPS)
    e = log.error_px
    latency = 0 if plant_name == "kinematic" else int(plant_name[-1])
    # The plant's bound; a command latency adds its periods to any controller's.
    bound = max(1, int(np.ceil(np.abs(goal - q0).max() / (SPEED * DT) - 1e-9))) + latency
    hit = np.flatnonzero(e < REACH_PX)
    return {"scene": f"{key[0]}/{key[1]}", "offset": offset, "target": target, "gain": gain, "plant": plant_name,
            "sigma": sigma, "bound": bound, "periods": int(hit[0]) if hit.size else None,
            "ratio": float(hit[0] / bound) if hit.size else None,
            "final_px": float(np.sqrt(np.mean(e[-10:] ** 2))), "overshoot": overshoot(e),
            "cold_ms": float(1e3 * log.step_cpu_s[0]), "warm_ms": (1e3 * log.step_cpu_s[1:]).tolist()}


def summarise(rs: list[dict]) -> dict:
    ratios = [r["ratio"] for r in rs if r["ratio"] is not None]
    warm = np.concatenate([r["warm_ms"] for r in rs]) if rs else np.zeros(0)
    return {"runs": len(rs), "reached": len(ratios),
            "ratio_mean": float(np.mean(ratios)) if ratios else None,
            "ratio_median": float(np.median(ratios)) if ratios else None,
            "ratio_worst": float(np.max(ratios)) if ratios else None,
            "success": float(np.mean([r["final_px"] < SUCCESS_PX for r in rs])),
            "final_median_px": float(np.median([r["final_px"] for r in rs])),
            "overshoot_median": float(np.median([r["overshoot"] for r in rs])),
            "overshoot_max": float(np.max([r["overshoot"] for r in rs])),
            "cold_ms_median": float(np.median([r["cold_ms"] for r in rs])),
            "cold_ms_p99": float(np.percentile([r["cold_ms"] for r in rs], 99)),
            "warm_ms_median": float(np.median(warm)), "warm_ms_p99": float(np.percentile(warm, 99))}


def main(quick: bool = False, jobs: int = 1, dask: str | None = None, out: Path = RESULTS,
         lam_0: float | None = None) -> dict:
    run = Run(__file__)
    limit_process_blas()  # one BLAS thread, whatever the import order (projkin.threads)
    n_targets = 3 if quick else 10
    offsets = (0.4, 0.8)
    tasks = [(k, o, t, g, p, 0.1, lam_0) for k in SCENES for o in offsets for t in range(n_targets)
             for g in GAINS for p in PLANTS]
    tasks += [(k, 0.4, t, g, "kinematic", s, lam_0) for k in SCENES for t in range(n_targets) for g in GAINS
              for s in (0.5, 1.0)]
    t0 = time.perf_counter()
    runs = run_all(run_one, tasks, "speed limit", jobs=jobs, dask=dask)
    groups = {}
    for r in runs:
        groups.setdefault((r["plant"], r["sigma"], r["offset"], r["gain"]), []).append(r)
    meta = run.meta()
    res = {"machine": meta["machine"],
           "wall_s": time.perf_counter() - t0, "quick": quick, "targets_per_scene": n_targets,
           "lam_0": ServoConfig().lam_0 if lam_0 is None else lam_0,
           "scenes": [list(k) for k in SCENES],
           "groups": [{"plant": k[0], "sigma": k[1], "offset": k[2], "gain": k[3], **summarise(v)}
                      for k, v in sorted(groups.items(), key=lambda kv: (PLANTS.index(kv[0][0]), kv[0][1:]))],
           "runs": [{k: v for k, v in r.items() if k != "warm_ms"} for r in runs]}
    write_json(out / "speed_limit.json", res, meta)
    write_report(res, out / "speed_limit.md", meta)
    return res


def _f(v, fmt="{:.2f}"):
    return "–" if v is None else fmt.format(v)


def write_report(res: dict, path: Path, meta: dict | None = None) -> None:
    n = len(res["scenes"]) * res["targets_per_scene"]
    lines = ["# Servo at the robot's limit (`benchmarks/speed_limit.py`)", "",
             f"{len(res['scenes'])} scenes ({', '.join('/'.join(map(str, s[:2])) for s in res['scenes'])}) × "
             f"{res['targets_per_scene']} targets per offset, start at the reference configuration, 10 Hz, each "
             f"joint at most {SPEED:g} rad/s, {STEPS} periods. *Periods / bound*: periods until the true RMS image "
             f"error first falls below {REACH_PX} px, divided by the plant's bound ceil(max|Δq| / (v·dt)) — 1.00 is "
             "the fastest any controller can be; on the dynamic plant the latency's periods are added to the bound, "
             "and the drives' torque limits make it unreachable. *Reached*: runs that got "
             f"below {REACH_PX} px. *Success*: final error (last 10 periods) below {SUCCESS_PX:g} px. *Overshoot*: "
             "rise of the image error after it first fell below 10 % of its start, relative to the start "
             "(median / max). *Steps*: the controller's CPU time per step inside these loops (`time.thread_time`, "
             "one BLAS thread), the first (cold: image-space IK with random starts) apart from the warm ones. "
             f"λ₀ = {res.get('lam_0', 8.0):g}. "
             f"Machine: {res['machine']}; {res['wall_s']:.0f} s wall (a shared machine: times are noisy).", "",
             "| plant | σ [px] | targets | gain | reached | periods / bound: mean / median / worst | success | "
             "final error [px] | overshoot | cold step [ms] median / p99 | warm step [ms] median / p99 |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for g in res["groups"]:
        lines.append(f"| {g['plant']} | {g['sigma']:g} | ±{g['offset']:g} rad | {g['gain']} | {g['reached']}/{g['runs']} | "
                     f"{_f(g['ratio_mean'])} / {_f(g['ratio_median'])} / {_f(g['ratio_worst'])} | "
                     f"{100 * g['success']:.0f} % | {g['final_median_px']:.3f} | "
                     f"{g['overshoot_median']:.2f} / {g['overshoot_max']:.2f} | "
                     f"{g['cold_ms_median']:.1f} / {g['cold_ms_p99']:.1f} | {g['warm_ms_median']:.2f} / {g['warm_ms_p99']:.2f} |")
    lines += ["", f"{n} runs per row unless fewer targets were drawn. The adaptive rows are the schedule of the paper's "
              f"Fig 6 (λ₀ = {res.get('lam_0', 8.0):g} near, λ∞ = 2.5 far from the target), kept as `--gain adaptive`."]
    write_markdown(path, lines, meta)


def cli() -> None:
    ap = parser(__doc__, quick="3 targets per scene and offset (about a minute)", jobs=min(2, os.cpu_count() or 1))
    ap.add_argument("--lam-0", type=float, default=None, help="λ₀ of both gains (default: ServoConfig's)")
    a = ap.parse_args()
    main(a.quick, a.jobs, a.dask, a.out, a.lam_0)
    print((a.out / "speed_limit.md").read_text())


if __name__ == "__main__":
    import speed_limit  # by name, so worker processes import it rather than unpickle copies

    speed_limit.cli()
