"""Marker detection: sub-pixel accuracy, windows, missing and merged markers, tracking."""

from __future__ import annotations

import numpy as np
import pytest

from helpers.data import ARUCO, needs_aruco
from projkin.vision.blobs import (
    DetectorConfig,
    MarkerTracker,
    assign_blobs,
    detect_markers,
    find_blobs,
)


def disc_image(centres, radius=4.0, size=(480, 360), noise=0.0, seed=0):
    """Dark image with anti-aliased white discs (analytic pixel coverage)."""
    W, H = size
    img = np.full((H, W), 16.0)
    ys, xs = np.mgrid[0:H, 0:W]
    for u, v in centres:
        cover = np.clip(radius + 0.5 - np.hypot(xs - u, ys - v), 0.0, 1.0)
        img = np.maximum(img, 245.0 * cover)
    if noise:
        img += np.random.default_rng(seed).normal(0, noise, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


CENTRES = np.array([[50.3, 40.7], [120.55, 60.21], [200.9, 180.05], [260.12, 100.5]])


def test_subpixel_accuracy_without_noise():
    img = disc_image(CENTRES)
    found = detect_markers(img, CENTRES + 2.0)
    assert np.abs(found - CENTRES).max() < 0.03


def test_accuracy_with_sensor_noise():
    rng = np.random.default_rng(1)
    errs = []
    for seed in range(10):
        c = CENTRES + rng.uniform(-0.5, 0.5, CENTRES.shape)
        found = detect_markers(disc_image(c, noise=3.0, seed=seed), c)
        errs.append(found - c)
    rms = np.sqrt(np.mean(np.square(errs)))
    assert rms < 0.1


def test_missing_and_unexpected_markers_are_nan():
    img = disc_image(CENTRES[:3])
    pred = CENTRES.copy()
    pred[1] = np.nan  # not expected: not searched
    found = detect_markers(img, pred)
    assert np.isnan(found[1]).all()
    assert np.isnan(found[3]).all()  # expected but absent
    assert np.isfinite(found[[0, 2]]).all()


def test_marker_cut_by_border_is_rejected():
    img = disc_image([[1.0, 100.0]])
    assert np.isnan(detect_markers(img, [[1.0, 100.0]])).all()


def test_two_predictions_on_one_blob_are_both_rejected():
    img = disc_image([[100.0, 100.0]])
    found = detect_markers(img, [[99.0, 100.0], [101.0, 100.0]])
    assert np.isnan(found).all()


def test_window_limits_the_search():
    img = disc_image([[100.0, 100.0]])
    cfg = DetectorConfig(window_px=10)
    assert np.isnan(detect_markers(img, [[140.0, 100.0]], cfg)).all()
    assert np.isfinite(detect_markers(img, [[103.0, 100.0]], cfg)).all()


def test_find_blobs_and_assign():
    img = disc_image(CENTRES)
    blobs = find_blobs(img)
    assert blobs.shape == (4, 2)
    shuffled = CENTRES[[2, 0, 3, 1]] + 1.5
    ordered = assign_blobs(blobs, shuffled, max_distance=5.0)
    assert np.abs(ordered - CENTRES[[2, 0, 3, 1]]).max() < 0.03
    far = assign_blobs(blobs, CENTRES + 50.0, max_distance=5.0)
    assert np.isnan(far).all()


def test_tracker_follows_motion_and_uses_predictions():
    path = CENTRES[None] + np.linspace(0, 30, 10)[:, None, None] * np.array([1.0, 0.5])
    tracker = MarkerTracker(path[0])
    for c in path[1:]:
        found = tracker.update(disc_image(c))
        assert np.abs(found - c).max() < 0.05
    # A jump larger than the window is found again only through a prediction.
    jump = path[-1] + 60.0
    assert np.isnan(tracker.update(disc_image(jump))).all()
    assert np.abs(tracker.update(disc_image(jump), predicted=jump + 1.0) - jump).max() < 0.05


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="predicted"):
        detect_markers(np.zeros((10, 10), np.uint8), np.zeros(3))
    with pytest.raises(ValueError, match="image"):
        detect_markers(np.zeros((10,), np.uint8), np.zeros((1, 2)))


# --- perspective bias of disc centroids, ArUco tags ----------------------------------------------

import cv2  # noqa: E402

