"""The lens model (projkin.geometry.camera) and calibration with lens distortion on data made with OpenCV's
polynomial model (k1), which the fitted division model only approximates."""

from __future__ import annotations

import json
from functools import cache

import numpy as np
import pytest
from helpers.models import small_model
from helpers.poe_arms import held_out, make_arm, trial_data

from projkin import io
from projkin.control.servo import Servo
from projkin.estimation.calibration import calibrate
from projkin.geometry import camera
from projkin.geometry.kinematics import predict, predict_images


def test_distort_inverts_undistort_and_barrel_pulls_points_inwards():
    rng = np.random.default_rng(0)
    lens = camera.Lens.for_image((1024, 768), lam=-0.15)
    x = rng.uniform([0, 0], [1023, 767], size=(200, 2))
    assert np.allclose(lens.distort(lens.undistort(x)), x, atol=1e-9)
    assert np.allclose(lens.undistort(lens.distort(x)), x, atol=1e-9)
    corner = np.array([1023.0, 767.0])
    assert np.linalg.norm(lens.distort(corner) - lens.centre) < np.linalg.norm(corner - lens.centre)
    assert np.allclose(lens.distort(lens.centre), lens.centre)
    h = 1e-4  # the Jacobian of distort against central differences
    J = lens.distort_jacobian(x[:5])
    fd = np.stack([(lens.distort(x[:5] + h * e) - lens.distort(x[:5] - h * e)) / (2 * h) for e in np.eye(2)], -1)
    assert J.shape == (5, 2, 2) and np.allclose(J, fd, atol=1e-7)
    assert np.isnan(lens.undistort(np.array([np.nan, 1.0]))).any()
    pin = camera.Lens.for_image((640, 480))
    assert np.allclose(pin.distort(x), x) and np.allclose(pin.undistort(x), x)


def test_a_pinhole_line_seen_through_the_lens_is_a_curve_across_the_image():
    lens = camera.Lens.for_image((1024, 768), lam=-0.15)
    line = np.array([0.3, 1.0, -650.0])  # v = 650 - 0.3 u on pinhole points, off-centre
    curve = lens.distort_line(line, (1024, 768))
    assert len(curve) > 100 and np.isfinite(curve).all()
    u = lens.undistort(curve)
    assert np.max(np.abs(u @ line[:2] + line[2]) / np.hypot(*line[:2])) < 1e-9  # on the line
    assert curve[:, 0].min() < 5 and curve[:, 0].max() > 1018  # from border to border
    assert np.ptp(curve @ line[:2] / np.hypot(*line[:2])) > 5  # bent: no straight line
    straight = camera.Lens.for_image((1024, 768)).distort_line(line, (1024, 768))
    assert np.allclose(straight @ line[:2] + line[2], 0, atol=1e-9)
    assert len(lens.distort_line(np.array([0.0, 1.0, 5000.0]), (1024, 768))) == 0  # misses the image
    with pytest.raises(ValueError, match="line"):
        lens.distort_line(np.array([0.0, 0.0, 1.0]), (1024, 768))


def test_lens_json_round_trip_and_bad_values_name_the_field():
    pair = camera.LensPair(camera.Lens.for_image((640, 480), -0.1), camera.Lens.for_image((640, 480), 0.05))
    back = camera.lens_pair_from_json(json.loads(json.dumps(pair.to_json())), (640, 480))
    assert back.left.lam == -0.1 and back.right.lam == 0.05
    assert camera.lens_pair_from_json(None, (640, 480)) is None
    bad = pair.to_json()
    bad["right"]["lambda"] = "strong"
    with pytest.raises(ValueError, match="distortion.right"):
        camera.lens_pair_from_json(bad, (640, 480))
    m = small_model(["revolute", "revolute", "revolute"])
    obj = io.model_to_json(m) | {"distortion": bad}
    with pytest.raises(ValueError, match=r"m.json: distortion"):
        io.model_from_json(obj, "m.json")


