"""How calibration time and memory grow with extra samples (``joint: null``) in the trial data.

Each size runs ``projkin.estimation.calibration.calibrate`` in a fresh process (so peak memory is that run's
own): the simulated RX90 trial motions (9 positions per joint, σ = 0.1 px) plus N extra samples at
random configurations (every marker seen, same noise). Prints a table and writes
``benchmarks/results/scaling.md`` and ``scaling.json``: wall time, peak resident memory, the
residual RMS, and the growth exponents (slope of log time and log memory against log N).

    python benchmarks/scaling.py                    # 1k, 5k, 20k, 100k extra samples
    python benchmarks/scaling.py --sizes 1000 5000  # a subset
    python benchmarks/scaling.py --quick            # 0, 1k and 5k, for a quick look
    python benchmarks/scaling.py --cpu              # CPU time: positions × markers × joints
    python benchmarks/scaling.py --cpu-pair OLD     # before (an older tree) and after, alternately
    ... --distortion none                           # either of those with pinhole cameras

``--cpu`` times the whole fit in CPU seconds (``time.process_time``, one BLAS thread: other
processes on the machine barely change it) over a grid of trial sizes — positions per joint ×
markers × joints (the 6-joint RX90 and the 7-joint Panda) — and writes
``benchmarks/results/calibration_cpu.md`` and ``.json`` with the growth exponents. ``--label``
names the code measured; rows of other labels already in the JSON are kept, so a run of an older
checkout (``PYTHONPATH=<old tree> python benchmarks/scaling.py --cpu --label before``) stands
beside the current one.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _common import RESULTS, ROOT, Run, exponent, machine, parser, run_child, write_json, write_markdown

from projkin.threads import limit_process_blas


def trials_with_extra(n_extra: int, seed: int = 0):
    """Simulated RX90 trial data with n_extra extra samples (``joint: null``)."""
    from projkin.sim.scene import make_scene
    from projkin.sim.trials import make_trials, observe_many, random_configurations
    from projkin.trials import TrialData

    rng = np.random.default_rng(seed)
    scene = make_scene("rx90")
    t = make_trials(scene, span=0.6, n_positions=9, sigma=0.1, rng=rng, truth=False)
    if not n_extra:
        return t
    q = random_configurations(scene, n_extra, max_offset=0.3, rng=rng)
    left, right = observe_many(scene, q, sigma=0.1, rng=rng)
    return TrialData(image_size=t.image_size, q=np.r_[t.q, q], joint=np.r_[t.joint, -np.ones(n_extra, int)],
                     left=np.r_[t.left, left], right=np.r_[t.right, right], reference_q=t.reference_q,
                     meta=t.meta)


def one_run(n_extra: int) -> dict:
    """Calibrate once in this process; the measurement as a dict (printed as JSON by --child)."""
    limit_process_blas()
    from projkin.estimation.calibration import calibrate

    trials = trials_with_extra(n_extra)
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    model = calibrate(trials, progress=lambda stage, f: print(f"[{n_extra}] {stage} {f:.0%}", file=sys.stderr,
                                                               flush=True))
    seconds = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    return {"n_extra": n_extra, "n_samples": trials.n_samples, "seconds": seconds,
            "peak_rss_mib": peak / 1024.0, "rss_before_fit_mib": base_rss / 1024.0,
            "residual_rms_px": float(model.residual_rms_px), "n_outliers": int(model.n_outliers)}


def main(sizes: list[int], timeout: float, out_dir: Path = RESULTS, run: Run | None = None) -> dict:
    limit_process_blas()  # one BLAS thread, whatever the import order (projkin.threads)
    rows = []
    for n in sizes:
        print(f"calibrating with {n} extra samples ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        row = run_child(__file__, [str(n)], timeout)
        if row["seconds"] is None:
            rows.append({"n_extra": n, **row})
            continue
        row["process_seconds"] = time.perf_counter() - t0
        rows.append(row)
        print(f"  {row['seconds']:.1f} s, peak {row['peak_rss_mib']:.0f} MiB, rms {row['residual_rms_px']:.4f} px",
              file=sys.stderr, flush=True)
    out = {"machine": machine(), "load_average": list(os.getloadavg()), "rows": rows}
    write(out, out_dir, None if run is None else run.meta())
    return out


def solver(n_samples: int, n_markers: int = 4) -> str:
    """Which bundle solver a problem of this size uses (``projkin.estimation.bundle.solve``)."""
    from projkin.estimation.bundle import LARGE_PROBLEM_RESIDUALS

    return "chunked LM" if n_samples * 2 * n_markers * 2 > LARGE_PROBLEM_RESIDUALS else "scipy trf"


def write(out: dict, out_dir: Path = RESULTS, meta: dict | None = None) -> None:
    """Exponents, then the table (stdout, scaling.md in ``out_dir``) and the JSON; ``meta``: the
    run's (None: ``out``'s own, when the report is rewritten from the JSON)."""
    meta = out.get("meta") if meta is None else meta
    rows = out["rows"]
    done = [r for r in rows if r.get("seconds")]
    for lo in (1000, 5000):
        big = [r for r in done if r["n_extra"] >= lo]
        out[f"time_exponent_from_{lo}"] = exponent([r["n_extra"] for r in big], [r["seconds"] for r in big])
        out[f"memory_exponent_from_{lo}"] = exponent(
            [r["n_extra"] for r in big], [max(r["peak_rss_mib"] - r["rss_before_fit_mib"], 1e-3) for r in big])
    load = ", ".join(f"{v:.1f}" for v in out.get("load_average", []))
    lines = [
        "# Calibration scaling with extra samples",
        "",
        "`python benchmarks/scaling.py`: simulated RX90 trial motions (54 samples) plus N extra samples "
        "(`joint: null`) at random configurations, σ = 0.1 px; one fresh process per size, one BLAS thread.",
        f"Machine: {out['machine']}; 2 cores shared with other work (load average at the end: {load}), so "
        "times are upper bounds; rows may come from separate runs of the same fit code (see notes).",
        "",
        "| extra samples | samples | bundle solver | time [s] | peak RSS [MiB] | RSS of the fit [MiB] | residual RMS [px] | note |",
        "|---:|---:|---|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        if r.get("seconds"):
            lines.append(f"| {r['n_extra']} | {r['n_samples']} | {solver(r['n_samples'])} | {r['seconds']:.1f} | "
                         f"{r['peak_rss_mib']:.0f} | {r['peak_rss_mib'] - r['rss_before_fit_mib']:.0f} | "
                         f"{r['residual_rms_px']:.4f} | {r.get('note', '')} |")
        else:
            lines.append(f"| {r['n_extra']} | | | | | | | {r.get('note', '')} |")
    lines += ["", "Growth exponents (slope of log against log N; 1 = linear): time "
                  f"**{out['time_exponent_from_1000']:.2f}** for N ≥ 1000, **{out['time_exponent_from_5000']:.2f}** "
                  f"for N ≥ 5000 (all on the chunked solver); the fit's memory (peak RSS above the data's) "
                  f"{out['memory_exponent_from_1000']:.2f} / {out['memory_exponent_from_5000']:.2f}.", ""]
    print(write_markdown(out_dir / "scaling.md", lines, meta).read_text())
    write_json(out_dir / "scaling.json", {k: v for k, v in out.items() if k != "meta"}, meta)


CPU_GRID = [("rx90", k, m) for k in (9, 18, 36) for m in (4, 8, 16)] + [("panda", 9, 4), ("panda", 36, 16)]


def cpu_grid(label: str, repeats: int = 3, distortion: str = "auto", out_dir: Path = RESULTS,
             run: Run | None = None) -> dict:
    """Calibration CPU seconds (best of ``repeats``) and held-out error over `CPU_GRID`, with
    ``calibrate``'s lens test (``distortion="auto"``, its default) or pinhole cameras ("none")."""
    limit_process_blas()
    import projkin
    from projkin.estimation.calibration import calibrate
    from projkin.sim.scene import make_scene
    from projkin.sim.trials import held_out_errors, make_trials

    rows = []
    for robot, k, m in CPU_GRID:
        scene = make_scene(robot, n_markers=m)
        trials = make_trials(scene, span=0.6, n_positions=k, sigma=0.1, rng=np.random.default_rng(0), truth=False)
        calibrate(trials, distortion=distortion)  # warm caches and imports
        times = []
        for _ in range(repeats):
            t0 = time.process_time()
            model = calibrate(trials, distortion=distortion)
            times.append(time.process_time() - t0)
        err = held_out_errors(scene, model, n=100)
        rows.append({"label": label, "distortion": distortion, "robot": robot, "joints": scene.robot.n_joints, "positions": k, "markers": m,
                     "cpu_s": min(times), "residual_rms_px": float(model.residual_rms_px),
                     "held_out_median_px": float(np.median(err)), "held_out_p95_px": float(np.percentile(err, 95))})
        print(f"[{label}, {distortion}] {robot} {k} × {m}: {min(times):.3f} s CPU, held-out median {np.median(err):.4f} px",
              file=sys.stderr, flush=True)
    path = out_dir / "calibration_cpu.json"
    old = json.loads(path.read_text()) if path.exists() else {"rows": []}
    out = {"machine": machine(),
           "rows": [r for r in old["rows"] if _group(r) != (label, distortion)] + rows,
           "sources": {**old.get("sources", {}), label: str(Path(projkin.__file__).parent)},
           "load_average": {**old.get("load_average", {}), f"{label}, {distortion}": list(os.getloadavg())}}
    write_cpu(out, out_dir, None if run is None else run.meta())
    return out


