"""Prismatic joints: projective translations, the joint-kind interface, formats, calibration and
the metric upgrade on arms made independently of the model (tests/helpers/poe_arms.py)."""

from __future__ import annotations

import json
from functools import lru_cache

import numpy as np
import pytest
from scipy.linalg import expm

from helpers.models import random_homography, small_model
from helpers.poe_arms import held_out, make_arm, trial_data, twist
from projkin import io
from projkin.geometry import joints
from projkin.geometry import translations as pt
from projkin.estimation.bundle import ChainProblem, common_quadric
from projkin.estimation.calibration import calibrate
from projkin.geometry.kinematics import forward, operators_at, operators_at_zero, predict
from projkin.metric import chain_geometry, place_slides, self_calibrate

SIGMA = 0.1


def _slide(rng, G):
    """A metric slide generator seen through G (X_E = G X) and its plane at infinity."""
    T = pt.from_direction(rng.normal(size=3))
    return np.linalg.inv(G) @ T @ G, G.T @ np.array([0.0, 0.0, 0.0, 1.0])


# --------------------------------------------------------------------------------------------
# projkin.geometry.translations


def test_conjugated_slide_is_rank_one_nilpotent_with_plane_at_infinity_as_kernel():
    rng = np.random.default_rng(0)
    H, pi = _slide(rng, random_homography(rng))
    assert pt.is_projective_translation(H)
    assert not pt.is_projective_translation(H + 0.01 * rng.normal(size=(4, 4)))
    a, b = pt.factors(H)
    assert abs(abs(b @ pi) / np.linalg.norm(pi) - 1) < 1e-9  # b ≃ π∞
    assert abs(pi @ a) < 1e-9 * np.linalg.norm(a)  # the slide's point at infinity lies on π∞
    for d in (-0.15, 0.07, 0.3):
        assert np.allclose(pt.expm_operator(H, d), expm(d * H), atol=1e-12)
    assert pt.expm_operator(H, np.zeros((3, 2))).shape == (3, 2, 4, 4)


def test_project_to_manifold_keeps_exact_operators_and_repairs_noisy_ones():
    rng = np.random.default_rng(1)
    H, _ = _slide(rng, random_homography(rng))
    assert np.allclose(pt.project_to_manifold(H), H, atol=1e-10)
    noisy = H + 1e-3 * np.linalg.norm(H) * rng.normal(size=(4, 4))
    P = pt.project_to_manifold(noisy)
    assert pt.is_projective_translation(P, 1e-10)
    assert np.linalg.norm(P - H) < 5e-3 * np.linalg.norm(H)
    with pytest.raises(ValueError, match="zero"):
        pt.project_to_manifold(np.zeros((4, 4)))
    with pytest.raises(ValueError, match="shape"):
        pt.project_to_manifold(np.eye(3))


def test_chart_is_minimal_stays_on_the_manifold_and_has_exact_derivatives():
    from projkin.geometry.rotations import chart_derivatives

    rng = np.random.default_rng(2)
    H0, _ = _slide(rng, random_homography(rng))
    B = pt.chart_basis(H0)
    assert B.shape == (6, 4, 4)
    # The six directions move Ĥ independently (a minimal chart: 6 dof).
    moves = np.stack([(E @ H0 - H0 @ E).ravel() for E in B])
    assert np.linalg.matrix_rank(moves, tol=1e-9) == 6
    delta = 0.1 * rng.normal(size=6)
    H, X = chart_derivatives(H0, B, delta)
    assert pt.is_projective_translation(H, 1e-10)
    eps = 1e-7
    for k in range(6):
        dp = delta.copy()
        dp[k] += eps
        num = (chart_derivatives(H0, B, dp)[0] - H) / eps
        assert np.allclose(num, X[k] @ H - H @ X[k], atol=1e-5)


