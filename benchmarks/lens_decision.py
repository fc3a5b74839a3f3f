"""The lens decision of `calibrate`: the likelihood-ratio statistic against what each choice costs.

For each arm, rig (default and random) and lens (pinhole, OpenCV k1 = −0.2 / −0.16), the same trial
data (σ = 0.1 px) are fitted with pinhole cameras (`--distortion none`) and with the lens always
fitted (`division`); the held-out median and p95 (100 random configurations within ±0.5 rad,
noise-free truth vs `predict_images`) are divided by those of the pinhole fit of the same rig
without distortion. Beside them the statistics `auto` decides on (`lens_evidence`,
`LensEvidence.supported`: the one-sided barrel statistic above `barrel_threshold()` ≈ 7.3, the
χ̄² 1 % level, or the two-sided statistic above χ²(2) at 0.1 %, 13.8), what `auto` therefore gives,
what the earlier two-sided test alone (χ²(2) 1 %, 9.2) gave, how far out the trial markers reach and
the corner shift of a lens that could pass unseen (when `auto` warns). Writes
benchmarks/results/lens_decision.{md,json}.

    python benchmarks/lens_decision.py [--robots z1 bravo7 ...] [--seeds 2 3] [--quick]
"""

from __future__ import annotations

import argparse

import numpy as np

from _common import Run, parser, stem, write_json, write_markdown
import projkin.estimation.calibration as calibration
import projkin.estimation.lens_test as lens_test
from projkin.sim.scene import make_scene
from projkin.sim.trials import held_out_errors, make_trials

K1 = (-0.2, -0.16)
ROBOTS = ["z1", "bravo7", "ur3", "kinova", "rx90"]  # small plates in view are where the decision is hard
SEEDS = [2, 3]


def held_out(scene, model) -> tuple[float, float]:
    e = held_out_errors(scene, model, 100, 0.5)
    e = e[np.isfinite(e)]
    return float(np.median(e)), float(np.percentile(e, 95))


def centre_shift(model) -> list[list[float]] | None:
    """(2, 2) the fitted lens centres less the image centre (None: pinhole)."""
    if model.distortion is None:
        return None
    w, h = model.image_size
    return [[c - o for c, o in zip(model.distortion[cam]["centre"], ((w - 1) / 2, (h - 1) / 2))]
            for cam in ("left", "right")]


def run_rig(name: str, seed: int, random_rig: bool, sigma: float, centre_offset: float = 0.0) -> list[dict]:
    """Both lenses on one rig: ratios to the pinhole fit of the pinhole lens."""
    fits = {}
    for k1 in ((0.0, 0.0), K1):
        rng = np.random.default_rng([seed, int(random_rig), 7])
        scene = make_scene(name, rng=rng, random_rig=random_rig)
        scene.rig.k1 = k1
        for K in (scene.rig.K_left, scene.rig.K_right):
            K[:2, 2] += [centre_offset, -0.75 * centre_offset]
        trials = make_trials(scene, sigma=sigma, rng=rng)
        none = calibration.calibrate(trials, distortion="none")
        seen = {}
        original = lens_test.lens_evidence

        def spy(*a, **kw):
            seen["evidence"] = original(*a, **kw)
            return seen["evidence"]

        lens_test.lens_evidence = spy  # the evidence of this very fit
        try:
            division = calibration.calibrate(trials, distortion="division")
        finally:
            lens_test.lens_evidence = original
        fits[k1[0]] = (held_out(scene, none), held_out(scene, division), seen["evidence"], centre_shift(division))
    base = fits[0.0][0]
    rows = []
    for k1, (none, division, ev, shift) in fits.items():
        stat = ev.statistic
        kept = ev.supported()
        auto = division if kept else none
        two_sided = division if stat > lens_test.lens_threshold() else none
        rows.append({"robot": name, "seed": seed, "rig": "random" if random_rig else "default", "k1": k1,
                     "statistic": stat, "kept": bool(kept), "reach": ev.reach.tolist(),
                     "lambda": ev.lam.tolist(), "lambda_se": ev.lam_se.tolist(),
                     "unseen_bend_px": (ev.unseen_lambda() * ev.scale_px).tolist(),
                     "barrel_statistic": ev.barrel_statistic(), "correlation": ev.correlation,
                     "barrel_threshold": lens_test.barrel_threshold(correlation=ev.correlation),
                     "warned": bool(not kept and (ev.supported(lens_test.WEAK_LENS_SIGNIFICANCE)
                                                  or ev.undetermined())),
                     "none": [none[0] / base[0], none[1] / base[1]],
                     "division": [division[0] / base[0], division[1] / base[1]],
                     "auto": [auto[0] / base[0], auto[1] / base[1]],
                     "centre_shift_px": shift,
                     "two-sided": [two_sided[0] / base[0], two_sided[1] / base[1]]})
    return rows


