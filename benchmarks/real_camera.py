"""The servo seen through a real camera: barrel lens, noise, vignetting, motion blur and latency.

For each arm (rx90, ur5, a random 6R, and arms nothing was tuned on) with an ArUco plate and
cameras with GitHub issue 28's lens (k1 −0.15, k2 0.02, principal points (+12, −8) px off centre,
noise σ 2 gray levels, 25 % vignetting): a model is calibrated from sharp trial images (rendered
by MuJoCo, JPEG q85, tags detected: `projkin.sim.real_camera.camera_trials`, the lens estimated by
`calibrate`'s default), a few reachable targets are drawn (every tag found in both sharp images at
the goal), and `projkin.control.servo.Servo` with its default config runs on `CameraPlant` under

- **sharp**: exposure 0, no latency;
- **sharp + latency 1**: exposure 0, commands acting one period late;
- **blur 30 % + latency 1**: the shutter open over the last 30 % of each period's motion
  (6 renders averaged), commands one period late;

and, when ``Servo.step`` takes ``t`` and ``t_image``, the last two again with the plant's reading
and image times passed. Scored on the TRUE (noise-free, lens-distorted projection) RMS image error
per period: periods to first reach 0.5 px, their ratio to the sharp plant's on the same target,
the largest error after first reaching 0.5 px (should stay ≤ 1 px), the final error, marker images
lost (inside an image, not found) and periods with fewer than 3 markers found in both images.

    python benchmarks/real_camera.py [--quick] [--jobs 2]

Writes benchmarks/results/real_camera.md and real_camera.json (``--quick``: real_camera_quick.*).
"""

from __future__ import annotations

import inspect
import os
import time
from dataclasses import asdict, replace
from functools import cache
from pathlib import Path

import numpy as np
from _common import Run, commit_label, parser, stem, write_json, write_markdown
from parallel import run_all

from projkin.baselines.plant import rms_error
from projkin.control.servo import Servo
from projkin.estimation.calibration import calibrate
from projkin.geometry.kinematics import predict_images
from projkin.sim.real_camera import CameraPlant, RealCamera, camera_trials
from projkin.sim.scene import make_scene
from projkin.sim.trials import random_configurations
from projkin.threads import limit_process_blas

ARMS = [("rx90", 0, False), ("ur5", 2, True), ("random6r", 3, True), ("ur10", 4, True), ("panda", 5, True)]
QUICK_ARMS = ARMS[:3]
CAMERA = RealCamera()  # the camera
CONDITIONS = {"sharp": CAMERA.sharp(), "sharp + latency 1": replace(CAMERA.sharp(), latency_periods=1),
              "blur 30 % + latency 1": CAMERA, "blur 30 % + latency 1, tags tracked through blur": CAMERA}
# Conditions whose plant finds the blurred tags by their blurred templates (`CameraPlant(track_blur=True)`,
# `projkin.vision.tags.TagTracker`) instead of decoding them only.
TRACKED = {"blur 30 % + latency 1, tags tracked through blur"}
REACH_PX, BOUND_PX, OFFSET = 0.5, 1.0, 0.5


def servo_takes_times() -> bool:
    """Whether ``Servo.step`` accepts the keyword arguments ``t`` and ``t_image``."""
    params = inspect.signature(Servo.step).parameters
    return "t" in params and "t_image" in params


@cache
def scene_of(key):
    name, seed, random_rig = key
    return make_scene(name, rng=np.random.default_rng(seed), random_rig=random_rig)


def calibrate_arm(task) -> dict:
    """Model from sharp trial images, held-out error against the truth, and the targets."""
    key, n_targets = task
    limit_process_blas()
    scene = scene_of(key)
    t0 = time.perf_counter()
    trials, _ = camera_trials(scene, CAMERA, rng=np.random.default_rng(key[1]))
    found = float(np.isfinite(np.stack([trials.left, trials.right])).all(-1).mean())
    model = calibrate(trials)
    t_fit = time.perf_counter() - t0
    plant = CameraPlant(scene, scene.robot.q_reference, camera=CAMERA.sharp(), rng=np.random.default_rng(1))
    qs = random_configurations(scene, 30, max_offset=OFFSET, rng=np.random.default_rng(50 + key[1]), margin=30)
    errs = []
    for q in qs[:20]:
        truth = np.stack(plant.true_images_at(q))
        pred = np.stack(predict_images(model, q))
        errs += list(np.hypot(*(pred - truth).reshape(-1, 2).T))
    # targets: every tag found in both sharp images at the goal
    goals = []
    for q in qs:
        if len(goals) == n_targets:
            break
        plant.place(q)
        _, left, right = plant.read()
        if np.isfinite(np.stack([left, right])).all():
            goals.append(q)
    plant.close()
    return {"key": key, "model": model, "goals": goals, "trial_found": found, "fit_s": t_fit,
            "held_out_px": float(np.nanmedian(errs)), "lens": model.distortion is not None}


