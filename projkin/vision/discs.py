"""Disc markers (docs/method.md §7): the ellipse of each blob, and its centroid corrected for
perspective to the image of the disc's centre, the pole of the plate's vanishing line."""

from __future__ import annotations

import cv2
import numpy as np

from projkin.vision.blobs import DetectorConfig, as_gray, background_level, connected_components, detect_markers

# A disc seen obliquely images to a filled ellipse whose centroid is the ellipse's centre, which is
# not the image of the disc's centre: the image of the centre is the pole of the plate's vanishing
# line with respect to the ellipse, c ≃ C⁻¹ l∞ (C the 3×3 conic). The bias grows with the disc's
# image size squared over distance (0.3–0.6 px for 12 mm discs at 0.5 m). The vanishing line comes
# from the plate's pose when it is known, or from the discs themselves: two coplanar circles share
# the images of the circular points, which lie on the vanishing line, so one degenerate member of
# the pencil C1 − λ C2 is the line pair {vanishing line, radical axis}.

__all__ = [
    "blob_conic",
    "conic_centre",
    "pole",
    "vanishing_line_from_discs",
    "vanishing_line_from_plane",
    "correct_disc_centres",
    "detect_discs",
]


def blob_conic(patch: np.ndarray, mask: np.ndarray, background: float) -> np.ndarray | None:
    """The ellipse of one blob from its intensity moments, as a 3×3 conic in patch pixels.

    A uniformly filled ellipse with centre μ and second moments Σ is ``(x-μ)ᵀ (4Σ)⁻¹ (x-μ) = 1``;
    blur adds its own (tiny) variance to Σ, negligible for discs of several pixels.

    Returns:
        (3, 3) symmetric conic ``C`` with ``xᵀ C x = 0`` on the rim (x homogeneous, patch
        coordinates), scaled so that ``C[2, 2] < 0`` inside-negative; None for a degenerate blob.
    """
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    w = np.where(grown, np.clip(patch.astype(float) - background, 0.0, None), 0.0)
    total = w.sum()
    if total <= 0:
        return None
    vs, us = np.indices(patch.shape)
    mu = np.array([(w * us).sum(), (w * vs).sum()]) / total
    du, dv = us - mu[0], vs - mu[1]
    S = np.array([[(w * du * du).sum(), (w * du * dv).sum()], [(w * du * dv).sum(), (w * dv * dv).sum()]]) / total
    if np.linalg.det(S) <= 1e-9:
        return None
    A = np.linalg.inv(4.0 * S)
    C = np.zeros((3, 3))
    C[:2, :2] = A
    C[:2, 2] = C[2, :2] = -A @ mu
    C[2, 2] = mu @ A @ mu - 1.0
    return C


def _shift_conic(C: np.ndarray, du: float, dv: float) -> np.ndarray:
    """The conic C (patch coordinates) in image coordinates, the patch's origin at (du, dv)."""
    T = np.array([[1.0, 0.0, -du], [0.0, 1.0, -dv], [0.0, 0.0, 1.0]])  # image → patch
    return T.T @ C @ T


def conic_centre(C: np.ndarray) -> np.ndarray:
    """(2,) centre of an ellipse given as a 3×3 conic."""
    return np.linalg.solve(C[:2, :2], -C[:2, 2])


def pole(C: np.ndarray, line: np.ndarray) -> np.ndarray:
    """(2,) pole of ``line (3,)`` w.r.t. the conic C: the image of a circle's centre when ``line``
    is the vanishing line of the circle's plane."""
    p = np.linalg.solve(C, np.asarray(line, float))
    return p[:2] / p[2]


