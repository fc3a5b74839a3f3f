"""Projective rotations: 4×4 operators conjugate to a rotation about an axis (eq 11–15).

An operator Ĥ = H_J Ĵ H_J⁻¹ satisfies Ĥ³ = -Ĥ and has eigenvalues {+i, -i, 0, 0}; its
exponential is closed form (eq 13). This module holds that exponential, a 10-dof local chart on
the manifold of such operators, the projection of an approximate matrix onto it, the linear
initialiser from all positions of one trial motion, and the axis line (kernel).
"""

from __future__ import annotations

import cv2
import numpy as np

from projkin.geometry.checks import check_motion

J_HAT = np.array([[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])


def check_operator(H_hat: np.ndarray, name: str = "H_hat") -> np.ndarray:
    H_hat = np.asarray(H_hat, dtype=float)
    if H_hat.shape[-2:] != (4, 4):
        raise ValueError(f"{name}: expected shape (..., 4, 4), got {H_hat.shape}")
    if not np.isfinite(H_hat).all():
        raise ValueError(f"{name}: contains NaN or inf")
    return H_hat


def expm_operator(H_hat: np.ndarray, theta: np.ndarray | float) -> np.ndarray:
    """exp(θĤ) = I + sin θ Ĥ + (1 - cos θ) Ĥ² (eq 13), exact for a projective rotation.

    Args:
        H_hat: (4, 4) operator, or (..., 4, 4) broadcast against theta.
        theta: scalar or (...) angles in radians.

    Returns:
        (..., 4, 4) homographies.
    """
    H_hat = check_operator(H_hat)
    theta = np.asarray(theta, dtype=float)
    s = np.sin(theta)[..., None, None]
    c = (1.0 - np.cos(theta))[..., None, None]
    return np.eye(4) + s * H_hat + c * (H_hat @ H_hat)


def from_frame(H_J: np.ndarray) -> np.ndarray:
    """Ĥ = H_J Ĵ H_J⁻¹ (eq 14) for an invertible (4, 4) H_J."""
    H_J = np.asarray(H_J, dtype=float)
    if H_J.shape != (4, 4):
        raise ValueError(f"H_J: expected shape (4, 4), got {H_J.shape}")
    return H_J @ J_HAT @ np.linalg.inv(H_J)


def from_twist(axis_direction: np.ndarray, axis_point: np.ndarray) -> np.ndarray:
    """Metric twist T̂ = [[ [w]×, -[w]× c ], [0, 0]] of a unit axis w through point c (§3)."""
    w = np.asarray(axis_direction, dtype=float)
    c = np.asarray(axis_point, dtype=float)
    if w.shape != (3,) or c.shape != (3,):
        raise ValueError("axis_direction and axis_point must both have shape (3,)")
    n = np.linalg.norm(w)
    if n < 1e-12:
        raise ValueError("axis_direction must be non-zero")
    w = w / n
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    T = np.zeros((4, 4))
    T[:3, :3] = W
    T[:3, 3] = -W @ c
    return T


def manifold_error(H_hat: np.ndarray) -> float:
    """‖Ĥ³ + Ĥ‖ / ‖Ĥ‖: zero exactly for a projective rotation."""
    H_hat = check_operator(H_hat)
    return float(np.linalg.norm(H_hat @ H_hat @ H_hat + H_hat) / max(np.linalg.norm(H_hat), 1e-300))


def is_projective_rotation(H_hat: np.ndarray, tol: float = 1e-8) -> bool:
    """True if Ĥ³ = -Ĥ and rank Ĥ = 2 to tolerance."""
    H_hat = check_operator(H_hat)
    s = np.linalg.svd(H_hat, compute_uv=False)
    return manifold_error(H_hat) < tol and s[2] < tol * s[0] and s[1] > tol * s[0]


def frame_of(H_hat: np.ndarray) -> np.ndarray:
    """(4, 4) H_J with Ĥ ≈ H_J Ĵ H_J⁻¹: columns Re v, -Im v (v the +i eigenvector), kernel."""
    H_hat = check_operator(H_hat)
    w, V = np.linalg.eig(H_hat)
    k = int(np.argmax(w.imag))
    if w[k].imag <= 0:
        raise ValueError("operator has no complex eigenvalue pair: not a rotation")
    v = V[:, k]
    # Fix the free complex phase so the two real columns are as orthogonal as possible.
    a, b = v.real, v.imag
    phi = 0.5 * np.arctan2(2 * a @ b, a @ a - b @ b)
    v = v * np.exp(-1j * phi)
    kernel = np.linalg.svd(H_hat)[2][2:].T  # (4, 2) two smallest right singular vectors
    return np.c_[v.real, -v.imag, kernel]


def project_to_manifold(A: np.ndarray) -> np.ndarray:
    """Nearest-in-spirit projective rotation to an approximate operator A (4, 4).

    Keeps A's dominant complex eigenvector (the rotation plane, unit angular rate) and its
    two-dimensional near-kernel (the axis), and rebuilds Ĥ = H_J Ĵ H_J⁻¹.
    """
    H_J = frame_of(A)
    if abs(np.linalg.det(H_J)) < 1e-14 * np.prod(np.linalg.norm(H_J, axis=0)):
        raise ValueError("operator is degenerate: its rotation plane meets its kernel")
    return from_frame(H_J)


def axis_line(H_hat: np.ndarray) -> np.ndarray:
    """(2, 4) two homogeneous points spanning ker Ĥ: the joint axis as a projective line."""
    H_hat = check_operator(H_hat)
    return np.linalg.svd(H_hat)[2][2:]


def chart_basis(H_hat0: np.ndarray) -> np.ndarray:
    """(10, 4, 4) basis E_k of a complement of the centraliser of Ĥ₀ (docs/method.md §3).

    Ĥ(δ) = S Ĥ₀ S⁻¹ with S = I + Σ δ_k E_k is a minimal local chart of the manifold at Ĥ₀.
    """
    H0 = check_operator(H_hat0, "H_hat0")
    # vec(X Ĥ - Ĥ X) = (Ĥᵀ ⊗ I - I ⊗ Ĥ) vec(X) in row-major vec: X Ĥ → kron(I, Ĥᵀ), Ĥ X → kron(Ĥ, I)
    L = np.kron(np.eye(4), H0.T) - np.kron(H0, np.eye(4))
    _, s, Vt = np.linalg.svd(L)
    return Vt[:10].reshape(10, 4, 4)


def chart_apply(H_hat0: np.ndarray, basis: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Ĥ(δ) = S Ĥ₀ S⁻¹, S = I + Σ δ_k E_k; basis (10, 4, 4), delta (10,) → (4, 4)."""
    S = np.eye(4) + np.tensordot(delta, basis, axes=1)
    return S @ H_hat0 @ np.linalg.inv(S)


def chart_derivatives(H_hat0: np.ndarray, basis: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Generators X_k = E_k S⁻¹ at δ: dĤ/dδ_k = [X_k, Ĥ] and d exp(θĤ)/dδ_k = [X_k, exp(θĤ)].

    Both follow from Ĥ(δ) = S Ĥ₀ S⁻¹. Returns (Ĥ(δ) (4, 4), X (10, 4, 4)).
    """
    S = np.eye(4) + np.tensordot(delta, basis, axes=1)
    S_inv = np.linalg.inv(S)
    return S @ H_hat0 @ S_inv, basis @ S_inv


#: Position pairs one trial motion's linear estimate uses at most: all K(K-1)/2 up to K ≈ 200
#: positions, beyond that an even spread of them (memory and time linear in K, not quadratic:
#: 1,667 positions of a joint took 3.5 GB).
MAX_PAIRS = 20_000


def _spread_pairs(K: int, at_most: int) -> tuple[np.ndarray, np.ndarray]:
    """The pairs k < l of K positions in ``np.triu_indices(K, 1)`` order: all of them, or
    ``at_most`` evenly spread over that order, found without listing the K²/2 pairs."""
    n = K * (K - 1) // 2
    if n <= at_most:
        return np.triu_indices(K, 1)
    t = np.unique(np.linspace(0, n - 1, at_most).round().astype(np.int64))
    # Row k of the triangle starts at index k K - k(k+1)/2: invert that for each t.
    k = (K - 2 - np.floor(np.sqrt(-8.0 * t + 4.0 * K * (K - 1) - 7) / 2.0 - 0.5)).astype(np.int64)
    start = k * K - k * (k + 1) // 2
    return k, t - start + k + 1


def pair_normal_equations(points: np.ndarray, use) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normal equations of the cross-product constraints of each position pair, batched.

    For a pair (k, l) and a marker seen at both, M_l ∧ (M_k + Y M_k) = 0 for the unknown 4×4 Y
    (Y = sin Δ A + (1 - cos Δ) B for a rotation, Δ Ĥ for a translation): six equations linear in
    vec Y. Their squares sum to (u + Y M_k)ᵀ Π (u + Y M_k) with u = M_k, Π = ‖M_l‖² I - M_l M_lᵀ,
    so each pair's normal matrix is Σ_markers Π ⊗ M_k M_kᵀ (row-major vec Y) and its right side
    -Σ vec(Π M_k M_kᵀ): the same least-squares problem as the stacked rows, without forming
    them (K² M rows of 16).

    Args:
        points: (K, M, 4) homogeneous points (NaN rows = missing), each normalised to unit norm.
        use: (k_idx, l_idx) of ``np.triu_indices(K, 1)`` → bool mask of the pairs to use (at
            most `MAX_PAIRS` of them are, evenly spread).

    Returns:
        pairs (P, 2) positions (k, l) used; G (P, 16, 16) normal matrices; r (P, 16) right
        sides. ValueError when no pair shares a visible marker.
    """
    X = points / np.linalg.norm(points, axis=2, keepdims=True)
    ok = np.isfinite(X).all(axis=2)
    X = np.where(ok[..., None], X, 0.0)
    k_idx, l_idx = _spread_pairs(len(points), 4 * MAX_PAIRS)
    sel = np.flatnonzero(use(k_idx, l_idx))
    if len(sel) > MAX_PAIRS:  # an even spread over the pairs (k-major order: every position, all spans)
        sel = sel[np.linspace(0, len(sel) - 1, MAX_PAIRS).round().astype(int)]
    k_idx, l_idx = k_idx[sel], l_idx[sel]
    seen = ok[k_idx] & ok[l_idx]  # (P, M)
    keep = seen.any(axis=1)
    if not keep.any():
        raise ValueError("trial motion: no pair of positions shares a visible marker")
    k_idx, l_idx, seen = k_idx[keep], l_idx[keep], seen[keep]
    Mk, Ml = X[k_idx] * seen[..., None], X[l_idx]  # (P, M, 4), unseen markers zero
    Pi = np.sum(Ml * Ml, -1)[..., None, None] * np.eye(4) - Ml[..., :, None] * Ml[..., None, :]
    G = np.einsum("pmab,pmc,pmd->pacbd", Pi, Mk, Mk).reshape(-1, 16, 16)
    r = -np.einsum("pmab,pmb,pmc->pac", Pi, Mk, Mk).reshape(-1, 16)
    return np.c_[k_idx, l_idx], G, r


def solve_normal(G: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Least-squares solution of normal equations G x = r, Jacobi-scaled (columns of different
    magnitude, e.g. sin Δ and 1 - cos Δ, would otherwise square into a poor condition)."""
    d = np.sqrt(np.maximum(np.diag(G), 1e-300))
    return np.linalg.lstsq(G / d[:, None] / d[None, :], r / d, rcond=None)[0] / d


def motion_system(points: np.ndarray, angles: np.ndarray, min_delta: float):
    """Normal equations of all position pairs' constraints in (A, B): (G (32, 32), r (32,))."""
    thresh = max(min_delta, 1e-9)
    pairs, G, r = pair_normal_equations(points, lambda k, l: np.abs(angles[l] - angles[k]) >= thresh)
    d = angles[pairs[:, 1]] - angles[pairs[:, 0]]
    w = np.stack([np.sin(d), 1 - np.cos(d)])  # (2, P)
    GG = np.einsum("ap,bp,pij->aibj", w, w, G).reshape(32, 32)
    return GG, np.einsum("ap,pi->ai", w, r).reshape(32)


def _check_motion(points: np.ndarray, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return check_motion(points, angles, "angles", 3, "trial motion", 9)


def operator_candidates(points: np.ndarray, angles: np.ndarray) -> list[np.ndarray]:
    """Linear estimates of one joint's operator from all positions of its trial motion (§7.4).

    For every pair of positions (k, l) with Δ = θ_l - θ_k, M_l ≃ (I + sin Δ A + (1 - cos Δ) B) M_k
    is linear in (A, B) = (Ĥ, Ĥ²) through the cross-product (Plücker) constraints M_l ∧ (…) = 0.
    Variants: all pairs or only wide ones, B free or iterated as B = A²; each least-squares A is
    projected onto the manifold. Noise can spoil any one variant, so callers refine all of them
    in image space and keep the best.

    Args:
        points: (K, M, 4) homogeneous marker points at the K positions (NaN rows = missing),
            best in a conditioned frame (see `stereo.conditioning_transform`).
        angles: (K,) joint readings of the positions.

    Returns:
        list of (4, 4) projective rotations, the plain linear estimate first.
    """
    points, angles = _check_motion(points, angles)
    span = np.ptp(angles)
    out: list[np.ndarray] = []
    for min_delta in (0.0, 0.4 * span):
        try:
            G, r = motion_system(points, angles, min_delta)
            sol = solve_normal(G, r)
            A = project_to_manifold(sol[:16].reshape(4, 4))
        except (ValueError, np.linalg.LinAlgError):
            continue
        out.append(A)
        for _ in range(4):  # enforce B = A² by alternation: A alone, B = A² moved to the right
            try:
                a = solve_normal(G[:16, :16], r[:16] - G[:16, 16:] @ (A @ A).ravel())
                A = project_to_manifold(a.reshape(4, 4))
            except (ValueError, np.linalg.LinAlgError):
                break
        else:
            out.append(A)
    if not out:
        raise ValueError("trial motion: the linear initialisation is degenerate")
    return out


def _kabsch(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(3, 3) rotation R minimising Σ ‖R (a - ā) - (b - b̄)‖² over rows of A, B (N, 3)."""
    U, _, Vt = np.linalg.svd((B - B.mean(0)).T @ (A - A.mean(0)))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def _rotation_about(w: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotations by angles (K,) about the unit axis w (3,) (Rodrigues)."""
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    s, c = np.sin(angles)[:, None, None], (1.0 - np.cos(angles))[:, None, None]
    return np.eye(3) + s * W + c * (W @ W)


def twist_from_metric_motion(points: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Metric twist (4, 4) of one trial motion seen in a frame known up to a similarity.

    In such a frame a revolute joint turns its markers about a line, by the known angles:
    X_k = R(w, θ_k)(X − c) + c. With the angles known only the axis is unknown (4 dof, against
    the 10 of a projective rotation), so a short or one-sided trial motion that leaves the
    projective estimates (`operator_candidates`, `operator_from_images`) in a wrong basin still
    determines it. The axis direction starts from the rotation between the two most distant
    positions (Procrustes), then w, c and the markers are refined in least squares over every
    seen point.

    Args:
        points: (K, M, 3) marker points in the frame (NaN rows = unseen), K ≥ 2 positions.
        angles: (K,) joint readings (any origin: the twist does not depend on it).

    Returns:
        (4, 4) twist T̂ = [[ [w]×, −[w]× c ], [0, 0]] (`from_twist`).
    """
    from scipy.optimize import least_squares

    points = np.asarray(points, dtype=float)
    angles = np.asarray(angles, dtype=float)
    if points.ndim != 3 or points.shape[2] != 3 or angles.shape != points.shape[:1]:
        raise ValueError(f"points (K, M, 3) and angles (K,) expected, got {points.shape}, {angles.shape}")
    seen = np.isfinite(points).all(-1)
    t = angles - angles[np.argmax(seen.sum(1))]
    # The pair of positions with the widest angle that shares ≥ 3 markers fixes the first axis.
    best = None
    for k in range(len(t)):
        for l in range(k + 1, len(t)):
            both = seen[k] & seen[l]
            if (
                both.sum() >= 3
                and abs(np.sin(t[l] - t[k])) > 1e-3
                and (best is None or abs(t[l] - t[k]) > abs(t[best[1]] - t[best[0]]))
            ):
                best = (k, l)
    if best is None:
        raise ValueError("trial motion: no two positions share three markers")
    k, l = best
    both = seen[k] & seen[l]
    R = _kabsch(points[k, both], points[l, both])
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if np.linalg.norm(axis) < 1e-12:
        raise ValueError("trial motion: the markers do not turn")
    w0 = axis / np.linalg.norm(axis) * np.sign(t[l] - t[k])
    X0 = np.where(seen[:, :, None], points, np.nan)
    # Markers at t = 0: every position's points turned back about a line through their centroid.
    ctr = np.nanmean(X0.reshape(-1, 3), axis=0)
    Rb = _rotation_about(w0, -t)
    M0 = np.nanmedian(np.einsum("kij,kmj->kmi", Rb, X0 - ctr) + ctr, axis=0)
    M0 = np.where(np.isfinite(M0), M0, ctr)
    scale = max(float(np.nanstd(X0)), 1e-12)

    def residuals(x):
        w = x[:3] / max(np.linalg.norm(x[:3]), 1e-12)
        c, M = x[3:6], x[6:].reshape(-1, 3)
        pred = np.einsum("kij,mj->kmi", _rotation_about(w, t), M - c) + c
        return np.where(seen[..., None], pred - np.nan_to_num(X0), 0.0).ravel() / scale

    x0 = np.r_[w0, ctr, M0.ravel()]
    x = least_squares(residuals, x0, method="lm", max_nfev=200 * len(x0)).x
    w = x[:3] / np.linalg.norm(x[:3])
    return from_twist(w, x[3:6])


def operator_from_motion(points: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(4, 4) plain linear estimate of `operator_candidates` (points (K, M, 4), angles (K,))."""
    return operator_candidates(points, angles)[0]


def _normalising_transforms(images: np.ndarray) -> np.ndarray:
    """(C, 3, 3) Hartley similarities of each camera's finite image points (..., C, M, 2)."""
    out = []
    for c in range(images.shape[1]):
        x = images[:, c].reshape(-1, 2)
        x = x[np.isfinite(x).all(-1)]
        if len(x) < 2:
            out.append(np.eye(3))
            continue
        ctr = x.mean(0)
        d = np.linalg.norm(x - ctr, axis=1).mean()
        s = np.sqrt(2.0) / max(d, 1e-12)
        out.append(np.array([[s, 0, -s * ctr[0]], [0, s, -s * ctr[1]], [0, 0, 1.0]]))
    return np.stack(out)


def image_rows(images: np.ndarray, cameras: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of [u]× P for every image, in normalised image coordinates (one array operation).

    Args:
        images: (K, C, M, 2) pixels (NaN where missing); cameras: (C, 3, 4).

    Returns:
        rows (K, C, M, 2, 4), zero where the image is missing; seen (K, C, M) bool.
    """
    T = _normalising_transforms(images)
    P = np.einsum("cij,cjk->cik", T, cameras)
    P = P / np.linalg.norm(P, axis=(1, 2), keepdims=True)
    seen = np.isfinite(images).all(-1)
    x = np.where(seen[..., None], images, 0.0)
    u = np.einsum("cij,kcmj->kcmi", T[:, :, :2], x) + T[None, :, None, :, 2]  # (K, C, M, 3)
    Pc = P[None, :, None]  # (1, C, 1, 3, 4)
    r1 = u[..., 1, None] * Pc[..., 2, :] - Pc[..., 1, :]
    r2 = Pc[..., 0, :] - u[..., 0, None] * Pc[..., 2, :]
    rows = np.stack([r1, r2], axis=-2) * seen[..., None, None]
    return rows, seen


def null_vectors(rows: np.ndarray) -> np.ndarray:
    """(B, n) unit right null vectors of a stack of (B, r, n) systems (zero rows do not count)."""
    return (
        np.linalg.svd(rows, full_matrices=False)[2][:, -1]
        if rows.shape[1] >= rows.shape[2]
        else np.linalg.svd(rows)[2][:, -1]
    )


def marker_trajectories(images: np.ndarray, angles: np.ndarray, cameras: np.ndarray) -> np.ndarray:
    """Per-marker trajectory vectors of one trial motion, linearly from the images.

    A marker moved by a joint follows M(θ) = a + sin θ b + (1 - cos θ) c with a = M(0),
    b = Ĥ a, c = Ĥ² a (eq 13), so m_k ≃ P (a + sin θ_k b + (1 - cos θ_k) c) in each camera:
    linear in (a, b, c) through [m_k]× P (…) = 0, solved in normalised image coordinates (all
    markers' systems in one batched SVD).

    Args:
        images: (K, C, M, 2) pixels of the K positions (NaN where missing).
        angles: (K,) joint angles relative to the point where a = M(0).
        cameras: (C, 3, 4).

    Returns:
        (M, 3, 4): rows a, b, c of each marker (unit norm overall), NaN for markers seen in
        fewer than 6 images.
    """
    rows, seen = image_rows(images, cameras)
    K, C, M = seen.shape
    s, c1 = np.sin(angles)[:, None, None, None, None], (1.0 - np.cos(angles))[:, None, None, None, None]
    A = np.concatenate([rows, s * rows, c1 * rows], axis=-1)  # (K, C, M, 2, 12)
    out = np.full((M, 3, 4), np.nan)
    enough = seen.sum(axis=(0, 1)) >= 6
    if enough.any():
        A = A[:, :, enough].transpose(2, 0, 1, 3, 4).reshape(int(enough.sum()), -1, 12)
        out[enough] = null_vectors(A).reshape(-1, 3, 4)
    return out


def circle_inliers(images: np.ndarray, angles: np.ndarray, threshold_px: float) -> np.ndarray:
    """Which images of one trial motion fit their marker's circle (per marker and camera).

    A marker turned by one joint moves on a circle, M(θ) = (a + c) - cos θ c + sin θ b (eq 13),
    so its image in one camera is x_k ≃ A (cos θ_k, sin θ_k, 1) for a 3×3 homography A of the
    circle's plane: with known angles, four images fix A. RANSAC over each marker's images in
    each camera (OpenCV's findHomography) flags the images off the circle — mislabelled blobs —
    before any linear estimate uses them.

    Args:
        images: (K, C, M, 2) pixels of the K positions (NaN where missing).
        angles: (K,) joint angles.
        threshold_px: distance from the fitted circle's image beyond which an image is an outlier.

    Returns:
        (K, C, M) bool: True for an image that is seen and consistent with its circle. Images of a
        marker seen at fewer than 6 positions in a camera are all kept (nothing to vote with).
    """
    images = np.asarray(images, dtype=float)
    angles = np.asarray(angles, dtype=float)
    if images.ndim != 4 or images.shape[-1] != 2 or angles.shape != images.shape[:1]:
        raise ValueError(f"images (K, C, M, 2) and angles (K,) expected, got {images.shape}, {angles.shape}")
    seen = np.isfinite(images).all(-1)
    keep = seen.copy()
    circle = np.c_[np.cos(angles), np.sin(angles)].astype(np.float64)
    for c in range(images.shape[1]):
        for m in range(images.shape[2]):
            k = np.flatnonzero(seen[:, c, m])
            if len(k) < 6:
                continue
            _, mask = cv2.findHomography(
                circle[k], images[k, c, m], cv2.RANSAC, threshold_px, maxIters=500, confidence=0.999
            )
            if mask is not None and mask.sum() >= 4:
                keep[k, c, m] = mask.ravel().astype(bool)
    return keep


def operator_from_images(images: np.ndarray, angles: np.ndarray, cameras: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear estimate of a joint's operator straight from its trial motion's images.

    From each marker's trajectory vectors (a, b, c) (`marker_trajectories`), Ĥ a = b, Ĥ b = c and
    Ĥ c = -b (since Ĥ³ = -Ĥ) are linear in Ĥ; the least-squares Ĥ is projected onto the manifold.
    Errors stay in the images, where the noise is, instead of in triangulated depth.

    Args:
        images: (K, C, M, 2) pixels; angles: (K,) relative to the reference; cameras: (C, 3, 4).

    Returns:
        H_hat: (4, 4); markers: (M, 4) estimates of the markers at angle 0 (NaN if unseen).
    """
    traj = marker_trajectories(images, angles, cameras)
    ok = np.isfinite(traj).all(axis=(1, 2))
    if not ok.any():
        raise ValueError("trial motion: no marker is seen in enough images")
    a, b, c = traj[ok, 0], traj[ok, 1], traj[ok, 2]
    H = project_to_manifold(solve_operator(np.r_[a, b, c], np.r_[b, c, -b]))
    markers = np.full((images.shape[2], 4), np.nan)
    markers[ok] = traj[ok, 0]
    return H, markers


def solve_operator(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(4, 4) least-squares Ĥ of Ĥ x_i = y_i over the rows of x, y (N, 4): Ĥᵀ = lstsq(x, y)."""
    return np.linalg.lstsq(x, y, rcond=None)[0].T
