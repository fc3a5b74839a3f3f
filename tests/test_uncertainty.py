"""The model's uncertainty against the simulator: NEES on held-out configurations, file, command."""

from __future__ import annotations

import json
from functools import cache

import numpy as np
import pytest
from helpers.cli import run_projkin

from projkin import io as pio
from projkin.estimation.calibration import calibrate
from projkin.estimation.uncertainty import (
    nees,
    predicted_error,
    prediction_covariance,
    typical_configurations,
    typical_error,
    uncertainty_from_trials,
)
from projkin.geometry.kinematics import predict, predict_images
from projkin.sim.scene import make_scene
from projkin.sim.trials import make_trials, observe_many, random_configurations

# (robot, seed, random rig): default rigs and random arms and rigs.
SCENES = [("rx90", 0, False), ("ur5", 2, True), ("random6r", 3, True), ("random6r", 5, True)]


@cache
def fitted(robot: str, seed: int, random_rig: bool, sigma: float):
    scene = make_scene(robot, rng=np.random.default_rng(seed), random_rig=random_rig)
    # An independent noise draw per level (not the same draw scaled).
    trials = make_trials(scene, sigma=sigma, rng=np.random.default_rng([seed, int(round(1000 * sigma))]))
    return scene, trials, calibrate(trials)


@pytest.mark.slow
@pytest.mark.parametrize("sigma", [0.1, 0.5])
def test_held_out_nees_and_predicted_error_match_the_truth(sigma):
    z_all, sq_pred, sq_meas = [], [], []
    for robot, seed, random_rig in SCENES:
        scene, _, model = fitted(robot, seed, random_rig, sigma)
        u = model.uncertainty
        assert u is not None and u.gauge_dims == 0
        assert abs(u.sigma_px - sigma) < 0.1 * sigma  # σ̂ from the residual over the dof
        q = random_configurations(scene, 100, max_offset=0.5, rng=np.random.default_rng(123))
        truth = np.stack(observe_many(scene, q), axis=1)  # (K, 2, M, 2), noise-free
        e = np.stack(predict(model, q), axis=1) - truth
        C = prediction_covariance(u, q)
        assert C.shape == q.shape[:1] + (2, scene.n_markers, 2, 2)
        z = nees(e, C)
        assert np.isfinite(z).all()
        # One fit's errors at 100 configurations share one parameter error: a scene's mean NEES
        # scatters (0.6-3.9 over 36 fits, mean 1.75), so the bounds per scene are loose ...
        assert 0.5 < z.mean() < 5.0, (robot, seed, z.mean())
        z_all.append(z.ravel())
        measured = float(np.sqrt(np.mean(np.sum(e**2, axis=-1))))
        predicted = predicted_error(model, q)["rms_px"]
        assert 0.5 < predicted / measured < 2.0, (robot, seed, predicted, measured)
        sq_pred.append(predicted**2)
        sq_meas.append(measured**2)
    # ... and tight over the scenes: χ² with 2 dof has mean 2.
    z = np.concatenate(z_all)
    assert 1.2 <= z.mean() <= 3.5, z.mean()
    ratio = np.sqrt(np.mean(sq_pred) / np.mean(sq_meas))
    assert abs(ratio - 1) <= 0.3, ratio


def test_covariance_is_symmetric_psd_and_scales_with_the_noise():
    _, _, m1 = fitted("ur5", 2, True, 0.1)
    _, _, m5 = fitted("ur5", 2, True, 0.5)
    for m in (m1, m5):
        S = m.uncertainty.covariance
        assert np.allclose(S, S.T) and np.linalg.eigvalsh(S).min() > -1e-12 * np.abs(S).max()
    q = m1.reference_q[None] + np.array([[0.3, -0.2, 0.1, 0.4, -0.3, 0.2]])
    ratio = np.trace(prediction_covariance(m5.uncertainty, q), axis1=-2, axis2=-1) \
        / np.trace(prediction_covariance(m1.uncertainty, q), axis1=-2, axis2=-1)
    assert np.allclose(ratio, 25, rtol=0.3)  # same data up to the noise amplitude: σ² ratio


