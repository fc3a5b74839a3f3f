"""The lab's "Set the target by hand" controls: the ghost plate (shown, put on the plate, or
posed by numbers), points picked in the images with their epipolar guides, the workpiece's
alignment marks, and target files (load, save, record the current images).

Viser's GUI images take no clicks (viser 1.1: ``GuiImageHandle`` has no click event), so
points are picked on the camera frustums' images in the 3-D view (``on_click`` on the frustum:
the click's ray meets the image plane, see ``app.ghost``). The guides are drawn on the
camera panels' images and on the frustums alike.

Callbacks only queue commands; the loop does the work (``app.lab.hand_targets``).
"""

from __future__ import annotations

import cv2
import numpy as np
import viser
import viser.transforms as vtf

from app.ghost import GhostScene, pose_matrix
from app.lab import preconditions
from app.lab.hand_targets import TargetAction
from app.lab.transfer import check_upload_size
from app.lab_state import CommandKind
from app.text_fields import after_typing, parse_number
from projkin.control.targets import epipolar_lines_in_right
from projkin.geometry.camera import lenses_of

HELP_HAND = (
    "Set the target the way the task is given, in the images. **Ghost plate**: drag its gizmo "
    "(or type its pose); its markers, projected through the cameras, are the target, live. "
    "**Pick target points**: click each marker's target on the left frustum's image in the 3-D "
    "view, then on the right one, on the orange epipolar line of its left point; the lab snaps "
    "the picks to the nearest target the model can reach. **Workpiece**: align the plate (the "
    "tool) with a mark (the paper's Fig 3). Every such target is checked by the model's "
    "image-space IK first; the ghost turns green (reachable), amber (nearly: a few px, or only "
    "past a joint limit) or red (not) — and Start servo says why it refuses."
)
LEVEL_WORD = {"green": "● green", "amber": "● amber", "red": "● red", "checking": "… checking"}
COLOR_PICK = (255, 255, 0)
COLOR_GUIDE = (255, 140, 0)
COLOR_SNAP = (255, 70, 200)
POSE_FIELDS = ("x (m)", "y (m)", "z (m)", "roll (°)", "pitch (°)", "yaw (°)")
#: The ghost pose fields' bounds: positions within this many metres of the base (every arm of
#: the lab reaches less than 1.5 m), angles within a turn either way.
POSE_LIMITS = ((-3.0, 3.0),) * 3 + ((-360.0, 360.0),) * 3


def parse_pose_fields(values) -> list[float]:
    """The six typed pose fields as numbers within :data:`POSE_LIMITS`; ValueError naming the
    field otherwise ("abc", "NaN", 1e9 m)."""
    out = []
    for label, v, (lo, hi) in zip(POSE_FIELDS, values, POSE_LIMITS, strict=True):
        try:
            x = parse_number(v)
        except ValueError as e:
            raise ValueError(f"{label}: {e}") from None
        if not lo <= x <= hi:
            raise ValueError(f"{label}: {x:g} is outside [{lo:g}, {hi:g}]")
        out.append(x)
    return out


def pose_to_fields(T: np.ndarray) -> list[float]:
    """Position (m) and roll, pitch, yaw (degrees; R = Rz(yaw) Ry(pitch) Rx(roll)) of a pose."""
    rpy = vtf.SO3.from_matrix(T[:3, :3]).as_rpy_radians()
    return [float(v) for v in T[:3, 3]] + [float(np.degrees(a)) for a in (rpy.roll, rpy.pitch, rpy.yaw)]


def fields_to_pose(values) -> np.ndarray:
    """(4, 4) from :func:`pose_to_fields`'s six numbers."""
    x, y, z, roll, pitch, yaw = (float(v) for v in values)
    R = vtf.SO3.from_rpy_radians(np.radians(roll), np.radians(pitch), np.radians(yaw))
    return pose_matrix(R.wxyz, (x, y, z))


