"""Marker detection: bright blobs on a dark background, found by threshold and measured by a
sub-pixel, intensity-weighted centroid.

The same code serves a real rig and the simulator's rendered images. Markers are ordered: the
caller says where each marker should be (its *prediction*: the previous frame's detection while
tracking, or the model's once a model exists, docs/method.md §7 — what the camera measures, lens
distortion included: `projkin.geometry.kinematics.predict_images`, not the pinhole `predict`) and the
detector looks for it inside a window around that point. Missing markers are NaN, never a guess.

Conventions: images are ``(H, W)`` grayscale (uint8 or float); pixel coordinates are ``(u, v)``
with u right and v down, the centre of the top-left pixel at ``(0, 0)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "DetectorConfig",
    "find_blobs",
    "detect_markers",
    "local_threshold",
    "assign_blobs",
    "MarkerTracker",
    "blob_conic",
    "conic_centre",
    "pole",
    "vanishing_line_from_discs",
    "vanishing_line_from_plane",
    "correct_disc_centres",
    "detect_discs",
    "aruco_dictionary",
    "detect_tags",
    "tag_template",
    "refine_tag_corners",
]


@dataclass
class DetectorConfig:
    """Parameters of the blob detector.

    Attributes:
        threshold: gray level separating markers from background (same units as the image). A
            marker's pixels are those strictly above it.
        window_px: half-width of the square search window around a prediction.
        min_area: smallest blob (pixels above threshold) accepted as a marker.
        max_area: largest blob accepted; larger ones are merged markers or clutter.
        merge_px: two predictions that pick the same blob (centroids closer than this) are both
            rejected: a merged blob's centroid belongs to neither marker.
    """

    threshold: float = 110.0
    window_px: int = 24
    min_area: int = 3
    max_area: int = 5000
    merge_px: float = 1.0


def as_gray(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] in (3, 4):
        image = image[..., :3].mean(axis=2)
    if image.ndim != 2:
        raise ValueError(f"image: expected (H, W) grayscale, got shape {image.shape}")
    return image


def _centroid(patch: np.ndarray, mask: np.ndarray, background: float) -> tuple[float, float]:
    """Intensity-weighted centroid (u, v) of ``mask`` in ``patch``, weights ``patch - background``.

    The mask is grown by one pixel so that the anti-aliased rim of a marker (below threshold but
    above background) counts with its true weight; leaving it out biases the centroid towards
    the side where more of the rim happened to cross the threshold.
    """
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    w = np.where(grown, np.clip(patch.astype(float) - background, 0.0, None), 0.0)
    total = w.sum()
    if total <= 0:
        return float("nan"), float("nan")
    vs, us = np.indices(patch.shape)
    return float((w * us).sum() / total), float((w * vs).sum() / total)


def _components(patch: np.ndarray, threshold: float):
    binary = (patch > threshold).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    return n, labels, stats


def background_level(patch: np.ndarray, threshold: float) -> float:
    """Median gray level of the pixels at or below ``threshold``; 0 when there are none."""
    if patch.dtype == np.uint8:
        # The same median from the histogram of the dark levels (a servo period runs this
        # for every marker in both images; a histogram of 256 bins beats a partial sort).
        top = int(np.floor(threshold))
        if top < 0:
            return 0.0
        counts = np.bincount(patch.ravel(), minlength=256)[: min(top, 255) + 1]
        n = int(counts.sum())
        if n == 0:
            return 0.0
        cum = np.cumsum(counts)
        lo = int(np.searchsorted(cum, (n - 1) // 2, side="right"))  # the sorted values' middle pair
        hi = int(np.searchsorted(cum, n // 2, side="right"))
        return 0.5 * (lo + hi)
    dark = patch[patch <= threshold]
    return float(np.median(dark)) if dark.size else 0.0


def local_threshold(image: np.ndarray, points: np.ndarray, window_px: int = 24) -> float | None:
    """A threshold halfway between the markers' peak and their dark surround, measured in windows
    around ``points (M, 2)`` (NaN rows skipped), so that a lit floor or arm elsewhere in the image
    does not set it; None when no window shows a marker (contrast under 30 gray levels).

    Markers are the brightest things on their plate: a window whose peak stays well below the
    brightest window's (under half its contrast) holds no marker — a marker hidden by a gray
    arm — and does not pull the threshold down to the arm's gray."""
    gray = as_gray(image)
    H, W = gray.shape
    r = int(window_px)
    levels, peaks, floors = [], [], []
    for u, v in np.asarray(points, float).reshape(-1, 2):
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        x0, y0 = int(max(round(u) - r, 0)), int(max(round(v) - r, 0))
        patch = gray[y0:int(min(round(v) + r + 1, H)), x0:int(min(round(u) + r + 1, W))]
        if patch.size >= 9:
            lo, hi = np.percentile(patch, [10, 99.5])
            if hi - lo > 30:
                levels.append(0.5 * (lo + hi))
                peaks.append(hi)
                floors.append(lo)
    if not levels:
        return None
    peaks, floors, levels = np.array(peaks), np.array(floors), np.array(levels)
    keep = peaks - np.median(floors) >= 0.5 * (peaks.max() - np.median(floors))
    return float(np.median(levels[keep]))


