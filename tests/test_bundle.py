"""Bundle adjustment of a chain: analytic Jacobians, the rigidity prior and its quadric."""

import numpy as np
import pytest
from helpers.poe_arms import twist
from scipy.linalg import expm

from projkin.estimation.bundle import ChainProblem, common_quadric, solve
from projkin.geometry import rotations as pr


def chain(rng, n=3, S=12, M=4, rigidity=0.0, still=(), free_camera=False):
    """A random projective chain seen by two random cameras, operators H_PE T_i H_PE⁻¹; the
    joints in `still` never move."""
    H_PE = np.eye(4) + 0.2 * rng.normal(size=(4, 4))
    ops = np.stack([H_PE @ pr.from_twist(rng.normal(size=3), 0.5 * rng.normal(size=3))
                    @ np.linalg.inv(H_PE) for _ in range(n)])
    markers = np.c_[rng.normal(scale=0.3, size=(M, 3)), np.ones(M)]
    cameras = np.stack([np.c_[np.eye(3), [0.0, 0.0, 4.0]], np.c_[np.eye(3), [0.5, 0.0, 4.0]]])
    cameras = cameras + 0.02 * rng.normal(size=cameras.shape)
    t = rng.uniform(-0.5, 0.5, size=(S, n))
    t[:, list(still)] = 0.0
    prob = ChainProblem(t=t, obs=np.zeros((S, 2, M, 2)), cameras=cameras, operators=ops,
                        markers=markers, free_joints=list(range(n)), free_markers=True,
                        rigidity=rigidity, free_camera=free_camera)
    r, _ = prob.evaluate(prob.x0(), with_jac=False)
    prob.obs = r[: prob.obs.size].reshape(prob.obs.shape)  # exact images of the true chain
    prob.obs_filled = prob.obs.copy()
    return prob, H_PE


@pytest.mark.parametrize("rigidity, free_camera", [(0.0, False), (50.0, False), (50.0, True)])
def test_analytic_jacobian_matches_finite_differences(rigidity, free_camera):
    rng = np.random.default_rng(0)
    prob, _ = chain(rng, rigidity=rigidity, free_camera=free_camera)
    x = prob.x0() + 1e-3 * rng.normal(size=prob.n_params)
    _, J = prob.evaluate(x)
    h = 1e-6
    Jn = np.stack([(prob.evaluate(x + h * e, False)[0] - prob.evaluate(x - h * e, False)[0]) / (2 * h)
                   for e in np.eye(len(x))], axis=1)
    assert J.shape == Jn.shape == (prob.obs.size + (10 * 3 if rigidity else 0), prob.n_params)
    assert np.abs(J - Jn).max() < 1e-6 * max(1.0, np.abs(J).max())


def test_common_quadric_of_a_rigid_chain_is_the_dual_absolute_quadric():
    rng = np.random.default_rng(1)
    prob, H_PE = chain(rng, n=4)
    Q, res = common_quadric(prob.operators)
    truth = H_PE @ np.diag([1.0, 1.0, 1.0, 0.0]) @ H_PE.T
    truth /= np.linalg.norm(truth)
    assert res.shape == (4,) and res.max() < 1e-10
    assert min(np.abs(Q - truth).max(), np.abs(Q + truth).max()) < 1e-8


def test_rigidity_prior_leaves_an_exact_chain_exact_and_is_zero_on_it():
    rng = np.random.default_rng(2)
    prob, _ = chain(rng, rigidity=100.0)
    r, _ = prob.evaluate(prob.x0(), with_jac=False)
    assert np.abs(r).max() < 1e-9
    ops = prob.operators.copy()
    prob.operators = ops + 1e-3 * rng.normal(size=ops.shape)  # off the manifold: re-project
    prob.operators = np.stack([pr.project_to_manifold(H) for H in prob.operators])
    prob._recentre()
    solve(prob, loss="huber")
    assert prob.observation_errors().max() < 1e-7
    assert common_quadric(prob.operators)[1].max() < 1e-7