def write(rows: list[dict], args: argparse.Namespace, file_stem: str, meta: dict) -> None:
    write_json(args.out / f"{file_stem}.json", rows)
    lines = ["# The lens decision: test statistic against the cost of each choice", "",
             f"σ = {args.sigma} px; held-out median / p95 as ratios to the pinhole fit of the same rig without "
             f"distortion (≤ 1.05 on pinhole data and ≤ 1.5 with k1 = {K1[0]} are the targets); `auto` keeps the "
             f"lens when the barrel statistic (λ ≤ 0) exceeds its χ̄² 1 % level "
             f"(≈ {lens_test.barrel_threshold():.1f}) "
             f"or the two-sided statistic exceeds χ²(2) at 0.1 % ({lens_test.lens_threshold(0.001):.1f}); "
             f"two-sided: the earlier rule, χ²(2) at 1 % ({lens_test.lens_threshold():.1f}). "
             f"`python benchmarks/lens_decision.py{' --quick' if args.quick else ''}"
             f"{f' --centre-offset {args.centre_offset:g}' if args.centre_offset else ''}"
             f"{' --fixed-centre' if args.fixed_centre else ''}`"
             f"{f' (principal points, so the centres of distortion, moved by ({args.centre_offset:g}, {-0.75 * args.centre_offset:g}) px)' if args.centre_offset else ''}.", "",
             "reach: how far out the trial markers reach, in half-diagonals from the image centre (left / right); "
             "unseen: the corner shift (px) of a lens that could pass the test unseen (√7.3 · se(λ) · R); "
             "warned: `auto` kept no lens and warned (weak evidence or a lens that could pass unseen).", "",
             "centre: where the lens fit (`division`) put the centres of distortion, px from the image centre "
             "(left; right; — : at the image centre).", "",
             "| robot | seed | rig | k1 | reach | statistic | barrel statistic | unseen px | none | division | two-sided | auto | centre |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def pair(v):
        return f"{v[0]:.2f} / {v[1]:.2f}"

    def centre(v):
        if v is None or not np.any(v):
            return "—"
        return "; ".join(f"{c[0]:+.0f}, {c[1]:+.0f}" for c in v)

    for r in rows:
        lines.append(f"| {r['robot']} | {r['seed']} | {r['rig']} | {r['k1']:.2f} | {pair(r['reach'])} | "
                     f"{r['statistic']:.1f} | {r['barrel_statistic']:.1f}"
                     f"{' (kept)' if r['kept'] else ' (warned)' if r['warned'] else ''} | "
                     f"{r['unseen_bend_px'][0]:.0f} / {r['unseen_bend_px'][1]:.0f} | {pair(r['none'])} | "
                     f"{pair(r['division'])} | {pair(r['two-sided'])} | {pair(r['auto'])} | {centre(r['centre_shift_px'])} |")
    pin = [r for r in rows if r["k1"] == 0.0]
    lens = [r for r in rows if r["k1"] != 0.0]
    for label, sel, limit in (("pinhole data", pin, 1.05), (f"k1 = {K1[0]}", lens, 1.5)):
        if sel:
            lines.append("")
            for mode in ("none", "division", "two-sided", "auto"):
                ok = sum(max(r[mode]) <= limit for r in sel)
                worst = max(max(r[mode]) for r in sel)
                lines.append(f"- {label}, {mode}: {ok} of {len(sel)} within {limit}× (median and p95), worst {worst:.2f}×")
            miss = [r for r in sel if max(r["auto"]) > limit]
            lines.append(f"- {label}, auto misses: {len(miss)}, of which warned {sum(r['warned'] for r in miss)}"
                         + "".join(f"; {r['robot']} s{r['seed']} {r['rig']} (reach {max(r['reach']):.2f}, "
                                   f"statistic {r['statistic']:.1f})" for r in miss))
            lines.append(f"- {label}: `auto` warned on {sum(r['warned'] for r in sel)} of {len(sel)}")
    write_markdown(args.out / f"{file_stem}.md", lines, meta)


def main(args: argparse.Namespace) -> None:
    run = Run(__file__)
    file_stem = stem("lens_decision", args.quick, f"offset{args.centre_offset:g}" if args.centre_offset else None,
                     "fixed_centre" if args.fixed_centre else None)
    if args.fixed_centre:
        lens_test.CENTRE_MAX_SE = 0.0  # no standard error is below it: the centres never move
    robots, seeds, rigs = (args.robots[:1], args.seeds[:1], (False,)) if args.quick else (args.robots, args.seeds, (False, True))
    rows: list[dict] = []
    for name in robots:
        for seed in seeds:
            for random_rig in rigs:
                for r in run_rig(name, seed, random_rig, args.sigma, args.centre_offset):
                    rows.append(r)
                    print(f"{r['robot']:9s} s{r['seed']} {r['rig']:7s} k1 {r['k1']:5.2f}  statistic {r['statistic']:7.1f}"
                          f"{' kept' if r['kept'] else ' warn' if r['warned'] else '     '}  reach {max(r['reach']):.2f}  none {r['none'][0]:.2f}/{r['none'][1]:.2f}  "
                          f"division {r['division'][0]:.2f}/{r['division'][1]:.2f}  auto {r['auto'][0]:.2f}/"
                          f"{r['auto'][1]:.2f}  barrel statistic {r['barrel_statistic']:.1f}", flush=True)
                write(rows, args, file_stem, run.meta())  # after every rig: a long run is never lost
    print(f"wrote {args.out / (file_stem + '.md')}")


def cli() -> argparse.Namespace:
    ap = parser(__doc__, quick="one arm, one seed, the default rig: a smoke run", robots=ROBOTS, sigma=0.1)
    ap.add_argument("--seeds", type=int, nargs="*", default=SEEDS, help="seeds of the rigs and trial noise")
    ap.add_argument("--centre-offset", type=float, default=0.0, metavar="D",
                    help="move both cameras' principal points (OpenCV's centre of distortion) by (D, −0.75 D) px off "
                         "the image centre: `calibrate` then estimates the lens centres where the data determine them")
    ap.add_argument("--fixed-centre", action=argparse.BooleanOptionalAction, default=False,
                    help="hold the lens centres at the image centre (what `--centre-offset` costs without their "
                         "estimate)")
    return ap.parse_args()


if __name__ == "__main__":
    main(cli())
