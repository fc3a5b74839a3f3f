"""The lab's "Plan trial motions": a probe motion, its fit, projkin.estimation.plan, the planned motions;
the model fitted to them predicts the simulator's truth better than the uniform trial motions'.
And the lab's uncertainty along the servo's path against the truth."""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("viser")
pytest.importorskip("websockets.sync.client")

from app.headless import run_until  # noqa: E402
from app.lab import Lab  # noqa: E402
from app.lab_state import CommandKind, LabSettings, Phase  # noqa: E402
from app.planner import PROBE_STEPS, PlannedTrialPlan  # noqa: E402
from helpers.lab import fitted_lab, open_lab, wait_for  # noqa: E402
from projkin.sim.trials import held_out_errors  # noqa: E402


@pytest.fixture(scope="module")
def uniform_lab():
    """A lab after Run trial motions and Fit model, at the lab's default settings (those of a
    browser's new lab: the same rig and noise as the planned run below)."""
    lab = fitted_lab()
    try:
        yield lab
    finally:
        lab.close()


@pytest.mark.slow
def test_planned_lab_trials_beat_the_uniform_ones_against_the_truth(server, uniform_lab):
    srv = server
    browser, session = open_lab(srv, storage={})
    gui, lab = session.gui, session.lab
    st = lab.state
    assert gui.plan_trials.label == "Plan trial motions" and not gui.plan_trials.disabled
    seen = set()

    def planned() -> bool:
        if st.phase == Phase.TRIALS_DONE and "Planned trial motions done" in st.status:
            return True
        assert "failed" not in st.status, st.status
        seen.add(st.status.split(":")[1].strip().split(" ")[0] if ":" in st.status else st.status)
        return False

    browser.click(gui.plan_trials)
    # A hang guard, not a speed check: on a loaded machine the probe's fit alone can take a minute.
    wait_for(planned, 180, "the planned trial motions", srv, lab)
    # It went through its stages, and says what it predicts before and after.
    assert {"probe", "fitting"} <= seen, seen
    assert "with the probe's model" in st.status and "after the planned motions" in st.status
    assert isinstance(st.plan, PlannedTrialPlan)
    design = st.plan.design
    n = lab.n_joints
    assert design.predicted_rms_px < design.model_predicted_rms_px
    # The recorded trials are the plan's positions, in its recording order, within the limits.
    t = st.trials
    assert t.n_samples == n * st.settings.n_steps > n * PROBE_STEPS
    assert np.allclose(t.q, design.q) and (t.joint == design.joint).all()
    assert np.all(t.q >= lab.robot.q_lower) and np.all(t.q <= lab.robot.q_upper)
    assert t.visible().mean() > 0.99
    wait_for(lambda: not gui.fit.disabled, 5, "Fit model to be enabled", srv, lab)
    browser.click(gui.fit)
    wait_for(lambda: st.phase == Phase.FITTED, 60, "the fit", srv, lab)
    planned = float(np.nanmedian(held_out_errors(lab.scene, st.model)))
    browser.close()

    # The uniform trial motions of the same size on the same rig and noise (Run trial motions).
    uni = uniform_lab.state
    assert (uni.settings.robot, uni.settings.seed) == (st.settings.robot, st.settings.seed)
    assert uni.trials.n_samples == t.n_samples
    assert np.allclose(uniform_lab.scene.rig.P_left, lab.scene.rig.P_left)  # the same rig
    uniform = float(np.nanmedian(held_out_errors(uniform_lab.scene, uni.model)))
    assert planned <= uniform, (planned, uniform)  # measured 0.037 vs 0.093 px (rx90, seed 0; 0.39-0.70x on seeds 0-2)


def test_planning_refused_while_busy_and_dropped_by_reset():
    lab = Lab(LabSettings(robot="ur5", seed=2), animate=0, renderer="flat")
    try:
        lab.push(CommandKind.PLAN_TRIALS)
        lab.tick()
        assert lab.state.phase == Phase.TRIALS and "probe motion" in lab.state.status
        lab.push(CommandKind.PLAN_TRIALS)
        lab.tick()
        assert any("cannot plan trial motions while" in body for _, _, body in lab.pop_notices())
        while lab.state.phase == Phase.TRIALS:
            lab.tick()
        assert lab.state.phase == Phase.FITTING and "Plan trial motions" in lab.state.status
        lab.push(CommandKind.RESET)
        lab.tick()
        assert lab.state.phase == Phase.IDLE and lab.state.trials is None
        time.sleep(0.5)
        lab.tick()
        assert lab.state.phase == Phase.IDLE  # the dropped plan does not start its motions
    finally:
        lab.close()


def test_predicted_std_along_the_servo_path_matches_the_true_prediction_error(uniform_lab):
    from app.overlays import OverlayBuilder
    from projkin.geometry.kinematics import predict_images
    from projkin.sim.trials import observe_many
    from projkin.estimation.uncertainty import prediction_rms

    lab = uniform_lab
    lab.push(CommandKind.RANDOM_TARGET)
    lab.tick()
    lab.push(CommandKind.START_SERVO)
    run_until(lab, {Phase.SERVOING}, 60, "servo")
    st = lab.state
    n = st.log.iterations
    assert n > 5, st.status
    ov = OverlayBuilder(lab)
    # In batches (a running servo's plots): the new periods wait until there are min_new of them.
    part = ov.path_std(n - 3)
    assert np.isfinite(part).all()
    waiting = ov.path_std(n, min_new=4)
    assert np.array_equal(waiting[: n - 3], part) and np.isnan(waiting[n - 3:]).all()
    std = ov.path_std(n, min_new=3)
    assert std.shape == (n,) and np.isfinite(std).all() and (std > 0).all()
    assert np.array_equal(ov.path_std(n - 2), std[: n - 2])  # the cached prefix
    q = np.stack(st.log.q)
    assert np.allclose(std, prediction_rms(st.model.uncertainty, q))
    # Against the noise-free truth along the same path: the same size (one fit's errors are
    # correlated along a path, so only within a factor of 3).
    truth = np.stack(observe_many(lab.scene, q), axis=1)
    err = np.stack(predict_images(st.model, q), axis=1) - truth
    measured = float(np.sqrt(np.nanmean(np.sum(err**2, axis=-1))))
    predicted = float(np.sqrt(np.mean(std**2)))
    assert measured / 3 < predicted < 3 * measured, (predicted, measured)  # measured 0.83 (seeds 0-2: 0.83-1.24)


def test_a_failed_plan_keeps_the_probe_trials(monkeypatch):
    import app.lab.trials

    def fail(*args, **kwargs):
        raise ValueError("joint 3: cannot move at all without a marker leaving an image")

    monkeypatch.setattr(app.lab.trials, "fit_and_plan", fail)
    lab = Lab(LabSettings(robot="ur5", seed=2, n_held_out=2), animate=0, renderer="flat")
    try:
        lab.push(CommandKind.PLAN_TRIALS)
        run_until(lab, {Phase.TRIALS, Phase.FITTING}, 60, "the probe and its plan")
        st = lab.state
        assert st.phase == Phase.TRIALS_DONE
        assert st.status.startswith("Planning failed: joint 3: cannot move") and "are kept" in st.status
        assert st.trials.n_samples == lab.n_joints * PROBE_STEPS and len(st.held_out[0]) == 2
        lab.push(CommandKind.RUN_TRIALS)  # and the lab goes on as usual
        run_until(lab, {Phase.TRIALS}, 60, "trials")
        assert st.trials.n_samples == lab.n_joints * st.settings.n_steps and "Trial motions done" in st.status
    finally:
        lab.close()
