"""Targets set by hand, the way users set them: a ghost plate posed in the 3-D view, points
picked in the two images, a workpiece's alignment poses (the paper's Fig 3 task), target files,
and the current images recorded as the target (teach by showing).

Every hand-set target goes through one check, ``projkin.targets.check_target`` (the model's
image-space IK, docs/method.md §4–5: the best configuration's error in px, the joint limits,
every point inside both images), before Start servo may use it. The verdict is a colour:
green (reachable), amber (seen by both cameras and nearly reached: within a few pixels or only
outside the joint limits), red (not reachable, or a marker outside an image).

No viser here: ``app.ghost`` draws the ghost and the workpiece, ``app.targets_gui`` holds the
widgets; both only queue :class:`TargetAction` commands, which the loop carries out here once
their preconditions hold (``app.lab.preconditions``: a model of this rig, nothing running, for
every action that sets the target; the panel's widgets are disabled by the same rules).
"""

from __future__ import annotations

import concurrent.futures
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from app.lab import preconditions
from app.lab.transfer import check_upload_size
from app.lab_state import CommandKind, Phase, ServoLog
from projkin import io as pio
from projkin.control.config import ServoConfig
from projkin.control.targets import TargetCheck, check_target, parse_target, snap_target, target_to_json

if TYPE_CHECKING:
    from app.lab.engine import Lab

#: An unreachable target is still "amber" (nearly) when its best IK error is below this many
#: times the check's acceptance (a few pixels): a small nudge of the ghost reaches it.
AMBER_FACTOR = 5.0
#: A hand-set target (a workpiece alignment above all) is about where the tool ends up: its servo
#: settles longer than the library's default (settle_px 0.03, 20 periods), until the pose's
#: predicted noise is 0.015 px RMS, or for 60 periods (6 s at 10 Hz; about 35 at σ = 0.1 px).
HAND_SETTLE: dict[str, Any] = {"settle_px": 0.015, "settle_periods": 60}
#: Checks of all labs run here, off the loop: a multistart IK of an unreachable target takes
#: about half a second, far too long for a loop that serves every browser.
_CHECKS = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="target-check")

ACTIONS = (
    "ghost_show",
    "ghost_pose",
    "ghost_drag",
    "ghost_to_plate",
    "pick_start",
    "pick",
    "pick_clear",
    "snap",
    "workpiece_show",
    "align",
    "load",
    "record",
)


@dataclass
class TargetAction:
    """A hand-target command (payload of ``CommandKind.TARGET_TOOL``).

    Attributes:
        kind: one of :data:`ACTIONS`.
        value: ``ghost_show``/``workpiece_show``: bool; ``ghost_pose`` (typed, or set by a
            script: the gizmo follows) and ``ghost_drag`` (from the gizmo): (4, 4) world pose of
            the ghost plate; ``pick``: (camera 0/1, (u, v) pixels); ``align``: the workpiece
            mark's index; ``load``: (file name, bytes); the others: None.
    """

    kind: str
    value: Any = None


@dataclass
class Verdict:
    """Whether a hand-set target can be servoed to.

    Attributes:
        level: "green" (reachable), "amber" (nearly), "red" (not), "checking".
        reasons: why not, in words (empty when reachable).
        check: the ``check_target`` answer (None when fewer than 3 markers could be checked).
    """

    level: str
    reasons: list[str] = field(default_factory=list)
    check: TargetCheck | None = None

    @property
    def reachable(self) -> bool:
        return self.level == "green"

    def summary(self) -> str:
        if self.level == "checking":
            return "checking the target…"
        err = "" if self.check is None else f"best IK error {self.check.error_px:.2f} px"
        if self.reachable:
            return f"reachable ({err}, within the joint limits, every marker inside both images)"
        word = "nearly reachable" if self.level == "amber" else "not reachable"
        return f"{word}: " + "; ".join(self.reasons)


