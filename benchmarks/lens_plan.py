"""Planned trials that determine the lens: the pipeline a user runs, on a lens rig and its pinhole twin.

Per arm and rig (the rigs of benchmarks/lens_decision.py, plus the UR10 default rig of
benchmarks/generality.py), with OpenCV-polynomial barrel lenses (k1 = −0.2 left, −0.16 right) and
without (the pinhole twin: the same rig, the same noise streams), σ = 0.1 px:

- default: the project's default trials (9 positions per joint over ±0.6 rad) → `calibrate`
  (the numbers lens_decision.py and generality.py report);
- planned: a short first trial (5 positions, ±0.3 rad) → `calibrate` → `plan_trials` (defaults:
  A-optimal, 9 positions per joint within the robot's limits, the lens parameters weighed:
  `PlanConfig(distortion="auto")`, at λ = 0 when the first fit kept no lens) → the plan recorded
  → `calibrate`;
- planned, λ not weighed: the same first model planned with `distortion="none"` (the design
  ignores the lens's parameters), recorded with the same noise stream → `calibrate`.

Every `calibrate` is the default one (lens on "auto"). Held-out median / p95: 100 random
configurations within ±0.5 rad of the reference, noise-free truth vs `predict_images` (as in
lens_decision.py); the ratio of a lens rig to its pinhole twin under the same pipeline is what the
lens costs (the issue's floor: ≤ 1.5×). Also: whether the pinhole twin loses anything by planning
with λ (planned / planned-without-λ on pinhole data), how far out the recorded markers reach (in
half-diagonals), the final λ and its standard error from the model's covariance, and the lens
warning. Writes benchmarks/results/lens_plan.{md,json}.

    python benchmarks/lens_plan.py [--quick] [--robots z1 ...] [--seeds 2 3]

``--quick``: the two rigs where the default trials miss the floor (z1 seed 2 default rig, UR10
default rig).
"""

from __future__ import annotations

import argparse
import time
import warnings
import zlib

import numpy as np

import lens_decision  # the arms and seeds of its rigs
from _common import Run, parser, stem, write_json, write_markdown
from projkin.estimation.calibration import calibrate
from projkin.estimation.plan import PlanConfig, plan_trials
from projkin.sim.scene import make_scene
from projkin.sim.trials import held_out_errors, make_trials, observe_many, random_configurations
from projkin.trials import TrialData
from projkin.estimation.uncertainty import predicted_error

K1 = (-0.2, -0.16)
FLOOR = 1.5
PINHOLE_FLOOR = 1.05
VARIANTS = ("default", "planned", "planned_no_lambda")


def held_out(scene, model) -> tuple[float, float]:
    e = held_out_errors(scene, model, 100, 0.5)
    e = e[np.isfinite(e)]
    return float(np.median(e)), float(np.percentile(e, 95))


def reach(trials: TrialData) -> float:
    """How far out the recorded markers reach: the largest distance from the image centre, in
    half-diagonals (1: a corner), over both images."""
    w, h = trials.image_size
    centre, R = np.array([(w - 1) / 2, (h - 1) / 2]), np.hypot(w, h) / 2
    d = [np.linalg.norm(x - centre, axis=-1) for x in (trials.left, trials.right)]
    return float(np.nanmax(np.stack(d)) / R)


def summary(scene, trials: TrialData, model, extra: dict | None = None) -> dict:
    med, p95 = held_out(scene, model)
    u = model.uncertainty
    # The model's own expectation of its held-out error at the same configurations (its
    # covariance, λ's share included): free of the one noise draw's luck that the measured
    # error of a single fit carries.
    q = random_configurations(scene, 100, max_offset=0.5, rng=np.random.default_rng(123))
    predicted = predicted_error(model, q)["rms_px"] if u is not None else float("nan")
    lam_se = None if u is None or u.lens is None else np.sqrt(np.diag(u.covariance)[-2:]).tolist()
    return {"median_px": med, "p95_px": p95, "predicted_rms_px": predicted, "reach": reach(trials),
            "samples": int(len(trials.q)),
            "lambda": None if model.distortion is None else [model.distortion[c]["lambda"] for c in ("left", "right")],
            "lambda_se": lam_se,
            "lens_warning": next((w.split(":")[1].strip() for w in model.warnings if w.startswith("lens:")), None),
            **(extra or {})}


