"""A camera that moves during the servo (docs/interface.md, "Cameras that move"): with
``--track-cameras`` the servo re-estimates it from the readings and still converges; without,
the camera is named in the reason and the arm held still. Ground truth from the simulator
(random 6R arms and rigs, the right camera drifting 0.5°/s and 5 mm/s for 5 s)."""

from __future__ import annotations

import dataclasses
import json
from functools import cache

import numpy as np
import pytest
from helpers.cli import run_projkin

from projkin import io as pio
from projkin.control.camera_watch import CameraWatch
from projkin.control.config import ServoConfig
from projkin.control.servo import Servo
from projkin.estimation.calibration import calibrate
from projkin.sim.cameras import rotation
from projkin.sim.scene import make_scene
from projkin.sim.trials import make_trials, random_configurations

SIGMA = 0.1
DT = 0.1


@cache
def case(seed: int):
    rng = np.random.default_rng(seed)
    scene = make_scene("random6r", rng=rng, random_rig=True)
    model = calibrate(make_trials(scene, sigma=SIGMA, rng=rng))
    q0, qg = random_configurations(scene, 2, max_offset=0.3, rng=rng)
    return scene, model, q0, qg


def drift(rig, axis, direction, deg_per_s: float) -> None:
    """The right camera turned by deg_per_s · dt about axis and moved 1 cm per degree."""
    T = rig.T_world_right.copy()
    T[:3, :3] = rotation(axis, np.deg2rad(deg_per_s) * DT) @ T[:3, :3]
    T[:3, 3] += direction * deg_per_s / 100.0 * DT
    rig.T_world_right = T


def run(seed: int, track: bool, deg_per_s: float = 0.5, moving: int = 50, steps: int = 140):
    scene, model, q0, qg = case(seed)
    scene = dataclasses.replace(scene, rig=dataclasses.replace(scene.rig))
    rng = np.random.default_rng(seed + 50)
    axis, direction = rng.normal(size=3), rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    tl, tr = scene.observe(qg)
    servo = Servo(dataclasses.replace(model), tl, tr, ServoConfig(dt=DT))
    watch = CameraWatch(servo, track=track)
    q, log = q0.copy(), []
    for k in range(steps):
        if k < moving:
            drift(scene.rig, axis, direction, deg_per_s)
        left, right = scene.observe(q, SIGMA, rng)
        held = watch.observe(q, {"left": left, "right": right})
        if held is not None:
            log.append((q.copy(), None, held))
            continue
        cmd = servo.step(q, left, right)
        log.append((q.copy(), cmd, cmd.reason))
        q = q + DT * cmd.qdot
    return scene, qg, q, watch, log


@pytest.mark.parametrize("seed", [3, 4])
def test_tracked_camera_moving_during_the_servo_still_converges(seed):
    scene, qg, q, watch, log = run(seed, track=True)
    assert watch.updates["right"] >= 5 and watch.updates["left"] == 0
    converged = [k for k, (_, cmd, _) in enumerate(log) if cmd is not None and cmd.converged]
    assert converged and converged[-1] == len(log) - 1, [r for _, _, r in log[-5:]]
    # At rest where both cameras (the moved one as it now stands) see the markers as at the goal:
    # the plate where it was asked to be (a 6R arm may reach it on another branch of its IK).
    assert np.nanmax(np.linalg.norm(np.stack(scene.observe(q)) - np.stack(scene.observe(qg)), axis=-1)) < 1.0


@pytest.mark.parametrize("seed", [3, 4])
def test_untracked_moved_camera_is_named_and_the_arm_held(seed):
    _, qg, q, watch, log = run(seed, track=False)
    held = [r for _, cmd, r in log if cmd is None]
    assert held and all(r.startswith("camera right moved?") for r in held)
    assert "--track-cameras" in held[0]
    assert not any(cmd is not None and cmd.converged for _, cmd, _ in log)
    # Once named, the arm stays where it was.
    first = next(k for k, (_, cmd, _) in enumerate(log) if cmd is None)
    np.testing.assert_array_equal(log[-1][0], log[first][0])


def test_tracking_a_camera_that_does_not_move_changes_nothing():
    _, qg, q, watch, log = run(3, track=True, deg_per_s=0.0)
    assert watch.updates == {"left": 0, "right": 0}
    assert log[-1][1] is not None and log[-1][1].converged
    assert np.linalg.norm(q - qg) < 0.01


