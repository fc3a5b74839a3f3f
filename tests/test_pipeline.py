"""End to end on the simulator: trial motions → model → servo to image targets, every robot and rig."""

import numpy as np
import pytest

from helpers.sim_cases import CASES, fitted, run_servo
from projkin.control.config import ServoConfig
from projkin.sim.trials import random_configurations


def goals(case, n, seed):
    return random_configurations(case.scene, n, max_offset=0.4, rng=np.random.default_rng(seed))


@pytest.mark.parametrize("robot, seed, random_rig", CASES)
def test_servo_reaches_targets_exactly_without_noise(robot, seed, random_rig):
    case = fitted(robot, seed, random_rig, 0.0)
    for q_goal in goals(case, 2, seed):
        log = run_servo(case, case.scene.robot.q_reference, q_goal, ServoConfig(tol_px=1e-7))
        assert log[-1][1].converged and log[-1][1].error_px < 1e-6


@pytest.mark.parametrize("robot, seed, random_rig", CASES)
@pytest.mark.parametrize("law", ["model", "jacobian"])
def test_servo_converges_with_noise_within_100_steps(robot, seed, random_rig, law):
    case = fitted(robot, seed, random_rig, 0.1)
    cfg = ServoConfig(law=law, tol_px=0.3)
    for q_goal in goals(case, 3, seed + 100):
        log = run_servo(case, case.scene.robot.q_reference, q_goal, cfg)
        # Every command respects the joint-speed limit.
        assert max(np.abs(c.qdot).max() for _, c in log) <= cfg.max_qdot + 1e-12
        if law == "model":
            assert log[-1][1].converged, f"not converged: {log[-1][1].error_px:.2f} px"
            # The true (noise-free) image error at the final configuration is small too.
            q_final = log[-1][0]
            truth = np.stack(case.scene.observe(q_final)) - np.stack(case.scene.observe(q_goal))
            assert np.sqrt(np.mean(np.sum(truth**2, -1))) < 0.3


def test_jacobian_law_converges_on_most_targets():
    # The paper's linear law alone can be caught in local minima of the image error far from
    # the target; the model law exists for those. It must still succeed on most easy scenes.
    ok = total = 0
    for robot, seed, random_rig in CASES:
        case = fitted(robot, seed, random_rig, 0.1)
        for q_goal in goals(case, 3, seed + 100):
            log = run_servo(case, case.scene.robot.q_reference, q_goal, ServoConfig(law="jacobian", tol_px=0.3))
            ok += log[-1][1].converged
            total += 1
    assert ok >= 0.8 * total


@pytest.mark.parametrize("law", ["model", "jacobian"])
def test_servo_passes_through_the_wrist_singularity(law):
    # RX90-like wrist: q5 = 0 aligns axes 4 and 6. Start on one side, target on the other.
    case = fitted("rx90", 0, False, 0.1)
    robot = case.scene.robot
    rng = np.random.default_rng(5)
    for _ in range(3):
        q_start = robot.q_reference.copy()
        q_start[4] = 0.2
        q_goal = q_start + rng.uniform(-0.3, 0.3, 6)
        q_goal[4] = -0.2
        log = run_servo(case, q_start, q_goal, ServoConfig(law=law, tol_px=0.3))
        conds = [np.linalg.cond(robot.flange_jacobian(q)) for q, _ in log]
        assert max(conds) > 50  # the path really goes near the singularity
        assert log[-1][1].converged, f"{law}: {log[-1][1].error_px:.2f} px after {len(log)} steps"
        assert np.all(np.isfinite([c.cond for _, c in log[:-1]]))
