"""One table of preconditions (app/lab/preconditions.py) for the command handler and the GUI.

- A re-fit is never dropped: a target, servo, race or "Back to start" command sent while the fit
  runs (a script, a stale browser) is refused, and the fit's model is taken when it is done.
  (Before the table the handler let them through in phase *fitting*; they set the phase to
  *fitted* and the running fit's result was never polled.)
- For every state (phase × model × target × upload) the handler refuses a control's command
  exactly when the GUI disables that control, and with the message the control's tooltip shows.
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from app.headless import run_until
from app.lab import Lab
from app.lab.hand_targets import ACTIONS, TargetAction, Verdict
from app.lab_state import Command, CommandKind, LabSettings, Phase, ServoLog

K = CommandKind


def fitted_lab() -> Lab:
    """A lab after trial motions, a fit, a random target and a servo run to it."""
    lab = Lab(LabSettings(n_steps=5, n_held_out=2), animate=0)
    lab.push(K.RUN_TRIALS)
    run_until(lab, {Phase.TRIALS}, 120, "trial motions")
    lab.push(K.FIT)
    run_until(lab, {Phase.FITTING}, 120, "fit")
    lab.push(K.RANDOM_TARGET)
    lab.push(K.START_SERVO)
    run_until(lab, {Phase.SERVOING}, 120, "servo")
    assert lab.state.model is not None and lab.state.start_q is not None, lab.state.status
    return lab


@pytest.fixture(scope="module")
def lab():
    lab = fitted_lab()
    yield lab
    lab.close()


# --- The dropped fit ----------------------------------------------------------------------------

DURING_A_REFIT = {
    "Random target": lambda lab: Command(K.RANDOM_TARGET),
    "Set target from goal": lambda lab: Command(K.TARGET_FROM_GOAL, lab.state.goal_q.copy()),
    "Start servo": lambda lab: Command(K.START_SERVO),
    "Race all methods": lambda lab: Command(K.RACE),
    "Back to start": lambda lab: Command(K.BACK_TO_START),
    "Ghost to the plate": lambda lab: Command(K.TARGET_TOOL, TargetAction("ghost_to_plate")),
}


@pytest.mark.parametrize("label", DURING_A_REFIT)
def test_a_command_during_a_refit_is_refused_and_the_fit_is_kept(lab: Lab, label: str):
    """Fit model pressed again with a model in place, then one of these before the fit is done:
    refused, saying the fit is running, and the fit's new model arrives."""
    st = lab.state
    old = st.model
    lab.pop_notices()
    lab.push(K.FIT)
    cmd = DURING_A_REFIT[label](lab)
    lab.push(cmd.kind, cmd.payload)
    lab.tick()  # both handled in this tick: the fit has just been submitted
    notices = [body for _, title, body in lab.pop_notices() if title == "Error"]
    assert st.phase == Phase.FITTING, f"{label} during a re-fit left phase {st.phase.value}: {st.status}"
    assert len(notices) == 1 and "while the fit is running" in notices[0], notices
    run_until(lab, {Phase.FITTING}, 120, "the re-fit")
    assert st.phase == Phase.FITTED and st.model is not None and st.model is not old, st.status
    assert st.status.startswith("Model fitted"), st.status


def test_every_command_and_hand_action_has_a_row():
    from app.lab.preconditions import HAND_ACTIONS, LABELS, PRECONDITIONS

    assert set(CommandKind) <= set(PRECONDITIONS)
    assert set(HAND_ACTIONS) == set(ACTIONS)
    for key, row in PRECONDITIONS.items():
        assert set(row.quiet) <= set(row.rules), key
    assert {"Run trial motions", "Fit model", "Random target", "Start servo", "Stop servo", "Reset",
            "Back to start", "Race all methods"} <= set(LABELS)  # the button labels of the interface


# --- The handler and the GUI agree --------------------------------------------------------------

viser = pytest.importorskip("viser")

MODELS = ("none", "trials only", "this rig", "another rig")
TARGETS = ("none", "random", "hand: checking", "hand: red", "hand: green")
MISMATCH = "other.json was recorded on another rig (a test's words)"


def main_controls(gui, lab: Lab) -> dict[str, tuple]:
    """The GUI's controls outside the hand-target panel and the command each one sends."""
    q = lab.robot.q_reference.copy()
    return {
        "reset": (gui.reset, Command(K.RESET)),
        "run_trials": (gui.run_trials, Command(K.RUN_TRIALS)),
        "plan_trials": (gui.plan_trials, Command(K.PLAN_TRIALS)),
        "upload": (gui.upload, Command(K.LOAD_TRIALS, ("mine.json", b"{}"))),
        "fit": (gui.fit, Command(K.FIT)),
        "random_target": (gui.random_target, Command(K.RANDOM_TARGET)),
        "set_goal": (gui.set_goal, Command(K.TARGET_FROM_GOAL, q)),
        "start": (gui.start, Command(K.START_SERVO)),
        "stop": (gui.stop, Command(K.STOP_SERVO)),
        "race": (gui.race, Command(K.RACE)),
        "back": (gui.back, Command(K.BACK_TO_START)),
        "timeline": (gui.timeline, Command(K.SCRUB, 1)),
        "metric": (gui.metric, Command(K.METRIC)),
        "bump": (gui.bump, Command(K.BUMP_CAMERA)),
        "reregister": (gui.reregister, Command(K.REREGISTER)),
        "compare": (gui.compare, Command(K.COMPARE_TRACKING)),
        "dl_model": (gui.dl_model, Command(K.DOWNLOAD, "model")),
        "dl_trials": (gui.dl_trials, Command(K.DOWNLOAD, "trials")),
        "dl_log": (gui.dl_log, Command(K.DOWNLOAD, "log")),
        "dl_report": (gui.dl_report, Command(K.DOWNLOAD, "report")),
    }