def _group(row: dict) -> tuple[str, str]:
    """(label, lens mode) of a CPU row; rows from before the mode was recorded were pinhole."""
    return row["label"], row.get("distortion", "none")


def cpu_one(robot: str, k: int, m: int, repeats: int = 3, distortion: str = "auto") -> dict:
    """One grid point in this process (``--cpu-one``): best CPU seconds of ``repeats`` fits."""
    limit_process_blas()
    from projkin.estimation.calibration import calibrate
    from projkin.sim.scene import make_scene
    from projkin.sim.trials import make_trials

    scene = make_scene(robot, n_markers=m)
    trials = make_trials(scene, span=0.6, n_positions=k, sigma=0.1, rng=np.random.default_rng(0), truth=False)
    calibrate(trials, distortion=distortion)
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        model = calibrate(trials, distortion=distortion)
        times.append(time.process_time() - t0)
    return {"robot": robot, "positions": k, "markers": m, "cpu_s": min(times),
            "residual_rms_px": float(model.residual_rms_px)}


def cpu_pair(old_tree: str, rounds: int = 3, distortion: str = "auto", out_dir: Path = RESULTS,
             run: Run | None = None) -> dict:
    """Before (projkin from ``old_tree``) and after (this checkout) alternately, a fresh process
    per fit size and round, so the machine's load at the time weighs on both alike."""
    sizes = [("rx90", 9, 4), ("rx90", 36, 16)]
    rows: dict = {}
    for r in range(rounds):
        for label, path in (("before", old_tree), ("after", None)):
            env = dict(os.environ)
            if path:
                env["PYTHONPATH"] = path
            for robot, k, m in sizes:
                out = subprocess.run([sys.executable, __file__, "--cpu-one", robot, str(k), str(m),
                                      "--distortion", distortion], env=env,
                                     capture_output=True, text=True, cwd=ROOT, check=True)
                row = json.loads(out.stdout.strip().splitlines()[-1])
                rows.setdefault((label, robot, k, m), []).append(row["cpu_s"])
                print(f"round {r}: {label} {robot} {k} × {m}: {row['cpu_s']:.3f} s", file=sys.stderr, flush=True)
    res = {"load_average_end": list(os.getloadavg()), "rounds": rounds, "distortion": distortion,
           "rows": [{"label": lab, "robot": rb, "positions": k, "markers": m, "cpu_s_best": min(v), "cpu_s_all": v}
                    for (lab, rb, k, m), v in rows.items()]}
    lines = ["# Calibration CPU time, before and after, measured alternately", "",
             f"`python benchmarks/scaling.py --cpu-pair OLD_TREE`: {rounds} rounds, each running the before and "
             "the after code in fresh processes one after the other (best of 3 fits each, one BLAS thread, "
             "`time.process_time`), σ = 0.1 px, default rig, "
             f"`calibrate(distortion={distortion!r})`. 1-min load average at the end: "
             f"{res['load_average_end'][0]:.1f}.", "",
             "| arm | positions per joint | markers | before: best [s] | after: best [s] | after / before | "
             "all rounds before / after [s] |", "|---|---:|---:|---:|---:|---:|---|"]
    for robot, k, m in sizes:
        b, a = rows[("before", robot, k, m)], rows[("after", robot, k, m)]
        lines.append(f"| {robot} | {k} | {m} | {min(b):.3f} | {min(a):.3f} | {min(a) / min(b):.2f} | "
                     f"{', '.join(f'{v:.2f}' for v in b)} / {', '.join(f'{v:.2f}' for v in a)} |")
    meta = None if run is None else run.meta()
    stem = "calibration_cpu_pair" if distortion == "auto" else f"calibration_cpu_pair_{distortion}"
    print(write_markdown(out_dir / f"{stem}.md", lines, meta).read_text())
    write_json(out_dir / f"{stem}.json", res, meta)
    return res