class TargetsGui:
    """The hand-target folder of a :class:`app.gui.LabGui` (and its scene objects)."""

    def __init__(self, lab_gui) -> None:
        self.owner = lab_gui
        self.lab = lab = lab_gui.lab
        gui = lab_gui.server.gui
        self._last: dict = {}
        self._hints: dict = {}
        self.rois_shown = [(0.0, 0.0, float(lab.image_size[0]))] * 2
        with gui.add_folder("Set the target by hand"):
            self.verdict_md = gui.add_markdown("")
            self.ghost = gui.add_checkbox(
                "Ghost plate",
                False,
                hint="A translucent plate on a gizmo in the 3-D view: its markers' images are the target",
            )
            self.to_plate = gui.add_button(
                "Ghost to the plate", icon=viser.Icon.ARROWS_MOVE, hint="Put the ghost where the plate is now"
            )
            with gui.add_folder("Ghost pose", expand_by_default=False):
                # Text fields, checked here: a number field blanks "abc" without a word.
                self.pose = [
                    gui.add_text(f"Ghost {label}", "0", hint=f"Within [{lo:g}, {hi:g}]")
                    for label, (lo, hi) in zip(POSE_FIELDS, POSE_LIMITS, strict=True)
                ]
            self.pick = gui.add_button(
                "Pick target points",
                icon=viser.Icon.POINTER,
                hint="Then click on the left frustum's image, marker by marker, then on the right one's",
            )
            self.snap = gui.add_button(
                "Snap picked points",
                icon=viser.Icon.MAGNET,
                hint="To the nearest consistent stereo target (the model's IK)",
            )
            self.clear = gui.add_button("Clear picks", color="gray", icon=viser.Icon.ERASER)
            self.pick_md = gui.add_markdown("")
            self.workpiece = gui.add_checkbox(
                "Workpiece", False, hint="A workpiece with alignment marks A, B, C in the 3-D view"
            )
            self.mark = gui.add_dropdown("Alignment mark", ("A", "B", "C"), initial_value="A")
            self.align = gui.add_button("Align the tool with the mark", icon=viser.Icon.TARGET_ARROW)
            self.load = gui.add_upload_button(
                "Load target (JSON)",
                icon=viser.Icon.UPLOAD,
                mime_type="application/json",
                hint='{"left": [[u, v] | null, ...], "right": [...]} (docs/interface.md)',
            )
            self.save = gui.add_button("Save target (JSON)", icon=viser.Icon.DOWNLOAD)
            self.record = gui.add_button(
                "Record target",
                icon=viser.Icon.CAMERA,
                hint="The markers in the current images become the target (teach by showing)",
            )
            gui.add_markdown(HELP_HAND)
        self.scene = GhostScene(lab_gui.server, lab, lab_gui.scene, lambda: self.rois_shown, lab_gui.allowed)
        self._wire()

    # --- Callbacks: queue commands only --------------------------------------------------------

    def _push(self, event, kind: str, value=None) -> None:
        if self.owner.allowed(event):
            cid = None if event is None or event.client is None else int(event.client.client_id)
            self.lab.push(CommandKind.TARGET_TOOL, TargetAction(kind, value), client_id=cid)

    def _wire(self) -> None:
        @self.ghost.on_update
        def _(event) -> None:
            if event.client is not None:
                self._push(event, "ghost_show", bool(self.ghost.value))

        @self.workpiece.on_update
        def _(event) -> None:
            if event.client is not None:
                self._push(event, "workpiece_show", bool(self.workpiece.value))

        def on_pose(event) -> None:
            if event.client is None:
                return  # set from the lab's pose
            try:
                T = fields_to_pose(parse_pose_fields([h.value for h in self.pose]))
            except (TypeError, ValueError) as e:
                self.owner.refuse(event, f"Ghost pose: refused ({e}); kept the ghost where it is")
                self._last.pop("pose", None)  # the fields back to the ghost's pose
                self.lab.state.version += 1
                return
            if self.owner.refused.startswith("Ghost pose"):
                self.owner.refused = ""
            self._push(event, "ghost_pose", T)

        for h in self.pose:
            h.on_update(after_typing(on_pose))
        self.to_plate.on_click(lambda e: self._push(e, "ghost_to_plate"))
        self.pick.on_click(lambda e: self._push(e, "pick_start"))
        self.snap.on_click(lambda e: self._push(e, "snap"))
        self.clear.on_click(lambda e: self._push(e, "pick_clear"))
        self.record.on_click(lambda e: self._push(e, "record"))

        @self.align.on_click
        def _(event) -> None:
            marks = ("A", "B", "C")
            if self.mark.value not in marks:  # a client can send anything
                self.owner.refuse(event, f"Alignment mark: refused ({self.mark.value!r})")
                return
            self._push(event, "align", marks.index(self.mark.value))

        @self.save.on_click
        def _(event) -> None:
            cid = None if event.client is None else int(event.client.client_id)
            self.lab.push(CommandKind.DOWNLOAD, "target", client_id=cid)

        @self.load.on_upload
        def _(event) -> None:
            f = self.load.value
            name = f.name or "target.json"
            try:
                check_upload_size(name, len(f.content))
            except ValueError as e:
                self.owner.refuse(event, str(e))
                return
            self._push(event, "load", (name, f.content))

    # --- From the lab's state ----------------------------------------------------------------

    def controls(self) -> dict[str, tuple]:
        """The panel's controls: name -> (widget, the precondition row of its command)."""
        action = preconditions.HAND_ACTIONS
        return {
            "ghost_box": (self.ghost, action["ghost_show"]),
            "to_plate": (self.to_plate, action["ghost_to_plate"]),
            **{f"pose{i}": (h, action["ghost_pose"]) for i, h in enumerate(self.pose)},
            "pick": (self.pick, action["pick_start"]),
            "snap": (self.snap, action["snap"]),
            "clear": (self.clear, action["pick_clear"]),
            "wp_box": (self.workpiece, action["workpiece_show"]),
            "align": (self.align, action["align"]),
            "load": (self.load, action["load"]),
            "save": (self.save, (CommandKind.DOWNLOAD, "target")),
            "record": (self.record, action["record"]),
        }

    def _set(self, key, handle, attr, value) -> None:
        if self._last.get(key) != value:
            self._last[key] = value
            setattr(handle, attr, value)

    def update_controls(self) -> None:
        """Enable or disable the panel's controls by the rules the command handler refuses with
        (``app.lab.preconditions``), saying why."""
        for key, (h, row) in self.controls().items():
            reason = preconditions.why_not(self.lab, row)
            hint = self._hints.setdefault(key, h.hint)  # its own hint while enabled
            self._set("d_" + key, h, "disabled", bool(reason))
            self._set("h_" + key, h, "hint", f"Disabled: {reason}" if reason else hint)

    def update(self) -> None:
        """Copy the hand targets' state into the panel and the scene (the controls: :meth:`update_controls`)."""
        tools = self.lab.target_tools
        v = tools.verdict
        lines = []
        if tools.source and v is not None:
            lines.append(f"**{LEVEL_WORD[v.level]} — target from {tools.source}**: {v.summary()}")
        if tools.refused:
            lines.append(f"⚠ {tools.refused}")
        self._set("verdict", self.verdict_md, "content", "\n\n".join(lines))
        self._set("ghost", self.ghost, "value", bool(tools.ghost_visible))
        self._set("wp", self.workpiece, "value", bool(tools.workpiece_visible))
        if tools.T_ghost is not None:
            key = (tools.T_ghost.tobytes(), tools.pose_version)  # a refused pose puts them back too
            if self._last.get("pose") != key:
                self._last["pose"] = key
                for h, x in zip(self.pose, pose_to_fields(tools.T_ghost), strict=True):
                    h.value = f"{x:.4f}".rstrip("0").rstrip(".") if abs(x) > 5e-5 else "0"
        self._set("pick_md", self.pick_md, "content", self._pick_md())
        self.scene.update()

    def _pick_md(self) -> str:
        tools = self.lab.target_tools
        M = tools.picks.shape[1]
        if tools.pick_camera is not None:
            cam = ("left", "right")[tools.pick_camera]
            head = f"Click marker **{tools.pick_next}**'s target on the **{cam}** frustum's image (3-D view)."
        elif tools.moved_px is not None:
            head = "Snapped to the nearest consistent stereo target; each pick moved:"
        else:
            return ""
        rows = ["| marker | left (px) | right (px) |", "|---:|---:|---:|"]
        for m in range(M):
            if tools.moved_px is not None:
                cells = ["–" if not np.isfinite(d) else f"moved {d:.1f}" for d in tools.moved_px[:, m]]
            else:
                cells = ["–" if not np.isfinite(p).all() else f"{p[0]:.0f}, {p[1]:.0f}" for p in tools.picks[:, m]]
            rows.append(f"| {m} | {cells[0]} | {cells[1]} |")
        return head + "\n\n" + "\n".join(rows)

    # --- Drawing on the display images -----------------------------------------------------

    def decorate(self, images: list[np.ndarray]) -> list[np.ndarray]:
        """The picks, their epipolar guides and the snap's moves, on the display images."""
        lab, tools = self.lab, self.lab.target_tools
        W, H = lab.image_size
        opts = self.owner.options
        self.rois_shown = [self.owner.overlays.roi(c) if opts.zoom else (0.0, 0.0, float(W)) for c in range(2)]
        picking = tools.pick_camera is not None or tools.moved_px is not None
        if not picking or lab.state.model is None:
            return images
        out = []
        lines = epipolar_lines_in_right(lab.state.model, tools.picks[0])
        lenses = lenses_of(lab.state.model)
        snapped = lab.state.targets if tools.moved_px is not None else None
        for c, img in enumerate(images):
            img = img.copy()
            u0, v0, rw = self.rois_shown[c]
            s = img.shape[1] / rw

            def px(p, u0=u0, v0=v0, s=s):
                return int(round((p[0] - u0) * s)), int(round((p[1] - v0) * s))

            if c == 1 and tools.pick_camera == 1:
                for m, ell in enumerate(lines):
                    if not np.isfinite(ell).all() or np.isfinite(tools.picks[1, m]).all():
                        continue
                    a, b, cc = ell
                    if abs(b) < 1e-9:
                        continue
                    us = np.array([u0, u0 + rw])
                    vs = -(a * us + cc) / b
                    width = 2 if m == tools.pick_next else 1
                    if lenses is not None:  # the guide as the right camera sees it: a curve
                        curve = lenses.right.distort_line(ell, lab.image_size)
                        if len(curve) >= 2:
                            cv2.polylines(
                                img,
                                [np.array([px(p) for p in curve], np.int32)],
                                False,
                                COLOR_GUIDE,
                                width,
                                cv2.LINE_AA,
                            )
                            shown = curve[(curve[:, 0] >= u0) & (curve[:, 0] <= u0 + rw)]
                            if len(shown):  # the label where the curve enters the zoom window
                                us, vs = shown[[0, -1], 0], shown[[0, -1], 1]
                    else:
                        cv2.line(img, px((us[0], vs[0])), px((us[1], vs[1])), COLOR_GUIDE, width, cv2.LINE_AA)
                    cv2.putText(
                        img,
                        f"{m}",
                        px((us[0] + 8 / s, vs[0])),
                        cv2.FONT_HERSHEY_SIMPLEX,
                        0.4,
                        COLOR_GUIDE,
                        1,
                        cv2.LINE_AA,
                    )
            for m, p in enumerate(tools.picks[c]):
                if not np.isfinite(p).all():
                    continue
                x, y = px(p)
                cv2.drawMarker(img, (x, y), COLOR_PICK, cv2.MARKER_TILTED_CROSS, 12, 1, cv2.LINE_AA)
                cv2.putText(
                    img, f"pick {m}", (x + 6, y + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, COLOR_PICK, 1, cv2.LINE_AA
                )
                if snapped is not None and np.isfinite(snapped[c, m]).all():
                    cv2.arrowedLine(img, (x, y), px(snapped[c, m]), COLOR_SNAP, 1, cv2.LINE_AA, tipLength=0.2)
            out.append(img)
        return out
