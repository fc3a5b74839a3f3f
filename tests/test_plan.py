"""Optimal trial design against the simulator: feasible plans that make the next fit better."""

from __future__ import annotations

import json
from functools import lru_cache

import numpy as np
import pytest

from helpers.cli import run_projkin
from projkin import io as pio
from projkin.estimation.calibration import calibrate
from projkin.estimation.plan import FORMAT_PLAN, PlanConfig, feasible, joint_travel, plan_from_json, plan_trials
from projkin.sim.scene import make_scene
from projkin.sim.trials import held_out_errors, make_trials, observe_many
from projkin.trials import TrialData



@lru_cache(maxsize=None)
def first_fit(robot: str, seed: int, random_rig: bool):
    """A model from a short first trial (5 positions, ±0.3 rad), as a user would start."""
    rng = np.random.default_rng(seed)
    scene = make_scene(robot, rng=rng, random_rig=random_rig)
    trials = make_trials(scene, span=0.3, n_positions=5, sigma=0.1, rng=np.random.default_rng(100 + seed))
    return scene, trials, calibrate(trials)


@lru_cache(maxsize=None)
def planned(robot: str, seed: int, random_rig: bool, positions: int = 9, criterion: str = "A"):
    scene, _, model = first_fit(robot, seed, random_rig)
    return plan_trials(model, scene.robot.q_lower, scene.robot.q_upper,
                       PlanConfig(positions=positions, criterion=criterion))


@pytest.mark.slow
@pytest.mark.parametrize("robot, seed, random_rig", [("ur5", 2, True), ("random6r", 4, True)])
def test_plan_is_feasible_in_the_simulator_and_in_recording_order(robot, seed, random_rig):
    scene, _, model = first_fit(robot, seed, random_rig)
    plan = planned(robot, seed, random_rig)
    n, K = scene.robot.n_joints, 9
    Q = model.reference_q
    assert plan.q.shape == (n * K, n) and np.bincount(plan.joint).tolist() == [K] * n
    assert np.all(plan.q >= scene.robot.q_lower) and np.all(plan.q <= scene.robot.q_upper)
    for i in range(n):
        rows = plan.joint == i
        others = np.delete(plan.q[rows], i, axis=1)
        assert np.allclose(others, np.delete(Q, i))  # one joint at a time, others at the reference
        v = plan.q[rows, i]
        assert np.all(np.diff(v) > 0) or np.all(np.diff(v) < 0)  # one sweep
        assert abs(v[0] - Q[i]) <= abs(v[-1] - Q[i]) + 1e-12  # from the nearer end
        gap = np.min(np.abs(np.diff(np.sort(v))))
        assert gap >= 0.5 * np.ptp(plan.intervals[i]) / (K - 1) - 1e-9
    # The truth: every marker in both images with a margin, and the plate faces both cameras.
    assert scene.visible(plan.q[0], margin=5).all()
    assert all(scene.visible(q, margin=5).all() for q in plan.q)
    for q in plan.q:
        T = scene.robot.T_world_flange(q)
        normal = T[:3, :3] @ scene.plate.T_flange_plate[:3, 2]
        to_cam = scene.rig.centers - scene.markers_world(q).mean(axis=0)
        cos = to_cam @ normal / np.linalg.norm(to_cam, axis=1)
        assert np.all(np.abs(cos) > 0.2), cos
    # The design is better than uniform spacing on the same intervals, by its own criterion.
    assert plan.objective < plan.uniform_objective
    assert plan.travel == pytest.approx(joint_travel(plan.q, Q))
    doc = plan.to_json()
    assert doc["format"] == FORMAT_PLAN and len(doc["samples"]) == n * K
    q, joint = plan_from_json(json.loads(json.dumps(doc)), n)
    assert np.allclose(q, plan.q) and (joint == plan.joint).all()


@pytest.mark.slow
def test_planned_trials_predict_better_than_uniform_ones():
    scene, _, _ = first_fit("rx90", 0, False)
    plan = planned("rx90", 0, False)
    rng = np.random.default_rng(7)
    left, right = observe_many(scene, plan.q, sigma=0.1, rng=rng)
    t_plan = TrialData(image_size=tuple(scene.rig.image_size), q=plan.q, joint=plan.joint, left=left,
                       right=right, reference_q=plan.reference_q)
    t_uniform = make_trials(scene, span=0.6, n_positions=9, sigma=0.1, rng=rng)
    e_plan = np.nanmedian(held_out_errors(scene, calibrate(t_plan)))
    e_uniform = np.nanmedian(held_out_errors(scene, calibrate(t_uniform)))
    assert e_plan <= 0.8 * e_uniform, (e_plan, e_uniform)  # measured 0.54x