@dataclass
class Workpiece:
    """A workpiece in the scene with marked alignment poses for the tool (the marker plate).

    Attributes:
        T_world_workpiece: (4, 4) its pose (the top face's centre, z up).
        size: (3,) box dimensions, metres (the box hangs below the top face).
        marks: names of the alignment poses.
        T_workpiece_plate: (K, 4, 4) the plate's pose aligned with each mark.
    """

    T_world_workpiece: np.ndarray
    size: np.ndarray
    marks: list[str]
    T_workpiece_plate: np.ndarray

    def plate_pose(self, k: int) -> np.ndarray:
        """(4, 4) world pose of the plate aligned with mark k."""
        if not 0 <= int(k) < len(self.marks):
            raise ValueError(f"workpiece: mark {k} is not one of 0..{len(self.marks) - 1}")
        return self.T_world_workpiece @ self.T_workpiece_plate[int(k)]


def judge(
    model, targets: np.ndarray, *, outside: np.ndarray | None = None, q_start=None, q_lower=None, q_upper=None
) -> Verdict:
    """The verdict on image targets (2, M, 2): ``check_target`` on the markers with a target in
    both images, plus every marker that ``outside (2, M)`` says is outside an image."""
    reasons = []
    if outside is not None:
        for c, name in enumerate(("left", "right")):
            ms = np.flatnonzero(outside[c])
            if len(ms):
                which = f"marker {ms[0]} is" if len(ms) == 1 else f"markers {', '.join(map(str, ms))} are"
                reasons.append(f"{which} outside the {name} image")
    both = np.isfinite(targets).all(-1).all(0)
    if both.sum() < pio.MIN_MARKERS:
        return Verdict(
            "red",
            reasons + [f"only {int(both.sum())} markers have a target in both images, need at least {pio.MIN_MARKERS}"],
        )
    t = np.where(both[None, :, None], targets, np.nan)
    check = check_target(model, t[0], t[1], q_start=q_start, q_lower=q_lower, q_upper=q_upper)
    reasons += check.reasons
    if not reasons:
        return Verdict("green", [], check)
    near = check.error_px <= AMBER_FACTOR * check.accept_px
    amber = (outside is None or not outside.any()) and check.inside_images and near
    return Verdict("amber" if amber else "red", reasons, check)


