"""Marker detection: sub-pixel accuracy, windows, missing and merged markers, tracking."""

from __future__ import annotations

import numpy as np
import pytest

from projkin.detection import (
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
