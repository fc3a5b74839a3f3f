"""ArUco tag markers (docs/method.md §7): each tag found by OpenCV and its corners refined
against the tag's own template; the marker is the intersection of the tag's diagonals."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["aruco_dictionary", "detect_tags", "tag_template", "refine_tag_corners"]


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
