"""Hand-set targets in the lab: how close a workpiece alignment brings the real plate to the
aligned pose, and how long the target check takes.

For each robot and seed the lab runs its trial motions and fit (flat images, σ px of detection
noise); then for each of the workpiece's marks it sets the alignment target (the plate at the
mark's pose, projected through the simulated cameras), servoes with the lab's default gain,
tolerance (0.25 px RMS) and hand-set target settle (``app.lab.hand_targets.HAND_SETTLE``;
``--settle-periods N`` and ``--settle-px PX`` change it, ``--settle-periods 0`` is the servo
without it) and measures, in the simulator, each marker's distance from where the aligned plate
puts it (mm), the true (noise-free) RMS image error at the end against the measured one, the
detector's bias there (its RMS error on a noise-free image of that pose), and how many periods
the settle took. The check's wall time (``projkin.control.targets.check_target`` through
``app.lab.hand_targets.judge``) is timed on the reachable marks and on the same ghost 0.5 m higher
(unreachable: the multistart IK tries all its restarts).

    python benchmarks/hand_targets.py [--quick] [--settle-periods N] [--settle-px PX]

Writes benchmarks/results/hand_targets.md and hand_targets.json (``_settle<N>[_<PX>px]`` added to
the names when the settle is changed).
"""

from __future__ import annotations

import os
import time
from dataclasses import replace

import numpy as np

from _common import Run, parser, stem, write_json, write_markdown

os.environ.setdefault("PROJKIN_RENDERER", "flat")

import app.lab.hand_targets as target_tools  # noqa: E402
from app.headless import run_until  # noqa: E402
from app.lab import Lab  # noqa: E402
from app.lab_state import CommandKind, LabSettings, Phase  # noqa: E402
from app.lab.hand_targets import TargetAction, judge  # noqa: E402


def run(robot: str, seed: int, sigma: float) -> list[dict]:
    lab = Lab(LabSettings(robot=robot, seed=seed, sigma_px=sigma), animate=0)
    try:
        lab.push(CommandKind.RUN_TRIALS)
        run_until(lab, {Phase.TRIALS}, 300, "trial motions")
        lab.push(CommandKind.FIT)
        run_until(lab, {Phase.FITTING}, 300, "fit")
        tools = lab.target_tools
        rows = []
        for k in range(3):
            lab.push(CommandKind.TARGET_TOOL, TargetAction("align", k))
            lab.tick()
            tools.finish()
            T = tools.T_ghost.copy()
            t0 = time.perf_counter()
            judge(lab.state.model, lab.state.targets, q_start=lab.state.q, q_lower=lab.robot.q_lower,
                  q_upper=lab.robot.q_upper)
            t_reach = time.perf_counter() - t0
            far = T.copy()
            far[2, 3] += 0.5
            uv = lab.scene.rig.project(tools.ghost_markers_world(far))
            t0 = time.perf_counter()
            far_verdict = judge(lab.state.model, uv, outside=~np.isfinite(uv).all(-1), q_start=lab.state.q,
                                q_lower=lab.robot.q_lower, q_upper=lab.robot.q_upper)
            t_far = time.perf_counter() - t0
            row = {"robot": robot, "seed": seed, "sigma_px": sigma, "mark": tools.workpiece.marks[k],
                   "verdict": tools.verdict.level, "far_verdict": far_verdict.level,
                   "check_s": t_reach, "check_far_s": t_far}
            if tools.verdict.reachable:
                lab.push(CommandKind.START_SERVO)
                run_until(lab, {Phase.SERVOING}, 300, "servo")
                X = lab.scene.markers_world(lab.state.q)
                d = 1e3 * np.linalg.norm(X - tools.ghost_markers_world(T), axis=1)
                e_true = lab.scene.rig.project(X) - lab.state.targets
                # The detector's own error at that pose, without the noise: a floor no servo removes.
                noisy = lab.state.settings
                lab.state.settings = replace(noisy, sigma_px=0.0)
                bias = lab.capture(lab.state.q).detections - lab.scene.rig.project(X)
                lab.state.settings = noisy
                log = lab.state.log
                settling = sum("settling" in r for r in log.reason)
                row.update(converged=lab.state.phase == Phase.CONVERGED, periods=log.iterations,
                           settle_periods=settling, error_px=log.error_px[-1],
                           true_px=float(np.sqrt(np.nanmean(np.sum(e_true ** 2, axis=-1)))),
                           bias_px=float(np.sqrt(np.nanmean(np.sum(bias ** 2, axis=-1)))),
                           rms_mm=float(np.sqrt(np.mean(d ** 2))), max_mm=float(d.max()))
            rows.append(row)
            print(row, flush=True)
        return rows
    finally:
        lab.close()


