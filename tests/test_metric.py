"""Metric self-calibration (docs/method.md §6) against the simulator's truth, and `projkin metric/report`.

Exact projective models are built straight from the simulator (metric twists of the true axes,
true cameras and markers, then a random projective change of frame): they test the maths in
milliseconds. End-to-end cases go through `calibrate` (shared with test_calibration through
`sim_cases.fitted`, so a full run fits each case once).
"""

from __future__ import annotations

import json
from functools import cache

import numpy as np
import pytest
from helpers.sim_cases import fitted

from projkin import cli
from projkin import io as pio
from projkin.geometry.kinematics import predict
from projkin.geometry.rotations import from_twist
from projkin.metric import (
    MetricResult,
    align_similarity,
    chain_geometry,
    decompose_camera,
    self_calibrate,
    truth_summary,
)
from projkin.model import JointReport, ProjectiveModel
from projkin.sim.robot import RX90_DH
from projkin.sim.scene import make_scene
from projkin.sim.trials import make_trials, observe_many, random_configurations
from projkin.trials import TrialData

# ------------------------------------------------------------------------------------------------
# Helpers


@cache
def scene_of(robot: str, seed: int, random_rig: bool):
    return make_scene(robot, rng=np.random.default_rng(seed), random_rig=random_rig)


def truth(scene) -> dict:
    p, d = scene.robot.joint_axes(np.zeros(scene.robot.n_joints))
    rig = scene.rig
    return truth_summary(p, d, rig.K_left, rig.K_right, rig.T_world_left, rig.T_world_right)


def random_frame(rng, mirror: bool = False) -> np.ndarray:
    """A random, reasonably conditioned 4×4 projective change of frame (world → model frame)."""
    G = np.eye(4) + 0.4 * rng.normal(size=(4, 4))
    G[3, :3] = 0.15 * rng.normal(size=3)  # keep the plane at infinity away from the scene
    G[3, 3] = 1.0
    if mirror:
        G = G @ np.diag([1.0, -1.0, 1.0, 1.0])
    return G


def exact_model(scene, seed: int = 0, mirror: bool = False) -> ProjectiveModel:
    """The scene's robot and rig as an exact projective model in a random projective frame."""
    rng = np.random.default_rng(seed)
    n = scene.robot.n_joints
    p, d = scene.robot.joint_axes(np.zeros(n))
    twists = np.stack([from_twist(w, c) for w, c in zip(d, p)])
    G = random_frame(rng, mirror)
    G_inv = np.linalg.inv(G)
    markers = np.c_[scene.markers_world(np.zeros(n)), np.ones(scene.n_markers)] @ G.T
    P = scene.rig.P_world @ G_inv
    return ProjectiveModel(G @ twists @ G_inv, markers, P[0], P[1], image_size=scene.rig.image_size,
                           residual_rms_px=0.0, per_joint_rms_px=[0.0] * n,
                           joints=[JointReport(i, 9, 0.0, 0.0) for i in range(n)],
                           reference_q=scene.robot.q_reference.copy())


def errors(r: MetricResult, t: dict) -> dict:
    """Worst errors of a result against a truth summary (angles deg, lengths, relative focal)."""
    focal = [abs(r_K[i, i] / np.asarray(t_K)[i, i] - 1)
             for r_K, t_K in ((r.K_left, t["K_left"]), (r.K_right, t["K_right"])) for i in (0, 1)]
    return {"angle": float(np.abs(r.axis_angles_deg - t["axis_angles_deg"]).max()),
            "length": float(np.abs(r.link_lengths - t["link_lengths"]).max()),
            "focal": float(max(focal))}


def wrapped_deg(a):
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


EXACT = [("rx90", 0, False), ("ur5", 0, False), ("rx90", 1, True), ("ur5", 2, True),
         ("random6r", 3, True), ("random6r", 4, True), ("random6r", 5, True), ("random6r", 6, True),
         ("random6r", 7, True)]


# ------------------------------------------------------------------------------------------------
# Exact models: the maths


def test_exact_model_helper_reproduces_the_simulator():
    scene = scene_of("random6r", 3, True)
    model = exact_model(scene)
    q = random_configurations(scene, 10, rng=np.random.default_rng(0))
    np.testing.assert_allclose(np.stack(predict(model, q)), np.stack(observe_many(scene, q)), atol=1e-8)