def run_lens(name: str, scene_rng_seed: list[int], random_rig: bool, k1, sigma: float, draw: int = 0) -> dict:
    """All three pipelines on one rig with lens k1 (the scene and noise seeded alike for both lenses)."""
    rng = np.random.default_rng(scene_rng_seed)
    scene = make_scene(name, rng=rng, random_rig=random_rig)
    scene.rig.k1 = k1
    out = {}
    t0 = time.process_time()
    default = make_trials(scene, sigma=sigma, rng=rng)  # as lens_decision.py / generality.py draw them
    out["default"] = summary(scene, default, calibrate(default))
    seed = [*scene_rng_seed, 1] + ([draw] if draw else [])  # draw 0: the single-draw run's streams
    first = make_trials(scene, span=0.3, n_positions=5, sigma=sigma, rng=np.random.default_rng(seed + [1]))
    m0 = calibrate(first)
    out["first"] = summary(scene, first, m0)
    for variant, mode in (("planned", "auto"), ("planned_no_lambda", "none")):
        plan = plan_trials(m0, scene.robot.q_lower, scene.robot.q_upper, PlanConfig(distortion=mode))
        left, right = observe_many(scene, plan.q, sigma=sigma, rng=np.random.default_rng(seed + [2]))
        t = TrialData(image_size=tuple(scene.rig.image_size), q=plan.q, joint=plan.joint, left=left, right=right,
                      reference_q=plan.reference_q)
        out[variant] = summary(scene, t, calibrate(t), {"travel": plan.travel,
                                                        "plan_predicted_rms_px": plan.predicted_rms_px})
    out["cpu_s"] = time.process_time() - t0
    return out


def run_rig(name: str, seed_key: list[int], random_rig: bool, label: str, sigma: float, draw: int = 0) -> dict:
    fits = {k: run_lens(name, seed_key, random_rig, k, sigma, draw) for k in ((0.0, 0.0), K1)}
    pin, lens = fits[(0.0, 0.0)], fits[K1]
    row = {"robot": name, "rig": label, "draw": draw, "pinhole": pin, "lens": lens}
    for v in VARIANTS:
        row[f"ratio_{v}"] = [lens[v]["median_px"] / pin[v]["median_px"], lens[v]["p95_px"] / pin[v]["p95_px"]]
        row[f"predicted_ratio_{v}"] = lens[v]["predicted_rms_px"] / pin[v]["predicted_rms_px"]
    # What planning with λ costs (or gains) the same data without a lens, and the lens rig.
    for twin in ("pinhole", "lens"):
        f = fits[(0.0, 0.0)] if twin == "pinhole" else fits[K1]
        row[f"{twin}_planned_over_no_lambda"] = [f["planned"]["median_px"] / f["planned_no_lambda"]["median_px"],
                                                 f["planned"]["p95_px"] / f["planned_no_lambda"]["p95_px"]]
        row[f"{twin}_planned_over_default"] = [f["planned"]["median_px"] / f["default"]["median_px"],
                                               f["planned"]["p95_px"] / f["default"]["p95_px"]]
    return row


def rigs(args: argparse.Namespace) -> list[tuple]:
    if args.quick:
        out = [("z1", [2, 0, 7], False, "s2 default")]
    else:
        out = [(n, [s, int(rr), 7], rr, f"s{s} {'random' if rr else 'default'}")
               for n in args.robots for s in args.seeds for rr in (False, True)]
    if args.ur10 or args.quick:
        # generality.py's generator of the UR10 default rig (seed 0).
        out.append(("ur10", [0, zlib.crc32(b"ur10"), 0], False, "generality default"))
    return out