def cpu_exponents(rows: list[dict]) -> dict:
    """Growth exponents of CPU time in positions, markers and joints: least squares of
    log t = a log K + b log M + c log n + const over the rows."""
    A = np.array([[math.log(r["positions"]), math.log(r["markers"]), math.log(r["joints"]), 1.0] for r in rows])
    y = np.log([r["cpu_s"] for r in rows])
    if np.linalg.matrix_rank(A) < 4:
        return {}
    a = np.linalg.lstsq(A, y, rcond=None)[0]
    return {"positions": float(a[0]), "markers": float(a[1]), "joints": float(a[2])}


def write_cpu(out: dict, out_dir: Path = RESULTS, meta: dict | None = None) -> None:
    """calibration_cpu.md and .json in ``out_dir``; ``meta`` as in :func:`write`."""
    meta = out.get("meta") if meta is None else meta
    labels = list(dict.fromkeys(_group(r) for r in out["rows"]))
    by = {(_group(r), r["robot"], r["positions"], r["markers"]): r for r in out["rows"]}
    keys = list(dict.fromkeys((r["robot"], r["joints"], r["positions"], r["markers"]) for r in out["rows"]))
    lines = ["# Calibration CPU time: positions × markers × joints", "",
             "`python benchmarks/scaling.py --cpu [--distortion auto|none]`: `calibrate` on simulated trial motions "
             "(σ = 0.1 px, ±0.6 rad, default rig), CPU seconds (`time.process_time`, best of 3, one BLAS thread); "
             "held-out: median pixel error of 100 random configurations within ±0.5 rad against the noise-free "
             f"simulator. Machine: {out['machine']}.", "",
             "| arm | joints | positions per joint | markers | " + " | ".join(
                 f"{lab}, {mode}: CPU [s] | {lab}, {mode}: held-out median [px]" for lab, mode in labels) + " |",
             "|---|---:|---:|---:|" + "---:|---:|" * len(labels)]
    for robot, n, k, m in keys:
        cells = []
        for lab in labels:
            r = by.get((lab, robot, k, m))
            cells += ["" if r is None else f"{r['cpu_s']:.3f}", "" if r is None else f"{r['held_out_median_px']:.4f}"]
        lines.append(f"| {robot} | {n} | {k} | {m} | " + " | ".join(cells) + " |")
    loads = out.get("load_average", {})
    if loads:
        lines += ["", "1-min load average at the end of each run (2 cores shared with other work: CPU time grows "
                      "under heavy load too, through shared caches): "
                  + ", ".join(f"{lab} {v[0]:.1f}" for lab, v in loads.items()) + "."]
    lines += ["", "Growth exponents (least squares of log CPU time against log positions, log markers and log "
                  "joints over the rows; 1 = linear; the joints' exponent compares two different arms, 6 and 7 "
                  "joints, so it mixes the arm with the count):", ""]
    for lab, mode in labels:
        ex = cpu_exponents([r for r in out["rows"] if _group(r) == (lab, mode)])
        if ex:
            lines.append(f"- {lab}, {mode}: positions **{ex['positions']:.2f}**, markers **{ex['markers']:.2f}**, "
                         f"joints **{ex['joints']:.2f}**")
    print(write_markdown(out_dir / "calibration_cpu.md", lines, meta).read_text())
    write_json(out_dir / "calibration_cpu.json", {k: v for k, v in out.items() if k != "meta"}, meta)


