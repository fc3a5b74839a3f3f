"""projkin.control.image_speed: image times, the learned image-speed limit, bridged losses, the image lag."""

import numpy as np
import pytest

from projkin.control.image_speed import ImageLag, ImageSpeedLimit, LostMarkers, ReadingHistory


def test_reading_history_interpolates_and_clamps():
    h = ReadingHistory(4)
    h.add(0.0, np.zeros(2))
    h.add(0.1, np.array([1.0, -1.0]))
    h.add(0.2, np.array([3.0, -1.0]))
    np.testing.assert_allclose(h.q_at(0.15), [2.0, -1.0])
    np.testing.assert_allclose(h.q_at(0.025), [0.25, -0.25])
    np.testing.assert_allclose(h.q_at(1.0), [3.0, -1.0])  # no extrapolation
    np.testing.assert_allclose(h.q_at(-5.0), [0.0, 0.0])
    h.add(0.3, np.zeros(3))  # another arm: starts afresh
    np.testing.assert_allclose(h.q_at(0.0), np.zeros(3))
    with pytest.raises(ValueError, match="size"):
        ReadingHistory(1)
    with pytest.raises(ValueError, match="no reading"):
        ReadingHistory().q_at(0.0)


def _masks(seen_before, seen_now, inside=True):
    sb = np.array(seen_before, bool).reshape(2, -1)
    sn = np.array(seen_now, bool).reshape(2, -1)
    return sb, sn, np.full(sb.shape, inside)


def test_speed_limit_halves_when_blur_takes_the_fastest_markers():
    lim = ImageSpeedLimit()
    speeds = np.array([[50.0, 20.0], [10.0, 20.0]])
    # A loss while the markers barely moved is not blamed on speed.
    assert not lim.observe(np.full((2, 2), 1.0), *_masks([1, 1, 1, 1], [0, 1, 1, 1]))
    assert lim.limit_px == np.inf and lim.scale(500.0) == 1.0
    # The fastest marker lost at 50 px per period: the limit is half of it.
    assert lim.observe(speeds, *_masks([1, 1, 1, 1], [0, 1, 1, 1]))
    assert lim.limit_px == pytest.approx(25.0) and lim.scale(50.0) == pytest.approx(0.5)
    # Markers predicted outside the image are not losses.
    assert not lim.observe(np.full((2, 2), 20.0), *_masks([1, 1, 1, 1], [0, 0, 0, 0], inside=False))
    assert lim.limit_px == pytest.approx(25.0)


def test_flaky_detections_are_not_blamed_on_speed():
    lim = ImageSpeedLimit()
    # Lost while another marker as fast was found: not blur.
    assert not lim.observe(np.array([[20.0, 20.0], [5.0, 5.0]]), *_masks([1, 1, 1, 1], [0, 1, 1, 1]))
    # Lost at a speed the same marker survived a period ago: not blur either.
    lim.observe(np.array([[30.0, 5.0], [5.0, 5.0]]), *_masks([1, 1, 1, 1], [1, 1, 1, 1]))
    assert not lim.observe(np.array([[25.0, 5.0], [5.0, 5.0]]), *_masks([1, 1, 1, 1], [0, 1, 1, 1]))
    assert lim.limit_px == np.inf
    # Every marker lost at once, fast: blur.
    assert lim.observe(np.full((2, 2), 60.0), *_masks([1, 1, 1, 1], [0, 0, 0, 0]))
    assert lim.limit_px == pytest.approx(30.0)


def test_speed_limit_grows_back_under_the_slowest_loss():
    lim = ImageSpeedLimit()
    lim.observe(np.full((2, 2), 40.0), *_masks([1, 1, 1, 1], [0, 0, 0, 0]))
    assert lim.limit_px == pytest.approx(20.0)
    for _ in range(20):  # every marker found at the limit: it creeps up
        lim.observe(np.full((2, 2), lim.limit_px), *_masks([1, 1, 1, 1], [1, 1, 1, 1]))
    assert lim.limit_px == pytest.approx(0.85 * 40.0)  # never past 85 % of where markers were lost
    told = ImageSpeedLimit(fixed_px=7.0)
    told.observe(np.full((2, 2), 40.0), *_masks([1, 1, 1, 1], [0, 0, 0, 0]))
    assert told.limit_px == 7.0  # a told limit is never learned over
    with pytest.raises(ValueError, match="max_image_speed_px"):
        ImageSpeedLimit(fixed_px=-1.0)


def test_lost_markers_are_bridged_briefly_only_when_they_moved():
    bridge = LostMarkers(max_periods=2, max_px=100.0, min_px=4.0)
    model = np.zeros((2, 1, 2))
    measured = model + 0.3  # the model is 0.3 px off the images
    out, b = bridge.fill(measured, model)
    assert not b.any()
    moved = model + np.array([10.0, 0.0])
    lost = np.full_like(measured, np.nan)
    out, b = bridge.fill(lost, moved)
    assert b.all()
    np.testing.assert_allclose(out, moved + 0.3)  # prediction + the last offset
    out, b = bridge.fill(lost, moved + np.array([10.0, 0.0]))
    assert b.all()
    out, b = bridge.fill(lost, moved + np.array([20.0, 0.0]))  # a third period: lost
    assert not b.any() and np.isnan(out).all()
    # A marker lost while it barely moved is lost: the servo does not guess.
    still = LostMarkers()
    still.fill(measured, model)
    out, b = still.fill(lost, model + 0.5)
    assert not b.any() and np.isnan(out).all()
    with pytest.raises(ValueError, match="max_periods"):
        LostMarkers(max_periods=-1)


def test_image_lag_is_learned_from_images_behind_their_readings():
    rng = np.random.default_rng(0)
    lag = ImageLag()
    for _ in range(10):
        v = rng.normal(0.0, 20.0, (2, 4, 2))  # image motion over the last period
        r = -0.35 * v + rng.normal(0.0, 0.1, v.shape) + 0.05  # 0.35 periods behind, noise, a model offset
        lag.observe(r, v)
    assert lag.periods == pytest.approx(0.35, abs=0.01)
    sharp = ImageLag()
    for _ in range(10):
        v = rng.normal(0.0, 20.0, (2, 4, 2))
        sharp.observe(rng.normal(0.0, 0.1, v.shape), v)
    assert sharp.periods < 0.01
    still = ImageLag()  # no motion: no evidence, no lag
    for _ in range(10):
        still.observe(rng.normal(0.0, 0.1, (2, 4, 2)), np.zeros((2, 4, 2)))
    assert still.periods == 0.0