def test_model_file_keeps_the_uncertainty_and_old_files_load(tmp_path):
    _, trials, model = fitted("rx90", 0, False, 0.1)
    pio.save_model(model, tmp_path / "m.json")
    back = pio.load_model(tmp_path / "m.json")
    q = model.reference_q[None] + np.linspace(-0.4, 0.4, 6)[:, None] * np.ones(6)
    assert np.allclose(prediction_covariance(back.uncertainty, q), prediction_covariance(model.uncertainty, q),
                       rtol=1e-12, atol=1e-15)
    doc = pio.model_to_json(model)
    del doc["uncertainty"]
    old = pio.model_from_json(doc)
    assert old.uncertainty is None
    # Recomputed from the trials at the model: the same covariance (no refit).
    again = uncertainty_from_trials(old, trials)
    assert np.allclose(prediction_covariance(again, q), prediction_covariance(model.uncertainty, q), rtol=1e-3)
    bad = pio.model_to_json(model)
    bad["uncertainty"]["covariance"] = bad["uncertainty"]["covariance"][:-1]
    with pytest.raises(ValueError, match=r"m\.json: uncertainty: covariance: expected shape"):
        pio.model_from_json(bad, "m.json")


def test_typical_error_is_the_calibrate_report_line():
    _, trials, model = fitted("random6r", 3, True, 0.1)
    e = typical_error(model, trials)
    assert e["n"] > 100 and 0.02 < e["median_px"] < e["rms_px"] < 0.5
    with pytest.raises(ValueError, match="lower <= upper"):
        typical_configurations(np.zeros(2), np.zeros(2), -np.ones(2), 3, np.random.default_rng(0))


def test_predict_covariance_command(tmp_path):
    _, trials, model = fitted("rx90", 0, False, 0.1)
    pio.save_model(model, tmp_path / "m.json")
    pio.save_trials(trials, tmp_path / "t.json")
    q = model.reference_q[None] + np.array([[0.0] * 6, [0.2, -0.1, 0.1, 0.3, -0.2, 0.4]])
    (tmp_path / "qs.json").write_text(json.dumps({"q": q.tolist()}))
    r = run_projkin("predict", tmp_path / "m.json", "--q-file", tmp_path / "qs.json", "--covariance")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) == {"left", "right", "left_cov", "right_cov"}
    C = np.asarray(out["right_cov"], dtype=float)
    assert C.shape == (2, 4, 2, 2)
    assert np.allclose(C, prediction_covariance(model.uncertainty, q)[:, 1])
    # A model file without the block: a clear error, or the covariance from its trials.
    doc = pio.model_to_json(model)
    del doc["uncertainty"]
    (tmp_path / "old.json").write_text(json.dumps(doc))
    r = run_projkin("predict", tmp_path / "old.json", "--q-file", tmp_path / "qs.json", "--covariance")
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.startswith("error: ") and "no \"uncertainty\" block" in r.stderr and "--trials" in r.stderr
    r = run_projkin("predict", tmp_path / "old.json", "--q-file", tmp_path / "qs.json", "--covariance",
            "--trials", tmp_path / "t.json")
    assert r.returncode == 0, r.stderr
    assert np.allclose(np.asarray(json.loads(r.stdout)["right_cov"], dtype=float), C, rtol=1e-3)