if __name__ == "__main__":
    run = Run(__file__)
    p = parser(__doc__, quick="sizes 0, 1000 and 5000")
    p.add_argument("--sizes", type=int, nargs="+", default=[1000, 5000, 20000, 100000])
    p.add_argument("--timeout", type=float, default=1800.0, help="seconds per size before giving up")
    p.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--render", action="store_true",
                   help="only rewrite the table from scaling.json in --out (with --cpu: calibration_cpu.json)")
    p.add_argument("--cpu", action="store_true", help="CPU time over positions × markers × joints instead")
    p.add_argument("--label", default="after", help="name of the code measured by --cpu (default 'after')")
    p.add_argument("--cpu-pair", metavar="OLD_TREE", default=None,
                   help="before (projkin imported from OLD_TREE) and after, alternately, at 6×9×4 and 6×36×16")
    p.add_argument("--cpu-one", nargs=3, default=None, help=argparse.SUPPRESS)
    p.add_argument("--distortion", choices=("auto", "none"), default="auto",
                   help="lens mode of --cpu, --cpu-pair: calibrate's default lens test, or pinhole cameras")
    a = p.parse_args()
    if a.cpu_one:
        print(json.dumps(cpu_one(a.cpu_one[0], int(a.cpu_one[1]), int(a.cpu_one[2]), distortion=a.distortion)))
    elif a.cpu_pair:
        cpu_pair(a.cpu_pair, distortion=a.distortion, out_dir=a.out, run=run)
    elif a.cpu and a.render:
        write_cpu(json.loads((a.out / "calibration_cpu.json").read_text()), a.out)
    elif a.cpu:
        cpu_grid(a.label, distortion=a.distortion, out_dir=a.out, run=run)
    elif a.render:
        write(json.loads((a.out / "scaling.json").read_text()), a.out)
    elif a.child is not None:
        print(json.dumps(one_run(a.child)))
    else:
        main([0, 1000, 5000] if a.quick else a.sizes, a.timeout, a.out, run)
