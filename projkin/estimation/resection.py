"""Re-registering a model's cameras (`projkin reregister`): a moved, bumped or added camera
resected from the model's markers H(q) M at samples taken anywhere (`projkin.geometry.resection`),
the arm's model kept; and the cameras after the first two of multi-camera trial data."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from projkin.geometry.camera import Lens, camera_lens
from projkin.geometry.resection import (
    MIN_POINTS,
    Resection,
    camera_observations,
    check_determined,
    clearly_better,
    dlt,
    project,
    resect,
)
from projkin.geometry.stereo import triangulate
from projkin.model import ProjectiveModel
from projkin.trials import TrialData

__all__ = [
    "Reregistration",
    "Resection",
    "camera_observations",
    "check_determined",
    "dlt",
    "moved_targets",
    "project",
    "reregister",
    "resect",
    "with_more_cameras",
]

# --------------------------------------------------------------------------------------------
# Re-registering a model's cameras (`projkin reregister`)

OUTLIER_PX = 3.0  # observations this far (and 5 robust σ) off the fitted camera are left out


@dataclass
class Reregistration:
    """What `reregister` found.

    Attributes:
        model: the model with the moved and added cameras fitted anew (the others as they were).
        moved: names of the cameras fitted anew (moved or added), in the model's order.
        residual_px: per camera observed, (RMS before, RMS after) in pixels over the observations
            used; before is None for an added camera, after is before for a camera kept.
        n_points: observations used per camera.
    """

    model: ProjectiveModel
    moved: list[str]
    residual_px: dict[str, tuple[float | None, float]]
    n_points: dict[str, int]


def _rms(P: np.ndarray, lens: Lens | None, X: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(N,) pixel distances of the camera's predictions (through its lens) to x."""
    uv = project(P, X)
    return np.linalg.norm((uv if lens is None else lens.distort(uv)) - x, axis=1)


def _noise_px(model: ProjectiveModel) -> float:
    u = model.uncertainty
    s = float(u.sigma_px) if u is not None else float(model.residual_rms_px)
    return s if np.isfinite(s) else 0.0


def _robust_resect(X, x, config, lens, fit_lambda, what) -> tuple[Resection, np.ndarray]:
    """`resect`, then again without the observations far off the first fit: (fit, kept (N,))."""
    fit = resect(X, x, config, lens, fit_lambda=fit_lambda, what=what)
    used = Lens(fit.lam, lens.centre, lens.scale) if (fit.lam is not None and lens is not None) else lens
    d = _rms(fit.P, used, X, x)
    sigma = 1.4826 * np.median(d) / np.sqrt(2.0)  # d is a 2-D distance: its median is ≈ 1.18 σ
    keep = d <= max(OUTLIER_PX, 5.0 * sigma)
    if keep.all() or keep.sum() < MIN_POINTS:
        return fit, np.ones(len(X), bool)
    return resect(X[keep], x[keep], config[keep], lens, fit_lambda=fit_lambda, what=what), keep


def reregister(model: ProjectiveModel, observations: TrialData) -> Reregistration:
    """Fit anew the cameras that moved (or were added) from observations taken anywhere.

    Every camera the observations name is resected from the model's marker points H(q) M at
    the samples' readings (`resect`; the arm's operators and markers are kept). A camera of the
    model is re-registered when its residual falls clearly with the new fit (`clearly_better`,
    against the model's noise); otherwise it is kept as it was. A camera the model does not have
    is added (its lens's division parameter fitted too when the model has a lens model).

    Args:
        model: the model (its cameras as calibrated).
        observations: samples (``q`` and each camera's points), e.g. `projkin.io.load_observations`.

    Raises:
        ValueError: when the observations do not fit the model (joints, markers) or cannot
            determine a camera they name (`check_determined`).
    """
    obs = observations
    if obs.n_joints != model.n_joints or obs.n_markers != model.n_markers:
        raise ValueError(
            f"the observations have {obs.n_joints} joints and {obs.n_markers} markers, the model "
            f"{model.n_joints} joints and {model.n_markers} markers"
        )
    noise = _noise_px(model)
    cameras = {name: model.camera(name) for name in model.camera_names}
    distortion = None if model.distortion is None else dict(model.distortion)
    moved: list[str] = []
    residual: dict[str, tuple[float | None, float]] = {}
    counts: dict[str, int] = {}
    for name in obs.camera_names:
        X, x, config = camera_observations(model, obs.q, obs.points(name))
        known = name in cameras
        if len(X) == 0:
            if known:
                continue  # not observed: nothing says it moved, it is kept
            raise ValueError(f"camera {name}: no marker seen in any sample; cannot tell where it is")
        if known:
            lens = camera_lens(model, name)
            fit_lambda = False
        else:  # a new camera: the lens of a model with a lens model is fitted too
            lens = None if distortion is None else Lens.for_image(model.image_size)
            fit_lambda = lens is not None
        try:
            fit, keep = _robust_resect(X, x, config, lens, fit_lambda, f"camera {name}")
        except ValueError as e:
            if not known:
                raise
            # Too few or too flat to fit anew: fine for a camera its observations still agree with.
            before = float(np.sqrt(np.mean(_rms(cameras[name], lens, X, x) ** 2)))
            if np.isfinite(before) and before <= max(1.0, 5.0 * noise):
                residual[name], counts[name] = (before, before), len(X)
                continue
            raise ValueError(
                f"{e} (its markers are {before:.1f} px RMS off the model's prediction: it moved)"
            ) from None
        counts[name] = int(keep.sum())
        after = fit.rms_px
        if known:
            before = float(np.sqrt(np.mean(_rms(cameras[name], lens, X[keep], x[keep]) ** 2)))
            if not np.isfinite(before):
                before = float("inf")
            if not clearly_better(before, after, noise):
                residual[name] = (before, before)
                continue
            residual[name] = (before, after)
        else:
            residual[name] = (None, after)
            if fit.lam is not None and lens is not None and distortion is not None:
                distortion[name] = Lens(fit.lam, lens.centre, lens.scale).to_json()
        cameras[name] = fit.P
        moved.append(name)
    names = list(model.camera_names) + [n for n in obs.camera_names if n not in model.camera_names]
    new = dataclasses.replace(
        model,
        P_left=cameras[names[0]],
        P_right=cameras[names[1]],
        camera_names=names,
        more_cameras={n: cameras[n] for n in names[2:]},
        distortion=distortion,
        uncertainty=_moved_uncertainty(model.uncertainty, cameras[names[0]], cameras[names[1]], names[1] in moved),
        warnings=list(model.warnings)
        + [
            f"camera {n} re-registered from {counts[n]} marker observations "
            f"(RMS {_show(residual[n][0])} -> {residual[n][1]:.3f} px)"
            for n in moved
        ],
    )
    order = [n for n in names if n in moved]
    return Reregistration(model=new, moved=order, residual_px=residual, n_points=counts)


