"""The servo's settle: what it costs in periods and gains in accuracy, beside the servo without it.

The scenes, models and targets of ``speed_limit.py`` (±0.4 rad from the reference
configuration, 10 Hz, 1 rad/s per joint), on the kinematic plant and the dynamic one with one
period of command latency the servo is not told. Each run stops at the servo's first *converged*
answer (at most 150 periods), with the default ``ServoConfig`` except ``tol_px = max(0.25, 3σ)``
(a tolerance the measured error can reach: its noise alone is √2·σ px RMS) and
``settle_periods`` 20 (the default) or 0 (no settle: converged at the first measured error below
``tol_px``). The same noise draws for both. Reported: runs converged, periods (median / worst),
of them the settle's, and the true (noise-free) RMS image error where the run stopped
(median / 90th percentile / worst).

    python benchmarks/settle.py [--quick] [--jobs 2]

Writes benchmarks/results/settle.md and settle.json (settle_quick.* with --quick).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from _common import RESULTS, Run, parser, stem, write_json, write_markdown
from parallel import run_all
from speed_limit import DT, SCENES, SPEED, scene_and_model
from projkin.baselines import ScenePlant
from projkin.baselines.plant import rms_error
from projkin.control.servo import Servo
from projkin.control.config import ServoConfig
from projkin.sim.dynamics import DynamicPlant
from projkin.sim.trials import random_configurations
from projkin.threads import limit_process_blas

PLANTS = ("kinematic", "dynamic, latency 1")
SIGMAS = (0.1, 0.5, 1.0)
SETTLES = (0, 20)
OFFSET, STEPS = 0.4, 150


def tol_for(sigma: float) -> float:
    return max(0.25, 3.0 * sigma)


def run_one(task) -> dict:
    key, target, plant_name, sigma, settle = task
    scene, model = scene_and_model(key)
    idx = SCENES.index(key)
    goal = random_configurations(scene, target + 1, max_offset=OFFSET,
                                 rng=np.random.default_rng(9000 + 31 * idx))[target]
    tl, tr = scene.observe(goal)
    q0 = scene.robot.q_reference.copy()
    rng = np.random.default_rng([idx, target, int(1000 * sigma)])  # the same draws with and without
    if plant_name == "kinematic":
        plant = ScenePlant(scene, q0, dt=DT, sigma=sigma, max_joint_speed=SPEED, rng=rng)
    else:
        plant = DynamicPlant(scene, q0, dt=DT, sigma=sigma, max_joint_speed=SPEED, latency_periods=1, rng=rng)
    servo = Servo(model, tl, tr, ServoConfig(tol_px=tol_for(sigma), settle_periods=settle))
    converged, settling, periods = False, 0, STEPS
    for k in range(STEPS):
        cmd = servo.step(*plant.read())
        settling += "settling" in cmd.reason
        if cmd.converged:
            converged, periods = True, k + 1
            break
        plant.command(cmd.qdot)
    return {"scene": f"{key[0]}/{key[1]}", "target": target, "plant": plant_name, "sigma": sigma,
            "settle_periods": settle, "converged": converged, "periods": periods, "settling": settling,
            "true_px": rms_error(*plant.true_images(), tl, tr), "measured_px": float(cmd.error_px)}


def summarise(rs: list[dict]) -> dict:
    done = [r for r in rs if r["converged"]]
    true = np.array([r["true_px"] for r in done]) if done else np.full(1, np.nan)
    return {"runs": len(rs), "converged": len(done),
            "periods_median": float(np.median([r["periods"] for r in done])) if done else None,
            "periods_max": max((r["periods"] for r in done), default=None),
            "settling_median": float(np.median([r["settling"] for r in done])) if done else None,
            "true_median_px": float(np.median(true)), "true_p90_px": float(np.percentile(true, 90)),
            "true_max_px": float(np.max(true))}


def main(quick: bool = False, jobs: int = 1, dask: str | None = None, out: Path = RESULTS) -> dict:
    run = Run(__file__)
    limit_process_blas()
    n_targets = 3 if quick else 10
    tasks = [(k, t, p, s, st) for k in SCENES for t in range(n_targets) for p in PLANTS for s in SIGMAS
             for st in SETTLES]
    t0 = time.perf_counter()
    runs = run_all(run_one, tasks, "settle", jobs=jobs, dask=dask)
    groups = {}
    for r in runs:
        groups.setdefault((r["plant"], r["sigma"], r["settle_periods"]), []).append(r)
    meta = run.meta()
    res = {"machine": meta["machine"],
           "wall_s": time.perf_counter() - t0, "quick": quick, "targets_per_scene": n_targets,
           "scenes": [list(k) for k in SCENES],
           "groups": [{"plant": k[0], "sigma": k[1], "tol_px": tol_for(k[1]), "settle_periods": k[2], **summarise(v)}
                      for k, v in sorted(groups.items(), key=lambda kv: (PLANTS.index(kv[0][0]), kv[0][1:]))],
           "runs": runs}
    name = stem("settle", quick)
    write_json(out / f"{name}.json", res, meta)
    print(write_markdown(out / f"{name}.md", report(res), meta).read_text())
    return res


def _f(v, fmt="{:.0f}"):
    return "–" if v is None else fmt.format(v)


def report(res: dict) -> str:
    n = len(res["scenes"]) * res["targets_per_scene"]
    lines = ["# The servo's settle (`benchmarks/settle.py`)", "",
             f"{len(res['scenes'])} scenes ({', '.join('/'.join(map(str, s[:2])) for s in res['scenes'])}) × "
             f"{res['targets_per_scene']} targets within ±{OFFSET:g} rad of the reference configuration, {n} runs per "
             f"row, 10 Hz, {SPEED:g} rad/s per joint, default `ServoConfig` except `tol_px` = max(0.25, 3σ) and "
             "`settle_periods` (20 = the default; 0 = converged at the first measured error below `tol_px`); the "
             "same noise draws in both. Each run stops at the first converged answer (at most "
             f"{STEPS} periods). *Periods*: median / worst, and of them the settle's (median). *True error*: "
             "the noise-free RMS image error where the run stopped (median / 90th percentile / worst). "
             f"Machine: {res['machine']}; {res['wall_s']:.0f} s wall.", "",
             "| plant | σ [px] | tol_px | settle_periods | converged | periods | settle periods | "
             "true error [px] median / p90 / worst |",
             "|---|--:|--:|--:|--:|--:|--:|--:|"]
    for g in res["groups"]:
        lines.append(f"| {g['plant']} | {g['sigma']:g} | {g['tol_px']:g} | {g['settle_periods']} | "
                     f"{g['converged']}/{g['runs']} | {_f(g['periods_median'])} / {_f(g['periods_max'])} | "
                     f"{_f(g['settling_median'])} | {g['true_median_px']:.3f} / {g['true_p90_px']:.3f} / "
                     f"{g['true_max_px']:.3f} |")
    return "\n".join(lines) + "\n"


def cli() -> None:
    a = parser(__doc__, quick="3 targets per scene", jobs=1).parse_args()
    main(a.quick, a.jobs, a.dask, a.out)


if __name__ == "__main__":
    cli()