def test_rigidity_prior_pins_a_joint_its_data_leave_free():
    # Joint 2 never moves in the data: the images say nothing about its operator, but the prior
    # makes it annihilate the quadric the other joints share (it becomes a rigid twist again).
    rng = np.random.default_rng(3)
    prob, H_PE = chain(rng, n=3, rigidity=100.0, still=(2,))
    truth = H_PE @ np.diag([1.0, 1.0, 1.0, 0.0]) @ H_PE.T
    truth /= np.linalg.norm(truth)
    prob.operators[2] = pr.project_to_manifold(prob.operators[2] + 0.05 * rng.normal(size=(4, 4)))
    prob._recentre()
    H = prob.operators[2]
    assert np.linalg.norm(H @ truth + truth @ H.T) / np.linalg.norm(H) > 1e-2
    solve(prob, loss="linear")
    assert prob.observation_errors().max() < 1e-7
    Q, H = prob.quadric, prob.operators[2]
    assert min(np.abs(Q - truth).max(), np.abs(Q + truth).max()) < 1e-6
    assert np.linalg.norm(H @ Q + Q @ H.T) / np.linalg.norm(H) < 1e-6


def test_epipolar_basis_spans_exactly_what_changes_the_fundamental_matrix():
    from projkin.estimation.bundle import epipolar_basis
    from projkin.geometry.stereo import project, triangulate

    rng = np.random.default_rng(4)
    P_left, P_right = rng.normal(size=(2, 3, 4))
    B = epipolar_basis(P_left, P_right)
    assert B.shape == (7, 3, 4)
    assert np.allclose(np.einsum("kij,lij->kl", B, B), np.eye(7), atol=1e-10)
    X = np.c_[rng.normal(size=(20, 3)), np.ones(20)]
    x_left = project(P_left, X)

    def epipolar_distance(P2):  # how far the right images move off the first pair's geometry
        x_right = project(P2, X)
        Y = triangulate(P_left, P_right, x_left, x_right)
        return np.abs(project(P_right, Y) - x_right).max()

    # A change of frame that keeps P_left (up to scale) keeps the epipolar geometry ...
    G = np.linalg.svd(np.c_[np.kron(P_left, np.eye(4)), -P_left.ravel()])[2][-5:]
    Xg = G[1, :16].reshape(4, 4)
    gauge = P_right @ (np.eye(4) + 1e-3 * Xg)
    assert epipolar_distance(gauge) < 1e-8
    assert np.abs(np.einsum("kij,ij->k", B, P_right @ Xg)).max() < 1e-10
    # ... and every basis direction changes it.
    for D in B:
        assert epipolar_distance(P_right + 1e-3 * D) > 1e-6


@pytest.mark.parametrize("rigidity", [0.0, 50.0])
def test_given_charts_are_used_as_they_are(rigidity):
    # A stored linearisation's bases and cameras, not fresh ones: the same residuals and Jacobian
    # as a problem whose bases were set by hand after construction (the old way).
    rng = np.random.default_rng(4)
    prob, _ = chain(rng, rigidity=rigidity, free_camera=True)
    bases = {i: -b for i, b in prob.bases.items()}  # another valid basis: the signs flipped
    cameras = prob.cameras * 3.0  # not normalised: must stay as given
    given = ChainProblem(t=prob.t, obs=prob.obs, cameras=cameras, operators=prob.operators,
                         markers=prob.markers, free_joints=prob.free_joints, free_markers=True,
                         rigidity=rigidity, free_camera=True, charts=(bases, -prob.camera_basis))
    assert all(np.array_equal(given.bases[i], bases[i]) for i in bases)
    assert np.array_equal(given.cameras, cameras) and np.array_equal(given.camera_basis, -prob.camera_basis)
    by_hand = ChainProblem(t=prob.t, obs=prob.obs, cameras=cameras, operators=prob.operators,
                           markers=prob.markers, free_joints=prob.free_joints, free_markers=True,
                           rigidity=rigidity, free_camera=True)
    by_hand.bases, by_hand.cameras, by_hand.camera_basis = bases, cameras, -prob.camera_basis
    x = given.x0() + 1e-3 * rng.normal(size=given.n_params)
    r1, J1 = given.evaluate(x)
    r2, J2 = by_hand.evaluate(x)
    assert np.allclose(r1, r2) and np.allclose(J1, J2)


