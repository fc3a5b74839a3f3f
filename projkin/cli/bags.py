"""``projkin trials-from-bag`` (docs/interface.md): trial data from a ROS bag's joint readings and
camera images (`projkin.vision.bags`)."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np

from projkin import io as pio
from projkin.cli.common import EXIT_OK, CommandError, check_output, module, positive

NAME = re.compile(r"^[a-z][a-z0-9_]*$")


def add_bag_parser(sub) -> None:
    b = sub.add_parser(
        "trials-from-bag",
        help="trial data from a ROS bag (JointState + one image topic per camera)",
        description="Pair each camera's images by header stamps, interpolate the joint readings at each pair, "
        "find the markers and write the trial data (projkin-trials/1). A ROS 1 .bag file or a ROS 2 bag "
        "folder (sqlite3 or MCAP), read without ROS.",
    )
    b.add_argument("bag", metavar="BAG", help="a ROS 1 .bag file or a ROS 2 bag folder")
    b.add_argument("--joints", metavar="TOPIC", required=True, help="the sensor_msgs/JointState topic")
    b.add_argument(
        "--camera",
        metavar="NAME=TOPIC",
        action="append",
        required=True,
        help="a camera and its sensor_msgs/Image or CompressedImage topic (once per camera: left=..., right=...)",
    )
    b.add_argument(
        "--markers",
        metavar="SPEC",
        required=True,
        help='how to find the markers, as in projkin-images/1: inline JSON ({"aruco": "DICT_4X4_50", '
        '"ids": [...]} or {"blobs": {...}}) or a JSON file',
    )
    b.add_argument("--joint-names", metavar="a,b,...", default=None, help="the joints, in order (default: all)")
    b.add_argument(
        "--joint-types", metavar="revolute,prismatic,...", default=None, help="per joint (default all revolute)"
    )
    b.add_argument(
        "--sync-ms", type=positive("--sync-ms"), default=10.0, help="largest stamp difference of a pair (default 10)"
    )
    b.add_argument("-o", "--output", metavar="TRIALS.json", required=True, help="trial data to write, - for stdout")
    b.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    b.set_defaults(func=cmd_trials_from_bag)


def _cameras(items: list[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items:
        name, sep, topic = item.partition("=")
        if not sep or not topic:
            raise CommandError(f"--camera {item}: expected NAME=TOPIC, e.g. left=/left/image_raw")
        if not NAME.match(name):
            raise CommandError(
                f"--camera {item}: a camera name is lower-case letters, digits and _, starting with a letter"
            )
        if name in out:
            raise CommandError(f"--camera {item}: camera {name!r} given twice")
        out[name] = topic
    return out


def _markers(text: str):
    if text.lstrip().startswith("{"):
        return pio.loads(text, "--markers")
    if not Path(text).is_file():
        raise CommandError(f"--markers {text}: neither inline JSON nor a file")
    return pio.load_json(text, "markers")


def _split(text: str | None) -> list[str] | None:
    return None if text is None else [s.strip() for s in text.split(",") if s.strip()]


def cmd_trials_from_bag(args: argparse.Namespace) -> int:
    cameras = _cameras(args.camera)
    markers = _markers(args.markers)
    if not pio.is_stdout(args.output):
        check_output(args.output, args.bag)
    # Progress bars on a terminal only: a log or a test reads exactly the result and one error line.
    show = not args.quiet and sys.stderr.isatty()
    bars: dict = {}

    def progress(stage: str, done: int, total: int) -> None:
        if not show:
            return
        if stage not in bars:
            from tqdm import tqdm  # type: ignore[import-untyped]

            for bar in bars.values():
                bar.close()
            bars[stage] = tqdm(total=total, desc=f"[trials-from-bag] {stage}", unit="msg", file=sys.stderr, leave=False)
        bar = bars[stage]
        bar.update(done - bar.n)

    vision_bags = module("projkin.vision.bags")
    try:
        trials, report = vision_bags.trials_from_bag(
            args.bag,
            args.joints,
            cameras,
            markers,
            joint_names=_split(args.joint_names),
            joint_types=_split(args.joint_types),
            sync_ms=args.sync_ms,
            progress=progress,
        )
    finally:
        for bar in bars.values():
            bar.close()
    obj = pio.trials_to_json(trials)
    pio.trials_from_json(obj, f"{args.output} (not written: the samples found are not enough)")
    pio.write_output(args.output, pio.dumps(obj))
    out = sys.stderr if pio.is_stdout(args.output) else sys.stdout
    found = {c: int(np.isfinite(trials.points(c)).all(-1).sum()) for c in trials.camera_names}
    total = trials.n_samples * trials.n_markers
    dropped = ", ".join(f"{c} {k}" for c, k in report.dropped.items())
    n_joint = int((trials.joint >= 0).sum())
    print(
        f"{report.n_samples} samples ({n_joint} in single-joint motions) from {Path(args.bag).name}; frames dropped: "
        f"{dropped}; markers found: {', '.join(f'{c} {k}/{total}' for c, k in found.items())}",
        file=out,
    )
    if report.outside_joints:
        print(f"{report.outside_joints} synced frames outside the joint readings' time span: left out", file=out)
    if not pio.is_stdout(args.output):
        print(f"trial data written to {args.output}", file=out)
    return EXIT_OK
