"""Trial data from a ROS bag (``projkin trials-from-bag``, docs/interface.md): the bag's synced
image pairs (`projkin.io.bags`) with the joint readings at their stamps, the markers found as in a
``projkin-images/1`` folder (`projkin.vision.images`, the same finders and the same tracking of
blobs from sample to sample)."""

from __future__ import annotations

import json
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from projkin.io import bags
from projkin.io.camera_names import check_camera_names
from projkin.trials import TrialData
from projkin.vision.images import load_index, trials_from_images

CAMERAS = ("left", "right")  # the trial data's cameras (docs/interface.md)
REST_TOL = {"revolute": 1e-3, "prismatic": 1e-4}  # rad, m: joints "equal" for the reference


@dataclass
class BagReport:
    """How a bag became trial data: samples formed, frames dropped per camera, samples outside
    the joint readings' time span, JointState messages without the joints asked for."""

    n_samples: int
    dropped: dict[str, int]
    outside_joints: int
    skipped_joint_messages: int
    joint_names: list[str] = field(default_factory=list)


def marker_count(spec: Any) -> int:
    """The number of markers a ``markers`` object (``projkin-images/1``) names."""
    if isinstance(spec, dict) and isinstance(spec.get("aruco"), str) and isinstance(spec.get("ids"), list):
        return len(spec["ids"])
    blobs = spec.get("blobs") if isinstance(spec, dict) else None
    if isinstance(blobs, dict) and blobs and isinstance(next(iter(blobs.values())), list):
        return len(next(iter(blobs.values())))
    raise ValueError(
        '--markers: expected {"aruco": DICT, "ids": [...]} or {"blobs": {"left": [[u, v], ...], "right": ...}}'
    )


def trials_from_bag(
    bag: str | Path,
    joints_topic: str,
    cameras: dict[str, str],
    markers: Any,
    *,
    joint_names: list[str] | None = None,
    joint_types: list[str] | None = None,
    sync_ms: float = 10.0,
    progress: Callable[[str, int, int], None] | None = None,
) -> tuple[TrialData, BagReport]:
    """Trial data from a bag.

    Args:
        bag: a ROS 1 ``.bag`` file or a ROS 2 bag folder.
        joints_topic: the ``sensor_msgs/JointState`` topic; cameras: name → image topic (the
            two or more cameras, named as in ``projkin-trials/1``: the first two fix the
            projective frame, and the first is the one the others are paired with).
        markers: a ``markers`` object as in ``projkin-images/1``.
        joint_names: the joints, in order (default: the first JointState message's).
        joint_types: "revolute" / "prismatic" per joint (default all revolute): the tolerance of
            the reference configuration (1 mrad, 0.1 mm).
        sync_ms: largest stamp difference of a pair, milliseconds.
        progress: ``progress(stage, done, total)`` while reading and detecting.

    Raises:
        ValueError: missing topics, unknown joint names, no synced frames, bad markers.
    """
    if len(cameras) < 2:
        raise ValueError(f"--camera: expected two cameras or more (got {', '.join(cameras) or 'none'})")
    check_camera_names(cameras, "--camera")
    if not (np.isfinite(sync_ms) and sync_ms > 0):
        raise ValueError(f"--sync-ms: expected a positive number of milliseconds, got {sync_ms}")
    n_markers = marker_count(markers)
    names = list(cameras)
    streams = bags.read_bag(
        bag, joints_topic, cameras, joint_names, None if progress is None else (lambda d, t: progress("reading", d, t))
    )
    n = len(streams.joint_names)
    types = list(joint_types) if joint_types else ["revolute"] * n
    if len(types) != n or any(t not in REST_TOL for t in types):
        raise ValueError(f"--joint-types: expected {n} of revolute/prismatic (joints {', '.join(streams.joint_names)})")
    synced = bags.sync_frames([streams.camera_t[c] for c in names], sync_ms / 1000.0)
    if not len(synced.t):
        counts = ", ".join(f"{c}: {len(streams.camera_t[c])}" for c in names)
        near = (
            ""
            if not np.isfinite(synced.nearest_s)
            else f"; the nearest stamps are {1000 * synced.nearest_s:.3g} ms apart"
        )
        raise ValueError(f"{bag}: no synced frames within --sync-ms {sync_ms:g} (images {counts}{near})")
    q, inside = bags.interpolate_joints(streams.joint_t, streams.joint_q, synced.t)
    if not inside.any():
        raise ValueError(
            f"{bag}: no synced frame within the joint readings' time span "
            f"({streams.joint_t[0]:.3f}–{streams.joint_t[-1]:.3f} s; frames {synced.t[0]:.3f}–{synced.t[-1]:.3f} s)"
        )
    index, q = synced.index[inside], q[inside]
    ref, joint = bags.reference_configuration(q, np.array([REST_TOL[t] for t in types]))
    with tempfile.TemporaryDirectory(prefix="projkin-bag-") as tmp:
        folder = Path(tmp)
        (folder / "img").mkdir()
        row_of = {c: {int(i): k for k, i in enumerate(index[:, ci])} for ci, c in enumerate(names)}
        wanted = {c: set(row_of[c]) for c in names}
        total = len(index) * len(names)
        for done, (cam, i, img) in enumerate(bags.decode_images(bag, cameras, wanted)):
            # Fast PNG (lossless all the same): a temporary copy for the image finders.
            cv2.imwrite(str(folder / "img" / f"{cam}_{row_of[cam][i]:05d}.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            if progress is not None:
                progress("decoding", done + 1, total)
        samples = [
            {"q": [float(v) for v in q[k]], "joint": None if joint[k] < 0 else int(joint[k])}
            | {c: f"img/{c}_{k:05d}.png" for c in names}
            for k in range(len(q))
        ]
        obj = {
            "format": "projkin-images/1",
            "n_markers": n_markers,
            "markers": markers,
            "reference_q": [float(v) for v in ref],
            "samples": samples,
        } | ({} if names == list(CAMERAS) else {"cameras": names})
        (folder / "index.json").write_text(json.dumps(obj))
        try:
            image_index = load_index(folder / "index.json")
        except ValueError as e:
            raise ValueError(str(e).replace(str(folder / "index.json") + ": markers", "--markers")) from None
        trials = trials_from_images(
            image_index, None if progress is None else (lambda d, t: progress("detecting", d, t))
        )
    trials.joint_types = types
    trials.meta = {
        "source_bag": Path(bag).name,
        "joint_names": streams.joint_names,
        "topics": {"joints": joints_topic} | dict(cameras),
        "sync_ms": float(sync_ms),
    }
    report = BagReport(
        n_samples=trials.n_samples,
        dropped=dict(zip(names, synced.dropped, strict=True)),
        outside_joints=int((~inside).sum()),
        skipped_joint_messages=streams.skipped_joint_messages,
        joint_names=streams.joint_names,
    )
    return trials, report