def test_linear_initialisers_recover_a_slide_exactly_from_noise_free_motion():
    rng = np.random.default_rng(3)
    G = random_homography(rng)
    H, _ = _slide(rng, G)
    X0 = np.c_[rng.normal(size=(5, 3)), np.ones(5)]
    d = np.linspace(-0.15, 0.15, 7)
    pts = np.einsum("kij,mj->kmi", pt.expm_operator(H, d), X0)
    for cand in pt.operator_candidates(pts, d):
        assert np.allclose(cand, H, atol=1e-8 * np.linalg.norm(H))
    cams = np.stack([np.c_[np.eye(3), np.zeros(3)], np.c_[np.eye(3), [-1.0, 0.1, 0.2]]])
    cams[:, :, 2] += 0.0
    X0[:, 2] += 5.0  # in front of both cameras
    pts = np.einsum("kij,mj->kmi", pt.expm_operator(H, d), X0)
    m = np.einsum("cij,kmj->kcmi", cams, pts)
    images = m[..., :2] / m[..., 2:]
    H_img, markers = pt.operator_from_images(images, d, cams)
    assert np.allclose(H_img, H, atol=1e-7 * np.linalg.norm(H))
    assert np.allclose(markers / markers[:, 3:], X0 / X0[:, 3:], atol=1e-7)
    with pytest.raises(ValueError, match="2 distinct"):
        pt.operator_candidates(pts[:1], d[:1])


def test_line_inliers_flag_an_image_off_its_line():
    rng = np.random.default_rng(4)
    d = np.linspace(-0.15, 0.15, 9)
    A = rng.normal(size=(3, 2)) + np.array([[0, 500.0], [0, 400.0], [0.1, 1.0]])
    m = np.c_[d, np.ones_like(d)] @ A.T
    x = m[:, :2] / m[:, 2:] + 0.1 * rng.normal(size=(9, 2))
    x[4] += [12.0, -9.0]
    images = np.stack([x, x])[None].transpose(2, 0, 1, 3)[:, :, None, :].reshape(9, 2, 1, 2)
    keep = pt.line_inliers(images, d, threshold_px=2.0)
    assert keep.shape == (9, 2, 1)
    assert not keep[4].any() and keep[np.arange(9) != 4].all()


# --------------------------------------------------------------------------------------------
# joints: one interface for both kinds


def test_exponentials_and_kinds_of_a_mixed_chain():
    rng = np.random.default_rng(5)
    G = random_homography(rng)
    Gi = np.linalg.inv(G)
    T_rot = twist("revolute", [0.2, 0.1, 1.0], [0.1, 0.0, 0.3])
    T_sl = twist("prismatic", [1.0, 0.3, 0.2])
    ops = np.stack([Gi @ T_rot @ G, Gi @ T_sl @ G])
    assert joints.infer_joint_types(ops) == ["revolute", "prismatic"]
    q = np.array([[0.4, -0.12], [-1.0, 0.05]])
    E = joints.exponentials(ops, q, ["revolute", "prismatic"])
    for k in range(2):
        for i in range(2):
            assert np.allclose(E[k, i], expm(q[k, i] * ops[i]), atol=1e-10)
    assert np.allclose(forward(ops, q[0]), expm(q[0, 0] * ops[0]) @ expm(q[0, 1] * ops[1]), atol=1e-10)
    # Operators at Q and back (eq 16) keep each joint's kind.
    Q = q[0]
    ops_Q = operators_at(ops, Q)
    assert joints.infer_joint_types(ops_Q) == ["revolute", "prismatic"]
    assert np.allclose(operators_at_zero(ops_Q, Q), ops, atol=1e-10)
    with pytest.raises(ValueError, match="joint_types"):
        joints.check_joint_types(["revolute"], 2)
    with pytest.raises(ValueError, match="prismatic"):
        joints.check_joint_types(["revolute", "slider"], 2)


def test_rigidity_prior_holds_exactly_for_slides_and_rotations():
    """All operators of a rigid arm annihilate one dual absolute quadric (Ĥ Q* = 0 for a slide)."""
    rng = np.random.default_rng(6)
    G = random_homography(rng)
    Gi = np.linalg.inv(G)
    arm = make_arm(["revolute", "prismatic", "revolute", "prismatic"], rng)
    ops = np.stack([Gi @ X @ G for X in arm.twists])
    Q_true = Gi @ np.diag([1.0, 1, 1, 0]) @ Gi.T
    assert np.allclose(ops[1] @ Q_true, 0, atol=1e-10)
    Q, res = common_quadric(ops)
    assert res.max() < 1e-9
    Q_true /= np.linalg.norm(Q_true)
    assert min(np.linalg.norm(Q - Q_true), np.linalg.norm(Q + Q_true)) < 1e-7


