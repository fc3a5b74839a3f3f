"""Planned vs uniform trial motions: held-out error of the next fit and the robot time it costs.

Per scene, noise level σ and data draw (fixed seeds):

1. a short first trial (5 positions per joint, ±0.3 rad about the reference), calibrated;
2. ``projkin.estimation.plan.plan_trials`` on that model with the robot's joint limits (defaults: 9
   positions per joint, 20 px margin, the whole feasible working region), the plan recorded in
   the simulator with noise σ and calibrated;
3. the uniform design of the same size: 9 evenly spaced positions per joint over ±0.6 rad (the
   project's default trials), recorded with the same σ and calibrated;
4. for reference, 9 evenly spaced positions over the plan's feasible intervals ("wide"): how
   much of the gain is the span alone, and how much the exchange adds;
5. the D-optimal plan (``PlanConfig(criterion="D")``, mean log-determinant of the predicted 2×2
   covariances) from the same first model, recorded with its own noise stream and calibrated.

Both models are scored on the same 100 random configurations within ±0.5 rad of the reference
against the noise-free simulator (``projkin.sim.trials.held_out_errors``). A fit counts as broken
when its held-out median exceeds 5 σ. Robot time is the total joint travel (Σ|Δq| from the
reference through every sample and back), the first trial's listed beside the planned one.
Writes ``benchmarks/results/design.md`` and ``design.json``.

    python benchmarks/design.py [--quick] [--sigma 0.1 ...] [--draws N]

``--quick``: 2 scenes, σ = 0.1, 1 draw (about two minutes); the full run: 8 scenes, σ = 0.1 and
0.5, 3 draws (about 15 minutes on a quiet 2-core machine).
"""

from __future__ import annotations

import sys
import time
import warnings

import numpy as np

from _common import Run, machine, parser, stem, write_json, write_markdown
from projkin.estimation.calibration import calibrate
from projkin.estimation.plan import PlanConfig, joint_travel, plan_trials, recording_order
from projkin.sim.scene import make_scene
from projkin.sim.trials import held_out_errors, make_trials, observe_many
from projkin.trials import TrialData
from projkin.estimation.uncertainty import predicted_error
from projkin.sim.trials import random_configurations

SCENES = [("rx90", 0, False), ("ur5", 0, False), ("rx90", 1, True), ("ur5", 2, True),
          ("random6r", 3, True), ("random6r", 4, True), ("random6r", 5, True), ("random6r", 6, True)]
QUICK_SCENES = [("rx90", 0, False), ("random6r", 3, True)]
BROKEN_SIGMAS = 5.0