def test_lab_ellipses_have_the_covariance_axes_and_a_round_magnification():
    from app.overlays import ellipse_polylines, magnification

    C = np.array([[[4.0, 0.0], [0.0, 1.0]], [[1e-4, 0.0], [0.0, 1e-4]]])
    centres = np.array([[100.0, 50.0], [np.nan, np.nan]])
    polys = ellipse_polylines(centres, C, sigmas=3.0, k=10.0)
    assert len(polys) == 1  # none for a missing prediction
    d = polys[0] - centres[0]
    assert np.isclose(np.abs(d[:, 0]).max(), 3 * 2 * 10) and np.isclose(np.abs(d[:, 1]).max(), 3 * 1 * 10, rtol=1e-2)
    assert [magnification(np.array([a]), 30.0, 1e6) for a in (40.0, 20.0, 7.0, 0.04)] == [1.0, 2.0, 5.0, 1000.0]
    # Never more than the cap (×1000 drew the ellipses over everything): at most ×100 by default.
    assert magnification(np.array([0.001])) == 100.0 and magnification(np.array([0.04]), 30.0, 100.0) == 100.0


def test_metric_std_covers_the_true_errors_of_the_linear_upgrade():
    from projkin.metric import self_calibrate
    from projkin.metric.std import metric_std

    z = []
    for scene in SCENES[:2]:
        _, trials, model = fitted(*scene, 0.5)
        std = metric_std(model, n=20)
        assert std["n_samples"] >= 18
        truth = trials.meta["truth"]
        r = self_calibrate(model, refine=False)
        for k in ("axis_angles_deg", "K_left", "K_right"):
            s = np.asarray(std[k])
            used = s > 1e-9  # the constant entries of K (zeros, K[2, 2] = 1) have none
            assert used.any()
            z.append(((np.asarray(getattr(r, k)) - np.asarray(truth[k])) / np.where(used, s, 1))[used])
    z = np.concatenate(z)
    # Normalised errors: RMS near 1 if the std is right (not 10x off either way).
    assert 0.3 < np.sqrt(np.mean(z**2)) < 3.0, np.sqrt(np.mean(z**2))


def test_metric_std_command(tmp_path):
    _, _, model = fitted("rx90", 0, False, 0.1)
    pio.save_model(model, tmp_path / "m.json")
    r = run_projkin("metric", tmp_path / "m.json", "--std", 8)
    assert r.returncode == 0, r.stderr
    std = json.loads(r.stdout)["std"]
    assert len(std["axis_angles_deg"]) == 5 and np.asarray(std["K_left"]).shape == (3, 3)
    assert 0 < max(std["axis_angles_deg"]) < 1.0  # degrees, at σ = 0.1 px
    r = run_projkin("metric", tmp_path / "m.json", "--std", 1)
    assert r.returncode == 2 and "--std" in r.stderr


# Prismatic and mixed arms (tests/helpers/poe_arms.py: made with scipy's expm, independently of the model).
POE_ARMS = [(("prismatic", "revolute", "revolute", "prismatic"), 1, 0.1),
            (("revolute", "prismatic", "revolute"), 2, 0.5),
            (("revolute", "revolute", "prismatic", "revolute"), 4, 0.5)]


@cache
def poe_fitted(types: tuple, seed: int, sigma: float):
    from helpers.poe_arms import make_arm, trial_data

    arm = make_arm(list(types), np.random.default_rng(seed), random_cameras=seed % 2 == 0)
    trials = trial_data(arm, sigma, np.random.default_rng(100 + seed))
    return arm, trials, calibrate(trials)


