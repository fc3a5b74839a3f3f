"""The false IK solution: on random 6R arms with random targets, the cold image IK's three
solutions can all lie in a basin that reproduces the target worse than the goal's own
configuration (or not at all), beyond the starts' spread. A best error above what a reachable
target leaves sends the search wider, and the solution that reproduces the target best wins;
check-target reports it."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.models import random_homography
from helpers.poe_arms import make_arm

from projkin.control.image_ik import LOOK_ALIKE_MARGIN_PX, expected_ik_error_px, solve_image_ik_multistart
from projkin.control.targets import check_target
from projkin.geometry.kinematics import predict_images
from projkin.model import ProjectiveModel


def _random_6r_case(seed: int, span: float = 1.2, sigma: float = 0.1):
    """A random 6R arm's exact projective model, a random goal within ±span rad of zero, and
    its images with noise σ as the target."""
    rng = np.random.default_rng(seed)
    types = ["revolute"] * 6
    arm = make_arm(types, rng, random_cameras=True)
    G = random_homography(rng)
    Gi = np.linalg.inv(G)
    X = arm.markers_world(np.zeros(6))
    model = ProjectiveModel(operators=np.stack([Gi @ T @ G for T in arm.twists]),
                            markers=np.c_[X, np.ones(len(X))] @ Gi.T, P_left=arm.rig.P_left @ G,
                            P_right=arm.rig.P_right @ G, per_joint_rms_px=[sigma] * 6, residual_rms_px=sigma,
                            joint_types=types, image_size=tuple(arm.rig.image_size))
    q_goal = rng.uniform(-span, span, 6)
    pl, pr = predict_images(model, q_goal[None])
    tl = np.asarray(pl)[0] + sigma * rng.standard_normal(np.shape(pl)[1:])
    tr = np.asarray(pr)[0] + sigma * rng.standard_normal(np.shape(pr)[1:])
    return model, q_goal, tl, tr


@pytest.mark.parametrize("seed", [292, 297])  # 2 of 300 such cases (before: 44.6 and 40.8 px)
def test_check_target_reports_the_solution_that_reproduces_the_target_best(seed):
    model, q_goal, tl, tr = _random_6r_case(seed)
    at_goal = check_target(model, tl, tr, q_start=q_goal)  # from the goal itself: its own error
    assert at_goal.error_px < 0.2
    c = check_target(model, tl, tr, q_start=np.zeros(6))  # the goal is 1.6-1.9 rad from the start
    assert c.error_px <= at_goal.error_px + LOOK_ALIKE_MARGIN_PX, (c.error_px, at_goal.error_px)
    assert c.reachable == at_goal.reachable, (c.reasons, at_goal.reasons)  # 292's target leaves an image


def test_without_an_expected_error_the_narrow_search_keeps_the_look_alike():
    """The same case with the test off (expected_px=None): the search's three solutions are the
    look-alike's, 40 px off, so the wider rounds are what finds the goal."""
    model, q_goal, tl, tr = _random_6r_case(297)
    s_goal = np.stack([tl, tr])
    used = np.isfinite(s_goal).all(-1)
    kw = dict(accept_px=1.0, explore=True)
    narrow = solve_image_ik_multistart(model, s_goal, np.zeros(6), used, rng=np.random.default_rng(0), **kw)
    wide = solve_image_ik_multistart(model, s_goal, np.zeros(6), used, rng=np.random.default_rng(0),
                                     expected_px=expected_ik_error_px(model, used), **kw)
    assert narrow.error_px > 10.0
    assert wide.error_px < 0.2


def test_expected_ik_error():
    model, *_ = _random_6r_case(0, sigma=0.2)
    used = np.ones((2, 5), bool)  # 10 marker images, 20 coordinates, 6 joints
    assert expected_ik_error_px(model, used) == pytest.approx(0.2 * np.sqrt(14 / 20))
    assert expected_ik_error_px(model, used, noise_px=0.0) == 0.0
    few = np.zeros((2, 5), bool)
    few[:, :1] = True  # 2 marker images: fewer coordinates than joints, nothing is left over
    assert expected_ik_error_px(model, few) == 0.0
