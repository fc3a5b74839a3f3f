"""Generality: the example-robot-data arms × rigs × lens distortion.

For every arm that example-robot-data loads offline (and the shipped rx90), a default and a random
stereo rig, with pinhole lenses and with OpenCV-polynomial barrel distortion (k1 = −0.2 left,
−0.16 right): trial motions at σ = 0.1 px → `calibrate` (lens model on "auto") → residual,
held-out median/p95 (noise-free simulator vs `predict_images`) → servo to random targets
(measured images with σ = 0.1 px noise, 0.3 px tolerance, ≤ 100 periods): success, periods and
the joint motion relative to the straight line to the goal configuration (the redundant arms'
least-motion check). Both lens rows of a rig share the rig, the trial noise and the targets, so
their ratio is what the lens costs. Writes benchmarks/results/generality.{md,json}.

    python benchmarks/generality.py [--quick] [--robots panda xarm7 ...] [--targets 3]
"""

from __future__ import annotations

import argparse
import time
import zlib

import numpy as np

from _common import Run, commit_label, parser, stem, write_json, write_markdown
import projkin.estimation.calibration as calibration
import projkin.estimation.lens_test as lens_test
from projkin.control.servo import Servo
from projkin.control.config import ServoConfig
from projkin.sim.robot import EXAMPLE_ROBOTS
from projkin.sim.scene import make_scene
from projkin.sim.trials import held_out_errors, make_trials, random_configurations

K1 = (-0.2, -0.16)


def servo_run(scene, model, q0, q_goal, sigma, rng, steps=100):
    tl, tr = scene.observe(q_goal)
    cfg = ServoConfig(tol_px=0.3)
    try:
        servo = Servo(model, tl, tr, cfg)
    except ValueError as e:  # a target a camera cannot see
        return {"refused": str(e)}
    q, path = q0.copy(), 0.0
    cmd = None
    for k in range(steps):
        cmd = servo.step(q, *scene.observe(q, sigma, rng))
        if cmd.converged:
            break
        path += float(np.linalg.norm(cfg.dt * cmd.qdot))
        q = q + cfg.dt * cmd.qdot
    straight = float(np.linalg.norm(q_goal - q0))
    return {"converged": bool(cmd.converged), "periods": k + 1, "error_px": float(cmd.error_px),
            "motion_ratio": path / straight if straight > 0 else float("nan")}


def run_case(name, random_rig, k1, args, rng):
    t0 = time.time()
    scene = make_scene(name, rng=rng, random_rig=random_rig)
    scene.rig.k1 = k1
    trials = make_trials(scene, sigma=args.sigma, rng=rng)
    seen = {}
    original = lens_test.lens_evidence

    def spy(*a, **kw):  # the lens test's evidence of this very fit
        seen["evidence"] = original(*a, **kw)
        return seen["evidence"]

    lens_test.lens_evidence = spy
    try:
        model = calibration.calibrate(trials)
    finally:
        lens_test.lens_evidence = original
    t_fit = time.time() - t0
    ev = seen.get("evidence")
    e = held_out_errors(scene, model, 100, 0.5)
    e = e[np.isfinite(e)]
    runs = []
    goals = random_configurations(scene, args.targets, max_offset=0.4, rng=rng)
    for q_goal in goals:
        runs.append(servo_run(scene, model, scene.robot.q_reference.copy(), q_goal, args.sigma, rng))
    ok = [r for r in runs if r.get("converged")]
    lam = None if model.distortion is None else [model.distortion[c]["lambda"] for c in ("left", "right")]
    return {
        "robot": name, "n_joints": scene.robot.n_joints, "rig": "random" if random_rig else "default",
        "k1": list(k1), "lambda": lam, "residual_px": model.residual_rms_px, "n_outliers": model.n_outliers,
        "held_out_median_px": float(np.median(e)), "held_out_p95_px": float(np.percentile(e, 95)),
        "servo_success": f"{len(ok)}/{len(runs)}",
        "servo_periods_median": float(np.median([r["periods"] for r in ok])) if ok else float("nan"),
        "motion_ratio_max": float(max(r["motion_ratio"] for r in ok)) if ok else float("nan"),
        "fit_s": t_fit, "runs": runs,
        "lens_statistic": None if ev is None else ev.statistic,
        "barrel_statistic": None if ev is None else ev.barrel_statistic(),
        "reach": None if ev is None else ev.reach.tolist(),
        "lens_warnings": [w.split(":")[0] + ": " + w.split(":")[1].strip() for w in model.warnings if w.startswith("lens:")],
    }


