"""Projective translations: 4×4 operators conjugate to a slide along a direction (docs/method.md §9).

A prismatic joint sliding along the unit direction t has, in a Euclidean frame, the generator
T̂ = [[0, t], [0, 0]] (rank 1, T̂² = 0), so T(d) = exp(d T̂) = I + d T̂ exactly. Seen through the
projective-to-metric homography of the rig, its operator Ĥ = a bᵀ is rank 1 and nilpotent
(bᵀ a = 0): ``a`` is the slide's point at infinity and ``b`` the plane at infinity itself. A marker
moves on a straight line, linearly in the reading d: M(d) = M + d a (bᵀ M).

This module mirrors `rotations`: the exponential, a 6-dof local chart (conjugation
S Ĥ₀ S⁻¹, the same mechanism as the rotations' chart), the projection of an approximate matrix
onto the manifold, linear initialisers from all positions of one trial motion (from the
triangulated points and straight from the images), and a robust line test of each marker's images.
"""

from __future__ import annotations

import itertools

import numpy as np

from projkin.geometry.checks import check_motion
from projkin.geometry.rotations import (
    check_operator,
    image_rows,
    null_vectors,
    pair_normal_equations,
    solve_normal,
    solve_operator,
)

CHART_DOF = 6  # a, b up to the scale they share, bᵀ a = 0: 4 + 4 - 1 - 1


def expm_operator(H_hat: np.ndarray, d: np.ndarray | float) -> np.ndarray:
    """exp(dĤ) = I + d Ĥ, exact for a projective translation (Ĥ² = 0).

    Args:
        H_hat: (4, 4) operator, or (..., 4, 4) broadcast against d.
        d: scalar or (...) readings in metres (any consistent length unit).

    Returns:
        (..., 4, 4) homographies.
    """
    H_hat = check_operator(H_hat)
    d = np.asarray(d, dtype=float)
    return np.eye(4) + d[..., None, None] * H_hat


def from_direction(direction: np.ndarray) -> np.ndarray:
    """Metric generator T̂ = [[0, t], [0, 0]] (4, 4) of a slide along direction (3,) (unit rate)."""
    t = np.asarray(direction, dtype=float)
    if t.shape != (3,):
        raise ValueError(f"direction: expected shape (3,), got {t.shape}")
    n = np.linalg.norm(t)
    if n < 1e-12:
        raise ValueError("direction must be non-zero")
    T = np.zeros((4, 4))
    T[:3, 3] = t / n
    return T


