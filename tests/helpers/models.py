"""Small projective models with known answers, built without calibrating."""

from __future__ import annotations

import numpy as np

from projkin.geometry import rotations as pr
from projkin.model import JointReport, ProjectiveModel


def projective_model(n_joints: int = 6, n_markers: int = 4, seed: int = 3) -> ProjectiveModel:
    """A model with genuine projective rotations (H_J Ĵ H_J⁻¹) and cameras looking at the markers."""
    rng = np.random.default_rng(seed)
    J = np.zeros((4, 4))
    J[0, 1], J[1, 0] = -1.0, 1.0
    ops = []
    for _ in range(n_joints):
        H = np.eye(4) + 0.3 * rng.normal(size=(4, 4))
        ops.append(H @ J @ np.linalg.inv(H))
    markers = np.c_[rng.normal(scale=0.2, size=(n_markers, 3)), np.ones(n_markers)]
    K = np.array([[800.0, 0, 512], [0, 800, 384], [0, 0, 1]])
    P_left = K @ np.c_[np.eye(3), [0.0, 0.0, 5.0]]
    P_right = K @ np.c_[np.eye(3), [-0.5, 0.0, 5.0]]
    return ProjectiveModel(np.array(ops), markers, P_left, P_right, residual_rms_px=0.1,
                           per_joint_rms_px=[0.1] * n_joints,
                           joints=[JointReport(i, 5, 0.2, 0.1) for i in range(n_joints)])


def random_model(rng, n=6, M=4) -> ProjectiveModel:
    """Random twists seen through a random homography, random cameras with the markers in front."""
    H_PE = np.eye(4) + 0.2 * rng.normal(size=(4, 4))
    ops = np.stack(
        [np.linalg.inv(H_PE) @ pr.from_twist(rng.normal(size=3), rng.normal(size=3)) @ H_PE for _ in range(n)]
    )
    markers = np.c_[rng.normal(size=(M, 3)), np.ones(M)]
    P = rng.normal(size=(2, 3, 4))
    # Put the markers well in front of both cameras.
    for c in range(2):
        P[c, :2] *= 300.0  # pixels: hundreds per unit
        P[c, 2] = [0.0, 0.0, 0.0, 10.0]
    return ProjectiveModel(operators=ops, markers=markers, P_left=P[0], P_right=P[1])


def plant_model(seed=0):
    """`random_model` in a big image with its markers inside it, and the generator that made it."""
    rng = np.random.default_rng(seed)
    model = random_model(rng)
    # Its random cameras image the markers around (0, 0): shift them into a big image, so that
    # targets are inside the images (the servo refuses others).
    T = np.array([[1.0, 0.0, 5000.0], [0.0, 1.0, 5000.0], [0.0, 0.0, 1.0]])
    model.P_left, model.P_right = T @ model.P_left, T @ model.P_right
    model.image_size = (10000, 10000)
    return model, rng


def true_model(scene) -> ProjectiveModel:
    """The simulator's metric truth as a projective model (the frame is the world): joint twists
    at q = 0 (eq 11) and the markers at q = 0, so the model's predictions are the true images."""
    n = scene.robot.n_joints
    points, dirs = scene.robot.joint_axes(np.zeros(n))
    ops = []
    for c, w in zip(points, dirs):
        W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        T = np.zeros((4, 4))
        T[:3, :3], T[:3, 3] = W, -W @ c
        ops.append(T)
    X = scene.markers_world(np.zeros(n))
    return ProjectiveModel(np.array(ops), np.c_[X, np.ones(len(X))], scene.rig.P_left, scene.rig.P_right,
                           image_size=scene.rig.image_size, residual_rms_px=0.0, per_joint_rms_px=[0.0] * n)


def random_homography(rng) -> np.ndarray:
    """A random projective change of frame G (4, 4) with |det G| = 1."""
    G = np.eye(4) + 0.3 * rng.normal(size=(4, 4))
    return G / np.cbrt(abs(np.linalg.det(G)))


def small_model(types) -> ProjectiveModel:
    """A `helpers.poe_arms` arm with these joint types as a projective model, in a random frame."""
    from helpers.poe_arms import make_arm

    rng = np.random.default_rng(8)
    G = random_homography(rng)
    Gi = np.linalg.inv(G)
    arm = make_arm(types, rng)
    X = arm.markers_world(np.zeros(len(types)))
    return ProjectiveModel(operators=np.stack([Gi @ T @ G for T in arm.twists]),
                           markers=np.c_[X, np.ones(len(X))] @ Gi.T, P_left=arm.rig.P_left @ G,
                           P_right=arm.rig.P_right @ G, per_joint_rms_px=[0.1] * len(types),
                           residual_rms_px=0.1, joint_types=types)