@pytest.mark.parametrize("robot, seed, random_rig", EXACT)
@pytest.mark.parametrize("refine", [False, True])
def test_exact_models_give_the_true_metric_robot_and_cameras(robot, seed, random_rig, refine):
    scene = scene_of(robot, seed, random_rig)
    t = truth(scene)
    model = exact_model(scene, seed)
    r = self_calibrate(model, refine=refine)
    e = errors(r, t)
    assert e["angle"] < 1e-6 and e["length"] < 1e-6 and e["focal"] < 1e-6, e
    for cam in ("left", "right"):
        K = getattr(r, f"K_{cam}")
        np.testing.assert_allclose(K, t[f"K_{cam}"], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(getattr(r, f"T_world_{cam}"), t[f"T_world_{cam}"], atol=1e-6)
    dh_true = np.array(t["dh"], dtype=float)
    dh = np.c_[r.dh[:, :2], np.degrees(r.dh[:, 2:])]
    np.testing.assert_allclose(dh[:, :2], dh_true[:, :2], atol=1e-6)
    np.testing.assert_allclose(wrapped_deg(dh[:, 2:] - dh_true[:, 2:]), np.where(np.isnan(dh_true[:, 2:]), np.nan, 0.0),
                               atol=1e-6)
    assert r.refined == refine and (not refine or r.rms_px < 1e-6)
    assert np.all(r.axis_angles_deg >= 0) and np.all(r.axis_angles_deg <= 90)
    assert abs(r.link_lengths.max() - 1) < 1e-12


@pytest.mark.parametrize("robot, seed, random_rig", [c for c in EXACT if c[0] != "ur5"])
def test_angles_and_lengths_agree_with_the_dh_tables(robot, seed, random_rig):
    # Independent of chain_geometry's conventions: row i of a classic DH table relates axes i, i+1.
    scene = scene_of(robot, seed, random_rig)
    dh = scene.robot.dh
    if dh is None:
        pytest.skip("robot not built from a DH table")
    r = self_calibrate(exact_model(scene, seed))
    alpha = np.degrees(np.abs(dh[:-1, 2])) % 180
    np.testing.assert_allclose(r.axis_angles_deg, np.minimum(alpha, 180 - alpha), atol=1e-6)
    a = np.abs(dh[:-1, 1])
    np.testing.assert_allclose(r.link_lengths, a / a.max(), atol=1e-6)
    # Offsets along the axes between consecutive common normals (rows 1 … n-2), where no axes are
    # parallel (parallel ones follow the d = 0 convention, as the RX90's table does too).
    np.testing.assert_allclose(r.dh[1:, 0], dh[1:-1, 0] / a.max(), atol=1e-6)


def test_rx90_is_the_published_arm():
    r = self_calibrate(exact_model(scene_of("rx90", 0, False)))
    np.testing.assert_allclose(r.axis_angles_deg, [90, 0, 90, 90, 90], atol=1e-6)
    np.testing.assert_allclose(r.link_lengths, [0, 1, 0, 0, 0], atol=1e-6)
    # d4 = 0.45 m = a2: the forearm is as long as the upper arm.
    np.testing.assert_allclose(r.dh[3, 0], RX90_DH[3, 0] / RX90_DH[1, 1], atol=1e-6)


def test_degenerate_rx90_is_reported_not_hidden():
    r = self_calibrate(exact_model(scene_of("rx90", 0, False)))
    assert r.parallel_pairs == [[1, 2]]
    assert r.n_directions == 2  # candle pose: vertical and horizontal axes only
    assert any("only 2 distinct axis directions" in w for w in r.warnings)
    assert any("axes 1 and 2 are parallel" in w for w in r.warnings)
    # A generic arm has neither warning.
    assert self_calibrate(exact_model(scene_of("random6r", 3, True))).warnings == []


def test_upgrade_is_consistent_with_the_result():
    scene = scene_of("random6r", 4, True)
    model = exact_model(scene, 1)
    r = self_calibrate(model)
    H = r.H_upgrade
    X = model.markers @ H.T
    np.testing.assert_allclose(X[:, :3] / X[:, 3:], r.markers, atol=1e-7)
    T = H @ model.operators @ np.linalg.inv(H)
    for i, Ti in enumerate(T):
        np.testing.assert_allclose(Ti, from_twist(r.axis_dirs[i], r.axis_points[i]), atol=1e-7)
    for cam in ("left", "right"):
        K, R, t = decompose_camera(getattr(model, f"P_{cam}") @ np.linalg.inv(H))
        np.testing.assert_allclose(K, getattr(r, f"K_{cam}"), rtol=1e-7, atol=1e-7)
        T_wc = getattr(r, f"T_world_{cam}")
        np.testing.assert_allclose(R, T_wc[:3, :3].T, atol=1e-7)
        np.testing.assert_allclose(-R.T @ t, T_wc[:3, 3], atol=1e-7)
    # The recovered markers and camera centres are the true ones up to a similarity.
    src = np.r_[r.markers, r.T_world_left[None, :3, 3], r.T_world_right[None, :3, 3]]
    dst = np.r_[scene.markers_world(np.zeros(6)), scene.rig.centers]
    s, R, tr = align_similarity(src, dst)
    np.testing.assert_allclose(s * src @ R.T + tr, dst, atol=1e-7)
    assert np.linalg.det(R) > 0


def test_recovered_robot_moves_like_the_true_one():
    # What the lab overlays: align once (markers at q = 0 and camera centres), then the recovered
    # axes and markers follow the true ones at any configuration.
    scene = scene_of("rx90", 1, True)
    r = self_calibrate(exact_model(scene, 2))
    src = np.r_[r.markers, r.T_world_left[None, :3, 3], r.T_world_right[None, :3, 3]]
    s, R, t = align_similarity(src, np.r_[scene.markers_world(np.zeros(6)), scene.rig.centers])
    for q in random_configurations(scene, 3, rng=np.random.default_rng(1)):
        np.testing.assert_allclose(s * r.markers_at(q) @ R.T + t, scene.markers_world(q), atol=1e-7)
        p, d = r.axes_at(q)
        p_true, d_true = scene.robot.joint_axes(q)
        np.testing.assert_allclose(d @ R.T, d_true, atol=1e-7)
        off = s * p @ R.T + t - p_true  # on the true axis: no component across it
        np.testing.assert_allclose(off - np.sum(off * d_true, 1, keepdims=True) * d_true, 0, atol=1e-7)


@pytest.mark.parametrize("mirror", [False, True])
def test_result_does_not_depend_on_the_projective_frame(mirror):
    scene = scene_of("ur5", 2, True)
    a = self_calibrate(exact_model(scene, 0))
    b = self_calibrate(exact_model(scene, 5, mirror=mirror))
    for name in ("axis_angles_deg", "link_lengths", "K_left", "K_right", "T_world_left", "T_world_right",
                 "axis_points", "axis_dirs", "markers"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-7, err_msg=name)


def test_two_joint_arm_is_enough():
    scene = scene_of("random6r", 3, True)
    m = exact_model(scene)
    two = ProjectiveModel(m.operators[:2], m.markers, m.P_left, m.P_right, image_size=m.image_size)
    r = self_calibrate(two, refine=False)
    t = truth(scene)
    assert r.axis_angles_deg.shape == (1,) and abs(r.axis_angles_deg[0] - t["axis_angles_deg"][0]) < 1e-6
    np.testing.assert_allclose(r.K_left, t["K_left"], rtol=1e-6, atol=1e-6)
    assert any("only 2 distinct axis directions" in w for w in r.warnings)


def test_all_parallel_axes_have_no_upgrade():
    rng = np.random.default_rng(0)
    G = random_frame(rng)
    twists = np.stack([from_twist([0, 0, 1], [x, 0.1 * x, 0]) for x in (0.0, 0.4, 0.7)])
    ops = G @ twists @ np.linalg.inv(G)
    P = np.c_[np.eye(3), [0, 0, 3.0]] @ np.linalg.inv(G)
    model = ProjectiveModel(ops, np.c_[rng.normal(size=(4, 3)), np.ones(4)] @ G.T, P, P + 0.1)
    with pytest.raises(ValueError, match="plane at infinity is undetermined"):  # not even leaving one out
        self_calibrate(model)


@pytest.mark.parametrize("strong", [False, True])
def test_a_model_far_from_any_metric_arm_is_reported(strong):
    m = exact_model(scene_of("random6r", 4, True))
    rng = np.random.default_rng(3)
    G = np.linalg.inv(random_frame(rng)) @ (np.eye(4) + 0.3 * rng.normal(size=(4, 4))) if strong \
        else np.eye(4) + 0.05 * rng.normal(size=(4, 4))
    m.operators[5] = G @ m.operators[5] @ np.linalg.inv(G)  # still a projective rotation, not metric
    r = self_calibrate(m)
    if strong:  # not even the plane at infinity fits joint 5: left out of the linear upgrade,
        # which is then exact for the other joints (the bundle adjustment compromises, and says so)
        assert any("joint 6's operator does not share" in w for w in r.warnings), r.warnings
        t = truth(scene_of("random6r", 4, True))
        assert np.abs(r.linear["axis_angles_deg"][:4] - t["axis_angles_deg"][:4]).max() < 1e-6
    assert any("far from any metric arm" in w and "worst joint 6" in w for w in r.warnings), r.warnings


def test_parallel_and_intersecting_axes_geometry():
    # Two parallel lines 0.3 apart, then one meeting the second at a right angle.
    g = chain_geometry([[0, 0, 0], [0.3, 0, 0.0], [0.3, 0, 1.0]], [[0, 0, 1], [0, 0, 1], [0, 1, 0]])
    np.testing.assert_allclose(g.angles_deg, [0, 90], atol=1e-12)
    np.testing.assert_allclose(g.distances, [0.3, 0.0], atol=1e-12)
    assert g.parallel == [0]
    np.testing.assert_allclose(g.dh[1, 0], 1.0)  # along axis 1 from the parallel normal (z = 0) to z = 1
    # Nearly parallel (0.01°) is treated as parallel: the distance stays the gap between the lines.
    w = [0, np.sin(np.radians(0.01)), np.cos(np.radians(0.01))]
    g = chain_geometry([[0, 0, 0], [0.3, 0, 0]], [[0, 0, 1], w])
    assert g.parallel == [0] and abs(g.distances[0] - 0.3) < 1e-9


def test_bad_input_is_a_value_error():
    m = exact_model(scene_of("random6r", 3, True))
    with pytest.raises(ValueError, match="ProjectiveModel"):
        self_calibrate({"operators": m.operators})
    bad = ProjectiveModel(m.operators.copy(), m.markers, m.P_left, m.P_right)
    bad.operators[2, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        self_calibrate(bad)
    with pytest.raises(ValueError, match="at least 2"):
        self_calibrate(ProjectiveModel(m.operators[:1], m.markers, m.P_left, m.P_right))
    with pytest.raises(ValueError, match="P_left"):
        self_calibrate(ProjectiveModel(m.operators, m.markers, m.P_left[:2], m.P_right))
    with pytest.raises(ValueError, match="span"):
        self_calibrate(m, span=-1.0)
    five = TrialData(image_size=(10, 10), q=np.zeros((3, 5)), joint=np.zeros(3, int),
                     left=np.zeros((3, 4, 2)), right=np.zeros((3, 4, 2)))
    with pytest.raises(ValueError, match="trials: 5 joints"):
        self_calibrate(m, trials=five)


def test_to_json_has_the_interface_keys_and_is_strict_json():
    r = self_calibrate(exact_model(scene_of("rx90", 0, False)))
    out = r.to_json()
    text = json.dumps(out, allow_nan=False)
    back = json.loads(text)
    assert {"axis_angles_deg", "link_lengths", "K_left", "K_right"} <= set(back)
    assert len(back["axis_angles_deg"]) == 5 and len(back["link_lengths"]) == 5
    assert np.asarray(back["K_left"]).shape == (3, 3) and np.asarray(back["K_right"]).shape == (3, 3)
    assert back["dh"]["rows"][0][0] is None  # undefined, not NaN
    assert isinstance(back["warnings"], list) and back["warnings"]


def test_runs_fast(monkeypatch):
    """Its work, counted (the time depends on the machine's load): one bundle adjustment per
    family of starts at most, each Jacobian one batched evaluation of all the parameters' steps.
    Measured: 2 bundle adjustments, 38 batched projections of 446 parameter sets in all (0.6 s)."""
    import projkin.metric.bundle as metric_bundle
    from projkin.metric import self_calibration

    case = fitted("random6r", 3, True, 0.1)  # noisy: the bundle adjustment has work to do
    work = {"projections": 0, "parameter sets": 0}
    project = metric_bundle._project_batch

    def counted(K, *args, **kwargs):
        work["projections"] += 1
        work["parameter sets"] += len(K)
        return project(K, *args, **kwargs)

    monkeypatch.setattr(metric_bundle, "_project_batch", counted)
    bundles = []
    bundle = metric_bundle.bundle
    monkeypatch.setattr(self_calibration, "bundle", lambda *a, **k: bundles.append(1) or bundle(*a, **k))
    self_calibrate(case.model)
    assert 1 <= len(bundles) <= 3, len(bundles)  # the three families: twists, model motions, observed motions
    assert work["projections"] <= 80 and work["parameter sets"] <= 900, work


# ------------------------------------------------------------------------------------------------
# End to end: calibrate, then self-calibrate


def test_noise_free_calibration_gives_the_exact_metric_robot():
    case = fitted("random6r", 3, True, 0.0)
    e = errors(self_calibrate(case.model), truth(case.scene))
    assert e["angle"] < 1e-6 and e["length"] < 1e-6 and e["focal"] < 1e-6, e


NOISY = [("rx90", 0, False), ("random6r", 3, True), ("random6r", 4, True), ("random6r", 5, True)]


@pytest.mark.parametrize("robot, seed, random_rig", NOISY)
def test_sigma_0_1_meets_the_accuracy_targets(robot, seed, random_rig):
    case = fitted(robot, seed, random_rig, 0.1)
    t = truth(case.scene)
    r = self_calibrate(case.model)
    e = errors(r, t)
    assert e["angle"] < 0.5 and e["length"] < 0.02 and e["focal"] < 0.02, e
    assert r.refined and r.rms_px < 0.1
    # The camera pair's relative pose comes out too (units: the largest link length).
    baseline = np.linalg.norm(r.T_world_left[:3, 3] - r.T_world_right[:3, 3])
    tl, trr = np.asarray(t["T_world_left"]), np.asarray(t["T_world_right"])
    assert abs(baseline / np.linalg.norm(tl[:3, 3] - trr[:3, 3]) - 1) < 0.02
    # The bundle adjustment is what brings the intrinsics within 2 %: report the linear start too.
    lin = r.linear
    assert np.abs(lin["axis_angles_deg"] - t["axis_angles_deg"]).max() < 1.0


def test_refining_on_the_trial_observations():
    robot, seed, random_rig = "random6r", 4, True
    case = fitted(robot, seed, random_rig, 0.1)
    rng = np.random.default_rng(seed)  # the same draws as sim_cases.fitted: the model's own data
    scene = make_scene(robot, rng=rng, random_rig=random_rig)
    trials = make_trials(scene, sigma=0.1, rng=rng)
    r = self_calibrate(case.model, trials)
    assert r.data == "trials" and r.n_points == 2 * int(np.isfinite(trials.left[..., 0]).sum())
    assert abs(r.rms_px - case.model.residual_rms_px) < 0.03  # a metric arm fits like the projective one
    e = errors(r, truth(case.scene))
    assert e["angle"] < 0.5 and e["length"] < 0.02 and e["focal"] < 0.02, e


# ------------------------------------------------------------------------------------------------
# Command line (in process; test_cli runs `python -m projkin metric` on the recorded data)


@pytest.fixture
def files(tmp_path):
    scene = scene_of("rx90", 0, False)
    model = exact_model(scene)
    pio.save_model(model, tmp_path / "model.json")
    pio.save_trials(make_trials(scene, sigma=0.0), tmp_path / "trials.json")
    return tmp_path


def test_metric_command_prints_the_interface_json(files, capsys):
    assert cli.main(["metric", str(files / "model.json")]) == 0
    out, err = capsys.readouterr()
    assert err == "" and len(out.splitlines()) == 1
    res = json.loads(out)
    np.testing.assert_allclose(res["axis_angles_deg"], [90, 0, 90, 90, 90], atol=1e-6)
    np.testing.assert_allclose(res["link_lengths"], [0, 1, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(res["K_left"], scene_of("rx90", 0, False).rig.K_left, rtol=1e-6, atol=1e-6)


def test_metric_table_and_trials_option(files, capsys):
    args = ["metric", str(files / "model.json"), "--trials", str(files / "trials.json"), "--table"]
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    assert "angle [deg]" in out and "true [deg]" in out and "fx" in out
    # Joints numbered 1..n for people: rx90's second and third axes are parallel.
    assert "axes 2 and 3 are parallel" in out and "axes 1 and 2 are parallel" not in out
    assert " 1-2 " in out and " 5-6 " in out and " 0-1 " not in out


def test_metric_command_errors(files, tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    assert cli.main(["metric", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and len(err.splitlines()) == 1
    other = make_trials(scene_of("rx90", 0, False), sigma=0.0, joints=[0, 1, 2, 3, 4, 5])
    other.left, other.right = other.left[:, :3], other.right[:, :3]
    pio.save_trials(other, tmp_path / "three.json")
    assert cli.main(["metric", str(files / "model.json"), "--trials", str(tmp_path / "three.json")]) == 2
    assert "3 markers" in capsys.readouterr().err


def test_report_is_markdown_with_the_truth_beside(files, capsys):
    out_md = files / "report.md"
    args = ["report", str(files / "trials.json"), "--model", str(files / "model.json"), "-o", str(out_md)]
    assert cli.main(args) == 0
    text = out_md.read_text()
    assert "## Residuals per joint (Table 1)" in text
    assert "| joint | positions | RMS fixed markers [px] | RMS free markers [px] |" in text
    assert "true [deg]" in text and "(true)" in text and "true centre" in text
    assert "Simulated: robot `rx90`" in text
    # Joints 1..n in the report, in tables and warnings alike; the JSON counts from 0 and says so.
    residual_rows = [ln for ln in text.split("## Residuals")[1].split("## Metric")[0].splitlines()
                     if ln.startswith("| ") and not ln.startswith("| joint")]
    assert [ln.split("|")[1].strip() for ln in residual_rows] == ["1", "2", "3", "4", "5", "6"]
    assert "| 1-2 |" in text and "| 5-6 |" in text and "| 0-1 |" not in text
    assert "axes 2 and 3 are parallel" in text
    capsys.readouterr()
    assert cli.main(["metric", str(files / "model.json")]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["indices"].startswith("0-based") and any("axes 1 and 2" in w for w in res["warnings"])
    # Refuses to overwrite its input.
    assert cli.main(["report", str(files / "trials.json"), "--model", str(files / "model.json"),
                     "-o", str(files / "trials.json")]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err


def test_simulated_trials_carry_a_small_optional_truth_block(files):
    t = pio.load_trials(files / "trials.json")
    truth_block = t.meta["truth"]
    assert set(truth_block) >= {"axis_angles_deg", "link_lengths", "K_left", "K_right"}
    assert len(json.dumps(truth_block)) < 3000
    assert "truth" not in make_trials(scene_of("rx90", 0, False), sigma=0.0, truth=False).meta


def test_frame_from_quadric_is_metric_up_to_a_similarity():
    from projkin.geometry.quadric import frame_from_quadric

    rng = np.random.default_rng(5)
    T = rng.normal(size=(4, 4)) + 2 * np.eye(4)
    Q = T @ np.diag([1.0, 1.0, 1.0, 0.0]) @ T.T
    F = frame_from_quadric(-7.0 * Q)  # any scale and sign
    S = np.linalg.inv(F) @ T  # metric frame to the recovered one: a similarity
    S /= S[3, 3]
    assert np.allclose(S[3, :3], 0.0, atol=1e-9)
    A = S[:3, :3]
    assert np.allclose(A @ A.T, (A @ A.T)[0, 0] * np.eye(3), atol=1e-9)
    with pytest.raises(ValueError, match="dual absolute quadric"):
        frame_from_quadric(np.diag([1.0, 1.0, -1.0, 0.0]))