def factors(H_hat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(a, b) with Ĥ ≈ a bᵀ, ‖b‖ = 1: the slide's point at infinity and the plane at infinity."""
    H_hat = check_operator(H_hat)
    U, s, Vt = np.linalg.svd(H_hat)
    return U[:, 0] * s[0], Vt[0]


def manifold_error(H_hat: np.ndarray) -> float:
    """‖Ĥ²‖ / ‖Ĥ‖² plus the relative rank-1 defect: zero exactly for a projective translation."""
    H_hat = check_operator(H_hat)
    s = np.linalg.svd(H_hat, compute_uv=False)
    n = max(s[0], 1e-300)
    return float(np.linalg.norm(H_hat @ H_hat) / n**2 + s[1] / n)


def is_projective_translation(H_hat: np.ndarray, tol: float = 1e-8) -> bool:
    """True if Ĥ is non-zero, rank 1 and Ĥ² = 0 to tolerance."""
    H_hat = check_operator(H_hat)
    return bool(np.linalg.norm(H_hat) > 0 and manifold_error(H_hat) < tol)


def project_to_manifold(A: np.ndarray) -> np.ndarray:
    """Nearest rank-1 nilpotent a bᵀ (bᵀ a = 0) to an approximate operator A (4, 4).

    Alternates the best rank-1 factorisation with the constraint: a is made orthogonal to b
    (the least change of a bᵀ in Frobenius norm for fixed b), then b refitted for that a.
    """
    A = check_operator(A, "A")
    a, b = factors(A)
    if np.linalg.norm(a) < 1e-300:
        raise ValueError("operator is zero: not a translation")
    for _ in range(20):
        a = a - (a @ b) * b  # ‖b‖ = 1
        na = a @ a
        if na < 1e-300:
            raise ValueError("operator is degenerate: its direction lies on its own kernel plane")
        b_new = A.T @ a / na
        b_new = b_new - (b_new @ a) * a / na
        s = np.linalg.norm(b_new)
        a, b_new = a * s, b_new / s
        if np.linalg.norm(b_new - b) < 1e-12:
            b = b_new
            break
        b = b_new
    a = a - (a @ b) * b
    return np.outer(a, b)


def chart_basis(H_hat0: np.ndarray) -> np.ndarray:
    """(6, 4, 4) basis E_k of a complement of the centraliser of Ĥ₀ (conjugation chart).

    Ĥ(δ) = S Ĥ₀ S⁻¹ with S = I + Σ δ_k E_k stays exactly rank 1 and nilpotent; the chart's
    derivatives are those of `rotations.chart_derivatives` (any conjugation chart).
    """
    H0 = check_operator(H_hat0, "H_hat0")
    L = np.kron(np.eye(4), H0.T) - np.kron(H0, np.eye(4))
    return np.linalg.svd(L)[2][:CHART_DOF].reshape(CHART_DOF, 4, 4)


def _check_motion(points: np.ndarray, readings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return check_motion(points, readings, "readings", 2, "slide's trial motion", 12)


def operator_candidates(points: np.ndarray, readings: np.ndarray) -> list[np.ndarray]:
    """Linear estimates of one slide's operator from all positions of its trial motion.

    For every pair of positions (k, l) with Δ = d_l - d_k, M_l ≃ (I + Δ Ĥ) M_k is linear in Ĥ
    through the cross-product constraints M_l ∧ (M_k + Δ Ĥ M_k) = 0; the least-squares Ĥ (all
    pairs, then only the wide ones) is projected onto the manifold.

    Args:
        points: (K, M, 4) homogeneous marker points (NaN rows = missing), best conditioned.
        readings: (K,) joint readings of the positions.

    Returns:
        list of (4, 4) projective translations.
    """
    points, readings = _check_motion(points, readings)
    span = np.ptp(readings)
    out = []
    for min_delta in (0.0, 0.4 * span):
        thresh = max(min_delta, 1e-12)
        try:
            pairs, G, r = pair_normal_equations(
                points, lambda k, l, thresh=thresh: np.abs(readings[l] - readings[k]) > thresh
            )
            d = readings[pairs[:, 1]] - readings[pairs[:, 0]]
            sol = solve_normal(np.einsum("p,pij->ij", d * d, G), d @ r)
            out.append(project_to_manifold(sol.reshape(4, 4)))
        except (ValueError, np.linalg.LinAlgError):
            continue
    if not out:
        raise ValueError("trial motion: the linear initialisation of the slide is degenerate")
    return out


def generator_from_metric_motion(points: np.ndarray, readings: np.ndarray) -> np.ndarray:
    """Metric generator (4, 4) of one slide seen in a frame known up to a similarity.

    In such a frame every marker moves by the same vector t per unit reading, X_k = X + d_k t
    (3 unknowns against the 6 of a projective translation): t is the pooled least-squares slope
    of every marker's points against the readings.

    Args:
        points: (K, M, 3) marker points in the frame (NaN rows = unseen).
        readings: (K,) joint readings.

    Returns:
        (4, 4) generator [[0, t], [0, 0]] (t in the frame's units per unit reading).
    """
    points = np.asarray(points, dtype=float)
    d = np.asarray(readings, dtype=float)
    if points.ndim != 3 or points.shape[2] != 3 or d.shape != points.shape[:1]:
        raise ValueError(f"points (K, M, 3) and readings (K,) expected, got {points.shape}, {d.shape}")
    seen = np.isfinite(points).all(-1)  # (K, M)
    w = seen.astype(float)
    n = np.maximum(w.sum(0), 1.0)
    d_mean = (w * d[:, None]).sum(0) / n  # (M,)
    X_mean = np.nansum(np.where(seen[..., None], points, 0.0), axis=0) / n[:, None]
    dd = np.where(seen, d[:, None] - d_mean, 0.0)  # (K, M)
    den = float(np.sum(dd**2))
    if den < 1e-18:
        raise ValueError("trial motion: the readings do not vary")
    t = np.einsum("km,kmi->i", dd, np.where(seen[..., None], points - X_mean, 0.0)) / den
    T = np.zeros((4, 4))
    T[:3, 3] = t
    return T


def marker_trajectories(images: np.ndarray, readings: np.ndarray, cameras: np.ndarray) -> np.ndarray:
    """Per-marker line vectors (a, c) of one slide's trial motion, linearly from the images.

    A marker moved by a slide follows M(d) = a + d c with a = M(0), c = Ĥ a, so
    m_k ≃ P (a + d_k c) in each camera: linear in (a, c) through [m_k]× P (…) = 0, solved in
    normalised image coordinates.

    Args:
        images: (K, C, M, 2) pixels (NaN where missing); readings: (K,); cameras: (C, 3, 4).

    Returns:
        (M, 2, 4): rows a, c of each marker (unit norm overall), NaN for markers seen in fewer
        than 4 images.
    """
    rows, seen = image_rows(images, cameras)
    M = seen.shape[2]
    A = np.concatenate([rows, readings[:, None, None, None, None] * rows], axis=-1)  # (K, C, M, 2, 8)
    out = np.full((M, 2, 4), np.nan)
    enough = seen.sum(axis=(0, 1)) >= 4
    if enough.any():
        A = A[:, :, enough].transpose(2, 0, 1, 3, 4).reshape(int(enough.sum()), -1, 8)
        out[enough] = null_vectors(A).reshape(-1, 2, 4)
    return out


def operator_from_images(
    images: np.ndarray, readings: np.ndarray, cameras: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Linear estimate of a slide's operator straight from its trial motion's images.

    From each marker's line vectors (a, c) (`marker_trajectories`), Ĥ a = c and Ĥ c = 0 (Ĥ² = 0)
    are linear in Ĥ; the least-squares Ĥ is projected onto the manifold.

    Args:
        images: (K, C, M, 2) pixels; readings: (K,) relative to the reference; cameras: (C, 3, 4).

    Returns:
        H_hat: (4, 4); markers: (M, 4) estimates of the markers at reading 0 (NaN if unseen).
    """
    traj = marker_trajectories(images, readings, cameras)
    ok = np.isfinite(traj).all(axis=(1, 2))
    if not ok.any():
        raise ValueError("trial motion: no marker is seen in enough images")
    a, c = traj[ok, 0], traj[ok, 1]
    sol = solve_operator(np.r_[a, c], np.r_[c, np.zeros_like(c)])
    H = project_to_manifold(sol.reshape(4, 4))
    markers = np.full((images.shape[2], 4), np.nan)
    markers[ok] = traj[ok, 0]
    return H, markers


def _line_fit(d: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(3, 2) A with x_k ≃ A (d_k, 1) (a 1-D homography: the image of a line, projectively
    parameterised), by DLT over the given positions."""
    rows = []
    for dk, (u, v) in zip(d, x, strict=True):
        p = np.array([dk, 1.0])
        rows.append(np.r_[-p, np.zeros(2), u * p])
        rows.append(np.r_[np.zeros(2), -p, v * p])
    return np.linalg.svd(np.asarray(rows))[2][-1].reshape(3, 2)


def _line_errors(A: np.ndarray, d: np.ndarray, x: np.ndarray) -> np.ndarray:
    m = np.c_[d, np.ones_like(d)] @ A.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.linalg.norm(m[:, :2] / m[:, 2:] - x, axis=1)


def line_inliers(images: np.ndarray, readings: np.ndarray, threshold_px: float) -> np.ndarray:
    """Which images of one slide's trial motion fit their marker's line (per marker and camera).

    A marker moved by a slide travels a straight line, projectively parameterised by the
    reading: x_k ≃ A (d_k, 1) for a 3×2 matrix A, fixed by three images. RANSAC over triples of
    each marker's images in each camera flags the images off the line (mislabelled blobs).

    Args:
        images: (K, C, M, 2) pixels (NaN where missing); readings: (K,); threshold_px: distance
            beyond which an image is an outlier.

    Returns:
        (K, C, M) bool: True for an image seen and consistent with its line. Images of a marker
        seen at fewer than 5 positions in a camera are all kept.
    """
    images = np.asarray(images, dtype=float)
    readings = np.asarray(readings, dtype=float)
    if images.ndim != 4 or images.shape[-1] != 2 or readings.shape != images.shape[:1]:
        raise ValueError(f"images (K, C, M, 2) and readings (K,) expected, got {images.shape}, {readings.shape}")
    scale = max(float(np.ptp(readings)), 1e-12)
    d = (readings - readings.mean()) / scale  # conditioned parameter: same line, better DLT
    seen = np.isfinite(images).all(-1)
    keep = seen.copy()
    for c in range(images.shape[1]):
        for m in range(images.shape[2]):
            k = np.flatnonzero(seen[:, c, m])
            if len(k) < 5:
                continue
            best = None
            triples = list(itertools.combinations(range(len(k)), 3))
            for t in triples[:200]:
                sub = k[list(t)]
                if np.ptp(d[sub]) < 1e-9:
                    continue
                A = _line_fit(d[sub], images[sub, c, m])
                inl = _line_errors(A, d[k], images[k, c, m]) < threshold_px
                if best is None or inl.sum() > best.sum():
                    best = inl
            if best is not None and best.sum() >= 3:
                keep[k, c, m] = best
    return keep
