"""ROS bags of simulated trial motions, written by the `rosbags` library's own writers (ROS 1, ROS 2
sqlite3 and MCAP): what a real robot's recorder would have logged, for `trials-from-bag`."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from projkin.sim.render import camera_views, make_renderer
from projkin.sim.render.realistic import PlateLook
from projkin.sim.scene import SimScene, make_scene
from projkin.sim.trials import trial_angles

HOLD_S = 1.0  # each configuration is held this long; the arm moves in the second half
START_S = 100.0
RIGHT_DELAY_S = 0.003  # the right camera exposes 3 ms after the left
LATENCY_S = {"left": 0.08, "right": 0.005}  # log time − header stamp: the recorder's, never used
EXTRA_JOINT = "finger_joint"  # a gripper joint in the same JointState messages


@dataclass
class Recording:
    scene: SimScene
    q_holds: np.ndarray  # (K, n) configurations held, in order
    joints: np.ndarray  # (K,) the joint away from the reference, -1 at the reference
    images: np.ndarray  # (K, 2, H, W) uint8 grayscale
    truth: np.ndarray  # (K, 2, M, 2) true marker images
    delta: float


@lru_cache(maxsize=None)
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
    """(T, n) the arm's configuration at times t: holds, then linear moves to the next hold."""
    k = np.clip(((t - START_S) // HOLD_S).astype(int), 0, len(rec.q_holds) - 1)
    frac = np.clip((t - START_S - k * HOLD_S - 0.5 * HOLD_S) / (0.5 * HOLD_S), 0.0, 1.0)
    nxt = np.minimum(k + 1, len(rec.q_holds) - 1)
    return rec.q_holds[k] + frac[:, None] * (rec.q_holds[nxt] - rec.q_holds[k])


def image_events(rec: Recording) -> list[tuple[str, float, int]]:
    """(camera, header stamp, hold index of the image) of every image: one pair per hold, a right
    image without a partner and a pair 30 ms apart (dropped: 1 left, 2 right)."""
    ev = []
    for k in range(len(rec.q_holds)):
        t = START_S + k * HOLD_S + 0.25 * HOLD_S
        ev += [("left", t, k), ("right", t + RIGHT_DELAY_S, k)]
    ev.append(("right", START_S + 0.4, 0))
    ev += [("left", START_S + 1.7, 1), ("right", START_S + 1.73, 1)]
    return sorted(ev, key=lambda e: e[1])  # each camera's in the bag's order (log time − stamp is constant)


def write_bag(path: Path, storage: str, rec: Recording | None = None) -> dict:
    """Write the recording as a bag: ``storage`` "ros1" (.bag, mono8 Image), "sqlite3" (rgb8
    Image) or "mcap" (PNG CompressedImage). Returns the topics."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    rec = recording() if rec is None else rec
    ros1 = storage == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = ts.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr

    def header(t: float, frame: str):
        kw = {"stamp": Time(sec=int(t), nanosec=int(round((t % 1) * 1e9))), "frame_id": frame}
        return Header(seq=0, **kw) if ros1 else Header(**kw)

    def ns(t: float) -> int:
        return int(round(t * 1e9))

    topics = {"joints": "/joint_states", "left": "/left/image_raw", "right": "/right/image_raw"}
    if ros1:
        writer = Writer1(path)
    else:
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
    image_type = "sensor_msgs/msg/CompressedImage" if storage == "mcap" else "sensor_msgs/msg/Image"
    names = rec.scene.robot.joint_names + [EXTRA_JOINT]
    with writer:
        cj = writer.add_connection(topics["joints"], "sensor_msgs/msg/JointState", typestore=ts)
        cc = {c: writer.add_connection(topics[c], image_type, typestore=ts) for c in ("left", "right")}
        t_end = START_S + len(rec.q_holds) * HOLD_S
        msgs = []
        for t in np.arange(START_S - 0.1, t_end, 0.02):  # 50 Hz
            q = np.r_[joint_trajectory(rec, np.array([t]))[0], 0.01]
            m = T["sensor_msgs/msg/JointState"](
                header=header(t, ""), name=names, position=q, velocity=np.zeros(0), effort=np.zeros(0)
            )
            msgs.append((ns(t + 0.002), cj, serialize(m, m.__msgtype__)))
        for cam, t, k in image_events(rec):
            img = rec.images[k, 0 if cam == "left" else 1]
            h, w = img.shape
            if storage == "mcap":
                m = T["sensor_msgs/msg/CompressedImage"](
                    header=header(t, cam), format="png", data=np.frombuffer(cv2.imencode(".png", img)[1], np.uint8)
                )
            elif storage == "sqlite3":
                rgb = np.ascontiguousarray(np.repeat(img[..., None], 3, axis=2))
                m = T["sensor_msgs/msg/Image"](
                    header=header(t, cam), height=h, width=w, encoding="rgb8", is_bigendian=0, step=3 * w,
                    data=rgb.ravel(),
                )
            else:
                m = T["sensor_msgs/msg/Image"](
                    header=header(t, cam), height=h, width=w, encoding="mono8", is_bigendian=0, step=w,
                    data=img.ravel(),
                )
            msgs.append((ns(t + LATENCY_S[cam]), cc[cam], serialize(m, m.__msgtype__)))
        for stamp, conn, raw in sorted(msgs, key=lambda x: x[0]):
            writer.write(conn, stamp, raw)
    return topics