def test_prismatic_and_mixed_arms_have_a_covariance_with_held_out_nees_near_two():
    from helpers.poe_arms import held_out

    z_all = []
    for types, seed, sigma in POE_ARMS:
        arm, _, model = poe_fitted(types, seed, sigma)
        u = model.uncertainty
        assert u is not None and not [w for w in model.warnings if "uncertainty" in w]
        # Each joint's own chart: 6 coordinates for a slide, 10 for a rotation.
        assert u.joint_types == list(types) and u.dofs == [6 if t == "prismatic" else 10 for t in types]
        assert u.covariance.shape == (u.n_params,) * 2 and u.gauge_dims == 0
        assert abs(u.sigma_px - sigma) < 0.1 * sigma
        q = held_out(arm, 100, np.random.default_rng(7))
        truth = np.stack([np.stack(arm.observe(qk, 0.0, np.random.default_rng(0))) for qk in q])  # noise-free
        e = np.stack(predict(model, q), axis=1) - truth
        z = nees(e, prediction_covariance(u, q))
        assert np.isfinite(z).all()
        assert 0.5 < z.mean() < 5.0, (types, z.mean())  # measured 1.06, 1.57, 1.89
        measured = float(np.sqrt(np.mean(np.sum(e**2, axis=-1))))
        assert 0.5 < predicted_error(model, q)["rms_px"] / measured < 2.0, types
        z_all.append(z.ravel())
        # The file keeps the per-kind bases.
        back = pio.model_from_json(json.loads(json.dumps(pio.model_to_json(model))))
        assert back.uncertainty.joint_types == list(types)
        assert np.allclose(prediction_covariance(back.uncertainty, q[:5]), prediction_covariance(u, q[:5]))
    z = np.concatenate(z_all)
    assert 1.2 <= z.mean() <= 3.5, z.mean()  # χ² with 2 dof: mean 2; measured 1.51


def test_predict_covariance_and_plan_on_a_mixed_arm(tmp_path):
    from projkin.estimation.plan import PlanConfig, plan_from_json, plan_trials

    arm, trials, model = poe_fitted(*POE_ARMS[1])
    # Recomputed from the trials (a file without the block): the covariance the fit kept.
    again = uncertainty_from_trials(pio.model_from_json({k: v for k, v in pio.model_to_json(model).items()
                                                         if k != "uncertainty"}), trials)
    q = trials.q[::7]
    assert np.allclose(prediction_covariance(again, q), prediction_covariance(model.uncertainty, q), rtol=1e-3)
    pio.save_model(model, tmp_path / "m.json")
    (tmp_path / "qs.json").write_text(json.dumps({"q": q.tolist()}))
    r = run_projkin("predict", tmp_path / "m.json", "--q-file", tmp_path / "qs.json", "--covariance")
    assert r.returncode == 0, r.stderr
    C = np.asarray(json.loads(r.stdout)["left_cov"], dtype=float)
    assert np.allclose(C, prediction_covariance(model.uncertainty, q)[:, 0])
    # plan: metres for the slide, radians for the rotations; a feasible design better than uniform.
    lo, hi = np.array([-np.pi, -0.3, -np.pi]), np.array([np.pi, 0.3, np.pi])
    (tmp_path / "limits.json").write_text(json.dumps({"lower": lo.tolist(), "upper": hi.tolist()}))
    r = run_projkin("plan", tmp_path / "m.json", "--joint-limits", tmp_path / "limits.json", "--positions", 5,
            "-o", tmp_path / "plan.json")
    assert r.returncode == 0, r.stderr
    qp, joint = plan_from_json(json.loads((tmp_path / "plan.json").read_text()), 3)
    assert np.bincount(joint).tolist() == [5, 5, 5] and np.all(qp >= lo) and np.all(qp <= hi)
    assert all(np.isfinite(np.stack(arm.observe(qk, 0.0, np.random.default_rng(0)))).all() for qk in qp)
    plan = plan_trials(model, lo, hi, PlanConfig(positions=5))
    assert np.allclose(plan.q, qp) and plan.objective < plan.uniform_objective