def write(rows: list[dict], args: argparse.Namespace, file_stem: str, meta: dict) -> None:
    write_json(args.out / f"{file_stem}.json", rows)
    lines = ["# Generality: example-robot-data arms × rigs × lens distortion", "",
             f"σ = {args.sigma} px; lens: pinhole or OpenCV k1 = {K1[0]} (left) / {K1[1]} (right); calibrate "
             "with the lens model on auto; held-out: 100 random configurations within ±0.5 rad of the "
             "reference, noise-free truth vs `predict_images`; servo: targets within ±0.4 rad, σ-noisy "
             "images, 0.3 px tolerance, ≤ 100 periods; motion: joint path length / straight distance to "
             "the goal configuration (max over the runs). `python benchmarks/generality.py"
             f"{' --quick' if args.quick else ''} --targets {args.targets}` on commit {commit_label(meta)}; "
             "the two lens rows of a rig share the rig, "
             "the trial noise and the servo targets; fit s is wall time of scene, trials and calibration.", "",
             "| robot | joints | rig | k1 | fitted λ (L/R) | residual px | held-out median px | held-out p95 px | "
             "servo | periods (median) | motion (max) | fit s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lam = "—" if r["lambda"] is None else "%.3f / %.3f" % tuple(r["lambda"])
        lines.append(f"| {r['robot']} | {r['n_joints']} | {r['rig']} | {r['k1'][0]:.2f} | {lam} | "
                     f"{r['residual_px']:.3f} | {r['held_out_median_px']:.3f} | {r['held_out_p95_px']:.3f} | "
                     f"{r['servo_success']} | {r['servo_periods_median']:.0f} | {r['motion_ratio_max']:.2f} | "
                     f"{r['fit_s']:.0f} |")
    # The two lens rows of a rig share rig, noise and targets: their ratio is the lens's cost.
    ratios = []
    for r in rows:
        if r["k1"][0] != 0.0:
            base = next((b for b in rows if b["robot"] == r["robot"] and b["rig"] == r["rig"]
                         and b["k1"][0] == 0.0), None)
            if base is not None:
                ratios.append((r["robot"], r["rig"], r["held_out_median_px"] / base["held_out_median_px"],
                               r["held_out_p95_px"] / base["held_out_p95_px"], r["lambda"] is not None, r))
    if ratios:
        lines += ["", "k1 = %.2f against the same rig, noise and targets without distortion (held-out median / "
                  "p95; λ kept by the lens test? its barrel statistic, how far out the trial markers reach "
                  "in half-diagonals (left / right), and the lens warning when it kept none):" % K1[0], "",
                  "| robot | rig | median ratio | p95 ratio | λ kept | barrel statistic | reach | warning |",
                  "|---|---|---|---|---|---|---|---|"]

        def evidence(r):
            if r.get("barrel_statistic") is None:
                return "— | — | —"
            return (f"{r['barrel_statistic']:.1f} | {r['reach'][0]:.2f} / {r['reach'][1]:.2f} | "
                    f"{'; '.join(r['lens_warnings']) or '—'}")

        lines += [f"| {n} | {rig} | {a:.2f} | {b:.2f} | {'yes' if kept else 'no'} | {evidence(r)} |"
                  for n, rig, a, b, kept, r in ratios]
        ratios = [(n, a, b, kept) for n, _, a, b, kept, _ in ratios]
        lines.append(f"\nmax ratio: median {max(a for _, a, _, _ in ratios):.2f}, "
                     f"p95 {max(b for _, _, b, _ in ratios):.2f}")
    lams = [r for r in rows if r["k1"][0] == 0.0]
    if lams:
        lines.append(f"pinhole rows with a lens kept: {sum(r['lambda'] is not None for r in lams)} of {len(lams)}")
    write_markdown(args.out / f"{file_stem}.md", lines, meta)


def main(args: argparse.Namespace) -> None:
    run = Run(__file__)
    rows = []
    rigs = (False,) if args.quick else (False, True)
    if args.quick:
        args.targets = 1
    file_stem = stem("generality", args.quick)
    for name in args.robots:
        for random_rig in rigs:
            for k1 in ((0.0, 0.0), K1):
                # Each arm and rig its own generator (a case's servo periods do not change the next
                # case's rig), the same for both lenses: the same rig, trial noise and targets, so
                # their ratio is the lens's cost.
                rng = np.random.default_rng([args.seed, zlib.crc32(name.encode()), int(random_rig)])
                r = run_case(name, random_rig, k1, args, rng)
                rows.append(r)
                print(f"{r['robot']:10s} {r['n_joints']}  {r['rig']:7s} k1 {r['k1'][0]:5.2f}  "
                      f"λ {'-' if r['lambda'] is None else '%.3f/%.3f' % tuple(r['lambda'])}  "
                      f"res {r['residual_px']:.3f}  held-out {r['held_out_median_px']:.3f}/{r['held_out_p95_px']:.3f}  "
                      f"servo {r['servo_success']} ({r['servo_periods_median']:.0f} periods, motion ≤ "
                      f"{r['motion_ratio_max']:.2f}×)  fit {r['fit_s']:.0f} s", flush=True)
                write(rows, args, file_stem, run.meta())  # after every case: a long run is never lost
    print(f"wrote {args.out / (file_stem + '.md')}")


def cli() -> argparse.Namespace:
    ap = parser(__doc__, quick="one rig (default), both lenses, one target per arm: a smoke run",
                robots=["rx90", *EXAMPLE_ROBOTS], sigma=0.1)
    ap.add_argument("--targets", type=int, default=3, help="servo targets per arm, rig and lens")
    ap.add_argument("--seed", type=int, default=0, help="seed of rigs, noise and targets")
    return ap.parse_args()


if __name__ == "__main__":
    main(cli())