def one_draw(robot: str, seed: int, random_rig: bool, sigma: float, draw: int,
             region: float | None = None) -> dict:
    scene = make_scene(robot, rng=np.random.default_rng(seed), random_rig=random_rig)
    rng = np.random.default_rng([seed, draw, int(round(1000 * sigma))])
    first = make_trials(scene, span=0.3, n_positions=5, sigma=sigma, rng=rng)
    m0 = calibrate(first)
    t0 = time.process_time()
    plan = plan_trials(m0, scene.robot.q_lower, scene.robot.q_upper, PlanConfig(positions=9, region_offset=region))
    plan_s = time.process_time() - t0
    left, right = observe_many(scene, plan.q, sigma=sigma, rng=rng)
    t_plan = TrialData(image_size=tuple(scene.rig.image_size), q=plan.q, joint=plan.joint, left=left,
                       right=right, reference_q=plan.reference_q)
    m_plan = calibrate(t_plan)
    t_uni = make_trials(scene, span=0.6, n_positions=9, sigma=sigma, rng=rng)
    m_uni = calibrate(t_uni)
    # The lab planner's idea alone: uniform spacing over the same feasible intervals (own noise
    # stream, so the two designs above see the data they would without this arm).
    q_wide, j_wide = [], []
    for i in range(len(plan.reference_q)):
        for v in np.linspace(plan.intervals[i, 0], plan.intervals[i, 1], 9):
            q_wide.append(np.r_[plan.reference_q[:i], v, plan.reference_q[i + 1:]])
            j_wide.append(i)
    q_wide, j_wide = np.array(q_wide), np.array(j_wide)
    order = recording_order(q_wide, j_wide, plan.reference_q)
    q_wide, j_wide = q_wide[order], j_wide[order]
    lw, rw = observe_many(scene, q_wide, sigma=sigma, rng=np.random.default_rng([seed, draw, int(round(1000 * sigma)), 1]))
    m_wide = calibrate(TrialData(image_size=tuple(scene.rig.image_size), q=q_wide, joint=j_wide, left=lw, right=rw,
                                 reference_q=plan.reference_q))
    t0 = time.process_time()
    plan_d = plan_trials(m0, scene.robot.q_lower, scene.robot.q_upper,
                         PlanConfig(positions=9, region_offset=region, criterion="D"))
    plan_d_s = time.process_time() - t0
    ld, rd = observe_many(scene, plan_d.q, sigma=sigma, rng=np.random.default_rng([seed, draw, int(round(1000 * sigma)), 2]))
    m_d = calibrate(TrialData(image_size=tuple(scene.rig.image_size), q=plan_d.q, joint=plan_d.joint, left=ld,
                              right=rd, reference_q=plan_d.reference_q))
    q_held = random_configurations(scene, 100, max_offset=0.5, rng=np.random.default_rng(123))
    out = {"robot": robot, "seed": seed, "random_rig": random_rig, "sigma": sigma, "draw": draw,
           "plan_cpu_s": plan_s, "travel_first": joint_travel(first.q, first.reference_q),
           "travel_planned": plan.travel, "travel_uniform": joint_travel(t_uni.q, t_uni.reference_q),
           "missing_planned": int(np.isnan(left).any(-1).sum() + np.isnan(right).any(-1).sum()),
           "span_planned": np.ptp(plan.q, axis=0).tolist()}
    out["travel_wide"] = joint_travel(q_wide, plan.reference_q)
    out["travel_d"] = plan_d.travel
    out["plan_d_cpu_s"] = plan_d_s
    out["same_design_d"] = bool(np.allclose(np.sort(plan_d.q, axis=0), np.sort(plan.q, axis=0)))
    for name, m in (("planned", m_plan), ("uniform", m_uni), ("wide", m_wide), ("d", m_d)):
        e = held_out_errors(scene, m)
        med = float(np.nanmedian(e))
        out[f"held_out_{name}"] = med
        out[f"broken_{name}"] = bool(not np.isfinite(med) or med > BROKEN_SIGMAS * sigma)
        out[f"predicted_rms_{name}"] = predicted_error(m, q_held)["rms_px"] if m.uncertainty else None
        out[f"measured_rms_{name}"] = float(np.sqrt(np.nanmean(e**2)))
    return out


