"""Target checks (`projkin check-target`): reachable targets found, inconsistent ones explained."""

import json

import numpy as np
import pytest

from helpers.cli import run_projkin
from helpers.sim_cases import fitted
from projkin import io as pio
from projkin.geometry.kinematics import predict
from projkin.geometry.stereo import fundamental_from_cameras
from projkin.control.targets import check_target, epipolar_distances
from projkin.sim.trials import random_configurations


@pytest.fixture(scope="module")
def case():
    return fitted("rx90", 0, False, 0.1)


def test_fundamental_of_the_model_cameras_annihilates_projections(case):
    m = case.model
    F = fundamental_from_cameras(m.P_left, m.P_right)
    q = random_configurations(case.scene, 5, rng=np.random.default_rng(1))
    left, right = predict(m, q)
    xl = np.c_[left.reshape(-1, 2), np.ones(left.size // 2)]
    xr = np.c_[right.reshape(-1, 2), np.ones(right.size // 2)]
    assert np.abs(np.einsum("ni,ij,nj->n", xr, F / np.linalg.norm(F), xl)).max() < 1e-9
    assert np.nanmax(epipolar_distances(m, left[0], right[0])) < 1e-6
    with pytest.raises(ValueError, match="cameras"):
        fundamental_from_cameras(np.eye(3), m.P_right)


def test_a_target_from_a_configuration_is_reachable_and_found(case):
    sc, m = case.scene, case.model
    goal = random_configurations(sc, 1, max_offset=0.4, rng=np.random.default_rng(7))[0]
    tl, tr = sc.observe(goal)
    c = check_target(m, tl, tr, q_lower=sc.robot.q_lower, q_upper=sc.robot.q_upper)
    assert c.reachable and c.inside_images and c.within_limits and not c.reasons
    assert c.error_px < 0.3  # the model's own accuracy on a noise-free target
    assert np.abs(np.stack(sc.observe(c.q)) - np.stack([tl, tr])).max() < 1.0  # the real arm there too
    assert np.nanmax(c.epipolar_px) < 0.5


def test_unreachable_targets_say_why(case):
    sc, m = case.scene, case.model
    goal = random_configurations(sc, 1, max_offset=0.4, rng=np.random.default_rng(8))[0]
    tl, tr = sc.observe(goal)
    bad = tr.copy()
    bad[2, 1] += 40.0  # one marker of the right image moved off its epipolar line
    c = check_target(m, tl, bad)
    assert not c.reachable and c.error_px > 1.0
    assert "marker 2" in c.reasons[0] and "epipolar" in c.reasons[0]  # 0-based, as the JSON and the images
    assert np.nanargmax(c.epipolar_px) == 2
    out = tl.copy()
    out[0] = [m.image_size[0] + 50.0, 100.0]
    c = check_target(m, out, tr)
    assert not c.reachable and not c.inside_images and "outside an image" in c.reasons[0]
    tight = check_target(m, tl, tr, q_lower=goal + 0.05, q_upper=goal + 0.1)
    assert not tight.reachable and not tight.within_limits
    with pytest.raises(ValueError, match="at least 3"):
        check_target(m, np.full_like(tl, np.nan), tr)
    with pytest.raises(ValueError, match="target_left"):
        check_target(m, tl[:2], tr)


def test_check_target_command(case, tmp_path):
    sc, m = case.scene, case.model
    pio.save_model(m, tmp_path / "model.json")
    goal = random_configurations(sc, 1, max_offset=0.3, rng=np.random.default_rng(9))[0]
    tl, tr = sc.observe(goal)
    (tmp_path / "target.json").write_text(json.dumps({"left": tl.tolist(), "right": tr.tolist()}))

    def run(*args):
        return run_projkin("check-target", *args, cwd=tmp_path)

    r = run("model.json", "target.json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["reachable"] is True and out["inside_images"] is True and len(out["q"]) == 6
    assert out["error_px"] < 0.3
    far = {"left": (tl + [2000.0, 0]).tolist(), "right": tr.tolist()}
    (tmp_path / "far.json").write_text(json.dumps(far))
    r = run("model.json", "far.json")
    assert r.returncode == 0 and json.loads(r.stdout)["reachable"] is False
    r = run("model.json", "missing.json")
    assert r.returncode == 2 and r.stderr.startswith("error:") and "missing.json" in r.stderr
