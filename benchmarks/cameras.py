"""More than two cameras and cameras that move: held-out error and servo periods with 2, 3 and 4
cameras; re-registration error against the size of the move and the number of configurations;
the servo's camera tracking against the camera's speed — each beside the cost of re-running the
trial motions.

Random 6R arms and random rigs (``make_scene("random6r", random_rig=True)``), σ = 0.1 px, trial
motions of 9 positions per joint (54 samples). Extra cameras: `projkin.sim.cameras.extra_camera`
(from above and to the side). Held-out: 60 random configurations within ±0.5 rad of the
reference, median pixel error per camera. Servo: from one random configuration to another
(±0.3 rad), 10 Hz, at most 100 periods, the right camera covered (all its markers lost) from
period 3 on. Re-registration: the right camera bumped (`bumped`: a random axis and direction),
observations at N random configurations. Tracking: the right camera drifting at the given speed
(° per second, and 1 cm per degree) for the first 5 s of a 14 s run, the observations weighed by
the model's uncertainty as ``projkin servo --track-cameras`` does.

    python benchmarks/cameras.py [--quick]

Writes benchmarks/results/cameras.md and cameras.json (cameras_quick.* with --quick).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from _common import Run, parser, stem, use_this_checkout, write_json, write_markdown

use_this_checkout()

from projkin.control.camera_watch import CameraWatch
from projkin.control.config import ServoConfig
from projkin.control.more_cameras import MultiCameraServo
from projkin.control.servo import Servo
from projkin.estimation.calibration import calibrate
from projkin.estimation.more_cameras import refine_with_more_cameras
from projkin.estimation.resection import reregister
from projkin.estimation.uncertainty import prediction_covariance
from projkin.geometry.kinematics import predict_all_images
from projkin.sim.cameras import bumped, extra_camera, rotation
from projkin.sim.scene import make_scene
from projkin.sim.trials import held_out_errors, make_trials, observe_many, random_configurations
from projkin.trials import TrialData

SIGMA = 0.1
DT = 0.1


def setup(seed: int):
    rng = np.random.default_rng(seed)
    scene = make_scene("random6r", rng=rng, random_rig=True)
    trials = make_trials(scene, sigma=SIGMA, rng=rng)
    t0 = time.perf_counter()
    model = calibrate(trials)
    cal_s = time.perf_counter() - t0
    extras = [extra_camera(scene, rng, azimuth_offset_deg=a) for a in (60.0, -60.0)]
    return scene, trials, model, cal_s, extras


def with_cameras(trials: TrialData, scene, extras, rng) -> TrialData:
    more = {f"cam{i + 3}": np.stack([c.observe(scene, q, SIGMA, rng) for q in trials.q]) for i, c in enumerate(extras)}
    return dataclasses.replace(trials, camera_names=["left", "right", *more], more=more)


def extra_held_out(scene, model, extras) -> list[float]:
    q = random_configurations(scene, 60, rng=np.random.default_rng(123))
    pred = predict_all_images(model, q)
    out = []
    for i, cam in enumerate(extras):
        truth = np.stack([cam.observe(scene, qk) for qk in q])
        out.append(float(np.nanmedian(np.linalg.norm(pred[f"cam{i + 3}"] - truth, axis=-1))))
    return out


def servo_blocked(scene, model, extras, seed: int, n_cameras: int) -> dict:
    """From one configuration to another with the right camera covered from period 3 on."""
    rng = np.random.default_rng(seed + 7)
    q0, qg = random_configurations(scene, 2, max_offset=0.3, rng=np.random.default_rng(seed))
    tl, tr = scene.observe(qg)
    cfg = ServoConfig(dt=DT)
    servo = Servo(model, tl, tr, cfg) if n_cameras == 2 else MultiCameraServo(model, {"left": tl, "right": tr}, cfg)
    q = q0.copy()
    for k in range(100):
        left, right = scene.observe(q, SIGMA, rng)
        if k >= 3:
            right = np.full_like(right, np.nan)
        if n_cameras == 2:
            cmd = servo.step(q, left, right)
        else:
            pts = {"left": left, "right": right}
            pts |= {f"cam{i + 3}": c.observe(scene, q, SIGMA, rng) for i, c in enumerate(extras[: n_cameras - 2])}
            cmd = servo.step(q, pts)
        if cmd.converged:
            err = np.linalg.norm(np.stack(scene.observe(q)) - np.stack(scene.observe(qg)), axis=-1)
            return {"converged": True, "periods": k + 1, "true_px": float(np.nanmax(err))}
        q = q + DT * cmd.qdot
    return {"converged": False, "periods": 100, "true_px": None}


def reregistration(scene, model, seed: int, angle: float, shift: float, n_conf: int) -> dict:
    rng = np.random.default_rng(1000 * seed + int(10 * angle) + n_conf)
    moved = bumped(scene, "right", angle, shift, rng)
    q = random_configurations(moved, n_conf, rng=rng)
    left, right = observe_many(moved, q, sigma=SIGMA, rng=rng)
    obs = TrialData(scene.image_size, q, np.full(n_conf, -1), left, right)
    t0 = time.perf_counter()
    try:
        r = reregister(model, obs)
    except ValueError as e:
        return {"error": str(e)}
    took = time.perf_counter() - t0
    e_new = np.nanmedian(held_out_errors(moved, r.model, n=60), axis=(0, 2))[1]
    e_old = np.nanmedian(held_out_errors(moved, model, n=60), axis=(0, 2))[1]
    return {"moved": r.moved == ["right"], "held_out_px": float(e_new), "stale_px": float(e_old), "seconds": took}


def tracking(scene, model, seed: int, speed: float, track: bool) -> dict:
    scene = dataclasses.replace(scene, rig=dataclasses.replace(scene.rig))
    rng = np.random.default_rng(seed + 50)
    axis, direction = rng.normal(size=3), rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    q0, qg = random_configurations(scene, 2, max_offset=0.3, rng=np.random.default_rng(seed))
    tl, tr = scene.observe(qg)
    servo = Servo(dataclasses.replace(model), tl, tr, ServoConfig(dt=DT))
    u = model.uncertainty  # observations weighed by the model's uncertainty, as `projkin servo` does
    watch = CameraWatch(servo, track=track, covariance=None if u is None else (lambda q: prediction_covariance(u, q)))
    q, held, t_step = q0.copy(), 0, 0.0
    converged_at = None
    for k in range(140):
        if k < 50:
            T = scene.rig.T_world_right.copy()
            T[:3, :3] = rotation(axis, np.deg2rad(speed) * DT) @ T[:3, :3]
            T[:3, 3] += direction * speed / 100.0 * DT
            scene.rig.T_world_right = T
        left, right = scene.observe(q, SIGMA, rng)
        t0 = time.perf_counter()
        reason = watch.observe(q, {"left": left, "right": right})
        if reason is not None:
            held += 1
            t_step += time.perf_counter() - t0
            continue
        cmd = servo.step(q, left, right)
        t_step += time.perf_counter() - t0
        converged_at = (k + 1) if cmd.converged and converged_at is None else converged_at
        converged_at = None if not cmd.converged else converged_at
        q = q + DT * cmd.qdot
    err = np.linalg.norm(np.stack(scene.observe(q)) - np.stack(scene.observe(qg)), axis=-1)
    return {"converged_at_end": converged_at is not None, "periods": converged_at, "held": held,
            "true_px": float(np.nanmax(err)), "step_ms": 1000 * t_step / 140}


def fmt(v, d=2) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return f"{v:.{d}f}"


def main(argv=None) -> int:
    ap = parser(__doc__, quick="2 arms and fewer settings (about a minute)")
    args = ap.parse_args(argv)
    run = Run(__file__)
    seeds = [3, 4] if args.quick else [3, 4, 5, 6, 7]
    moves = [(2.0, 0.05), (10.0, 0.2)] if args.quick else [(2.0, 0.05), (5.0, 0.1), (10.0, 0.2)]
    confs = [2, 4, 8] if args.quick else [2, 4, 8, 16]
    speeds = [0.0, 0.5] if args.quick else [0.0, 0.25, 0.5, 1.0]
    rows: dict[str, list] = {"cameras": [], "reregister": [], "tracking": []}
    cal_s = []
    for seed in seeds:
        scene, trials, model, cs, extras = setup(seed)
        cal_s.append(cs)
        rng = np.random.default_rng(seed)
        for n in (2, 3, 4):
            t0 = time.perf_counter()
            if n == 2:
                m, fit_s = model, cs
            else:
                t = with_cameras(trials, scene, extras[: n - 2], rng)
                m = refine_with_more_cameras(calibrate(t), t)
                fit_s = time.perf_counter() - t0
            first_two = np.nanmedian(held_out_errors(scene, m, n=60), axis=(0, 2)).tolist()
            more = extra_held_out(scene, m, extras[: n - 2]) if n > 2 else []
            rows["cameras"].append({"seed": seed, "cameras": n, "first_two_px": first_two, "more_px": more,
                                    "calibrate_s": fit_s,
                                    **servo_blocked(scene, m, extras, seed, n)})
        for angle, shift in moves:
            for n_conf in confs:
                rows["reregister"].append({"seed": seed, "angle_deg": angle, "shift_m": shift, "configurations": n_conf,
                                           **reregistration(scene, model, seed, angle, shift, n_conf)})
        for speed in speeds:
            for track in (False, True):
                rows["tracking"].append({"seed": seed, "deg_per_s": speed, "track": track,
                                         **tracking(scene, model, seed, speed, track)})
    cost = {"trial_samples": 54, "calibrate_s_median": float(np.median(cal_s))}
    out = args.out
    name = stem("cameras", args.quick)
    write_json(out / f"{name}.json", {"cost_of_rerunning": cost, **rows}, run.meta())
    write_markdown(out / f"{name}.md", report(rows, cost, len(seeds)), run.meta())
    print(f"wrote {out / name}.md")
    return 0


def report(rows, cost, n_arms: int) -> list[str]:
    L = ["# More than two cameras, and cameras that move", ""]
    L += [f"{n_arms} random 6R arms and rigs, σ = {SIGMA} px. The cost of re-running the trial motions instead: "
          f"{cost['trial_samples']} samples of the arm moving, then `calibrate` "
          f"({cost['calibrate_s_median']:.2f} s median here).", ""]
    L += ["## Held-out error and the servo with a camera covered", "",
          "Median held-out error (px) of the first two cameras (median over arms) and its worst ratio to two cameras' "
          "on any arm (mean of the two cameras), of the others; the fit's time (calibrate, then the extra cameras in "
          "the bundle); the servo with the right camera's markers all lost from period 3 on: runs converged, median "
          "periods, worst true image error at the end (px).",
          "", "| cameras | first two, px | worst arm vs 2 | others, px | fit, s | converged | periods | true error, px |",
          "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    base = {x["seed"]: np.mean(x["first_two_px"]) for x in rows["cameras"] if x["cameras"] == 2}
    for n in (2, 3, 4):
        r = [x for x in rows["cameras"] if x["cameras"] == n]
        ft = np.median([x["first_two_px"] for x in r], axis=0)
        worst = max(np.mean(x["first_two_px"]) / base[x["seed"]] for x in r)
        more = [v for x in r for v in x["more_px"]]
        conv = [x for x in r if x["converged"]]
        fit_s = float(np.median([x["calibrate_s"] for x in r]))
        L.append(f"| {n} | {ft[0]:.3f} / {ft[1]:.3f} | {worst:.2f} | {fmt(float(np.median(more)), 3) if more else '–'} | "
                 f"{fit_s:.1f} | "
                 f"{len(conv)}/{len(r)} | {fmt(float(np.median([x['periods'] for x in conv])), 0) if conv else '–'} | "
                 f"{fmt(max(x['true_px'] for x in conv), 2) if conv else '–'} |")
    L += ["", "## Re-registration of a bumped camera", "",
          "The right camera turned and moved, observations at N configurations: found moved (runs), median held-out "
          "error of the re-registered camera and of the stale model (px), median time of `reregister` (s).", "",
          "| move | configurations | found | held-out, px | stale model, px | time, s |", "|---|---:|---:|---:|---:|---:|"]
    keys = sorted({(x["angle_deg"], x["shift_m"], x["configurations"]) for x in rows["reregister"]})
    for a, s, n in keys:
        r = [x for x in rows["reregister"] if (x["angle_deg"], x["shift_m"], x["configurations"]) == (a, s, n)]
        ok = [x for x in r if "error" not in x]
        errs = len(r) - len(ok)
        L.append(f"| {a:g}°, {100 * s:g} cm | {n} | {sum(x['moved'] for x in ok)}/{len(r)}"
                 + (f" ({errs} refused)" if errs else "") + " | "
                 + (f"{np.median([x['held_out_px'] for x in ok]):.3f} | {np.median([x['stale_px'] for x in ok]):.1f} | "
                    f"{np.median([x['seconds'] for x in ok]):.3f} |" if ok else "– | – | – |"))
    L += ["", "## Tracking a camera that drifts during the servo", "",
          "The right camera drifting for the first 5 s of 14 s: runs converged at the end, median periods to that "
          "convergence, periods held still (a moved camera named), worst true image error at the end (px, "
          "median over runs), median time per period of the watch and the step (ms).", "",
          "| speed, °/s | tracking | converged | periods | held | true error, px | ms per period |",
          "|---:|---|---:|---:|---:|---:|---:|"]
    for sp in sorted({x["deg_per_s"] for x in rows["tracking"]}):
        for tr in (False, True):
            r = [x for x in rows["tracking"] if x["deg_per_s"] == sp and x["track"] == tr]
            conv = [x for x in r if x["converged_at_end"]]
            L.append(f"| {sp:g} | {'on' if tr else 'off'} | {len(conv)}/{len(r)} | "
                     f"{fmt(float(np.median([x['periods'] for x in conv])), 0) if conv else '–'} | "
                     f"{np.median([x['held'] for x in r]):.0f} | {np.median([x['true_px'] for x in r]):.2f} | "
                     f"{np.median([x['step_ms'] for x in r]):.1f} |")
    return L


if __name__ == "__main__":
    raise SystemExit(main())
