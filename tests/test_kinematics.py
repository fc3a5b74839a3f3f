"""Projective kinematics and the motor–image Jacobian: known answers and finite differences."""

import numpy as np
import pytest

from helpers.models import random_model
from projkin.geometry import kinematics, rotations as pr
from projkin.geometry.jacobian import image_jacobian, point_jacobian


def test_forward_is_product_of_exponentials():
    rng = np.random.default_rng(0)
    m = random_model(rng)
    q = rng.normal(size=6)
    H = np.eye(4)
    for i in range(6):
        H = H @ pr.expm_operator(m.operators[i], q[i])
    assert np.allclose(kinematics.forward(m.operators, q), H)
    assert np.allclose(kinematics.forward(m.operators, np.zeros(6)), np.eye(4))
    assert kinematics.forward(m.operators, rng.normal(size=(3, 5, 6))).shape == (3, 5, 4, 4)


def test_operators_at_and_back_to_zero():
    rng = np.random.default_rng(1)
    m = random_model(rng)
    Q = rng.normal(size=6)
    ops_Q = kinematics.operators_at(m.operators, Q)
    assert np.allclose(kinematics.operators_at_zero(ops_Q, Q), m.operators, atol=1e-9)
    # Motion about Q: H(Q + Δ e_i) = exp(Δ Ĥ_i(Q)) H(Q)  (eq 16).
    for i in range(6):
        d = np.zeros(6)
        d[i] = 0.3
        lhs = kinematics.forward(m.operators, Q + d)
        rhs = pr.expm_operator(ops_Q[i], 0.3) @ kinematics.forward(m.operators, Q)
        assert np.allclose(lhs, rhs, atol=1e-9)


def test_point_and_image_jacobians_match_finite_differences():
    rng = np.random.default_rng(2)
    m = random_model(rng)
    q = 0.5 * rng.normal(size=6)
    X, JH = point_jacobian(m.operators, m.markers, q)
    J, s = image_jacobian(m, q)
    assert JH.shape == (4, 4, 6) and J.shape == (2, 4, 2, 6) and s.shape == (2, 4, 2)
    left, right = kinematics.predict(m, q)
    assert np.allclose(s, np.stack([left, right]))
    h = 1e-6
    for i in range(6):
        d = np.zeros(6)
        d[i] = h
        fd = (np.stack(kinematics.predict(m, q + d)) - np.stack(kinematics.predict(m, q - d))) / (2 * h)
        assert np.allclose(J[..., i], fd, rtol=1e-5, atol=1e-5)
        Xd = (kinematics.markers_at(m.operators, m.markers, q + d) - kinematics.markers_at(m.operators, m.markers, q - d)) / (2 * h)
        assert np.allclose(JH[..., i], Xd, atol=1e-6)


def test_batched_jacobian_equals_single():
    rng = np.random.default_rng(3)
    m = random_model(rng)
    qs = rng.normal(size=(5, 6))
    J, _ = image_jacobian(m, qs)
    assert J.shape == (5, 2, 4, 2, 6)
    assert np.allclose(J[3], image_jacobian(m, qs[3])[0])


def test_bad_q_raises():
    m = random_model(np.random.default_rng(4))
    with pytest.raises(ValueError, match="last dimension 6"):
        kinematics.predict(m, np.zeros(5))
    with pytest.raises(ValueError, match="NaN"):
        kinematics.forward(m.operators, np.full(6, np.nan))
    with pytest.raises(ValueError, match="operators"):
        kinematics.forward(np.zeros((6, 3, 3)), np.zeros(6))
