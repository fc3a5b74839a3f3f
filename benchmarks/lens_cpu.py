"""What the lens test costs: `calibrate` CPU time with `--distortion auto` (the default) against
`none`, on pinhole and on distorted (OpenCV k1 = −0.2 / −0.16) data.

The simulated RX90 trial motions (default rig, σ = 0.1 px) at positions per joint × markers;
CPU seconds (`time.process_time`, one BLAS thread via `projkin.threads`), best of ``--repeats``,
the modes alternated so that load from other work hits both alike. Writes
benchmarks/results/lens_cpu.{md,json}.

    python benchmarks/lens_cpu.py [--sizes 9x4 36x16] [--repeats 3] [--quick] [--label after]
    PYTHONPATH=<older tree> python benchmarks/lens_cpu.py --label before  # beside it

Rows of other labels already in the JSON are kept, so an older checkout's run stands beside the
current one.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from _common import Run, parser, stem, write_json, write_markdown
from projkin.threads import limit_process_blas


def cpu_seconds(fit) -> tuple[float, object]:
    t = time.process_time()
    out = fit()
    return time.process_time() - t, out


def run_size(positions: int, markers: int, k1: float, repeats: int) -> dict:
    from projkin.estimation.calibration import calibrate
    from projkin.sim.scene import make_scene
    from projkin.sim.trials import make_trials

    rng = np.random.default_rng(0)
    scene = make_scene("rx90", rng=rng, n_markers=markers)
    scene.rig.k1 = (k1, 0.8 * k1)
    trials = make_trials(scene, sigma=0.1, rng=rng, n_positions=positions)
    calibrate(trials, distortion="none")  # warm-up: imports, caches
    best = {"none": np.inf, "auto": np.inf}
    kept = None
    for _ in range(repeats):
        for mode in best:
            t, model = cpu_seconds(lambda: calibrate(trials, distortion=mode))
            best[mode] = min(best[mode], t)
            if mode == "auto":
                kept = model.distortion is not None
    return {"joints": trials.n_joints, "positions": positions, "markers": markers, "k1": k1,
            "none_s": best["none"], "auto_s": best["auto"], "lens_kept": bool(kept)}


def write(rows: list[dict], quick: bool, label: str, out: Path, meta: dict) -> None:
    path = out / f"{stem('lens_cpu', quick)}.json"
    old = json.loads(path.read_text()) if path.exists() else []
    rows = [r for r in old if r.get("label") != label] + [dict(r, label=label) for r in rows]
    write_json(path, rows)
    lines = ["# The lens test's CPU cost", "",
             f"`python benchmarks/lens_cpu.py{' --quick' if quick else ''}`: `calibrate` on the RX90's simulated "
             "trial motions (default rig, σ = 0.1 px), CPU seconds (`time.process_time`, one BLAS thread), best "
             f"of the repeats, modes alternated. Machine: {meta['machine']}, shared with "
             f"other work (1-min load {os.getloadavg()[0]:.1f} at the end).", "",
             "| code | joints × positions × markers | data | none [s] | auto [s] | auto / none | lens kept |",
             "|---|---|---|---:|---:|---:|---|"]
    for r in rows:
        data = "pinhole" if r["k1"] == 0 else f"k1 = {r['k1']:g}"
        lines.append(f"| {r['label']} | {r['joints']} × {r['positions']} × {r['markers']} | {data} | {r['none_s']:.2f} | "
                     f"{r['auto_s']:.2f} | {r['auto_s'] / r['none_s']:.2f} | {'yes' if r['lens_kept'] else 'no'} |")
    write_markdown(path.with_suffix(".md"), lines, meta)


def main(args: argparse.Namespace) -> None:
    run = Run(__file__)
    limit_process_blas()
    sizes = args.sizes[:1] if args.quick else args.sizes
    repeats = 2 if args.quick else args.repeats
    rows = []
    for size in sizes:
        try:
            positions, markers = (int(v) for v in size.lower().split("x"))
        except ValueError:
            raise SystemExit(f"--sizes: expected POSITIONSxMARKERS such as 9x4, got {size!r}") from None
        for k1 in (0.0, -0.2):
            r = run_size(positions, markers, k1, repeats)
            rows.append(r)
            print(f"{r['joints']} × {positions:3d} × {markers:2d}  k1 {k1:5.2f}  none {r['none_s']:.2f} s  "
                  f"auto {r['auto_s']:.2f} s  ({r['auto_s'] / r['none_s']:.2f}×, lens {'kept' if r['lens_kept'] else 'not kept'})",
                  flush=True)
            write(rows, args.quick, args.label, args.out, run.meta())
    print(f"wrote {args.out / (stem('lens_cpu', args.quick) + '.md')}")


def cli() -> argparse.Namespace:
    ap = parser(__doc__, quick="the smallest size only, two repeats")
    ap.add_argument("--sizes", nargs="*", default=["9x4", "36x16"], metavar="KxM",
                    help="trial sizes as positions-per-joint x markers")
    ap.add_argument("--repeats", type=int, default=3, help="timed fits per mode and size (the best counts)")
    ap.add_argument("--label", default="current",
                    help="names the code measured (rows of other labels in the JSON are kept)")
    return ap.parse_args()


if __name__ == "__main__":
    main(cli())
