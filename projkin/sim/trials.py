"""Simulated trial motions and random configurations (the data a real robot would log)."""

from __future__ import annotations

import numpy as np

from projkin.sim.scene import SimScene
from projkin.trials import TrialData


def trial_angles(
    reference_q, q_lower, q_upper, span=0.6, n_positions: int = 9, joints=None
) -> tuple[np.ndarray, np.ndarray]:
    """Configurations of the trial motions: each joint alone, the others at the reference.

    Joint ``i`` takes ``n_positions`` evenly spread values over
    ``[reference_i - span_i, reference_i + span_i]`` cut to its limits.

    Args:
        reference_q, q_lower, q_upper: (n,) radians.
        span: radians, a number or (n,) per joint.
        joints: indices of the joints to move (default all), in that order.

    Returns:
        ``(q (len(joints) * n_positions, n), joint (len(joints) * n_positions,) int)``.
    """
    ref = np.asarray(reference_q, dtype=float)
    n = ref.shape[0] if ref.ndim == 1 else -1
    lo, hi = np.asarray(q_lower, dtype=float), np.asarray(q_upper, dtype=float)
    if ref.ndim != 1 or lo.shape != (n,) or hi.shape != (n,):
        raise ValueError(f"reference_q, q_lower, q_upper must be (n,) vectors, got {ref.shape}, {lo.shape}, {hi.shape}")
    if np.any(ref < lo) or np.any(ref > hi):
        raise ValueError("reference_q is outside the joint limits")
    span = np.broadcast_to(np.asarray(span, dtype=float), (n,)) if np.ndim(span) == 0 else np.asarray(span, dtype=float)
    if span.shape != (n,) or np.any(~np.isfinite(span)) or np.any(span <= 0):
        raise ValueError(f"span must be a positive number or ({n},) vector, got {span!r}")
    if int(n_positions) != n_positions or n_positions < 2:
        raise ValueError(f"n_positions must be an integer >= 2, got {n_positions!r}")
    joints = np.arange(n) if joints is None else np.asarray(joints)
    if (
        joints.ndim != 1
        or joints.size == 0
        or not np.issubdtype(joints.dtype, np.integer)
        or np.any((joints < 0) | (joints >= n))
        or len(set(joints.tolist())) != joints.size
    ):
        raise ValueError(f"joints must be distinct indices in [0, {n}), got {joints!r}")
    qs, idx = [], []
    for i in joints:
        values = np.linspace(max(ref[i] - span[i], lo[i]), min(ref[i] + span[i], hi[i]), int(n_positions))
        q = np.tile(ref, (values.size, 1))
        q[:, i] = values
        qs.append(q)
        idx.append(np.full(values.size, i, dtype=int))
    return np.concatenate(qs), np.concatenate(idx)


