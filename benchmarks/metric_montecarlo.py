"""Monte Carlo of metric self-calibration errors against image noise (issue 4, docs/method.md §6).

For each noise level σ and each arm (the RX90-like arm with its default rig, the UR5 with a
random rig, random 6R arms with random rigs) and several noise draws: simulate the trial
motions (9 positions over ±0.6 rad per joint), calibrate the projective model, self-calibrate
(linear upgrade, then the metric bundle adjustment on the model's predictions), and compare
with the simulator's truth: the worst axis-angle error [deg], the worst link-ratio error, the
worst relative focal-length error, the worst principal-point error [px]. A second table varies
the trial span at σ = 0.1 px.

Prints the tables and writes benchmarks/results/metric_montecarlo.md and .json.

    python benchmarks/metric_montecarlo.py [--draws 3] [--quick]
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from _common import RESULTS, Run, parser, write_json, write_markdown
from parallel import run_cases
from projkin.estimation.calibration import calibrate
from projkin.metric import self_calibrate, truth_summary
from projkin.sim.scene import make_scene
from projkin.sim.trials import make_trials
from projkin.threads import limit_process_blas

SIGMAS = (0.05, 0.1, 0.2, 0.5)
ARMS = [("rx90", 0, False), ("ur5", 2, True), ("random6r", 3, True), ("random6r", 4, True),
        ("random6r", 5, True), ("random6r", 6, True)]
SPANS = (0.3, 0.6, 1.0)
TARGETS = {"angle_deg": 0.5, "length": 0.02, "focal": 0.02}  # issue 4, at σ = 0.1 px


def errors(r, t: dict) -> dict:
    Ks = [(r.K_left, np.asarray(t["K_left"])), (r.K_right, np.asarray(t["K_right"]))]
    return {
        "angle_deg": float(np.abs(r.axis_angles_deg - t["axis_angles_deg"]).max()),
        "length": float(np.abs(r.link_lengths - t["link_lengths"]).max()),
        "focal": float(max(abs(K[i, i] / Kt[i, i] - 1) for K, Kt in Ks for i in (0, 1))),
        "principal_px": float(max(np.abs(K[:2, 2] - Kt[:2, 2]).max() for K, Kt in Ks)),
    }


def linear_errors(r, t: dict) -> dict:
    lin = r.linear
    Ks = [(lin["K_left"], np.asarray(t["K_left"])), (lin["K_right"], np.asarray(t["K_right"]))]
    return {
        "angle_deg": float(np.abs(lin["axis_angles_deg"] - t["axis_angles_deg"]).max()),
        "length": float(np.abs(lin["link_lengths"] - t["link_lengths"]).max()),
        "focal": float(max(abs(K[i, i] / Kt[i, i] - 1) for K, Kt in Ks for i in (0, 1))),
        "principal_px": float(max(np.abs(K[:2, 2] - Kt[:2, 2]).max() for K, Kt in Ks)),
    }


def run_case(robot: str, seed: int, random_rig: bool, sigma: float, draw: int, span: float = 0.6) -> dict:
    scene = make_scene(robot, rng=np.random.default_rng(seed), random_rig=random_rig)
    p, d = scene.robot.joint_axes(np.zeros(scene.robot.n_joints))
    rig = scene.rig
    t = truth_summary(p, d, rig.K_left, rig.K_right)
    trials = make_trials(scene, span=span, sigma=sigma, rng=np.random.default_rng(1000 * seed + draw + 1))
    t0 = time.perf_counter()
    model = calibrate(trials)
    t1 = time.perf_counter()
    r = self_calibrate(model)
    t2 = time.perf_counter()
    r_t = self_calibrate(model, trials)
    t3 = time.perf_counter()
    return {"robot": robot, "seed": seed, "sigma": sigma, "draw": draw, "span": span,
            "model_rms_px": model.residual_rms_px, "metric_rms_px": r.rms_px,
            "metric_trials_rms_px": r_t.rms_px,
            "refined": errors(r, t), "trials": errors(r_t, t), "linear": linear_errors(r, t),
            "calibrate_s": t1 - t0, "self_calibrate_s": max(t2 - t1, t3 - t2),
            "warnings": r.warnings, "warnings_trials": r_t.warnings}


def try_case(*args, **kw) -> dict:
    """``run_case``, or ``{"failure": ...}`` when it raised (counted as a failure)."""
    try:
        return run_case(*args, **kw)
    except (ValueError, RuntimeError, np.linalg.LinAlgError) as e:
        return {"failure": {"case": [str(a) for a in args], **{k: str(v) for k, v in kw.items()}, "error": str(e)}}


def _case(task: tuple) -> dict:
    args, kw = task
    return try_case(*args, **kw)


FAILURES: list[dict] = []


def family(robot: str) -> str:
    return "RX90-like" if robot == "rx90" else "UR5 + random 6R"


def summarise(records: list[dict], key: str) -> dict:
    out = {}
    for stage in ("refined", "trials", "linear"):
        for m in ("angle_deg", "length", "focal", "principal_px"):
            v = np.array([r[stage][m] for r in records])
            out[f"{stage}.{m}"] = {"median": float(np.median(v)), "max": float(v.max())}
    out["n"] = len(records)
    out["self_calibrate_s_max"] = float(max(r["self_calibrate_s"] for r in records))
    return out


def fmt(s: dict, m: str, scale: float = 1.0, digits: int = 3) -> str:
    return f"{scale * s[m]['median']:.{digits}f} / {scale * s[m]['max']:.{digits}f}"


def table(groups: dict, label: str) -> list[str]:
    lines = [f"| {label} | arms | runs | angle [deg] | link ratio | focal [%] | principal pt [px] | "
             "on trials: angle [deg] | on trials: link ratio | on trials: focal [%] | "
             "linear: angle [deg] | linear: focal [%] | meets targets |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]

    def meets(s, stage):
        return (s[f"{stage}.angle_deg"]["max"] < TARGETS["angle_deg"] and s[f"{stage}.length"]["max"] < TARGETS["length"]
                and s[f"{stage}.focal"]["max"] < TARGETS["focal"])

    for (x, fam), s in groups.items():
        ok = {(True, True): "yes", (True, False): "yes (predictions)", (False, True): "yes (on trials)",
              (False, False): "no"}[(meets(s, "refined"), meets(s, "trials"))]
        lines.append(f"| {x} | {fam} | {s['n']} | {fmt(s, 'refined.angle_deg')} | {fmt(s, 'refined.length', 1, 4)} | "
                     f"{fmt(s, 'refined.focal', 100, 2)} | {fmt(s, 'refined.principal_px', 1, 1)} | "
                     f"{fmt(s, 'trials.angle_deg')} | {fmt(s, 'trials.length', 1, 4)} | {fmt(s, 'trials.focal', 100, 2)} | "
                     f"{fmt(s, 'linear.angle_deg')} | {fmt(s, 'linear.focal', 100, 2)} | {ok} |")
    return lines


def main(draws: int = 3, quick: bool = False, jobs: int = 1, dask: str | None = None, out: Path = RESULTS) -> dict:
    run = Run(__file__)
    limit_process_blas()  # one BLAS thread, whatever the import order (projkin.threads)
    arms = ARMS[:3] if quick else ARMS
    sigmas = SIGMAS
    t_start = time.perf_counter()
    sigma_tasks = [((*arm, sigma, k), {}) for sigma in sigmas for arm in arms for k in range(draws)]
    span_tasks = [((*arm, 0.1, k), {"span": span}) for span in SPANS if span != 0.6  # 0.6: the σ rows
                  for arm in arms for k in range(max(1, draws - 1))]
    records, span_records = [], []
    for i, rec in enumerate(run_cases(_case, sigma_tasks + span_tasks, jobs=jobs, dask=dask)):
        args, kw = (sigma_tasks + span_tasks)[i]
        if "failure" in rec:
            print(f"failed: {args} {kw}: {rec['failure']['error']}", flush=True)
            FAILURES.append(rec["failure"])
            continue
        (records if i < len(sigma_tasks) else span_records).append(rec)
        e = rec["refined"]
        print(f"σ={args[3]:<5} {args[0]:>8}#{args[1]} draw {args[4]}{' span ' + str(kw['span']) if kw else ''}: "
              f"angle {e['angle_deg']:.3f}° length {e['length']:.4f} focal {100 * e['focal']:.2f} %", flush=True)
    span_records += [r for r in records if r["sigma"] == 0.1 and r["draw"] < max(1, draws - 1)]

    by_sigma = {}
    for sigma in sigmas:
        for fam in ("RX90-like", "UR5 + random 6R"):
            rs = [r for r in records if r["sigma"] == sigma and family(r["robot"]) == fam]
            if rs:
                by_sigma[(sigma, fam)] = summarise(rs, "sigma")
    by_span = {}
    for span in SPANS:
        for fam in ("RX90-like", "UR5 + random 6R"):
            rs = [r for r in span_records if r["span"] == span and family(r["robot"]) == fam]
            if rs:
                by_span[(span, fam)] = summarise(rs, "span")

    meta = run.meta()
    machine = meta["machine"]
    md = ["# Metric self-calibration: Monte Carlo (`benchmarks/metric_montecarlo.py`)", "",
          "Simulated trial motions (9 positions per joint over ±span about the reference, 4 markers, "
          "two 1024×768 cameras ~2 m away), projective calibration, then `projkin.metric.self_calibrate` "
          "(linear upgrade + metric bundle adjustment). Errors against the "
          "simulator's truth, each the worst over the arm's 5 axis pairs or 4 focal lengths, shown as "
          "**median / max over runs**. Main columns: bundle adjustment on the model's predictions "
          "(`projkin metric MODEL.json`); *on trials*: on the observations (`--trials`, `projkin report`); "
          "*linear*: the linear upgrade alone. Targets at σ = 0.1 px (issue 4): angle < 0.5°, link ratio "
          "< 0.02, focal < 2 %. Arms: " + ", ".join(f"{a}#{s}" for a, s, _ in arms) + f"; {draws} noise draws each.",
          "", "## Errors against image noise σ (span ±0.6 rad)", ""]
    md += table(by_sigma, "σ [px]")
    md += ["", "## Errors against the trial span (σ = 0.1 px)", ""]
    md += table(by_span, "span [rad]")
    t_max = max(r["self_calibrate_s"] for r in records + span_records)
    md += ["", f"Failed runs (calibration or self-calibration raised): {len(FAILURES)}"
           + (": " + "; ".join(f"{f['case']}: {f['error']}" for f in FAILURES) if FAILURES else "") + "."]
    md += ["", f"Slowest `self_calibrate`: {t_max:.2f} s. Machine: {machine}; total {time.perf_counter() - t_start:.0f} s.",
           ""]
    print(write_markdown(out / "metric_montecarlo.md", md, meta).read_text())
    res = {"machine": machine, "draws": draws, "arms": [list(a) for a in arms], "sigmas": list(sigmas),
           "spans": list(SPANS), "targets": TARGETS,
           "by_sigma": [{"sigma": k[0], "family": k[1], **v} for k, v in by_sigma.items()],
           "by_span": [{"span": k[0], "family": k[1], **v} for k, v in by_span.items()],
           "failures": FAILURES, "records": records, "span_records": [r for r in span_records if r["span"] != 0.6]}
    write_json(out / "metric_montecarlo.json", res, meta)
    return res


def cli() -> None:
    ap = parser(__doc__, quick="three arms only", jobs=1)
    ap.add_argument("--draws", type=int, default=3, help="noise draws per arm and σ")
    a = ap.parse_args()
    main(a.draws, a.quick, a.jobs, a.dask, a.out)


if __name__ == "__main__":
    # Run as the module 'metric_montecarlo', not as __main__, so the worker processes of --jobs/--dask import
    # its functions by name instead of unpickling copies of them.
    import metric_montecarlo

    metric_montecarlo.cli()
