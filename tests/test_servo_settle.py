"""The servo's settle: after the measured error falls below tol_px, it servoes on the running mean
of the measured errors, so the pose it stops at averages the image noise out; noise-free images
converge at once; a settled servo holds still, and servoes again when the arm is pushed away; the
CLI's JSON-lines answers keep their fields through it."""

import json

import numpy as np
import pytest

from helpers.cli import run_projkin
from helpers.models import plant_model
from helpers.sim_cases import fitted
from projkin import io as pio
from projkin.geometry import kinematics
from projkin.baselines import ScenePlant
from projkin.baselines.plant import rms_error
from projkin.control.servo import Servo
from projkin.control.config import ServoConfig
from projkin.sim.trials import random_configurations


def until_converged(servo: Servo, plant: ScenePlant, steps: int = 80):
    """(periods, last command) of a run stopped at the first converged answer."""
    for k in range(steps):
        cmd = servo.step(*plant.read())
        if cmd.converged:
            return k + 1, cmd
        plant.command(cmd.qdot)
    raise AssertionError(f"not converged in {steps} periods: {cmd.error_px:.3f} px, {cmd.reason}")


@pytest.fixture(scope="module")
def case():
    return fitted("rx90", 0, False, 0.1)


@pytest.fixture(scope="module")
def goals(case):
    sc = case.scene
    return [sc.observe(q) for q in random_configurations(sc, 4, max_offset=0.3, rng=np.random.default_rng(5))]


def test_settle_averages_the_image_noise_out(case, goals):
    sc = case.scene
    with_settle, without, extra = [], [], []
    for k, (tl, tr) in enumerate(goals):
        for settle, out in ((20, with_settle), (0, without)):
            plant = ScenePlant(sc, sc.robot.q_reference.copy(), sigma=0.1, rng=np.random.default_rng(k))
            periods, cmd = until_converged(Servo(case.model, tl, tr, ServoConfig(settle_periods=settle)), plant)
            out.append(rms_error(*plant.true_images(), tl, tr))
            if settle:
                extra.append(periods)
                assert "settled" in cmd.reason and np.all(cmd.qdot == 0), cmd.reason
            else:
                extra[-1] -= periods
                assert cmd.reason == "converged"
    with_settle, without = np.array(with_settle), np.array(without)
    # One noisy measurement leaves √(6/8)·σ ≈ 0.09 px RMS; the mean of k leaves that over √k.
    assert np.sqrt(np.mean(with_settle ** 2)) < 0.5 * np.sqrt(np.mean(without ** 2)), (with_settle, without)
    assert with_settle.max() < 0.06, with_settle
    # What it costs: the settle's periods, at most settle_periods (+1 for the converged answer).
    assert all(0 < x <= 21 for x in extra), extra


def test_noise_free_images_converge_at_once():
    model, rng = plant_model(3)
    q = 0.1 * rng.normal(size=6)
    tl, tr = kinematics.predict(model, q + 0.1)
    periods = []
    for settle in (20, 0):
        servo, qk = Servo(model, tl, tr, ServoConfig(settle_periods=settle)), q.copy()
        for k in range(60):
            cmd = servo.step(qk, *kinematics.predict(model, qk))
            if cmd.converged:
                break
            qk = qk + 0.1 * cmd.qdot
        assert cmd.converged
        periods.append(k)
    assert periods[0] == periods[1]  # the noise estimate of one exact image is zero: no settle


def test_a_settled_servo_holds_still_and_servoes_again_when_pushed(case, goals):
    sc = case.scene
    tl, tr = goals[0]
    plant = ScenePlant(sc, sc.robot.q_reference.copy(), sigma=0.1, rng=np.random.default_rng(9))
    servo = Servo(case.model, tl, tr)
    until_converged(servo, plant)
    q_settled = plant.q.copy()
    for _ in range(5):  # new noisy images: still converged, no motion
        cmd = servo.step(*plant.read())
        assert cmd.converged and np.all(cmd.qdot == 0), cmd.reason
    assert np.array_equal(plant.q, q_settled)
    plant.q = plant.q + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.05])  # someone moves the wrist
    cmd = servo.step(*plant.read())
    assert not cmd.converged and np.any(cmd.qdot != 0) and "settl" not in cmd.reason, cmd.reason
    plant.command(cmd.qdot)
    until_converged(servo, plant)
    assert rms_error(*plant.true_images(), tl, tr) < 0.06