def test_bundle_jacobian_of_a_chain_with_slides_matches_finite_differences():
    rng = np.random.default_rng(7)
    arm = make_arm(["revolute", "prismatic", "revolute"], rng)
    G = random_homography(rng)
    Gi = np.linalg.inv(G)
    ops = np.stack([Gi @ X @ G for X in arm.twists])
    X_world = arm.markers_world(np.zeros(3))
    markers = np.c_[X_world, np.ones(len(X_world))] @ Gi.T
    markers /= markers[:, 3:]
    cams = arm.rig.P_world @ G
    t = rng.uniform(-0.1, 0.1, size=(6, 3))
    m = np.einsum("cij,smj->scmi", cams, np.einsum("sij,mj->smi", forward(ops, t), markers))
    obs = m[..., :2] / m[..., 2:] + 0.3 * rng.normal(size=m.shape[:-1] + (2,))
    prob = ChainProblem(t=t, obs=obs, cameras=cams, operators=ops, markers=markers, free_joints=[0, 1, 2],
                        free_markers=True, rigidity=10.0, free_camera=True)
    assert prob.joint_types == ["revolute", "prismatic", "revolute"]
    assert prob.n_op == 10 + 6 + 10
    x = prob.x0() + 1e-3 * rng.normal(size=prob.n_params)
    r, J = prob.evaluate(x)
    eps = 1e-6
    num = np.stack([(prob.evaluate(x + eps * e, with_jac=False)[0] - r) / eps for e in np.eye(len(x))], axis=1)
    assert np.allclose(J, num, atol=1e-3 * max(1.0, np.abs(J).max()))


# --------------------------------------------------------------------------------------------
# Formats


def test_model_files_hold_joint_types_and_distortion_and_old_files_still_load(tmp_path):
    m = small_model(["revolute", "prismatic", "revolute"])
    path = tmp_path / "model.json"
    io.save_model(m, path)
    obj = json.loads(path.read_text())
    assert obj["joint_types"] == ["revolute", "prismatic", "revolute"]
    assert "distortion" in obj and obj["distortion"] is None
    back = io.load_model(path)
    assert back.joint_types == m.joint_types
    assert np.allclose(predict(back, np.array([0.1, 0.05, -0.2]))[0], predict(m, np.array([0.1, 0.05, -0.2]))[0])
    # A file written before these fields existed: all revolute.
    rev = small_model(["revolute", "revolute", "revolute"])
    old = io.model_to_json(rev)
    del old["joint_types"], old["distortion"]
    assert io.model_from_json(old).joint_types == ["revolute"] * 3
    bad = io.model_to_json(m) | {"joint_types": ["revolute", "linear", "revolute"]}
    with pytest.raises(ValueError, match=r"joint_types\[1\]"):
        io.model_from_json(bad, "m.json")
    with pytest.raises(ValueError, match="joint_types.*expected 3"):
        io.model_from_json(io.model_to_json(m) | {"joint_types": ["revolute"]}, "m.json")


def test_trial_files_hold_joint_types(tmp_path):
    rng = np.random.default_rng(9)
    arm = make_arm(["revolute", "prismatic", "revolute"], rng)
    tr = trial_data(arm, SIGMA, rng, n_positions=4)
    path = tmp_path / "trials.json"
    io.save_trials(tr, path)
    assert json.loads(path.read_text())["joint_types"] == ["revolute", "prismatic", "revolute"]
    assert io.load_trials(path).joint_types == ["revolute", "prismatic", "revolute"]
    obj = io.trials_to_json(tr)
    del obj["joint_types"]
    assert io.trials_from_json(obj).types() == ["revolute"] * 3
    with pytest.raises(ValueError, match="joint_types"):
        io.trials_from_json(io.trials_to_json(tr) | {"joint_types": "prismatic"}, "t.json")


# --------------------------------------------------------------------------------------------
# Calibration and metric upgrade on independent product-of-exponentials arms


@lru_cache(maxsize=None)
def _fitted(types: tuple[str, ...], seed: int):
    rng = np.random.default_rng(seed)
    arm = make_arm(list(types), rng, random_cameras=bool(seed % 2))
    trials = trial_data(arm, SIGMA, rng)
    return arm, trials, calibrate(trials)


def _held_out_errors(arm, model, rng, n=100):
    qs = held_out(arm, n, rng)
    L, R = predict(model, qs)
    truth = np.stack([np.stack(arm.observe(q, 0.0, rng)) for q in qs])  # (n, 2, M, 2)
    e = np.linalg.norm(np.stack([L, R], 1) - truth, axis=-1)
    return e[np.isfinite(e)]