def hand_controls(gui, lab: Lab) -> dict[str, tuple]:
    """The hand-target panel's controls and the command each one sends."""
    h = gui.hand

    def act(kind, value=None):
        return Command(K.TARGET_TOOL, TargetAction(kind, value))

    return {
        "ghost": (h.ghost, act("ghost_show", True)),
        "to_plate": (h.to_plate, act("ghost_to_plate")),
        **{f"pose{i}": (f, act("ghost_pose", np.eye(4))) for i, f in enumerate(h.pose)},
        "pick": (h.pick, act("pick_start")),
        "snap": (h.snap, act("snap")),
        "clear": (h.clear, act("pick_clear")),
        "workpiece": (h.workpiece, act("workpiece_show", True)),
        "align": (h.align, act("align", 0)),
        "load": (h.load, act("load", ("target.json", b"{}"))),
        "save": (h.save, Command(K.DOWNLOAD, "target")),
        "record": (h.record, act("record")),
    }


def put_in_state(lab: Lab, fitted: dict, phase: Phase, model: str, target: str) -> None:
    """Set the lab's state directly (no command runs): the phase, what data and model it has,
    its target and whether it was set by hand (and what the check found)."""
    st, tools = lab.state, lab.target_tools
    st.phase = phase
    st.trials = fitted["trials"] if model != "none" else None
    st.model = fitted["model"] if model in ("this rig", "another rig") else None
    st.data_source = "other.json" if model == "another rig" else "simulated"
    lab.transfer.mismatch = MISMATCH if model == "another rig" else ""
    tools.forget()
    tools.T_ghost = None
    tools.picks[:] = np.nan
    tools.refused = ""
    st.log = ServoLog()
    st.targets = st.goal_q = st.start_q = None
    if target != "none":
        st.targets = fitted["targets"].copy()
        st.start_q = st.q.copy()
        st.log = fitted["log"]
    if target.startswith("hand"):
        tools.source = "the ghost plate"
        tools.T_ghost = tools.plate_pose(st.q)
        tools.picks[:] = fitted["targets"]
        level = target.split(": ")[1]
        tools.verdict = Verdict(level, [] if level in ("green", "checking") else ["marker 2 is outside the left image"])


def outcome(lab: Lab, cmd: Command, done: list) -> tuple[str, str]:
    """("carried out" | "refused" | "quiet", message) of the handler for ``cmd`` in the current
    state; ``lab.carry_out`` (the command's work) only notes the commands in ``done``."""
    done.clear()
    try:
        lab.handle(cmd)
    except ValueError as e:
        assert not done
        return "refused", str(e)
    return ("carried out" if done else "quiet"), ""


def test_the_handler_refuses_exactly_when_the_gui_disables_with_the_same_message(lab: Lab, monkeypatch):
    from app.gui import LabGui
    from app.lab.transfer import Transfers
    from app.scene import LabScene

    st = lab.state
    log = ServoLog()
    for k in range(3):
        log.error_px.append(10.0 - k)
        log.cond.append(5.0)
        log.q.append(st.q.copy())
        log.qdot.append(np.zeros(lab.n_joints))
        log.reason.append("servoing")
        log.detections.append(st.targets.copy())
    fitted = {"trials": st.trials, "model": st.model, "targets": st.targets.copy(), "log": log}
    uploading = {"now": False}
    monkeypatch.setattr(Transfers, "uploading", property(lambda self: uploading["now"]))
    done: list = []
    monkeypatch.setattr(lab, "carry_out", done.append)
    server = viser.ViserServer(port=0, verbose=False)
    try:
        gui = LabGui(server, lab, LabScene(server, lab))
        controls = {**main_controls(gui, lab), **hand_controls(gui, lab)}
        seen = {"refused": 0, "quiet": 0, "carried out": 0}
        for phase, model, target, up in itertools.product(Phase, MODELS, TARGETS, (False, True)):
            put_in_state(lab, fitted, phase, model, target)
            uploading["now"] = up
            gui.update_controls()
            state = f"{phase.value}, model {model}, target {target}, uploading {up}"
            for name, (widget, cmd) in controls.items():
                what, message = outcome(lab, cmd, done)
                seen[what] += 1
                where = f"{name} in state ({state}): handler {what} {message!r}, GUI hint {widget.hint!r}"
                assert widget.disabled == (what != "carried out"), where
                if what == "refused":
                    assert widget.hint == f"Disabled: {message}", where
                elif what == "quiet":
                    assert (widget.hint or "").startswith("Disabled: "), where
                else:
                    assert not (widget.hint or "").startswith("Disabled"), where
        # Every kind of answer occurred (the states reach each of them).
        assert min(seen.values()) > 0, seen
    finally:
        server.stop()
        put_in_state(lab, fitted, Phase.CONVERGED, "this rig", "random")
        for name in ("render_budget_s", "render_background_scale"):  # set by the GUI: back to the class's
            lab.__dict__.pop(name, None)


