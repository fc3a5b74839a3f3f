"""Cameras that move (docs/interface.md): resection from the model's markers, ``projkin reregister``.

Ground truth from the simulator: random 6R arms and random rigs, one camera bumped 2–10° and
5–20 cm, observations at a few random configurations; the re-registered model must predict the
moved scene about as well as the calibrated model predicted the original one.
"""

from __future__ import annotations

import json
from functools import cache

import numpy as np
import pytest
from helpers.cli import assert_error, run_projkin

from projkin import io as pio
from projkin.estimation.calibration import calibrate
from projkin.estimation.resection import check_determined, dlt, project, reregister, resect
from projkin.geometry.kinematics import markers_at
from projkin.model import ProjectiveModel
from projkin.sim.cameras import bumped, extra_camera
from projkin.sim.scene import make_scene
from projkin.sim.trials import held_out_errors, make_trials, observe_many, random_configurations
from projkin.trials import TrialData

SIGMA = 0.1
SEEDS = (3, 4, 5)


@cache
def fitted(seed: int):
    rng = np.random.default_rng(seed)
    scene = make_scene("random6r", rng=rng, random_rig=True)
    return scene, calibrate(make_trials(scene, sigma=SIGMA, rng=rng))


def observations(scene, n: int, rng, more: dict | None = None) -> TrialData:
    q = random_configurations(scene, n, rng=rng)
    left, right = observe_many(scene, q, sigma=SIGMA, rng=rng)
    extra = {name: np.stack([cam.observe(scene, qk, SIGMA, rng) for qk in q]) for name, cam in (more or {}).items()}
    return TrialData(scene.image_size, q, np.full(n, -1), left, right, camera_names=["left", "right", *extra],
                     more=extra)


def median_error(scene, model) -> np.ndarray:
    """(2,) median held-out error per camera (px)."""
    return np.nanmedian(held_out_errors(scene, model, n=60), axis=(0, 2))


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("camera", ["left", "right"])
def test_a_bumped_camera_is_found_and_refitted_to_the_noise_floor(seed, camera):
    scene, model = fitted(seed)
    rng = np.random.default_rng(100 + seed)
    angle, shift = rng.uniform(2, 10), rng.uniform(0.05, 0.2)
    moved = bumped(scene, camera, angle, shift, rng)
    obs = observations(moved, 8, rng)
    r = reregister(model, obs)
    c = ["left", "right"].index(camera)
    other = ["left", "right"][1 - c]
    assert r.moved == [camera]
    before, after = r.residual_px[camera]
    assert before > 20 * after and after < 2.5 * SIGMA, r.residual_px
    # The other camera did not move: kept exactly as it was.
    np.testing.assert_array_equal(r.model.camera(other), model.camera(other))
    assert r.residual_px[other][0] == r.residual_px[other][1] < 2.5 * SIGMA
    # Held out, the re-registered model predicts the moved scene near the noise floor, as the
    # calibrated model predicted the original one; the old model is tens of pixels off.
    e_new, e_orig, e_stale = median_error(moved, r.model), median_error(scene, model), median_error(moved, model)
    assert e_new[c] < max(2.0 * SIGMA, 3.0 * e_orig[c]), (e_new, e_orig)
    assert e_new[1 - c] == pytest.approx(e_orig[1 - c])
    assert e_stale[c] > 10.0
    # The arm's model is untouched.
    np.testing.assert_array_equal(r.model.operators, model.operators)
    np.testing.assert_array_equal(r.model.markers, model.markers)


def test_unmoved_cameras_are_kept():
    scene, model = fitted(3)
    r = reregister(model, observations(scene, 6, np.random.default_rng(1)))
    assert r.moved == []
    for name in ("left", "right"):
        np.testing.assert_array_equal(r.model.camera(name), model.camera(name))


def test_an_added_camera_predicts_its_markers():
    scene, model = fitted(4)
    rng = np.random.default_rng(2)
    top = extra_camera(scene, rng)
    r = reregister(model, observations(scene, 8, rng, {"top": top}))
    assert r.moved == ["top"] and r.residual_px["top"][0] is None
    assert r.model.camera_names == ["left", "right", "top"]
    q = random_configurations(scene, 40, rng=np.random.default_rng(9))
    truth = np.stack([top.observe(scene, qk) for qk in q])
    pred = project(r.model.camera("top"), markers_at(model.operators, model.markers, q, model.joint_types))
    err = np.linalg.norm(pred - truth, axis=-1)
    assert np.nanmedian(err) < 2.0 * SIGMA, np.nanmedian(err)


def test_dlt_recovers_an_exact_camera_in_any_projective_frame():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(3, 4))
    X = np.c_[rng.normal(size=(20, 3)), np.ones(20)] @ (np.eye(4) + 0.3 * rng.normal(size=(4, 4))).T
    X[:, 3] += 4.0 * np.sign(X[:, 3])  # keep every point in front of nothing in particular
    x = project(P, X)
    Q = dlt(X, x)
    np.testing.assert_allclose(Q / Q[2, 3], P / P[2, 3], rtol=1e-7, atol=1e-9)


