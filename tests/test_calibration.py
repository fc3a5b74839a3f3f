"""Calibration against the simulator's ground truth: exactness, noise floor, held-out error."""

import json

import numpy as np
import pytest
from helpers.sim_cases import CASES, fitted, held_out_errors

from projkin.estimation.calibration import calibrate
from projkin.geometry.rotations import is_projective_rotation
from projkin.sim.markers import MarkerPlate
from projkin.sim.scene import make_scene
from projkin.sim.trials import make_trials
from projkin.trials import TrialData


@pytest.mark.parametrize("robot, seed, random_rig", CASES)
def test_noise_free_model_predicts_held_out_images_exactly(robot, seed, random_rig):
    case = fitted(robot, seed, random_rig, 0.0)
    assert case.model.residual_rms_px < 1e-8
    assert all(is_projective_rotation(H, tol=1e-7) for H in case.model.operators)
    e = held_out_errors(case)
    assert e.size > 300 and e.max() < 1e-6


@pytest.mark.parametrize("robot, seed, random_rig", CASES)
def test_noisy_fit_reaches_noise_floor_and_predicts_held_out(robot, seed, random_rig):
    sigma = 0.1
    case = fitted(robot, seed, random_rig, sigma)
    floor = sigma * np.sqrt(2)  # RMS Euclidean distance of 2-D Gaussian noise
    assert abs(case.model.residual_rms_px - floor) < 0.15 * floor
    assert case.model.n_outliers <= 2
    # 0.04-0.08 px measured; the plain projective model (rigidity=0) gave 0.10-0.16 px.
    assert np.median(held_out_errors(case)) <= 0.12
    report = case.model.joints
    assert len(report) == 6 and all(j.rms_free_px <= j.rms_fixed_px + 1e-9 for j in report)


def test_missing_markers_are_tolerated():
    rng = np.random.default_rng(11)
    scene = make_scene("rx90")
    t = make_trials(scene, sigma=0.1, rng=rng)
    drop = rng.random(t.left.shape[:2]) < 0.05
    t.left[drop] = np.nan
    model = calibrate(t)
    assert model.residual_rms_px < 0.16
    # A marker lost in one image still counts in the other: the chain constrains it.
    assert model.n_observations == int((~drop).sum() + np.isfinite(t.right[..., 0]).sum())


def test_progress_is_reported_in_order():
    seen = []
    case_trials = make_trials(make_scene("ur5"), sigma=0.1, rng=np.random.default_rng(0))
    calibrate(case_trials, progress=lambda stage, f: seen.append((stage, f)))
    stages = [s for s, _ in seen]
    assert stages[0] == "stereo frame" and stages[-1] == "done"
    assert any("6 of 6" in s for s in stages) and any(s.startswith("step 3") for s in stages)
    fractions = [f for _, f in seen]
    assert fractions == sorted(fractions) and fractions[0] == 0.0 and fractions[-1] == 1.0


def test_centred_perpendicular_plate_warns_about_joint_6():
    # Markers on a plate perpendicular to the last axis and centred on it: joint 6 only spins
    # the plate in its own plane, which leaves its operator partly undetermined (docs/method.md §7).
    s = 0.05
    plate = MarkerPlate(points_flange=np.array([[s, 0, 0.08], [0, s, 0.08], [-s, 0, 0.08], [0, -s, 0.08]]))
    scene = make_scene("rx90", plate=plate)
    model = calibrate(make_trials(scene, sigma=0.0, rng=np.random.default_rng(0)))
    assert any("joint 6" in w for w in model.warnings)  # 1-based in words
    assert model.joints[5].rank_deficient


