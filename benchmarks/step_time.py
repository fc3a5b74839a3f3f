"""The servo's CPU time per step inside real servo loops, before against after.

The loops of `speed_limit.py`'s kinematic plant (3 scenes × 2 offsets (±0.4, ±0.8 rad) × 10
targets, 10 Hz, 1 rad/s, σ = 0.1 px, the default gain, 80 periods): the first step of each loop is
*cold* (image-space IK from the reading with random restarts), the others *warm* (the IK from the
last goal, in a loop whose measurements change every period — not a repeated input). CPU time of
the controller's thread (``time.thread_time``, one BLAS thread). Each loop runs ``--repeats`` times
(the servo and the plant are deterministic, so every repeat takes the same steps) and each step
keeps its smallest time: on a shared machine that removes most of the other processes' share;
the single-pass times are reported beside it.

    python benchmarks/step_time.py                      # this checkout
    python benchmarks/step_time.py --pair OLD_TREE      # projkin from OLD_TREE and this, alternately

Writes benchmarks/results/step_time.md and step_time.json (with ``--pair``; without, it prints).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from _common import RESULTS, ROOT, Run, machine, parser, write_json, write_markdown

OFFSETS = (0.4, 0.8)


def measure(n_targets: int = 10, repeats: int = 3) -> dict:
    """(cold (loops,), warm (loops · 79,)) ms: per-step minimum over repeats, and the first pass."""
    from projkin.threads import limit_process_blas

    limit_process_blas()
    import speed_limit as sl  # the scenes, fitted models and loops of the speed benchmark

    tasks = [(k, o, t, "planned", "kinematic", 0.1, None) for k in sl.SCENES for o in OFFSETS for t in range(n_targets)]
    for k in sl.SCENES:
        sl.scene_and_model(k)  # fits outside the timing
    passes = []
    for _ in range(repeats):
        rs = [sl.run_one(t) for t in tasks]
        passes.append((np.array([r["cold_ms"] for r in rs]), np.concatenate([r["warm_ms"] for r in rs])))
    cold = np.min([p[0] for p in passes], axis=0)
    warm = np.min([p[1] for p in passes], axis=0)
    return {"cold_ms": cold.tolist(), "warm_ms": warm.tolist(), "cold_ms_single": passes[0][0].tolist(),
            "warm_ms_single": passes[0][1].tolist(), "loops": len(tasks), "repeats": repeats}


def stats(v) -> dict:
    v = np.asarray(v)
    return {"median": float(np.median(v)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}


def pair(old_tree: str, rounds: int = 2, n_targets: int = 10, repeats: int = 3, out: Path = RESULTS,
         run: Run | None = None) -> dict:
    """Before (projkin from ``old_tree``) and after alternately, each a fresh process per round;
    per step the smallest time over all rounds and repeats of that code."""
    runs: dict[str, list] = {"before": [], "after": []}
    for r in range(rounds):
        for label, path in (("before", old_tree), ("after", None)):
            env = dict(os.environ)
            if path:
                env["PYTHONPATH"] = path
            out = subprocess.run([sys.executable, __file__, "--child", str(n_targets), str(repeats)], env=env,
                                 capture_output=True, text=True, check=True, cwd=ROOT)
            runs[label].append(json.loads(out.stdout.strip().splitlines()[-1]))
            w = np.median(runs[label][-1]["warm_ms"])
            print(f"round {r}: {label}: warm median {w:.3f} ms", file=sys.stderr, flush=True)
    res = {"machine": machine(),
           "rounds": rounds, "repeats": repeats, "loops": runs["after"][0]["loops"], "old_tree": old_tree,
           "load_average_end": list(os.getloadavg()), "labels": {}}
    for label, rs in runs.items():
        cold = np.min([r["cold_ms"] for r in rs], axis=0)
        warm = np.min([r["warm_ms"] for r in rs], axis=0)
        res["labels"][label] = {"cold": stats(cold), "warm": stats(warm),
                                "cold_single": stats(rs[0]["cold_ms_single"]),
                                "warm_single": stats(rs[0]["warm_ms_single"])}
    meta = None if run is None else run.meta()
    write_report(res, out / "step_time.md", meta)
    write_json(out / "step_time.json", res, meta)
    return res


def write_report(res: dict, path: Path, meta: dict | None = None) -> None:
    lines = ["# Servo step time inside real servo loops (`benchmarks/step_time.py --pair`)", "",
             f"{res['loops']} loops of `speed_limit.py`'s kinematic plant (3 scenes × ±0.4/±0.8 rad × 10 targets, "
             "σ = 0.1 px, default gain, 80 periods): the first step of each loop cold (IK with random restarts), "
             "the other 79 warm. Controller CPU time (`time.thread_time`, one BLAS thread). *Per-step minimum*: "
             f"each loop run {res['repeats']} times in each of {res['rounds']} alternating rounds (before, after, "
             "before, …; fresh processes), each step's smallest time — the other processes' share on this shared "
             "machine mostly removed; *single pass*: the first run as it came. Before: projkin at the start of this "
             f"change. Machine: {res['machine']}; 1-min load average at the end {res['load_average_end'][0]:.1f}.", "",
             "| code | cold step [ms] median / p99 / max | warm step [ms] median / p99 | single pass: cold median / p99 "
             "| single pass: warm median / p99 |", "|---|---|---|---|---|"]
    for label, g in res["labels"].items():
        c, w, cs, ws = g["cold"], g["warm"], g["cold_single"], g["warm_single"]
        lines.append(f"| {label} | {c['median']:.1f} / {c['p99']:.1f} / {c['max']:.1f} | {w['median']:.2f} / "
                     f"{w['p99']:.2f} | {cs['median']:.1f} / {cs['p99']:.1f} | {ws['median']:.2f} / {ws['p99']:.2f} |")
    write_markdown(path, lines, meta)


def cli() -> None:
    run = Run(__file__)
    ap = parser(__doc__)
    ap.add_argument("--pair", metavar="OLD_TREE", default=None, help="before (projkin from OLD_TREE) and after")
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds of --pair")
    ap.add_argument("--targets", type=int, default=10, help="targets per scene and offset")
    ap.add_argument("--repeats", type=int, default=3, help="runs of every loop per process")
    ap.add_argument("--child", nargs=2, type=int, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(measure(*a.child)))
    elif a.pair:
        pair(a.pair, a.rounds, a.targets, a.repeats, a.out, run)
        print((a.out / "step_time.md").read_text())
    else:
        m = measure(a.targets, a.repeats)
        print({k: stats(m[k]) for k in ("cold_ms", "warm_ms", "cold_ms_single", "warm_ms_single")})


if __name__ == "__main__":
    cli()