def _plane_model() -> ProjectiveModel:
    """One slide along x; four markers in the plane z = 0: every configuration sees one plane."""
    op = np.zeros((1, 4, 4))
    op[0, 0, 3] = 1.0
    markers = np.array([[0.0, 0.0, 0.0, 1.0], [0.1, 0.0, 0.0, 1.0], [0.0, 0.1, 0.0, 1.0], [0.1, 0.1, 0.0, 1.0]])
    K = np.array([[800.0, 0, 512], [0, 800, 384], [0, 0, 1]])
    P_left = K @ np.c_[np.eye(3), [0.0, 0.0, 2.0]]
    P_right = K @ np.c_[np.eye(3), [-0.3, 0.0, 2.0]]
    return ProjectiveModel(op, markers, P_left, P_right, residual_rms_px=0.1, per_joint_rms_px=[0.1],
                           joint_types=["prismatic"])


def _obs_of(model: ProjectiveModel, q: np.ndarray, shift: float = 0.05) -> TrialData:
    """Images of the model's markers at q, the left camera moved ``shift`` along x."""
    X = markers_at(model.operators, model.markers, q, model.joint_types)
    K = np.array([[800.0, 0, 512], [0, 800, 384], [0, 0, 1]])
    moved = K @ np.c_[np.eye(3), [shift, 0.0, 2.0]]
    return TrialData((1024, 768), q, np.full(len(q), -1), project(moved, X), project(model.P_right, X))


def test_points_in_one_plane_too_few_or_one_configuration_are_refused():
    m = _plane_model()
    with pytest.raises(ValueError, match=r"lie in one plane.*px RMS off the model's prediction: it moved"):
        reregister(m, _obs_of(m, np.array([[0.0], [0.1], [0.2]])))
    with pytest.raises(ValueError, match="need at least 2"):
        reregister(m, _obs_of(m, np.array([[0.1], [0.1], [0.1]])))
    # A camera the samples cannot determine but still agree with did not move: kept.
    r = reregister(m, _obs_of(m, np.array([[0.0], [0.1], [0.2]]), shift=0.0))
    assert r.moved == [] and r.residual_px["left"][0] < 1e-6
    np.testing.assert_array_equal(r.model.P_left, m.P_left)
    X = np.c_[np.random.default_rng(0).normal(size=(5, 3)), np.ones(5)]
    with pytest.raises(ValueError, match="5 marker observations, need at least 6"):
        check_determined(X, X[:, :2], np.arange(5))
    with pytest.raises(ValueError, match="finite"):
        resect(np.full((8, 4), np.nan), np.zeros((8, 2)), np.arange(8))


# ------------------------------------------------------------------------------------------------
# The command


def test_reregister_command_moves_right_adds_top_and_keeps_left(tmp_path):
    scene, model = fitted(5)
    rng = np.random.default_rng(11)
    moved = bumped(scene, "right", 6.0, 0.12, rng)
    obs = observations(moved, 8, rng, {"top": extra_camera(scene, rng)})
    pio.save_model(model, tmp_path / "model.json")
    pio.save_trials(obs, tmp_path / "obs.json")
    r = run_projkin("reregister", tmp_path / "model.json", tmp_path / "obs.json", "-o", tmp_path / "new.json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["moved"] == ["right", "top"]
    assert set(out["residual_px"]) == {"left", "right", "top"}
    assert out["residual_px"]["top"][0] is None
    before, after = out["residual_px"]["right"]
    assert before > 10 and after < 2.5 * SIGMA
    new = pio.load_model(tmp_path / "new.json")
    assert new.camera_names == ["left", "right", "top"]
    assert json.loads((tmp_path / "new.json").read_text())["cameras"] == ["left", "right", "top"]
    np.testing.assert_allclose(new.P_left, model.P_left)
    assert median_error(moved, new)[1] < 2.0 * SIGMA


def test_reregister_command_refuses_observations_that_cannot_determine_a_camera(tmp_path):
    m = _plane_model()
    pio.save_model(m, tmp_path / "model.json")
    pio.save_trials(_obs_of(m, np.array([[0.0], [0.1], [0.2]])), tmp_path / "plane.json")
    out = tmp_path / "new.json"
    r = run_projkin("reregister", tmp_path / "model.json", tmp_path / "plane.json", "-o", out)
    assert_error(r, "plane.json", "camera left", "lie in one plane")
    assert not out.exists()
    doc = json.loads((tmp_path / "plane.json").read_text())
    doc["samples"] = doc["samples"][:1]
    (tmp_path / "one.json").write_text(json.dumps(doc))
    assert_error(run_projkin("reregister", tmp_path / "model.json", tmp_path / "one.json", "-o", out),
                 "4 marker observations, need at least 6")
    doc["cameras"] = ["left", "right", "q"]
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    assert_error(run_projkin("reregister", tmp_path / "model.json", tmp_path / "bad.json", "-o", out),
                 "bad.json: cameras[2]", "key of the files")


def test_a_bumped_camera_with_a_lens_keeps_its_lens():
    rng = np.random.default_rng(4)
    scene = make_scene("random6r", rng=rng, random_rig=True)
    scene.rig.k1 = (-0.15, -0.1)  # barrel lenses: the model fits one division parameter each
    model = calibrate(make_trials(scene, sigma=SIGMA, rng=rng))
    assert model.distortion is not None
    moved = bumped(scene, "right", 6.0, 0.1, rng)
    r = reregister(model, observations(moved, 8, rng))
    assert r.moved == ["right"] and r.model.distortion == model.distortion
    e_new, e_orig = median_error(moved, r.model), median_error(scene, model)
    assert e_new[1] < max(2.0 * SIGMA, 3.0 * e_orig[1]), (e_new, e_orig)