class TargetTools:
    """The hand-target state of one lab and the actions on it (run by the loop)."""

    def __init__(self, lab: Lab) -> None:
        self.lab = lab
        self.source = ""  # what set the current target, in words ("" = Random target / goal)
        self.verdict: Verdict | None = None
        self.ghost_visible = False
        self.T_ghost: np.ndarray | None = None  # (4, 4) world pose of the ghost plate
        self.ghost_outside: np.ndarray | None = None  # (2, M) marker outside an image
        self.pose_version = 0  # bumped when the ghost moves other than by its gizmo
        self.picks = np.full((2, lab.scene.n_markers, 2), np.nan)  # hand-picked points
        self.pick_camera: int | None = None  # 0 left, 1 right, None = not picking
        self.pick_next = 0  # the marker the next pick is for
        self.moved_px: np.ndarray | None = None  # (2, M) how far the snap moved each pick
        self.workpiece: Workpiece | None = None
        self.workpiece_visible = False
        self.mark: int | None = None  # index of the workpiece mark last aligned to
        self.refused = ""  # the last refused action, in words
        self._future: concurrent.futures.Future | None = None
        self._future_key: bytes | None = None
        self._wanted: bytes | None = None  # the targets waiting for a check

    # --- What the lab asks ---------------------------------------------------------------------

    def forget(self) -> None:
        """A target was set another way (Random target, goal configuration): no verdict."""
        self.source = ""
        self.verdict = None
        self._wanted = None
        self.moved_px = None

    def servo_config(self, cfg: ServoConfig) -> ServoConfig:
        """The servo settings for the current target: the longer settle for a hand-set one."""
        return replace(cfg, **HAND_SETTLE) if self.source else cfg

    def refusal(self, wait: bool = False) -> str:
        """Why the servo must not go to the current target ("" when it may: none set by hand, or
        found reachable). ``wait``: for the check of the current target first, up to 10 s (the
        command handler's; Start servo needs the verdict, the GUI says it is being checked)."""
        if not self.source:
            return ""
        if wait:
            self.finish(timeout=10.0)
        v = self.verdict
        if v is None or v.level == "checking":
            return f"the target ({self.source}) is still being checked: wait for its verdict"
        if v.reachable:
            return ""
        return f"the target ({self.source}) is {v.summary()}"

    def refuse_quietly(self, why: str) -> None:
        """A gizmo drag refused (a drag sends many poses): say why, and put the gizmo back."""
        self.refused = why
        self.pose_version += 1
        self.lab.changed()

    def ghost_markers_world(self, T_world_plate: np.ndarray | None = None) -> np.ndarray:
        """(M, 3) where the markers are when the plate stands at ``T_world_plate`` (default the
        ghost's pose)."""
        plate = self.lab.scene.plate
        T = self.T_ghost if T_world_plate is None else np.asarray(T_world_plate, float)
        return plate.points_world(T @ np.linalg.inv(plate.T_flange_plate))

    def plate_pose(self, q: np.ndarray) -> np.ndarray:
        """(4, 4) world pose of the (real) plate at configuration q."""
        return self.lab.robot.T_world_flange(q) @ self.lab.scene.plate.T_flange_plate

    # --- Actions -------------------------------------------------------------------------------

    def handle(self, action: TargetAction) -> None:
        """Carry out an action, its preconditions checked (``Lab.handle``)."""
        if not isinstance(action, TargetAction) or action.kind not in ACTIONS:
            raise ValueError(f"target tool: unknown action {action!r}")
        getattr(self, "_" + action.kind)(action.value)
        self.lab.changed()

    def _ghost_show(self, show) -> None:
        show = bool(show)
        if show and self.T_ghost is None:
            self._ghost_to_plate(None)
        self.ghost_visible = show

    def _ghost_to_plate(self, _value) -> None:
        self.pose_version += 1
        self._set_ghost(self.plate_pose(self.lab.state.q), "the ghost plate")

    def _ghost_pose(self, T) -> None:
        self.pose_version += 1  # not from the gizmo: the gizmo goes there too
        self._ghost_drag(T)

    def _ghost_drag(self, T) -> None:
        T = np.asarray(T, float)
        if T.shape != (4, 4) or not np.isfinite(T).all() or np.abs(T[:3, 3]).max() > 100.0:
            raise ValueError("ghost plate: expected a finite 4×4 pose within 100 m of the origin")
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("ghost plate: the pose's rotation is not a rotation")
        self._set_ghost(T, "the ghost plate")

    def _set_ghost(self, T: np.ndarray, source: str) -> None:
        self.T_ghost = np.array(T, float)
        self.ghost_visible = True
        uv = self.lab.scene.rig.project(self.ghost_markers_world())  # NaN: outside, or behind
        self.ghost_outside = ~np.isfinite(uv).all(-1)
        self._set_targets(uv, source)

    def _set_targets(self, targets: np.ndarray, source: str) -> None:
        st = self.lab.state
        st.targets = np.array(targets, float)
        st.goal_q = None
        st.log = ServoLog()
        st.race = {}
        st.tracking = {}
        st.view_index = None
        st.phase = Phase.FITTED
        self.source = source
        self.refused = ""
        if not source.startswith("the ghost") and not source.startswith("workpiece"):
            self.ghost_outside = None
        if source != "picked points":
            self.moved_px = None
        self.verdict = Verdict("checking")
        self._wanted = st.targets.tobytes()
        st.status = f"Target set from {source}: checking whether the arm can reach it…"
        self.poll()

    def _pick_start(self, _value) -> None:
        self.picks[:] = np.nan
        self.pick_camera, self.pick_next = 0, 0
        self.moved_px = None
        self.lab.state.status = (
            "Picking a target: click marker 0's target in the left camera's image (its frustum in the 3-D view)"
        )

    def _pick_clear(self, _value) -> None:
        self.picks[:] = np.nan
        self.pick_camera, self.pick_next = None, 0
        self.moved_px = None

    def _pick(self, value) -> None:
        cam, uv = value
        uv = np.asarray(uv, float)
        if self.pick_camera is None:
            raise ValueError("press Pick target points first")
        if int(cam) not in (0, 1) or uv.shape != (2,) or not np.isfinite(uv).all():
            raise ValueError(f"pick: expected a camera 0/1 and a finite pixel, got {value!r}")
        names = ("left", "right")
        if int(cam) != self.pick_camera:
            self.refused = f"pick in the {names[self.pick_camera]} image now (marker {self.pick_next})"
            return
        W, H = self.lab.image_size
        if not (-0.5 <= uv[0] <= W - 0.5 and -0.5 <= uv[1] <= H - 0.5):
            self.refused = f"({uv[0]:.0f}, {uv[1]:.0f}) is outside the {names[cam]} image"
            return
        M = self.picks.shape[1]
        self.picks[cam, self.pick_next] = uv
        self.pick_next += 1
        self.refused = ""
        if self.pick_next < M:
            self.lab.state.status = f"Picking a target: marker {self.pick_next} in the {names[cam]} image" + (
                " (on its orange epipolar line)" if cam == 1 else ""
            )
            return
        if cam == 0:
            self.pick_camera, self.pick_next = 1, 0
            self.lab.state.status = (
                "Picking a target: now marker 0 in the right image, on the orange epipolar line of its left point"
            )
            return
        self._snap(None)

    def _snap(self, _value) -> None:
        lab = self.lab
        preconditions.require(lab, (CommandKind.TARGET_TOOL, "snap"))  # also after the last pick
        both = np.isfinite(self.picks).all(-1).all(0)
        picks = np.where(both[None, :, None], self.picks, np.nan)
        snapped = snap_target(
            lab.state.model,
            picks[0],
            picks[1],
            q_start=lab.state.q,
            q_lower=lab.robot.q_lower,
            q_upper=lab.robot.q_upper,
        )
        self.pick_camera = None
        self._set_targets(np.stack([snapped.left, snapped.right]), "picked points")
        # Every point picked, also one whose partner was not: how far the snap put it.
        self.moved_px = np.linalg.norm(self.lab.state.targets - self.picks, axis=-1)
        moved = self.moved_px[np.isfinite(self.moved_px)]
        self.lab.state.status = (
            f"Picked points snapped to the nearest consistent stereo target "
            f"(moved {moved.mean():.1f} px on average, at most {moved.max():.1f} px): "
            "checking…"
        )

    def _workpiece_show(self, show) -> None:
        show = bool(show)
        if show and self.workpiece is None:
            self.workpiece = make_workpiece(self.lab, np.random.default_rng([self.lab.state.settings.seed, 16]))
        self.workpiece_visible = show

    def _align(self, k) -> None:
        if self.workpiece is None:
            self._workpiece_show(True)
        self.workpiece_visible = True
        assert self.workpiece is not None  # made by _workpiece_show
        T = self.workpiece.plate_pose(int(k))
        self.mark = int(k)
        self.pose_version += 1
        self._set_ghost(T, f"workpiece mark {self.workpiece.marks[int(k)]}")

    def _load(self, value) -> None:
        name, content = value
        check_upload_size(name, len(content))
        obj = pio.parse_json_bytes(content, name, "target")
        left, right = parse_target(obj, name, self.lab.scene.n_markers)
        self._set_targets(np.stack([left, right]), name)

    def _record(self, _value) -> None:
        frame = self.lab.state.frame
        assert frame is not None  # the arm's images, captured since the reset
        det = frame.detections
        both = np.isfinite(det).all(-1).all(0)
        if both.sum() < pio.MIN_MARKERS:
            raise ValueError(f"record: only {int(both.sum())} markers are seen in both images now")
        self._set_targets(det, "the current images (recorded)")

    def target_json(self) -> bytes:
        """The current target as a target file (``projkin servo --target``)."""
        t = self.lab.state.targets
        if t is None:
            raise ValueError("no target to save: set one first")
        return (pio.dumps(target_to_json(t[0], t[1])) + "\n").encode()

    # --- The check, off the loop -----------------------------------------------------------

    @property
    def busy(self) -> bool:
        """A check is running or waiting: the loop must keep polling."""
        return self._future is not None or self._wanted is not None

    def poll(self) -> None:
        """Take a finished check; start the next one when the target changed meanwhile."""
        fut = self._future
        if fut is not None and fut.done():
            self._future = None
            key = self._future_key
            try:
                verdict = fut.result()
            except Exception as e:  # a failed check must not take the lab down; say so
                verdict = Verdict("red", [f"the check failed: {e}"])
            st = self.lab.state
            if st.targets is not None and key == st.targets.tobytes() and self.source:
                self._accept(verdict)
        if self._future is None and self._wanted is not None:
            st = self.lab.state
            if st.targets is None or st.model is None or self._wanted != st.targets.tobytes():
                self._wanted = None
                return
            q0 = self.verdict.check.q if self.verdict is not None and self.verdict.check is not None else None
            q_start = st.q.copy() if q0 is None else q0
            self._future_key = self._wanted
            self._wanted = None
            outside = None if self.ghost_outside is None else self.ghost_outside.copy()
            self._future = _CHECKS.submit(
                judge,
                st.model,
                st.targets.copy(),
                outside=outside,
                q_start=q_start,
                q_lower=self.lab.robot.q_lower,
                q_upper=self.lab.robot.q_upper,
            )

    def finish(self, timeout: float = 10.0) -> None:
        """Wait for the check of the current target (Start servo needs the verdict)."""
        self.poll()
        if self._future is not None:
            concurrent.futures.wait([self._future], timeout=timeout)
            self.poll()

    def _accept(self, verdict: Verdict) -> None:
        """A check came back for the current target."""
        st = self.lab.state
        self.verdict = verdict
        if st.phase == Phase.FITTED and not st.log.iterations:
            if verdict.reachable:
                st.status = f"Target from {self.source}: {verdict.summary()}. Press Start servo"
            else:
                st.status = f"Target from {self.source}: {verdict.summary()}"
        self.lab.changed()


