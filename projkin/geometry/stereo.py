"""Projective stereo: an uncalibrated camera pair used as a projective triangulation device.

Fundamental matrix from all correspondences, the canonical camera pair, a conditioning 4×4 for
the projective frame, and vectorised linear triangulation (docs/method.md §2, §7.2–7.3).
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.optimize import least_squares


def _check_points(x: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] != 2:
        raise ValueError(f"{name}: expected shape (N, 2), got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name}: contains NaN or inf")
    return x


def _check_camera(P: np.ndarray, name: str) -> np.ndarray:
    P = np.asarray(P, dtype=float)
    if P.shape != (3, 4):
        raise ValueError(f"{name}: expected a (3, 4) camera matrix, got {P.shape}")
    return P


def hartley_normalisation(x: np.ndarray) -> np.ndarray:
    """3×3 similarity T moving points (N, 2) to centroid 0 and mean distance √2."""
    x = _check_points(x, "x")
    c = x.mean(axis=0)
    d = np.linalg.norm(x - c, axis=1).mean()
    s = np.sqrt(2.0) / max(d, 1e-12)
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def skew(v: np.ndarray) -> np.ndarray:
    """(3, 3) cross-product matrix [v]× of a 3-vector."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def sampson_distances(F: np.ndarray, x_left: np.ndarray, x_right: np.ndarray) -> np.ndarray:
    """(N,) first-order geometric distances (px) of correspondences to F (x_rightᵀ F x_left = 0)."""
    xl = np.c_[x_left, np.ones(len(x_left))]
    xr = np.c_[x_right, np.ones(len(x_right))]
    Fx = xl @ F.T
    Ftx = xr @ F
    num = np.einsum("ni,ni->n", xr, Fx)
    den = np.sqrt(Fx[:, 0] ** 2 + Fx[:, 1] ** 2 + Ftx[:, 0] ** 2 + Ftx[:, 1] ** 2)
    return num / np.maximum(den, 1e-300)