from projkin.vision.discs import (  # noqa: E402
    conic_centre, detect_discs, pole, vanishing_line_from_discs, vanishing_line_from_plane,
)
from projkin.vision.tags import detect_tags  # noqa: E402


def _plate_view(distance: float, tilt_deg: float = 50.0):
    """A camera (f = 1200 px, 1024×768) looking at a plate tilted by ``tilt_deg``, ``distance`` away."""
    K = np.array([[1200.0, 0, 511.5], [0, 1200.0, 383.5], [0, 0, 1]])
    t = np.deg2rad(tilt_deg)
    R = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])  # plate → camera
    P = K @ np.c_[np.eye(3), np.zeros(3)]
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [0.02, -0.01, distance]
    return P, T


def _draw_plate(P, T, centres, radius, size=(1024, 768), ss=8):
    """Discs of ``radius`` at plate points ``centres (M, 2)``, exactly projected and anti-aliased
    by supersampling; returns the image and the true images of the centres."""
    W, H = size
    big = np.zeros((H * ss, W * ss), np.uint8)
    H3 = P @ T[:, [0, 1, 3]]
    truth = []
    for c in centres:
        a = np.linspace(0, 2 * np.pi, 720, endpoint=False)
        rim = np.c_[c[0] + radius * np.cos(a), c[1] + radius * np.sin(a), np.ones_like(a)] @ H3.T
        rim = rim[:, :2] / rim[:, 2:]
        # supersampled pixel centres: full-res (u, v) ↔ ss·(u + 0.5) − 0.5
        pts = np.round(((rim + 0.5) * ss - 0.5) * 16).astype(np.int32)
        cv2.fillPoly(big, [pts], 255, cv2.LINE_8, shift=4)
        t = H3 @ [c[0], c[1], 1.0]
        truth.append(t[:2] / t[2])
    img = cv2.resize(big.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)
    return 10.0 + img * (235.0 / 255.0), np.array(truth)


PLATE = np.array([[-0.05, -0.05], [0.05, -0.05], [0.05, 0.05], [-0.05, 0.05]])


def test_vanishing_line_and_pole_on_exact_conics():
    P, T = _plate_view(0.5)
    H3 = P @ T[:, [0, 1, 3]]
    Hi = np.linalg.inv(H3)
    conics, truth = [], []
    for c in PLATE:
        Cp = np.array([[1, 0, -c[0]], [0, 1, -c[1]], [-c[0], -c[1], c @ c - 0.012 ** 2]])
        conics.append(Hi.T @ Cp @ Hi)
        t = H3 @ [c[0], c[1], 1.0]
        truth.append(t[:2] / t[2])
    truth = np.array(truth)
    bias = np.array([conic_centre(C) for C in conics]) - truth
    assert np.hypot(*bias.T).min() > 0.2  # the ellipse centre is not the disc's centre
    l_pose = vanishing_line_from_plane(P, T[:3, 2])
    l_auto = vanishing_line_from_discs(conics)
    for line in (l_pose, l_auto):
        assert np.allclose([pole(C, line) for C in conics], truth, atol=1e-6)
    assert vanishing_line_from_discs(conics[:1]) is None
    with pytest.raises(ValueError, match="P"):
        vanishing_line_from_plane(np.eye(3), [0, 0, 1])


@pytest.mark.parametrize("distance", [0.5, 1.5])
def test_disc_bias_correction_on_images(distance):
    """Discs of 12 mm on a plate tilted 50°: the plain centroid is biased (0.3+ px at 0.5 m); the
    corrected centre is within 0.05 px, with the vanishing line estimated from the discs."""
    P, T = _plate_view(distance)
    img, truth = _draw_plate(P, T, PLATE, 0.012)
    img = img + np.random.default_rng(0).normal(0, 2.0, img.shape)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7)
    cfg = DetectorConfig(threshold=120.0, window_px=60)
    raw = detect_discs(img, truth, cfg, vanishing_line=None)
    auto = detect_discs(img, truth, cfg)
    pose = detect_discs(img, truth, cfg, vanishing_line=vanishing_line_from_plane(P, T[:3, 2]))
    e_raw, e_auto, e_pose = (np.hypot(*(p - truth).T) for p in (raw, auto, pose))
    if distance == 0.5:
        assert np.median(e_raw) > 0.2, e_raw
    assert np.median(e_auto) < 0.05, e_auto
    assert np.median(e_pose) < 0.05, e_pose
    with pytest.raises(ValueError, match="vanishing_line"):
        detect_discs(img, truth, cfg, vanishing_line="guess")


