"""Every camera of a model, not only the first two (docs/interface.md, "More than two cameras"):
``check-target`` on every camera a target names, ``plan`` keeping the markers inside every image,
``metric --urdf`` and ``export`` placing every camera in the robot's frame, and the servo naming a
bumped camera at once. Ground truth from the simulator (random 6R arms and rigs, a third camera
looking from above and to the side: `helpers.three_cameras`)."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
import yaml
from helpers.cli import assert_error, run_projkin
from helpers.three_cameras import ThreeCameras, three_cameras
from scipy.spatial.transform import Rotation

from projkin import io as pio
from projkin.control.targets import check_target
from projkin.estimation.plan import PlanConfig, plan_trials
from projkin.sim.cameras import SimCamera, bumped
from projkin.sim.trials import random_configurations

SIGMA = 0.1


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """The rig of seed 3, its model and trials written, the arm's URDF beside them."""
    c = three_cameras(3)
    d = tmp_path_factory.mktemp("three")
    pio.save_model(c.model, d / "model.json")
    pio.save_trials(c.trials, d / "trials.json")
    (d / "robot.urdf").write_text(c.scene.robot.urdf_xml)
    return c, d


def true_poses(c: ThreeCameras) -> dict[str, np.ndarray]:
    return {"left": c.scene.rig.T_world_left, "right": c.scene.rig.T_world_right, "top": c.top.T_world_cam}


def pose_error(T, T_true) -> tuple[float, float]:
    """(mm, deg) between two camera-to-base poses."""
    T, T_true = np.asarray(T, dtype=float), np.asarray(T_true, dtype=float)
    mm = 1000.0 * float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))
    return mm, float(np.degrees(Rotation.from_matrix(T[:3, :3] @ T_true[:3, :3].T).magnitude()))