def test_a_refused_drag_of_the_ghost_is_quiet_and_puts_the_gizmo_back(lab: Lab):
    """The gizmo sends many poses while dragged: while the servo runs they are refused without
    an error, the reason shown in the panel and the gizmo sent back (its pose version bumped)."""
    st, tools = lab.state, lab.target_tools
    phase = st.phase
    try:
        st.phase = Phase.SERVOING
        version = tools.pose_version
        lab.handle(Command(K.TARGET_TOOL, TargetAction("ghost_drag", tools.plate_pose(st.q))))
        assert tools.pose_version == version + 1
        assert tools.refused == "cannot change the target while the servo is running (Stop servo first)"
    finally:
        st.phase = phase


def test_the_table_is_the_handlers_words(lab: Lab):
    """The handler's refusals are the table's messages (the ones the GUI shows)."""
    from app.lab.preconditions import why_not

    st = lab.state
    phase = st.phase
    try:
        st.phase = Phase.TRIALS
        for kind in (K.PLAN_TRIALS, K.FIT, K.RANDOM_TARGET, K.BACK_TO_START):
            with pytest.raises(ValueError) as e:
                lab.handle(Command(kind))
            assert str(e.value) == why_not(lab, kind) and "while trial motions are running" in str(e.value)
        assert why_not(lab, K.PLAN_TRIALS) == "cannot plan trial motions while trial motions are running"
    finally:
        st.phase = phase
    assert json.loads(lab.report_json())["servo"]["iterations"] == st.log.iterations


def test_the_cameras_in_the_robots_frame_download_after_the_metric_upgrade():
    """The four camera downloads (tf, URDF, OpenCV, ROS: what `projkin export` writes) are
    disabled, with the table's reason, until the metric upgrade placed the cameras with the arm's
    URDF; then each is a file its owner reads, with both cameras near the simulator's."""
    import io
    import time
    import zipfile

    import cv2
    from helpers.lab import fitted_lab

    from app.lab.preconditions import disabled_reasons

    labels = {k: f"Download cameras ({w})" for k, w in
              {"cameras_tf": "tf JSON", "cameras_urdf": "URDF", "cameras_opencv": "OpenCV YAML",
               "cameras_ros": "ROS YAML"}.items()}
    lab = fitted_lab()
    try:
        why = disabled_reasons(lab)
        assert all("press Metric upgrade first" in why[label] for label in labels.values()), why
        lab.push(CommandKind.DOWNLOAD, "cameras_tf")
        lab.tick()
        assert not lab.transfer.pop_downloads() and "press Metric upgrade first" in lab.state.status
        lab.push(CommandKind.METRIC)
        t0 = time.monotonic()
        while lab.fitter.robot_frame is None and time.monotonic() - t0 < 120:
            lab.tick()
            time.sleep(0.05)
        assert lab.fitter.robot_frame is not None, lab.state.status
        md = lab.state.metric_md
        assert "Cameras in the robot's frame" in md
        # The report's rows: | camera | centre | ± mm | ± ° | error mm | error ° | (against the simulator)
        section = md[md.index("Cameras in the robot's frame") :].splitlines()
        rows = [line.split("|")[1:-1] for line in section if line.startswith(("| left ", "| right "))]
        assert len(rows) == 2 and all(float(r[4]) < 20.0 and float(r[5]) < 1.0 for r in rows), rows
        why = disabled_reasons(lab)
        assert not any(why[label] for label in labels.values()), why
        for kind in labels:
            lab.push(CommandKind.DOWNLOAD, kind)
            lab.tick()
        files = {name: content for _, name, content in lab.transfer.pop_downloads()}
        assert set(files) == {"cameras_tf.json", "cameras.urdf", "cameras_opencv.zip", "cameras_ros.zip"}
        tf = json.loads(files["cameras_tf.json"])
        assert [f["child"] for f in tf] == ["left_optical_frame", "right_optical_frame"]
        assert "<robot" in files["cameras.urdf"].decode() and "left_optical_joint" in files["cameras.urdf"].decode()
        with zipfile.ZipFile(io.BytesIO(files["cameras_opencv.zip"])) as z:
            assert sorted(z.namelist()) == ["left.yaml", "right.yaml"]
            text = z.read("left.yaml").decode()
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
        K = fs.getNode("camera_matrix").mat()
        assert K.shape == (3, 3) and K[0, 0] > 100 and fs.getNode("distortion_coefficients").mat().size == 5
        with zipfile.ZipFile(io.BytesIO(files["cameras_ros.zip"])) as z:
            assert "plumb_bob" in z.read("right.yaml").decode()
    finally:
        lab.close()