@cache
def _case(k1: float, mode: str):
    rng = np.random.default_rng(1)
    arm = make_arm(["revolute"] * 4, rng, random_cameras=True)
    arm.rig.k1 = (k1, 0.8 * k1)
    trials = trial_data(arm, 0.1, rng, n_positions=7)
    return arm, trials, calibrate(trials, distortion=mode)


def _held_out(arm, model):
    rng = np.random.default_rng(5)
    qs = held_out(arm, 100, rng)
    pred = np.stack(predict_images(model, qs), axis=1)
    truth = np.stack([np.stack(arm.observe(q, 0.0, rng)) for q in qs])
    e = np.linalg.norm(pred - truth, axis=-1)
    return e[np.isfinite(e)]


def test_strong_barrel_distortion_is_fitted_and_predicts_as_well_as_a_pinhole_rig():
    arm_d, _, model_d = _case(-0.2, "auto")
    arm_p, _, model_p = _case(0.0, "none")
    assert model_d.distortion is not None and model_d.distortion["left"]["lambda"] < -0.02
    e_d, e_p = _held_out(arm_d, model_d), _held_out(arm_p, model_p)
    assert np.median(e_d) <= 1.5 * np.median(e_p)
    assert np.percentile(e_d, 95) <= 1.5 * np.percentile(e_p, 95)
    assert model_d.residual_rms_px < 1.15 * 0.1 * np.sqrt(2)  # measured in the distorted images
    # predict reports what the cameras measure; the servo takes measured targets.
    q = arm_d.reference_q + 0.1
    left, _ = predict_images(model_d, q)
    lenses = camera.lenses_of(model_d)
    assert np.allclose(left, lenses.left.distort(predict(model_d, q)[0]))
    Servo(model_d, *predict_images(model_d, q))


def test_pinhole_data_lose_nothing_with_distortion_estimation_on():
    arm, _, auto = _case(0.0, "auto")
    _, _, none = _case(0.0, "none")
    e_auto, e_none = _held_out(arm, auto), _held_out(arm, none)
    assert np.median(e_auto) <= 1.05 * np.median(e_none)
    assert np.percentile(e_auto, 95) <= 1.05 * np.percentile(e_none, 95)


def test_lens_test_known_answers_and_bad_input():
    from projkin.estimation.lens_test import lens_is_supported

    rng = np.random.default_rng(0)
    e = np.abs(rng.normal(0.0, 0.14, 2000))
    assert not lens_is_supported(e, e, 40)  # no gain: pinhole
    assert not lens_is_supported(e, 0.999 * e, 40)  # statistic 8: below χ²(2) at 1 % (9.2)
    assert lens_is_supported(e, 0.998 * e, 40)  # statistic 16
    assert lens_is_supported(e, 0.999 * e, 40, significance=0.05)  # 6.0 at 5 %
    with pytest.raises(ValueError, match="significance"):
        lens_is_supported(e, e, 40, significance=1.0)
    with pytest.raises(ValueError, match="same observations"):
        lens_is_supported(e, e[:-1], 40)


def test_trials_that_cannot_show_a_lens_say_so_with_how_far_out_they_reach():
    from projkin.estimation.lens_test import LensEvidence

    rng = np.random.default_rng(1)
    arm = make_arm(["revolute"] * 4, rng, random_cameras=True)
    narrow = calibrate(trial_data(arm, 0.1, rng, n_positions=7, span_rad=0.15))  # ±0.15 rad motions
    said = [w for w in narrow.warnings if w.startswith("lens: not determined")]
    assert narrow.distortion is None and len(said) == 1, narrow.warnings
    assert "reach" in said[0] and "could pass unseen" in said[0] and "--distortion division" in said[0]
    assert "`projkin plan MODEL.json --joint-limits" in said[0]  # what to do about it
    _, _, wide = _case(0.0, "auto")  # ±0.6 rad: the lens test has the power it needs
    assert not any(w.startswith("lens:") for w in wide.warnings), wide.warnings
    # Known answers: √7.29 · se (the barrel test's 1 % level, uncorrelated λ), corner shifts in
    # px of the half-diagonal, percentages of reach.
    ev = LensEvidence(3.0, np.array([0.01, -0.02]), np.array([0.02, 0.01]), np.array([0.2, 0.35]), 640.0)
    assert np.allclose(ev.unseen_lambda(), np.sqrt(7.2895) * ev.lam_se, rtol=1e-4)
    assert ev.undetermined() and not LensEvidence(3.0, ev.lam, ev.lam_se / 4, ev.reach, 640.0).undetermined()
    text = ev.warning(weak=False)
    assert "20 % / 35 %" in text and f"{0.02 * np.sqrt(7.2895) * 640:.0f} / " in text