def test_an_outlier_during_the_settle_is_left_out_of_the_mean(case, goals):
    sc = case.scene
    tl, tr = goals[1]
    plant = ScenePlant(sc, sc.robot.q_reference.copy(), sigma=0.1, rng=np.random.default_rng(3))
    servo = Servo(case.model, tl, tr)
    counts = []
    for _ in range(80):
        q, left, right = plant.read()
        if len(counts) == 4:  # the fifth settle period: a blob 3 px off (under the 20 px jump check)
            left[0] += [3.0, 0.0]
        cmd = servo.step(q, left, right)
        if "settling" in cmd.reason:
            counts.append(int(cmd.reason.split("mean of ")[1].split()[0]))
        if cmd.converged:
            break
        plant.command(cmd.qdot)
    assert cmd.converged and "settled" in cmd.reason, cmd.reason
    assert counts == list(range(1, len(counts) + 1)) and len(counts) > 5, counts  # one settle, not restarted
    assert rms_error(*plant.true_images(), tl, tr) < 0.06


@pytest.mark.parametrize("kw", [{"settle_periods": -1}, {"settle_periods": 2.5}, {"settle_px": 0.0},
                                {"settle_px": np.nan}])
def test_bad_settle_config_raises(kw):
    with pytest.raises(ValueError, match=next(iter(kw))):
        ServoConfig(**kw)


def test_cli_answers_keep_their_fields_while_settling(tmp_path):
    model, rng = plant_model(4)
    q = 0.1 * rng.normal(size=6)
    tl, tr = kinematics.predict(model, q)
    pio.save_model(model, tmp_path / "model.json")
    (tmp_path / "target.json").write_text(json.dumps({"left": tl.tolist(), "right": tr.tolist()}))
    # The arm at its target, seen with 0.1 px of noise, line after line (it does not move).
    lines = [json.dumps({"q": q.tolist(), "left": (tl + rng.normal(0, 0.1, tl.shape)).tolist(),
                         "right": (tr + rng.normal(0, 0.1, tr.shape)).tolist()}) for _ in range(30)]
    res = run_projkin("servo", tmp_path / "model.json", "--target", tmp_path / "target.json", "--settle-periods", "20",
              stdin="\n".join(lines) + "\n")
    assert res.returncode == 0 and res.stderr == "", res.stderr
    answers = [json.loads(a) for a in res.stdout.splitlines()]
    assert len(answers) == 30
    for a in answers:
        assert {"qdot", "error_px", "converged", "reason"} <= set(a) and "error" not in a, a
    done = [a["converged"] for a in answers]
    first = done.index(True)
    # Settling first (one line is not enough at this noise), then converged for good, holding still.
    assert 2 <= first <= 21 and all(done[first:]), done
    assert all(a["reason"].startswith("settling (") for a in answers[:first])
    assert all(a["qdot"] == [0.0] * 6 for a in answers[first:])
    off = run_projkin("servo", tmp_path / "model.json", "--target", tmp_path / "target.json",  # the CLI default: off
              stdin=lines[0] + "\n")
    assert json.loads(off.stdout)["converged"] is True


def test_settle_goes_on_through_markers_missing_at_random(case, goals):
    """A fifth of the marker images lost each period (a camera then often sees fewer than 3):
    the settle holds still through those periods and still converges near the target (it used
    to restart at every such period and never converge in 17 of 96 robustness runs)."""
    sc = case.scene
    for k, (tl, tr) in enumerate(goals):
        plant = ScenePlant(sc, sc.robot.q_reference.copy(), sigma=0.5, rng=np.random.default_rng(k))
        servo = Servo(case.model, tl, tr, ServoConfig(settle_periods=20, tol_px=1.5))
        rng = np.random.default_rng(100 + k)
        for period in range(120):
            q, left, right = plant.read()
            left, right = left.copy(), right.copy()
            left[rng.random(len(left)) < 0.2] = np.nan
            right[rng.random(len(right)) < 0.2] = np.nan
            cmd = servo.step(q, left, right)
            if cmd.converged:
                break
            plant.command(cmd.qdot)
        assert cmd.converged, (period, cmd.reason)
        assert rms_error(*plant.true_images(), tl, tr) < 0.3
