"""Projective rotations: algebra, exponential, chart, projection, linear initialiser."""

import numpy as np
import pytest

from projkin.geometry import rotations as pr


def random_operator(rng):
    T = pr.from_twist(rng.normal(size=3), rng.normal(size=3))
    H_PE = np.eye(4) + 0.3 * rng.normal(size=(4, 4))
    return np.linalg.inv(H_PE) @ T @ H_PE


def test_algebra_of_an_operator():
    rng = np.random.default_rng(0)
    H = random_operator(rng)
    assert np.allclose(H @ H @ H, -H, atol=1e-10)
    assert abs(np.trace(H)) < 1e-10
    w = np.sort_complex(np.linalg.eigvals(H))
    assert np.allclose(sorted(w.imag), [-1, 0, 0, 1], atol=1e-8)
    assert pr.is_projective_rotation(H)
    assert not pr.is_projective_rotation(2 * H)


def test_exponential_matches_scipy_and_group_law():
    from scipy.linalg import expm

    rng = np.random.default_rng(1)
    H = random_operator(rng)
    for theta in (0.0, 0.3, -1.2, np.pi):
        assert np.allclose(pr.expm_operator(H, theta), expm(theta * H), atol=1e-9)
    a, b = 0.4, -0.9
    assert np.allclose(pr.expm_operator(H, a) @ pr.expm_operator(H, b), pr.expm_operator(H, a + b))
    assert pr.expm_operator(H, np.zeros((3, 2))).shape == (3, 2, 4, 4)


def test_eq15_recovers_operator_from_one_motion():
    rng = np.random.default_rng(2)
    H = random_operator(rng)
    theta = 0.7
    Ht = pr.expm_operator(H, theta)
    assert np.isclose((np.trace(Ht) - 2) / 2, np.cos(theta))
    assert np.allclose((Ht - np.linalg.inv(Ht)) / (2 * np.sin(theta)), H, atol=1e-9)


def test_kernel_is_the_axis():
    w, c = np.array([0.0, 0.0, 1.0]), np.array([1.0, 2.0, 0.0])
    T = pr.from_twist(w, c)
    line = pr.axis_line(T)
    assert line.shape == (2, 4)
    # The axis' point at infinity and a point on it are in the kernel.
    for X in (np.r_[w, 0.0], np.r_[c + 3 * w, 1.0]):
        coeffs = np.linalg.lstsq(line.T, X, rcond=None)[0]
        assert np.allclose(line.T @ coeffs, X, atol=1e-10)


def test_chart_is_minimal_and_derivatives_match():
    rng = np.random.default_rng(3)
    H0 = random_operator(rng)
    B = pr.chart_basis(H0)
    assert B.shape == (10, 4, 4)
    # No basis direction is in the centraliser: each moves the operator.
    first_order = np.stack([(E @ H0 - H0 @ E).ravel() for E in B])
    assert np.linalg.matrix_rank(first_order, tol=1e-8) == 10
    delta = 0.05 * rng.normal(size=10)
    H, X = pr.chart_derivatives(H0, B, delta)
    assert pr.is_projective_rotation(H, tol=1e-8)
    for k in range(10):
        d = np.zeros(10)
        d[k] = 1e-6
        fd = (pr.chart_apply(H0, B, delta + d) - pr.chart_apply(H0, B, delta - d)) / 2e-6
        assert np.allclose(fd, X[k] @ H - H @ X[k], atol=1e-6)


def test_projection_onto_manifold_is_identity_on_it_and_close_nearby():
    rng = np.random.default_rng(4)
    H = random_operator(rng)
    assert np.allclose(pr.project_to_manifold(H), H, atol=1e-9)
    noisy = H + 1e-4 * rng.normal(size=(4, 4))
    P = pr.project_to_manifold(noisy)
    assert pr.is_projective_rotation(P)
    assert np.linalg.norm(P - H) < 1e-2 * np.linalg.norm(H)


def test_linear_initialiser_exact_on_noise_free_motion():
    rng = np.random.default_rng(5)
    H = random_operator(rng)
    X0 = np.c_[rng.normal(size=(5, 3)), np.ones(5)]
    angles = np.linspace(-0.6, 0.6, 7)
    pts = np.einsum("kij,mj->kmi", pr.expm_operator(H, angles), X0)
    pts *= rng.uniform(0.5, 2.0, size=pts.shape[:2])[..., None]  # projective scale is free
    pts[2, 1] = np.nan  # a missing marker
    est = pr.operator_from_motion(pts, angles)
    assert np.allclose(est, H, atol=1e-7)