def run_one(task) -> dict:
    key, model, goal, target, condition, with_times, steps = task
    limit_process_blas()
    scene = scene_of(key)
    camera = CONDITIONS[condition]
    plant = CameraPlant(scene, scene.robot.q_reference, camera=camera, rng=np.random.default_rng([key[1], target]),
                        track_blur=condition in TRACKED)
    tl, tr = plant.true_images_at(goal)
    servo = Servo(model, tl, tr)
    errors, lost, blind = [], 0, 0
    for _ in range(steps):
        errors.append(rms_error(*plant.true_images(), tl, tr))
        q, left, right = plant.read()
        lost += plant.lost
        blind += int((np.isfinite(left).all(-1) & np.isfinite(right).all(-1)).sum() < 3)
        kw = {"t": plant.t, "t_image": plant.t_image} if with_times else {}
        plant.command(servo.step(q, left, right, **kw).qdot)
    errors.append(rms_error(*plant.true_images(), tl, tr))
    plant.close()
    e = np.array(errors)
    hit = np.flatnonzero(e < REACH_PX)
    first = int(hit[0]) if hit.size else None
    return {"arm": key[0], "target": target, "condition": condition, "times": with_times,
            "periods": first, "max_after_px": float(np.nanmax(e[first:])) if first is not None else None,
            "final_px": float(e[-1]), "lost": lost, "blind_periods": blind, "errors": e.tolist()}


def main(quick: bool, jobs: int, dask: str | None, out: Path) -> dict:
    run = Run(__file__)
    limit_process_blas()
    arms = QUICK_ARMS if quick else ARMS
    n_targets, steps = (2, 40) if quick else (4, 50)
    t0 = time.perf_counter()
    fits = run_all(calibrate_arm, [(k, n_targets) for k in arms], "calibrate", jobs=jobs, dask=dask)
    times = servo_takes_times()
    tasks = []
    for f in fits:
        for t, goal in enumerate(f["goals"]):
            for c in CONDITIONS:
                tasks.append((f["key"], f["model"], goal, t, c, False, steps))
                if times and c != "sharp":
                    tasks.append((f["key"], f["model"], goal, t, c, True, steps))
    runs = run_all(run_one, tasks, "servo", jobs=jobs, dask=dask)
    sharp = {(r["arm"], r["target"]): r["periods"] for r in runs if r["condition"] == "sharp"}
    for r in runs:
        s = sharp.get((r["arm"], r["target"]))
        r["ratio"] = r["periods"] / s if r["periods"] is not None and s else None
    meta = run.meta()
    res = {"commit": commit_label(meta), "machine": meta["machine"],
           "quick": quick, "wall_s": time.perf_counter() - t0, "steps": steps, "servo_takes_times": times,
           "camera": asdict(CAMERA),
           "arms": [{"arm": f["key"][0], "seed": f["key"][1], "random_rig": f["key"][2], "trial_found": f["trial_found"],
                     "held_out_px": f["held_out_px"], "lens_model": f["lens"], "fit_s": f["fit_s"],
                     "targets": len(f["goals"])} for f in fits],
           "runs": runs}
    name = stem("real_camera", quick)
    write_json(out / f"{name}.json", res, meta)
    write_report(res, out / f"{name}.md")
    return res


def _f(v, fmt="{:.2f}"):
    return "–" if v is None else fmt.format(v)


