"""The lens model: pinhole cameras with one radial division parameter each (docs/method.md §10).

A measured (distorted) point x_d maps to its pinhole point x_u = e + (x_d - e) / (1 + λ ρ²),
ρ = |x_d - e| / R, with the centre of distortion e at the image centre (or where `calibrate`
estimated it, when the data determine it) and R the image's half-diagonal (so λ is O(0.1) for
real lenses; barrel distortion has λ < 0). The inverse (pinhole to measured) is closed form.
Stereo, bundle, prediction and the servo call this module: the model works on pinhole
(undistorted) points inside, and reports predictions as the cameras measure them.

The division parameters are estimated from the epipolar geometry of all stereo correspondences
(`estimate_from_stereo`: λ such that the undistorted points fit one fundamental matrix best) and
refined with the kinematic chain (`refine_with_predictions`: λ such that the chain's pinhole
predictions, distorted, meet the measurements).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import minimize, minimize_scalar

MODEL_NAME = "division"
MAX_ABS_LAMBDA = 1.0


@dataclass
class Lens:
    """One camera's division model: λ, centre e (2,) and radius scale R (pixels)."""

    lam: float
    centre: np.ndarray
    scale: float

    @classmethod
    def for_image(cls, image_size, lam: float = 0.0) -> Lens:
        w, h = image_size
        return cls(float(lam), np.array([(w - 1) / 2.0, (h - 1) / 2.0]), float(np.hypot(w, h) / 2.0))

    def undistort(self, x: np.ndarray) -> np.ndarray:
        """Pinhole points (..., 2) of measured points x (..., 2); NaN stays NaN."""
        d = (np.asarray(x, dtype=float) - self.centre) / self.scale
        rho2 = np.sum(d * d, axis=-1, keepdims=True)
        return self.centre + self.scale * d / (1.0 + self.lam * rho2)

    def distort(self, x: np.ndarray) -> np.ndarray:
        """Measured points (..., 2) of pinhole points x (..., 2) (NaN where none exists: a strong
        pincushion λ > 0 folds the image beyond ρ_u = 1 / (2 √λ))."""
        u = (np.asarray(x, dtype=float) - self.centre) / self.scale
        rho2 = np.sum(u * u, axis=-1, keepdims=True)
        disc = 1.0 - 4.0 * self.lam * rho2
        with np.errstate(invalid="ignore"):
            factor = 2.0 / (1.0 + np.sqrt(disc))
        return self.centre + self.scale * u * factor

    def distort_jacobian(self, x: np.ndarray) -> np.ndarray:
        """(..., 2, 2) derivative of `distort` at pinhole points x (..., 2): carries a pinhole
        prediction's covariance C to the measured image as J C Jᵀ (NaN where `distort` is)."""
        u = (np.asarray(x, dtype=float) - self.centre) / self.scale
        rho2 = np.sum(u * u, axis=-1)[..., None, None]
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.sqrt(1.0 - 4.0 * self.lam * rho2)
            f = 2.0 / (1.0 + s)
            df = 4.0 * self.lam / (s * (1.0 + s) ** 2)  # d f / d ρ²
        return f * np.eye(2) + 2.0 * df * u[..., :, None] * u[..., None, :]

    def distort_line(self, line: np.ndarray, image_size, n: int = 200) -> np.ndarray:
        """(K ≤ n, 2) polyline: the measured image of the pinhole line ``line (3,)`` (a·u + b·v + c = 0
        on pinhole points) inside the image, a curve when λ ≠ 0 (an epipolar line as the camera
        sees it). Empty (0, 2) when the line misses the image."""
        line = np.asarray(line, dtype=float)
        if line.shape != (3,) or not np.isfinite(line).all() or np.hypot(line[0], line[1]) == 0:
            raise ValueError(f"line: expected a finite (3,) line (a, b, c) with (a, b) ≠ 0, got {line}")
        w, h = image_size
        a, b, c = line / np.hypot(line[0], line[1])
        # The pinhole points of the whole image lie within a few half-diagonals of the centre
        # (λ ≥ −1): sample the line over that span, then keep what lands inside the image.
        foot = -c * np.array([a, b])  # the line's point nearest the origin
        t0 = np.dot(self.centre - foot, [-b, a])
        t = t0 + np.linspace(-4.0, 4.0, 8 * n) * self.scale
        pts = self.distort(foot + t[:, None] * np.array([-b, a]))
        inside = (
            np.isfinite(pts).all(-1)
            & (pts[:, 0] >= -0.5)
            & (pts[:, 0] <= w - 0.5)
            & (pts[:, 1] >= -0.5)
            & (pts[:, 1] <= h - 0.5)
        )
        idx = np.flatnonzero(inside)
        if len(idx) < 2:
            return np.zeros((0, 2))
        return pts[np.unique(np.linspace(idx[0], idx[-1], n).round().astype(int))]

    def to_json(self) -> dict:
        return {"lambda": float(self.lam), "centre": [float(v) for v in self.centre], "scale": float(self.scale)}