def test_a_long_trial_motion_uses_a_bounded_spread_of_position_pairs():
    """3,000 positions of one joint (K²/2 = 4.5 million pairs, 9 GB of normal matrices before):
    at most MAX_PAIRS pairs, spread over every position and span, the same operator."""
    import tracemalloc

    rng = np.random.default_rng(5)
    H = random_operator(rng)
    X0 = np.c_[rng.normal(size=(5, 3)), np.ones(5)]
    angles = np.linspace(-0.6, 0.6, 3000)
    pts = np.einsum("kij,mj->kmi", pr.expm_operator(H, angles), X0)
    pairs, G, _r = pr.pair_normal_equations(pts, lambda k, l: np.ones(len(k), bool))
    assert len(pairs) == pr.MAX_PAIRS and len(np.unique(pairs)) > 2900  # (nearly) every position
    spans = np.abs(angles[pairs[:, 1]] - angles[pairs[:, 0]])
    assert spans.min() < 0.01 and spans.max() > 1.1
    tracemalloc.start()
    try:
        est = pr.operator_from_motion(pts, angles)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert np.allclose(est, H, atol=1e-7)
    assert peak < 300 * 2**20, f"{peak / 2**20:.0f} MB"


@pytest.mark.parametrize(
    "points, angles, match",
    [
        (np.zeros((5, 3, 3)), np.zeros(5), "shape"),
        (np.ones((5, 3, 4)), np.zeros(4), "angles"),
        (np.ones((5, 3, 4)), np.array([0, 0, 0, 1, 1.0]), "distinct"),
    ],
)
def test_initialiser_rejects_bad_input(points, angles, match):
    with pytest.raises(ValueError, match=match):
        pr.operator_from_motion(points, angles)


def test_bad_shapes_raise():
    with pytest.raises(ValueError):
        pr.expm_operator(np.eye(3), 0.1)
    with pytest.raises(ValueError):
        pr.from_twist(np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError):
        pr.expm_operator(np.full((4, 4), np.nan), 0.1)


def test_circle_inliers_flag_images_off_their_markers_circle():
    from projkin.sim.faults import corrupt_images
    from projkin.sim.scene import make_scene
    from projkin.sim.trials import make_trials

    rng = np.random.default_rng(4)
    trials = make_trials(make_scene("ur5"), sigma=0.3, rng=rng, joints=[1], truth=False)
    images = np.stack([trials.left, trials.right], axis=1)  # (K, 2, M, 2)
    bad, outlier, lost = corrupt_images(images, rng, outliers=0.1, missing=0.05)
    keep = pr.circle_inliers(bad, trials.q[:, 1], threshold_px=3.0)
    assert keep.shape == bad.shape[:3] and outlier.sum() >= 3
    assert not keep[outlier].any()  # every displaced image is flagged
    assert not keep[lost].any()  # and a missing one is not "kept"
    assert keep[~outlier & ~lost].mean() > 0.95
    # Clean images all fit.
    assert pr.circle_inliers(images, trials.q[:, 1], threshold_px=3.0).all()
    with pytest.raises(ValueError, match="angles"):
        pr.circle_inliers(bad, trials.q[:3, 1], threshold_px=3.0)


def test_twist_from_metric_motion_recovers_the_axis_from_a_short_one_sided_motion():
    rng = np.random.default_rng(3)
    w = rng.normal(size=3)
    c = rng.normal(size=3)
    truth = pr.from_twist(w, c)
    markers = np.c_[rng.normal(size=(4, 3)) + 2.0, np.ones(4)]
    angles = np.linspace(0.1, 0.7, 9)  # one side of the reference, 0.6 rad
    pts = np.einsum("kij,mj->kmi", pr.expm_operator(truth, angles - 0.4), markers)[..., :3]
    pts += rng.normal(scale=1e-3, size=pts.shape)
    pts[2, 1] = np.nan  # an unseen marker
    est = pr.twist_from_metric_motion(pts, angles)
    # Compared by their action on points: the motion the estimate predicts for every position.
    moved = np.einsum("kij,mj->kmi", pr.expm_operator(est, angles - 0.4), markers)[..., :3]
    want = np.einsum("kij,mj->kmi", pr.expm_operator(truth, angles - 0.4), markers)[..., :3]
    assert np.abs(moved - want).max() < 0.02
    axis = est[[2, 0, 1], [1, 2, 0]]
    assert np.degrees(np.arccos(abs(axis @ w) / np.linalg.norm(w))) < 1.0


def test_twist_from_metric_motion_rejects_bad_input():
    with pytest.raises(ValueError, match="points"):
        pr.twist_from_metric_motion(np.zeros((5, 4, 4)), np.zeros(5))
    with pytest.raises(ValueError, match="three markers"):
        pts = np.random.default_rng(0).normal(size=(5, 2, 3))
        pr.twist_from_metric_motion(pts, np.linspace(0, 1, 5))