@pytest.mark.slow
def test_d_optimal_plan_is_feasible_and_better_than_uniform_by_its_criterion():
    # Its fits against uniform ones: benchmarks/design.py (0.39-0.58x on 16 scenes and noise levels).
    scene, _, model = first_fit("random6r", 4, True)
    plan = planned("random6r", 4, True, criterion="D")
    a_plan = planned("random6r", 4, True)
    assert plan.criterion == "D" and plan.objective < plan.uniform_objective
    assert plan.predicted_rms_px < plan.uniform_predicted_rms_px < plan.model_predicted_rms_px
    assert not np.allclose(np.sort(plan.q, axis=0), np.sort(a_plan.q, axis=0))  # its own choice here
    assert np.bincount(plan.joint).tolist() == [9] * 6
    assert np.all(plan.q >= scene.robot.q_lower) and np.all(plan.q <= scene.robot.q_upper)
    assert all(scene.visible(q, margin=5).all() for q in plan.q)


def test_plan_refuses_bad_input():
    scene, _, model = first_fit("ur5", 2, True)
    lo, hi = scene.robot.q_lower, scene.robot.q_upper
    with pytest.raises(ValueError, match="positions"):
        plan_trials(model, lo, hi, PlanConfig(positions=2))
    with pytest.raises(ValueError, match="criterion: expected one of A, D"):
        plan_trials(model, lo, hi, PlanConfig(criterion="E"))
    with pytest.raises(ValueError, match="distortion: expected one of auto, none"):
        plan_trials(model, lo, hi, PlanConfig(distortion="division"))
    with pytest.raises(ValueError, match="reference configuration is outside"):
        plan_trials(model, model.reference_q + 0.1, hi)
    with pytest.raises(ValueError, match="lower limit must be finite and below"):
        plan_trials(model, hi, lo)
    with pytest.raises(ValueError, match="expected 6 lower"):
        plan_trials(model, lo[:5], hi[:5])
    old = pio.model_from_json({k: v for k, v in pio.model_to_json(model).items() if k != "uncertainty"})
    with pytest.raises(ValueError, match="no uncertainty"):
        plan_trials(old, lo, hi)
    # The plate check is live: no configuration shows the plate twice as large as the reference.
    assert not feasible(model, model.reference_q[None], min_plate_area=2.0)[0]
    assert feasible(model, model.reference_q[None])[0]


@pytest.mark.slow
def test_plan_command(tmp_path):
    scene, _, model = first_fit("ur5", 2, True)
    pio.save_model(model, tmp_path / "m.json")
    limits = tmp_path / "limits.json"
    limits.write_text(json.dumps({"lower": scene.robot.q_lower.tolist(), "upper": scene.robot.q_upper.tolist()}))
    r = run_projkin("plan", tmp_path / "m.json", "--joint-limits", limits, "--positions", 5,
                    "-o", tmp_path / "plan.json")
    assert r.returncode == 0, r.stderr
    assert "total joint travel" in r.stdout and "predicted held-out RMS" in r.stdout
    q, joint = plan_from_json(json.loads((tmp_path / "plan.json").read_text()), 6)
    assert np.bincount(joint).tolist() == [5] * 6
    assert np.allclose(q, planned("ur5", 2, True, 5).q)
    assert "note: the model has no lens: planned with both cameras' lens parameters free" in r.stdout
    r = run_projkin("plan", tmp_path / "m.json", "--joint-limits", limits, "--positions", 5, "--distortion", "none",
            "-o", tmp_path / "plan_none.json")
    assert r.returncode == 0 and "no lens" not in r.stdout, r.stderr
    q_none, _ = plan_from_json(json.loads((tmp_path / "plan_none.json").read_text()), 6)
    assert np.allclose(q_none, plan_trials(model, scene.robot.q_lower, scene.robot.q_upper,
                                           PlanConfig(positions=5, distortion="none")).q)
    # Bad input: exit 2, one error line, the existing plan untouched.
    before = (tmp_path / "plan.json").read_text()
    r = run_projkin("plan", tmp_path / "m.json", "--joint-limits", limits, "--positions", 2,
                    "-o", tmp_path / "plan.json")
    assert r.returncode == 2 and r.stderr.startswith("error: ") and "positions" in r.stderr
    assert len(r.stderr.splitlines()) == 1 and (tmp_path / "plan.json").read_text() == before
    r = run_projkin("plan", tmp_path / "m.json", "--joint-limits", limits, "--positions", 5, "--criterion", "D",
            "-o", tmp_path / "plan_d.json")
    assert r.returncode == 0 and "D-optimal" in r.stdout, r.stderr
    q, joint = plan_from_json(json.loads((tmp_path / "plan_d.json").read_text()), 6)
    assert np.bincount(joint).tolist() == [5] * 6 and all(scene.visible(qk, margin=5).all() for qk in q)
    r = run_projkin("plan", tmp_path / "m.json", "--joint-limits", limits, "--criterion", "E",
                    "-o", tmp_path / "p.json")
    assert r.returncode == 2 and "criterion" in r.stderr and not (tmp_path / "p.json").exists()
    r = run_projkin("plan", tmp_path / "m.json", "--joint-limits", tmp_path / "m.json", "-o", tmp_path / "plan.json")
    assert r.returncode == 2 and "lower" in r.stderr
    r = run_projkin("plan", tmp_path / "m.json", "--joint-limits", limits, "-o", tmp_path / "m.json")
    assert r.returncode == 2 and "refusing to overwrite" in r.stderr