def write(rows: list[dict], args: argparse.Namespace, file_stem: str, elapsed: float, meta: dict) -> None:
    write_json(args.out / f"{file_stem}.json", rows)

    def pair(v):
        return f"{v[0]:.2f} / {v[1]:.2f}"

    def lam(f):
        if f["lambda"] is None:
            return "—" + (" (warned)" if f["lens_warning"] else "")
        se = f["lambda_se"]
        return f"{f['lambda'][0]:.3f} ± {se[0]:.3f}" if se else f"{f['lambda'][0]:.3f}"

    lines = ["# Planned trials that determine the lens (`benchmarks/lens_plan.py`)", "",
             f"{'Quick' if args.quick else 'Full'} run, {elapsed / 60:.1f} min. σ = {args.sigma} px; lens: OpenCV k1 = "
             f"{K1[0]} (left) / {K1[1]} (right) against the pinhole twin (same rig, same noise streams). Pipelines: "
             "**default** — the default trials (9 positions per joint, ±0.6 rad) → `calibrate`; **planned** — a "
             "5-position ±0.3 rad first trial → `calibrate` → `plan_trials` (A-optimal, 9 positions, λ weighed: "
             "`--distortion auto`, at λ = 0 when the first fit kept no lens) → recorded → `calibrate`; **no λ** — "
             "the same first model planned with `--distortion none` → recorded → `calibrate`. Every `calibrate` "
             "is the default (lens on auto). Held-out: 100 configurations within ±0.5 rad, noise-free truth. "
             "Ratio = lens rig / pinhole twin under the same pipeline (median / p95; floor ≤ 1.5). reach: how far "
             "out the recorded markers reach, half-diagonals. λ (left) ± its standard error from the model's "
             "covariance; — : no lens kept ((warned): the lens was called not determined). pred.: the ratio of the "
             "two final models' own predicted held-out RMS (`predicted_error` at the same configurations, from "
             "each model's covariance, λ's share included): the expected cost of the lens, without the one noise "
             "draw's luck of a measured ratio (a model that kept no lens on a lens rig does not know its own misfit: "
             "there it is no guide).", "",
             "| robot | rig | default ratio | planned ratio | planned pred. | no-λ ratio | reach default / planned / no λ (lens rig) "
             "| λ default | λ planned | pinhole twin: planned / no λ | pinhole twin: planned / default | "
             "lens rig: planned / default |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        L = r["lens"]
        draw = f" d{r['draw']}" if args.draws > 1 else ""
        lines.append(f"| {r['robot']} | {r['rig']}{draw} | {pair(r['ratio_default'])} | **{pair(r['ratio_planned'])}** | "
                     f"{r['predicted_ratio_planned']:.2f} | {pair(r['ratio_planned_no_lambda'])} | {L['default']['reach']:.2f} / {L['planned']['reach']:.2f} / "
                     f"{L['planned_no_lambda']['reach']:.2f} | {lam(L['default'])} | {lam(L['planned'])} | "
                     f"{pair(r['pinhole_planned_over_no_lambda'])} | {pair(r['pinhole_planned_over_default'])} | "
                     f"{pair(r['lens_planned_over_default'])} |")
    lines.append("")
    for v, label in (("default", "default trials"), ("planned", "planned (λ weighed)"),
                     ("planned_no_lambda", "planned, λ not weighed")):
        ok = sum(max(r[f"ratio_{v}"]) <= FLOOR for r in rows)
        worst = max(rows, key=lambda r: max(r[f"ratio_{v}"]))
        pred = np.array([r[f"predicted_ratio_{v}"] for r in rows])
        lines.append(f"- {label}: {ok} of {len(rows)} rigs within {FLOOR}× (median and p95); worst "
                     f"{max(worst[f'ratio_{v}']):.2f}× ({worst['robot']} {worst['rig']}); predicted RMS ratio "
                     f"{np.nanmin(pred):.2f}–{np.nanmax(pred):.2f}× (median {np.nanmedian(pred):.2f})")
    for twin in ("pinhole", "lens"):
        v = np.array([r[f"{twin}_planned_over_no_lambda"] for r in rows])
        g = np.exp(np.mean(np.log(v), axis=0))
        lines.append(f"- {twin} {'twins' if twin == 'pinhole' else 'rigs'}, planned with λ / without: max of median "
                     f"and p95 ≤ {PINHOLE_FLOOR}× on {int(np.sum(v.max(axis=1) <= PINHOLE_FLOOR))} of {len(rows)}; worst "
                     f"{v.max():.2f}×, best {v.min():.2f}×; geometric mean {g[0]:.3f} (median) / {g[1]:.3f} (p95)")
    for twin in ("pinhole", "lens"):
        v = np.array([r[f"{twin}_planned_over_default"] for r in rows])
        lines.append(f"- {twin} {'twins' if twin == 'pinhole' else 'rigs'}, planned / default trials: median error "
                     f"{v[:, 0].min():.2f}–{v[:, 0].max():.2f}×, p95 {v[:, 1].min():.2f}–{v[:, 1].max():.2f}×")
    kept = sum(r["lens"]["planned"]["lambda"] is not None for r in rows)
    kept_default = sum(r["lens"]["default"]["lambda"] is not None for r in rows)
    lines.append(f"- lens rigs with the lens kept: default trials {kept_default} of {len(rows)}, planned {kept} of {len(rows)}; "
                 f"pinhole twins with a lens kept: default {sum(r['pinhole']['default']['lambda'] is not None for r in rows)}, "
                 f"planned {sum(r['pinhole']['planned']['lambda'] is not None for r in rows)}")
    write_markdown(args.out / f"{file_stem}.md", lines, meta)


def main(args: argparse.Namespace) -> None:
    run = Run(__file__)
    file_stem = stem("lens_plan", args.quick, f"draws{args.draws}" if args.draws > 1 else None)
    rows = []
    start = time.time()
    for (name, key, rr, label), draw in ((rig, d) for rig in rigs(args) for d in range(args.draws)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = run_rig(name, key, rr, label, args.sigma, draw)
        rows.append(r)
        print(f"{name:7s} {label:18s} d{draw} default {r['ratio_default'][0]:.2f}/{r['ratio_default'][1]:.2f}  planned "
              f"{r['ratio_planned'][0]:.2f}/{r['ratio_planned'][1]:.2f}  no-λ {r['ratio_planned_no_lambda'][0]:.2f}/"
              f"{r['ratio_planned_no_lambda'][1]:.2f}  pinhole planned/no-λ {r['pinhole_planned_over_no_lambda'][0]:.2f}/"
              f"{r['pinhole_planned_over_no_lambda'][1]:.2f}  reach {r['lens']['default']['reach']:.2f}->"
              f"{r['lens']['planned']['reach']:.2f}  ({time.time() - start:.0f} s)", flush=True)
        write(rows, args, file_stem, time.time() - start, run.meta())  # after every rig: a long run is never lost
    print(f"wrote {args.out / (file_stem + '.md')}")


def cli() -> argparse.Namespace:
    ap = parser(__doc__, quick="only the two rigs where the default trials miss the floor", robots=lens_decision.ROBOTS,
                sigma=0.1)
    ap.add_argument("--seeds", type=int, nargs="*", default=lens_decision.SEEDS, help="seeds of the lens_decision rigs")
    ap.add_argument("--ur10", action=argparse.BooleanOptionalAction, default=True,
                    help="also the UR10 default rig of generality.py")
    ap.add_argument("--draws", type=int, default=1,
                    help="noise draws of the first trial and the planned recordings per rig (the rig and the default "
                         "trials stay those of lens_decision.py / generality.py)")
    return ap.parse_args()


if __name__ == "__main__":
    main(cli())