def test_report_shows_the_metric_standard_deviations(tmp_path):
    from projkin.metric import report_markdown, self_calibrate
    from projkin.metric.std import metric_std, safe_metric_std

    _, trials, model = fitted("rx90", 0, False, 0.1)
    pio.save_model(model, tmp_path / "m.json")
    pio.save_trials(trials, tmp_path / "t.json")
    r = run_projkin("report", tmp_path / "t.json", "--model", tmp_path / "m.json", "--std", 6)
    assert r.returncode == 0, r.stderr
    text = r.stdout
    assert "### Standard deviations (from the fit's covariance)" in text and "Monte Carlo over 6 models" in text
    std = metric_std(model, n=6)  # the same seeded draws as the report's
    section = text.split("### Standard deviations")[1].split("###")[0]
    rows = [line for line in section.splitlines() if line.startswith("| left |")]
    fx_std = float(rows[0].split("|")[2])
    assert fx_std == pytest.approx(std["K_left"][0, 0], rel=1e-2) and fx_std > 0
    assert f"| {std['axis_angles_deg'][0]:.3g} |" in text
    # Without an uncertainty block the report says why; --std 0 leaves the section out.
    old = pio.model_from_json({k: v for k, v in pio.model_to_json(model).items() if k != "uncertainty"})
    md = report_markdown(old, self_calibrate(old, refine=False), std=safe_metric_std(old))
    assert "Not available: the model has no uncertainty block" in md
    r = run_projkin("report", tmp_path / "t.json", "--model", tmp_path / "m.json", "--std", 0)
    assert r.returncode == 0 and "Standard deviations" not in r.stdout
    r = run_projkin("report", tmp_path / "t.json", "--model", tmp_path / "m.json", "--std", 1)
    assert r.returncode == 2 and r.stderr.startswith("error: --std")


# A lens (OpenCV polynomial k1 = −0.2, made by the simulator, not the division model that is fitted).
LENS_SCENES = [("rx90", 0, False), ("ur5", 2, True)]
LENS_DRAWS = 8


@cache
def lens_fits(robot: str, seed: int, random_rig: bool):
    """The scene with k1 = −0.2 and LENS_DRAWS fits of independent noise draws (σ = 0.1 px)."""
    scene = make_scene(robot, rng=np.random.default_rng(seed), random_rig=random_rig)
    scene.rig.k1 = (-0.2, -0.2)
    models = [calibrate(make_trials(scene, sigma=0.1, rng=np.random.default_rng([seed, 100 + d])))
              for d in range(LENS_DRAWS)]
    return scene, models


@pytest.mark.slow
def test_lens_parameters_are_in_the_covariance_and_match_the_scatter_of_refits():
    from projkin.estimation.uncertainty import prediction_jacobian

    for robot, seed, random_rig in LENS_SCENES:
        scene, models = lens_fits(robot, seed, random_rig)
        q = random_configurations(scene, 40, max_offset=0.5, rng=np.random.default_rng(123))
        truth = np.stack(observe_many(scene, q), axis=1)
        preds, covs, lams, lam_se = [], [], [], []
        for m in models:
            u = m.uncertainty
            assert m.distortion is not None and u is not None and u.lens is not None, m.warnings
            assert not [w for w in m.warnings if w.startswith(("uncertainty", "no uncertainty"))], m.warnings
            assert u.n_params == sum(u.dofs) + 3 * u.n_markers + 7 + u.n_lens and u.gauge_dims == 0
            assert np.allclose(u.lens, [m.distortion[c]["lambda"] for c in ("left", "right")])
            uv, _ = prediction_jacobian(u, q)  # measured (distorted) images, as predict gives them
            assert np.allclose(uv, np.stack(predict_images(m, q), axis=1), atol=1e-9, equal_nan=True)
            preds.append(uv)
            covs.append(prediction_covariance(u, q))
            lams.append(u.lens)
            lam_se.append(np.sqrt(np.diag(u.covariance)[-2:]))
        preds, covs = np.array(preds), np.array(covs)
        # λ's standard error against the scatter of λ over the refits (8 draws: the sample std
        # is within ±40 % of the truth with probability ≈ 0.95); measured ratios 0.98-1.26.
        ratio = np.mean(lam_se, axis=0) / np.std(lams, axis=0, ddof=1)
        assert np.all((0.6 < ratio) & (ratio < 1.6)), (robot, ratio)
        # NEES of the predictions against the noise-free truth and against the refits' scatter
        # about their mean (χ², 2 dof: mean 2; measured 1.71 / 1.59 on rx90, 1.92 / 1.89 on ur5).
        z_truth = nees(preds - truth, covs)
        z_scatter = nees(preds - preds.mean(axis=0), covs) * LENS_DRAWS / (LENS_DRAWS - 1)
        assert 1.2 < np.nanmean(z_truth) < 3.2, (robot, np.nanmean(z_truth))
        assert 1.2 < np.nanmean(z_scatter) < 3.2, (robot, np.nanmean(z_scatter))


