"""ArUco tag markers (docs/method.md §7): each tag found by OpenCV and its corners refined
against the tag's own template; the marker is the intersection of the tag's diagonals. Through
motion blur, `TagTracker` finds a tag the decoder loses by its dark mass near where it must be."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

__all__ = [
    "aruco_dictionary",
    "detect_tags",
    "find_tags",
    "tag_corners",
    "tag_template",
    "refine_tag_corners",
    "TagTracker",
]

#: The dictionaries :func:`find_tags` tries, in order: each family's smallest first (its tags are
#: the first ones of the family's larger dictionaries).
COMMON_DICTIONARIES = (
    "DICT_4X4_50",
    "DICT_5X5_50",
    "DICT_6X6_50",
    "DICT_7X7_50",
    "DICT_ARUCO_ORIGINAL",
    "DICT_4X4_1000",
    "DICT_5X5_1000",
    "DICT_6X6_1000",
    "DICT_7X7_1000",
)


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


def tag_template(
    dictionary: str, tag: int, cell_px: int = _TEMPLATE_CELL_PX, quiet: float = _TEMPLATE_QUIET
) -> tuple[np.ndarray, np.ndarray]:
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
        t[q : q + n * cell_px, q : q + n * cell_px] = cv2.resize(
            bits, (n * cell_px,) * 2, interpolation=cv2.INTER_NEAREST
        )
        a, b = q - 0.5, q + n * cell_px - 0.5  # pixel centres at integers: edges at half-integers
        out = (t, np.array([[a, a], [b, a], [b, b], [a, b]], np.float32))
        if cell_px != _TEMPLATE_CELL_PX or quiet != _TEMPLATE_QUIET:
            return out
        _TEMPLATES[key] = out
    return _TEMPLATES[key]


def refine_tag_corners(
    gray: np.ndarray,
    corners: np.ndarray,
    dictionary: str,
    tag: int,
    *,
    min_correlation: float = 0.8,
    max_shift_px: float = 3.0,
) -> np.ndarray | None:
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
        # OpenCV's stubs want a mask array with gaussFiltSize; None (no mask) is what the C++ takes
        rho, H = cv2.findTransformECC(  # type: ignore[call-overload]
            template, patch, H0.astype(np.float32), cv2.MOTION_HOMOGRAPHY, criteria, None, 5
        )
    except cv2.error:  # no convergence, or a degenerate warp
        return None
    if not np.isfinite(H).all() or rho < min_correlation:
        return None
    out = cv2.perspectiveTransform(tc[None].astype(np.float64), H.astype(np.float64))[0] + [x0, y0]
    if np.hypot(*(out - corners).T).max() > max_shift_px:
        return None
    return out


def _gray_u8(image: np.ndarray) -> np.ndarray:
    """(H, W) uint8 of a grayscale or (H, W, 3) image; ValueError otherwise."""
    gray = np.asarray(image)
    if gray.ndim == 3:
        gray = cv2.cvtColor(gray[..., :3].astype(np.uint8), cv2.COLOR_RGB2GRAY)
    if gray.ndim != 2:
        raise ValueError(f"image: expected (H, W) grayscale, got shape {gray.shape}")
    if gray.dtype != np.uint8:
        gray = np.clip(gray, 0, 255).astype(np.uint8)
    return gray


def tag_corners(image: np.ndarray, dictionary: str, ids, *, refine: str = "template") -> np.ndarray:
    """(M, 4, 2) the corners of tag ``ids[i]`` in OpenCV's order, NaN where a tag is not found
    or found more than once; ``refine`` as in :func:`detect_tags`."""
    if refine not in ("template", "contour"):
        raise ValueError(f"refine: expected 'template' or 'contour', got {refine!r}")
    gray = _gray_u8(image)
    ids = [int(i) for i in ids]
    corners, found_ids, _ = _detector(dictionary).detectMarkers(gray)
    out = np.full((len(ids), 4, 2), np.nan)
    if found_ids is None:
        return out
    found_ids = found_ids.ravel()
    for m, tag in enumerate(ids):
        hits = np.flatnonzero(found_ids == tag)
        if len(hits) == 1:  # two tags with one id: neither can be trusted
            c = corners[hits[0]].reshape(4, 2).astype(float)
            if refine == "template":
                refined = refine_tag_corners(gray, c, dictionary, tag)
                c = c if refined is None else refined
            out[m] = c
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
    corners = tag_corners(image, dictionary, ids, refine=refine)
    out = np.full((len(corners), 2), np.nan)
    for m in np.flatnonzero(np.isfinite(corners).all(axis=(1, 2))):
        out[m] = _diagonal_intersection(corners[m])
    return out


def find_tags(image: np.ndarray, dictionaries=COMMON_DICTIONARIES) -> tuple[str, list[int]] | None:
    """The first of ``dictionaries`` whose tags ``image`` shows: ``(dictionary, sorted ids)``, or
    None when it shows none (e.g. disc markers). For telling what kind of markers an image holds."""
    gray = _gray_u8(image)
    for name in dictionaries:
        _, found, _ = _detector(name).detectMarkers(gray)
        if found is not None and len(found):
            return name, sorted({int(i) for i in np.ravel(found)})
    return None


# --------------------------------------------------------------------------------------------
# Tags through motion blur


def _shifted(image: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``image`` (float32) translated by ``d`` (2,) pixels, bilinear, borders replicated."""
    M = np.array([[1, 0, d[0]], [0, 1, d[1]]], np.float32)
    return cv2.warpAffine(
        image, M, (image.shape[1], image.shape[0]), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )


def blurred_template(
    sharp: np.ndarray, A: np.ndarray, quad: np.ndarray, blur: np.ndarray, margin: int = 3
) -> tuple[np.ndarray, np.ndarray] | None:
    """What a tag looks like now, blurred: the sharp image moved by ``A`` and smeared along
    ``blur``.

    Args:
        sharp: (H, W) the last image in which the tags were decoded.
        A: (2, 3) affine map from that image to now (mid-exposure).
        quad: (4, 2) the tag's corners now (mid-exposure).
        blur: (2,) the tag's image motion over the exposure.
        margin: pixels of the plate around the tag kept in the template.

    Returns:
        ``(template (h, w) float32, top-left (2,) of the template in the image)``, or None at
        the image border.
    """
    H, W = sharp.shape
    blur = np.asarray(blur, float)
    pts = np.vstack([quad - 0.5 * blur, quad + 0.5 * blur])
    x0, y0 = np.floor(pts.min(axis=0) - margin).astype(int)
    x1, y1 = np.ceil(pts.max(axis=0) + margin).astype(int) + 1
    pad = int(np.ceil(np.abs(blur).max() / 2)) + 2
    if x0 - pad < 0 or y0 - pad < 0 or x1 + pad > W or y1 + pad > H:
        return None
    A_patch = np.asarray(A, np.float64).copy()
    A_patch[:, 2] -= [x0 - pad, y0 - pad]
    patch = cv2.warpAffine(
        sharp.astype(np.float32),
        A_patch,
        (x1 - x0 + 2 * pad, y1 - y0 + 2 * pad),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    n = max(2, int(np.ceil(np.hypot(*blur))) + 1)
    smear: np.ndarray = np.zeros_like(patch)
    for k in range(n):  # the exposure, uniform
        smear += _shifted(patch, (k / (n - 1) - 0.5) * blur)
    smear = smear / np.float32(n)
    return smear[pad : pad + y1 - y0, pad : pad + x1 - x0].astype(np.float32), np.array([x0, y0], float)


def _peak(R: np.ndarray) -> tuple[np.ndarray, float]:
    """(sub-pixel (x, y) of the maximum of R, its value): a parabola through the peak and its
    neighbours on each axis."""
    _, best, _, (px, py) = cv2.minMaxLoc(R)

    def vertex(a, b, c):
        d = a - 2.0 * b + c
        return 0.0 if d >= 0 else 0.5 * (a - c) / d

    dx = vertex(R[py, px - 1], R[py, px], R[py, px + 1]) if 0 < px < R.shape[1] - 1 else 0.0
    dy = vertex(R[py - 1, px], R[py, px], R[py + 1, px]) if 0 < py < R.shape[0] - 1 else 0.0
    return np.array([px + dx, py + dy]), float(best)


@dataclass
class TagTracker:
    """ArUco tags from image to image, through motion blur.

    Each image, the decoder finds what it can (:func:`tag_corners`). A tag it loses — blurred
    past decoding by fast motion — is looked for near where it must be (``predicted``: e.g. the
    model's prediction) by correlation with what it must look like: the last image in which the
    tags were decoded, moved onto the predictions by the affine map of the tags' centres (the
    plate's rotation and foreshortening to first order) and smeared along the tag's image motion
    over the exposure (``motion_px``). A uniform smear is the exposure's average, so the match
    is the tag's centre at mid-exposure (docs/method.md §5). On the simulator's renders at
    10–17 px of blur the decoder finds at most 2 of 8 tags and the tracker the others, to a median
    of 0.1–0.5 px from mid-exposure (a few to 1–3 px: the correlation is flat along the blur).

    Args:
        dictionary: OpenCV predefined dictionary name.
        ids: (M,) the tags' ids, marker i being tag ``ids[i]``.
        min_correlation: matches below this normalised correlation are rejected.
    """

    dictionary: str
    ids: tuple
    min_correlation: float = 0.7
    _sharp: np.ndarray | None = field(default=None, repr=False)  # the last image with decoded tags
    _corners: np.ndarray | None = field(default=None, repr=False)  # (M, 4, 2) there, NaN if not seen

    def __post_init__(self):
        self.ids = tuple(int(i) for i in self.ids)
        aruco_dictionary(self.dictionary)  # ValueError for an unknown one
        if not 0.0 < self.min_correlation <= 1.0:
            raise ValueError(f"min_correlation: expected a number in (0, 1], got {self.min_correlation!r}")

    def find(
        self, image: np.ndarray, predicted: np.ndarray | None = None, motion_px: np.ndarray | None = None
    ) -> np.ndarray:
        """(M, 2) tag centres, NaN where neither decoded nor matched.

        Args:
            image: (H, W) grayscale (or (H, W, 3)).
            predicted: (M, 2) where each tag is now, at mid-exposure (NaN: unknown); None:
                decode only.
            motion_px: (M, 2) each tag's image motion over the exposure (the blur); None: 0.
        """
        gray = _gray_u8(image)
        corners = tag_corners(gray, self.dictionary, self.ids)
        found = np.isfinite(corners).all(axis=(1, 2))
        out = np.full((len(self.ids), 2), np.nan)
        for m in np.flatnonzero(found):
            out[m] = _diagonal_intersection(corners[m])
        if predicted is not None and self._sharp is not None and self._corners is not None and not found.all():
            predicted = np.asarray(predicted, float)
            if predicted.shape != out.shape:
                raise ValueError(f"predicted: expected shape {out.shape}, got {predicted.shape}")
            blur = np.zeros(out.shape) if motion_px is None else np.nan_to_num(np.asarray(motion_px, float))
            if blur.shape != out.shape:
                raise ValueError(f"motion_px: expected shape {out.shape}, got {blur.shape}")
            self._match(self._sharp, self._corners, gray, predicted, blur, found, out)
        if found.sum() >= 3:  # a sharp view: the reference of later matches
            self._sharp, self._corners = gray, corners
        return out

    def _match(
        self,
        sharp: np.ndarray,
        corners: np.ndarray,
        gray: np.ndarray,
        predicted: np.ndarray,
        blur: np.ndarray,
        found: np.ndarray,
        out: np.ndarray,
    ) -> None:
        """Fill ``out`` for the tags lost in ``gray`` by matching their blurred templates, made from
        the reference view ``sharp`` and its tags' ``corners`` (M, 4, 2)."""
        seen = np.isfinite(corners).all(axis=(1, 2))
        before = np.array(
            [_diagonal_intersection(c) if ok else (np.nan, np.nan) for c, ok in zip(corners, seen, strict=True)]
        )
        pairs = seen & np.isfinite(predicted).all(axis=1)
        if pairs.sum() < 3:
            return  # no map of the plate from the old view to this one
        A, _ = cv2.estimateAffine2D(before[pairs].astype(np.float32), predicted[pairs].astype(np.float32))
        if A is None or not np.isfinite(A).all():
            return
        for m in np.flatnonzero(~found & pairs):
            quad = cv2.transform(corners[m][None].astype(np.float32), A)[0].astype(float)
            made = blurred_template(sharp, A, quad, blur[m])
            if made is None:
                continue
            template, top_left = made
            reach = int(np.ceil(0.5 * np.hypot(*blur[m]))) + 4  # how far the prediction may be off
            h, w = template.shape
            x0, y0 = np.round(top_left).astype(int) - reach
            x1, y1 = x0 + w + 2 * reach, y0 + h + 2 * reach
            if x0 < 0 or y0 < 0 or x1 > gray.shape[1] or y1 > gray.shape[0]:
                continue
            R = cv2.matchTemplate(gray[y0:y1, x0:x1].astype(np.float32), template, cv2.TM_CCOEFF_NORMED)
            at, score = _peak(R)
            if score >= self.min_correlation:
                out[m] = predicted[m] + (np.array([x0, y0], float) + at - top_left)
