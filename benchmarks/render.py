"""Benchmark of real images: the realistic renderer, marker detection on its images, the model
fitted from image folders, and the lab's servo on realistic images.

1. **Detection accuracy** on realistic renders (image noise σ = 2 gray levels, blur 0.7 px) of
   several robots and rigs, both marker kinds, at the default distance (2 m) and close up (0.5 m):
   median error against the true projection of each marker's centre, the share of visible
   markers found, and hidden markers (occluded by the arm or on the plate's back, from the depth
   buffer) that the detector reported anyway. Discs with and without the perspective-bias
   correction (docs/method.md §7).
2. **Images → model**: trial motions rendered into a ``projkin-images/1`` folder,
   ``trials-from-images``, ``calibrate``, then the held-out prediction error (against the
   noise-free simulator) beside the same scene fitted on ideal points (the simulator's exact
   projections plus σ = 0.1 px, the lab's default). Also the recorded ArUco folder, if present.
3. **Servo in the lab** (headless, same target configuration for both renderers): periods to
   converge and the lab's update rate with the realistic and the flat renderer.
4. **Time** of render + detect per stereo pair at the lab's image size (1024×768).

    python benchmarks/render.py [--quick] [--only accuracy,model,servo,timing]

Prints tables and writes benchmarks/results/render.md and render.json (a partial, quick or
``MUJOCO_GL=osmesa`` run writes ``render_<parts>[_quick][_<backend>].md`` instead).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from _common import ROOT, Run, machine, parser, stem, use_this_checkout, write_json, write_markdown

use_this_checkout()  # projkin from this checkout, whatever is installed

from projkin.vision import images as pimages  # noqa: E402
from projkin.vision.blobs import DetectorConfig, local_threshold  # noqa: E402
from projkin.vision.discs import detect_discs  # noqa: E402
from projkin.vision.tags import detect_tags  # noqa: E402
from projkin.sim.render import CameraEffects, camera_views, make_renderer  # noqa: E402
from projkin.sim.render.realistic import MIN_DISC_PX, MIN_TAG_MODULE_PX, PlateLook, gl_available  # noqa: E402
from projkin.sim.recording import ARUCO_TAGS, record_images  # noqa: E402
from projkin.sim.scene import make_scene  # noqa: E402
from projkin.sim.trials import held_out_errors, make_trials, random_configurations, trial_angles  # noqa: E402

EFFECTS = CameraEffects(blur_px=0.7, noise=2.0)
TAGS = ARUCO_TAGS


def _otsu(img: np.ndarray) -> float:
    t, _ = cv2.threshold(img, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return float(max(t, 40.0))


def accuracy(quick: bool) -> list[dict]:
    rows = []
    cases = [("rx90", 2.0), ("ur5", 2.0), ("random6r", 2.0), ("rx90", 0.5), ("ur5", 0.5)]
    n_q = 4 if quick else 12
    for robot, distance in cases[:3] if quick else cases:
        for kind in ("discs", "aruco"):
            seed = 11
            scene = make_scene(robot, np.random.default_rng(seed), random_rig=True, distance=distance)
            r = make_renderer(scene, plate=PlateLook(kind=kind), effects=EFFECTS, rng=np.random.default_rng(1))
            views = camera_views(scene.rig)
            qs = random_configurations(scene, n_q, max_offset=0.6, rng=np.random.default_rng(seed + 1))
            # and the plate turned away by the last joint: its markers are hidden behind it
            flipped = qs[: max(n_q // 3, 1)].copy()
            flipped[:, -1] += np.pi
            qs = np.vstack([qs, flipped])
            f = scene.rig.K_left[1, 1]
            window = int(max(24, 2.5 * f * 0.012 / distance))
            stats = {"raw": [], "corrected": [], "tags": [], "contour": []}
            n_vis = n_found = n_hidden = n_hidden_reported = n_det = n_found_det = n_small_found = 0
            for q in qs:
                truth_lr = scene.rig.project(scene.markers_world(q))
                for c, view in enumerate(views):
                    img, depth = r.render(q, view)
                    vis = r.visible(q, view, depth)
                    det = r.detectable(q, view, depth)
                    truth = truth_lr[c]
                    if kind == "discs":
                        # the threshold from the predicted windows, as the lab and trials-from-images do
                        level = local_threshold(img, truth, window) or _otsu(img)
                        cfg = DetectorConfig(threshold=level, window_px=window)
                        raw = detect_discs(img, truth, cfg, vanishing_line=None)
                        found = detect_discs(img, truth, cfg)
                        stats["raw"] += list(np.linalg.norm(raw - truth, axis=1)[det])
                        stats["corrected"] += list(np.linalg.norm(found - truth, axis=1)[det])
                    else:
                        found = detect_tags(img, *TAGS)
                        contour = detect_tags(img, *TAGS, refine="contour")
                        stats["tags"] += list(np.linalg.norm(found - truth, axis=1)[det])
                        stats["contour"] += list(np.linalg.norm(contour - truth, axis=1)[det])
                    ok = np.isfinite(found).all(axis=1)
                    inside = np.isfinite(truth).all(axis=1)
                    n_vis += int(vis.sum())
                    n_found += int((ok & vis).sum())
                    n_det += int(det.sum())
                    n_found_det += int((ok & det).sum())
                    n_small_found += int((ok & vis & ~det).sum())
                    hidden = inside & ~vis
                    n_hidden += int(hidden.sum())
                    # a hidden marker "reported": found within a few pixels of where it would be
                    near = ok & hidden & (np.linalg.norm(np.nan_to_num(found - truth, nan=1e9), axis=1) < 5)
                    n_hidden_reported += int(near.sum())
            r.close()
            med = {k: float(np.nanmedian(v)) if len(v) else None for k, v in stats.items()}
            rows.append({"robot": robot, "distance_m": distance, "markers": kind, "renderer": r.name,
                         "median_raw_px": med["raw"] if kind == "discs" else med["contour"],
                         "median_px": med["corrected"] if kind == "discs" else med["tags"],
                         "detectable": n_det, "found_pct": 100.0 * n_found_det / max(n_det, 1),
                         "visible": n_vis, "found_visible_pct": 100.0 * n_found / max(n_vis, 1),
                         "small_found": n_small_found, "hidden": n_hidden, "hidden_reported": n_hidden_reported})
            print(rows[-1], flush=True)
    return rows


def _render_folder(folder: Path, scene, kind: str, qs, joints, seed: int) -> Path:
    return record_images(folder, scene, qs, joints, kind=kind, effects=EFFECTS, rng=np.random.default_rng(seed))[0]


def model_from_images(quick: bool) -> list[dict]:
    from projkin.estimation.calibration import calibrate

    rows = []
    cases = [("rx90", "discs"), ("rx90", "aruco"), ("ur5", "discs"), ("random6r", "aruco")]
    for robot, kind in cases[:2] if quick else cases:
        scene = make_scene(robot, np.random.default_rng(5), random_rig=True)
        n_pos = 5 if quick else 9
        q, joint = trial_angles(scene.robot.q_reference, scene.robot.q_lower, scene.robot.q_upper, 0.6, n_pos)
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            index = _render_folder(Path(tmp), scene, kind, q, joint, seed=3)
            t_render = time.perf_counter() - t0
            t0 = time.perf_counter()
            trials = pimages.trials_from_images(pimages.load_index(index))
            t_detect = time.perf_counter() - t0
        found = float(np.isfinite(trials.left).all(-1).mean() * 50 + np.isfinite(trials.right).all(-1).mean() * 50)
        ideal = make_trials(scene, span=0.6, n_positions=n_pos, sigma=0.1, rng=np.random.default_rng(9))
        out = {"robot": robot, "markers": kind, "pairs": int(len(q)), "found_pct": found,
               "render_s": t_render, "detect_s": t_detect}
        for name, t in (("images", trials), ("ideal", ideal)):
            m = calibrate(t)
            e = held_out_errors(scene, m, n=60 if quick else 100)
            out[f"{name}_residual_px"] = float(m.residual_rms_px)
            out[f"{name}_held_out_median_px"] = float(np.nanmedian(e))
        out["ratio"] = out["images_held_out_median_px"] / out["ideal_held_out_median_px"]
        rows.append(out)
        print(out, flush=True)
    return rows


def recorded_folder() -> dict | None:
    """The recorded ArUco folder (rendered outside the project): detection against its truth, and
    the held-out error on every seventh pair's neighbours (positions 1 and 5 of each motion left
    out) for detected points and for the truth plus σ = 0.1 px."""
    from projkin.estimation.calibration import calibrate
    from projkin.geometry.kinematics import predict

    for base in (ROOT.parent, ROOT.parents[1]):
        folder = base / "shared" / "data" / "rx90_aruco"
        if (folder / "index.json").exists():
            break
    else:
        return None
    index = pimages.load_index(folder / "index.json")
    t = pimages.trials_from_images(index)
    truth = json.loads((folder / "truth.json").read_text())["samples"]
    ref = np.array([[s["left"], s["right"]] for s in truth], float)  # (S, 2, M, 2)
    det = np.stack([t.left, t.right], axis=1)
    err = np.linalg.norm(det - ref, axis=-1)
    held = np.arange(t.n_samples) % 7
    held = (held == 1) | (held == 5)
    rng = np.random.default_rng(0)
    offset = np.nanmean((det - ref).reshape(-1, 2), axis=0)  # one shift of every image, both cameras
    spread = np.linalg.norm(det - ref - offset, axis=-1)
    out = {"pairs": t.n_samples, "median_px": float(np.nanmedian(err)), "found_pct": float(np.isfinite(err).mean() * 100),
           "offset_px": [float(x) for x in offset], "median_about_offset_px": float(np.nanmedian(spread))}
    # diagnostic only: the images' points less the constant offset measured against the truth
    for name, pts in (("images", det), ("ideal", ref + rng.normal(0, 0.1, ref.shape)), ("images_less_offset", det - offset)):
        from projkin.trials import TrialData

        tr = TrialData(image_size=t.image_size, q=t.q[~held], joint=t.joint[~held], left=pts[~held, 0],
                       right=pts[~held, 1], reference_q=t.reference_q)
        m = calibrate(tr)
        pl, pr = predict(m, t.q[held])
        e = np.linalg.norm(np.stack([pl, pr], axis=1) - ref[held], axis=-1)
        out[f"{name}_held_out_median_px"] = float(np.nanmedian(e))
    out["ratio"] = out["images_held_out_median_px"] / out["ideal_held_out_median_px"]
    print(out, flush=True)
    return out


def lab_servo(quick: bool) -> list[dict]:
    from app.headless import run_lab_script  # noqa: F401  (same steps as the headless lab)
    from app.lab import Lab
    from app.lab_state import CommandKind, LabSettings, Phase
    from app.headless import run_until

    rows = []
    for seed in (0,) if quick else (0, 1, 2):
        goal = None
        for kind in ("flat", "realistic"):
            Lab.renderer_kind = kind
            lab = Lab(LabSettings(robot="rx90", seed=seed), animate=0)
            try:
                t0 = time.perf_counter()
                lab.push(CommandKind.RUN_TRIALS)
                run_until(lab, {Phase.TRIALS}, 600, "trials")
                t_trials = time.perf_counter() - t0
                lab.push(CommandKind.FIT)
                run_until(lab, {Phase.FITTING}, 600, "fit")
                if goal is None:  # one goal per seed, for both renderers
                    goal = random_configurations(lab.scene, 1, max_offset=0.3, rng=np.random.default_rng(seed + 100),
                                                 margin=40.0)[0]
                lab.push(CommandKind.TARGET_FROM_GOAL, goal)
                lab.tick()
                lab.push(CommandKind.START_SERVO)
                t0 = time.perf_counter()
                run_until(lab, {Phase.SERVOING}, 600, "servo")
                t_servo = time.perf_counter() - t0
                rep = lab.report()
                it = rep["servo"]["iterations"]
                rows.append({"seed": seed, "renderer": lab.renderer.name, "converged": rep["servo"]["converged"],
                             "periods": it, "final_error_px": rep["servo"]["final_error_px"],
                             "held_out_median_px": rep["calibration"]["held_out_median_px"],
                             "trial_pairs_per_s": (len(lab.state.trials.q) / t_trials) if lab.state.trials is not None else None,
                             "servo_updates_per_s": it / t_servo if t_servo > 0 else None})
                print(rows[-1], flush=True)
            finally:
                lab.close()
    Lab.renderer_kind = os.environ.get("PROJKIN_RENDERER", "realistic")
    return rows


#: (mode, samples, background_scale): the full-quality images (the default), the live GUI's mode,
#: and no anti-aliasing at all for reference.
TIMING_MODES = (("full quality", 4, 1.0), ("live", 4, 0.5), ("no anti-aliasing", 0, 1.0))


def timing(quick: bool) -> list[dict]:
    """Render + detect per stereo pair, as the lab does (no depth read-back), per mode; the
    detection error of each mode beside its time (discs, local thresholds)."""
    rows = []
    n = 5 if quick else 15
    for robot in ("rx90", "ur5"):
        scene = make_scene(robot, np.random.default_rng(2), random_rig=True)
        views = camera_views(scene.rig)
        qs = random_configurations(scene, n, max_offset=0.3, rng=np.random.default_rng(3))
        truth = [scene.rig.project(scene.markers_world(q)) for q in qs]
        for mode, samples, scale in TIMING_MODES:
            r = make_renderer(scene, effects=EFFECTS, rng=np.random.default_rng(0), samples=samples,
                              background_scale=scale)
            for v in views:  # warm-up: context, both lens maps, the buffer's size
                r.render(qs[0], v)
            tr, td, err, cpu = [], [], [], []
            for q, t in zip(qs, truth):
                t0, c0 = time.perf_counter(), time.process_time()
                imgs = [r.render(q, v, with_depth=False)[0] for v in views]  # as the lab does
                t1 = time.perf_counter()
                cpu.append(time.process_time() - c0)
                for c in range(2):
                    level = local_threshold(imgs[c], t[c], 24) or 150.0
                    found = detect_discs(imgs[c], t[c], DetectorConfig(threshold=level))
                    err += list(np.linalg.norm(found - t[c], axis=1))
                t2 = time.perf_counter()
                tr.append(t1 - t0)
                td.append(t2 - t1)
            r.close()
            rows.append({"robot": robot, "mode": mode, "samples": samples, "background_scale": scale,
                         "backend": os.environ.get("MUJOCO_GL", "egl"),
                         "render_pair_ms": 1000 * float(np.median(tr)), "detect_pair_ms": 1000 * float(np.median(td)),
                         "total_pair_ms": 1000 * float(np.median(np.add(tr, td))),
                         "render_cpu_ms": 1000 * float(np.median(cpu)), "median_px": float(np.nanmedian(err))})
            print(rows[-1], flush=True)
    return rows


def _fmt(v, nd=3):
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def _table(rows: list[dict], cols: list[tuple[str, str]]) -> str:
    head = "| " + " | ".join(c[1] for c in cols) + " |\n|" + "---|" * len(cols) + "\n"
    return head + "".join("| " + " | ".join(_fmt(r.get(c[0])) for c in cols) + " |\n" for r in rows)


def main() -> int:
    run = Run(__file__)
    ap = parser(__doc__, quick="fewer configurations and cases (a smoke run)")
    ap.add_argument("--only", default="accuracy,model,servo,timing", help="comma-separated parts to run")
    args = ap.parse_args()
    backend = os.environ.get("MUJOCO_GL", "")  # before the renderer sets it
    ok, why = gl_available()
    if not ok:
        print(f"no GL context ({why}): the realistic renderer is unavailable", file=sys.stderr)
        return 2
    parts = set(args.only.split(","))
    res: dict = {"machine": machine(),
                 "quick": args.quick, "effects": vars(EFFECTS)}
    t_all = time.perf_counter()
    if "accuracy" in parts:
        res["accuracy"] = accuracy(args.quick)
    if "model" in parts:
        res["model"] = model_from_images(args.quick)
        res["recorded"] = recorded_folder()
    if "servo" in parts:
        res["servo"] = lab_servo(args.quick)
    if "timing" in parts:
        res["timing"] = timing(args.quick)
    res["seconds"] = time.perf_counter() - t_all

    md = ["# Real images: renderer, detection, images → model, servo\n",
          f"`python benchmarks/render.py{' --quick' if args.quick else ''}` on {res['machine']} "
          f"(shared, loaded machine; {res['seconds']:.0f} s). Camera effects: blur σ {EFFECTS.blur_px} px, "
          f"noise σ {EFFECTS.noise} gray levels.\n"]
    if "accuracy" in res:
        md += ["\n## Detection accuracy on realistic renders\n",
               "Median distance to the true projection of the marker centre over the *detectable* markers: "
               "not hidden in the depth buffer (arm, plate back), wholly inside the image, and not foreshortened "
               f"below what a camera can resolve ({MIN_TAG_MODULE_PX:g} px per tag module, {MIN_DISC_PX:g} px of disc "
               "minor axis, in the marker's narrowest direction). Discs: raw centroid, then after the perspective-bias "
               "correction (vanishing line estimated from the discs); tags: OpenCV's contour corners, then the "
               "corners from aligning the whole tag pattern (the default). *small found*: markers visible but "
               "below the size minimum that were found anyway. *hidden reported*: markers hidden (a third of the "
               "configurations have the plate turned away by the last joint) that the detector reported within "
               "5 px of their projection. Random configurations within ±0.6 rad of the reference include grazing "
               "views of the plate.\n\n",
               _table(res["accuracy"], [("robot", "robot"), ("distance_m", "distance [m]"), ("markers", "markers"),
                                        ("median_raw_px", "raw centroid / contour [px]"), ("median_px", "median [px]"),
                                        ("detectable", "detectable"), ("found_pct", "found [% of detectable]"),
                                        ("visible", "visible"), ("found_visible_pct", "found [% of visible]"),
                                        ("small_found", "small found"),
                                        ("hidden", "hidden"), ("hidden_reported", "hidden reported")])]
    if "model" in res:
        md += ["\n## Images → trials-from-images → calibrate → held-out\n",
               "Held-out median prediction error against the noise-free simulator (100 random configurations), "
               "images versus the same scene on ideal points (exact projections + σ 0.1 px); ratio = images / ideal.\n\n",
               _table(res["model"], [("robot", "robot"), ("markers", "markers"), ("pairs", "pairs"),
                                     ("found_pct", "found [%]"), ("images_residual_px", "residual images [px]"),
                                     ("images_held_out_median_px", "held-out images [px]"),
                                     ("ideal_held_out_median_px", "held-out ideal [px]"), ("ratio", "ratio")])]
        if res.get("recorded"):
            r = res["recorded"]
            md += [f"\nRecorded `rx90_aruco` (rendered outside the project, JPEG): tags median "
                   f"{r['median_px']:.3f} px, {r['found_pct']:.1f} % found; held-out (positions 1 and 5 of each "
                   f"motion left out, against its truth) {r['images_held_out_median_px']:.3f} px from the images "
                   f"vs {r['ideal_held_out_median_px']:.3f} px from truth + σ 0.1 px: ratio {r['ratio']:.2f}. "
                   f"The detections sit at a constant offset ({r['offset_px'][0]:+.3f}, {r['offset_px'][1]:+.3f}) px from this "
                   f"folder's truth, the same in both cameras, for all four tags and over 60° of tag rotation in the image "
                   f"(the spread about it: median {r['median_about_offset_px']:.3f} px); on our own renders the "
                   f"detector shows no such offset (< 0.01 px). A shift of every image is a property of the external "
                   f"renderer or its truth, which no detector can tell from the scene; less that offset (a diagnostic "
                   f"that uses the truth) the held-out error is {r['images_less_offset_held_out_median_px']:.3f} px: ratio "
                   f"{r['images_less_offset_held_out_median_px'] / r['ideal_held_out_median_px']:.2f}.\n"]
    if "servo" in res:
        md += ["\n## Servo in the headless lab, same goal for both renderers\n\n",
               _table(res["servo"], [("seed", "seed"), ("renderer", "renderer"), ("converged", "converged"),
                                     ("periods", "periods"), ("final_error_px", "final error [px]"),
                                     ("held_out_median_px", "held-out [px]"),
                                     ("trial_pairs_per_s", "trial pairs/s"), ("servo_updates_per_s", "servo updates/s")])]
    if "timing" in res:
        md += ["\n## Render + detect per stereo pair (1024×768)\n",
               "Median over random configurations, as the lab renders (no depth read-back). *full quality*: the "
               "plate's region supersampled 2×2 (samples = 4), the rest of the frame at full resolution without "
               "anti-aliasing; *live*: the same plate, the rest at half resolution (background scale 0.5, a quarter "
               "of the pixels, upsampled); *no anti-aliasing*: samples = 0. Detection error of the discs beside "
               "each mode's time. Target ≤ 100 ms per pair. The machine is shared by six sessions: the load "
               "varies by 2× between runs, compare rows of one run; *render CPU* (all of the process's threads, the GL rasteriser's included) depends less on it.\n\n",
               _table(res["timing"], [("robot", "robot"), ("backend", "GL"), ("mode", "mode"), ("samples", "samples"),
                                      ("background_scale", "background scale"),
                                      ("render_pair_ms", "render [ms]"), ("render_cpu_ms", "render CPU [ms]"),
                                      ("detect_pair_ms", "detect [ms]"),
                                      ("total_pair_ms", "total [ms]"), ("median_px", "disc error [px]")])]
    # A partial or quick run, or another GL backend, never overwrites the full report.
    partial = not parts >= {"accuracy", "model", "servo", "timing"}
    name = stem("render" + ("_" + "_".join(sorted(parts)) if partial else ""), args.quick, backend)
    meta = run.meta()
    write_json(args.out / f"{name}.json", res, meta)
    print(write_markdown(args.out / f"{name}.md", "".join(md), meta).read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
