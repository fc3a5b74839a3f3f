"""Whether a pair of image targets can be reached: the model's best configuration for them.

A target is a pair of images (left, right) of the markers — and, with more cameras, an image in
any camera after the first two. It can be reached when some joint configuration of the model puts
every marker there (image-space inverse kinematics on ``P H(q) M₀``, docs/method.md §4–5, on
every camera given), within the joint limits, with every target point inside its image. Before
any robot moves, that says whether a hand-set or CAD-computed target is consistent, and how far
off it is. A stereo-inconsistent pair (a point in the right image far from the epipolar line of
its left partner) can never be reached; its epipolar distance tells which marker is wrong.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from projkin.control.image_ik import expected_ik_error_px, solve_image_ik_multistart
from projkin.geometry.camera import camera_lens, lenses_of
from projkin.geometry.kinematics import camera_constants, predict_all_images, predict_images
from projkin.geometry.stereo import fundamental_from_cameras, sampson_distances
from projkin.model import ProjectiveModel


def epipolar_distances(model: ProjectiveModel, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(M,) first-order distance in pixels of each stereo pair to the model's epipolar geometry
    (NaN where a point is missing). A consistent target has them at the noise level. The points
    are measured images: with a lens model (docs/method.md §10) they are undistorted first."""
    left, right = _pinhole(model, left, right)
    F = fundamental_from_cameras(model.P_left, model.P_right)
    F = F / np.linalg.norm(F)
    both = np.isfinite(left).all(-1) & np.isfinite(right).all(-1)
    out = np.full(left.shape[0], np.nan)
    if both.any():
        out[both] = np.abs(sampson_distances(F, left[both], right[both]))
    return out


@dataclass
class TargetCheck:
    """The answer of `check_target`.

    Attributes:
        reachable: the best configuration reproduces the target within ``accept_px``, within the
            joint limits, and every target point lies inside its image.
        error_px: RMS image error (px) of the best configuration found, over every camera given.
        q: (n,) that configuration.
        inside_images: every given target point lies inside its image.
        within_limits: q lies within the joint limits (True when none are given).
        epipolar_px: (M,) distance of each marker's pair to the model's epipolar geometry (the
            first two cameras).
        marker_error_px: (C, M) image error of each marker at q in each camera of ``cameras``
            (NaN where no target).
        reasons: why not reachable, in words (empty when reachable).
        cameras: the cameras checked (names): the first two, then those with a target entry.
    """

    reachable: bool
    error_px: float
    q: np.ndarray
    inside_images: bool
    within_limits: bool
    epipolar_px: np.ndarray
    marker_error_px: np.ndarray
    accept_px: float
    reasons: list[str] = field(default_factory=list)
    cameras: list[str] = field(default_factory=lambda: ["left", "right"])

    def to_json(self) -> dict:
        """The ``projkin check-target`` answer (interface keys first, then the details)."""

        def nums(a):
            return [None if not np.isfinite(v) else round(float(v), 4) for v in np.ravel(a)]

        return {
            "reachable": self.reachable,
            "error_px": round(float(self.error_px), 4),
            "q": [round(float(v), 6) for v in self.q],
            "inside_images": self.inside_images,
            "within_limits": self.within_limits,
            "accept_px": self.accept_px,
            "epipolar_px": nums(self.epipolar_px),
            "marker_error_px": {name: nums(self.marker_error_px[c]) for c, name in enumerate(self.cameras)},
            "reasons": self.reasons,
        }