def check(d, target: dict) -> dict:
    (d / "target.json").write_text(json.dumps({k: v.tolist() for k, v in target.items()}))
    r = run_projkin("check-target", d / "model.json", d / "target.json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_check_target_uses_every_camera_the_target_names(rig):
    c, d = rig
    q_goal, q_other = random_configurations(c.scene, 2, max_offset=0.4, rng=np.random.default_rng(7))
    goal = c.observe(q_goal, SIGMA, np.random.default_rng(8))
    out = check(d, goal)
    assert out["reachable"] and out["inside_images"] and out["error_px"] < 0.3, out
    assert np.abs(np.asarray(out["q"]) - q_goal).max() < 0.02
    assert set(out["marker_error_px"]) == {"left", "right", "top"}
    assert max(out["marker_error_px"]["top"]) < 1.0
    # A target point outside the third image only: not inside, not reachable, the camera named.
    w, h = c.model.image_size
    off = dict(goal, top=goal["top"].copy())
    off["top"][1] = [w + 40.0, h / 2]
    out = check(d, off)
    assert not out["inside_images"] and not out["reachable"] and "(camera top)" in out["reasons"][0], out
    # A third image of another configuration: the first two alone would reach it, all three cannot.
    other = dict(goal, top=c.top.observe(c.scene, q_other))
    out = check(d, other)
    assert not out["reachable"] and out["error_px"] > 2.0 and max(out["marker_error_px"]["top"]) > 5.0, out
    # Only the first two cameras: the answer of the model without the third camera.
    three = check_target(c.model, goal["left"], goal["right"])
    two = check_target(dataclasses.replace(c.model, camera_names=["left", "right"], more_cameras={}),
                       goal["left"], goal["right"])
    assert three.to_json() == two.to_json() and three.cameras == ["left", "right"]


def zoomed(c: ThreeCameras, zoom: float) -> tuple[ThreeCameras, object]:
    """The rig with its third camera zoomed about the image centre (a narrower view), and the
    model with that camera: the same arm, a third image the markers leave sooner."""
    w, h = c.model.image_size
    A = np.array([[zoom, 0, (1 - zoom) * (w - 1) / 2], [0, zoom, (1 - zoom) * (h - 1) / 2], [0, 0, 1]])
    model = dataclasses.replace(c.model, more_cameras={"top": A @ c.model.camera("top")})
    return ThreeCameras(c.scene, SimCamera(A @ c.top.K, c.top.T_world_cam), c.trials, model), model


def border_px(c: ThreeCameras, q) -> float:
    """How far inside the third image the nearest marker is at q (px; -1: one outside)."""
    w, h = c.model.image_size
    uv = c.top.observe(c.scene, q)
    if not np.isfinite(uv).all():
        return -1.0
    return float(np.min(np.c_[uv[:, 0], w - 1 - uv[:, 0], uv[:, 1], h - 1 - uv[:, 1]]))


def test_plan_keeps_every_marker_inside_the_third_image(rig, tmp_path):
    c, _ = rig
    narrow, model = zoomed(c, 2.0)
    pio.save_model(model, tmp_path / "model.json")
    lo, hi = c.scene.robot.q_lower, c.scene.robot.q_upper
    (tmp_path / "limits.json").write_text(json.dumps({"lower": lo.tolist(), "upper": hi.tolist()}))
    r = run_projkin("plan", tmp_path / "model.json", "--joint-limits", tmp_path / "limits.json", "--positions", 5,
                    "-o", tmp_path / "plan.json")
    assert r.returncode == 0, r.stderr
    plan = json.loads((tmp_path / "plan.json").read_text())
    q = np.array([s["q"] for s in plan["samples"]])
    assert len(q) == 5 * 6
    assert min(border_px(narrow, qk) for qk in q) > 10.0  # margin 20 px by the model, truth within a few px
    # Planned for the first two cameras alone, several positions take a marker out of the third image.
    two = plan_trials(dataclasses.replace(model, camera_names=["left", "right"], more_cameras={}), lo, hi,
                      PlanConfig(positions=5))
    assert sum(border_px(narrow, qk) < 0 for qk in two.q) >= 3
    # A third camera that cannot see the plate at the reference: refused, the camera named.
    with pytest.raises(ValueError, match=r"\(camera top\) at its reference configuration"):
        plan_trials(zoomed(c, 8.0)[1], lo, hi, PlanConfig(positions=5))


@pytest.fixture(scope="module")
def metric_out(rig):
    c, d = rig
    r = run_projkin("metric", d / "model.json", "--urdf", d / "robot.urdf")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_metric_urdf_places_every_camera_in_the_robot_frame(rig, metric_out):
    c, d = rig
    out = metric_out
    assert set(out["robot_frame"]["cameras"]) == {"left", "right", "top"}
    for name, T_true in true_poses(c).items():
        T = np.asarray(out[f"T_base_{name}"])
        assert np.allclose(T[3], [0, 0, 0, 1]) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
        mm, deg = pose_error(T, T_true)
        cam = out["robot_frame"]["cameras"][name]
        assert mm < 3 * cam["position_std_mm"] + 1.0 and mm < 10.0 and deg < 0.5, (name, mm, deg)
    K = np.asarray(out["robot_frame"]["cameras"]["top"]["K"])
    assert np.allclose(K[[0, 1], [0, 1]], c.top.K[[0, 1], [0, 1]], rtol=0.01)
    # Fitted to the trial images of all three cameras: the maximum-likelihood fit, as close.
    r = run_projkin("metric", d / "model.json", "--urdf", d / "robot.urdf", "--trials", d / "trials.json")
    assert r.returncode == 0, r.stderr
    ml = json.loads(r.stdout)
    assert ml["robot_frame"]["rms_px"] < 1.6 * SIGMA
    for name, T_true in true_poses(c).items():
        mm, deg = pose_error(ml[f"T_base_{name}"], T_true)
        assert mm < 10.0 and deg < 0.5, (name, mm, deg)


@pytest.mark.parametrize("kind", ["tf", "urdf", "opencv", "ros"])
def test_export_writes_every_camera(rig, metric_out, tmp_path, kind):
    c, d = rig
    out = tmp_path / ("cams.json" if kind == "tf" else "cams.urdf" if kind == "urdf" else kind)
    r = run_projkin("export", d / "model.json", "--urdf", d / "robot.urdf", "--to", kind, "-o", out)
    assert r.returncode == 0, r.stderr
    names = ["left", "right", "top"]
    if kind == "tf":
        frames = json.loads(out.read_text())
        assert [f["child"] for f in frames] == [f"{n}_optical_frame" for n in names]
        for f, name in zip(frames, names):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = Rotation.from_quat(f["rotation_xyzw"]).as_matrix(), f["translation"]
            assert np.allclose(T, metric_out[f"T_base_{name}"], atol=1e-9)
    elif kind == "urdf":
        text = out.read_text()
        assert all(f'<joint name="{n}_optical_joint" type="fixed">' in text for n in names)
    else:
        assert sorted(p.name for p in out.iterdir()) == [f"{n}.yaml" for n in names]
        if kind == "opencv":
            fs = cv2.FileStorage(str(out / "top.yaml"), cv2.FILE_STORAGE_READ)
            K = fs.getNode("camera_matrix").mat()
        else:
            y = yaml.safe_load((out / "top.yaml").read_text())
            assert y["camera_name"] == "top" and y["distortion_model"] == "plumb_bob"
            K = np.reshape(y["camera_matrix"]["data"], (3, 3))
        np.testing.assert_allclose(K, metric_out["robot_frame"]["cameras"]["top"]["K"], atol=1e-9)


def servo_answers(d, lines: list[dict]) -> list[dict]:
    text = "\n".join(json.dumps({k: v.tolist() for k, v in line.items()}) for line in lines) + "\n"
    r = run_projkin("servo", d / "model.json", "--target", d / "target.json", stdin=text)
    assert r.returncode == 0, r.stderr
    return [json.loads(s) for s in r.stdout.splitlines()]


@pytest.mark.parametrize("camera", ["left", "right"])
def test_servo_names_a_bumped_camera_at_the_first_line_after_the_bump(rig, camera):
    c, d = rig
    q0, qg = random_configurations(c.scene, 2, max_offset=0.3, rng=np.random.default_rng(3))
    (d / "target.json").write_text(json.dumps({k: v.tolist() for k, v in c.observe(qg).items()}))
    rng = np.random.default_rng(0)
    moved = ThreeCameras(bumped(c.scene, camera, 3.0, 0.03, np.random.default_rng(1)), c.top, c.trials, c.model)
    lines = [{"q": q0} | c.observe(q0, SIGMA, rng)] + [{"q": q0} | moved.observe(q0, SIGMA, rng) for _ in range(4)]
    answers = servo_answers(d, lines)
    assert answers[0]["reason"] == "servoing" and np.any(np.asarray(answers[0]["qdot"]) != 0)
    for a in answers[1:]:  # held, the bumped camera named from the first line on
        assert a["qdot"] == [0.0] * 6 and not a["converged"] and a["reason"].startswith(f"camera {camera} moved?"), a
    # Every camera off by as much: an image jump (the readings or all images wrong), not a camera.
    jump = {name: p + 40.0 for name, p in c.observe(q0, SIGMA, rng).items()}
    answers = servo_answers(d, [{"q": q0} | c.observe(q0, SIGMA, rng), {"q": q0} | jump])
    assert answers[1]["qdot"] == [0.0] * 6 and answers[1]["reason"].startswith("image jump"), answers[1]


def test_servo_refuses_a_target_outside_the_third_image(rig):
    """As a target point outside the first two images, one outside a camera's image that the
    target gives an entry for is refused at start; left out, that camera's target is transferred."""
    c, d = rig
    goal = c.observe(random_configurations(c.scene, 1, max_offset=0.3, rng=np.random.default_rng(4))[0])
    w, _ = c.model.image_size
    goal["top"][2] = [w + 30.0, 100.0]
    (d / "target.json").write_text(json.dumps({k: v.tolist() for k, v in goal.items()}))
    assert_error(run_projkin("servo", d / "model.json", "--target", d / "target.json", stdin=""),
                 "target_top: marker 2", "outside the 1024x768 image")
    del goal["top"]
    (d / "target.json").write_text(json.dumps({k: v.tolist() for k, v in goal.items()}))
    assert run_projkin("servo", d / "model.json", "--target", d / "target.json", stdin="").returncode == 0
