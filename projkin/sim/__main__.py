"""Write a simulated data set for the README's examples: ``python -m projkin.sim --out demo/``.

The simulator plays a robot, a marker plate and an uncalibrated stereo rig, and writes what a real
set-up would give the ``projkin`` commands:

- ``trials.json``  trial motions (``projkin-trials/1``) with the simulator's truth beside them,
- ``qs.json``      a few held-out joint configurations (``{"q": [[n], ...]}``) for ``predict``,
- ``target.json``  the marker images at a goal configuration (``{"left", "right"}``) for ``servo``,
- ``goal_q.json``  that goal configuration (``{"q": [[n]]}``), to check where the servo ends,
- ``start.jsonl``  one servo input line: the readings and marker images at the start,
- ``limits.json``  the robot's joint limits (``{"lower": [n], "upper": [n]}``),
- ``robot.urdf``   the URDF the simulated arm is built from, for ``projkin metric --urdf`` and ``export``,
- with ``--images discs|aruco``: ``images/`` — the same trial motions recorded as image files
  (``projkin-images/1``, realistic renders when a GL context can be made) for
  ``projkin trials-from-images``, and ``start_left.png``/``start_right.png`` for ``projkin detect``,
- with ``--bag ros1|sqlite3|mcap``: ``trials.bag`` (ROS 1) or the folder ``trials_bag/`` (ROS 2) —
  those images (``--images aruco`` unless given) and the joint readings as a robot's recorder logs
  them, for ``projkin trials-from-bag`` (`projkin.sim.bag`).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np


def _points(a: np.ndarray) -> list:
    """(M, 2) pixels → JSON rows, NaN → null."""
    return [None if not np.all(np.isfinite(p)) else [round(float(p[0]), 3), round(float(p[1]), 3)] for p in a]


def write_demo(
    out: str,
    robot: str = "rx90",
    sigma: float = 0.1,
    seed: int = 0,
    span: float = 0.6,
    positions: int = 9,
    goal_offset: float = 0.3,
    images: str | None = None,
    bag: str | None = None,
) -> dict[str, str]:
    """Simulate trials, held-out configurations, a goal and a start, and write them into ``out``.

    Args:
        out: folder (created if missing); files in it with the names above are replaced.
        robot: a name `projkin.sim.load_robot` knows.
        sigma: pixel noise per coordinate (trials and the start images; the target is exact).
        seed: seeds every random draw, so the same arguments give the same files.
        span: half-range of each trial motion (rad).
        positions: positions per trial motion.
        goal_offset: the goal and the start are drawn within ±goal_offset of the reference (rad).
        images: None, or "discs" / "aruco": also record the trial motions as image files.
        bag: None, or a storage of `projkin.sim.bag.STORAGES`: also write those images as a ROS
            bag (with ``images`` None, ArUco images are recorded).

    Returns:
        ``{file name: path}`` of what was written.
    """
    from projkin import io as pio
    from projkin.sim import make_scene, make_trials, random_configurations

    if not (np.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"--sigma must be a non-negative number, got {sigma!r}")
    if not (np.isfinite(goal_offset) and goal_offset > 0):
        raise ValueError(f"--goal-offset must be a positive number, got {goal_offset!r}")
    if bag is not None:
        from projkin.sim.bag import STORAGES

        if bag not in STORAGES:
            raise ValueError(f"--bag: expected one of {', '.join(STORAGES)}, got {bag!r}")
        images = images or "aruco"  # the bag holds the recorded images
    rng = np.random.default_rng(seed)
    scene = make_scene(robot, rng=rng)
    trials = make_trials(scene, span=span, n_positions=positions, sigma=sigma, rng=rng)
    held_out = random_configurations(scene, 3, max_offset=0.4, rng=rng)
    goal, start = random_configurations(scene, 2, max_offset=goal_offset, rng=rng, margin=20.0)
    target_left, target_right = scene.observe(goal)
    start_left, start_right = scene.observe(start, sigma=sigma, rng=rng)
    robot_ = scene.robot

    os.makedirs(out, exist_ok=True)
    paths = {
        name: os.path.join(out, name)
        for name in ("trials.json", "qs.json", "target.json", "goal_q.json", "start.jsonl", "limits.json")
    }
    pio.save_trials(trials, paths["trials.json"])
    texts = {
        "qs.json": json.dumps({"q": np.round(held_out, 6).tolist()}),
        "target.json": json.dumps({"left": _points(target_left), "right": _points(target_right)}),
        "goal_q.json": json.dumps({"q": [np.round(goal, 6).tolist()]}),
        "start.jsonl": json.dumps(
            {"q": np.round(start, 6).tolist(), "left": _points(start_left), "right": _points(start_right)}
        ),
        "limits.json": json.dumps({"lower": robot_.q_lower.tolist(), "upper": robot_.q_upper.tolist()}),
    }
    urdf = robot_.urdf_xml or (Path(robot_.urdf_path).read_text() if robot_.urdf_path else "")
    if urdf:
        texts["robot.urdf"] = urdf.rstrip("\n")
        paths["robot.urdf"] = os.path.join(out, "robot.urdf")
    for name, text in texts.items():
        pio.write_atomic(paths[name], text + "\n")
    if images is not None:
        import cv2

        from projkin.sim.recording import record_images
        from projkin.sim.render import CameraEffects, camera_views, make_renderer
        from projkin.sim.render.realistic import PlateLook

        effects = CameraEffects(blur_px=0.7, noise=2.0)
        index, _ = record_images(
            os.path.join(out, "images"),
            scene,
            trials.q,
            trials.joint,
            kind=images,
            effects=effects,
            rng=rng,
            notice=lambda m: print(f"note: {m}", file=sys.stderr),
            sigma_px=sigma,
        )
        paths["images/index.json"] = str(index)
        r = make_renderer(scene, plate=PlateLook(kind=images), effects=effects, rng=rng, notice=lambda m: None)
        try:
            for cam, view in zip(("left", "right"), camera_views(scene.rig), strict=True):
                img, _ = r.render(start, view)
                paths[f"start_{cam}.png"] = os.path.join(out, f"start_{cam}.png")
                cv2.imwrite(paths[f"start_{cam}.png"], img)
        finally:
            r.close()
        if bag is not None:
            name = "trials.bag" if bag == "ros1" else "trials_bag"
            paths[name] = _write_bag(os.path.join(out, name), bag, robot_.joint_names, index)
    return paths


def _write_bag(path: str, storage: str, joint_names: list[str], index) -> str:
    """The image recording at ``index`` (projkin-images/1) as a bag at ``path``, replacing one there."""
    import cv2

    from projkin.sim.bag import write_bag

    folder = Path(index).parent
    samples = json.loads(Path(index).read_text())["samples"]
    q = np.array([s["q"] for s in samples])
    pairs = [[cv2.imread(str(folder / s[cam]), cv2.IMREAD_GRAYSCALE) for cam in ("left", "right")] for s in samples]
    # The writers refuse an existing path (and name a bag's files after its folder): write into a
    # scratch folder beside, then swap.
    scratch = tempfile.mkdtemp(prefix=".bag-", dir=os.path.dirname(os.path.abspath(path)))
    try:
        tmp = os.path.join(scratch, os.path.basename(path))
        write_bag(tmp, storage, joint_names, q, pairs, encoding="png")
        if os.path.isdir(path):
            shutil.rmtree(path)
        os.replace(tmp, path)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m projkin.sim", description=__doc__.split("\n")[0])
    p.add_argument("--out", default="demo", help="folder to write into (default demo/)")
    p.add_argument("--robot", default="rx90", help="simulated arm (default rx90)")
    p.add_argument("--sigma", type=float, default=0.1, help="pixel noise per coordinate (0.1)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw (0)")
    p.add_argument("--span", type=float, default=0.6, help="trial motion half-range, rad (0.6)")
    p.add_argument("--positions", type=int, default=9, help="positions per trial motion (9)")
    p.add_argument(
        "--images",
        choices=("discs", "aruco"),
        default=None,
        help="also record the trial motions as image files (images/, projkin-images/1)",
    )
    p.add_argument(
        "--bag",
        choices=("ros1", "sqlite3", "mcap"),
        default=None,
        help="also write those images (--images aruco unless given) and the joint readings as a ROS bag: "
        "trials.bag (ros1) or trials_bag/ (ROS 2)",
    )
    args = p.parse_args(argv)
    try:
        paths = write_demo(
            args.out, args.robot, args.sigma, args.seed, args.span, args.positions, images=args.images, bag=args.bag
        )
    except (ValueError, RuntimeError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    for path in paths.values():
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
