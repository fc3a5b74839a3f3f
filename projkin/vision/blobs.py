"""Marker detection: bright blobs on a dark background, found by threshold and measured by a
sub-pixel, intensity-weighted centroid.

The same code serves a real rig and the simulator's rendered images. Markers are ordered: the
caller says where each marker should be (its *prediction*: the previous frame's detection while
tracking, or the model's once a model exists, docs/method.md §7 — what the camera measures, lens
distortion included: `projkin.geometry.kinematics.predict_images`, not the pinhole `predict`) and the
detector looks for it inside a window around that point. Missing markers are NaN, never a guess.

Conventions: images are ``(H, W)`` grayscale (uint8 or float); pixel coordinates are ``(u, v)``
with u right and v down, the centre of the top-left pixel at ``(0, 0)``.

Discs (their perspective-corrected centres) are in `discs`, ArUco tags in `tags`.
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


def connected_components(patch: np.ndarray, threshold: float):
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
        patch = gray[y0 : int(min(round(v) + r + 1, H)), x0 : int(min(round(u) + r + 1, W))]
        if patch.size >= 9:
            lo, hi = np.percentile(patch, [10, 99.5])
            if hi - lo > 30:
                levels.append(0.5 * (lo + hi))
                peaks.append(hi)
                floors.append(lo)
    if not levels:
        return None
    p, fl, lv = np.array(peaks), np.array(floors), np.array(levels)
    keep = p - np.median(fl) >= 0.5 * (p.max() - np.median(fl))
    return float(np.median(lv[keep]))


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
    n, labels, stats = connected_components(gray, config.threshold)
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
        n, labels, stats = connected_components(patch, config.threshold)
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
    for r_i, c_i in zip(r_idx, c_idx, strict=True):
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
