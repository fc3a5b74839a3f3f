"""Redundant arms: the servo's joint motion against the straight line to the goal configuration.

A 7-joint arm has a one-dimensional self-motion the images do not see; of the configurations
with the target images the servo should take the one nearest where it starts (least joint
motion). For each arm (fitted model: trial motions at σ = 0.1 px, `calibrate`), seed and rig
(default and random), four targets within ±0.4 rad of the reference, servo on σ-noisy images
(0.3 px tolerance, ≤ 100 periods). motion = joint path length / ‖q_goal − q0‖; below 1 means a
solution nearer the start than the goal configuration itself. Every case has its own random
generator (seed, rig): one case's servo periods do not change the next case's rig.
Writes benchmarks/results/redundant_motion.{md,json}.

    python benchmarks/redundant_motion.py [--robots panda xarm7] [--seeds 12]
"""

from __future__ import annotations

import argparse

import numpy as np

from _common import Run, commit_label, parser, write_json, write_markdown
from generality import servo_run  # the same servo run as the generality table's
from projkin.estimation.calibration import calibrate
from projkin.sim.scene import make_scene
from projkin.sim.trials import make_trials, random_configurations


def main(args: argparse.Namespace) -> None:
    run = Run(__file__)
    rows = []
    for name in args.robots:
        runs = []
        for seed in range(args.seeds):
            for random_rig in (False, True):
                rng = np.random.default_rng([seed, int(random_rig), 7])
                scene = make_scene(name, rng=rng, random_rig=random_rig)
                model = calibrate(make_trials(scene, sigma=args.sigma, rng=rng))
                q0 = scene.robot.q_reference.copy()
                for j, q_goal in enumerate(random_configurations(scene, args.targets, max_offset=0.4, rng=rng)):
                    r = servo_run(scene, model, q0, q_goal, args.sigma, rng)
                    runs.append({"seed": seed, "rig": "random" if random_rig else "default", "target": j, **r})
            print(f"{name} seed {seed}: motion ≤ {max(r['motion_ratio'] for r in runs):.2f}×", flush=True)
        m = np.array([r["motion_ratio"] for r in runs])
        ok = [r for r in runs if r["converged"]]
        rows.append({"robot": name, "runs": runs, "n": len(runs), "converged": len(ok),
                     "periods_median": float(np.median([r["periods"] for r in ok])),
                     "motion_median": float(np.median(m)), "motion_p95": float(np.percentile(m, 95)),
                     "motion_max": float(m.max()), "above_1_15": int(np.sum(m > 1.15))})
    meta = run.meta()
    write_json(args.out / "redundant_motion.json", rows)
    lines = ["# Redundant arms: joint motion against the straight line to the goal configuration", "",
             f"σ = {args.sigma} px; fitted models; {args.seeds} seeds × default/random rig × {args.targets} targets "
             f"within ±0.4 rad per arm; 0.3 px tolerance, ≤ 100 periods; motion = joint path length / straight "
             "distance to the goal configuration. `python benchmarks/redundant_motion.py` on commit "
             f"{commit_label(meta)}.", "",
             "| robot | runs | converged | periods (median) | motion median | motion p95 | motion max | runs above 1.15× |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['robot']} | {r['n']} | {r['converged']} | {r['periods_median']:.0f} | "
                     f"{r['motion_median']:.2f} | {r['motion_p95']:.2f} | {r['motion_max']:.2f} | {r['above_1_15']} |")
    print(write_markdown(args.out / "redundant_motion.md", lines, meta).read_text())


def cli() -> argparse.Namespace:
    ap = parser(__doc__, robots=["panda", "xarm7"], sigma=0.1)
    ap.add_argument("--seeds", type=int, default=12, help="seeds per arm (each: a default and a random rig)")
    ap.add_argument("--targets", type=int, default=4, help="servo targets per seed and rig")
    return ap.parse_args()


if __name__ == "__main__":
    main(cli())
