"""One table of preconditions for every command of the lab.

The command handler (:meth:`app.lab.Lab.handle`) refuses a command exactly when a rule of its
row fails, with that rule's message; the GUI disables the command's control with the same
message as its reason (``LabGui.disabled_reasons``, the hand-target panel, the upload widget).
So the two cannot disagree: a control that is enabled is a command the handler carries out, and
a refusal says what the disabled control says.

Each rule is a named check ``rule(lab, row, wait) -> str``: "" when it holds, else the message
(``row`` gives the words: "cannot <verb> while …"). ``wait`` is the handler's: before a hand-set
target is judged, its check is waited for (the GUI never waits: it shows "being checked").

| Row (control)                      | Rules, in order (the first failing one is the message)        |
|------------------------------------|---------------------------------------------------------------|
| Run / Plan trial motions, Upload   | NOT_BUSY                                                      |
| Fit model                          | NOT_BUSY, HAS_TRIALS                                          |
| Random target, Set target from goal| NOT_BUSY, MODEL_OF_RIG                                        |
| Start servo                        | NOT_SERVOING (quiet), NOT_BUSY, MODEL_OF_RIG, HAS_TARGET, HAND_TARGET_OK |
| Race all methods                   | NOT_BUSY, MODEL_OF_RIG, HAS_TARGET, HAND_TARGET_OK            |
| Stop servo                         | SERVOING (quiet)                                              |
| Back to start                      | NOT_BUSY, HAS_START                                           |
| Timeline                           | NOT_SERVOING, HAS_RUN                                         |
| Metric upgrade                     | MODEL_SETTLED, HAS_MODEL, METRIC_IDLE (quiet)                 |
| Bump a camera                      | NOT_BUSY, MODEL_OF_RIG                                        |
| Re-register cameras                | NOT_BUSY, MODEL_OF_RIG, TWO_VIEWS                             |
| Compare tracking (drifting camera) | NOT_BUSY, MODEL_OF_RIG, HAS_TARGET, HAND_TARGET_OK            |
| Downloads: model, trials, log, target | HAS_MODEL, HAS_TRIALS, HAS_LOG, HAS_TARGET                 |
| Downloads: the cameras (tf, URDF, OpenCV, ROS) | HAS_ROBOT_FRAME                                   |
| Reset, Download report             | –                                                             |
| Hand targets that set the target   | NOT_BUSY, MODEL_OF_RIG (the gizmo's drag: quiet); snap also HAS_PICK_PAIRS |
| Ghost plate (checkbox)             | MODEL_OF_RIG, NEW_GHOST_NOT_BUSY                              |
| Workpiece, Clear picks, a pick     | –                                                             |

Every state the busy rules guard against is one whose work a command would break: a target,
servo run or "Back to start" during a fit sets the phase to *fitted*, and the running fit's
result would never be taken (the loop polls a fit only in phase *fitting*).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from app.lab_state import Command, CommandKind, Phase
from projkin import io as pio

if TYPE_CHECKING:
    from app.lab.engine import Lab

#: A row's key: the command kind, or (kind, what) for downloads and hand-target actions.
Key = CommandKind | tuple[CommandKind, str]

_BUSY = {
    Phase.TRIALS: "trial motions are running",
    Phase.FITTING: "the fit is running",
    Phase.SERVOING: "the servo is running (Stop servo first)",
}
_UPLOADING = "an uploaded file is being read"


@dataclass(frozen=True)
class Row:
    """The preconditions of one command.

    Attributes:
        label: the command's control in the GUI (button labels are part of the lab's interface).
        verb: what the command does, in messages: "cannot <verb> while the fit is running".
        rules: checked in order; the first that fails refuses the command.
        quiet: the rules whose failure refuses without a word (a no-op: "Stop servo" when
            nothing runs, a second "Start servo" while it runs, a drag of the ghost's gizmo).
        on_quiet: called with the message when a quiet rule refuses (the gizmo is put back).
    """

    label: str
    verb: str
    rules: tuple[Rule, ...] = ()
    quiet: tuple[Rule, ...] = ()
    on_quiet: Callable[[Lab, str], None] | None = None


@dataclass(frozen=True)
class Rule:
    """A named precondition: ``holds`` says when it holds; ``check`` gives "" or the message."""

    name: str
    holds: str
    check: Callable[[Lab, Row, bool], str]

    def __call__(self, lab: Lab, row: Row, wait: bool = False) -> str:
        return self.check(lab, row, wait)

    def __repr__(self) -> str:
        return self.name


@dataclass(frozen=True)
class Refusal:
    """Why a command is refused: the message, and whether the refusal is a silent no-op."""

    message: str
    quiet: bool
    row: Row


def _while(row: Row, what: str) -> str:
    return f"cannot {row.verb} while {what}"


def _not_busy(lab: Lab, row: Row, wait: bool) -> str:
    if lab.uploading:
        return _while(row, _UPLOADING)
    what = _BUSY.get(lab.state.phase)
    return "" if what is None else _while(row, what)


def _model_settled(lab: Lab, row: Row, wait: bool) -> str:
    if lab.uploading:
        return _while(row, _UPLOADING)
    ph = lab.state.phase
    return _while(row, _BUSY[ph]) if ph in (Phase.TRIALS, Phase.FITTING) else ""


def _not_servoing(lab: Lab, row: Row, wait: bool) -> str:
    return _while(row, _BUSY[Phase.SERVOING]) if lab.state.phase == Phase.SERVOING else ""


def _servoing(lab: Lab, row: Row, wait: bool) -> str:
    return "" if lab.state.phase == Phase.SERVOING else "the servo is not running"


def _has_trials(lab: Lab, row: Row, wait: bool) -> str:
    return "" if lab.state.trials is not None else "no trial data: press Run trial motions (or upload a trials file)"


def _has_model(lab: Lab, row: Row, wait: bool) -> str:
    return "" if lab.state.model is not None else "no model yet: press Fit model first"


def _model_of_rig(lab: Lab, row: Row, wait: bool) -> str:
    if lab.state.model is None:
        return "no model: press Fit model first"
    return "" if lab.on_this_rig else lab.upload_mismatch


def _has_target(lab: Lab, row: Row, wait: bool) -> str:
    return "" if lab.state.targets is not None else "no target: press Random target (or set a goal configuration)"


def _hand_target_ok(lab: Lab, row: Row, wait: bool) -> str:
    why = lab.target_tools.refusal(wait=wait)
    return f"{row.label} refused: {why}" if why else ""


def _has_start(lab: Lab, row: Row, wait: bool) -> str:
    return (
        "" if lab.state.start_q is not None else "no servo run yet: Back to start returns to where the last run started"
    )


def _has_run(lab: Lab, row: Row, wait: bool) -> str:
    return "" if lab.state.log.iterations > 1 else "no servo run to replay yet"


def _has_log(lab: Lab, row: Row, wait: bool) -> str:
    return "" if lab.state.log.iterations else "no servo log yet: press Start servo first"


def _has_robot_frame(lab: Lab, row: Row, wait: bool) -> str:
    if lab.fitter.robot_frame is not None:
        return ""
    return "no cameras in the robot's frame yet: press Metric upgrade first (the arm's URDF places them)"


def _two_views(lab: Lab, row: Row, wait: bool) -> str:
    n = lab.bumps.n_configurations
    if n >= 2:
        return ""
    since = f"since camera {lab.bumps.moved} was bumped" if lab.bumps.moved else "yet"
    return (
        f"the cameras have seen the arm at {n} configuration{'s' if n != 1 else ''} {since}: a resection "
        "needs two or more (set a target: the cameras see the arm at the goal)"
    )


def _metric_idle(lab: Lab, row: Row, wait: bool) -> str:
    return "the metric upgrade is running" if lab.fitter.metric_running else ""


def _new_ghost_not_busy(lab: Lab, row: Row, wait: bool) -> str:
    return "" if lab.target_tools.T_ghost is not None else _not_busy(lab, row, wait)


def _has_pick_pairs(lab: Lab, row: Row, wait: bool) -> str:
    n = int(np.isfinite(lab.target_tools.picks).all(-1).all(0).sum())
    return "" if n >= pio.MIN_MARKERS else (f"snap: pick at least {pio.MIN_MARKERS} markers in both images (now {n})")


NOT_BUSY = Rule("NOT_BUSY", "the phase is not trials, fitting or servoing and no upload is being read", _not_busy)
MODEL_SETTLED = Rule("MODEL_SETTLED", "no trial motions, fit or upload is replacing the model", _model_settled)
NOT_SERVOING = Rule("NOT_SERVOING", "the servo does not run", _not_servoing)
SERVOING = Rule("SERVOING", "the servo runs", _servoing)
HAS_TRIALS = Rule("HAS_TRIALS", "trial data exist (recorded or uploaded)", _has_trials)
HAS_MODEL = Rule("HAS_MODEL", "a model exists", _has_model)
MODEL_OF_RIG = Rule("MODEL_OF_RIG", "a model of this rig exists (not of another rig's upload)", _model_of_rig)
HAS_TARGET = Rule("HAS_TARGET", "a target is set", _has_target)
HAND_TARGET_OK = Rule(
    "HAND_TARGET_OK",
    "a hand-set target's check is done and found it reachable (the handler waits for the check first)",
    _hand_target_ok,
)
HAS_START = Rule("HAS_START", "a servo run has a start", _has_start)
HAS_RUN = Rule("HAS_RUN", "the servo log has two periods or more (a timeline to drag)", _has_run)
HAS_LOG = Rule("HAS_LOG", "the servo log has a period", _has_log)
HAS_ROBOT_FRAME = Rule(
    "HAS_ROBOT_FRAME", "the metric upgrade placed the cameras in the robot's frame (metres)", _has_robot_frame
)
TWO_VIEWS = Rule("TWO_VIEWS", "the cameras saw the arm at two configurations or more since the last bump", _two_views)
METRIC_IDLE = Rule("METRIC_IDLE", "no metric upgrade is running", _metric_idle)
NEW_GHOST_NOT_BUSY = Rule(
    "NEW_GHOST_NOT_BUSY", "a ghost plate exists, or one can be made: NOT_BUSY", _new_ghost_not_busy
)
HAS_PICK_PAIRS = Rule(
    "HAS_PICK_PAIRS", f"at least {pio.MIN_MARKERS} markers are picked in both images", _has_pick_pairs
)

RULES = (
    NOT_BUSY,
    MODEL_SETTLED,
    NOT_SERVOING,
    SERVOING,
    HAS_TRIALS,
    HAS_MODEL,
    MODEL_OF_RIG,
    HAS_TARGET,
    HAND_TARGET_OK,
    HAS_START,
    HAS_RUN,
    HAS_LOG,
    HAS_ROBOT_FRAME,
    TWO_VIEWS,
    METRIC_IDLE,
    NEW_GHOST_NOT_BUSY,
    HAS_PICK_PAIRS,
)


def _refuse_drag(lab: Lab, why: str) -> None:
    lab.target_tools.refuse_quietly(why)


_K = CommandKind
_TT = CommandKind.TARGET_TOOL
_DL = CommandKind.DOWNLOAD
_SET_TARGET = (NOT_BUSY, MODEL_OF_RIG)
_TO_TARGET = (NOT_BUSY, MODEL_OF_RIG, HAS_TARGET, HAND_TARGET_OK)

#: The preconditions of every command.
PRECONDITIONS: dict[Key, Row] = {
    _K.RESET: Row("Reset", "reset"),
    _K.RUN_TRIALS: Row("Run trial motions", "run trial motions", (NOT_BUSY,)),
    _K.PLAN_TRIALS: Row("Plan trial motions", "plan trial motions", (NOT_BUSY,)),
    _K.LOAD_TRIALS: Row("Upload trials (projkin-trials/1)", "load trial data", (NOT_BUSY,)),
    _K.FIT: Row("Fit model", "fit", (NOT_BUSY, HAS_TRIALS)),
    _K.RANDOM_TARGET: Row("Random target", "set a target", _SET_TARGET),
    _K.TARGET_FROM_GOAL: Row("Set target from goal", "set a target", _SET_TARGET),
    _K.START_SERVO: Row("Start servo", "start the servo", (NOT_SERVOING,) + _TO_TARGET, quiet=(NOT_SERVOING,)),
    _K.STOP_SERVO: Row("Stop servo", "stop the servo", (SERVOING,), quiet=(SERVOING,)),
    _K.RACE: Row("Race all methods", "start a race", _TO_TARGET),
    _K.BACK_TO_START: Row("Back to start", "go back to the start", (NOT_BUSY, HAS_START)),
    _K.SCRUB: Row("Timeline", "replay a run", (NOT_SERVOING, HAS_RUN)),
    _K.METRIC: Row(
        "Metric upgrade", "run the metric upgrade", (MODEL_SETTLED, HAS_MODEL, METRIC_IDLE), quiet=(METRIC_IDLE,)
    ),
    _K.BUMP_CAMERA: Row("Bump a camera", "bump a camera", (NOT_BUSY, MODEL_OF_RIG)),
    _K.REREGISTER: Row("Re-register cameras", "re-register the cameras", (NOT_BUSY, MODEL_OF_RIG, TWO_VIEWS)),
    _K.COMPARE_TRACKING: Row("Compare tracking (drifting camera)", "compare tracking", _TO_TARGET),
    _DL: Row("Download", "download"),  # an unknown download: its handler says so
    (_DL, "model"): Row("Download model (JSON)", "download the model", (HAS_MODEL,)),
    (_DL, "trials"): Row("Download trials (JSON)", "download the trials", (HAS_TRIALS,)),
    (_DL, "log"): Row("Download servo log (CSV)", "download the servo log", (HAS_LOG,)),
    (_DL, "report"): Row("Download report (JSON)", "download the report"),
    (_DL, "cameras_tf"): Row("Download cameras (tf JSON)", "download the cameras", (HAS_ROBOT_FRAME,)),
    (_DL, "cameras_urdf"): Row("Download cameras (URDF)", "download the cameras", (HAS_ROBOT_FRAME,)),
    (_DL, "cameras_opencv"): Row("Download cameras (OpenCV YAML)", "download the cameras", (HAS_ROBOT_FRAME,)),
    (_DL, "cameras_ros"): Row("Download cameras (ROS YAML)", "download the cameras", (HAS_ROBOT_FRAME,)),
    (_DL, "target"): Row("Save target (JSON)", "save the target", (HAS_TARGET,)),
    _TT: Row("Set the target by hand", "use the target tools"),  # an unknown action: its handler says so
    (_TT, "ghost_show"): Row("Ghost plate", "show the ghost plate", (MODEL_OF_RIG, NEW_GHOST_NOT_BUSY)),
    (_TT, "ghost_to_plate"): Row("Ghost to the plate", "change the target", _SET_TARGET),
    (_TT, "ghost_pose"): Row("Ghost pose", "change the target", _SET_TARGET),
    (_TT, "ghost_drag"): Row(
        "Ghost plate's gizmo", "change the target", _SET_TARGET, quiet=_SET_TARGET, on_quiet=_refuse_drag
    ),
    (_TT, "pick_start"): Row("Pick target points", "change the target", _SET_TARGET),
    (_TT, "pick"): Row("A pick on a frustum's image", "pick a target point"),  # the picking's own state
    (_TT, "pick_clear"): Row("Clear picks", "clear the picks"),
    (_TT, "snap"): Row("Snap picked points", "change the target", _SET_TARGET + (HAS_PICK_PAIRS,)),
    (_TT, "workpiece_show"): Row("Workpiece", "show the workpiece"),
    (_TT, "align"): Row("Align the tool with the mark", "change the target", _SET_TARGET),
    (_TT, "load"): Row("Load target (JSON)", "change the target", _SET_TARGET),
    (_TT, "record"): Row("Record target", "change the target", _SET_TARGET),
}

#: The GUI's controls outside the hand-target panel: label -> row key.
LABELS: dict[str, Key] = {
    row.label: key
    for key, row in PRECONDITIONS.items()
    if key not in (_TT, _DL, (_DL, "target")) and not (isinstance(key, tuple) and key[0] == _TT)
}
#: The hand-target panel's actions: action -> row key.
HAND_ACTIONS: dict[str, Key] = {key[1]: key for key in PRECONDITIONS if isinstance(key, tuple) and key[0] == _TT}


def key_of(cmd: Command) -> Key:
    """The row of a command: its kind, or (kind, what) for a download or a hand-target action."""
    what = getattr(cmd.payload, "kind", None) if cmd.kind == _TT else cmd.payload if cmd.kind == _DL else None
    if isinstance(what, str) and (cmd.kind, what) in PRECONDITIONS:
        return cmd.kind, what
    return cmd.kind


def refusal(lab: Lab, key: Key, *, wait: bool = False) -> Refusal | None:
    """The first failing rule of ``key``'s row as a :class:`Refusal`, or None (all hold)."""
    row = PRECONDITIONS[key]
    for rule in row.rules:
        why = rule(lab, row, wait)
        if why:
            return Refusal(why, rule in row.quiet, row)
    return None


def why_not(lab: Lab, key: Key) -> str:
    """Why the command of ``key`` is refused now ("" when it is not): a disabled control's reason."""
    r = refusal(lab, key)
    return "" if r is None else r.message


def require(lab: Lab, key: Key) -> None:
    """Raise ValueError with the reason unless the command of ``key`` may run now."""
    why = why_not(lab, key)
    if why:
        raise ValueError(why)


def disabled_reasons(lab: Lab) -> dict[str, str]:
    """Why each of the GUI's controls (:data:`LABELS`) is disabled ("" for an enabled one)."""
    return {label: why_not(lab, key) for label, key in LABELS.items()}
