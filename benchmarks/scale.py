"""Calibration time and peak memory against the number of trial samples: long trial motions.

Each size runs ``projkin.estimation.calibration.calibrate`` in a fresh process (so its peak
resident memory is that run's own) on the simulated RX90 trial motions with N / 6 positions per
joint (σ = 0.1 px), pinhole cameras or, with ``--k1``, a barrel lens the fit must find. Where
``benchmarks/scaling.py`` adds samples at random configurations, this lengthens the trial motions
themselves: every joint's step 1 sees N / 6 positions. Prints a table and writes
``benchmarks/results/scale.md`` and ``scale.json`` (``scale_quick`` with ``--quick``): wall
time, peak RSS, the residual RMS, whether a lens was kept, and the growth exponents (slope of log
time and log memory against log N). The goal it checks (docs/safety.md): at most 60 s and 1 GB at
50,000 samples.

    python benchmarks/scale.py                 # 1k, 3k, 10k, 30k, 50k samples
    python benchmarks/scale.py --quick         # 1k and 3k
    python benchmarks/scale.py --k1 -0.2       # with a barrel lens
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np
from _common import (
    RESULTS,
    Run,
    exponent,
    machine,
    parser,
    run_child,
    stem,
    use_this_checkout,
    write_json,
    write_markdown,
)

GOAL_SAMPLES, GOAL_SECONDS, GOAL_MIB = 50_000, 60.0, 1024.0


def one_run(n_samples: int, k1: float) -> dict:
    """Calibrate once in this process; the measurement as a dict (printed as JSON by --child)."""
    use_this_checkout()
    from projkin.estimation.calibration import calibrate
    from projkin.sim.scene import make_scene
    from projkin.sim.trials import make_trials
    from projkin.threads import limit_process_blas

    limit_process_blas()
    scene = make_scene("rx90")
    scene.rig.k1 = (k1, k1)
    trials = make_trials(scene, span=0.6, n_positions=max(n_samples // 6, 3), sigma=0.1,
                         rng=np.random.default_rng(0), truth=False)
    before = resource.getrusage(resource.RUSAGE_SELF)
    base = before.ru_maxrss
    t0 = time.perf_counter()
    model = calibrate(trials)
    seconds = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_SELF)
    peak = after.ru_maxrss  # KiB on Linux
    # CPU time (one BLAS thread): what the fit costs whatever else the shared machine runs.
    cpu = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    return {"n_samples": trials.n_samples, "seconds": seconds, "cpu_seconds": cpu, "peak_rss_mib": peak / 1024.0,
            "rss_before_fit_mib": base / 1024.0, "residual_rms_px": float(model.residual_rms_px),
            "n_outliers": int(model.n_outliers), "lens_kept": model.distortion is not None}


def main(sizes: list[int], k1: float, timeout: float, name: str, out_dir: Path, run: Run) -> dict:
    rows = []
    for n in sizes:
        print(f"calibrating {n} samples ...", file=sys.stderr, flush=True)
        row = run_child(__file__, [str(n), "--k1", str(k1)], timeout)
        if row["seconds"] is None:
            rows.append({"n_samples": n, **row})
            continue
        row["requested"] = n  # N / 6 positions per joint: the trials hold a multiple of 6
        rows.append(row)
        print(f"  {row['seconds']:.1f} s, peak {row['peak_rss_mib']:.0f} MiB, rms {row['residual_rms_px']:.4f} px",
              file=sys.stderr, flush=True)
    out = {"k1": k1, "machine": machine(), "load_average": list(os.getloadavg()), "rows": rows}
    write(out, name, out_dir, run.meta())
    return out


def write(out: dict, name: str, out_dir: Path = RESULTS, meta: dict | None = None) -> None:
    """The table and exponents (stdout, ``name``.md in ``out_dir``) and the JSON."""
    done = [r for r in out["rows"] if r.get("seconds")]
    ns = [r["n_samples"] for r in done]
    fit_mib = [r["peak_rss_mib"] - r["rss_before_fit_mib"] for r in done]
    cameras = "pinhole cameras" if out["k1"] == 0 else f"a barrel lens (k1 = {out['k1']:g})"
    lines = [
        "# Calibration time and memory against trial samples",
        "",
        f"`python benchmarks/scale.py`: simulated RX90 trial motions, N / 6 positions per joint, σ = 0.1 px, "
        f"{cameras}; one fresh process per "
        "size, one BLAS thread. The 2-core machine is shared with other work, so wall times are upper bounds "
        f"(load average at the end: {', '.join(f'{v:.1f}' for v in out['load_average'])}); the CPU time is "
        "the fit's own (what the wall time is on an idle core).",
        "",
        "| samples | time [s] | CPU [s] | peak RSS [MiB] | RSS of the fit [MiB] | residual RMS [px] | lens kept "
        "| note |",
        "|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    for r in out["rows"]:
        if not r.get("seconds"):
            lines.append(f"| {r['n_samples']} | | | | | | | {r.get('note', '')} |")
            continue
        cpu = f"{r['cpu_seconds']:.1f}" if "cpu_seconds" in r else ""
        lines.append(f"| {r['n_samples']} | {r['seconds']:.1f} | {cpu} | {r['peak_rss_mib']:.0f} | "
                     f"{r['peak_rss_mib'] - r['rss_before_fit_mib']:.0f} | {r['residual_rms_px']:.4f} | "
                     f"{'yes' if r['lens_kept'] else 'no'} | {r.get('note', '')} |")
    goal = [r for r in done if r.get("requested", r["n_samples"]) >= GOAL_SAMPLES]
    lines += ["", f"Growth exponents (slope of log against log N; 1 = linear): time "
              f"**{exponent(ns, [r['seconds'] for r in done]):.2f}**, the fit's memory (peak RSS above the "
              f"data's) **{exponent(ns, fit_mib):.2f}**."]
    if goal:
        ok = all(r["seconds"] <= GOAL_SECONDS and r["peak_rss_mib"] <= GOAL_MIB for r in goal)
        ok_cpu = all(r.get("cpu_seconds", r["seconds"]) <= GOAL_SECONDS and r["peak_rss_mib"] <= GOAL_MIB for r in goal)
        lines.append(f"Goal at {GOAL_SAMPLES:,} samples (≤ {GOAL_SECONDS:.0f} s, ≤ {GOAL_MIB / 1024:.0f} GB): "
                     f"**{'met' if ok else 'not met'}** in wall time, "
                     f"**{'met' if ok_cpu else 'not met'}** in CPU time.")
    text = "\n".join(lines)
    print(text)
    write_markdown(out_dir / f"{name}.md", text, meta)
    write_json(out_dir / f"{name}.json", out, meta)


if __name__ == "__main__":
    run = Run(__file__)
    p = parser(__doc__, quick="sizes 1000 and 3000")
    p.add_argument("--sizes", type=int, nargs="+", default=[1000, 3000, 10000, 30000, 50000])
    p.add_argument("--k1", type=float, default=0.0, help="the simulated cameras' radial distortion (0: pinhole)")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds per size before giving up")
    p.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child is not None:
        print(json.dumps(one_run(a.child, a.k1)))
    else:
        main([1000, 3000] if a.quick else a.sizes, a.k1, a.timeout,
             stem("scale", a.quick, None if a.k1 == 0 else f"k1{a.k1:g}"), a.out, run)