def find_blobs(image: np.ndarray, config: DetectorConfig | None = None) -> np.ndarray:
    """All blobs in an image, unordered.

    Args:
        image: (H, W) grayscale.
        config: detector parameters (threshold, area limits).

    Returns:
        (K, 2) sub-pixel centroids (u, v) of the blobs whose area is within the limits, sorted by
        v then u so the result is deterministic.
    """
    config = config or DetectorConfig()
    gray = as_gray(image)
    n, labels, stats = _components(gray, config.threshold)
    background = background_level(gray, config.threshold)
    out = []
    for k in range(1, n):
        x, y, w, h, area = stats[k]
        if not (config.min_area <= area <= config.max_area):
            continue
        # A one-pixel margin around the bounding box holds the rim used by _centroid.
        x0, y0 = max(x - 1, 0), max(y - 1, 0)
        x1, y1 = min(x + w + 1, gray.shape[1]), min(y + h + 1, gray.shape[0])
        mask = labels[y0:y1, x0:x1] == k
        u, v = _centroid(gray[y0:y1, x0:x1], mask, background)
        out.append((u + x0, v + y0))
    pts = np.asarray(out, dtype=float).reshape(-1, 2)
    return pts[np.lexsort((pts[:, 0], pts[:, 1]))] if len(pts) else pts


def detect_markers(
    image: np.ndarray,
    predicted: np.ndarray,
    config: DetectorConfig | None = None,
) -> np.ndarray:
    """Ordered markers, each searched in a window around its prediction.

    Args:
        image: (H, W) grayscale.
        predicted: (M, 2) expected pixel positions, NaN for markers not expected in this image.
        config: detector parameters.

    Returns:
        (M, 2) sub-pixel centroids; NaN where no blob was found in the window, where the blob is
        cut by the image border, or where two markers claim the same blob.
    """
    config = config or DetectorConfig()
    gray = as_gray(image)
    predicted = np.asarray(predicted, dtype=float)
    if predicted.ndim != 2 or predicted.shape[1] != 2:
        raise ValueError(f"predicted: expected (M, 2), got shape {predicted.shape}")
    H, W = gray.shape
    r = int(config.window_px)
    out = np.full(predicted.shape, np.nan)
    for m, (pu, pv) in enumerate(predicted):
        if not (np.isfinite(pu) and np.isfinite(pv)):
            continue
        cu, cv_ = int(round(pu)), int(round(pv))
        x0, y0 = max(cu - r, 0), max(cv_ - r, 0)
        x1, y1 = min(cu + r + 1, W), min(cv_ + r + 1, H)
        if x1 - x0 < 3 or y1 - y0 < 3:
            continue
        patch = gray[y0:y1, x0:x1]
        n, labels, stats = _components(patch, config.threshold)
        best, best_d = -1, np.inf
        for k in range(1, n):
            x, y, w, h, area = stats[k]
            if not (config.min_area <= area <= config.max_area):
                continue
            # A blob touching the window edge is cut: its centroid would be biased. Unless the
            # window edge is the image edge, where the marker really is cut: reject as well.
            if x == 0 or y == 0 or x + w >= patch.shape[1] or y + h >= patch.shape[0]:
                continue
            bu = x + 0.5 * (w - 1) + x0
            bv = y + 0.5 * (h - 1) + y0
            d = np.hypot(bu - pu, bv - pv)
            if d < best_d:
                best, best_d = k, d
        if best < 0:
            continue
        # The centroid's pixels: the blob's box and the one-pixel rim _centroid grows it by
        # (the same sums as over the whole window, on fewer pixels).
        x, y, w, h, _ = stats[best]
        bx0, by0 = max(x - 1, 0), max(y - 1, 0)
        bx1, by1 = min(x + w + 1, patch.shape[1]), min(y + h + 1, patch.shape[0])
        mask = labels[by0:by1, bx0:bx1] == best
        u, v = _centroid(patch[by0:by1, bx0:bx1], mask, background_level(patch, config.threshold))
        out[m] = (u + bx0 + x0, v + by0 + y0)
    # Two predictions that landed on one blob: a merge (or a wrong prediction); keep neither.
    finite = np.isfinite(out).all(axis=1)
    idx = np.flatnonzero(finite)
    for a_i, a in enumerate(idx):
        for b in idx[a_i + 1 :]:
            if np.hypot(*(out[a] - out[b])) < config.merge_px:
                out[a] = np.nan
                out[b] = np.nan
    return out


