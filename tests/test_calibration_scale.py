"""calibrate's cost is linear in the samples: its passes run on an evenly spread subset of at most
FIT_SAMPLES samples (common.spread_samples), and only a bounded number of evaluations sees every
sample (the final polish, the outlier check, the covariance). Counted, not timed (timings:
benchmarks/scale.py)."""

import numpy as np
import pytest

from projkin.estimation import bundle, calibration, lens_test
from projkin.estimation.common import spread_samples
from projkin.sim.scene import make_scene
from projkin.sim.trials import make_trials


def _trials(n_positions=30):
    return make_trials(
        make_scene("rx90"), n_positions=n_positions, sigma=0.1, rng=np.random.default_rng(0), truth=False
    )


def test_spread_samples_keeps_each_motion_evenly_spread():
    t = _trials()  # 6 joints x 30 positions
    same, rows = spread_samples(t, 180)
    assert same is t and rows is None
    sub, rows = spread_samples(t, 60)
    assert rows is not None and len(rows) == sub.n_samples <= 66 and np.all(np.diff(rows) > 0)
    for j in range(6):
        theta = np.sort(sub.q[sub.joint == j, j])
        assert len(theta) == 10  # each joint keeps its share
        full = np.sort(t.q[t.joint == j, j])
        assert theta[0] == full[0] and theta[-1] == full[-1]  # the whole span, ends included
        gaps = np.diff(theta)
        assert gaps.max() < 1.5 * gaps.min()  # evenly spread
    np.testing.assert_array_equal(sub.left, t.left[rows])
    np.testing.assert_array_equal(sub.reference_q, t.infer_reference_q())
    with pytest.raises(ValueError, match="limit"):
        spread_samples(t, 0)


def _counted_calibrate(monkeypatch, t, fit_samples):
    """calibrate(t) with FIT_SAMPLES = fit_samples: (model, samples each pass saw, evaluations of
    problems holding every sample)."""
    monkeypatch.setattr(calibration, "FIT_SAMPLES", fit_samples)
    monkeypatch.setattr(lens_test, "FIT_SAMPLES", fit_samples)
    passes, full = [], [0]
    fit_chain, evaluate = calibration.fit_chain, bundle.ChainProblem.evaluate

    def counted_fit_chain(trials, *args, **kwargs):
        passes.append(trials.n_samples)
        return fit_chain(trials, *args, **kwargs)

    def counted_evaluate(self, x, with_jac=True):
        full[0] += len(self.t) == t.n_samples
        return evaluate(self, x, with_jac)

    monkeypatch.setattr(calibration, "fit_chain", counted_fit_chain)
    monkeypatch.setattr(bundle.ChainProblem, "evaluate", counted_evaluate)
    return calibration.calibrate(t, distortion="none"), passes, full[0]


def test_passes_run_on_a_subset_and_every_sample_joins_the_polish(monkeypatch):
    t = _trials()
    seen = int(np.isfinite(np.stack([t.left, t.right])).all(-1).sum())
    model, passes, full = _counted_calibrate(monkeypatch, t, 60)
    assert passes and max(passes) <= 66  # every pass on the subset
    assert full <= 15  # all samples: the polish, outlier check, rank and covariance (11 measured)
    assert model.n_observations == seen  # every sample's images in the final fit
    whole, passes_whole, full_whole = _counted_calibrate(monkeypatch, t, 10_000)
    assert passes_whole == [t.n_samples] and full_whole > 2 * full  # the whole data in the passes: 34
    # The same fit to the noise floor (sqrt(2) x 0.1 px): the subset only chose the start.
    assert abs(model.residual_rms_px - whole.residual_rms_px) < 1e-3
    assert model.residual_rms_px < 0.15


def test_the_subset_counts_marker_images_not_samples(monkeypatch):
    """Samples of 16 markers weigh four of 4 markers: the passes see a quarter as many of them
    (at least MIN_FIT_SAMPLES), and still fit to the noise floor."""
    from projkin.estimation.common import MIN_FIT_SAMPLES, fit_sample_limit

    assert fit_sample_limit(2000, 4) == 2000 and fit_sample_limit(2000, 2) == 2000
    assert fit_sample_limit(2000, 16) == 500 and fit_sample_limit(2000, 256) == MIN_FIT_SAMPLES
    assert fit_sample_limit(60, 64) == 60  # a limit below the floor stands
    with pytest.raises(ValueError, match="n_markers"):
        fit_sample_limit(2000, 0)
    t = make_trials(make_scene("rx90", n_markers=16, non_coplanar=True), n_positions=50, sigma=0.1,
                    rng=np.random.default_rng(0), truth=False)  # 300 samples of 16 markers
    from projkin.estimation import common

    monkeypatch.setattr(common, "MIN_FIT_SAMPLES", 0)  # so a small data set shows the rule
    model, passes, _ = _counted_calibrate(monkeypatch, t, 240)
    assert passes and max(passes) <= 66  # 240 samples' worth of 4 markers: 60 samples of 16
    assert model.residual_rms_px < 0.16