def test_barrel_lens_test_known_answers():
    from scipy.stats import chi2

    from projkin.estimation.lens_test import LensEvidence, barrel_threshold

    # χ̄² of the quadrant, uncorrelated λ: ½ P(χ²(1) > c) + ¼ P(χ²(2) > c) = α.
    for alpha in (0.01, 0.05):
        c = barrel_threshold(alpha)
        assert 0.5 * chi2.sf(c, 1) + 0.25 * chi2.sf(c, 2) == pytest.approx(alpha, rel=1e-6)
    assert barrel_threshold(0.01) == pytest.approx(7.29, abs=0.01)  # χ²(2): 9.21
    # Correlated λ: the quadrant holds more (ρ > 0) or less (ρ < 0) of the null's mass.
    assert barrel_threshold(0.01, 0.5) > barrel_threshold(0.01) > barrel_threshold(0.01, -0.5)
    with pytest.raises(ValueError, match="significance"):
        barrel_threshold(0.0)

    def evidence(lam, se=(0.01, 0.01), cov=None):
        lam, se = np.array(lam, float), np.array(se, float)
        stat = float(np.sum((lam / se) ** 2)) if cov is None else float(lam @ np.linalg.solve(cov, lam))
        return LensEvidence(stat, lam, se, np.array([0.3, 0.3]), 640.0, cov)

    barrel = evidence([-0.03, -0.02])  # both barrel: the whole statistic, 13
    assert barrel.barrel_statistic() == pytest.approx(13.0) and barrel.supported()
    mixed = evidence([0.03, -0.02])  # the left camera's pincushion part does not count
    assert mixed.barrel_statistic() == pytest.approx(4.0) and not mixed.supported()
    # ... unless the two-sided statistic (13) passes χ²(2) at a tenth of the level: not at 1 %
    # (13.8), but at 5 % (10.6: a weak sign).
    assert mixed.supported(0.05)
    # Its warning names what the evidence is: a pincushion lens, by the two-sided statistic.
    assert "pincushion" in mixed.warning(True) and "13.0, 13.8 needed" in mixed.warning(True)
    assert "weak sign of distortion (likelihood ratio 13.0" in barrel.warning(True)
    pincushion = evidence([0.04, 0.0])  # 16 > 13.8
    assert pincushion.barrel_statistic() == 0.0 and pincushion.supported()
    # Correlated λ: the quadratic distance to the quadrant, against a brute-force search.
    cov = np.array([[1.0, 0.6], [0.6, 1.0]]) * 1e-4
    lam = np.array([0.012, -0.03])
    ev = evidence(lam, cov=cov)
    g = np.linspace(-0.08, 0.0, 801)
    G = np.stack(np.meshgrid(g, g, indexing="ij"), -1) - lam
    brute = np.min(np.einsum("...i,ij,...j->...", G, np.linalg.inv(cov), G))
    assert ev.statistic - ev.barrel_statistic() == pytest.approx(brute, rel=1e-3)
    assert ev.correlation == pytest.approx(0.6)


