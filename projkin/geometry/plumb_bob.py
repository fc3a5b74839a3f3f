"""OpenCV's ``plumb_bob`` lens (k1, k2, p1, p2, k3) fitted to the model's division lens.

The model's lens (`projkin.geometry.camera.Lens`, docs/method.md §10) maps a measured point to
its pinhole point; OpenCV and ROS tools expect the opposite direction in normalised coordinates
``n = K⁻¹ x``: ``n_d = n (1 + k1 r² + k2 r⁴ + k3 r⁶) + [2 p1 x y + p2 (r² + 2x²), p1 (r² + 2y²) + 2 p2 x y]``.
Given K, that is linear in the five coefficients: a least-squares fit over measured points of
the region the markers covered (outside it neither lens was observed, and the two families part
ways). Pure numpy; shapes in the docstrings.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from projkin.geometry.camera import Lens

GRID = 25  # points per side of the grid over the covered region
BEYOND = 1.25  # warn when the image's farthest corner is this many times the covered radius


@dataclass
class PlumbBob:
    """A fitted plumb_bob lens.

    Attributes:
        coefficients: (5,) k1, k2, p1, p2, k3 (OpenCV's order).
        rms_px: RMS pixel difference from the division lens over the covered region.
        corner_px: largest pixel difference at the image's corners (an extrapolation).
        covered_radius_px, image_radius_px: the covered region's and the image's farthest
            distance from the principal point.
    """

    coefficients: np.ndarray
    rms_px: float
    corner_px: float
    covered_radius_px: float
    image_radius_px: float
    exact: bool = False

    @property
    def beyond(self) -> bool:
        """Whether the image reaches well beyond the covered region (the fit extrapolates there)."""
        return not self.exact and self.image_radius_px > BEYOND * self.covered_radius_px


def plumb_bob_distort(n: np.ndarray, k: np.ndarray) -> np.ndarray:
    """(N, 2) distorted normalised points of pinhole normalised points n (N, 2)."""
    x, y = n[:, 0], n[:, 1]
    r2 = x * x + y * y
    radial = 1 + k[0] * r2 + k[1] * r2**2 + k[4] * r2**3
    return np.c_[
        x * radial + 2 * k[2] * x * y + k[3] * (r2 + 2 * x * x),
        y * radial + k[2] * (r2 + 2 * y * y) + 2 * k[3] * x * y,
    ]


def _normalised(K: np.ndarray, x: np.ndarray) -> np.ndarray:
    h = np.c_[x, np.ones(len(x))] @ np.linalg.inv(K).T
    return h[:, :2] / h[:, 2:]


def _pixels(K: np.ndarray, n: np.ndarray) -> np.ndarray:
    return n @ K[:2, :2].T + K[:2, 2]


def fit_plumb_bob(lens: Lens | None, K: np.ndarray, covered: np.ndarray, image_size) -> PlumbBob:
    """k1, k2, p1, p2, k3 for the division ``lens`` (None: pinhole) with intrinsics K (3, 3),
    fitted over the bounding box of the measured points ``covered (N, 2)`` (NaN rows ignored)."""
    K = np.asarray(K, dtype=float)
    pts = np.asarray(covered, dtype=float).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) < 3:
        raise ValueError("fit_plumb_bob: fewer than 3 covered image points")
    w, h = image_size
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    pp = K[:2, 2]
    lo, hi = pts.min(0), pts.max(0)
    g = np.stack(np.meshgrid(np.linspace(lo[0], hi[0], GRID), np.linspace(lo[1], hi[1], GRID)), -1).reshape(-1, 2)
    box = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [lo[0], hi[1]], [hi[0], hi[1]]])
    covered_r = float(np.linalg.norm(box - pp, axis=1).max())
    image_r = float(np.linalg.norm(corners - pp, axis=1).max())
    if lens is None or lens.lam == 0.0:
        return PlumbBob(np.zeros(5), 0.0, 0.0, covered_r, image_r, exact=True)
    x_d = np.r_[g, pts]
    n_u = _normalised(K, lens.undistort(x_d))
    n_d = _normalised(K, x_d)
    x, y = n_u[:, 0], n_u[:, 1]
    r2 = x * x + y * y
    # Columns k1, k2, p1, p2, k3; rows x then y (scaled by the focal lengths: pixel residuals).
    Ax = np.c_[x * r2, x * r2**2, 2 * x * y, r2 + 2 * x * x, x * r2**3] * K[0, 0]
    Ay = np.c_[y * r2, y * r2**2, r2 + 2 * y * y, 2 * x * y, y * r2**3] * K[1, 1]
    A = np.r_[Ax, Ay]
    b = np.r_[(n_d[:, 0] - x) * K[0, 0], (n_d[:, 1] - y) * K[1, 1]]
    k = np.linalg.lstsq(A, b, rcond=None)[0]
    rms = float(np.sqrt(np.mean(np.sum((_pixels(K, plumb_bob_distort(n_u, k)) - x_d) ** 2, axis=1))))
    c_u = _normalised(K, lens.undistort(corners))
    corner = np.linalg.norm(_pixels(K, plumb_bob_distort(c_u, k)) - corners, axis=1)
    return PlumbBob(k, rms, float(np.nanmax(corner)) if np.isfinite(corner).any() else float("inf"), covered_r, image_r)
