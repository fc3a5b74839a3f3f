"""Step 1's adaptive initialisation and batched linear algebra (projkin.estimation.joint_init,
projkin.geometry.rotations)."""

import numpy as np
import pytest

from projkin.estimation import joint_init
from projkin.estimation import common
from projkin.geometry import rotations as pr
from projkin.geometry.joints import KINDS
from projkin.sim.scene import make_scene
from projkin.sim.trials import make_trials

REV = KINDS["revolute"]


def _count_solves(monkeypatch) -> list:
    """Step-1 refinements run by `_joint_init` (1: the all-positions candidate was kept)."""
    calls = []
    orig = joint_init.solve
    monkeypatch.setattr(joint_init, "solve", lambda *a, **k: calls.append(1) or orig(*a, **k))
    return calls


@pytest.fixture(scope="module")
def joint_data():
    scene = make_scene("rx90", n_markers=5)
    trials = make_trials(scene, n_positions=9, sigma=0.1, rng=np.random.default_rng(3), truth=False)
    cams, pts, out, _ = joint_init.frame(trials, 3.0)
    pts[out] = np.nan
    obs = common.observations(trials)
    Q = trials.infer_reference_q()
    rows = trials.joint == 1
    return pts[rows], trials.q[rows, 1], Q[1], obs[rows], cams


def test_batched_candidate_errors_equal_the_step_1_problem(joint_data):
    pts, theta, Q_i, obs, cams = joint_data
    obs = obs.copy()
    obs[2, 0, 1] = np.nan  # a missing image stays missing
    cands = REV.candidates(pts, theta)
    err = joint_init.candidate_errors(np.array(cands), pts, theta, Q_i, obs, cams, REV)
    ref = np.stack([joint_init.joint_problem(H, pts, theta, Q_i, obs, cams, REV)[0].observation_errors()
                    for H in cands])
    assert err.shape == ref.shape == (len(cands), 9, 2, 5)
    assert np.array_equal(np.isnan(err), np.isnan(ref))
    np.testing.assert_allclose(err, ref, atol=1e-9)


def test_normal_equations_solve_the_stacked_pair_constraints(joint_data):
    pts, theta = joint_data[0], joint_data[1] - joint_data[2]
    G, r = pr.motion_system(pts, theta, 0.0)
    # The same least-squares problem as the explicit rows M_l ∧ ((I + sA + cB) M_k) = 0.
    X = pts / np.linalg.norm(pts, axis=2, keepdims=True)
    rows, rhs = [], []
    for k in range(len(theta)):
        for l in range(k + 1, len(theta)):
            s, c = np.sin(theta[l] - theta[k]), 1 - np.cos(theta[l] - theta[k])
            for Mk, Ml in zip(X[k], X[l]):
                for p in range(4):
                    for q in range(p + 1, 4):
                        coef = np.zeros((4, 4))
                        coef[q] += Ml[p] * Mk
                        coef[p] -= Ml[q] * Mk
                        rows.append(np.r_[s * coef.ravel(), c * coef.ravel()])
                        rhs.append(-(Ml[p] * Mk[q] - Ml[q] * Mk[p]))
    A, b = np.array(rows), np.array(rhs)
    np.testing.assert_allclose(G, A.T @ A, atol=1e-10)
    np.testing.assert_allclose(r, A.T @ b, atol=1e-10)
    np.testing.assert_allclose(pr.solve_normal(G, r), np.linalg.lstsq(A, b, rcond=None)[0], rtol=1e-6, atol=1e-8)


def test_noise_level_test_accepts_rayleigh_noise_and_refuses_a_misfit():
    rng = np.random.default_rng(0)
    noise = np.linalg.norm(rng.normal(scale=0.3, size=(500, 2)), axis=1)
    assert joint_init.at_noise_level(noise, threshold_px=3.0)
    one_bad = noise.copy()
    one_bad[7] = 6.0  # 20 σ: no noise explains it
    assert not joint_init.at_noise_level(one_bad, threshold_px=3.0)
    assert not joint_init.at_noise_level(10 * noise, threshold_px=3.0)  # σ 3 px: beyond threshold / 3
    assert not joint_init.at_noise_level(noise[:5], threshold_px=3.0)  # too few to judge


def test_adaptive_initialisation_matches_the_full_search_and_falls_back_on_a_bad_position(joint_data, monkeypatch):
    pts, theta, Q_i, obs, cams = joint_data
    fast = joint_init.joint_init(pts, theta, Q_i, obs, cams, np.random.default_rng(0), 3.0)
    full = joint_init.joint_init(pts, theta, Q_i, obs, cams, np.random.default_rng(0), 3.0, adaptive=False)
    e_fast, e_full = fast[2], full[2]
    # Step 1 only starts the chain (steps 2–3 refine it): within 10 % of the full search's RMS.
    assert np.sqrt(np.nanmean(e_fast**2)) <= 1.1 * np.sqrt(np.nanmean(e_full**2))
    assert np.sqrt(np.nanmean(e_fast**2)) < 0.3  # at σ = 0.1 px
    # The generator is left in the same state either way: later joints draw the same subsets.
    r1, r2 = np.random.default_rng(0), np.random.default_rng(0)
    joint_init.joint_init(pts, theta, Q_i, obs, cams, r1, 3.0)
    joint_init.joint_init(pts, theta, Q_i, obs, cams, r2, 3.0, adaptive=False)
    assert r1.random() == r2.random()
    # Five positions: too few for the per-marker circle RANSAC to vote (it needs six), so a
    # position whose reading is off by 0.15 rad stays in; no single operator explains it at the
    # noise level, and the subsets are searched: the pick (by trimmed image error) is then at
    # least as good as the full search's, which refines a subset of the same candidates.
    sub = np.argsort(theta)[::2][:5]
    solves = _count_solves(monkeypatch)
    joint_init.joint_init(pts[sub], theta[sub], Q_i, obs[sub], cams, np.random.default_rng(0), 3.0)
    assert len(solves) == 1  # clean data: the all-positions candidate is kept
    bad = theta[sub].copy()
    bad[2] += 0.15
    solves.clear()
    prob, _, _ = joint_init.joint_init(pts[sub], bad, Q_i, obs[sub], cams, np.random.default_rng(0), 3.0)
    assert len(solves) > 1, "the noise-level test should have sent a bad position to the subset search"
    prob_full, _, _ = joint_init.joint_init(pts[sub], bad, Q_i, obs[sub], cams, np.random.default_rng(0), 3.0,
                                      adaptive=False)
    assert joint_init.trimmed_cost(prob.observation_errors()) <= \
        joint_init.trimmed_cost(prob_full.observation_errors()) + 1e-12