def assign_blobs(blobs: np.ndarray, predicted: np.ndarray, max_distance: float) -> np.ndarray:
    """Order unordered blobs by matching them to predicted points (minimum total distance).

    Args:
        blobs: (K, 2) centroids, e.g. from :func:`find_blobs`.
        predicted: (M, 2) expected positions, NaN allowed.
        max_distance: matches farther than this (pixels) are rejected.

    Returns:
        (M, 2) the blob matched to each prediction, NaN where none.
    """
    from scipy.optimize import linear_sum_assignment

    blobs = np.asarray(blobs, dtype=float).reshape(-1, 2)
    predicted = np.asarray(predicted, dtype=float)
    out = np.full(predicted.shape, np.nan)
    rows = np.flatnonzero(np.isfinite(predicted).all(axis=1))
    if len(rows) == 0 or len(blobs) == 0:
        return out
    d = np.linalg.norm(predicted[rows, None, :] - blobs[None, :, :], axis=-1)
    big = 1e9
    cost = np.where(d <= max_distance, d, big)
    r_idx, c_idx = linear_sum_assignment(cost)
    for r_i, c_i in zip(r_idx, c_idx):
        if cost[r_i, c_i] < big:
            out[rows[r_i]] = blobs[c_i]
    return out


class MarkerTracker:
    """Follows ordered markers through a sequence of frames of one camera.

    Each frame's search windows are centred on a prediction when one is given (the model's),
    else on the last detection of that marker. A marker lost for one frame is searched again
    around its last known position.

    Args:
        initial: (M, 2) first positions (e.g. from a labelled first frame), NaN allowed.
        config: detector parameters.
    """

    def __init__(self, initial: np.ndarray, config: DetectorConfig | None = None) -> None:
        self.config = config or DetectorConfig()
        self.last = np.array(initial, dtype=float, copy=True)
        if self.last.ndim != 2 or self.last.shape[1] != 2:
            raise ValueError(f"initial: expected (M, 2), got shape {self.last.shape}")

    def update(self, image: np.ndarray, predicted: np.ndarray | None = None) -> np.ndarray:
        """Detect markers in ``image``; returns (M, 2), NaN where lost."""
        guess = self.last.copy()
        if predicted is not None:
            predicted = np.asarray(predicted, dtype=float)
            ok = np.isfinite(predicted).all(axis=1)
            guess[ok] = predicted[ok]
        found = detect_markers(image, guess, self.config)
        ok = np.isfinite(found).all(axis=1)
        self.last[ok] = found[ok]
        return found


