"""The servo law's linear algebra (eq 25, docs/method.md §5): the image error, the damped
pseudo-inverse of the motor–image Jacobian, and its noise-weighted variant for the settle."""

from __future__ import annotations

import numpy as np

from projkin.control.image_ik import RIGID_DOF


def damped_pinv(J: np.ndarray, threshold: float = 1e-3, max_rank: int | None = None) -> tuple[np.ndarray, float]:
    """Damped least-squares pseudo-inverse of J (r, n) and its condition number.

    Damping μ² = (1 - (σ_min / ε)²) (ε)² rises smoothly once σ_min falls below ε = threshold·σ_max,
    so the command stays bounded through singularities and equals J⁺ away from them. With
    ``max_rank``, directions beyond the first max_rank are left out (a redundant arm's
    self-motion, which the images do not see: no motion along it for image noise).
    """
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    if s.size == 0 or s[0] <= 0:
        return np.zeros(J.shape[::-1]), float("inf")
    eps = threshold * s[0]
    mu2 = 0.0 if s[-1] >= eps else (1.0 - (s[-1] / eps) ** 2) * eps**2
    inv = s / (s**2 + mu2)
    if max_rank is not None:
        inv[max_rank:] = 0.0
    return (Vt.T * inv) @ U.T, float(s[0] / max(s[-1], 1e-300))


def shrunk_pinv(J: np.ndarray, e: np.ndarray, var: float, J_pinv: np.ndarray) -> np.ndarray:
    """J_pinv (n, r) with each image direction of J (r, n) weighted by how far the error e (r,)
    along it stands above its noise variance var (px²): w = max(0, 1 - var / c²), c = uᵀe.

    Near a singularity a weakly seen direction turns noise-level pixels into long joint motions
    (a 0.18 px mean moved a wrist 0.14 rad); a direction where the mean is no larger than its
    noise is left alone, one where it clearly stands out is corrected in full.
    """
    U, _, _ = np.linalg.svd(J, full_matrices=False)
    k = min(U.shape[1], RIGID_DOF)
    U = U[:, :k]
    c = U.T @ e
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(c * c > 0, np.clip(1.0 - var / (c * c), 0.0, 1.0), 0.0)
    return J_pinv @ (U * w) @ U.T


def image_error(
    left: np.ndarray, right: np.ndarray, target_left: np.ndarray, target_right: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """Error vector of the markers seen in both the measurement and the target.

    Returns:
        e: (2, M, 2) s - s*, NaN rows where unusable.
        used: (2, M) bool.
        rms: RMS Euclidean pixel error over the used marker images.
    """
    s = np.stack([left, right])
    s_star = np.stack([target_left, target_right])
    e = s - s_star
    used = np.isfinite(e).all(-1)
    rms = float(np.sqrt(np.mean(np.sum(e[used] ** 2, axis=-1)))) if used.any() else float("nan")
    return e, used, rms
