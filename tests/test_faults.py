"""Fault injection of projkin.sim.faults: shapes, rates, repeatability, bad arguments."""

import numpy as np
import pytest

from projkin.sim.faults import corrupt, corrupt_images
from projkin.trials import TrialData


def images(shape=(400, 4), seed=0):
    return np.random.default_rng(seed).uniform(0, 640, size=shape + (2,))


def trials(S=300, M=4):
    return TrialData(image_size=(640, 480), q=np.zeros((S, 6)), joint=np.zeros(S, dtype=int),
                     left=images((S, M), 1), right=images((S, M), 2))


@pytest.mark.parametrize("shape", [(4,), (50, 4), (3, 20, 5)])
def test_shapes_and_input_untouched(shape):
    x = images(shape)
    before = x.copy()
    y, out, lost = corrupt_images(x, np.random.default_rng(0), 0.2, 0.2)
    assert y.shape == x.shape and out.shape == lost.shape == shape
    assert out.dtype == bool and lost.dtype == bool
    assert np.array_equal(x, before)
    assert not (out & lost).any()
    assert np.isnan(y[lost]).all() and np.isfinite(y[~lost]).all()
    assert np.array_equal(y[~out & ~lost], x[~out & ~lost])


def test_fractions_and_magnitudes():
    x = images((20000, 4))
    y, out, lost = corrupt_images(x, np.random.default_rng(1), outliers=0.05, missing=0.1)
    assert abs(lost.mean() - 0.1) < 0.01
    assert abs(out.mean() - 0.05 * 0.9) < 0.005  # an outlier that is also lost is not counted
    d = np.linalg.norm(y[out] - x[out], axis=-1)
    assert d.min() >= 15 - 1e-9 and d.max() <= 50 + 1e-9
    _, out0, lost0 = corrupt_images(x, np.random.default_rng(1), 0.0, 0.0)
    assert not out0.any() and not lost0.any()
    _, out1, lost1 = corrupt_images(x, np.random.default_rng(1), 1.0, 1.0)
    assert lost1.all() and not out1.any()


def test_already_missing_markers_are_neither():
    x = images((100, 4))
    x[:, 0] = np.nan
    y, out, lost = corrupt_images(x, np.random.default_rng(2), 0.5, 0.5)
    assert not out[:, 0].any() and not lost[:, 0].any() and np.isnan(y[:, 0]).all()


def test_same_seed_same_faults():
    a, b, c = trials(), trials(), trials()
    ia = corrupt(a, np.random.default_rng(7), 0.1, 0.1)
    ib = corrupt(b, np.random.default_rng(7), 0.1, 0.1)
    ic = corrupt(c, np.random.default_rng(8), 0.1, 0.1)
    assert ia.shape == (300, 2, 4) and ia.dtype == bool
    assert np.array_equal(ia, ib)
    assert np.array_equal(a.left, b.left, equal_nan=True) and np.array_equal(a.right, b.right, equal_nan=True)
    assert not np.array_equal(ia, ic)


def test_corrupt_trials_in_place_and_injected_layout():
    t = trials()
    left, right = t.left.copy(), t.right.copy()
    injected = corrupt(t, np.random.default_rng(3), outliers=0.1, missing=0.0)
    moved_left = np.any(t.left != left, axis=-1)
    moved_right = np.any(t.right != right, axis=-1)
    assert np.array_equal(injected[:, 0], moved_left) and np.array_equal(injected[:, 1], moved_right)


@pytest.mark.parametrize("kwargs", [{"outliers": -0.01}, {"outliers": 1.5}, {"missing": float("nan")},
                                    {"missing": 2}, {"outliers": "a lot"}, {"outliers": None},
                                    {"magnitude_px": (50, 15)}, {"magnitude_px": (-1, 5)}])
def test_bad_arguments(kwargs):
    with pytest.raises(ValueError):
        corrupt_images(images((10, 4)), np.random.default_rng(0), **kwargs)
    with pytest.raises(ValueError):
        corrupt(trials(10), np.random.default_rng(0), **kwargs)


def test_bad_image_shape():
    with pytest.raises(ValueError):
        corrupt_images(np.zeros((10, 4, 3)), np.random.default_rng(0))
    with pytest.raises(ValueError):
        corrupt_images(np.zeros(2), np.random.default_rng(0))