def _tag_image(ids, centres, size_px=60, shape=(240, 320)):
    img = np.full(shape, 255, np.uint8)
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    for tag, (u, v) in zip(ids, centres):
        m = cv2.aruco.generateImageMarker(d, tag, size_px)
        img[v - size_px // 2:v + size_px // 2, u - size_px // 2:u + size_px // 2] = m
    return img


def test_tags_by_id_with_missing_and_duplicate_ids():
    img = _tag_image([3, 7, 7], [(60, 60), (200, 60), (200, 170)])
    found = detect_tags(img, "DICT_4X4_50", [3, 7, 21])
    # tag 3 centre: a 60 px tag at rows/cols 30..89 has its centre at 59.5
    assert np.allclose(found[0], [59.5, 59.5], atol=0.2)
    assert np.isnan(found[1]).all()  # two tags with id 7: neither is trusted
    assert np.isnan(found[2]).all()  # not in the image
    with pytest.raises(ValueError, match="unknown ArUco dictionary"):
        detect_tags(img, "DICT_9X9_1", [3])


@needs_aruco
def test_tags_on_recorded_images_against_truth():
    """The recorded ArUco folder (rendered outside the project): median error ≤ 0.2 px, ≥ 95 % found."""
    import json

    index = json.loads((ARUCO / "index.json").read_text())
    truth = json.loads((ARUCO / "truth.json").read_text())
    errs = []
    for s, t in list(zip(index["samples"], truth["samples"]))[::3]:
        for cam in ("left", "right"):
            img = cv2.imread(str(ARUCO / s[cam]), cv2.IMREAD_GRAYSCALE)
            found = detect_tags(img, index["markers"]["aruco"], index["markers"]["ids"])
            errs.append(np.hypot(*(found - np.array(t[cam], float)).T))
    e = np.concatenate(errs)
    assert np.isfinite(e).mean() >= 0.95
    assert np.nanmedian(e) <= 0.2


def _warped_tag(tag: int, H: np.ndarray, shape=(160, 200), s: int = 8, blur: float = 0.7, noise: float = 2.0,
                rng=None) -> np.ndarray:
    """Tag ``tag`` (DICT_4X4_50, 1 px = 1 unit of its 6-module square [0, 6]², white around)
    seen through the homography ``H`` (tag units → image pixels), supersampled ``s``×."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    cell = 40
    bits = cv2.aruco.generateImageMarker(d, tag, 6 * cell)
    src = np.full((8 * cell, 8 * cell), 255, np.uint8)
    src[cell:7 * cell, cell:7 * cell] = bits
    # src pixel p (centres at integers) is tag unit (p + 0.5) / cell - 1
    A = np.array([[1.0 / cell, 0, 0.5 / cell - 1], [0, 1.0 / cell, 0.5 / cell - 1], [0, 0, 1]])
    S = np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1]])  # image → supersampled
    hi = cv2.warpPerspective(src, S @ H @ A, (shape[1] * s, shape[0] * s), flags=cv2.INTER_LINEAR,
                             borderValue=255)
    img = cv2.resize(hi.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    img = cv2.GaussianBlur(img, (0, 0), blur) * 0.8 + 20  # contrast and level of a camera, not 0–255
    img += (rng or np.random.default_rng(0)).normal(0, noise, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_tag_centre_from_the_whole_pattern_under_perspective():
    """A 4×4 tag seen obliquely (known homography, blur, noise): the pattern alignment puts its
    centre within 0.05 px of the truth, several times closer than the contour corners."""
    rng = np.random.default_rng(4)
    errs = {"template": [], "contour": []}
    for k in range(6):
        a, b = rng.uniform(-0.4, 0.4, 2)
        H = np.array([[9.0 * np.cos(a), -9.0 * np.sin(a), 70.0 + 7 * k], [9.0 * np.sin(a) * 0.6, 7.0 * np.cos(a), 50.0],
                      [0.004 * b, 0.003, 1.0]])
        img = _warped_tag(3, H, rng=rng)
        truth = H @ [3.0, 3.0, 1.0]
        truth = truth[:2] / truth[2]
        for mode in errs:
            found = detect_tags(img, "DICT_4X4_50", [3], refine=mode)[0]
            errs[mode].append(np.hypot(*(found - truth)))
    assert np.isfinite(errs["template"]).all() and np.isfinite(errs["contour"]).all()
    assert np.median(errs["template"]) < 0.05, errs
    assert np.median(errs["template"]) < 0.5 * np.median(errs["contour"]), errs
    with pytest.raises(ValueError, match="refine"):
        detect_tags(img, "DICT_4X4_50", [3], refine="apriltag")


def test_tag_refinement_rejects_a_pattern_that_does_not_match():
    """Aligning the wrong tag's pattern ends with a low correlation: rejected (None), not moved."""
    from projkin.vision.tags import refine_tag_corners

    H = np.array([[9.0, 0.5, 60.0], [-0.3, 8.5, 40.0], [0.001, 0.002, 1.0]])
    img = _warped_tag(3, H)
    corners = cv2.perspectiveTransform(np.array([[[0, 0], [6, 0], [6, 6], [0, 6]]], np.float64), H)[0]
    good = refine_tag_corners(img, corners + 0.3, "DICT_4X4_50", 3)
    assert good is not None and np.abs(good - corners).max() < 0.1
    assert refine_tag_corners(img, corners, "DICT_4X4_50", 21) is None


def test_local_threshold_ignores_a_window_whose_marker_is_hidden_by_a_gray_arm():
    """Three windows see a hidden marker (black plate and a gray arm across it), one a white disc:
    the threshold stays between black and white above the arm's gray, so the arm is no marker."""
    from projkin.vision.blobs import local_threshold

    img = np.full((200, 400), 10, np.uint8)
    cv2.circle(img, (50, 100), 6, 240, -1)
    for u in (150, 250, 350):
        img[80:200, u - 30:u + 5] = 100  # the arm's gray over where the marker would be
    pts = np.array([[50, 100], [150, 100], [250, 100], [350, 100]], float)
    level = local_threshold(img, pts, 24)
    assert 100 < level < 240, level
    found = detect_markers(img, pts, DetectorConfig(threshold=level, window_px=24))
    assert np.allclose(found[0], [50, 100], atol=0.1) and np.isnan(found[1:]).all()


def test_background_median_from_the_histogram_is_numpys_median():
    from projkin.vision.blobs import background_level

    rng = np.random.default_rng(5)
    for n in (1, 2, 7, 50, 2401):
        patch = rng.integers(0, 256, n).astype(np.uint8).reshape(-1, 1)
        for threshold in (-1.0, 0.0, 40.5, 110.0, 255.0, 300.0):
            dark = patch[patch <= threshold]
            want = float(np.median(dark)) if dark.size else 0.0
            assert background_level(patch, threshold) == want
            assert background_level(patch.astype(float), threshold) == want  # the general path


def test_centroids_are_those_of_the_whole_window():
    """Centroid sums over the blob's box and rim are the window's sums (noise and a near
    neighbour in the window included)."""
    import cv2

    centres = np.array([[60.3, 50.7], [71.8, 52.2], [200.9, 180.05]])
    img = disc_image(centres, noise=3.0, seed=2)
    cfg = DetectorConfig()
    found = detect_markers(img, centres, cfg)
    r = cfg.window_px
    for (pu, pv), (fu, fv) in zip(centres, found):
        x0, y0 = int(round(pu)) - r, int(round(pv)) - r
        patch = img[y0:y0 + 2 * r + 1, x0:x0 + 2 * r + 1]
        n, labels, stats, _ = cv2.connectedComponentsWithStats((patch > cfg.threshold).astype(np.uint8), connectivity=8)
        k = 1 + int(np.argmin([np.hypot(*(stats[i, :2] + 0.5 * (stats[i, 2:4] - 1) - (pu - x0, pv - y0)))
                               for i in range(1, n)]))
        grown = cv2.dilate((labels == k).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        bg = float(np.median(patch[patch <= cfg.threshold]))
        w = np.where(grown, np.clip(patch - bg, 0.0, None), 0.0)
        vs, us = np.indices(patch.shape)
        assert fu == pytest.approx((w * us).sum() / w.sum() + x0, abs=1e-9)
        assert fv == pytest.approx((w * vs).sum() / w.sum() + y0, abs=1e-9)
        assert abs(fu - pu) < 0.2 and abs(fv - pv) < 0.2