def test_servo_command_names_a_moved_camera_and_tracks_it(tmp_path):
    scene, model, q0, qg = case(3)
    tl, tr = scene.observe(qg)
    pio.save_model(model, tmp_path / "model.json")
    (tmp_path / "target.json").write_text(json.dumps({"left": tl.tolist(), "right": tr.tolist()}))
    # The arm still at q0 while the right camera drifted 3° off: three lines, then a right left out.
    scene = dataclasses.replace(scene, rig=dataclasses.replace(scene.rig))
    rng = np.random.default_rng(0)
    axis, direction = rng.normal(size=3), np.array([1.0, 0.0, 0.0])
    for _ in range(60):
        drift(scene.rig, axis, direction, 0.5)
    left, right = scene.observe(q0)
    line = json.dumps({"q": q0.tolist(), "left": left.tolist(), "right": right.tolist()})
    lost = json.dumps({"q": q0.tolist(), "left": left.tolist()})
    r = run_projkin("servo", tmp_path / "model.json", "--target", tmp_path / "target.json",
                    stdin="\n".join([line] * 4 + [lost]) + "\n")
    assert r.returncode == 0, r.stderr
    answers = [json.loads(s) for s in r.stdout.splitlines()]
    assert len(answers) == 5 and all("error" not in a for a in answers)
    assert answers[3]["qdot"] == [0.0] * 6 and answers[3]["reason"].startswith("camera right moved?")
    assert "markers lost" in answers[4]["reason"]  # right left out: all its markers lost
    r = run_projkin("servo", tmp_path / "model.json", "--target", tmp_path / "target.json", "--track-cameras",
                    stdin="\n".join([line] * 4) + "\n")
    assert r.returncode == 0, r.stderr
    assert not any("moved?" in json.loads(s).get("reason", "") for s in r.stdout.splitlines())


def test_one_wrong_marker_is_no_moved_camera():
    scene, model, q0, qg = case(3)
    tl, tr = scene.observe(qg)
    servo = Servo(dataclasses.replace(model), tl, tr, ServoConfig(dt=DT))
    watch = CameraWatch(servo)
    rng = np.random.default_rng(1)
    for _ in range(10):
        left, right = scene.observe(q0, SIGMA, rng)
        right[0] += 40.0  # a mislabelled blob, every period
        assert watch.observe(q0, {"left": left, "right": right}) is None
    # All four off by as much: named after three periods.
    reasons = []
    for _ in range(4):
        left, right = scene.observe(q0, SIGMA, rng)
        reasons.append(watch.observe(q0, {"left": left, "right": right + 40.0}))
    assert reasons[:2] == [None, None] and reasons[2] is not None and reasons[2].startswith("camera right moved?")


def test_watched_servo_holds_with_the_watch_reason_or_tracks_keeping_targets_when_told():
    """`WatchedServo` (the lab's tracked servo): untracked, a bumped camera holds the arm with the
    watch's reason; tracked with ``move_targets=False`` (targets recorded after the bump) the
    camera is re-estimated, the targets kept, and the servo reaches them."""
    from projkin.control.camera_watch import WatchedServo
    from projkin.sim.cameras import bumped

    scene, model, q0, qg = case(3)
    moved = bumped(scene, "right", 3.0, 0.03, np.random.default_rng(1))
    rng = np.random.default_rng(2)
    tl, tr = scene.observe(qg)  # before the bump
    held = WatchedServo(Servo(dataclasses.replace(model), tl, tr, ServoConfig(dt=DT)))
    reasons = []
    for _ in range(4):
        cmd = held.step(q0, *moved.observe(q0, SIGMA, rng))
        reasons.append(cmd.reason)
        assert not np.any(cmd.qdot), cmd.reason
    assert reasons[-1].startswith("camera right moved?"), reasons
    tl, tr = moved.observe(qg)  # after the bump: the moved camera's image of the goal
    watched = WatchedServo(Servo(dataclasses.replace(model), tl, tr, ServoConfig(dt=DT)), track=True,
                           move_targets=False)
    q = q0.copy()
    for _ in range(150):
        cmd = watched.step(q, *moved.observe(q, SIGMA, rng))
        if cmd.converged:
            break
        q = q + DT * cmd.qdot
    assert watched.watch.updates["right"] >= 1
    np.testing.assert_array_equal(watched.servo.target_right, tr)  # kept
    assert cmd.converged, cmd.reason
    assert np.nanmax(np.linalg.norm(np.stack(moved.observe(q)) - np.stack(moved.observe(qg)), axis=-1)) < 1.0
