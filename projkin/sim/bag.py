"""ROS bags of simulated trial motions, written by the `rosbags` library's own writers (ROS 1, ROS 2
sqlite3 and MCAP): what a real robot's recorder would have logged, for ``projkin trials-from-bag``.

The arm holds each configuration for ``HOLD_S`` and moves to the next in the second half; a
``sensor_msgs/JointState`` message every 20 ms and one image per camera in each hold's first half
(the right camera exposing ``RIGHT_DELAY_S`` after the left). Every message is logged some time
after its header stamp (``LATENCY_S``, the recorder's delay), so a reader that pairs by log time
would go wrong: the header stamps are the truth.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

HOLD_S = 1.0  # each configuration is held this long; the arm moves in the second half
START_S = 100.0
RIGHT_DELAY_S = 0.003  # the right camera exposes 3 ms after the left
LATENCY_S = {"left": 0.08, "right": 0.005}  # log time − header stamp: the recorder's, never used
JOINT_LATENCY_S = 0.002
STORAGES = ("ros1", "sqlite3", "mcap")
#: The image message each storage gets by default: mono8 Image, rgb8 Image, PNG CompressedImage.
DEFAULT_ENCODING = {"ros1": "mono8", "sqlite3": "rgb8", "mcap": "png"}
TOPICS = {"joints": "/joint_states", "left": "/left/image_raw", "right": "/right/image_raw"}


def joint_trajectory(q_holds: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(T, n) the arm's configuration at times ``t (T,)``: holds of ``q_holds (K, n)``, then linear
    moves to the next hold."""
    q_holds = np.asarray(q_holds, dtype=float)
    k = np.clip(((t - START_S) // HOLD_S).astype(int), 0, len(q_holds) - 1)
    frac = np.clip((t - START_S - k * HOLD_S - 0.5 * HOLD_S) / (0.5 * HOLD_S), 0.0, 1.0)
    nxt = np.minimum(k + 1, len(q_holds) - 1)
    return q_holds[k] + frac[:, None] * (q_holds[nxt] - q_holds[k])


def topics(cameras=("left", "right")) -> dict[str, str]:
    """The bag's topics: ``joints`` and ``/<name>/image_raw`` per camera (``TOPICS`` for two)."""
    return {"joints": TOPICS["joints"]} | {c: f"/{c}/image_raw" for c in cameras}


def image_events(n_holds: int, drops: bool = False, cameras=("left", "right")) -> list[tuple[str, float, int]]:
    """(camera, header stamp, hold index of the image) of every image, in stamp order: one image a
    camera per hold, each camera after the first ``RIGHT_DELAY_S`` later than the one before; with
    ``drops`` also a right image without a partner and a pair 30 ms apart during a move (frames a
    recorder drops: 1 left, 2 right; two cameras only)."""
    ev = []
    for k in range(n_holds):
        t = START_S + k * HOLD_S + 0.25 * HOLD_S
        ev += [(c, t + i * RIGHT_DELAY_S, k) for i, c in enumerate(cameras)]
    if drops:
        ev.append(("right", START_S + 0.4, 0))
        ev += [("left", START_S + 1.7, min(1, n_holds - 1)), ("right", START_S + 1.73, min(1, n_holds - 1))]
    return sorted(ev, key=lambda e: e[1])  # each camera's in the bag's order (log time − stamp is constant)


def write_bag(
    path: str | Path,
    storage: str,
    joint_names: list[str],
    q_holds,
    images,
    *,
    encoding: str | None = None,
    extra_joints: dict[str, float] | None = None,
    drops: bool = False,
    cameras: tuple[str, ...] = ("left", "right"),
) -> dict[str, str]:
    """Write a recording of the holds ``q_holds`` as a bag (``TOPICS``).

    Args:
        path: a ``.bag`` file for "ros1", a bag folder for "sqlite3" and "mcap"; must not exist.
        storage: one of ``STORAGES``.
        joint_names: (n,) the JointState names.
        q_holds: (K, n) configurations held, in order.
        images: (K, C, H, W) uint8 grayscale: each camera's image at each hold.
        encoding: "mono8" / "rgb8" (``sensor_msgs/Image``) or "png" (``CompressedImage``);
            default ``DEFAULT_ENCODING[storage]``.
        extra_joints: more joints in the same JointState messages (a gripper's), held at these values.
        drops: add frames without a partner (`image_events`; two cameras only).
        cameras: (C,) the cameras' names, in the order of ``images``' second axis.

    Returns:
        `topics`: the topic of the joints and of each camera.
    """
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    if storage not in STORAGES:
        raise ValueError(f"storage: expected one of {', '.join(STORAGES)}, got {storage!r}")
    encoding = DEFAULT_ENCODING[storage] if encoding is None else encoding
    if encoding not in ("mono8", "rgb8", "png"):
        raise ValueError(f"encoding: expected mono8, rgb8 or png, got {encoding!r}")
    q_holds = np.asarray(q_holds, dtype=float)
    n_holds = len(q_holds)
    if q_holds.ndim != 2 or q_holds.shape[1] != len(joint_names) or not n_holds:
        raise ValueError(f"q_holds must be (K ≥ 1, {len(joint_names)}), got {q_holds.shape}")
    if len(images) != n_holds:
        raise ValueError(f"images: one image a camera per hold expected ({n_holds}), got {len(images)}")
    if len(cameras) < 2 or (drops and tuple(cameras) != ("left", "right")):
        raise ValueError(f"cameras: expected two or more (drops: left and right), got {cameras!r}")
    names_topics = topics(cameras)
    extra = dict(extra_joints or {})
    ros1 = storage == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = ts.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr

    def header(t: float, frame: str):
        stamp = Time(sec=int(t), nanosec=int(round((t % 1) * 1e9)))
        return Header(seq=0, stamp=stamp, frame_id=frame) if ros1 else Header(stamp=stamp, frame_id=frame)

    def image_msg(img: np.ndarray, t: float, cam: str):
        h, w = img.shape
        if encoding == "png":
            data = np.frombuffer(cv2.imencode(".png", img)[1], np.uint8)
            return T["sensor_msgs/msg/CompressedImage"](header=header(t, cam), format="png", data=data)
        channels = 3 if encoding == "rgb8" else 1
        pixels = np.ascontiguousarray(np.repeat(img[..., None], channels, axis=2)).ravel()
        return T["sensor_msgs/msg/Image"](
            header=header(t, cam), height=h, width=w, encoding=encoding, is_bigendian=0, step=channels * w, data=pixels
        )

    writer: Writer1 | Writer2
    if ros1:
        writer = Writer1(Path(path))
    else:
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(Path(path), version=9, storage_plugin=plugin)
    image_type = "sensor_msgs/msg/CompressedImage" if encoding == "png" else "sensor_msgs/msg/Image"
    names = list(joint_names) + list(extra)
    with writer:
        cj = writer.add_connection(names_topics["joints"], "sensor_msgs/msg/JointState", typestore=ts)
        cc = {c: writer.add_connection(names_topics[c], image_type, typestore=ts) for c in cameras}
        t_end = START_S + n_holds * HOLD_S
        msgs = []
        ts_joints = np.arange(START_S - 0.1, t_end, 0.02)  # 50 Hz
        for t, q in zip(ts_joints, joint_trajectory(q_holds, ts_joints), strict=True):
            m = T["sensor_msgs/msg/JointState"](
                header=header(t, ""),
                name=names,
                position=np.r_[q, list(extra.values())],
                velocity=np.zeros(0),
                effort=np.zeros(0),
            )
            msgs.append((_ns(t + JOINT_LATENCY_S), cj, serialize(m, m.__msgtype__)))
        for cam, t, k in image_events(n_holds, drops, tuple(cameras)):
            m = image_msg(np.asarray(images[k][list(cameras).index(cam)], np.uint8), t, cam)
            msgs.append((_ns(t + LATENCY_S.get(cam, LATENCY_S["right"])), cc[cam], serialize(m, m.__msgtype__)))
        for stamp, conn, raw in sorted(msgs, key=lambda x: x[0]):
            writer.write(conn, stamp, raw)
    return names_topics


def _ns(t: float) -> int:
    return int(round(t * 1e9))