# --- Disc ellipses and the perspective bias of their centroids --------------------------------
#
# A disc seen obliquely images to a filled ellipse whose centroid is the ellipse's centre, which is
# not the image of the disc's centre: the image of the centre is the pole of the plate's vanishing
# line with respect to the ellipse, c ≃ C⁻¹ l∞ (C the 3×3 conic). The bias grows with the disc's
# image size squared over distance (0.3–0.6 px for 12 mm discs at 0.5 m). The vanishing line comes
# from the plate's pose when it is known, or from the discs themselves: two coplanar circles share
# the images of the circular points, which lie on the vanishing line, so one degenerate member of
# the pencil C1 − λ C2 is the line pair {vanishing line, radical axis}.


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
    for m, (u, v) in enumerate(found):
        if not np.isfinite([u, v]).all():
            conics.append(None)
            continue
        cu, cv_ = int(round(u)), int(round(v))
        x0, y0 = max(cu - r, 0), max(cv_ - r, 0)
        x1, y1 = min(cu + r + 1, W), min(cv_ + r + 1, H)
        patch = gray[y0:y1, x0:x1]
        n, labels, stats = _components(patch, config.threshold)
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


# --- ArUco tags --------------------------------------------------------------------------------


def aruco_dictionary(name: str):
    """The OpenCV predefined dictionary ``name`` (e.g. ``"DICT_4X4_50"``); ValueError if unknown."""
    aruco = cv2.aruco
    key = str(name).upper()
    if not key.startswith("DICT_") or not hasattr(aruco, key):
        known = sorted(k for k in dir(aruco) if k.startswith("DICT_"))
        raise ValueError(f"unknown ArUco dictionary {name!r} (one of {', '.join(known)})")
    return aruco.getPredefinedDictionary(getattr(aruco, key))


def _diagonal_intersection(c: np.ndarray) -> np.ndarray:
    """(2,) intersection of the diagonals of a quadrilateral ``c (4, 2)``: the image of the
    square's centre under any homography, so unbiased under perspective."""
    h = np.c_[c, np.ones(4)]
    p = np.cross(np.cross(h[0], h[2]), np.cross(h[1], h[3]))
    return p[:2] / p[2]


_DETECTORS: dict[str, object] = {}
_TEMPLATES: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}

#: Template pixels per module and its white quiet zone (modules) for the tag refinement.
_TEMPLATE_CELL_PX = 8
_TEMPLATE_QUIET = 0.5


def _detector(dictionary: str):
    key = str(dictionary).upper()
    det = _DETECTORS.get(key)
    if det is None:
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
        det = cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), params)
        _DETECTORS[key] = det
    return det


def tag_template(dictionary: str, tag: int, cell_px: int = _TEMPLATE_CELL_PX,
                 quiet: float = _TEMPLATE_QUIET) -> tuple[np.ndarray, np.ndarray]:
    """The ideal image of one tag and its outer corners.

    Args:
        dictionary: OpenCV predefined dictionary name.
        tag: the tag's id.
        cell_px: template pixels per module (module edges fall on pixel edges: no aliasing).
        quiet: white margin around the tag's black border, in modules.

    Returns:
        ``(template (S, S) float32 in 0–255, corners (4, 2) float32)``: the tag's outer corners in
        the template's pixels, in OpenCV's corner order (top-left, top-right, bottom-right,
        bottom-left of the tag itself).
    """
    key = (str(dictionary).upper(), int(tag))
    if key not in _TEMPLATES or cell_px != _TEMPLATE_CELL_PX or quiet != _TEMPLATE_QUIET:
        d = aruco_dictionary(dictionary)
        n = d.markerSize + 2
        bits = cv2.aruco.generateImageMarker(d, int(tag), n)
        q = int(round(quiet * cell_px))
        t = np.full((n * cell_px + 2 * q,) * 2, 255, np.float32)
        t[q:q + n * cell_px, q:q + n * cell_px] = cv2.resize(bits, (n * cell_px,) * 2, interpolation=cv2.INTER_NEAREST)
        a, b = q - 0.5, q + n * cell_px - 0.5  # pixel centres at integers: edges at half-integers
        out = (t, np.array([[a, a], [b, a], [b, b], [a, b]], np.float32))
        if cell_px != _TEMPLATE_CELL_PX or quiet != _TEMPLATE_QUIET:
            return out
        _TEMPLATES[key] = out
    return _TEMPLATES[key]