@dataclass
class LensPair:
    """The lens models of the left and right cameras."""

    left: Lens
    right: Lens

    @classmethod
    def pinhole(cls, image_size) -> LensPair:
        return cls(Lens.for_image(image_size), Lens.for_image(image_size))

    @property
    def lenses(self) -> tuple[Lens, Lens]:
        return self.left, self.right

    def undistort(self, points: np.ndarray) -> np.ndarray:
        """(..., 2, M, 2) measured points (left, right on axis -3) → pinhole points."""
        p = np.asarray(points, dtype=float)
        return np.stack([self.left.undistort(p[..., 0, :, :]), self.right.undistort(p[..., 1, :, :])], axis=-3)

    def distort(self, points: np.ndarray) -> np.ndarray:
        """(..., 2, M, 2) pinhole points → measured points."""
        p = np.asarray(points, dtype=float)
        return np.stack([self.left.distort(p[..., 0, :, :]), self.right.distort(p[..., 1, :, :])], axis=-3)

    def to_json(self) -> dict:
        return {"model": MODEL_NAME, "left": self.left.to_json(), "right": self.right.to_json()}


def _lens_from_json(c: Any, cam: str, image_size) -> Lens:
    if not isinstance(c, dict):
        raise ValueError(f"distortion.{cam}: expected an object with lambda, centre, scale")
    try:
        lam = float(c["lambda"])
        centre = np.asarray(c.get("centre", Lens.for_image(image_size).centre), dtype=float)
        scale = float(c.get("scale", Lens.for_image(image_size).scale))
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"distortion.{cam}: lambda, centre [x, y] and scale must be numbers") from None
    if not (
        np.isfinite(lam)
        and abs(lam) <= MAX_ABS_LAMBDA
        and centre.shape == (2,)
        and np.isfinite(centre).all()
        and np.isfinite(scale)
        and scale > 0
    ):
        raise ValueError(
            f"distortion.{cam}: lambda in [-{MAX_ABS_LAMBDA}, {MAX_ABS_LAMBDA}], a finite "
            "centre and a positive scale expected"
        )
    return Lens(lam, centre, scale)


def lenses_from_json(obj: dict | None, image_size, names=("left", "right")) -> dict[str, Lens] | None:
    """Every camera's `Lens` from a model file's ``distortion`` (None: pinhole cameras), by name;
    ValueError if bad. The first two cameras need an entry; a camera after them without one
    (added to the model later) is a pinhole camera."""
    if obj is None:
        return None
    if not isinstance(obj, dict) or obj.get("model") != MODEL_NAME:
        a, b = names[0], names[1]
        raise ValueError(f'distortion: expected {{"model": "{MODEL_NAME}", "{a}": ..., "{b}": ...}} or null')
    out = {}
    for i, cam in enumerate(names):
        if i >= 2 and cam not in obj:
            out[cam] = Lens.for_image(image_size)
            continue
        out[cam] = _lens_from_json(obj.get(cam), cam, image_size)
    return out


def lens_pair_from_json(obj: dict | None, image_size, names=("left", "right")) -> LensPair | None:
    """A `LensPair` (the first two cameras ``names``) from a model file's ``distortion`` (None:
    pinhole cameras); ValueError if bad."""
    lenses = lenses_from_json(obj, image_size, names)
    return None if lenses is None else LensPair(lenses[names[0]], lenses[names[1]])


def camera_lens(model, name: str) -> Lens | None:
    """The lens of the model's camera ``name`` (None for pinhole cameras)."""
    lenses = lenses_from_json(getattr(model, "distortion", None), model.image_size, _names(model))
    return None if lenses is None else lenses[name]


def _names(model) -> list[str]:
    return list(getattr(model, "camera_names", ("left", "right")))


def lenses_of(model) -> LensPair | None:
    """The model's lens pair (None for pinhole cameras): its first two cameras'."""
    return lens_pair_from_json(getattr(model, "distortion", None), model.image_size, _names(model))


# --------------------------------------------------------------------------------------------
# Estimation


def _normalise(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = x.mean(0)
    s = np.sqrt(2.0) / max(np.linalg.norm(x - c, axis=1).mean(), 1e-12)
    T = np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])
    return np.c_[x, np.ones(len(x))] @ T.T, T


