"""The servo's inner loops: the batched image Jacobian and FK on cached model constants, the
warm IK's damping, and the early exit of `nearest_solution` (projkin.geometry.jacobian, kinematics, image_ik)."""

import numpy as np

from helpers.models import projective_model
from projkin.control import image_ik
from projkin.geometry import kinematics
from projkin.geometry.jacobian import image_jacobian


def _numeric_jacobian(model, q, h=1e-6):
    cols = []
    for i in range(len(q)):
        dq = np.zeros_like(q)
        dq[i] = h
        plus, minus = np.stack(kinematics.predict(model, q + dq)), np.stack(kinematics.predict(model, q - dq))
        cols.append((plus - minus) / (2 * h))
    return np.stack(cols, axis=-1)


def test_image_jacobian_matches_finite_differences_single_and_batched():
    model = projective_model(n_markers=5)
    rng = np.random.default_rng(0)
    qs = 0.3 * rng.normal(size=(3, 6))
    J, s = image_jacobian(model, qs)
    assert J.shape == (3, 2, 5, 2, 6) and s.shape == (3, 2, 5, 2)
    for k, q in enumerate(qs):
        J1, s1 = image_jacobian(model, q)
        np.testing.assert_allclose(J1, J[k], atol=1e-9)
        np.testing.assert_allclose(s1, np.stack(kinematics.predict(model, q)), atol=1e-9)
        np.testing.assert_allclose(J1, _numeric_jacobian(model, q), rtol=1e-5, atol=1e-4)


def test_cached_constants_follow_a_model_edited_in_place():
    model = projective_model()
    q = np.full(6, 0.2)
    J0, s0 = image_jacobian(model, q)
    model.operators[2] *= 1.5  # in place: a cache keyed on identity would miss this
    model.P_left = model.P_left @ np.diag([1.0, 1.0, 1.0, 1.1])
    J1, s1 = image_jacobian(model, q)
    fresh = projective_model()
    fresh.operators[2] *= 1.5
    fresh.P_left = fresh.P_left @ np.diag([1.0, 1.0, 1.0, 1.1])
    J2, s2 = image_jacobian(fresh, q)
    assert not np.allclose(J0, J1)
    np.testing.assert_allclose(J1, J2, atol=1e-12)
    np.testing.assert_allclose(s1, s2, atol=1e-12)
    np.testing.assert_allclose(np.stack(kinematics.predict(model, q)), s2, atol=1e-12)


def test_warm_ik_with_small_damping_reaches_the_same_solution_in_fewer_evaluations(monkeypatch):
    model = projective_model()
    rng = np.random.default_rng(1)
    q_true = 0.2 * rng.normal(size=6)
    s_goal = np.stack(kinematics.predict(model, q_true)) + rng.normal(scale=0.1, size=(2, 4, 2))
    start = q_true + 0.02 * rng.normal(size=6)  # a warm start: the last period's goal
    calls = []
    orig = image_ik.residual
    monkeypatch.setattr(image_ik, "residual", lambda *a: calls.append(1) or orig(*a))
    slow = image_ik.solve_image_ik(model, s_goal, start, tol_px=1e-4)
    n_slow, calls[:] = len(calls), []
    fast = image_ik.solve_image_ik(model, s_goal, start, tol_px=1e-4, mu0=1e-6)
    n_fast = len(calls)
    assert fast.error_px <= slow.error_px + 1e-6
    np.testing.assert_allclose(fast.q, slow.q, atol=1e-4)
    assert n_fast < n_slow


def test_nearest_solution_returns_a_solution_the_images_fix_as_it_is():
    model = projective_model()
    q = np.full(6, 0.1)
    s_goal = np.stack(kinematics.predict(model, q))
    res = image_ik.nearest_solution(model, s_goal, q, q + 0.3)
    np.testing.assert_array_equal(res.q, q)
    assert res.iterations == 0 and res.error_px < 1e-9


def test_batched_ik_follows_each_start_as_the_single_solve():
    model = projective_model()
    rng = np.random.default_rng(0)
    q_true = 0.2 * rng.normal(size=6)
    starts = q_true + rng.uniform(-0.4, 0.4, size=(6, 6))
    s_goal = np.stack(kinematics.predict(model, q_true)) + rng.normal(scale=0.1, size=(2, 4, 2))
    batch = image_ik.solve_image_ik_batch(model, s_goal, starts, max_iter=60)
    assert batch.q.shape == (6, 6) and batch.finished.all()
    for k, start in enumerate(starts):
        one = image_ik.solve_image_ik(model, s_goal, start, max_iter=60)
        np.testing.assert_allclose(batch.q[k], one.q, atol=1e-9)
        assert abs(batch.error_px[k] - one.error_px) < 1e-9 and batch.iterations[k] == one.iterations
    with np.testing.assert_raises(ValueError):
        image_ik.solve_image_ik_batch(model, s_goal, starts[:, :5])


def test_batched_ik_stops_when_told_and_the_multistart_stops_once_three_solutions_are_found(monkeypatch):
    model = projective_model()
    rng = np.random.default_rng(3)
    q_true = 0.2 * rng.normal(size=6)
    s_goal = np.stack(kinematics.predict(model, q_true))
    starts = q_true + rng.uniform(-0.4, 0.4, size=(4, 6))
    early = image_ik.solve_image_ik_batch(model, s_goal, starts, until=lambda err, done: True)
    assert not early.finished.any() and (early.iterations == 1).all()
    calls = []
    orig = image_ik.residual
    monkeypatch.setattr(image_ik, "residual", lambda *a: calls.append(1) or orig(*a))
    res = image_ik.solve_image_ik_multistart(model, s_goal, q_true + 0.05, accept_px=0.5, explore=True,
                                             rng=np.random.default_rng(0))
    np.testing.assert_allclose(res.q, q_true, atol=1e-6)
    # One batch of eight starts, ended once three had converged: far fewer evaluations than
    # three solves one after another (each ~10), let alone all 25 starts.
    assert len(calls) <= 20
