"""The servo's image IK and ``metric`` against the number of joints, up to the CLI's cap (32).

Each joint count runs in a fresh process (its peak resident memory is that run's own) on a random
nR arm from the simulator (`projkin.sim.robot.robot_from_dh`: random DH rows, link lengths
summing to about 1 m, twists of 30–90°) seen by the default rig, and the exact projective model
of it (the simulator's twists and markers through a random projective frame G: what a perfect
calibration gives). Measured, wall and CPU seconds and the peak RSS of:

- the servo's first period towards a random target (0.3 rad per joint away): the cold image IK
  (`solve_image_ik_multistart` with ``explore``, on a redundant arm also the minimum-norm
  solve and `nearest_solution`, as `projkin.control.goal` runs them), with the iterations
  of the winning solve, and a second period (the warm solve);
- the same first period towards targets 20 px off any configuration's images (the multistart's
  worst case: every round of starts runs);
- `projkin.metric.self_calibrate` from the model alone (its metric bundle adjustment on the
  model's predictions over trial-like motions), and with simulated trial motions of 200
  positions per joint (``metric --trials``; the bundle adjustment fits at most
  `projkin.metric.bundle.BUNDLE_SAMPLES` of them).

Prints a table and writes ``benchmarks/results/scale_joints.md`` and ``scale_joints.json``
(``scale_joints_quick`` with ``--quick``), with the growth exponents (slope of log time and log
memory against log n).

    python benchmarks/scale_joints.py            # 8, 16, 24, 32 joints
    python benchmarks/scale_joints.py --quick    # 8 and 16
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

TRIAL_POSITIONS = 200  # per joint, for `metric --trials`: 200 n samples, past BUNDLE_SAMPLES from 16 joints


def random_arm(n: int, rng: np.random.Generator):
    """A random nR arm (`robot_from_dh`): joint 1 vertical, links of 0.5–1.5 × (1 m / n) on a or d,
    twists ±30–90° (no two consecutive axes parallel)."""
    from projkin.sim.robot import robot_from_dh

    dh = np.zeros((n, 4))
    unit = 1.0 / n
    for i in range(n):
        length = rng.uniform(0.5, 1.5) * unit
        a, d = (length, 0.1 * unit) if rng.random() < 0.6 else (0.1 * unit, length)
        dh[i] = [d, a, rng.choice([-1.0, 1.0]) * np.deg2rad(rng.uniform(30, 90)), rng.uniform(-np.pi, np.pi)]
    dh[0, 2] = -np.pi / 2
    lim = np.full(n, np.deg2rad(170))
    return robot_from_dh(f"random{n}r", dh, -lim, lim, np.zeros(n))


def projective_truth(scene, rng: np.random.Generator):
    """The scene's exact projective model in a random frame G (operators G⁻¹ T_i G, markers
    G⁻¹ X, cameras P G): the simulator's twists at q = 0 (eq 11)."""
    from projkin.model import ProjectiveModel

    n = scene.robot.n_joints
    points, dirs = scene.robot.joint_axes(np.zeros(n))
    G = np.eye(4) + 0.1 * rng.normal(size=(4, 4))
    Gi = np.linalg.inv(G)
    ops = []
    for c, w in zip(points, dirs, strict=True):
        W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        T = np.zeros((4, 4))
        T[:3, :3], T[:3, 3] = W, -W @ c
        ops.append(Gi @ T @ G)
    X = np.c_[scene.markers_world(np.zeros(n)), np.ones(len(scene.plate.points_flange))] @ Gi.T
    return ProjectiveModel(
        np.array(ops),
        X / X[:, 3:],
        scene.rig.P_left @ G,
        scene.rig.P_right @ G,
        image_size=scene.rig.image_size,
        residual_rms_px=0.0,
        per_joint_rms_px=[0.0] * n,
        reference_q=scene.robot.q_reference.copy(),
        joint_types=["revolute"] * n,
    )


def _timed(f):
    """(result, wall s, CPU s) of f()."""
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    out = f()
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    return out, time.perf_counter() - t0, r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime


def one_run(n: int, what: str) -> dict:
    """One joint count, one measurement (``what``: "ik" or "metric"), in this process."""
    use_this_checkout()
    from projkin.control.config import ServoConfig
    from projkin.control.servo import Servo
    from projkin.metric import self_calibrate
    from projkin.sim.scene import make_scene
    from projkin.sim.trials import random_configurations
    from projkin.threads import limit_process_blas

    limit_process_blas()
    rng = np.random.default_rng([27, n])
    scene = make_scene(robot=random_arm(n, rng))
    model = projective_truth(scene, rng)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    row: dict = {"n_joints": n, "what": what}
    if what == "ik":
        q0 = scene.robot.q_reference.copy()
        goal = random_configurations(scene, 1, max_offset=0.3, rng=rng)[0]
        servo = Servo(model, *scene.observe(goal), ServoConfig())
        cmd, wall, cpu = _timed(lambda: servo.step(q0, *scene.observe(q0)))
        q_goal = servo.goal.q_goal
        row.update(seconds=wall, cpu_seconds=cpu, reason=cmd.reason,
                   goal_error_px=float(np.median(np.linalg.norm(
                       np.stack(scene.observe(q_goal)) - np.stack(scene.observe(goal)), axis=-1)))
                   if q_goal is not None else None)
        q1 = scene.robot.check_q(q0 + servo.config.dt * cmd.qdot)
        _, wall2, cpu2 = _timed(lambda: servo.step(q1, *scene.observe(q1)))
        row.update(warm_seconds=wall2, warm_cpu_seconds=cpu2)
        # No configuration reproduces targets 20 px off the arm's images: every round of the
        # multistart runs (its worst case, bounded by its starts and iteration caps).
        tl, tr = (x + 20.0 * rng.normal(size=x.shape) for x in scene.observe(goal))
        off = Servo(model, tl, tr, ServoConfig())
        cmd_off, wall3, cpu3 = _timed(lambda: off.step(q0, *scene.observe(q0)))
        row.update(unreachable_seconds=wall3, unreachable_cpu_seconds=cpu3, unreachable_reason=cmd_off.reason)
    elif what == "metric_trials":
        from projkin.sim.trials import make_trials

        trials = make_trials(scene, span=0.3, n_positions=TRIAL_POSITIONS, sigma=0.1, rng=rng, truth=False)
        result, wall, cpu = _timed(lambda: self_calibrate(model, trials))
        row.update(seconds=wall, cpu_seconds=cpu, refined=bool(result.refined), rms_px=float(result.rms_px),
                   n_warnings=len(result.warnings), n_samples=trials.n_samples, n_points=int(result.n_points))
    else:
        result, wall, cpu = _timed(lambda: self_calibrate(model))
        row.update(seconds=wall, cpu_seconds=cpu, refined=bool(result.refined),
                   rms_px=float(result.rms_px), n_warnings=len(result.warnings))
    row.update(peak_rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
               rss_before_mib=base / 1024.0)
    return row


def main(sizes: list[int], timeout: float, name: str, out_dir: Path, run: Run) -> dict:
    rows = []
    for what in ("ik", "metric", "metric_trials"):
        for n in sizes:
            print(f"{what}, {n} joints ...", file=sys.stderr, flush=True)
            row = run_child(__file__, [str(n), what], timeout)
            if row["seconds"] is None:
                rows.append({"n_joints": n, "what": what, **row})
                continue
            rows.append(row)
            print(f"  {row['seconds']:.2f} s, peak {row['peak_rss_mib']:.0f} MiB", file=sys.stderr, flush=True)
    out = {"machine": machine(), "load_average": list(os.getloadavg()), "rows": rows}
    write(out, name, out_dir, run.meta())
    return out