def fundamental_from_points(
    x_left: np.ndarray,
    x_right: np.ndarray,
    threshold_px: float = 1.5,
    refine: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Fundamental matrix from all stereo correspondences.

    Normalised 8-point inside two of OpenCV's robust estimators (USAC MAGSAC and LMedS), each
    refined by a Cauchy-robust Sampson-distance fit on all points over a rank-2
    parameterisation F = [e']× M; the lower robust cost wins, and a last least-squares pass
    runs on the inliers.

    Args:
        x_left, x_right: (N, 2) pixel coordinates, N ≥ 8, row i seen in both images.
        threshold_px: inlier threshold of the robust estimator.
        refine: run the nonlinear refinement.

    Returns:
        F: (3, 3) with x_rightᵀ F x_left = 0, unit Frobenius norm.
        inliers: (N,) bool.
    """
    x_left = _check_points(x_left, "x_left")
    x_right = _check_points(x_right, "x_right")
    if len(x_left) != len(x_right):
        raise ValueError(f"x_left and x_right differ in length: {len(x_left)} vs {len(x_right)}")
    if len(x_left) < 8:
        raise ValueError(f"need at least 8 stereo correspondences, got {len(x_left)}")

    # Normalise ourselves so the robust threshold and the refinement work in one scale.
    Tl, Tr = hartley_normalisation(x_left), hartley_normalisation(x_right)
    xl = x_left @ Tl[:2, :2].T + Tl[:2, 2]
    xr = x_right @ Tr[:2, :2].T + Tr[:2, 2]
    scale = 0.5 * (Tl[0, 0] + Tr[0, 0])
    # Two robust starts, each refined with a Cauchy loss on all points; the lower robust cost
    # wins. MAGSAC alone was measured to leave clean points 2-5 px off their epipolar lines on
    # trial-motion data (markers in a small volume, 5-10 % gross outliers); LMedS does not.
    starts = []
    for method in (getattr(cv2, "USAC_MAGSAC", cv2.FM_RANSAC), cv2.FM_LMEDS):
        # OpenCV's robust estimators draw from its global RNG, which carries over between
        # calls: seed it so that the same data give the same F (and the same fit) anywhere.
        cv2.setRNGSeed(0)
        try:
            Fn, _ = cv2.findFundamentalMat(
                xl, xr, method, ransacReprojThreshold=threshold_px * scale, confidence=0.99999, maxIters=5000
            )
        except cv2.error:
            Fn = None
        if Fn is not None and Fn.shape[1:] == (3,) and len(Fn) >= 3:
            starts.extend(Fn.reshape(-1, 3, 3)[:3])
    if not starts:
        # Robust estimation can fail on tiny or exact data: fall back to the plain 8-point.
        Fn, _ = cv2.findFundamentalMat(xl, xr, cv2.FM_8POINT)
        if Fn is None or Fn.shape[0] < 3:
            raise ValueError("fundamental matrix: the correspondences are degenerate")
        starts = [Fn[:3]]
    f_scale = threshold_px * scale / 3.0
    best = None
    for F0 in starts:
        F1 = _refine_fundamental(F0, xl, xr, f_scale) if refine else F0 / np.linalg.norm(F0)
        cost = float(np.sum(np.log1p((sampson_distances(F1, xl, xr) / f_scale) ** 2)))
        if best is None or cost < best[0]:
            best = (cost, F1)
    assert best is not None  # starts is not empty
    Fn = best[1]

    def inliers_of(Fn):  # by Sampson distance in pixels; the 8 best if fewer pass
        d = np.abs(sampson_distances(Tr.T @ Fn @ Tl, x_left, x_right))
        inl = d < threshold_px
        return inl if inl.sum() >= 8 else d <= np.sort(d)[7]

    inliers = inliers_of(Fn)
    if refine:  # a last least-squares pass on the inliers
        Fn = _refine_fundamental(Fn, xl[inliers], xr[inliers])
        inliers = inliers_of(Fn)
    F = Tr.T @ Fn @ Tl
    F /= np.linalg.norm(F)
    return F, inliers


def _refine_fundamental(F0: np.ndarray, xl: np.ndarray, xr: np.ndarray, f_scale: float | None = None) -> np.ndarray:
    """Minimise Sampson distances over F = [e']× M (rank 2 by construction); with f_scale, a
    Cauchy loss of that scale (robust to outliers) instead of plain squares."""
    e = epipole_right(F0)
    M0 = -skew(e) @ F0  # [e]×[e]× F = -F for unit e with eᵀF = 0 ⇒ F = [e]×(-[e]× F)
    x0 = np.r_[M0.ravel(), e]

    def fun(x):
        F = skew(x[9:]) @ x[:9].reshape(3, 3)
        return sampson_distances(F / np.linalg.norm(F), xl, xr)

    if f_scale is None:
        sol = least_squares(fun, x0, method="lm", xtol=1e-14, ftol=1e-14, max_nfev=200)
    else:
        sol = least_squares(fun, x0, method="trf", loss="cauchy", f_scale=f_scale, xtol=1e-12, ftol=1e-12, max_nfev=200)
    F = skew(sol.x[9:]) @ sol.x[:9].reshape(3, 3)
    return F / np.linalg.norm(F)


def epipole_right(F: np.ndarray) -> np.ndarray:
    """(3,) unit left null vector e' of F (e'ᵀ F = 0): the epipole in the right image."""
    _, _, Vt = np.linalg.svd(np.asarray(F, dtype=float).T)
    return Vt[-1]


def canonical_cameras(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Canonical camera pair of F: P = [I | 0], P' = [[e']× F | e'] (docs/method.md §2).

    Returns:
        P_left, P_right: (3, 4) each.
    """
    F = np.asarray(F, dtype=float)
    if F.shape != (3, 3):
        raise ValueError(f"F: expected shape (3, 3), got {F.shape}")
    e = epipole_right(F)
    P_left = np.c_[np.eye(3), np.zeros(3)]
    P_right = np.c_[skew(e) @ F, e]
    return P_left, P_right


def triangulate(P_left: np.ndarray, P_right: np.ndarray, x_left: np.ndarray, x_right: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of many points at once.

    The sign of each homogeneous point is fixed so that its depth in the left camera is
    positive (oriented projective geometry): then all points seen in front of the cameras lie on
    one side of the left camera's principal plane, which `conditioning_transform` relies on.

    Args:
        P_left, P_right: (3, 4) cameras.
        x_left, x_right: (N, 2) pixel coordinates.

    Returns:
        X: (N, 4) homogeneous points of unit norm.
    """
    P_left, P_right = _check_camera(P_left, "P_left"), _check_camera(P_right, "P_right")
    x_left, x_right = _check_points(x_left, "x_left"), _check_points(x_right, "x_right")
    if len(x_left) != len(x_right):
        raise ValueError(f"x_left and x_right differ in length: {len(x_left)} vs {len(x_right)}")
    # Normalise the image coordinates so the four rows of each system are comparable.
    Tl, Tr = hartley_normalisation(x_left), hartley_normalisation(x_right)
    Pl, Pr = Tl @ P_left, Tr @ P_right
    Pl, Pr = Pl / np.linalg.norm(Pl), Pr / np.linalg.norm(Pr)
    ul = x_left @ Tl[:2, :2].T + Tl[:2, 2]
    ur = x_right @ Tr[:2, :2].T + Tr[:2, 2]
    A = np.stack(
        [
            ul[:, :1] * Pl[2] - Pl[0],
            ul[:, 1:] * Pl[2] - Pl[1],
            ur[:, :1] * Pr[2] - Pr[0],
            ur[:, 1:] * Pr[2] - Pr[1],
        ],
        axis=1,
    )  # (N, 4, 4)
    A /= np.linalg.norm(A, axis=2, keepdims=True)
    X = np.linalg.svd(A)[2][:, -1, :]
    depth = X @ P_left[2]
    X *= np.where(depth < 0, -1.0, 1.0)[:, None]
    return X


def conditioning_transform(X: np.ndarray, P_left: np.ndarray | None = None) -> np.ndarray:
    """4×4 G that moves triangulated points to a well-conditioned projective frame.

    The plane that becomes the new plane at infinity is the left camera's principal plane
    (third row of P_left; all points lie in front of it, see `triangulate`), then an affine
    whitening gives centroid 0 and unit covariance. Points map as `G @ X`, cameras as `P @ G⁻¹`.

    Args:
        X: (N, 4) homogeneous points, oriented as returned by `triangulate`.
        P_left: (3, 4) left camera; default [I | 0].

    Returns:
        G: (4, 4).
    """
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[1] != 4 or len(X) < 4:
        raise ValueError(f"X: expected shape (N ≥ 4, 4), got {X.shape}")
    plane = np.array([0.0, 0.0, 1.0, 0.0]) if P_left is None else np.asarray(P_left[2], float)
    # Any basis completing the plane: rows 0–2 span its complement in a well-conditioned way.
    U = np.linalg.svd(plane[None, :])[2]  # (4, 4): U[0] ∥ plane, U[1:] ⟂ plane
    G0 = np.vstack([U[1:], plane / np.linalg.norm(plane)])
    Y = X @ G0.T
    if np.any(Y[:, 3] <= 0):
        raise ValueError("conditioning: points lie on both sides of the left principal plane")
    Y = Y[:, :3] / Y[:, 3:]
    c = Y.mean(axis=0)
    cov = np.cov((Y - c).T) + 1e-15 * np.eye(3)
    w, V = np.linalg.eigh(cov)
    W = V @ np.diag(1.0 / np.sqrt(np.maximum(w, 1e-30 * w.max()))) @ V.T
    G1 = np.eye(4)
    G1[:3, :3] = W
    G1[:3, 3] = -W @ c
    return G1 @ G0


def project(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Pixel projections of homogeneous points.

    Args:
        P: (3, 4) one camera or (C, 3, 4) several.
        X: (..., 4) homogeneous points.

    Returns:
        (..., 2) for one camera, (C, ..., 2) for several.
    """
    P = np.asarray(P, dtype=float)
    X = np.asarray(X, dtype=float)
    if X.shape[-1] != 4:
        raise ValueError(f"X: expected last dimension 4, got {X.shape}")
    if P.shape == (3, 4):
        m = X @ P.T
        return m[..., :2] / m[..., 2:]
    if P.ndim == 3 and P.shape[1:] == (3, 4):
        m = np.einsum("cij,...j->c...i", P, X)
        return m[..., :2] / m[..., 2:]
    raise ValueError(f"P: expected shape (3, 4) or (C, 3, 4), got {P.shape}")


def fundamental_from_cameras(P_left: np.ndarray, P_right: np.ndarray) -> np.ndarray:
    """(3, 3) F of two cameras (3, 4) with x_rightᵀ F x_left = 0: F = [e']× P' P⁺."""
    P_left, P_right = np.asarray(P_left, float), np.asarray(P_right, float)
    if P_left.shape != (3, 4) or P_right.shape != (3, 4):
        raise ValueError(f"cameras must be (3, 4), got {P_left.shape} and {P_right.shape}")
    C = np.linalg.svd(P_left)[2][-1]  # left camera centre (null vector)
    e_right = P_right @ C
    return skew(e_right) @ P_right @ np.linalg.pinv(P_left)
