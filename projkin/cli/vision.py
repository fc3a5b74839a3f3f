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


def extra_cameras(given: list[str] | None, first_two) -> dict[str, str]:
    """``--camera NAME=IMAGE`` options: the image of each camera after the first two, by name."""
    out: dict[str, str] = {}
    for text in given or []:
        name, sep, file = text.partition("=")
        if not sep or not file:
            raise CommandError(f"--camera: expected NAME=IMAGE, got {text!r}")
        if name in out or name in first_two:
            raise CommandError(f"--camera: camera {name!r} given twice")
        out[name] = file
    try:
        pio.check_camera_names([*first_two, *out], "--camera")
    except ValueError as e:
        raise CommandError(str(e)) from None
    return out


def cmd_detect(args: argparse.Namespace) -> int:
    images = module("projkin.vision.images")
    detection = module("projkin.vision")
    n = args.n_markers
    if n < 1:
        raise CommandError(f"--n-markers: expected a positive integer, got {n}")
    model = pio.load_model(args.model) if args.model is not None and args.aruco is None else None
    first_two = ["left", "right"] if model is None else model.camera_names[:2]
    files = {first_two[0]: args.left, first_two[1]: args.right}
    files |= extra_cameras(getattr(args, "camera", None), first_two)
    if args.aruco is not None:
        if args.ids is None or len(args.ids) != n:
            raise CommandError(
                f"--ids: expected {n} tag ids (one per marker, --n-markers {n}), "
                f"got {0 if args.ids is None else len(args.ids)}"
            )
        detection.aruco_dictionary(args.aruco)  # unknown name: error before reading images
        spec = images.MarkerSpec("aruco", dictionary=args.aruco, ids=args.ids)
        predicted = dict.fromkeys(files)
    else:
        if args.model is None or args.q is None:
            raise CommandError(
                "blobs need --model MODEL.json and --q q1,q2,... (markers are ordered by the "
                "model's prediction), or give --aruco DICT --ids ..."
            )
        assert model is not None  # loaded above: blobs with --model
        missing = [c for c in files if c not in model.camera_names]
        if missing:
            raise CommandError(f"--camera: {args.model} has no camera {missing[0]!r} to predict its blobs")
        if model.n_markers != n:
            raise CommandError(f"{args.model}: has {model.n_markers} markers, but --n-markers is {n}")
        if len(args.q) != model.n_joints:
            raise CommandError(f"--q: expected {model.n_joints} joint values for {args.model}, got {len(args.q)}")
        kinematics = module("projkin.geometry.kinematics")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            q = np.asarray(args.q, float)[None]
            if len(model.camera_names) == 2:
                pl, pr_ = kinematics.predict_images(model, q)  # windows: measured
                every = {first_two[0]: pl, first_two[1]: pr_}
            else:
                every = kinematics.predict_all_images(model, q)
        predicted = {c: np.asarray(every[c], float)[0] for c in files}
        spec = images.MarkerSpec("blobs", seeds=predicted)
    out = {}
    every_image = {cam: images.read_image(file) for cam, file in files.items()}
    for cam, file in files.items():
        img = every_image[cam]  # all read first: a missing file is the one error line, before any warning
        guess = predicted[cam]  # None with --aruco
        tags = detection.find_tags(img) if guess is not None else None
        if tags is not None and guess is not None:
            out[cam] = _tags_by_prediction(img, tags, guess, file)
        else:
            out[cam] = images.MarkerFinder(spec, n, cam).find(img, predicted[cam])
        lost = [str(m + 1) for m in np.flatnonzero(~np.isfinite(out[cam]).all(axis=1))]
        if lost:
            where = "with those ids" if spec.kind == "aruco" else "near the model's prediction"
            print(f"warning: {file}: marker(s) {', '.join(lost)} of {n} not found {where} (null)", file=sys.stderr)
    write_line(sys.stdout, {cam: points_json(out[cam][None])[0] for cam in files})
    return EXIT_OK


def _tags_by_prediction(img: np.ndarray, tags: tuple[str, list[int]], predicted: np.ndarray, file: str) -> np.ndarray:
    """(M, 2) the centres of the ArUco tags an image shows, ordered by the model's prediction
    ``predicted (M, 2)``: bright-blob detection on tags would find their white modules instead
    (null and several-pixel errors), so the tags are measured as tags, with a note saying so."""
    detection = module("projkin.vision")
    dictionary, ids = tags
    centres = detection.detect_tags(img, dictionary, ids)
    ok = np.isfinite(predicted).all(axis=1)
    g = predicted[ok]
    spacing = min((float(np.hypot(*(a - b))) for i, a in enumerate(g) for b in g[i + 1 :]), default=50.0)
    found = detection.assign_blobs(centres[np.isfinite(centres).all(axis=1)], predicted, max(0.45 * spacing, 4.0))
    id_list = ",".join(str(i) for i in ids)
    print(
        f"note: {file} shows ArUco tags ({dictionary}, ids {id_list}), not bright discs: their centres "
        f"are matched to the model's prediction (--aruco {dictionary} --ids ... orders them by id)",
        file=sys.stderr,
    )
    return found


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
