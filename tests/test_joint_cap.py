"""At the CLI's joint cap (32 joints, projkin/io/caps.py): the servo's image IK and the metric
upgrade do bounded work (benchmarks/scale_joints.py measures their time and memory)."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from helpers.models import small_model

from projkin.control import image_ik
from projkin.geometry.kinematics import predict
from projkin.io.caps import CLI_CAPS
from projkin.metric import bundle as metric_bundle
from projkin.metric import self_calibrate

N = CLI_CAPS.joints


@pytest.fixture(scope="module")
def model():
    return small_model(["revolute"] * N)


def test_the_cold_image_ik_at_the_joint_cap_stays_within_its_starts_and_iterations(model, monkeypatch):
    # Targets 20 px off every configuration's images: no start reaches them, so every round of
    # the multistart runs (its worst case) and each solve runs to its own stopping tests.
    rng = np.random.default_rng(3)
    q = 0.05 * rng.normal(size=N)
    goal = np.stack(predict(model, q + 0.1 * rng.normal(size=N)))
    goal = goal + 20.0 * rng.normal(size=goal.shape)
    starts, iterations = [], []
    batch = image_ik.solve_image_ik_batch

    def counted(*args, **kw):
        res = batch(*args, **kw)
        starts.append(len(res.iterations))
        iterations.extend(res.iterations.tolist())
        return res

    monkeypatch.setattr(image_ik, "solve_image_ik_batch", counted)
    n_starts, max_iter = 24, 120
    res = image_ik.solve_image_ik_multistart(
        model, goal, q, rng=np.random.default_rng(0), n_starts=n_starts, max_iter=max_iter, explore=True,
        expected_px=0.1,
    )
    assert 1 < sum(starts) <= 1 + 4 * n_starts  # the bound its docstring states
    assert max(iterations) <= max_iter and res.iterations <= max_iter
    assert np.isfinite(res.error_px) and res.error_px > 5.0  # the best it found, said as it is


def test_projections_in_chunks_of_samples_are_the_same(model, monkeypatch):
    rng = np.random.default_rng(1)
    m = metric_bundle.Metric(
        K=np.stack([np.diag([900.0, 900.0, 1.0])] * 2), R_right=np.eye(3), t_right=np.array([-0.4, 0.0, 0.0]),
        c=rng.normal(size=(N, 3)), w=rng.normal(size=(N, 3)) / np.sqrt(3), X=rng.normal(size=(4, 3)) + [0, 0, 3],
    )
    q = 0.1 * rng.normal(size=(50, N))
    obs = rng.uniform(0, 1000, size=(2, 50, 4, 2))
    whole = metric_bundle.rms_of(m, q, obs)
    monkeypatch.setattr(metric_bundle, "PROJECT_BATCH_TRANSFORMS", 7 * N)  # chunks of 7 samples
    assert metric_bundle.rms_of(m, q, obs) == whole and np.isfinite(whole)


def test_the_metric_upgrade_at_the_joint_cap_has_bounded_memory(model):
    # One batch of every finite-difference model over the 288 synthetic samples held
    # 156 × 288 × 32 joint transforms (370 MB); in batches of PROJECT_BATCH_TRANSFORMS, ~80 MB.
    tracemalloc.start()
    try:
        result = self_calibrate(model)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert result.refined and result.rms_px < 1e-6  # the exact model: a metric arm
    assert peak < 200 * 2**20, peak / 2**20