def _reference_residuals(prob: ChainProblem, x: np.ndarray) -> np.ndarray:
    """`ChainProblem.evaluate`'s pixel residuals written out plainly: per sample, camera and
    marker, H(t) = ∏ expm(t_i Ĥ_i), one projection, the division lens's residual (docs/method.md §10)."""
    ops, markers, _ = prob.unpack(x)
    cameras, lam, centre = prob.cameras_at(x), prob.lens_at(x), prob.lens_centre_at(x)
    S, M = prob.t.shape[0], len(markers)
    r = np.zeros((S, 2, M, 2))
    for s in range(S):
        H = np.eye(4)
        for i in range(len(ops)):
            H = H @ expm(prob.t[s, i] * ops[i])
        for c in range(2):
            for m in range(M):
                p = cameras[c] @ H @ markers[m]
                uv = p[:2] / p[2]
                x_obs = prob.obs_filled[s, c, m]
                if lam is None:
                    res = uv - x_obs
                else:
                    rho2 = np.sum((x_obs - centre[c]) ** 2) / prob.lens_scale**2
                    res = (1.0 + lam[c] * rho2) * (uv - centre[c]) - (x_obs - centre[c])
                r[s, c, m] = res * prob.weights[s, c, m]
    return r.ravel()


@pytest.mark.parametrize(
    "types, S, M, lens, free_camera, free_joints",
    [
        (["revolute"], 1, 1, False, False, [0]),
        (["revolute", "prismatic", "revolute"], 7, 3, False, True, [0, 1, 2]),
        (["prismatic", "revolute", "revolute", "prismatic"], 5, 6, True, False, [1, 3]),
        (["revolute", "revolute", "prismatic"], 9, 4, True, True, [0, 1, 2]),
    ],
)
def test_evaluate_matches_a_plain_reference_on_several_shapes(types, S, M, lens, free_camera, free_joints):
    # evaluate's products are batched over samples, cameras and markers: against a loop over them
    # (residuals) and central differences of that loop (Jacobian), with missing observations.
    rng = np.random.default_rng([len(types), S, M])
    H_PE = np.eye(4) + 0.2 * rng.normal(size=(4, 4))
    twists = [twist(k, rng.normal(size=3), 0.3 * rng.normal(size=3)) for k in types]  # a slide ignores the point
    ops = np.stack([H_PE @ T @ np.linalg.inv(H_PE) for T in twists])
    markers = np.c_[rng.normal(scale=0.3, size=(M, 3)), np.ones(M)]
    cameras = np.stack([np.c_[np.eye(3), [0.0, 0.0, 4.0]], np.c_[np.eye(3), [0.5, 0.0, 4.0]]])
    cameras = cameras + 0.02 * rng.normal(size=cameras.shape)
    obs = rng.normal(scale=0.2, size=(S, 2, M, 2))
    obs[rng.random((S, 2, M)) < 0.2] = np.nan  # some markers unseen
    prob = ChainProblem(
        t=rng.uniform(-0.5, 0.5, size=(S, len(types))), obs=obs, cameras=cameras, operators=ops, markers=markers,
        free_joints=free_joints, free_markers=True, free_camera=free_camera, joint_types=types,
        lens=np.array([0.05, -0.03]) if lens else None, lens_centre=np.array([[0.01, -0.02], [0.02, 0.0]]),
        lens_scale=0.5, free_lens_centre=lens,
    )
    x = prob.x0() + 1e-3 * rng.normal(size=prob.n_params)
    r, J = prob.evaluate(x)
    ref = _reference_residuals(prob, x)
    assert r.shape == ref.shape == (S * 2 * M * 2,)
    assert np.abs(r - ref).max() < 1e-12 * max(1.0, np.abs(ref).max())
    h = 1e-6
    Jn = np.stack([(_reference_residuals(prob, x + h * e) - _reference_residuals(prob, x - h * e)) / (2 * h)
                   for e in np.eye(len(x))], axis=1)
    assert J.shape == Jn.shape
    assert np.abs(J - Jn).max() < 1e-6 * max(1.0, np.abs(J).max())
    assert np.array_equal(prob.evaluate(x, with_jac=False)[0], r)
