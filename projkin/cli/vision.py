"""``projkin detect`` and ``trials-from-images`` (docs/interface.md): markers found in image files
(docs/method.md §7.1) and trial data from an index of recorded images."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

from projkin import io as pio
from projkin.cli.common import (
    EXIT_OK,
    CommandError,
    module,
    points_json,
    same_file,
    write_line,
)


def cmd_detect(args: argparse.Namespace) -> int:
    images = module("projkin.vision.images")
    detection = module("projkin.vision")
    n = args.n_markers
    if n < 1:
        raise CommandError(f"--n-markers: expected a positive integer, got {n}")
    if args.aruco is not None:
        if args.ids is None or len(args.ids) != n:
            raise CommandError(
                f"--ids: expected {n} tag ids (one per marker, --n-markers {n}), "
                f"got {0 if args.ids is None else len(args.ids)}"
            )
        detection.aruco_dictionary(args.aruco)  # unknown name: error before reading images
        spec = images.MarkerSpec("aruco", dictionary=args.aruco, ids=args.ids)
        predicted = {"left": None, "right": None}
    else:
        if args.model is None or args.q is None:
            raise CommandError(
                "blobs need --model MODEL.json and --q q1,q2,... (markers are ordered by the "
                "model's prediction), or give --aruco DICT --ids ..."
            )
        model = pio.load_model(args.model)
        if model.n_markers != n:
            raise CommandError(f"{args.model}: has {model.n_markers} markers, but --n-markers is {n}")
        if len(args.q) != model.n_joints:
            raise CommandError(f"--q: expected {model.n_joints} joint values for {args.model}, got {len(args.q)}")
        kinematics = module("projkin.geometry.kinematics")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pl, pr_ = kinematics.predict_images(model, np.asarray(args.q, float)[None])  # windows: measured
        predicted = {"left": np.asarray(pl, float)[0], "right": np.asarray(pr_, float)[0]}
        spec = images.MarkerSpec("blobs", seeds=predicted)
    out = {}
    for cam, file in (("left", args.left), ("right", args.right)):
        img = images.read_image(file)
        out[cam] = images.MarkerFinder(spec, n, cam).find(img, predicted[cam])
    write_line(sys.stdout, {"left": points_json(out["left"][None])[0], "right": points_json(out["right"][None])[0]})
    return EXIT_OK


def cmd_trials_from_images(args: argparse.Namespace) -> int:
    images = module("projkin.vision.images")
    index = images.load_index(args.index)
    if args.output != "-":
        if same_file(args.index, args.output):
            raise CommandError(f"{args.output}: is the input index file; refusing to overwrite it")
        for s in index.samples:
            for file in images.sample_files(s, index.camera_names).values():
                if same_file(str(file), args.output):
                    raise CommandError(f"{args.output}: is an input image; refusing to overwrite it")
        out_dir = Path(args.output).parent
        if not out_dir.is_dir():
            raise CommandError(f"{args.output}: cannot write: directory {str(out_dir)!r} does not exist")
    tty = sys.stderr.isatty()

    def progress(done: int, total: int) -> None:
        if args.quiet:
            return
        if tty:
            sys.stderr.write(f"\r[trials-from-images] {done}/{total} pairs\033[K" + ("\n" if done == total else ""))
        elif done == total or done % max(total // 10, 1) == 0:
            sys.stderr.write(f"[trials-from-images] {done}/{total} pairs\n")
        sys.stderr.flush()

    trials = images.trials_from_images(index, progress=progress)
    obj = pio.trials_to_json(trials)
    pio.trials_from_json(obj, f"{args.output} (not written: the markers found are not enough)")
    text = pio.dumps(obj)
    if args.output == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
    else:
        pio.write_atomic(args.output, text)
    found_l, found_r = np.isfinite(trials.left).all(-1), np.isfinite(trials.right).all(-1)
    total = found_l.size
    msg = (
        f"{index.n_markers} markers in {trials.n_samples} stereo pairs: found {int(found_l.sum())}/{total} left, "
        f"{int(found_r.sum())}/{total} right"
    )
    for name in trials.camera_names[2:]:  # more cameras: each one's count too
        msg += f", {int(np.isfinite(trials.points(name)).all(-1).sum())}/{total} {name}"
    lost = [
        f"{m}: {int((~found_l[:, m]).sum())}+{int((~found_r[:, m]).sum())}"
        for m in range(index.n_markers)
        if (~found_l[:, m]).any() or (~found_r[:, m]).any()
    ]
    msg += "; lost (left+right) " + ", ".join(lost) if lost else "; none lost"
    print(msg, file=sys.stderr if args.output == "-" else sys.stdout)
    if args.output != "-":
        print(f"trial data written to {args.output}")
    return EXIT_OK