def _line_pairs(C1: np.ndarray, C2: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The real line pairs among the degenerate members of the pencil C1 − λ C2."""
    out = []
    lams = np.linalg.eigvals(np.linalg.solve(C2, C1))
    for lam in lams:
        if abs(lam.imag) > 1e-9 * max(1.0, abs(lam.real)):
            continue
        D = C1 - lam.real * C2
        e, U = np.linalg.eigh(D)
        order = np.argsort(-np.abs(e))
        e1, e2 = e[order[0]], e[order[1]]
        if e1 * e2 >= 0:  # one real point (a pair of complex conjugate lines)
            continue
        a, b = np.sqrt(abs(e1)) * U[:, order[0]], np.sqrt(abs(e2)) * U[:, order[1]]
        out.append((a + b, a - b))
    return out


def _normalise_line(line: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Unit-norm line with a positive value at the reference point ``ref (3,)``."""
    line = line / np.linalg.norm(line)
    return line if line @ ref >= 0 else -line


def vanishing_line_from_discs(conics: list[np.ndarray]) -> np.ndarray | None:
    """The vanishing line of the plane holding several imaged circles, or None.

    From every pair of conics, the real line of the degenerate pencil member that passes
    through neither ellipse and lies farther from them (the other line of that pair, the radical
    axis, runs between the two discs); the median over pairs, in coordinates centred on the
    discs.

    Args:
        conics: (3, 3) conics of images of coplanar circles (at least two).

    Returns:
        (3,) line (a, b, c), a·u + b·v + c = 0, in image pixels; None with fewer than two
        conics or when no pair gives a consistent line.
    """
    if len(conics) < 2:
        return None
    centres = np.array([conic_centre(C) for C in conics])
    c0 = centres.mean(axis=0)
    s = max(np.abs(centres - c0).max(), 10.0)
    # Work in coordinates centred on the discs and scaled, so the pencil is well conditioned.
    N = np.array([[1 / s, 0, -c0[0] / s], [0, 1 / s, -c0[1] / s], [0, 0, 1.0]])
    Ni = np.linalg.inv(N)
    cn = [Ni.T @ C @ Ni for C in conics]
    cn = [C / np.linalg.norm(C) for C in cn]
    ref = np.array([0.0, 0.0, 1.0])
    lines = []
    for i in range(len(cn)):
        for j in range(i + 1, len(cn)):
            best, best_d = None, -1.0
            for pair in _line_pairs(cn[i], cn[j]):
                for ell in pair:
                    # distance of the line from the nearer of the two ellipse centres
                    pts = (N @ np.c_[centres[[i, j]], np.ones(2)].T).T
                    dist = np.abs(pts @ ell) / max(np.hypot(ell[0], ell[1]), 1e-12)
                    if dist.min() > best_d:
                        best, best_d = ell, dist.min()
            if best is not None and best_d > 1.0:  # beyond the plate's extent
                lines.append(_normalise_line(best, ref))
    if not lines:
        return None
    line = np.median(np.array(lines), axis=0)
    return N.T @ line


def vanishing_line_from_plane(P: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Vanishing line (3,) of the plane with world normal ``normal (3,)`` in the camera ``P (3, 4)``.

    Directions in the plane are the points at infinity (d, 0) with nᵀd = 0; their images span the
    line ``l ≃ (P₃ₓ₃)⁻ᵀ n``.
    """
    P = np.asarray(P, float)
    if P.shape != (3, 4):
        raise ValueError(f"P: expected (3, 4), got {P.shape}")
    normal = np.asarray(normal, float).reshape(3)
    return np.linalg.solve(P[:, :3].T, normal)


def correct_disc_centres(conics: list[np.ndarray | None], vanishing_line: np.ndarray | None) -> np.ndarray:
    """(M, 2) images of the discs' centres: poles of the vanishing line, or the ellipse centres
    where no line is known. None conics give NaN rows."""
    out = np.full((len(conics), 2), np.nan)
    for m, C in enumerate(conics):
        if C is None:
            continue
        out[m] = conic_centre(C) if vanishing_line is None else pole(C, vanishing_line)
    return out


def detect_discs(
    image: np.ndarray,
    predicted: np.ndarray,
    config: DetectorConfig | None = None,
    *,
    vanishing_line: np.ndarray | str | None = "auto",
) -> np.ndarray:
    """Ordered white discs on one plate, centroids corrected for the perspective bias.

    Args:
        image: (H, W) grayscale.
        predicted: (M, 2) expected positions, NaN for markers not expected.
        config: detector parameters.
        vanishing_line: (3,) vanishing line of the plate (e.g. from its known pose, see
            :func:`vanishing_line_from_plane`); ``"auto"`` estimates it from the discs found
            (needs two or more, all on one plane); None leaves the centroids uncorrected (as
            :func:`detect_markers`).

    Returns:
        (M, 2) disc centres in pixels, NaN where not found.
    """
    config = config or DetectorConfig()
    gray = as_gray(image)
    found = detect_markers(gray, predicted, config)
    if isinstance(vanishing_line, str) and vanishing_line != "auto":
        raise ValueError(f"vanishing_line: expected a (3,) line, 'auto' or None, got {vanishing_line!r}")
    if vanishing_line is None:
        return found
    conics: list[np.ndarray | None] = []
    H, W = gray.shape
    r = int(config.window_px)
    for u, v in found:
        if not np.isfinite([u, v]).all():
            conics.append(None)
            continue
        cu, cv_ = int(round(u)), int(round(v))
        x0, y0 = max(cu - r, 0), max(cv_ - r, 0)
        x1, y1 = min(cu + r + 1, W), min(cv_ + r + 1, H)
        patch = gray[y0:y1, x0:x1]
        n, labels, stats = connected_components(patch, config.threshold)
        k = labels[cv_ - y0, cu - x0] if 0 <= cv_ - y0 < patch.shape[0] and 0 <= cu - x0 < patch.shape[1] else 0
        if k == 0:  # the centroid of a ring-like blob: take the largest component instead
            k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA])) if n > 1 else 0
        C = blob_conic(patch, labels == k, background_level(patch, config.threshold)) if k else None
        conics.append(None if C is None else _shift_conic(C, x0, y0))
    if isinstance(vanishing_line, str):
        line = vanishing_line_from_discs([C for C in conics if C is not None])
    else:
        line = np.asarray(vanishing_line, float).reshape(3)
    if line is None:
        return found
    corrected = correct_disc_centres(conics, line)
    ok = np.isfinite(corrected).all(axis=1) & np.isfinite(found).all(axis=1)
    # A correction is a fraction of the disc's size; a large jump means a wrong line: keep the centroid.
    bad = ok & (np.hypot(*(corrected - found).T) > 0.25 * config.window_px)
    found = found.copy()
    found[ok & ~bad] = corrected[ok & ~bad]
    return found