def inside_image(points: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """(M,) bool: finite point (M, 2) within [-0.5, w - 0.5] × [-0.5, h - 0.5] (pixel centres at
    integers). Missing points count as inside (they ask for nothing)."""
    w, h = image_size
    p = np.asarray(points, dtype=float)
    ok = (p[:, 0] >= -0.5) & (p[:, 0] <= w - 0.5) & (p[:, 1] >= -0.5) & (p[:, 1] <= h - 0.5)
    return ~np.isfinite(p).all(-1) | ok


def check_target(
    model: ProjectiveModel,
    target_left: np.ndarray,
    target_right: np.ndarray,
    *,
    q_start: np.ndarray | None = None,
    q_lower: np.ndarray | None = None,
    q_upper: np.ndarray | None = None,
    accept_px: float | None = None,
    rng: np.random.Generator | None = None,
    more: dict[str, np.ndarray] | None = None,
) -> TargetCheck:
    """The model's best configuration for an image target, and whether it reaches it.

    Args:
        model: the fitted projective model.
        target_left, target_right: (M, 2) target pixels of the model's first two cameras, NaN
            for markers without a target.
        more: (M, 2) targets of cameras after the first two, by name (docs/interface.md, "More
            than two cameras"): each adds its images to the IK, the error and the inside test;
            a camera without one is not checked (the first two alone give the answer of two).
        q_start: (n,) where the search starts (default the model's reference configuration,
            else zeros); random restarts explore around it.
        q_lower, q_upper: optional (n,) joint limits.
        accept_px: largest RMS image error that counts as reached (default: 1 px or 3× the
            model's residual, whichever is larger).
        rng: generator of the random restarts (default seeded: the answer is repeatable).

    Raises:
        ValueError: on shapes that do not match the model, a camera the model has not (or one
            of the first two) in ``more``, or fewer than 3 markers with a target in both of the
            first two images.
    """
    n, M = model.n_joints, model.n_markers
    tl, tr = np.asarray(target_left, float), np.asarray(target_right, float)
    names = list(model.camera_names)
    more = {} if more is None else dict(more)
    for name in more:
        if name not in names[2:]:
            raise ValueError(f"target {name}: not a camera after the first two of the model ({', '.join(names)})")
    extra = [c for c in names[2:] if c in more]  # in the model's order
    checked = names[:2] + extra
    tm = [np.asarray(more[c], float) for c in extra]
    given = [("target_left", tl), ("target_right", tr)] + [(f"target {c}", t) for c, t in zip(extra, tm, strict=True)]
    for name, t in given:
        if t.shape != (M, 2):
            raise ValueError(f"{name}: expected shape ({M}, 2), got {t.shape}")
        if np.isinf(t).any():
            raise ValueError(f"{name}: contains inf")
    both = np.isfinite(tl).all(-1) & np.isfinite(tr).all(-1)
    if both.sum() < 3:
        raise ValueError(f"target: only {int(both.sum())} markers have a target in both images, need at least 3")
    if q_start is None:
        q_start = model.reference_q if model.reference_q is not None else np.zeros(n)
    q_start = np.asarray(q_start, float)
    if q_start.shape != (n,) or not np.isfinite(q_start).all():
        raise ValueError(f"q_start: expected {n} finite numbers, got shape {q_start.shape}")
    if accept_px is None:
        res = model.residual_rms_px if np.isfinite(model.residual_rms_px) else 0.0
        accept_px = max(1.0, 3.0 * float(res))
    if not (np.isfinite(accept_px) and accept_px > 0):
        raise ValueError(f"accept_px: must be a positive number, got {accept_px!r}")
    s_goal = np.stack([tl, tr] + tm)
    used = np.isfinite(s_goal).all(-1)
    # The image IK works on pinhole points (the model's chain); errors are reported in the
    # measured images, as the targets were given.
    pinhole = list(_pinhole(model, tl, tr))
    for c, t in zip(extra, tm, strict=True):
        lens = camera_lens(model, c)
        pinhole.append(t if lens is None else lens.undistort(t))
    ik = solve_image_ik_multistart(
        model,
        np.stack(pinhole),
        q_start,
        used,
        accept_px=accept_px,
        explore=True,
        rng=np.random.default_rng(0) if rng is None else rng,
        expected_px=expected_ik_error_px(model, used),  # a look-alike above it: a wider search
        constants=None if not extra else camera_constants(model, np.stack([model.camera(c) for c in checked])),
    )
    if extra:
        images = predict_all_images(model, ik.q[None])
        pred = np.stack([images[c][0] for c in checked])
    else:
        pred = np.stack(predict_images(model, ik.q[None]))[:, 0]
    marker_err = np.where(used, np.linalg.norm(pred - s_goal, axis=-1), np.nan)
    outside = [c for c, t in zip(checked, s_goal, strict=True) if not inside_image(t, model.image_size).all()]
    inside = not outside
    within = True
    if q_lower is not None or q_upper is not None:
        lo = np.full(n, -np.inf) if q_lower is None else np.asarray(q_lower, float)
        hi = np.full(n, np.inf) if q_upper is None else np.asarray(q_upper, float)
        within = bool(np.all(ik.q >= lo - 1e-9) and np.all(ik.q <= hi + 1e-9))
    epi = epipolar_distances(model, tl, tr)
    reasons = []
    if not inside:
        beyond = [c for c in outside if c in extra]  # named when a camera after the first two
        reasons.append("a target point lies outside an image" + (f" (camera {', '.join(beyond)})" if beyond else ""))
    if not within:
        reasons.append("the configuration found is outside the joint limits")
    if not (np.isfinite(ik.error_px) and ik.error_px <= accept_px):
        per_marker = np.where(np.isfinite(marker_err), marker_err, -np.inf).max(axis=0)
        worst = int(np.argmax(per_marker)) if np.isfinite(per_marker).any() else -1
        why = f"no configuration reproduces the target: best {ik.error_px:.2f} px RMS (accepting {accept_px:.2f})"
        if worst >= 0:
            why += f", marker {worst} worst ({np.nanmax(marker_err[:, worst]):.1f} px)"
        if np.nanmax(epi) > max(2.0, accept_px):
            bad = int(np.nanargmax(epi))
            why += f"; marker {bad}'s pair is {epi[bad]:.1f} px off the epipolar geometry"
        reasons.append(why)
    return TargetCheck(
        not reasons,
        float(ik.error_px),
        ik.q,
        inside,
        within,
        epi,
        marker_err,
        float(accept_px),
        reasons,
        checked,
    )


@dataclass
class SnappedTarget:
    """The answer of `snap_target`: hand-picked points moved onto the model.

    Attributes:
        left, right: (M, 2) the snapped target: the model's images at ``check.q`` (every marker,
            also those that were not picked).
        moved_px: (2, M) how far each picked point moved (NaN where none was picked).
        check: the `check_target` answer for the picked points.
    """

    left: np.ndarray
    right: np.ndarray
    moved_px: np.ndarray
    check: TargetCheck


def snap_target(
    model: ProjectiveModel, picked_left: np.ndarray, picked_right: np.ndarray, **check_kwargs
) -> SnappedTarget:
    """The nearest stereo-consistent target to points picked by hand: the model's images at the
    configuration that reproduces the picks best (`check_target`, same arguments). Every pair
    of the answer lies on the model's epipolar geometry, and the arm can reach it (within the
    limits given) when ``check.reachable`` is True.

    Raises:
        ValueError: as `check_target` (shapes, fewer than 3 markers picked in both images).
    """
    check = check_target(model, picked_left, picked_right, **check_kwargs)
    left, right = predict_images(model, check.q[None])  # as the cameras measure them
    snapped = np.stack([left[0], right[0]])
    picked = np.stack([np.asarray(picked_left, float), np.asarray(picked_right, float)])
    moved = np.linalg.norm(snapped - picked, axis=-1)  # NaN where nothing was picked
    return SnappedTarget(snapped[0], snapped[1], moved, check)


def epipolar_lines_in_right(model: ProjectiveModel, left: np.ndarray) -> np.ndarray:
    """(M, 3) the line ``a u + b v + c = 0`` (with a² + b² = 1) in the right image on which the
    partner of each left point ``left (M, 2)`` must lie, from the model's cameras; NaN rows
    where a left point is missing. The guide for picking a target's right image by hand. With a
    lens model the guide is that of the undistorted points: a straight line near the measured
    curve (`projkin.geometry.camera.Lens.distort_line` draws the curve)."""
    F = fundamental_from_cameras(model.P_left, model.P_right)
    x = np.asarray(left, float)
    lenses = lenses_of(model)
    if lenses is not None:
        x = lenses.left.undistort(x)
    lines = np.c_[x, np.ones(len(x))] @ F.T
    return lines / np.maximum(np.hypot(lines[:, :1], lines[:, 1:2]), 1e-300)


def _pinhole(model: ProjectiveModel, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Measured points (M, 2) of both cameras as pinhole points of the model's lens model."""
    lenses = lenses_of(model)
    left, right = np.asarray(left, float), np.asarray(right, float)
    if lenses is None:
        return left, right
    return lenses.left.undistort(left), lenses.right.undistort(right)


def parse_target(obj, name: str, n_markers: int, cameras=("left", "right")) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2), (M, 2) target images, NaN for ``null``, from the decoded JSON of a target file
    ``{"left": [[u, v] | null, ...], "right": [...]}`` (docs/interface.md; the entries of the
    first two ``cameras``, by name).

    Raises:
        ValueError: naming the file ``name`` and the field, for anything else, or fewer than
            3 markers with a target in both images.
    """
    from projkin import io as pio
    from projkin.io.checks import Where, show

    w = Where(name)
    if not isinstance(obj, dict):
        a, b = cameras[0], cameras[1]
        raise ValueError(f'{name}: expected a JSON object {{"{a}": [...], "{b}": [...]}}, got {show(obj)}')
    out = []
    for cam in cameras[:2]:
        if cam not in obj:
            raise w.key(cam).error(f"missing (expected {n_markers} target points [u, v] or null)")
        out.append(pio.parse_points(obj[cam], w.key(cam), n_markers))
    both = int((np.isfinite(out[0]).all(-1) & np.isfinite(out[1]).all(-1)).sum())
    if both < pio.MIN_MARKERS:
        raise ValueError(f"{name}: only {both} markers have a target in both images, need at least {pio.MIN_MARKERS}")
    return out[0], out[1]


def target_to_json(left: np.ndarray, right: np.ndarray) -> dict:
    """The target file's content ``{"left": [[u, v] | null, ...], "right": [...]}``."""

    def points(p):
        return [
            None if not np.isfinite(x).all() else [round(float(x[0]), 4), round(float(x[1]), 4)]
            for x in np.asarray(p, float)
        ]

    return {"left": points(left), "right": points(right)}


def outside_images(points: np.ndarray, image_size, margin: float = 0.0) -> np.ndarray:
    """(2, M) bool: finite points (2, M, 2) outside their (width, height) image (pixel centres
    from (0, 0) to (w - 1, h - 1), half a pixel of border allowed), or within margin px of it."""
    w, h = image_size
    p = np.asarray(points, dtype=float)
    lo = margin - 0.5
    with np.errstate(invalid="ignore"):
        out = (p[..., 0] < lo) | (p[..., 0] > w - 1 - lo) | (p[..., 1] < lo) | (p[..., 1] > h - 1 - lo)
    return out & np.isfinite(p).all(-1)


def target_refusal(targets: np.ndarray, image_size, min_markers: int = 3, margin: float = 0.0) -> str | None:
    """Why the cameras cannot see an image target, in words; None when they can.

    The servo's own check (`Servo` refuses such targets): every target point inside its image
    (`outside_images`, ``margin`` px from the border) and ``min_markers`` targets in each image.

    Args:
        targets: (2, M, 2) target pixels in the left and right images, NaN for no target.
        image_size: (width, height).
        min_markers: targets needed in each image.
        margin: points closer than this (px) to an image border count as outside.
    """
    targets = np.asarray(targets, dtype=float)
    if targets.ndim != 3 or targets.shape[0] != 2 or targets.shape[2] != 2:
        raise ValueError(f"targets: expected shape (2, M, 2), got {targets.shape}")
    out = outside_images(targets, image_size, margin)
    if out.any():
        c, m = (int(v[0]) for v in np.nonzero(out))
        p = targets[c, m]
        w, h = image_size
        where = f"the {w}x{h} image" + (f" (or within {margin:g} px of its border)" if margin > 0 else "")
        return (
            f"target_{('left', 'right')[c]}: marker {m} at ({p[0]:.1f}, {p[1]:.1f}) is outside {where}: "
            f"that camera cannot see it ({int(out.sum())} target point(s) outside)"
        )
    n_tl, n_tr = (int(np.isfinite(t).all(-1).sum()) for t in targets)
    if min(n_tl, n_tr) < min_markers:
        return (
            f"targets: {n_tl} left and {n_tr} right marker targets; the servo needs at least "
            f"{min_markers} in each image"
        )
    return None
