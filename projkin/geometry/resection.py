"""Resection: one camera's 3×4 matrix from known points of a projective frame.

A moved, bumped or added camera needs no new trial motions: at any joint reading the model's
markers are known points H(q) M of its projective frame (eq 10), so the camera is fitted to their
images alone — a direct linear transform on normalised coordinates (Hartley & Zisserman, alg.
7.1), then refined on the pixel error through the camera's lens (docs/method.md §10). Points at
two or more configurations that do not all lie in one plane determine the camera; fewer, or a
plane, are refused with a clear message rather than fitted. `projkin.estimation.resection`
re-registers a model's cameras with it, `projkin.control.camera_watch` tracks them during a servo.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from projkin.geometry.camera import Lens
from projkin.geometry.kinematics import markers_at
from projkin.model import ProjectiveModel

MIN_POINTS = 6  # 11 degrees of freedom, two equations per point
MIN_CONFIGURATIONS = 2
MIN_THICKNESS = 1e-3  # smallest/largest spread of the normalised points: below it, one plane
ROBUST_SCALE_PX = 2.0  # soft-L1 scale of the refinement: a wrong detection pulls less than a square
MOVED_RATIO = 1.5  # a moved camera's residual falls at least this much when it is fitted anew
MOVED_SIGMAS = 3.0  # ... and by more than this many times the model's noise
MOVED_MIN_PX = 0.5


def clearly_better(before: float, after: float, noise_px: float) -> bool:
    """Whether a camera fitted anew (RMS ``after``) explains observations clearly better than the
    one it would replace (``before``): by a factor ``MOVED_RATIO`` and by more than
    max(``MOVED_MIN_PX``, ``MOVED_SIGMAS`` × the noise). Else it did not move."""
    return bool(before > MOVED_RATIO * after and before - after > max(MOVED_MIN_PX, MOVED_SIGMAS * noise_px))


@dataclass
class Resection:
    """A camera fitted to known points.

    Attributes:
        P: (3, 4) camera matrix acting on the points' frame (unit Frobenius norm, oriented so the
            points have positive depth).
        rms_px: RMS pixel distance of its predictions (through the lens) to the measured points.
        n_points, n_configurations: observations used and the configurations they came from.
        lam: the division parameter when it was fitted too (a new camera of a model with a lens),
            else None.
    """

    P: np.ndarray
    rms_px: float
    n_points: int
    n_configurations: int
    lam: float | None = None


def _normalise_2d(x: np.ndarray) -> np.ndarray:
    """(3, 3) similarity taking points x (N, 2) to centroid 0, mean distance √2."""
    c = x.mean(0)
    s = np.sqrt(2.0) / max(float(np.linalg.norm(x - c, axis=1).mean()), 1e-12)
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def _normalise_4d(X: np.ndarray) -> tuple[np.ndarray, float]:
    """(4, 4) normalisation of homogeneous points X (N, 4) and their relative thickness.

    The projective frame has no preferred plane at infinity: the points are dehomogenised by
    the frame's last coordinate or by their mean direction (turned orthogonally onto the last
    axis), whichever leaves them thicker, then centred and scaled to mean distance √3
    (Hartley's normalisation). The thickness is the smallest over the largest singular value of
    the centred points: 0 for points in one plane (or on a line) whatever the frame.
    """
    U = X / np.linalg.norm(X, axis=1, keepdims=True)
    U = U * np.where(U @ U[0] < 0, -1.0, 1.0)[:, None]  # one sign for all (a point is ±X)
    c = U.mean(0)
    c /= np.linalg.norm(c)
    # An orthonormal basis with c last: the mean direction becomes (0, 0, 0, 1).
    Q = np.linalg.svd(np.eye(4) - np.outer(c, c))[0][:, :3]
    best: tuple[float, np.ndarray] | None = None
    for B in (np.eye(4), np.c_[Q, c].T):  # rows: three directions, then the one to divide by
        Y = U @ B.T
        with np.errstate(divide="ignore", invalid="ignore"):
            z = Y[:, :3] / Y[:, 3:]
        if not np.isfinite(z).all():
            continue
        mu = z.mean(0)
        d = z - mu
        s = np.sqrt(3.0) / max(float(np.linalg.norm(d, axis=1).mean()), 1e-300)
        S = np.eye(4)
        S[:3, :3] *= s
        S[:3, 3] = -s * mu
        sv = np.linalg.svd(d * s, compute_uv=False)
        thickness = float(sv[-1] / max(sv[0], 1e-300))
        if best is None or thickness > best[0]:
            best = (thickness, S @ B)
    if best is None:
        raise ValueError("the points cannot be normalised (a point at infinity of every chart)")
    return best[1], best[0]


def dlt(X: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(3, 4) camera P with x ≃ P X by the normalised direct linear transform.

    Args:
        X: (N ≥ 6, 4) homogeneous points; x: (N, 2) their (pinhole) images.
    """
    T4, _ = _normalise_4d(X)
    T2 = _normalise_2d(x)
    Xn = X @ T4.T
    xn = np.c_[x, np.ones(len(x))] @ T2.T
    A = np.zeros((2 * len(X), 12))
    u, v, w = xn[:, 0:1], xn[:, 1:2], xn[:, 2:3]
    A[0::2, 4:8] = -w * Xn
    A[0::2, 8:12] = v * Xn
    A[1::2, 0:4] = w * Xn
    A[1::2, 8:12] = -u * Xn
    Pn = np.linalg.svd(A, full_matrices=False)[2][-1].reshape(3, 4)
    P = np.linalg.inv(T2) @ Pn @ T4
    return P / np.linalg.norm(P)


def project(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(..., 2) pinhole images of homogeneous points X (..., 4) by P (3, 4)."""
    m = X @ P.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return m[..., :2] / m[..., 2:]


def _orient(P: np.ndarray, X: np.ndarray, sign: np.ndarray | None) -> np.ndarray:
    """P or −P: the one giving the points the depth signs ``sign`` (N,) (the frame's orientation
    of these points, from another camera), or positive depths when None."""
    depth = X @ P[2]
    want = np.ones(len(X)) if sign is None else sign
    return P if np.sum(np.sign(depth) == want) >= len(X) / 2 else -P


def check_determined(X: np.ndarray, x: np.ndarray, config: np.ndarray, what: str = "camera") -> None:
    """Raise ValueError unless the observations X (N, 4) ↔ x (N, 2) from configurations
    ``config (N,)`` determine a camera: enough points, two configurations, not one plane."""
    n, k = len(X), len(np.unique(config))
    if n < MIN_POINTS:
        raise ValueError(f"{what}: {n} marker observations, need at least {MIN_POINTS} to determine a camera")
    if k < MIN_CONFIGURATIONS:
        raise ValueError(
            f"{what}: markers seen at {k} configuration, need at least {MIN_CONFIGURATIONS} "
            "(the arm somewhere else) to determine a camera"
        )
    _, thickness = _normalise_4d(X)
    if thickness < MIN_THICKNESS:
        raise ValueError(
            f"{what}: the {n} marker points seen (at {k} configurations) lie in one plane "
            f"(thickness {thickness:.1e}); a camera needs points off it: move the arm so the markers "
            "leave that plane (e.g. turn the wrist), and record again"
        )


def resect(
    X: np.ndarray,
    x: np.ndarray,
    config: np.ndarray,
    lens: Lens | None = None,
    *,
    fit_lambda: bool = False,
    sign: np.ndarray | None = None,
    weights: np.ndarray | None = None,
    prior: np.ndarray | None = None,
    prior_px: float = 2.0,
    what: str = "camera",
) -> Resection:
    """Fit a camera to known points of the model's frame and their measured images.

    With a ``prior`` (the camera's last estimate) the fit starts from it and is pulled towards
    it: a change that moves the points' images by ``prior_px`` costs as much as one pixel
    coordinate off by its standard deviation. Directions the points do not determine (a plate
    seen at one configuration fixes only its plane's homography) then stay where they were,
    and the checks of `check_determined` are not needed (at least 4 points are).

    Args:
        X: (N, 4) homogeneous points (the model's markers H(q) M at the sample's joint reading).
        x: (N, 2) measured image points (as the camera sees them: lens included).
        config: (N,) index of the configuration each observation came from.
        lens: the camera's lens (kept fixed), None for a pinhole camera.
        fit_lambda: fit the lens's division parameter too (a new camera; ``lens`` gives its centre
            and scale, λ starts at its value).
        sign: (N,) depth signs the frame gives these points (`_orient`), or None.
        weights: (N,) weight of each observation's pixel residual (1 / its standard deviation;
            default all 1).
        prior, prior_px: (3, 4) the camera's last estimate and how far (px) it may have moved.
        what: the camera's name in error messages.

    Returns:
        the `Resection`.

    Raises:
        ValueError: when the observations cannot determine the camera (`check_determined`).
    """
    X = np.asarray(X, dtype=float)
    x = np.asarray(x, dtype=float)
    config = np.asarray(config)
    if X.ndim != 2 or X.shape[1] != 4 or x.shape != (len(X), 2) or config.shape != (len(X),):
        raise ValueError(f"{what}: expected X (N, 4), x (N, 2), config (N,), got {X.shape}, {x.shape}, {config.shape}")
    if not (np.isfinite(X).all() and np.isfinite(x).all()):
        raise ValueError(f"{what}: the points and their images must be finite (leave lost markers out)")
    if prior is None:
        check_determined(X, x, config, what)
    elif len(X) < 4:
        raise ValueError(f"{what}: {len(X)} marker observations, need at least 4 to update a camera")
    w = np.ones(len(X)) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != (len(X),) or not (np.isfinite(w).all() and (w > 0).all()):
        raise ValueError(f"{what}: weights must be (N,) positive numbers")
    pinhole = lens.undistort(x) if lens is not None else x
    P0 = _orient(dlt(X, pinhole) if prior is None else np.asarray(prior, dtype=float), X, sign)

    # Refine in the normalised coordinates (well-conditioned); the residuals in pixels.
    T4, _ = _normalise_4d(X)
    T2 = _normalise_2d(pinhole)
    Xn = X @ T4.T
    T2i = np.linalg.inv(T2)
    p0 = T2 @ P0 @ np.linalg.inv(T4)
    p0 = p0 / np.linalg.norm(p0)
    fit_lam = bool(fit_lambda and lens is not None)

    def predict(params: np.ndarray) -> np.ndarray:
        Pn = params[:12].reshape(3, 4)
        uv = project(T2i @ Pn, Xn)
        if lens is None:
            return uv
        return Lens(float(params[12]) if fit_lam else lens.lam, lens.centre, lens.scale).distort(uv)

    start = np.r_[p0.ravel(), [lens.lam] if fit_lam and lens is not None else []]
    pull = np.zeros(12)
    if prior is not None:
        # px per unit of each normalised parameter (finite differences at the prior), over prior_px
        base = predict(start)
        for i in range(12):
            step = start.copy()
            step[i] += 1e-6
            pull[i] = np.sqrt(np.nanmean((predict(step) - base) ** 2)) / 1e-6 / max(float(prior_px), 1e-9)

    def residuals(params: np.ndarray) -> np.ndarray:
        d = (predict(params) - x) * w[:, None]
        d = np.where(np.isfinite(d), d, 1e3)  # a point folded away by the lens: a large residual
        gauge = np.linalg.norm(params[:12]) - 1.0  # P is defined up to scale: keep |P| = 1
        return np.r_[d.ravel(), 10.0 * gauge, pull * (params[:12] - start[:12])]

    def jacobian(params: np.ndarray) -> np.ndarray:
        """Analytic: d uv / d Pn through the projection (and the fixed lens), the gauge, the prior."""
        m = Xn @ (T2i @ params[:12].reshape(3, 4)).T  # (N, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            Jp = np.zeros((len(m), 2, 3))
            Jp[:, 0, 0] = Jp[:, 1, 1] = 1.0 / m[:, 2]
            Jp[:, :, 2] = -m[:, :2] / m[:, 2:] ** 2
            J = ((Jp @ T2i)[:, :, :, None] * Xn[:, None, None, :]).reshape(len(m), 2, 12)
            if lens is not None:
                J = lens.distort_jacobian(m[:, :2] / m[:, 2:]) @ J
        J = np.nan_to_num(J * w[:, None, None], nan=0.0, posinf=0.0, neginf=0.0).reshape(-1, 12)
        gauge = 10.0 * params[:12] / np.linalg.norm(params[:12])
        return np.vstack([J, gauge[None], np.diag(pull)])

    fit = least_squares(
        residuals,
        start,
        jac="2-point" if fit_lam else jacobian,
        loss="soft_l1",
        f_scale=ROBUST_SCALE_PX,
        method="trf",
        x_scale="jac",
    )
    P = T2i @ fit.x[:12].reshape(3, 4) @ T4
    P = _orient(P / np.linalg.norm(P), X, sign)
    lam = float(fit.x[12]) if fit_lam else (lens.lam if lens is not None else 0.0)
    uv = project(P, X)
    err = np.linalg.norm((uv if lens is None else Lens(lam, lens.centre, lens.scale).distort(uv)) - x, axis=1)
    rms = float(np.sqrt(np.mean(err**2))) if np.isfinite(err).all() else float("inf")
    return Resection(
        P=P,
        rms_px=rms,
        n_points=len(X),
        n_configurations=len(np.unique(config)),
        lam=lam if fit_lam else None,
    )


def camera_observations(model: ProjectiveModel, q: np.ndarray, x: np.ndarray) -> tuple:
    """The model's marker points at the samples' readings and one camera's images of them.

    Args:
        q: (S, n) joint readings; x: (S, M, 2) one camera's measured points (NaN: lost).

    Returns:
        ``(X (N, 4), x (N, 2), config (N,))``: the finite observations and the configuration of
        each (samples at the same joint reading share one).
    """
    X = markers_at(model.operators, model.markers, q, model.joint_types)  # (S, M, 4)
    seen = np.isfinite(x).all(-1) & np.isfinite(X).all(-1)
    _, same = np.unique(np.round(np.asarray(q, dtype=float), 9), axis=0, return_inverse=True)
    config = np.broadcast_to(np.ravel(same)[:, None], seen.shape)
    return X[seen], x[seen], config[seen]