def make_workpiece(lab, rng: np.random.Generator, n_marks: int = 3, max_tries: int = 400) -> Workpiece:
    """A workpiece placed in the arm's working region, with ``n_marks`` alignment poses.

    The marks are poses the plate takes at configurations where every marker is well inside
    both images (``Lab.feasible``), as a work cell is laid out for its robot and cameras; the
    workpiece box stands below them. Whether the *model* can reach each is for the check.
    """
    r = lab.robot
    lo, hi = lab.target_region(0.5)
    qs: list[np.ndarray] = []
    for _ in range(max_tries):
        if not qs:
            q = rng.uniform(lo, hi)
        else:  # the other marks near the first: one workpiece, a few poses on it
            q = qs[0] + rng.uniform(-0.2, 0.2, size=r.n_joints)
        if lab.feasible(q):
            qs.append(q)
            if len(qs) == n_marks:
                break
    if len(qs) < n_marks:
        raise ValueError("found no place for a workpiece with every mark in view; try Reset")
    T_marks = np.stack([r.T_world_flange(q) @ lab.scene.plate.T_flange_plate for q in qs])
    centres = T_marks[:, :3, 3]
    size = np.r_[np.ptp(centres[:, :2], axis=0) + 0.15, 0.06]
    T_wp = np.eye(4)
    T_wp[:3, 3] = [*centres[:, :2].mean(axis=0), centres[:, 2].min() - 0.12]
    T_wp_plate = np.linalg.inv(T_wp) @ T_marks
    return Workpiece(T_wp, size, [chr(ord("A") + k) for k in range(n_marks)], T_wp_plate)
