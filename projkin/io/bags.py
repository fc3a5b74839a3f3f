"""ROS bags in, without ROS: joint readings and camera images of a recording (``projkin
trials-from-bag``, docs/interface.md). A ROS 1 ``.bag`` file or a ROS 2 bag folder (sqlite3 or MCAP
storage), read with the `rosbags` library.

Header stamps are the truth, never the log times (a recorder logs a message when it arrives, after
the camera's and the driver's latency). The pairing rules (`sync_frames`), the interpolation of the
joint readings (`interpolate_joints`) and the reference configuration (`reference_configuration`)
are pure numpy; `read_bag` and `decode_images` do the reading. Bad input raises ``ValueError``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

JOINT_STATE = "sensor_msgs/msg/JointState"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
ENCODINGS = ("mono8", "mono16", "rgb8", "bgr8")


@dataclass
class BagStreams:
    """What `read_bag` found: the joint readings and each camera's image stamps.

    Attributes:
        joint_names: (n) the joints read, in order.
        joint_t: (K,) header stamps of the joint readings, seconds, increasing.
        joint_q: (K, n) the readings.
        camera_t: per camera name, (F,) header stamps of its images, in the bag's order.
        skipped_joint_messages: JointState messages without all the joints asked for.
    """

    joint_names: list[str]
    joint_t: np.ndarray
    joint_q: np.ndarray
    camera_t: dict[str, np.ndarray]
    skipped_joint_messages: int = 0
    topics: dict[str, str] = field(default_factory=dict)  # camera name → topic


def _stamp(msg: Any) -> float:
    s = msg.header.stamp
    return float(s.sec) + 1e-9 * float(s.nanosec)


def _open(path: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.highlevel.anyreader import AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    if not path.exists():
        raise ValueError(f"{path}: no such bag (a ROS 1 .bag file or a ROS 2 bag folder)")
    if path.is_file() and path.suffix != ".bag":
        raise ValueError(f"{path}: not a ROS 1 .bag file (a ROS 2 bag is the folder holding metadata.yaml)")
    try:
        return AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
    except AnyReaderError as e:
        raise ValueError(f"{path}: not a readable ROS bag: {e}") from None


def _connections(reader, path: Path, topic: str, option: str, kinds: Sequence[str]) -> list:
    found = [c for c in reader.connections if c.topic == topic]
    if not found:
        topics = sorted({c.topic for c in reader.connections})
        raise ValueError(f"{path}: {option} {topic}: no such topic in the bag (topics: {', '.join(topics) or 'none'})")
    bad = [c.msgtype for c in found if c.msgtype not in kinds]
    if bad:
        raise ValueError(f"{path}: {option} {topic}: messages of type {bad[0]}, expected {' or '.join(kinds)}")
    return found


def read_bag(
    path: str | Path,
    joints_topic: str,
    cameras: dict[str, str],
    joint_names: list[str] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> BagStreams:
    """The joint readings and the cameras' image stamps of a bag (one pass, images not decoded).

    Args:
        path: a ROS 1 ``.bag`` file or a ROS 2 bag folder.
        joints_topic: a ``sensor_msgs/JointState`` topic.
        cameras: camera name → ``sensor_msgs/Image`` or ``CompressedImage`` topic.
        joint_names: the joints to read, in this order (default: the first message's, in its order).
        progress: called as ``progress(done, total)`` messages.
    """
    path = Path(path)
    with _open(path) as reader:
        jc = _connections(reader, path, joints_topic, "--joints", (JOINT_STATE,))
        cc = {
            name: _connections(reader, path, t, f"--camera {name}=", (IMAGE, COMPRESSED)) for name, t in cameras.items()
        }
        owner = {id(c): name for name, cs in cc.items() for c in cs}
        conns = jc + [c for cs in cc.values() for c in cs]
        total = sum(int(c.msgcount) for c in conns)
        names = list(joint_names) if joint_names else None
        seen_names: set[str] = set()
        jt, jq, skipped = [], [], 0
        ct: dict[str, list[float]] = {name: [] for name in cameras}
        for k, (conn, _, raw) in enumerate(reader.messages(connections=conns)):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.msgtype == JOINT_STATE:
                msg_names = [str(n) for n in msg.name]
                seen_names.update(msg_names)
                if names is None:
                    names = msg_names
                pos = dict(zip(msg_names, np.asarray(msg.position, dtype=float), strict=False))
                if all(n in pos for n in names):
                    jt.append(_stamp(msg))
                    jq.append([pos[n] for n in names])
                else:
                    skipped += 1
            else:
                ct[owner[id(conn)]].append(_stamp(msg))
            if progress is not None and (k % 50 == 0 or k + 1 == total):
                progress(k + 1, total)
    if names is None or not jt:
        if names is not None and seen_names:
            unknown = [n for n in names if n not in seen_names]
            if unknown:
                raise ValueError(
                    f"--joint-names: {', '.join(unknown)} not in {joints_topic} "
                    f"(its joints: {', '.join(sorted(seen_names))})"
                )
        raise ValueError(f"{path}: {joints_topic}: no joint readings")
    t, q = np.array(jt), np.array(jq)
    order = np.argsort(t, kind="stable")
    return BagStreams(list(names), t[order], q[order], {k: np.array(v) for k, v in ct.items()}, skipped, dict(cameras))


def decode_image(msg: Any, msgtype: str, where: str) -> np.ndarray:
    """(H, W) uint8 grayscale image of an ``Image`` (mono8, mono16, rgb8, bgr8) or a
    ``CompressedImage`` (JPEG, PNG) message."""
    data = np.asarray(msg.data, dtype=np.uint8)
    if msgtype == COMPRESSED:
        img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ValueError(f"{where}: cannot decode the compressed image (format {msg.format!r})")
        return img
    enc, h, w, step = str(msg.encoding), int(msg.height), int(msg.width), int(msg.step)
    if enc not in ENCODINGS:
        raise ValueError(f"{where}: image encoding {enc!r} (expected one of {', '.join(ENCODINGS)})")
    channels, size = {"mono8": (1, 1), "mono16": (1, 2), "rgb8": (3, 1), "bgr8": (3, 1)}[enc]
    if step < w * channels * size or data.size < h * step:
        raise ValueError(f"{where}: {data.size} bytes for a {w}x{h} {enc} image with step {step}")
    rows = data[: h * step].reshape(h, step)[:, : w * channels * size]
    if enc == "mono16":
        dt = ">u2" if msg.is_bigendian else "<u2"
        return (rows.copy().view(dt).reshape(h, w) >> 8).astype(np.uint8)
    img = rows.reshape(h, w, channels) if channels == 3 else rows.reshape(h, w)
    if enc == "rgb8":
        return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    if enc == "bgr8":
        return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(img)


def decode_images(
    path: str | Path, cameras: dict[str, str], wanted: dict[str, set[int]]
) -> Iterator[tuple[str, int, np.ndarray]]:
    """``(camera, image index, grayscale image)`` of the images ``wanted`` (camera → indices into
    its images in the bag's order, as `read_bag`'s ``camera_t``), in the bag's order."""
    path = Path(path)
    with _open(path) as reader:
        cc = {
            name: _connections(reader, path, t, f"--camera {name}=", (IMAGE, COMPRESSED)) for name, t in cameras.items()
        }
        owner = {id(c): name for name, cs in cc.items() for c in cs}
        count = dict.fromkeys(cameras, -1)
        for conn, _, raw in reader.messages(connections=[c for cs in cc.values() for c in cs]):
            name = owner[id(conn)]
            count[name] += 1
            if count[name] in wanted.get(name, set()):
                msg = reader.deserialize(raw, conn.msgtype)
                yield name, count[name], decode_image(msg, conn.msgtype, f"{path}: {cameras[name]}[{count[name]}]")


@dataclass
class Synced:
    """Frames paired across cameras (`sync_frames`).

    Attributes:
        index: (P, C) image indices of each pair, one column per camera (the first camera's in
            increasing stamp order).
        t: (P,) the pairs' mean stamps.
        dropped: per camera, images left without partners.
        nearest_s: the smallest stamp difference between the first camera and any other (for a
            message when nothing pairs).
    """

    index: np.ndarray
    t: np.ndarray
    dropped: list[int]
    nearest_s: float


def sync_frames(stamps: Sequence[np.ndarray], tol_s: float) -> Synced:
    """Pair images one-to-one across cameras by header stamps.

    Each image of the first camera gets the nearest image of every other camera within ``tol_s``
    (nearest pairs first, each image used once); an image of the first camera without a partner
    in every other camera, and every image no pair uses, is dropped (counted per camera).
    """
    if len(stamps) < 2:
        raise ValueError("sync_frames: expected at least two cameras")
    first = np.asarray(stamps[0], dtype=float)
    partner = np.full((len(first), len(stamps) - 1), -1)
    nearest = np.inf
    for c, other in enumerate(stamps[1:]):
        other = np.asarray(other, dtype=float)
        if not len(first) or not len(other):
            continue
        d = np.abs(first[:, None] - other[None, :])
        nearest = min(nearest, float(d.min()))
        i, j = np.nonzero(d <= tol_s)
        taken_i, taken_j = set(), set()
        for k in np.argsort(d[i, j], kind="stable"):
            if i[k] not in taken_i and j[k] not in taken_j:
                partner[i[k], c] = j[k]
                taken_i.add(i[k])
                taken_j.add(j[k])
    ok = (partner >= 0).all(axis=1)
    rows = np.flatnonzero(ok)
    rows = rows[np.argsort(first[rows], kind="stable")]
    index = np.c_[rows, partner[rows]].astype(int)
    t = np.mean([first[rows]] + [np.asarray(s, dtype=float)[index[:, c + 1]] for c, s in enumerate(stamps[1:])], axis=0)
    dropped = [len(s) - len(rows) for s in stamps]
    return Synced(index, t, dropped, nearest)


def interpolate_joints(t_read: np.ndarray, q_read: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Joint readings (K, n) at stamps t_read (K,) linearly interpolated at ``t (P,)``:
    ``(q (P, n), inside (P,))``, inside False (q NaN) outside the readings' time span."""
    t_read = np.asarray(t_read, dtype=float)
    q_read = np.asarray(q_read, dtype=float)
    t = np.asarray(t, dtype=float)
    inside = (t >= t_read[0]) & (t <= t_read[-1])
    q = np.full((len(t), q_read.shape[1]), np.nan)
    for j in range(q_read.shape[1]):
        q[inside, j] = np.interp(t[inside], t_read, q_read[:, j])
    return q, inside


def reference_configuration(q: np.ndarray, tol: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The configuration the readings ``q (P, n)`` hold most often: joints equal within
    ``tol (n,)``. Returns ``(reference (n,), joint (P,))``: the one joint away from the
    reference in each sample, or -1 (at the reference, or several joints away)."""
    q = np.asarray(q, dtype=float)
    tol = np.broadcast_to(np.asarray(tol, dtype=float), (q.shape[1],))
    counts = np.concatenate(  # in blocks: a long bag's (P, P, n) comparison would not fit in memory
        [(np.abs(q[k : k + 256, None, :] - q[None]) <= tol).all(-1).sum(1) for k in range(0, len(q), 256)]
    )
    best = int(np.argmax(counts))
    ref = np.median(q[(np.abs(q - q[best]) <= tol).all(-1)], axis=0)
    away = np.abs(q - ref) > tol
    joint = np.where(away.sum(1) == 1, np.argmax(away, axis=1), -1)
    return ref, joint