def observe_many(
    scene: SimScene, q, sigma: float = 0.0, rng: np.random.Generator | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Marker images at many configurations ``q (K, n)``: ``(left (K, M, 2), right (K, M, 2))``."""
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != scene.robot.n_joints:
        raise ValueError(f"q must have shape (K, {scene.robot.n_joints}), got {q.shape}")
    if sigma > 0 and rng is None:
        rng = np.random.default_rng()
    obs = [scene.observe(qk, sigma=sigma, rng=rng) for qk in q]
    M = scene.n_markers
    left = np.stack([o[0] for o in obs]) if obs else np.zeros((0, M, 2))
    right = np.stack([o[1] for o in obs]) if obs else np.zeros((0, M, 2))
    return left, right


def make_trials(
    scene: SimScene,
    reference_q=None,
    span=0.6,
    n_positions: int = 9,
    sigma: float = 0.1,
    rng: np.random.Generator | None = None,
    joints=None,
    truth: bool = True,
    stroke: float = 0.1,
) -> TrialData:
    """Simulate the trial motions of a calibration (one joint at a time about a reference).

    Args:
        scene: the simulated robot, plate and rig.
        reference_q: (n,) reference configuration, default the robot's ``q_reference``.
        span: half-range of each trial motion in radians (number or (n,)), cut to the limits.
        stroke: half-range in metres of a prismatic joint's trial motion (when span is a number).
        n_positions: positions per trial motion.
        sigma: image noise in pixels (per coordinate).
        rng: generator for the noise (a fresh one when None and ``sigma > 0``).
        joints: joints to move (default all).
        truth: add the optional ground-truth block ``meta["truth"]`` (see `ground_truth`).

    Returns:
        TrialData with ``q (S, n)``, ``joint (S,)`` (the moving joint), ``left/right (S, M, 2)``
        (NaN for markers not seen), ``reference_q`` and ``meta`` (source, robot, sigma and,
        with ``truth``, the metric ground truth).
    """
    robot = scene.robot
    ref = robot.q_reference if reference_q is None else robot.check_q(reference_q)
    types = robot.joint_types
    if np.ndim(span) == 0:
        span = np.where([t == "prismatic" for t in types], stroke, span)
    q, joint = trial_angles(ref, robot.q_lower, robot.q_upper, span, n_positions, joints)
    left, right = observe_many(scene, q, sigma=sigma, rng=rng)
    meta = {"source": "projkin.sim", "robot": robot.name, "sigma": float(sigma)}
    if truth:
        meta["truth"] = ground_truth(scene)
    w, h = scene.rig.image_size
    return TrialData(
        image_size=(w, h),
        q=q,
        joint=joint,
        left=left,
        right=right,
        reference_q=np.array(ref, dtype=float),
        meta=meta,
        joint_types=list(types),
    )


def ground_truth(scene: SimScene) -> dict:
    """The simulator's metric truth in the layout of ``projkin.metric.truth_summary``.

    Axis angles and common-normal distances of consecutive axes (largest 1), DH rows, both
    intrinsics and the camera poses in the robot-base frame of the axes at q = 0: what
    ``projkin metric`` recovers, for ``projkin report`` to show beside it. Small (~70 numbers).
    """
    from projkin.metric import truth_summary

    points, dirs = scene.robot.joint_axes(np.zeros(scene.robot.n_joints))
    rig = scene.rig
    return truth_summary(points, dirs, rig.K_left, rig.K_right, rig.T_world_left, rig.T_world_right)


def random_configurations(
    scene: SimScene,
    n: int,
    max_offset: float = 0.5,
    rng: np.random.Generator | None = None,
    reference_q=None,
    *,
    margin: float = 0.0,
    max_tries: int | None = None,
) -> np.ndarray:
    """Random configurations with every marker seen in both images (rejection sampling).

    Each joint is drawn uniformly within ``reference ± max_offset``, cut to the joint limits.

    Args:
        n: number of configurations.
        max_offset: radians, a number or (n_joints,).
        rng: random generator (a fresh one when None).
        reference_q: (n_joints,) centre of the draw, default the robot's ``q_reference``.
        margin: pixels every marker must keep from the image border.
        max_tries: draws before giving up (default ``200 * n + 100``).

    Returns:
        (n, n_joints) configurations.

    Raises:
        RuntimeError: when fewer than ``n`` configurations were found in ``max_tries`` draws.
    """
    robot = scene.robot
    if int(n) != n or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    n = int(n)
    ref = robot.q_reference if reference_q is None else robot.check_q(reference_q)
    off = np.asarray(max_offset, dtype=float)
    if off.shape not in ((), ref.shape) or np.any(~np.isfinite(off)) or np.any(off < 0):
        raise ValueError(f"max_offset must be a non-negative number or ({ref.size},) vector, got {max_offset!r}")
    rng = np.random.default_rng() if rng is None else rng
    lo = np.maximum(ref - off, robot.q_lower)
    hi = np.minimum(ref + off, robot.q_upper)
    max_tries = 200 * n + 100 if max_tries is None else int(max_tries)
    found: list[np.ndarray] = []
    tries = 0
    while len(found) < n and tries < max_tries:
        tries += 1
        q = rng.uniform(lo, hi)
        if scene.visible(q, margin=margin).all():
            found.append(q)
    if len(found) < n:
        raise RuntimeError(
            f"random_configurations: found {len(found)} of {n} configurations "
            f"with all markers visible in {max_tries} draws"
        )
    return np.array(found).reshape(n, ref.size)


def held_out_errors(scene: SimScene, model, n: int = 100, max_offset: float = 0.5, seed: int = 123) -> np.ndarray:
    """How well a model predicts configurations it was not fitted on (the held-out test).

    ``n`` random configurations within ``reference ± max_offset`` with every marker in view
    (`random_configurations`, generator seeded with ``seed``: the same set for every model of a
    scene), predicted by the model and compared with the noise-free simulator.

    Args:
        scene: the simulated robot, plate and rig the model's trials came from.
        model: a `projkin.model.ProjectiveModel`.

    Returns:
        (n, 2, M) pixel distances per configuration, camera and marker; NaN where the model
        puts a marker behind a camera.
    """
    from projkin.geometry.kinematics import predict_images

    q = random_configurations(scene, n, max_offset=max_offset, rng=np.random.default_rng(seed))
    truth = np.stack(observe_many(scene, q))  # (2, n, M, 2)
    pred = np.stack(predict_images(model, q))  # as the cameras measure them (lens included)
    return np.linalg.norm(pred - truth, axis=-1).transpose(1, 0, 2)