def summarise(rows: list[dict]) -> list[dict]:
    table = []
    keys = sorted({(r["sigma"], r["robot"], r["seed"], r["random_rig"]) for r in rows})
    for sigma, robot, seed, rr in keys:
        rs = [r for r in rows if (r["sigma"], r["robot"], r["seed"], r["random_rig"]) == (sigma, robot, seed, rr)]
        p = float(np.median([r["held_out_planned"] for r in rs]))
        u = float(np.median([r["held_out_uniform"] for r in rs]))
        w = float(np.median([r["held_out_wide"] for r in rs]))
        per = [r["held_out_planned"] / r["held_out_uniform"] for r in rs]
        per_w = [r["held_out_planned"] / r["held_out_wide"] for r in rs]
        dd = float(np.median([r["held_out_d"] for r in rs]))
        per_d = [r["held_out_d"] / r["held_out_uniform"] for r in rs]
        table.append({"scene": f"{robot}/{seed}{' random rig' if rr else ''}", "sigma": sigma, "draws": len(rs),
                      "planned_px": p, "uniform_px": u, "ratio": p / u, "ratio_min": min(per),
                      "ratio_max": max(per),
                      "wide_px": w, "ratio_wide": p / w, "ratio_wide_min": min(per_w), "ratio_wide_max": max(per_w),
                      "broken": sum(r["broken_planned"] + r["broken_uniform"] for r in rs),
                      "broken_wide": sum(r["broken_wide"] for r in rs),
                      "d_px": dd, "ratio_d": dd / u, "ratio_d_min": min(per_d), "ratio_d_max": max(per_d),
                      "broken_d": sum(r["broken_d"] for r in rs),
                      "travel_d": float(np.mean([r["travel_d"] for r in rs])),
                      "same_design_d": sum(r["same_design_d"] for r in rs),
                      "plan_d_cpu_s": float(np.mean([r["plan_d_cpu_s"] for r in rs])),
                      "travel_wide": float(np.mean([r["travel_wide"] for r in rs])),
                      "travel_first": float(np.mean([r["travel_first"] for r in rs])),
                      "travel_planned": float(np.mean([r["travel_planned"] for r in rs])),
                      "travel_uniform": float(np.mean([r["travel_uniform"] for r in rs])),
                      "pred_over_meas_planned": float(np.median([r["predicted_rms_planned"] / r["measured_rms_planned"]
                                                                 for r in rs])),
                      "plan_cpu_s": float(np.mean([r["plan_cpu_s"] for r in rs]))})
    return table


