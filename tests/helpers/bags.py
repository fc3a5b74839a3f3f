"""The rx90's recording for the bag tests: the holds, their rendered images and the true marker
images; the bags themselves are written by the simulator's `projkin.sim.bag.write_bag`."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from projkin.sim import bag
from projkin.sim.render import camera_views, make_renderer
from projkin.sim.render.realistic import PlateLook
from projkin.sim.scene import SimScene, make_scene
from projkin.sim.trials import trial_angles

EXTRA_JOINT = "finger_joint"  # a gripper joint in the same JointState messages


@dataclass
class Recording:
    scene: SimScene
    q_holds: np.ndarray  # (K, n) configurations held, in order
    joints: np.ndarray  # (K,) the joint away from the reference, -1 at the reference
    images: np.ndarray  # (K, 2, H, W) uint8 grayscale
    truth: np.ndarray  # (K, 2, M, 2) true marker images
    delta: float


@cache
def recording(delta: float = 0.1, positions: int = 0) -> Recording:
    """The rx90 with its default rig: the reference, then each joint to +delta, +2 delta, −delta and
    back; or (``positions`` > 0) the simulator's trial motions, ``positions`` over ±0.6 rad each."""
    scene = make_scene("rx90")
    ref = scene.robot.q_reference
    if positions:
        q_trials, _ = trial_angles(ref, scene.robot.q_lower, scene.robot.q_upper, 0.6, positions)
        qs = [ref] + list(q_trials)
    else:
        qs = [ref]
        for j in range(scene.robot.n_joints):
            for s in (1.0, 2.0, -1.0):  # three positions away from the reference: a trial motion
                q = ref.copy()
                q[j] += s * delta
                qs.append(q)
            qs.append(ref)
    away = np.abs(np.array(qs) - ref) > 1e-9
    joints = np.where(away.sum(1) == 1, np.argmax(away, axis=1), -1)
    r = make_renderer(scene, "flat", plate=PlateLook(kind="discs"), rng=np.random.default_rng(0), notice=lambda m: None)
    views = camera_views(scene.rig)
    try:
        images = np.array([[r.render(q, views[c])[0] for c in range(2)] for q in qs])
    finally:
        r.close()
    truth = np.array([scene.rig.project(scene.markers_world(q)) for q in qs])
    return Recording(scene, np.array(qs), joints, images, truth, delta)


def joint_trajectory(rec: Recording, t: np.ndarray) -> np.ndarray:
    """(T, n) the arm's configuration at times t (`projkin.sim.bag.joint_trajectory`)."""
    return bag.joint_trajectory(rec.q_holds, t)


def image_events(rec: Recording) -> list[tuple[str, float, int]]:
    """(camera, header stamp, hold index) of every image, with the frames a recorder drops."""
    return bag.image_events(len(rec.q_holds), drops=True)


def write_bag(path: Path, storage: str, rec: Recording | None = None) -> dict:
    """Write the recording as a bag: ``storage`` "ros1" (.bag, mono8 Image), "sqlite3" (rgb8
    Image) or "mcap" (PNG CompressedImage), with a gripper joint and dropped frames. Returns the topics."""
    rec = recording() if rec is None else rec
    names = rec.scene.robot.joint_names
    return bag.write_bag(path, storage, names, rec.q_holds, rec.images, extra_joints={EXTRA_JOINT: 0.01}, drops=True)