def _trials(n_samples=54, n_markers=4):
    rng = np.random.default_rng(0)
    q = np.zeros((n_samples, 6))
    joint = np.repeat(np.arange(6), n_samples // 6)
    for i in range(6):
        q[joint == i, i] = np.linspace(-0.5, 0.5, n_samples // 6)
    pts = rng.uniform(0, 500, size=(n_samples, n_markers, 2))
    return TrialData(image_size=(640, 480), q=q, joint=joint, left=pts, right=pts + 1)


def test_rejects_a_joint_without_trial_motion():
    t = _trials()
    t.q[t.joint == 2, 2] = 0.0
    with pytest.raises(ValueError, match="joint 3 has 1 distinct positions"):
        calibrate(t)


def test_rejects_data_with_every_marker_lost():
    t = _trials()
    t.left[:] = np.nan
    with pytest.raises(ValueError, match="no marker is visible"):
        calibrate(t)


def test_rejects_too_few_markers():
    t = _trials()
    t.right[:, 2:] = np.nan
    with pytest.raises(ValueError, match="fewer than 3 markers"):
        calibrate(t)


@pytest.mark.parametrize("kwargs, match", [({"rigidity": -1.0}, "rigidity"), ({"rigidity": np.nan}, "rigidity"),
                                           ({"threshold_px": 0.0}, "threshold_px"),
                                           ({"outlier_sigmas": np.inf}, "outlier_sigmas")])
def test_rejects_bad_settings(kwargs, match):
    trials = make_trials(make_scene("rx90"), sigma=0.1, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match=match):
        calibrate(trials, **kwargs)


def test_rigidity_prior_pins_a_weak_wrist_and_can_be_turned_off():
    # A plate centred on and perpendicular to the last axis leaves joint 6 weakly observed: the
    # plain projective fit (rigidity=0) predicts held-out configurations ~4x worse at 0.1 px.
    s = 0.05
    plate = MarkerPlate(points_flange=np.array([[s, 0, 0.08], [0, s, 0.08], [-s, 0, 0.08], [0, -s, 0.08]]))
    scene = make_scene("rx90", plate=plate)
    trials = make_trials(scene, sigma=0.1, rng=np.random.default_rng(0))
    from projkin.sim.trials import held_out_errors as errors
    plain = np.nanmedian(errors(scene, calibrate(trials, rigidity=0.0)))
    rigid = np.nanmedian(errors(scene, calibrate(trials)))
    assert rigid < 0.12 and plain > 2 * rigid


def test_a_joint_initialised_in_a_wrong_basin_is_initialised_again():
    # σ = 0.5 px on a random rig: an unlucky draw of position subsets put joints 3 and 5 of this
    # kinova in a wrong basin (step-1 error 3.5 px against the others' 1.0), and the whole fit
    # followed (held-out median 8.4 px, 6 good observations rejected). A joint whose step-1 error
    # stands far above the others' is initialised again, thoroughly.
    from projkin.sim.trials import held_out_errors as held_out

    rng = np.random.default_rng([1, 1, 9])
    scene = make_scene("kinova", rng=rng, random_rig=True)
    model = calibrate(make_trials(scene, sigma=0.5, rng=rng), distortion="none")
    e = held_out(scene, model, 100, 0.5)
    assert np.nanmedian(e) < 1.0  # 0.29 px; the wrong basin: 8.4 px
    assert model.n_outliers == 0
    step1 = np.array([j.rms_fixed_px for j in model.joints])
    assert step1.max() < 3.0 * np.median(step1)


def test_a_short_one_sided_trial_motion_is_initialised_in_the_other_joints_metric_frame():
    # σ = 0.5 px: this talos arm's reference sits near joint 2's and joint 5's limits, so their
    # trial motions are one-sided and short (0.7 / 0.6 rad, joint 5 moves the markers 38-53 px).
    # Their own images left the 10 unknowns of a projective rotation in a wrong basin (step 1
    # 9 / 7 px against the others' 0.8-1.5), even thoroughly initialised; whether steps 2-3 got
    # out of it was decided by last-bit rounding (held-out median 0.7, 19 or 730 px from run to
    # run). In the metric frame of the other joints' common quadric the motion has 4 unknowns.
    from projkin.sim.trials import held_out_errors as held_out

    rng = np.random.default_rng([1, True, 9])
    scene = make_scene("talos_arm", rng=rng, random_rig=True)
    model = calibrate(make_trials(scene, sigma=0.5, rng=rng), distortion="none")
    step1 = np.array([j.rms_fixed_px for j in model.joints])
    assert step1.max() < 2.0 * np.median(step1)  # joints 2 and 5: 0.79 / 0.77 px; before 9 / 7
    assert np.median(held_out(scene, model, 100, 0.5)) < 1.0  # 0.73 px
    assert model.n_outliers == 0


@pytest.mark.slow
def test_a_fit_that_leaves_a_joint_unexplained_is_tried_again_from_other_subsets():
    # σ = 0.5 px, a small plate on a random rig: the second pass settled where the last joint
    # explained too few of its images (22 good observations rejected, held-out median 3.6 px).
    # Fresh, thorough fits from other position subsets compete on the MSAC score over every
    # observation.
    from projkin.sim.trials import held_out_errors as held_out

    rng = np.random.default_rng([0, 1, 9])
    scene = make_scene("z1", rng=rng, random_rig=True)
    model = calibrate(make_trials(scene, sigma=0.5, rng=rng), distortion="none")
    assert np.nanmedian(held_out(scene, model, 100, 0.5)) < 1.0  # 0.31 px; before: 3.6 px
    assert model.n_outliers == 0
    assert not any("not to be trusted" in w for w in model.warnings)


def test_the_residual_is_judged_against_the_noise_the_stereo_pairs_show():
    from projkin.estimation.passes import residual_excess_warning

    # √2 σ is what a model at the truth leaves per marker image.
    assert residual_excess_warning(1.40, 1.0, 400) is None
    assert residual_excess_warning(1.55, 1.0, 400) is None  # within 15 %
    w = residual_excess_warning(1.78, 1.03, 400)
    assert w is not None and "1.22x" in w and "wrong basin" in w
    assert residual_excess_warning(1.78, 1.03, 20) is None  # 20 pairs: σ̂ only known to 16 %
    assert residual_excess_warning(float("nan"), 1.0, 400) is None
    assert residual_excess_warning(1e-6, 0.0, 400) is None  # noise-free data: the floor


@pytest.mark.slow
def test_a_fit_that_leaves_more_error_than_the_noise_is_tried_again():
    # σ = 1 px on this talos arm (reference next to two joints' limits): four joints' step 1
    # ended far off (8-20 px), none far enough above the median to be re-initialised, and the
    # fit settled at a residual 1.22x what the noise explains (√2 σ̂ from the epipolar
    # distances): held-out median 108-5600 px from run to run with only "5 observations
    # rejected" to say so. That residual now starts fresh fits from other subsets.
    import zlib

    from projkin.sim.trials import held_out_errors as held_out

    rng = np.random.default_rng([0, zlib.crc32(b"talos_arm"), 0])
    scene = make_scene("talos_arm", rng=rng)
    trials = make_trials(scene, sigma=1.0, rng=rng)
    model = calibrate(trials, distortion="none")
    assert np.median(held_out(scene, model, 100, 0.5)) < 2.0  # 1.34 px
    assert not any(w.startswith("residual ") for w in model.warnings)
    # With the lens test on (the default), the fresh fits follow the lens stage; progress only
    # moves forward through both.
    seen = []
    model = calibrate(trials, progress=lambda stage, f: seen.append((stage, f)))
    assert np.median(held_out(scene, model, 100, 0.5)) < 2.0
    # Whether this case's first fit lands in the wrong basin depends on last-bit rounding (the
    # package versions installed): at 54c99d7 it did in CI (a residual 1.22x the noise, fresh
    # fits), on 2026-12-23's fresh install neither fit needs them. Either way: tried again, or
    # no residual above the noise was left to try it for.
    if not any("fitting again" in stage for stage, _ in seen):
        assert not any(w.startswith("residual ") for w in model.warnings)
    fractions = [f for _, f in seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0


def test_a_fit_left_above_the_noise_is_tried_again_and_replaced(monkeypatch):
    # A deterministic stand-in for a wrong basin (which real data reach or not on last-bit rounding,
    # see the talos test above): the first pass's markers are moved 5 % after it, so it leaves a
    # residual far above what the stereo pairs' noise explains. calibrate must see it, start fresh
    # fits from other subsets and keep the one that explains the images.
    import projkin.estimation.calibration as cal
    from projkin.sim.trials import held_out_errors as held_out

    real, calls = cal.fit_chain, []

    def first_pass_off(*args, **kwargs):
        fit = real(*args, **kwargs)
        calls.append(fit)
        if len(calls) == 1:
            off = np.random.default_rng(5).normal(0.0, 0.05, fit.chain.markers.shape)
            fit.chain.markers = fit.chain.markers * (1.0 + off)
        return fit

    rng = np.random.default_rng(3)
    scene = make_scene("ur5", rng=rng)
    trials = make_trials(scene, sigma=0.1, rng=rng)
    monkeypatch.setattr(cal, "fit_chain", first_pass_off)
    seen = []
    model = calibrate(trials, distortion="none", progress=lambda stage, f: seen.append((stage, f)))
    assert len(calls) >= 2 and any("fitting again" in stage for stage, _ in seen)
    assert np.median(held_out(scene, model, 100, 0.5)) < 0.15
    assert abs(model.residual_rms_px - 0.1 * np.sqrt(2)) < 0.2 * 0.1 * np.sqrt(2)
    assert not any(w.startswith("residual ") for w in model.warnings)
    fractions = [f for _, f in seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0


def test_a_residual_a_lens_explains_is_not_reported_as_a_poor_fit():
    # OpenCV k1 = -0.3 on both cameras: pinhole cameras cannot explain these images (residual
    # 1.3-1.4x the noise the stereo pairs show), the lens model can; the fresh fits a poor
    # residual starts wait for the lens test.
    import zlib

    rng = np.random.default_rng([0, zlib.crc32(b"ur10"), 0])
    scene = make_scene("ur10", rng=rng)
    scene.rig.k1 = (-0.3, -0.3)
    trials = make_trials(scene, sigma=0.1, rng=rng)
    pinhole = calibrate(trials, distortion="none")
    assert any(w.startswith("residual ") and "what the image noise explains" in w for w in pinhole.warnings)
    model = calibrate(trials)
    assert model.distortion is not None
    assert not any(w.startswith("residual ") for w in model.warnings)
    assert model.residual_rms_px < 1.05 * np.sqrt(2) * 0.1


@pytest.mark.slow
def test_a_lens_no_real_camera_has_is_not_kept():
    # σ = 1 px, talos_arm on a random rig: the lens stage let λ run to 0.60 / 1.26 (pincushion,
    # 10-20x any real lens) to absorb a misfit of the kinematics, and kept it: the model file
    # then failed to load (|λ| > 1). Such a lens is refused, with a warning.
    import zlib

    from projkin import io as pio
    from projkin.geometry.kinematics import predict_images

    rng = np.random.default_rng([0, zlib.crc32(b"talos_arm"), 1])
    scene = make_scene("talos_arm", rng=rng, random_rig=True)
    trials = make_trials(scene, sigma=1.0, rng=rng)
    model = calibrate(trials)
    assert model.distortion is None
    assert any("which no real lens has" in w for w in model.warnings)
    loaded = pio.model_from_json(json.loads(json.dumps(pio.model_to_json(model))))
    assert np.isfinite(np.stack(predict_images(loaded, trials.q[:3]))).all()


@pytest.mark.parametrize("distortion", ["auto", "none"])
def test_progress_only_goes_forward_and_says_done_once_at_the_end(distortion):
    """Before: "done 80 %" (the pinhole pass's own end, scaled) then the lens, then "done 100 %";
    joints counted 0..n-1 in "step 1: joint 0 (1 of 6)"."""
    scene = make_scene("rx90")
    calls = []
    calibrate(
        make_trials(scene, sigma=0.1, rng=np.random.default_rng(0)),
        distortion=distortion,
        progress=lambda stage, fraction: calls.append((stage, fraction)),
    )
    fractions = [f for _s, f in calls if f is not None]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert [s for s, _f in calls].count("done") == 1 and calls[-1][0] == "done"
    steps = [s for s, _f in calls if s.startswith("step 1: joint")]
    assert steps[0] == "step 1: joint 1 of 6" and steps[-1] == "step 1: joint 6 of 6", steps


def test_three_positions_a_joint_warn_instead_of_crashing_the_lens_test():
    # rx90, 3 positions a joint: the pinhole fit is degenerate (two joints rank-deficient), and
    # the lens test's solve from it met a marker at infinity: "ValueError: Residuals are not finite
    # in the initial point" out of calibrate. Now the lens cannot be fitted, and the model says why.
    scene = make_scene("rx90", rng=np.random.default_rng(0))
    model = calibrate(make_trials(scene, n_positions=3, rng=np.random.default_rng(0)))
    assert model.distortion is None
    assert any("the data do not determine its operator" in w for w in model.warnings), model.warnings
    # ... and names the cause first: three positions of a flat plate of four markers (a test
    # that fails without the note; four positions fit to the noise and say nothing)
    assert model.warnings[0].startswith("joints 1, 2, 3, 4, 5, 6: 3 positions") and "4 or more" in model.warnings[0]
    enough = calibrate(make_trials(scene, n_positions=4, rng=np.random.default_rng(0)), distortion="none")
    assert enough.residual_rms_px < 0.16 and not [w for w in enough.warnings if "positions" in w]