def moved_targets(
    old: ProjectiveModel, new: ProjectiveModel, left: np.ndarray, right: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Image targets recorded by ``old``'s first two cameras, as ``new``'s (re-registered) see the goal.

    The goal's marker points are triangulated once from the targets with the old cameras (each
    target undistorted through its camera's lens first), then projected by the new cameras (and
    distorted back): what `projkin.control.camera_watch` does for a tracked camera. A camera the
    re-registration kept keeps its targets as they are; a marker missing in either target stays NaN.

    Args:
        old, new: the model before and after `reregister` (the same frame: the arm's model kept).
        left, right: (M, 2) the targets in the old first and second camera, pixels.

    Returns:
        (left, right): (M, 2) each.
    """
    left, right = np.asarray(left, float), np.asarray(right, float)
    if left.shape != (old.n_markers, 2) or right.shape != left.shape:
        raise ValueError(f"targets: expected two ({old.n_markers}, 2) arrays, got {left.shape} and {right.shape}")
    names = list(old.camera_names[:2])
    lenses = [camera_lens(old, n) for n in names]
    pinhole = [x if lens is None else lens.undistort(x) for x, lens in zip((left, right), lenses, strict=True)]
    both = np.isfinite(pinhole[0]).all(-1) & np.isfinite(pinhole[1]).all(-1)
    goal = np.full((old.n_markers, 4), np.nan)
    if both.any():
        goal[both] = triangulate(old.P_left, old.P_right, pinhole[0][both], pinhole[1][both])
    out = []
    for c, (target, name) in enumerate(zip((left, right), names, strict=True)):
        P_old, P_new = (old.P_left, new.P_left) if c == 0 else (old.P_right, new.P_right)
        if np.array_equal(P_old, P_new):
            out.append(target.copy())
            continue
        uv = np.full_like(target, np.nan)
        uv[both] = project(P_new, goal[both])
        lens = camera_lens(new, name)
        out.append(uv if lens is None else lens.distort(uv))
    return out[0], out[1]


def _show(v: float | None) -> str:
    return "new camera" if v is None else f"{v:.3f}"


def _moved_uncertainty(u, P_first: np.ndarray, P_second: np.ndarray, second_moved: bool):
    """The fit's covariance with the first two cameras replaced: the arm's part is unchanged
    (the cameras moved, not the arm); a re-registered second camera's 7 parameters are
    marginalised out (its new matrix taken as exact, as the fixed first camera's always is)."""
    if u is None:
        return None
    cams = np.stack([P_first, P_second])
    if not second_moved or u.camera_basis is None:
        return dataclasses.replace(u, cameras=cams)
    off = sum(u.dofs) + 3 * u.n_markers
    keep = np.r_[np.arange(off), np.arange(off + 7, u.n_params)]
    return dataclasses.replace(
        u,
        cameras=cams,
        camera_basis=None,
        covariance=u.covariance[np.ix_(keep, keep)],
        prior_information=u.prior_information[np.ix_(keep, keep)],
    )


def with_more_cameras(model: ProjectiveModel, trials: TrialData) -> ProjectiveModel:
    """The model fitted to the first two cameras of ``trials`` with the trials' camera names and
    every camera after the first two resected from the trial samples (the model's markers at
    each sample's reading; its lens's division parameter fitted too when the model has a lens
    model). Those cameras do not take part in the chain's bundle: the arm and the frame are the
    first two cameras' fit, as with two cameras.

    Raises:
        ValueError: when the trials cannot determine a camera (`check_determined`).
    """
    names = list(trials.camera_names)
    distortion = None
    if model.distortion is not None:
        d = dict(model.distortion)
        distortion = {k: v for k, v in d.items() if k not in ("left", "right")}
        distortion[names[0]], distortion[names[1]] = d["left"], d["right"]
    more = {}
    for name in names[2:]:
        X, x, config = camera_observations(model, trials.q, trials.points(name))
        lens = None if distortion is None else Lens.for_image(model.image_size)
        fit, _ = _robust_resect(X, x, config, lens, lens is not None, f"camera {name}")
        more[name] = fit.P
        if distortion is not None and fit.lam is not None and lens is not None:
            distortion[name] = Lens(fit.lam, lens.centre, lens.scale).to_json()
    return dataclasses.replace(model, camera_names=names, more_cameras=more, distortion=distortion)
