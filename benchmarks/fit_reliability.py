"""Fit reliability: how often a fit at high noise lands in a wrong basin, and whether it says so.

Every example-robot-data arm (and rx90, ur5), several seeds, the default and a random rig, trial
motions at σ = 0.5 px (9 uniform positions per joint, ±0.6 rad about a reference chosen inside
the limits, so a joint near a limit moves one-sided) → `calibrate_pinhole` (the pinhole fit whose
basin the lens fit inherits; `--distortion auto` for `calibrate`'s default) → held-out median (noise-free simulator vs `predict_images`, 100
configurations within ±0.5 rad). A fit is *bad* when its held-out median exceeds 2σ (good fits
score 0.6–1.5σ), *silent* when it is bad and carries no warning beyond an outlier count. Also
the step-1 errors of every joint (the initialisation that decides the basin) and process CPU
time. Writes benchmarks/results/fit_reliability.{md,json}.

    python benchmarks/fit_reliability.py [--quick] [--seeds 4] [--sigma 0.5] [--distortion auto]
"""

from __future__ import annotations

import argparse
import time
import zlib
from pathlib import Path

import numpy as np

from _common import RESULTS, Run, commit_label, parser, write_json, write_markdown
from projkin.estimation.calibration import calibrate
from projkin.sim.robot import EXAMPLE_ROBOTS
from projkin.sim.scene import make_scene
from projkin.sim.trials import held_out_errors, make_trials
from projkin.threads import single_threaded


def run_case(name: str, seed: int, random_rig: bool, sigma: float, distortion: str = "none") -> dict:
    rng = np.random.default_rng([seed, zlib.crc32(name.encode()), int(random_rig)])
    scene = make_scene(name, rng=rng, random_rig=random_rig)
    trials = make_trials(scene, sigma=sigma, rng=rng)
    t0 = time.process_time()
    model = calibrate(trials, distortion=distortion)
    cpu = time.process_time() - t0
    e = held_out_errors(scene, model, 100, 0.5)
    med = float(np.median(np.where(np.isfinite(e), e, 1e4)))  # behind a camera: as bad as it gets
    # Warnings that a fit may be poor; the lens's "not determined" ones speak of the lens only.
    warned = [w for w in model.warnings if "rejected as outliers" not in w and not w.startswith("lens:")]
    return {"robot": name, "seed": seed, "rig": "random" if random_rig else "default",
            "held_out_median_px": med, "residual_px": model.residual_rms_px,
            "outliers": model.n_outliers, "warnings": model.warnings, "warned": bool(warned),
            "step1_px": [j.rms_fixed_px for j in model.joints], "cpu_s": cpu,
            "bad": med > 2 * sigma, "silent": med > 2 * sigma and not warned,
            "lens_kept": model.distortion is not None}


def write(rows: list[dict], args: argparse.Namespace, meta: dict) -> str:
    bad = [r for r in rows if r["bad"]]
    silent = [r for r in rows if r["silent"]]
    med = np.array([r["held_out_median_px"] for r in rows])
    lines = [f"# Fit reliability at σ = {args.sigma} px (`benchmarks/fit_reliability.py`, "
             f"commit {commit_label(meta)})", "",
             f"{len(rows)} fits (`calibrate(distortion={args.distortion!r})`, pinhole cameras simulated): {len(args.robots)} arms × {args.seeds} seeds × "
             "default/random rig, 9 uniform positions per joint. Bad: held-out median > 2σ; silent: bad "
             "with no warning but the outlier count (and the lens's).", "",
             f"- bad fits: **{len(bad)}**, silent: **{len(silent)}**; a lens kept (the cameras are "
             f"pinhole): {sum(r.get('lens_kept', False) for r in rows)}",
             f"- held-out median over all fits: median {np.median(med):.3f} px, max {med.max():.3f} px",
             f"- CPU (process time) of all fits: {sum(r['cpu_s'] for r in rows):.1f} s", "",
             "| robot | rig | fits | bad | held-out median px (median / max) | outliers (total) | CPU s |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for name in args.robots:
        for rig in ("default", "random"):
            rs = [r for r in rows if r["robot"] == name and r["rig"] == rig]
            if not rs:
                continue
            m = [r["held_out_median_px"] for r in rs]
            lines.append(f"| {name} | {rig} | {len(rs)} | {sum(r['bad'] for r in rs)} | {np.median(m):.3f} / "
                         f"{max(m):.3f} | {sum(r['outliers'] for r in rs)} | {sum(r['cpu_s'] for r in rs):.1f} |")
    if bad:
        lines += ["", "Bad fits:", ""]
        for r in bad:
            lines.append(f"- {r['robot']} seed {r['seed']} {r['rig']}: held-out {r['held_out_median_px']:.2f} px, "
                         f"residual {r['residual_px']:.2f}, step 1 {np.round(r['step1_px'], 2).tolist()}, "
                         f"warnings {r['warnings']}")
    # --out: a stem in benchmarks/results/, or a path and stem (``/tmp/x/fit_reliability``).
    out = Path(args.out) if Path(args.out).parent != Path(".") else RESULTS / args.out
    write_json(out.with_name(out.name + ".json"), {"args": vars(args), "rows": rows}, meta)
    return write_markdown(out.with_name(out.name + ".md"), lines, meta).read_text()


@single_threaded
def main(args: argparse.Namespace) -> None:
    run = Run(__file__)
    if args.quick:
        args.robots, args.seeds = ["talos_arm", "kinova"], 2
    rows = []
    cases = [(n, s, rr) for n in args.robots for s in range(args.seeds) for rr in (False, True)]
    for k, (name, seed, rr) in enumerate(cases):
        r = run_case(name, seed, rr, args.sigma, args.distortion)
        rows.append(r)
        print(f"[{k + 1}/{len(cases)}] {name} s{seed} {r['rig']}: held-out {r['held_out_median_px']:.3f} px, "
              f"{r['outliers']} outliers, {r['cpu_s']:.1f} s{'  BAD' if r['bad'] else ''}"
              f"{' (silent)' if r['silent'] else ''}", flush=True)
    print(write(rows, args, run.meta()))


def cli() -> argparse.Namespace:
    ap = parser(__doc__, quick="talos_arm and kinova, 2 seeds: a smoke run", out=False,
                robots=["rx90", "ur5", *EXAMPLE_ROBOTS], sigma=0.5)
    ap.add_argument("--seeds", type=int, default=4, help="data draws per arm and rig")
    ap.add_argument("--out", default="fit_reliability", metavar="STEM",
                    help="stem of the result files in benchmarks/results/, or a path and stem")
    ap.add_argument("--distortion", default="none",
                    help='`calibrate`\'s lens mode: "none" (`calibrate_pinhole`, the basin the lens fit inherits) or '
                         '"auto" (what `projkin calibrate` runs: the lens tested, restarts after the lens stage)')
    return ap.parse_args()


if __name__ == "__main__":
    main(cli())
