"""The lab's controls, status line, camera images, tables and live plots, in Viser's GUI.

Callbacks only record what the user asked for (a command in the lab's queue, or a setting);
the loop in ``app.server`` does the work and then calls :meth:`LabGui.update`, which copies the
lab's state into the widgets. The widgets are created on one browser's GUI (``client.gui``: a
lab per browser) or, in presenter mode, on the server's (one lab everyone sees, one driver).

Every value a browser sends is checked here against :data:`app.lab_state.LIMITS` — the limits
the widgets show — whatever the widget would allow: a refused value is reported and the widget
goes back to the value in use.

Button labels are part of the lab's interface (tests and lecture notes use them): "Run trial
motions", "Fit model", "Random target", "Start servo", "Stop servo", "Reset", "Back to start",
"Race all methods".

The parts: ``widgets`` (creating them), ``wiring`` (their callbacks), ``plots`` (tables and
live plots), ``help`` (the texts); which controls are enabled is the lab's precondition table
(``app.lab.preconditions``), the one its command handler refuses by.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np
import viser

from app import viser_compat
from app.gui import view
from app.gui.plots import Plots, fit_table_md
from app.gui.widgets import (
    CAMERA_DOWNLOADS,
    build_goal_sliders,
    build_widgets,
    joint_options,
    make_joint_plot,
    marker_options,
    reason_html,
)
from app.gui.wiring import client_id, wire
from app.lab import Lab, preconditions
from app.lab_state import LabSettings, Phase
from app.lab_worker import Encoded, RemoteImages
from app.lessons import ALL_LESSONS, LessonLog, step_markdown
from app.overlays import OverlayBuilder, ViewOptions
from app.render import compose
from app.scene import LabScene
from app.targets_gui import TargetsGui


class LabGui:
    """Builds the GUI for a lab and keeps it in sync with the lab's state.

    Args:
        api: where the widgets go: a ``viser.ClientHandle`` (this browser only) or the
            ``viser.ViserServer`` (every browser).
        lab, scene: the lab shown and its 3-D scene.
        may_drive: ``may_drive(client_id)`` says whether that browser may change anything
            (presenter mode: only the presenter); refused browsers get a message.
    """

    # The widgets (``app.gui.widgets.build_widgets``); the labels are the lab's interface.
    status: viser.GuiMarkdownHandle
    progress: Any
    why: viser.GuiMarkdownHandle  # the next step's reason, refused values
    main_why: viser.GuiMarkdownHandle  # "Disabled: …" of the four steps' buttons and Stop servo
    reason_html: dict  # button label -> the overlay whose title says why it is disabled
    frame_button: viser.GuiButtonHandle  # "Frame view"
    # Setup
    robot: viser.GuiDropdownHandle
    seed: viser.GuiTextHandle
    sigma: viser.GuiSliderHandle
    real_camera: viser.GuiCheckboxHandle
    track: viser.GuiCheckboxHandle
    third: viser.GuiCheckboxHandle
    reset: viser.GuiButtonHandle
    # Trial motions
    auto_plan: viser.GuiCheckboxHandle
    span: viser.GuiSliderHandle
    steps: viser.GuiSliderHandle
    run_trials: viser.GuiButtonHandle
    plan_trials: viser.GuiButtonHandle
    # Model
    fit: viser.GuiButtonHandle
    upload: viser.GuiUploadButtonHandle
    table: viser.GuiMarkdownHandle
    metric: viser.GuiButtonHandle
    metric_md: viser.GuiMarkdownHandle
    bump: viser.GuiButtonHandle
    reregister: viser.GuiButtonHandle
    compare: viser.GuiButtonHandle
    dl_model: viser.GuiButtonHandle
    dl_trials: viser.GuiButtonHandle
    dl_log: viser.GuiButtonHandle
    dl_report: viser.GuiButtonHandle
    dl_cameras: dict[str, viser.GuiButtonHandle]  # download kind -> button (widgets.CAMERA_DOWNLOADS)
    # Servo
    random_target: viser.GuiButtonHandle
    goal_sliders: list
    goal_folder_robot: object  # the robot the sliders are for (rebuilt after Reset)
    goal_container: viser.GuiFolderHandle
    set_goal: viser.GuiButtonHandle
    method: viser.GuiDropdownHandle
    gain: viser.GuiDropdownHandle
    lam: viser.GuiSliderHandle
    lam_0: viser.GuiSliderHandle
    playback: viser.GuiDropdownHandle
    start: viser.GuiButtonHandle
    stop: viser.GuiButtonHandle
    back: viser.GuiButtonHandle
    race: viser.GuiButtonHandle
    timeline: viser.GuiSliderHandle
    servo_why: viser.GuiMarkdownHandle
    camera_md: viser.GuiMarkdownHandle
    hand: TargetsGui
    # View
    show_frame: viser.GuiCheckboxHandle
    raw: viser.GuiCheckboxHandle
    true_axes: viser.GuiCheckboxHandle
    trial_points: viser.GuiCheckboxHandle
    zoom: viser.GuiCheckboxHandle
    silhouette: viser.GuiCheckboxHandle
    renderer: viser.GuiDropdownHandle
    circles: viser.GuiDropdownHandle
    epipolar: viser.GuiDropdownHandle
    # Lessons
    lesson_log: LessonLog
    lesson: list  # [lesson, step, answer revealed]
    lesson_pick: viser.GuiDropdownHandle
    lesson_md: viser.GuiMarkdownHandle
    lesson_reveal: viser.GuiButtonHandle
    lesson_prev: viser.GuiButtonHandle
    lesson_next: viser.GuiButtonHandle
    # The panel: Cameras, Plots, Race
    panel: Any
    status_cameras: viser.GuiMarkdownHandle
    camera_md_cameras: viser.GuiMarkdownHandle
    img_left: viser.GuiImageHandle
    img_right: viser.GuiImageHandle
    img_third: viser.GuiImageHandle
    plot_error: viser.GuiUplotHandle
    plot_joints: viser.GuiUplotHandle
    plot_joints_n: int
    plot_cond: viser.GuiUplotHandle
    race_md: viser.GuiMarkdownHandle
    plot_race: viser.GuiUplotHandle
    tracking_md: viser.GuiMarkdownHandle
    plot_tracking: viser.GuiUplotHandle
    # Robot, seed and the real camera wait for Reset here, checked (``app.gui.wiring``).
    pending: dict

    def __init__(self, api, lab: Lab, scene: LabScene, may_drive: Callable[[int | None], bool] | None = None) -> None:
        self.server = api  # a ClientHandle or the ViserServer: both have .gui and .scene
        self.lab = lab
        # A live lab renders smaller, then flat, images rather than lag (app.render_policy):
        # pairs slower than 0.15 s cannot keep up with a 10 Hz servo (dt = 0.1 s) on screen.
        lab.render_budget_s = 0.15
        # live: the frame at half resolution around a full-resolution, anti-aliased plate (~0.6x the
        # time of full quality, the same ~0.03 px centroids)
        lab.render_background_scale = 0.5
        self.scene = scene
        self.may_drive = may_drive or (lambda _client_id: True)
        self.layout = self._layout_of(api)
        self.options = ViewOptions(scale=self.layout.image_scale)
        self.framed_for: object = None  # the lab's scene (robot, rig) the browsers' views were framed for
        self._viewports: dict[int, tuple[int, int]] = {}  # per browser: its last reported canvas
        self._canvas: dict[int, tuple[float, float]] = {}  # per browser: its canvas beside the image panel
        self.overlays = OverlayBuilder(lab)
        self._last: dict[str, Any] = {}
        self._hints: dict = {}
        self.refused = ""  # the last refused value's message, shown under the status
        build_widgets(self)
        self.plots = Plots(self)
        wire(self)
        self.hand.scene.on_pick_camera = self.look_down_camera
        if isinstance(api, viser.ClientHandle):
            self.watch_viewport(api)

    # --- The 3-D view and the panels' widths (``app.gui.view``) ---------------------------------

    def _clients(self) -> list:
        if isinstance(self.server, viser.ClientHandle):
            return [self.server]
        return list(self.server.get_clients().values())

    @staticmethod
    def _viewport(client) -> tuple[int, int] | None:
        try:
            return int(client.camera.image_width), int(client.camera.image_height)
        except AssertionError:  # the browser has not reported its camera yet
            return None

    def _layout_of(self, api) -> view.Layout:
        clients = [api] if isinstance(api, viser.ClientHandle) else list(api.get_clients().values())
        size = next((v for v in map(self._viewport, clients) if v is not None), (1280, 800))
        return view.layout_for(*size, self.lab.image_size)

    def watch_viewport(self, client) -> None:
        """Follow ``client``'s viewport: the first report of its size, and every resize, set
        the panels' widths and frame the view again.

        The browser reports the 3-D canvas's size: the whole window before the image panel is
        docked (the first report, at connect), the part beside it afterwards."""
        first = [True]

        def on_camera(_camera) -> None:
            size = self._viewport(client)
            if size is None or self._viewports.get(client.client_id) == size:
                return
            self._viewports[client.client_id] = size
            docked = not first[0]
            first[0] = False
            window_w = size[0] + (self.layout.panel_px + view.PANEL_BORDER_PX if docked else 0)
            self._canvas[client.client_id] = (window_w - self.layout.panel_px - view.PANEL_BORDER_PX, size[1])
            layout = view.layout_for(window_w, size[1], self.lab.image_size)
            if layout != self.layout:
                self.layout = layout
                self.options.scale = layout.image_scale
                self.server.gui.configure_theme(dark_mode=False, control_width=layout.control_width, show_logo=False)
                self.panel.set_width(layout.panel_px)
                self._canvas[client.client_id] = (window_w - layout.panel_px - view.PANEL_BORDER_PX, size[1])
            if self.lab.target_tools.pick_camera is None:
                self.frame_view(client)
            else:
                self.look_down_camera(self.lab.target_tools.pick_camera)
            self.lab.state.version += 1  # images at the new width

        client.camera.on_update(on_camera)
        on_camera(client.camera)

    def canvas_of(self, client) -> tuple[float, float] | None:
        """The 3-D canvas's size in ``client``'s browser (beside the image panel)."""
        return self._canvas.get(client.client_id)

    def frame_view(self, client=None) -> None:
        """Frame the arm, the plate and the cameras in ``client``'s view (None: every browser
        of this lab)."""
        for c in [client] if client is not None else self._clients():
            view.aim(c.camera, self.lab, self.layout, self.canvas_of(c))

    def look_down_camera(self, c: int | None) -> None:
        """While target points are picked on camera ``c``'s frustum: every browser looks down
        that camera onto its (enlarged) image; ``None``: picking ended, the framed view again."""
        if c is None:
            self.frame_view()
            return
        for client in self._clients():
            canvas = self.canvas_of(client)
            if canvas is None:
                continue
            T, half_h, depth, aspect = self.hand.scene.image_plane(c)
            pose = view.pick_view(
                T,
                half_h,
                depth,
                aspect,
                fov_rad=float(client.camera.fov),
                width_px=canvas[0],
                height_px=canvas[1],
                right_px=self.layout.controls_px,
            )
            client.camera.up_direction = tuple(pose[2])
            client.camera.position = pose[0]
            client.camera.look_at = pose[1]

    def refuse(self, event, message: str) -> None:
        """Report a refused value or action to the browser of ``event`` (and under the status)."""
        self.refused = message
        self.lab.notify(client_id(event), "Refused", message)
        self.lab.changed()  # show it

    def allowed(self, event) -> bool:
        """Whether the browser of ``event`` may drive this lab (presenter mode: only the presenter)."""
        cid = client_id(event)
        if cid is None or self.may_drive(cid):
            return True
        self.lab.notify(cid, "Read-only", "Presenter mode: the presenter drives this lab; you watch.")
        return False

    def settings_from_widgets(self) -> LabSettings:
        """The settings Reset applies: the checked values (never a widget's raw value)."""
        return replace(
            self.lab.state.settings,
            robot=self.pending["robot"],
            seed=self.pending["seed"],
            real_camera=self.pending["real_camera"],
            third_camera=self.pending["third_camera"],
        )

    # --- Update from state -------------------------------------------------------------------

    def status_md(self) -> str:
        """The status line, after a notice when the camera images are not full realistic ones."""
        # The status line ends with the lab's own status text, so it ends with "Converged"
        # exactly when the servo reached its tolerance.
        notice = self.lab.render_notice
        head = f"⚠ *Camera images*: {notice}\n\n" if notice else ""
        return f"{head}**Status** — {self.lab.state.status}"

    def _set(self, key: str, handle, attr: str, value) -> None:
        """Assign only on change: every assignment is a message to every browser."""
        if self._last.get(key) != value:
            self._last[key] = value
            setattr(handle, attr, value)

    def _display_overlays(self) -> tuple[list, list]:
        """Per camera, what the display image shows (overlays, with the servo run's trail up to
        the period shown) and its zoom window (None: the whole image)."""
        st = self.lab.state
        log = st.log
        overlays = self.overlays.overlays(self.options)
        if log.detections and st.phase != Phase.TRIALS:
            k = len(log.detections) if st.view_index is None else st.view_index + 1
            trail = np.stack(log.detections[:k])  # (K, 2, M, 2)
            for c, ov in enumerate(overlays):
                ov.trails = list(ov.trails) + [trail[:, c]]  # the captions say the period shown
        rois = [self.overlays.roi(c) if self.options.zoom else None for c in range(2)]
        return overlays, rois

    def render_images(self) -> list[np.ndarray]:
        """Display images with overlays, and the servo run's trail up to the period shown."""
        st = self.lab.state
        if st.frame is None:
            return self.hand.decorate(self.overlays.display_images(self.options))
        overlays, rois = self._display_overlays()
        return self.hand.decorate(
            [compose(st.frame.images[c], ov, scale=self.options.scale, roi=rois[c]) for c, ov in enumerate(overlays)]
        )

    def extra_images(self) -> list[np.ndarray]:
        """Display images of the cameras after the first two (Setup ▸ Third camera), [] without."""
        return self.overlays.extra_display_images(replace(self.options, zoom=False))

    def render_encoded(self, texture: bool) -> tuple[list[Encoded], list[Encoded] | None] | None:
        """The display images composed and JPEG-encoded in the lab's worker process, which holds the
        frame's pixels (``app.lab_worker``), and their frustum textures when ``texture``; None
        when they are drawn here (:meth:`render_images`): no worker, or hand-set target picks
        drawn over them."""
        st = self.lab.state
        frame = st.frame
        if frame is None or not isinstance(frame.images, RemoteImages):
            return None
        tools = self.lab.target_tools
        if st.model is not None and (tools.pick_camera is not None or tools.moved_px is not None):
            return None  # TargetsGui.decorate draws the picks on the images: here
        self.hand.decorate([])  # the zoom windows the picks map through (nothing to draw)
        overlays, rois = self._display_overlays()
        return frame.images.worker.display(frame.images, overlays, self.options.scale, rois, texture)

    def disabled_reasons(self) -> dict[str, str]:
        """Why each control is disabled ("" for an enabled one), in words: the messages of the
        lab's precondition table (``app.lab.preconditions``), which the command handler refuses
        with, so a control is enabled exactly when its command would be carried out."""
        return preconditions.disabled_reasons(self.lab)

    def controls(self) -> dict[str, object]:
        """The controls of :data:`app.lab.preconditions.LABELS` (label -> widget)."""
        return {
            "Reset": self.reset,
            "Run trial motions": self.run_trials,
            "Plan trial motions": self.plan_trials,
            "Upload trials (projkin-trials/1)": self.upload,
            "Fit model": self.fit,
            "Random target": self.random_target,
            "Set target from goal": self.set_goal,
            "Start servo": self.start,
            "Stop servo": self.stop,
            "Race all methods": self.race,
            "Back to start": self.back,
            "Timeline": self.timeline,
            "Metric upgrade": self.metric,
            "Bump a camera": self.bump,
            "Re-register cameras": self.reregister,
            "Compare tracking (drifting camera)": self.compare,
            "Download model (JSON)": self.dl_model,
            "Download trials (JSON)": self.dl_trials,
            "Download servo log (CSV)": self.dl_log,
            "Download report (JSON)": self.dl_report,
        } | {f"Download cameras ({CAMERA_DOWNLOADS[k]})": b for k, b in self.dl_cameras.items()}

    def set_enabled(self, key: str, handle, reason: str) -> None:
        """Disable ``handle`` with ``reason`` as its tooltip ("Disabled: …"), or enable it with its
        own hint back."""
        hint = self._hints.setdefault(key, handle.hint)  # its own hint while enabled
        self._set("d_" + key, handle, "disabled", bool(reason))
        self._set("h_" + key, handle, "hint", f"Disabled: {reason}" if reason else hint)
        overlay = self.reason_html.get(key)
        if overlay is not None:  # Viser's buttons show no hint: the overlay's title does
            self._set("o_" + key, overlay, "content", reason_html(reason) if reason else "")
            self._set("ov_" + key, overlay, "visible", bool(reason))

    def update_controls(self) -> None:
        """Enable or disable every control by the lab's precondition table, saying why."""
        st = self.lab.state
        why = self.disabled_reasons()
        for label, handle in self.controls().items():
            # The tooltip says why while disabled (the hint line below lists them too).
            self.set_enabled(label, handle, why[label])
        lines = [f"⚠ {self.refused}"] if self.refused else []
        waiting = [
            f"{label} {self.pending[k]}"
            for k, label in (("robot", "robot"), ("seed", "seed"))
            if self.pending[k] != getattr(st.settings, k)
        ]
        if self.pending["real_camera"] != st.settings.real_camera:
            waiting.append("real camera setting (" + ("on" if self.pending["real_camera"] else "off") + ")")
        if self.pending["third_camera"] != st.settings.third_camera:
            waiting.append("third camera (" + ("on" if self.pending["third_camera"] else "off") + ")")
        if waiting:
            lines.append(f"*Reset* applies the new {' and '.join(waiting)}")
        # The next step's reason is the first of the Disabled line under the buttons, right below.
        self._set("why", self.why, "content", "\n\n".join(lines))
        main = ("Run trial motions", "Fit model", "Random target", "Start servo", "Stop servo")
        self._set("main_why", self.main_why, "content", disabled_md(why, main))
        servo = ("Start servo", "Stop servo", "Set target from goal", "Back to start", "Race all methods", "Timeline")
        self._set("servo_why", self.servo_why, "content", disabled_md(why, servo))
        self.hand.update_controls()

    def update(self, images: list[np.ndarray] | None = None) -> None:
        """Copy the lab's state into the widgets (only what changed is sent); ``images``: the
        camera panels' display images."""
        lab = self.lab
        st = lab.state
        self._set("status", self.status, "content", self.status_md())
        self._set("status_cameras", self.status_cameras, "content", self.status_md())
        readout = lab.camera_readout()
        self._set("camera_md", self.camera_md, "content", readout)
        self._set("camera_md_cameras", self.camera_md_cameras, "content", readout)
        self._set("progress", self.progress, "value", float(round(st.progress, 1)))
        self.update_controls()
        n_log = st.log.iterations
        self._set("tl_max", self.timeline, "max", max(1, n_log - 1))
        shown = (n_log - 1 if st.view_index is None else st.view_index) if n_log else 0
        # Follows the run live; the value set here reaches the callback with no client (ignored).
        self._set("tl_value", self.timeline, "value", max(0, shown))

        if self.framed_for is not lab.scene:  # at start and after a Reset (robot, rig)
            self.framed_for = lab.scene
            self.frame_view()
        if self.goal_folder_robot is not lab.robot:
            build_goal_sliders(self)
            self.circles.options = ("off",) + joint_options(lab)
            self.epipolar.options = marker_options(lab)
            if self.plot_joints_n != lab.n_joints:
                self.plot_joints.remove()
                self.plot_joints = make_joint_plot(self, lab.n_joints)
                self.plot_joints_n = lab.n_joints
        if st.goal_q is not None and self._last.get("goal") != st.goal_q.tobytes():
            self._last["goal"] = st.goal_q.tobytes()
            # not strict, as before: a goal and sliders of two robots (a reset) pair as far as they go
            for h, v in zip(self.goal_sliders, st.goal_q, strict=False):
                h.value = float(np.clip(v, h.min, h.max))

        self._set("table", self.table, "content", fit_table_md(lab))
        self._set("metric_md", self.metric_md, "content", narrow_headings(st.metric_md))
        self.hand.update()
        self.plots.update_plots()
        self.plots.update_race()
        self.plots.update_tracking()
        self.lesson_log.observe(lab)
        k, step, revealed = self.lesson
        self._set(
            "lesson_md", self.lesson_md, "content", step_markdown(ALL_LESSONS[k], step, revealed, lab, self.lesson_log)
        )
        self._set("d_lprev", self.lesson_prev, "disabled", step == 0)
        self._set("d_lnext", self.lesson_next, "disabled", step == len(ALL_LESSONS[k].steps) - 1)
        self._set("h_lprev", self.lesson_prev, "hint", "Disabled: this is the first step" if step == 0 else None)
        self._set(
            "h_lnext",
            self.lesson_next,
            "hint",
            "Disabled: this is the last step" if step == len(ALL_LESSONS[k].steps) - 1 else None,
        )
        n_extra = len(lab.extra_views)
        self._set("v_third", self.img_third, "visible", n_extra > 0)
        if images is not None:
            handles = (self.img_left, self.img_right, self.img_third)[: 2 + n_extra]
            for handle, image in zip(handles, images, strict=True):
                if isinstance(image, Encoded):  # encoded in the lab's worker process: sent as they are
                    viser_compat.set_gui_jpeg(handle, image.data)
                else:
                    handle.image = image


def narrow_headings(md: str) -> str:
    """A report's Markdown for the narrow control panel: its headings (``#`` to ``###``) as bold
    lines, the report's own title dropped (the folder names it)."""
    out = []
    for line in md.splitlines():
        level = len(line) - len(line.lstrip("#"))
        if 0 < level <= 6 and line[level : level + 1] == " ":
            if level == 1:
                continue
            line = f"**{line[level + 1 :].strip()}**"
        out.append(line)
    return "\n".join(out)


def disabled_md(why: dict[str, str], labels: tuple[str, ...]) -> str:
    """The "Disabled:" line of a group of controls: every disabled one by name, those with the
    same reason together ("" when all are enabled)."""
    by_reason: dict[str, list[str]] = {}
    for label in labels:
        if why[label]:
            by_reason.setdefault(why[label], []).append(label)
    if not by_reason:
        return ""
    parts = []
    for reason, names in by_reason.items():
        if len(names) == 1 and reason.startswith(names[0] + " "):  # "Start servo refused: …"
            parts.append(f"*{names[0]}*{reason[len(names[0]) :]}")
        else:
            parts.append(f"*{', '.join(names)}* — {reason}")
    return "<small>**Disabled:** " + "; ".join(parts) + "</small>"