@pytest.mark.parametrize("k1, sigma", [(0.0, 0.5), (-0.2, 0.1)])
def test_gross_outliers_neither_buy_a_lens_nor_cost_good_observations(k1, sigma):
    # The lens is fitted and tested on the pinhole fit's inliers: 5 % gross outliers must not
    # make pinhole data look distorted (σ = 0.5 px), nor a distorted rig reject good observations.
    from projkin.sim.faults import corrupt

    rng = np.random.default_rng(2)
    arm = make_arm(["revolute"] * 4, rng, random_cameras=True)
    arm.rig.k1 = (k1, 0.8 * k1)
    trials = trial_data(arm, sigma, rng, n_positions=7)
    injected = corrupt(trials, np.random.default_rng(3), outliers=0.05, missing=0.05)
    model = calibrate(trials)  # distortion="auto", the default
    assert (model.distortion is None) == (k1 == 0.0)
    found = {tuple(o) for o in model.outliers}
    truth = {(s, m, c) for s, c, m in zip(*np.nonzero(injected))}
    assert len(found & truth) >= 0.9 * len(truth)
    assert len(found - truth) <= 0.01 * injected.size


def test_exact_data_do_not_buy_a_lens():
    from projkin.estimation.lens_test import lens_statistic

    e = np.full(500, 1e-13)
    assert lens_statistic(e, 0.5 * e, 40) < 1e-10  # σ̂ floored at 0.01 px: rounding is no evidence


def test_lens_fit_is_the_same_with_the_chunked_large_problem_solver(monkeypatch):
    from projkin.estimation import bundle, chunked

    arm, trials, reference = _case(-0.2, "auto")
    monkeypatch.setattr(bundle, "LARGE_PROBLEM_RESIDUALS", 0)
    monkeypatch.setattr(chunked, "CHUNK_SAMPLES", 16)  # several chunks, the lens's radii sliced too
    large = calibrate(trials, distortion="auto")
    for cam in ("left", "right"):
        assert abs(large.distortion[cam]["lambda"] - reference.distortion[cam]["lambda"]) < 1e-3
    assert abs(large.residual_rms_px - reference.residual_rms_px) < 1e-3 * reference.residual_rms_px


def test_epipolar_lens_estimate_recovers_division_lenses_from_correspondences_alone():
    # The fallback start of the lens fit (`_lens_on_inliers`): λ of both cameras from stereo
    # correspondences spread over the images, with no kinematic model.
    rng = np.random.default_rng(4)
    size = (1024, 768)
    K = np.array([[800.0, 0, 511.5], [0, 800.0, 383.5], [0, 0, 1]])
    X = rng.uniform([-1.0, -0.7, 1.6], [1.0, 0.7, 2.4], size=(300, 3))
    a = np.deg2rad(12.0)
    R = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])

    def image(P):
        m = np.c_[X, np.ones(len(X))] @ P.T
        return m[:, :2] / m[:, 2:]

    xl = image(K @ np.c_[np.eye(3), np.zeros(3)])
    xr = image(K @ np.c_[R, [-0.4, 0.0, 0.1]])
    truth = camera.LensPair(camera.Lens.for_image(size, -0.12), camera.Lens.for_image(size, -0.08))
    dl, dr = truth.left.distort(xl), truth.right.distort(xr)
    ok = ((dl >= 0) & (dl < size)).all(1) & ((dr >= 0) & (dr < size)).all(1)
    noise = rng.normal(0.0, 0.1, size=(2, ok.sum(), 2))
    pair, c0, c1 = camera.estimate_from_stereo(dl[ok] + noise[0], dr[ok] + noise[1], size)
    assert c1 < c0
    assert abs(pair.left.lam + 0.12) < 0.02 and abs(pair.right.lam + 0.08) < 0.02, (pair.left.lam, pair.right.lam)
    with pytest.raises(ValueError, match="12 correspondences"):
        camera.estimate_from_stereo(dl[:5], dr[:5], size)