def write_report(res: dict, path: Path) -> None:
    cam = res["camera"]
    lines = ["# The servo through a real camera (`benchmarks/real_camera.py`)", "",
             f"`python benchmarks/real_camera.py{' --quick' if res['quick'] else ''}` on commit {res['commit']}, "
             f"{res['machine']}; {res['wall_s']:.0f} s wall. Camera: k1 {cam['k1']}, k2 {cam['k2']}, principal points "
             f"{tuple(cam['principal_offset'])} px off centre, noise σ {cam['noise']} gray levels, optics blur "
             f"{cam['optics_blur_px']} px, vignetting {100 * cam['vignetting']:.0f} %, trial images JPEG q"
             f"{cam['trial_jpeg_quality']}; ArUco plate, MuJoCo renders. Servo: `Servo` default config (dt 0.1 s, "
             f"max_qdot 1 rad/s); targets within ±{OFFSET} rad of the reference, start at the reference, "
             f"{res['steps']} periods. `Servo.step` takes t, t_image: {'yes' if res['servo_takes_times'] else 'no'}.", "",
             "## Models (sharp trial images)", "",
             "| arm | seed | random rig | tags found in trials | lens model | held-out vs truth [px] | fit [s] | targets |",
             "|---|---|---|---|---|---|---|---|"]
    for a in res["arms"]:
        lines.append(f"| {a['arm']} | {a['seed']} | {'yes' if a['random_rig'] else 'no'} | {100 * a['trial_found']:.1f} % | "
                     f"{'yes' if a['lens_model'] else 'no'} | {a['held_out_px']:.3f} | {a['fit_s']:.0f} | {a['targets']} |")
    lines += ["", "## Servo", "",
              f"Per target: periods to first reach {REACH_PX} px true RMS error (ratio to the sharp plant's), the "
              f"largest true error after that (≤ {BOUND_PX:g} px wanted), the final error, marker images lost "
              "(inside an image, not found) and periods with fewer than 3 markers in both images ('blind').", "",
              "| arm | condition | t, t_image given | target | periods to 0.5 px | ratio to sharp | max after [px] | "
              "final [px] | lost | blind periods |", "|---|---|---|---|---|---|---|---|---|---|"]
    order = list(CONDITIONS)
    for r in sorted(res["runs"], key=lambda r: (r["arm"], r["target"], order.index(r["condition"]), r["times"])):
        bad = r["max_after_px"] is not None and r["max_after_px"] > BOUND_PX
        lines.append(f"| {r['arm']} | {r['condition']} | {'yes' if r['times'] else 'no'} | {r['target']} | "
                     f"{_f(r['periods'], '{}')} | {_f(r['ratio'])} | {'**' if bad else ''}{_f(r['max_after_px'])}"
                     f"{'**' if bad else ''} | {r['final_px']:.3f} | {r['lost']} | {r['blind_periods']} |")
    lines += ["", "## Summary per condition", "",
              "| condition | t, t_image given | runs | reached 0.5 px | ratio to sharp: median / worst | "
              "runs above 1 px after reaching | final median [px] | lost (sum) | blind periods (sum) |",
              "|---|---|---|---|---|---|---|---|---|"]
    groups: dict = {}
    for r in res["runs"]:
        groups.setdefault((order.index(r["condition"]), r["times"]), []).append(r)
    for (ci, times), rs in sorted(groups.items()):
        ratios = [r["ratio"] for r in rs if r["ratio"] is not None]
        above = sum(r["max_after_px"] is not None and r["max_after_px"] > BOUND_PX for r in rs)
        lines.append(f"| {order[ci]} | {'yes' if times else 'no'} | {len(rs)} | {sum(r['periods'] is not None for r in rs)} | "
                     f"{_f(float(np.median(ratios)) if ratios else None)} / {_f(max(ratios) if ratios else None)} | "
                     f"{above} | {np.median([r['final_px'] for r in rs]):.3f} | {sum(r['lost'] for r in rs)} | "
                     f"{sum(r['blind_periods'] for r in rs)} |")
    write_markdown(path, lines)  # its first paragraph names the command, commit and machine


def cli() -> None:
    ap = parser(__doc__, quick="3 arms, 2 targets, 40 periods (about 2 minutes)", jobs=min(2, os.cpu_count() or 1))
    a = ap.parse_args()
    main(a.quick, a.jobs, a.dask, a.out)
    print((a.out / f"{stem('real_camera', a.quick)}.md").read_text())


if __name__ == "__main__":
    import real_camera  # by name, so worker processes import it rather than unpickle copies

    real_camera.cli()