def test_lens_jacobian_columns_are_the_derivatives_of_the_distorted_predictions():
    import dataclasses

    from projkin.estimation.uncertainty import prediction_jacobian

    scene, models = lens_fits(*LENS_SCENES[1])
    m = models[0]
    q = random_configurations(scene, 5, max_offset=0.5, rng=np.random.default_rng(1))
    _, J = prediction_jacobian(m.uncertainty, q)
    base = np.stack(predict_images(m, q), axis=1)
    for c, cam in enumerate(("left", "right")):
        h = 1e-6
        d = {**m.distortion, cam: {**m.distortion[cam], "lambda": m.distortion[cam]["lambda"] + h}}
        fd = (np.stack(predict_images(dataclasses.replace(m, distortion=d), q), axis=1) - base) / h
        col = J[..., m.uncertainty.n_params - 2 + c]
        assert np.allclose(fd, col, atol=1e-4 * np.abs(col).max()), cam
        assert np.abs(col[:, 1 - c]).max() == 0  # λ of one camera does not move the other's image
    # With the centres free (as calibrate estimates them when the data determine them): their
    # columns against finite differences too, at the same linearisation point.
    u = dataclasses.replace(m.uncertainty, free_lens_centre=True,
                            covariance=np.zeros((m.uncertainty.n_params + 4,) * 2),
                            prior_information=np.zeros((m.uncertainty.n_params + 4,) * 2))
    u.check()
    _, Jc = prediction_jacobian(u, q)
    for k in range(4):
        c, a = divmod(k, 2)
        cam = ("left", "right")[c]
        centre = list(m.distortion[cam]["centre"])
        centre[a] += 1e-4
        d = {**m.distortion, cam: {**m.distortion[cam], "centre": centre}}
        fd = (np.stack(predict_images(dataclasses.replace(m, distortion=d), q), axis=1) - base) / 1e-4
        assert np.allclose(fd, Jc[..., u.n_params - 6 + k], atol=1e-5), k


