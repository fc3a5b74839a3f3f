"""Trial data files (``projkin-trials/1``, docs/interface.md): read, checked and written."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from projkin.io.camera_names import parse_camera_names
from projkin.io.caps import CLI_CAPS, Caps
from projkin.io.checks import (
    Where,
    as_list,
    as_object,
    check_format,
    integer,
    parse_image_size,
    parse_joint_types,
    parse_joints,
    parse_points,
    require,
)
from projkin.io.jsonfile import dumps, load_json, parse_json_bytes, plain
from projkin.io.output import write_atomic
from projkin.trials import FORMAT_TRIALS, TrialData

MIN_SAMPLES_PER_JOINT = 3  # a rotation operator needs at least three positions of its joint
MIN_MARKERS = 3  # fewer markers than this do not pin down a rigid motion


_TRIALS_KEYS = ("format", "image_size", "n_markers", "reference_q", "samples", "joint_types", "cameras")


def parse_distortion(x: Any, where: Where, image_size=(1024, 768), names=("left", "right")) -> dict | None:
    """``distortion``: the lens model per camera (`projkin.geometry.camera`; an entry under each
    of the first two cameras' ``names``), or ``null`` for pinhole cameras."""
    if x is None:
        return None
    from projkin.geometry.camera import lenses_from_json

    obj = as_object(x, where, "an object (the lens model per camera) or null")
    try:
        lenses_from_json(obj, image_size, names)
    except ValueError as e:
        raise where.error(str(e).split(": ", 1)[-1]) from None
    return obj


def trials_from_json(
    obj: Any, where: str | os.PathLike | None = "trials", caps: Caps = CLI_CAPS, *, trials: bool = True
) -> TrialData:
    """Validate a decoded ``projkin-trials/1`` document and build a ``TrialData``.

    Args:
        obj: the decoded JSON.
        where: the file name (prefix of every error message).
        caps: joints, markers and samples at most (checked before any array is allocated).
        trials: check the data can be calibrated (markers seen in the first two cameras, enough
            samples per joint); False for observations taken anywhere (`projkin reregister`),
            where any camera may be the one that sees the markers.

    Returns:
        TrialData with ``q (S, n)``, ``joint (S,)`` (-1 for ``null``), ``left, right (S, M, 2)``
        (NaN for ``null``). Unknown top-level fields are kept in ``meta``.
    """
    w = Where(where)
    obj = check_format(obj, w, FORMAT_TRIALS)
    image_size = parse_image_size(require(obj, "image_size", w, "[width, height]"), w.key("image_size"))
    n_markers = integer(
        require(obj, "n_markers", w, "the number of markers"), w.key("n_markers"), 1, None, "a positive integer"
    )
    samples = as_list(require(obj, "samples", w, "a list of samples"), w.key("samples"), "a list of samples")
    if not samples:
        raise w.key("samples").error("empty, expected at least one sample")

    names = parse_camera_names(obj.get("cameras"), w.key("cameras"))
    S = len(samples)
    caps.check(w.key("samples"), "samples", S)
    n_joints = 0  # and the arrays: from samples[0]
    q = np.empty(0)
    points: dict[str, np.ndarray] = {}
    joint = np.full(S, -1, dtype=int)
    for s, sample in enumerate(samples):
        ws = w.key("samples").index(s)
        sample = as_object(sample, ws, 'a sample {"q": [...], "joint": i, "left": [...], "right": [...]}')
        raw_q = as_list(require(sample, "q", ws, "joint readings"), ws.key("q"), "a list of joint angles")
        if s == 0:
            n_joints = len(raw_q)
            if n_joints == 0:
                raise ws.key("q").error("empty, expected at least one joint angle")
            caps.check(ws.key("q"), "joints", n_joints)
            # Check the declared size against the data before allocating (S, n_markers, 2) arrays.
            for cam in names:
                pts = sample.get(cam)
                if isinstance(pts, list) and len(pts) != n_markers:
                    raise ws.key(cam).error(f"expected {n_markers} markers (n_markers), got {len(pts)}")
            caps.check(w.key("n_markers"), "markers", n_markers)  # consistent with the data, still too many
            q = np.empty((S, n_joints))
            points = {cam: np.empty((S, n_markers, 2)) for cam in names}
        elif len(raw_q) != n_joints:
            raise ws.key("q").error(f"expected {n_joints} joint angles (as in samples[0].q), got {len(raw_q)}")
        q[s] = parse_joints(raw_q, ws.key("q"), n_joints)
        # Required even when null: a misspelt key must not silently drop a trial sample.
        j = require(sample, "joint", ws, "a joint index or null")
        if j is not None:
            joint[s] = integer(j, ws.key("joint"), 0, n_joints - 1, "a joint index or null")
        for cam, arr in points.items():
            arr[s] = parse_points(require(sample, cam, ws, "marker images"), ws.key(cam), n_markers)

    reference_q = None
    if obj.get("reference_q") is not None:
        reference_q = parse_joints(obj["reference_q"], w.key("reference_q"), n_joints)

    joint_types = None
    if obj.get("joint_types") is not None:
        joint_types = parse_joint_types(obj["joint_types"], w.key("joint_types"), n_joints)
    t = TrialData(
        image_size=image_size,
        q=q,
        joint=joint,
        left=points[names[0]],
        right=points[names[1]],
        reference_q=reference_q,
        meta={k: v for k, v in obj.items() if k not in _TRIALS_KEYS},
        joint_types=joint_types,
        camera_names=names,
        more={cam: points[cam] for cam in names[2:]},
    )
    if trials:
        _check_trials_usable(t, w)
    elif not any(np.isfinite(points[c]).any() for c in names):
        raise w.key("samples").error("all markers lost (every camera's entry is null)")
    return t


def _check_trials_usable(t: TrialData, w: Where) -> None:
    """Data-level checks: enough markers seen, enough samples for every moved joint."""
    vis = t.visible()
    if not (np.isfinite(t.left).any() or np.isfinite(t.right).any()):
        raise w.key("samples").error(
            f"all markers lost (every {t.camera_names[0]} and {t.camera_names[1]} entry is null)"
        )
    seen = vis.any(axis=0)
    if seen.sum() < MIN_MARKERS:
        ids = [int(i) for i in np.flatnonzero(seen)]
        raise w.key("samples").error(
            f"only {int(seen.sum())} of {t.n_markers} markers are ever seen in both images {ids}, "
            f"need at least {MIN_MARKERS}"
        )
    useful = vis.any(axis=1)  # samples with at least one stereo observation
    for j in np.unique(t.joint[t.joint >= 0]):
        rows = t.joint == j
        n_all, n_use = int(rows.sum()), int((rows & useful).sum())
        if n_use < MIN_SAMPLES_PER_JOINT:
            extra = "" if n_use == n_all else f" ({n_all - n_use} of its {n_all} have no marker seen in both images)"
            raise w.key("samples").error(
                f"joint {int(j) + 1} has {n_use} usable trial samples{extra}, need at least {MIN_SAMPLES_PER_JOINT}"
            )


def load_trials(path: str | os.PathLike) -> TrialData:
    """Load and validate a ``projkin-trials/1`` file."""
    return trials_from_json(load_json(path, "trials"), str(path))


def load_observations(path: str | os.PathLike) -> TrialData:
    """A ``projkin-trials/1`` file of samples taken anywhere (``joint`` may be null), checked as
    trial data except for what calibrating needs (`trials_from_json`, ``trials=False``)."""
    return trials_from_json(load_json(path, "observations"), str(path), trials=False)


def trials_from_bytes(data: bytes | bytearray | str, name: str, caps: Caps = CLI_CAPS) -> TrialData:
    """A ``projkin-trials/1`` file's content (e.g. uploaded in the lab), read as ``load_trials``
    reads the file ``name``: the same decoding and checks, the same messages (``caps``: the
    lab's own)."""
    return trials_from_json(parse_json_bytes(data, name, "trials"), name, caps)


def _point_list(points: np.ndarray) -> list:
    return [None if not np.isfinite(p).all() else [float(p[0]), float(p[1])] for p in points]


def _trials_shapes(t: TrialData) -> None:
    q = np.asarray(t.q)
    S = q.shape[0] if q.ndim == 2 else -1
    left, right, joint = np.asarray(t.left), np.asarray(t.right), np.asarray(t.joint)
    if (
        q.ndim != 2
        or left.ndim != 3
        or left.shape[0] != S
        or left.shape[2] != 2
        or right.shape != left.shape
        or joint.shape != (S,)
    ):
        raise ValueError(
            f"TrialData: inconsistent shapes q {q.shape}, joint {joint.shape}, left {left.shape}, right {right.shape}; "
            "expected (S, n), (S,), (S, M, 2), (S, M, 2)"
        )


def trials_to_json(t: TrialData) -> dict:
    """The ``projkin-trials/1`` document of ``t`` (plain Python types, NaN markers as ``None``)."""
    _trials_shapes(t)
    out: dict[str, Any] = {
        "format": FORMAT_TRIALS,
        "image_size": [int(t.image_size[0]), int(t.image_size[1])],
        "n_markers": t.n_markers,
    }
    if t.reference_q is not None:
        out["reference_q"] = [float(v) for v in np.asarray(t.reference_q, dtype=float)]
    if t.joint_types is not None:
        out["joint_types"] = [str(v) for v in t.joint_types]
    names = list(t.camera_names)
    if names != ["left", "right"]:  # files of two cameras named so stay as they were
        out["cameras"] = names
    out["samples"] = [
        {
            "q": [float(v) for v in t.q[s]],
            "joint": int(t.joint[s]) if t.joint[s] >= 0 else None,
            **{cam: _point_list(t.points(cam)[s]) for cam in names},
        }
        for s in range(t.n_samples)
    ]
    # meta is free-form (e.g. the simulator's ground truth): keep what JSON can hold, without
    # letting it shadow a format field.
    for k, v in (t.meta or {}).items():
        if str(k) in out or str(k) in _TRIALS_KEYS:
            continue
        try:
            out[str(k)] = plain(v)
        except TypeError:
            pass
    return out


def save_trials(t: TrialData, path: str | os.PathLike) -> None:
    """Write ``t`` as ``projkin-trials/1`` atomically; refuses data that would not load back."""
    obj = trials_to_json(t)
    trials_from_json(obj, f"{path} (not written)")
    write_atomic(path, dumps(obj))