def main() -> int:
    this_run = Run(__file__)
    ap = parser(__doc__, quick="one robot, one seed, σ = 0.1 px")
    ap.add_argument("--settle-periods", type=int, default=None,
                    help="the servo's settle_periods (default: the lab's for hand-set targets; 0: no settle)")
    ap.add_argument("--settle-px", type=float, default=None, help="the servo's settle_px (default: the lab's)")
    args = ap.parse_args()
    settle = {k: v for k, v in (("settle_periods", args.settle_periods), ("settle_px", args.settle_px)) if v is not None}
    target_tools.HAND_SETTLE = {**target_tools.HAND_SETTLE, **settle}
    robots = ("rx90",) if args.quick else ("rx90", "ur5")
    seeds = (0,) if args.quick else (0, 1, 2)
    sigmas = (0.1,) if args.quick else (0.05, 0.1, 0.2)
    rows = [r for robot in robots for seed in seeds for sigma in sigmas for r in run(robot, seed, sigma)]
    name = stem("hand_targets", args.quick, f"settle{target_tools.HAND_SETTLE['settle_periods']}" if settle else None,
                f"{args.settle_px:g}px" if settle and args.settle_px is not None else None)
    meta = this_run.meta()
    write_json(args.out / f"{name}.json", rows)
    lines = ["# Workpiece alignment in the lab (flat images)", "",
             "Per robot and noise σ: alignment runs (3 marks × seeds), how many the check found reachable and "
             "the servo converged on, the markers' distance from the aligned pose after convergence (RMS over "
             "markers, then median and worst run; worst single marker), the true (noise-free) and the measured "
             "RMS image error at the end and the detector's bias there (RMS error on a noise-free image; median "
             "/ worst), the periods (median / worst) and of them the settle's "
             f"(settle_periods = {target_tools.HAND_SETTLE['settle_periods']}, settle_px = "
             f"{target_tools.HAND_SETTLE['settle_px']:g}), "
             "and the check's wall time (median; reachable marks, and the same ghost 0.5 m higher).", "",
             "| robot | σ (px) | runs | reachable | converged | RMS mm (median / worst) | worst marker mm "
             "| true px | measured px | bias px | periods | settle periods | check s | unreachable check s (verdict) |",
             "|:--|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|"]
    for robot in robots:
        for sigma in sigmas:
            rs = [r for r in rows if r["robot"] == robot and r["sigma_px"] == sigma]
            done = [r for r in rs if r.get("converged")]
            rms = [r["rms_mm"] for r in done]
            worst = max((r["max_mm"] for r in done), default=float("nan"))
            far = sorted({r["far_verdict"] for r in rs})
            lines.append(
                f"| {robot} | {sigma:g} | {len(rs)} | {sum(r['verdict'] == 'green' for r in rs)} | {len(done)} | "
                f"{np.median(rms):.2f} / {max(rms, default=float('nan')):.2f} | {worst:.2f} | "
                f"{np.median([r['true_px'] for r in done]):.3f} | {np.median([r['error_px'] for r in done]):.3f} | "
                f"{np.median([r['bias_px'] for r in done]):.3f} / {max(r['bias_px'] for r in done):.3f} | "
                f"{np.median([r['periods'] for r in done]):.0f} / {max(r['periods'] for r in done)} | "
                f"{np.median([r['settle_periods'] for r in done]):.0f} / {max(r['settle_periods'] for r in done)} | "
                f"{np.median([r['check_s'] for r in rs]):.3f} | "
                f"{np.median([r['check_far_s'] for r in rs]):.2f} ({', '.join(far)}) |")
    lines += ["", f"Machine: {os.cpu_count()} cores, shared; `python benchmarks/hand_targets.py"
              f"{' --quick' if args.quick else ''}"
              + "".join(f" --{k.replace('_', '-')} {v:g}" for k, v in settle.items()) + "`."]
    print(write_markdown(args.out / f"{name}.md", lines, meta).read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