ONE_SLIDE = ("revolute", "prismatic", "revolute", "revolute")
TWO_SLIDES = ("revolute", "prismatic", "revolute", "prismatic", "revolute", "revolute")


@pytest.mark.parametrize("types, seed", [(ONE_SLIDE, 1), (TWO_SLIDES, 0)])
def test_arms_with_slides_fit_to_the_noise_floor_and_predict_held_out_configurations(types, seed):
    arm, _, model = _fitted(types, seed)
    assert model.joint_types == list(types)
    for H, t in zip(model.operators, types):
        assert joints.KINDS[t].is_operator(H, 1e-7)
    # Euclidean RMS of 2-D Gaussian noise: σ√2.
    assert model.residual_rms_px < 1.15 * SIGMA * np.sqrt(2)
    assert model.n_outliers <= 2
    e = _held_out_errors(arm, model, np.random.default_rng(100 + seed))
    assert len(e) > 500
    assert np.median(e) <= 0.15
    assert np.percentile(e, 95) <= 0.5


def _line_angle(u, v):
    u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
    return np.degrees(np.arccos(np.clip(abs(u @ v), 0.0, 1.0)))


@pytest.mark.parametrize("types, seed", [(ONE_SLIDE, 1), (TWO_SLIDES, 0)])
def test_metric_recovers_slide_directions_link_lengths_and_the_scale_in_metres(types, seed):
    arm, trials, model = _fitted(types, seed)
    res = self_calibrate(model, trials)
    pris = np.array([t == "prismatic" for t in types])
    n = len(types)
    for i in np.flatnonzero(pris):
        for j in range(n):
            if j != i:
                got = _line_angle(res.axis_dirs[i], res.axis_dirs[j])
                want = _line_angle(arm.directions[i], arm.directions[j])
                assert abs(got - want) < 1.0, (i, j, got, want)
    # Link lengths under the same slide-placement convention, from the truth's axis lines.
    pts = np.array([np.cross([X[2, 1], X[0, 2], X[1, 0]], X[:3, 3]) if t == "revolute" else np.zeros(3)
                    for X, t in zip(arm.twists, types)])
    g = chain_geometry(place_slides(pts, arm.directions, pris), arm.directions)
    assert np.allclose(res.link_lengths, g.distances / g.distances.max(), atol=0.02)
    # Slides read in metres give the metric scale that revolute arms lack.
    assert abs(res.metres_per_unit / g.distances.max() - 1) < 0.03
    out = res.to_json()
    assert [s["joint"] for s in out["slides"]] == np.flatnonzero(pris).tolist()
    assert out["dh"]["variables"] == ["d" if p else "theta" for p in pris[:-1]]
    assert out["joint_types"] == list(types)


def test_models_with_slides_pickle_and_predict_the_same_in_another_process():
    """The lab steps servos in worker processes: a model (its joint kinds hold functions) must
    cross by pickle and come back as the same kinds, predicting the same images."""
    import pickle

    from projkin.geometry.kinematics import chain_constants

    types = ("revolute", "prismatic", "revolute")
    model = small_model(types)
    kinds = pickle.loads(pickle.dumps(chain_constants(model))).kinds
    assert [k is joints.KINDS[t] for k, t in zip(kinds, types)] == [True] * 3
    back = pickle.loads(pickle.dumps(model))
    q = np.array([0.3, 0.05, -0.2])
    for a, b in zip(predict(model, q), predict(back, q)):
        np.testing.assert_array_equal(a, b)


def test_a_slide_seen_in_a_metric_frame_is_its_mean_displacement_per_metre():
    rng = np.random.default_rng(4)
    t = np.array([0.3, -0.2, 0.9])
    markers = rng.normal(size=(4, 3))
    d = np.linspace(0.0, 0.15, 6)
    pts = markers[None] + d[:, None, None] * t + rng.normal(scale=1e-4, size=(6, 4, 3))
    pts[1, 2] = np.nan
    G = pt.generator_from_metric_motion(pts, d)
    assert np.allclose(G[:3, 3], t, atol=5e-3) and np.count_nonzero(G[:, :3]) == 0 and not G[3].any()
    with pytest.raises(ValueError, match="do not vary"):
        pt.generator_from_metric_motion(pts, np.zeros(6))