def lens_pipeline(k1):
    """The pipeline a user runs on a rig whose short first trial cannot see the lens (z1, the
    default rig of seed 2, benchmarks/lens_decision.py's generator): first trial → calibrate →
    plan → the plan recorded → calibrate. Returns (scene, first model, plan, final model)."""
    scene = make_scene("z1", rng=np.random.default_rng([2, 0, 7]), random_rig=False)
    scene.rig.k1 = k1
    first = make_trials(scene, span=0.3, n_positions=5, sigma=0.1, rng=np.random.default_rng([2, 0, 7, 1, 1]))
    m0 = calibrate(first)
    plan = plan_trials(m0, scene.robot.q_lower, scene.robot.q_upper)
    left, right = observe_many(scene, plan.q, sigma=0.1, rng=np.random.default_rng([2, 0, 7, 1, 2]))
    t = TrialData(image_size=tuple(scene.rig.image_size), q=plan.q, joint=plan.joint, left=left, right=right,
                  reference_q=plan.reference_q)
    return scene, m0, plan, calibrate(t)


@pytest.mark.slow
def test_planned_trials_determine_a_lens_the_first_trial_could_not():
    from projkin.estimation.plan import design_uncertainty

    scene, m0, plan, model = lens_pipeline((-0.2, -0.16))
    # The first trial's markers stay near the image centre: no lens kept, and the model says so
    # and what to do.
    said = [w for w in m0.warnings if w.startswith("lens:")]
    assert m0.distortion is None and said and "projkin plan" in said[0], m0.warnings
    # The plan weighs λ of both cameras at 0 (the next calibrate fits a lens when the data show it).
    u = design_uncertainty(m0)
    assert u.lens is not None and np.all(u.lens == 0) and u.n_params == m0.uncertainty.n_params + 2
    assert design_uncertainty(m0, "none") is m0.uncertainty
    assert any("no lens: planned with both cameras' lens parameters" in n for n in plan.notes)
    # The planned trials determine it: kept, its standard error a fraction of its size (the
    # first trial's could not tell |λ| 0.05 from 0), and no lens warning.
    assert model.distortion is not None and not [w for w in model.warnings if w.startswith("lens:")]
    lam_se = np.sqrt(np.diag(model.uncertainty.covariance)[-2:])
    assert np.all(lam_se < 0.2 * np.abs(model.uncertainty.lens)), (lam_se, model.uncertainty.lens)
    # A lens model: "none" drops λ; an uncertainty block without it (older files) gets the model's λ.
    from dataclasses import replace

    u1 = model.uncertainty
    n = u1.n_params - u1.n_lens
    assert design_uncertainty(model, "none").n_params == n and design_uncertainty(model) is u1
    old_u = replace(u1, lens=None, lens_centre=None, free_lens_centre=False, covariance=u1.covariance[:n, :n],
                    prior_information=u1.prior_information[:n, :n])
    d = design_uncertainty(replace(model, uncertainty=old_u))
    assert d.n_params == n + 2 and np.allclose(d.lens, u1.lens) and np.allclose(d.lens_centre, u1.lens_centre)
    # What the lens costs through this pipeline, against its pinhole twin through the same one:
    # within the 1.5x floor (the default trials: 1.18x / 1.61x; measured here 1.00x / 1.20x).
    scene0, _, _, twin = lens_pipeline((0.0, 0.0))
    e, e0 = held_out_errors(scene, model), held_out_errors(scene0, twin)
    e, e0 = e[np.isfinite(e)], e0[np.isfinite(e0)]
    assert np.median(e) <= 1.5 * np.median(e0) and np.percentile(e, 95) <= 1.5 * np.percentile(e0, 95)