def _sampson(xl: np.ndarray, xr: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Sampson distances (px) of correspondences to the (weighted) 8-point F fitted to them."""
    a, Ta = _normalise(xl)
    b, Tb = _normalise(xr)
    A = np.einsum("ni,nj->nij", b, a).reshape(-1, 9)
    if w is not None:
        A = A * w[:, None]
    F = np.linalg.svd(A, full_matrices=False)[2][-1].reshape(3, 3)
    U, s, Vt = np.linalg.svd(F)
    F = Tb.T @ (U @ np.diag([s[0], s[1], 0.0]) @ Vt) @ Ta
    pl, pr = np.c_[xl, np.ones(len(xl))], np.c_[xr, np.ones(len(xr))]
    Fx, Ftx = pl @ F.T, pr @ F
    num = np.sum(pr * Fx, axis=1)
    den = Fx[:, 0] ** 2 + Fx[:, 1] ** 2 + Ftx[:, 0] ** 2 + Ftx[:, 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-300))


def estimate_from_stereo(
    xl: np.ndarray, xr: np.ndarray, image_size, scale_px: float = 1.0
) -> tuple[LensPair, float, float]:
    """Division parameters of both cameras from stereo correspondences xl, xr (N, 2).

    Minimises the robust (Cauchy, ``scale_px``) cost of the Sampson distances of the undistorted
    points to their best fundamental matrix over (λ_left, λ_right) (a few reweighted 8-point
    solves per evaluation). Returns ``(lenses, cost at λ = 0, cost at the estimate)``.
    """
    xl = np.asarray(xl, dtype=float)
    xr = np.asarray(xr, dtype=float)
    if xl.shape != xr.shape or xl.ndim != 2 or xl.shape[1] != 2 or len(xl) < 12:
        raise ValueError("stereo distortion: need at least 12 correspondences (N, 2) in both images")
    base = LensPair.pinhole(image_size)

    def cost(lams):
        if np.max(np.abs(lams)) > MAX_ABS_LAMBDA:
            return 1e30
        pair = LensPair(
            Lens(lams[0], base.left.centre, base.left.scale), Lens(lams[1], base.right.centre, base.right.scale)
        )
        ul, ur = pair.left.undistort(xl), pair.right.undistort(xr)
        if not (np.isfinite(ul).all() and np.isfinite(ur).all()):
            return 1e30
        w = None
        for _ in range(3):
            d = _sampson(ul, ur, w)
            w = 1.0 / np.sqrt(1.0 + (d / scale_px) ** 2)
        return float(np.sum(np.log1p((d / scale_px) ** 2)))

    c0 = cost(np.zeros(2))
    # A start for the chain's own solve (`projkin.estimation.calibration`), not the final λ: 10⁻³ in λ (a
    # pixel at the corners) and 10⁻³ in the cost are enough, and take half the evaluations.
    best = minimize(
        cost,
        np.zeros(2),
        method="Nelder-Mead",
        options={"xatol": 1e-3, "fatol": 1e-3, "initial_simplex": [[0, 0], [0.05, 0], [0, 0.05]]},
    )
    lams = best.x if best.fun < c0 else np.zeros(2)
    pair = LensPair(
        Lens(float(lams[0]), base.left.centre, base.left.scale),
        Lens(float(lams[1]), base.right.centre, base.right.scale),
    )
    return pair, c0, float(min(best.fun, c0))


def refine_with_predictions(pair: LensPair, predicted: np.ndarray, measured: np.ndarray, used: np.ndarray) -> LensPair:
    """λ of each camera such that the distorted pinhole predictions meet the measurements.

    Args:
        predicted: (..., 2, M, 2) pinhole predictions of the chain; measured: the same shape,
            what the cameras measured; used: (..., 2, M) observations to fit.
    """
    out = []
    for c, lens in enumerate(pair.lenses):
        p = predicted[..., c, :, :][used[..., c, :]]
        m = measured[..., c, :, :][used[..., c, :]]

        def cost(lam, lens=lens, p=p, m=m):
            d = Lens(lam, lens.centre, lens.scale).distort(p) - m
            e = np.sum(d * d, axis=-1)
            return float(np.sum(np.log1p(e))) if np.isfinite(e).all() else 1e30

        r = minimize_scalar(cost, bounds=(lens.lam - 0.2, lens.lam + 0.2), method="bounded", options={"xatol": 1e-7})
        out.append(Lens(float(r.x) if r.fun <= cost(lens.lam) else lens.lam, lens.centre, lens.scale))
    return LensPair(*out)