def test_targets_of_a_lens_model_are_measured_images():
    # A target is what the cameras would measure (distorted): check_target reaches the model's
    # own measured images exactly, its epipolar distances are those of the undistorted points,
    # and a snapped target is again measured images.
    from projkin.control.targets import check_target, epipolar_distances, epipolar_lines_in_right, snap_target

    arm, _, model = _case(-0.2, "auto")
    assert model.distortion is not None
    q = arm.reference_q + np.array([0.3, -0.25, 0.2, -0.3])
    left, right = predict_images(model, q)
    pin_left, pin_right = predict(model, q)
    assert np.max(np.linalg.norm(left - pin_left, axis=-1)) > 2.0  # the lens matters here
    check = check_target(model, left, right)
    assert check.reachable and check.error_px < 1e-3, check.reasons
    assert np.nanmax(check.marker_error_px) < 1e-3 and np.nanmax(check.epipolar_px) < 1e-6
    assert np.nanmax(epipolar_distances(model, left, right)) < 1e-6
    lines = epipolar_lines_in_right(model, left)  # on the undistorted right points
    u = camera.lenses_of(model).right.undistort(right)
    assert np.max(np.abs(np.sum(lines[:, :2] * u, axis=1) + lines[:, 2])) < 1e-6
    snapped = snap_target(model, left + 0.3, right - 0.3)  # picks a little off
    near = np.stack(predict_images(model, snapped.check.q))
    assert np.allclose(np.stack([snapped.left, snapped.right]), near)
    assert np.nanmax(np.abs(np.stack([snapped.left, snapped.right]) - np.stack([left, right]))) < 1.0


def test_trial_planning_judges_visibility_in_the_measured_images():
    # A barrel lens pulls far points inwards: with the lens model, configurations whose pinhole
    # images leave the image may still be seen, and `plan.feasible` says so.
    from projkin.estimation.plan import feasible

    arm, _, model = _case(-0.2, "auto")
    rng = np.random.default_rng(7)
    qs = arm.reference_q + rng.uniform(-1.2, 1.2, size=(400, arm.n_joints))
    w, h = model.image_size
    margin = 20.0

    def inside(uv):
        return (np.isfinite(uv).all(-1) & (uv[..., 0] >= margin) & (uv[..., 0] <= w - 1 - margin)
                & (uv[..., 1] >= margin) & (uv[..., 1] <= h - 1 - margin)).all(-1)

    measured, pinhole = np.stack(predict_images(model, qs)), np.stack(predict(model, qs))
    ok = feasible(model, qs, margin_px=margin, min_plate_area=0.0)  # also: the plate not flipped
    seen, seen_pinhole = inside(measured[0]) & inside(measured[1]), inside(pinhole[0]) & inside(pinhole[1])
    assert ok.sum() > 20 and not (ok & ~seen).any()
    assert (ok & ~seen_pinhole).sum() >= 3, (ok & ~seen_pinhole).sum()  # seen only through the lens


def test_a_lens_centred_off_the_image_centre_has_its_centre_estimated(monkeypatch):
    # OpenCV's distortion centre is the principal point: put both 120 px left and 90 px down of
    # the image centre (a cheap webcam's sensor can sit that far off).
    from projkin.estimation import lens_test

    def fitted(offset):
        rng = np.random.default_rng(1)
        arm = make_arm(["revolute"] * 4, rng, random_cameras=True)
        arm.rig.k1 = (-0.2, -0.16)
        for K in (arm.rig.K_left, arm.rig.K_right):
            K[:2, 2] += offset
        return arm, calibrate(trial_data(arm, 0.1, rng, n_positions=7))

    offset = np.array([-120.0, 90.0])
    arm, model = fitted(offset)
    centre = np.array([(w - 1) / 2.0 for w in arm.rig.image_size])
    for cam, K in (("left", arm.rig.K_left), ("right", arm.rig.K_right)):
        assert np.linalg.norm(np.array(model.distortion[cam]["centre"]) - K[:2, 2]) < 25.0, model.distortion
    monkeypatch.setattr(lens_test, "CENTRE_MAX_SE", 0.0)  # the centres held at the image centre
    _, fixed = fitted(offset)
    assert np.allclose(fixed.distortion["left"]["centre"], centre)
    e, e_fixed = _held_out(arm, model), _held_out(arm, fixed)
    assert np.percentile(e, 95) < 0.8 * np.percentile(e_fixed, 95)  # 0.151 against 0.235 px
    # A lens centred on the image: its centre is not worth the 4 parameters, it stays put.
    _, _, centred = _case(-0.2, "auto")
    assert np.allclose(centred.distortion["left"]["centre"], centre)