def refine_tag_corners(gray: np.ndarray, corners: np.ndarray, dictionary: str, tag: int, *,
                       min_correlation: float = 0.8, max_shift_px: float = 3.0) -> np.ndarray | None:
    """A tag's corners from the homography that best maps its ideal pattern onto the image.

    The contour corners OpenCV returns come from four line fits to the thresholded outline: a
    tenth of a pixel of noise each, correlated along a trial motion, which a model then learns
    as if it were the plate's motion. Aligning the whole pattern instead (every module edge, by
    enhanced correlation, ``cv2.findTransformECC`` with a homography, started from the contour
    corners) uses all of the tag's edges and is invariant to its brightness and contrast.

    Args:
        gray: (H, W) uint8 image.
        corners: (4, 2) the tag's corners from the detector, OpenCV's order.
        dictionary, tag: which pattern to align.
        min_correlation: alignments whose correlation with the template ends below this (a
            partly hidden tag, a glare) are rejected.
        max_shift_px: rejected too when a corner moves farther than this from its start.

    Returns:
        (4, 2) refined corners, or None when the alignment fails or is rejected.
    """
    template, tc = tag_template(dictionary, tag)
    corners = np.asarray(corners, float).reshape(4, 2)
    H_img, W_img = gray.shape
    pad = 6
    x0, y0 = np.floor(corners.min(axis=0)).astype(int) - pad
    x1, y1 = np.ceil(corners.max(axis=0)).astype(int) + pad + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W_img), min(y1, H_img)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    patch = gray[y0:y1, x0:x1].astype(np.float32)
    H0 = cv2.getPerspectiveTransform(tc, (corners - [x0, y0]).astype(np.float32))
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-6)
    try:
        rho, H = cv2.findTransformECC(template, patch, H0.astype(np.float32), cv2.MOTION_HOMOGRAPHY, criteria, None, 5)
    except cv2.error:  # no convergence, or a degenerate warp
        return None
    if not np.isfinite(H).all() or rho < min_correlation:
        return None
    out = cv2.perspectiveTransform(tc[None].astype(np.float64), H.astype(np.float64))[0] + [x0, y0]
    if np.hypot(*(out - corners).T).max() > max_shift_px:
        return None
    return out


def detect_tags(image: np.ndarray, dictionary: str, ids, *, refine: str = "template") -> np.ndarray:
    """Ordered ArUco tags: marker i is the tag with id ``ids[i]``, its point the intersection
    of its diagonals (unbiased under perspective).

    Args:
        image: (H, W) grayscale or (H, W, 3).
        dictionary: OpenCV predefined dictionary name, e.g. ``"DICT_4X4_50"``.
        ids: (M,) tag ids.
        refine: ``"template"`` (default): corners from aligning the tag's whole pattern
            (:func:`refine_tag_corners`; 0.02 px spread on the recorded webcam images against
            0.10 px for contour corners), falling back to the contour corners where the alignment
            is rejected; ``"contour"``: OpenCV's contour corners only. (AprilTag corner
            refinement is biased by ~0.5 px and is not offered.)

    Returns:
        (M, 2) tag centres in pixels, NaN where a tag is not found or found more than once.
    """
    if refine not in ("template", "contour"):
        raise ValueError(f"refine: expected 'template' or 'contour', got {refine!r}")
    gray = np.asarray(image)
    if gray.ndim == 3:
        gray = cv2.cvtColor(gray[..., :3].astype(np.uint8), cv2.COLOR_RGB2GRAY)
    if gray.ndim != 2:
        raise ValueError(f"image: expected (H, W) grayscale, got shape {gray.shape}")
    if gray.dtype != np.uint8:
        gray = np.clip(gray, 0, 255).astype(np.uint8)
    ids = [int(i) for i in ids]
    corners, found_ids, _ = _detector(dictionary).detectMarkers(gray)
    out = np.full((len(ids), 2), np.nan)
    if found_ids is None:
        return out
    found_ids = found_ids.ravel()
    for m, tag in enumerate(ids):
        hits = np.flatnonzero(found_ids == tag)
        if len(hits) == 1:  # two tags with one id: neither can be trusted
            c = corners[hits[0]].reshape(4, 2).astype(float)
            if refine == "template":
                c = refine_tag_corners(gray, c, dictionary, tag)
                if c is None:
                    c = corners[hits[0]].reshape(4, 2).astype(float)
            out[m] = _diagonal_intersection(c)
    return out