def test_lens_uncertainty_file_and_from_trials_and_pinhole_unchanged(tmp_path):
    from projkin.estimation.bundle import ChainProblem
    from projkin.estimation.uncertainty import pinv_psd

    scene, models = lens_fits(*LENS_SCENES[0])
    model = models[0]
    q = model.reference_q[None] + np.linspace(-0.4, 0.4, 6)[:, None] * np.ones(6)
    pio.save_model(model, tmp_path / "m.json")
    doc = json.loads((tmp_path / "m.json").read_text())
    assert doc["uncertainty"]["lens"]["centre_free"] is False and len(doc["uncertainty"]["lens"]["lambda"]) == 2
    back = pio.load_model(tmp_path / "m.json")
    assert np.allclose(prediction_covariance(back.uncertainty, q), prediction_covariance(model.uncertainty, q),
                       rtol=1e-12, atol=1e-15)
    # Recomputed from the trials at the model (no refit): the same covariance, λ included.
    trials = make_trials(scene, sigma=0.1, rng=np.random.default_rng([LENS_SCENES[0][1], 100]))
    again = uncertainty_from_trials(pio.model_from_json({k: v for k, v in doc.items() if k != "uncertainty"}), trials)
    assert again.lens is not None
    assert np.allclose(prediction_covariance(again, q), prediction_covariance(model.uncertainty, q), rtol=1e-3)
    # A block written before the lens was kept in it loads as the pinhole cameras' covariance.
    old = json.loads(json.dumps(doc))
    del old["uncertainty"]["lens"]
    n_old = model.uncertainty.n_params - 2
    for k in ("covariance", "prior_information"):
        old["uncertainty"][k] = np.asarray(old["uncertainty"][k])[:n_old, :n_old].tolist()
    u_old = pio.model_from_json(old).uncertainty
    assert u_old.lens is None and u_old.n_params == n_old
    bad = json.loads(json.dumps(doc))
    bad["uncertainty"]["lens"]["lambda"] = [0.1]
    with pytest.raises(ValueError, match=r"uncertainty: lens\.lambda: expected shape"):
        pio.model_from_json(bad, "m.json")
    # The CLI's covariances are the measured images' (the lens's share included).
    (tmp_path / "qs.json").write_text(json.dumps({"q": q.tolist()}))
    r = run_projkin("predict", tmp_path / "m.json", "--q-file", tmp_path / "qs.json", "--covariance")
    assert r.returncode == 0, r.stderr
    left_cov = np.asarray(json.loads(r.stdout)["left_cov"], float)
    assert np.allclose(left_cov, prediction_covariance(model.uncertainty, q)[:, 0])
    # A pinhole model: no lens block, and the covariance is σ̂² (JᵀJ)⁺ of the final chain with the
    # quadric marginalised (its coordinates last), as before the lens joined.
    _, trials_p, pin = fitted("rx90", 0, False, 0.1)
    u = pin.uncertainty
    assert pin.distortion is None and u.lens is None and u.n_params == sum(u.dofs) + 3 * u.n_markers + 7
    chain = ChainProblem(t=trials_p.q - u.reference_q, obs=np.stack([trials_p.left, trials_p.right], 1),
                         cameras=u.cameras, operators=u.operators, markers=u.markers, free_joints=list(range(6)),
                         free_markers=True, rigidity=1000.0, free_camera=True,
                         charts=({i: u.operator_basis[i] for i in range(6)}, u.camera_basis))
    for s, mk, c in pin.outliers:
        chain.weights[s, c, mk] = 0.0
    _, J = chain.evaluate(chain.x0())
    A_inv, _ = pinv_psd(J.T @ J)
    assert np.allclose(u.covariance, u.sigma_px**2 * A_inv[:u.n_params, :u.n_params], rtol=1e-6,
                       atol=1e-9 * np.abs(u.covariance).max())


def test_lens_centres_estimated_by_calibrate_are_parameters_of_the_covariance():
    # Principal points (OpenCV's centres of distortion) 100 px off the image centre, on a rig whose
    # trials determine them (benchmarks/lens_decision.py --centre-offset 80).
    scene = make_scene("kinova", rng=np.random.default_rng([2, 0, 7]), random_rig=False)
    scene.rig.k1 = (-0.2, -0.16)
    for K in (scene.rig.K_left, scene.rig.K_right):
        K[:2, 2] += [80, -60]
    trials = make_trials(scene, sigma=0.1, rng=np.random.default_rng([0, 5]))
    model = calibrate(trials)
    u = model.uncertainty
    assert u is not None and u.free_lens_centre and u.n_lens == 6, model.warnings
    w, h = scene.rig.image_size
    truth_centre = np.array([(w - 1) / 2 + 80, (h - 1) / 2 - 60])
    se = np.sqrt(np.diag(u.covariance)[-6:-2]).reshape(2, 2)
    assert np.all(se > 1) and np.all(np.abs(u.lens_centre - truth_centre) < 4 * se + 10), (u.lens_centre, se)
    q = random_configurations(scene, 50, max_offset=0.5, rng=np.random.default_rng(123))
    truth = np.stack(observe_many(scene, q), axis=1)
    z = nees(np.stack(predict_images(model, q), axis=1) - truth, prediction_covariance(u, q))
    assert 0.5 < np.nanmean(z) < 5.0, np.nanmean(z)  # one fit (measured 2.4; 1.2-2.6 over 6 draws, mean 1.9)
    again = uncertainty_from_trials(model, trials)  # the centres free again: they are off the image centre
    assert again.free_lens_centre and np.allclose(prediction_covariance(again, q[:5]), prediction_covariance(u, q[:5]),
                                                  rtol=1e-3)