def markdown(table: list[dict], elapsed: float, quick: bool, label: str = "") -> str:
    lines = ["# Planned vs uniform trial motions (`benchmarks/design.py`)", "",
             f"{label or ('Quick run' if quick else 'Full run')}, {elapsed / 60:.1f} min, {machine()}. "
             "Held-out median (px) over 100 configurations within ±0.5 rad (noise-free truth), median over the "
             "draws; ratio = planned / uniform (per-draw range in brackets). Both designs have 9 positions per "
             "joint (54 samples). Planned: `projkin plan` defaults on a model from a 5-position ±0.3 rad first "
             "trial. Travel: Σ|Δq| [rad] from the reference through the samples and back; the first trial's "
             "travel is extra robot time of the planned route. pred/meas: the planned fit's predicted held-out "
             "RMS over its measured one. Wide: 9 evenly spaced positions over the same feasible intervals as the "
             "plan (what widening the spans alone gives; the exchange's own share is planned / wide).", "",
             "| scene | σ [px] | draws | planned [px] | uniform ±0.6 [px] | planned / uniform | broken fits "
             "(planned + uniform) | travel planned (+ first) | travel uniform | wide [px] | planned / wide "
             "| pred/meas | plan CPU [s] |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for t in sorted(table, key=lambda t: (t["sigma"], t["scene"])):
        lines.append(f"| {t['scene']} | {t['sigma']:g} | {t['draws']} | {t['planned_px']:.4f} | {t['uniform_px']:.4f} "
                     f"| **{t['ratio']:.2f}** [{t['ratio_min']:.2f}–{t['ratio_max']:.2f}] | {t['broken']} | "
                     f"{t['travel_planned']:.1f} (+{t['travel_first']:.1f}) | {t['travel_uniform']:.1f} | "
                     f"{t['wide_px']:.4f} | {t['ratio_wide']:.2f} [{t['ratio_wide_min']:.2f}–{t['ratio_wide_max']:.2f}] | "
                     f"{t['pred_over_meas_planned']:.2f} | {t['plan_cpu_s']:.1f} |")
    worst = max(t["ratio"] for t in table)
    broken = sum(t["broken"] for t in table)
    worst_draw = max(t["ratio_max"] for t in table)
    wide = float(np.median([t["ratio_wide"] for t in table]))
    lines += ["", f"Worst scene ratio planned / uniform: {worst:.2f} (target ≤ 0.80), worst single draw "
              f"{worst_draw:.2f}; broken fits: {broken} (wide design: {sum(t['broken_wide'] for t in table)}). "
              f"Planned / wide, median over scenes: {wide:.2f}.",
              "The planned route costs more robot time: it uses the wide spans the joint limits and the "
              "cameras allow (that is where the gain comes from: the error falls like span^-1.1).",
              "", "## D-optimal beside A-optimal", "",
              "The same first model planned with `--criterion D` (mean log-determinant of the predicted 2×2 "
              "covariances over the region), recorded with its own noise stream, scored on the same held-out "
              "configurations. Same design: draws whose D plan chose exactly the A plan's positions.", "",
              "| scene | σ [px] | A-planned [px] | D-planned [px] | uniform [px] | A / uniform | D / uniform "
              "| broken D fits | same design | travel A | travel D | plan CPU A / D [s] |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for t in sorted(table, key=lambda t: (t["sigma"], t["scene"])):
        lines.append(f"| {t['scene']} | {t['sigma']:g} | {t['planned_px']:.4f} | {t['d_px']:.4f} | {t['uniform_px']:.4f} "
                     f"| {t['ratio']:.2f} | **{t['ratio_d']:.2f}** [{t['ratio_d_min']:.2f}–{t['ratio_d_max']:.2f}] "
                     f"| {t['broken_d']} | {t['same_design_d']}/{t['draws']} | {t['travel_planned']:.1f} | "
                     f"{t['travel_d']:.1f} | {t['plan_cpu_s']:.1f} / {t['plan_d_cpu_s']:.1f} |")
    lines += ["", f"Worst scene ratio D-planned / uniform: {max(t['ratio_d'] for t in table):.2f}, worst single "
              f"draw {max(t['ratio_d_max'] for t in table):.2f}; broken D fits: {sum(t['broken_d'] for t in table)}; "
              f"D / A held-out, median over scenes: "
              f"{float(np.median([t['d_px'] / t['planned_px'] for t in table])):.2f}."]
    return "\n".join(lines) + "\n"


def main() -> None:
    run = Run(__file__)
    ap = parser(__doc__, quick="2 scenes, sigma 0.1, 1 draw")
    ap.add_argument("--sigma", type=float, nargs="+", default=None, help="noise levels (default 0.1 0.5)")
    ap.add_argument("--draws", type=int, default=None, help="noise draws per scene and level (default 3)")
    ap.add_argument("--region", type=float, default=None,
                    help="plan for the working region reference ± this (default: the whole feasible box)")
    args = ap.parse_args()
    scenes = QUICK_SCENES if args.quick else SCENES
    sigmas = tuple(args.sigma) if args.sigma else ((0.1,) if args.quick else (0.1, 0.5))
    draws = args.draws if args.draws else (1 if args.quick else 3)
    jobs = [(s, sg, d) for sg in sigmas for s in scenes for d in range(draws)]
    rows = []
    start = time.time()
    for k, ((robot, seed, rr), sigma, d) in enumerate(jobs):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rows.append(one_draw(robot, seed, rr, sigma, d, args.region))
        r = rows[-1]
        print(f"[{k + 1}/{len(jobs)}] {robot}/{seed} σ={sigma} draw {d}: planned {r['held_out_planned']:.4f} "
              f"D {r['held_out_d']:.4f} uniform {r['held_out_uniform']:.4f} ({time.time() - start:.0f} s)", file=sys.stderr, flush=True)
    table = summarise(rows)
    label = ""
    if args.sigma or args.draws or args.region:
        label = (f"Partial run (σ = {', '.join(f'{v:g}' for v in sigmas)}, {draws} draw(s)"
                 + (f", plans for the region reference ± {args.region:g}" if args.region else "") + ")")
    text = markdown(table, time.time() - start, args.quick, label)
    print(text)
    partial = args.sigma or args.draws or args.region  # a partial run never overwrites the full one
    name = stem("design", args.quick, f"sigma{'-'.join(f'{v:g}' for v in sigmas)}_draws{draws}" if partial else None,
                f"region{args.region:g}" if args.region else None)
    meta = run.meta()
    write_markdown(args.out / f"{name}.md", text, meta)
    write_json(args.out / f"{name}.json", {"table": table, "runs": rows}, meta)


if __name__ == "__main__":
    main()