def write(out: dict, name: str, out_dir: Path = RESULTS, meta: dict | None = None) -> None:
    """The two tables and the exponents (stdout, ``name``.md in ``out_dir``) and the JSON."""
    lines = [
        "# The servo's image IK and metric against the number of joints",
        "",
        "`python benchmarks/scale_joints.py`: a random nR arm from the simulator and its exact projective "
        "model in a random frame; one fresh process per joint count and measurement, one BLAS thread. The "
        "2-core machine is shared, so wall times are upper bounds (load average at the end: "
        f"{', '.join(f'{v:.1f}' for v in out['load_average'])}); the CPU time is the run's own.",
        "",
        "The servo's first period (cold image IK: multistart, minimum-norm solve, nearest solution) and "
        "its second (warm IK):",
        "",
        "| joints | first period [s] | CPU [s] | second period [s] | unreachable target [s] | peak RSS [MiB] | "
        "goal's images off [px] | reason |",
        "|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    ik = [r for r in out["rows"] if r["what"] == "ik"]
    for r in ik:
        if not r.get("seconds"):
            lines.append(f"| {r['n_joints']} | | | | | | | {r.get('note', '')} |")
            continue
        off = "" if r.get("goal_error_px") is None else f"{r['goal_error_px']:.3f}"
        lines.append(f"| {r['n_joints']} | {r['seconds']:.2f} | {r['cpu_seconds']:.2f} | {r['warm_seconds']:.3f} | "
                     f"{r['unreachable_seconds']:.2f} | {r['peak_rss_mib']:.0f} | {off} | {r['reason']} |")
    lines += ["", "`metric` (`self_calibrate` from the model alone, with its bundle adjustment):", "",
              "| joints | time [s] | CPU [s] | peak RSS [MiB] | RSS of the run [MiB] | refined | RMS [px] | warnings |",
              "|---:|---:|---:|---:|---:|---|---:|---:|"]
    met = [r for r in out["rows"] if r["what"] == "metric"]
    for r in met:
        if not r.get("seconds"):
            lines.append(f"| {r['n_joints']} | | | | | | | {r.get('note', '')} |")
            continue
        lines.append(f"| {r['n_joints']} | {r['seconds']:.2f} | {r['cpu_seconds']:.2f} | {r['peak_rss_mib']:.0f} | "
                     f"{r['peak_rss_mib'] - r['rss_before_mib']:.0f} | {'yes' if r['refined'] else 'no'} | "
                     f"{r['rms_px']:.3g} | {r['n_warnings']} |")
    lines += ["", f"`metric --trials` (simulated trial motions, {TRIAL_POSITIONS} positions per joint, σ = 0.1 px; the "
              "bundle adjustment fits at most `BUNDLE_SAMPLES` = 2,000 of them, evenly spread):", "",
              "| joints | samples | time [s] | CPU [s] | peak RSS [MiB] | RSS of the run [MiB] | refined | RMS [px] | "
              "points fitted |",
              "|---:|---:|---:|---:|---:|---:|---|---:|---:|"]
    tri = [r for r in out["rows"] if r["what"] == "metric_trials"]
    for r in tri:
        if not r.get("seconds"):
            lines.append(f"| {r['n_joints']} | | | | | | | | {r.get('note', '')} |")
            continue
        lines.append(f"| {r['n_joints']} | {r['n_samples']} | {r['seconds']:.1f} | {r['cpu_seconds']:.1f} | "
                     f"{r['peak_rss_mib']:.0f} | {r['peak_rss_mib'] - r['rss_before_mib']:.0f} | "
                     f"{'yes' if r['refined'] else 'no'} | {r['rms_px']:.3g} | {r['n_points']} |")
    for label, rows in (("IK (first period)", ik), ("metric", met), ("metric --trials", tri)):
        done = [r for r in rows if r.get("seconds")]
        ns = [r["n_joints"] for r in done]
        lines.append(f"\nGrowth exponents, {label} (slope of log against log n): CPU time "
                     f"**{exponent(ns, [r['cpu_seconds'] for r in done]):.2f}**, memory above the process's start "
                     f"**{exponent(ns, [max(r['peak_rss_mib'] - r['rss_before_mib'], 1.0) for r in done]):.2f}**.")
    text = "\n".join(lines)
    print(text)
    write_markdown(out_dir / f"{name}.md", text, meta)
    write_json(out_dir / f"{name}.json", out, meta)


if __name__ == "__main__":
    run = Run(__file__)
    p = parser(__doc__, quick="8 and 16 joints")
    p.add_argument("--sizes", type=int, nargs="+", default=[8, 16, 24, 32])
    p.add_argument("--timeout", type=float, default=600.0, help="seconds per run before giving up")
    p.add_argument("--child", nargs=2, default=None, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child is not None:
        print(json.dumps(one_run(int(a.child[0]), a.child[1])))
    else:
        main([8, 16] if a.quick else a.sizes, a.timeout, stem("scale_joints", a.quick), a.out, run)
