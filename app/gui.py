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
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Callable

import numpy as np
import viser
import viser.uplot

from app.lab import MAX_UPLOAD_BYTES, RACE_THRESHOLDS_PX, Lab, check_upload_size, race_rows
from app.lab_state import (
    GAIN_MODES,
    LIMITS,
    PLAYBACK,
    ROBOTS,
    SERVO_METHODS,
    CommandKind,
    LabSettings,
    Phase,
)
from app.lab_worker import Encoded, RemoteImages
from app.lessons import ALL_LESSONS, LessonLog, step_markdown
from app.render import compose
from projkin.control.config import ServoConfig
from app.overlays import OverlayBuilder, ViewOptions
from app.scene import LabScene
from app.targets_gui import TargetsGui

HELP_TRIALS = (
    "Each joint moves alone about the reference configuration Q while the others stay put; "
    "its markers trace arcs of circles (the paper's Fig 2). In the projective frame the motion "
    "is a *projective rotation* H(θ) = I + sin θ Ĥ + (1 − cos θ) Ĥ² (eq 13), "
    "Ĥ = H_J Ĵ H_J⁻¹ (eq 14). The planner widens each motion up to the span, within the joint "
    "limits and with every marker in view: wider motions pin Ĥ down better. *Plan trial motions* "
    "records a short probe motion, fits it, and places each joint's positions where they make the "
    "next fit predict best (`projkin plan`, docs/method.md §11)."
)
HELP_FIT = (
    "Stereo: F and a projective frame from all correspondences, P = [I|0], P' = [[e']ₓF | e']. "
    "Step 1 (eq 26): each joint alone, markers fixed. Step 2 (eq 27): the whole chain "
    "H(q) = exp(q₁Ĥ₁)…exp(qₙĤₙ) (eq 10, 16). Step 3 (eq 28): markers free. All minimise "
    "pixel distances (eq 29). *Held-out* = median error on views not used in the fit."
)
HELP_TARGET = (
    "Targets s* are where the markers appear when the arm stands at a goal configuration "
    "(teach by showing); the servo never sees the goal angles."
)
HELP_SERVO = (
    "Eq 25: q̇ = −λ J⁺ (s − s*) with J = J_G(PM) P [Ĥ₁(q)M … Ĥₙ(q)M] (eq 21–24), the "
    "motor–image Jacobian of the projective model; damped J⁺ near singularities. The model law "
    "moves towards the configuration whose predicted images ŝ(q*) equal ŝ(q) − (s − s*) (image-"
    "space inverse kinematics on H(q)M₀), a fraction λ·dt of the way per period. Adaptive gain "
    "λ(x) = (λ₀ − λ∞) exp(−λ'₀ x / (λ₀ − λ∞)) + λ∞."
)
HELP_METRIC = (
    "All operators share one projective-to-metric map: their ±i eigenvectors lie on the plane "
    "at infinity and on the absolute conic (docs/method.md §6). Fixing both upgrades the model to "
    "metric up to scale: axis angles, link lengths (largest = 1), DH rows and both cameras' K, "
    "refined by a metric bundle adjustment — shown beside the simulator's truth."
)
HELP_METHOD = (
    "Switch methods on the same target: projkin's laws use only the fitted projective model; "
    "calibrated IBVS is given the true intrinsics, camera poses and kinematics; Broyden probes "
    "each joint, then updates its Jacobian from the motion it sees. **Race all methods** runs "
    "all four from the same start on the same target, one after the other, with the same gains "
    "(the paper's Fig 6 compares gains the same way)."
)
HELP_PLAYBACK = (
    "The servo runs at the plant's rate (one period of dt = 0.1 s, 10 Hz, as the paper's rig) "
    "times the playback speed. After a run, drag the **Timeline** to replay it: the arm, both "
    "images, the trail and the plots follow."
)
RACE_COLORS = ("#c83232", "#e08a00", "#3050c0", "#2a9d4b")
HELP_FRAME = (
    "Green: markers triangulated from the detections; cyan: the model's H(q)M₀; orange: joint "
    "axes, the kernels of Ĥᵢ(q); grey: the true axes. The projective frame differs from the "
    "world by an unknown 4×4 (eq 5): one is fitted here *only to draw it* on the arm."
)


class LabGui:
    """Builds the GUI for a lab and keeps it in sync with the lab's state.

    Args:
        api: where the widgets go: a ``viser.ClientHandle`` (this browser only) or the
            ``viser.ViserServer`` (every browser).
        lab, scene: the lab shown and its 3-D scene.
        may_drive: ``may_drive(client_id)`` says whether that browser may change anything
            (presenter mode: only the presenter); refused browsers get a message.
    """

    def __init__(self, api, lab: Lab, scene: LabScene,
                 may_drive: Callable[[int | None], bool] | None = None) -> None:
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
        self.options = ViewOptions()
        self.overlays = OverlayBuilder(lab)
        self._last = {}
        self.refused = ""  # the last refused value's message, shown under the status
        gui = api.gui
        s = lab.state.settings
        gui.configure_theme(dark_mode=False, control_width="large", show_logo=False)

        self.status = gui.add_markdown(self._status_md())
        self.progress = gui.add_progress_bar(0.0, animated=False)
        self.why = gui.add_markdown("")  # why buttons are disabled, refused values

        with gui.add_folder("Setup"):
            self.robot = gui.add_dropdown("Robot", ROBOTS, initial_value=s.robot,
                                          hint="Applied by Reset")
            self.seed = gui.add_number("Seed", s.seed, min=LIMITS["seed"][0], max=LIMITS["seed"][1], step=1,
                                       hint="Rig, marker plate, noise and targets; applied by Reset")
            self.sigma = gui.add_slider("Noise σ (px)", *LIMITS["sigma_px"], 0.05, s.sigma_px,
                                        hint="Marker position noise in the rendered images; "
                                             "applies to the next images")
            self.real_camera = gui.add_checkbox(
                "Real camera", s.real_camera,
                hint="A real camera: lens, off-centre principal points, sensor noise, vignetting; "
                     "while servoing motion blur over the last 30 % of each period and commands one "
                     "period late. Applied by Reset (the trial images go through the same lens)")
            self.reset = gui.add_button("Reset", color="gray", icon=viser.Icon.REFRESH)

        with gui.add_folder("Trial motions"):
            self.auto_plan = gui.add_checkbox("Plan spans automatically", s.auto_plan,
                                              hint="Widest motion up to the span, within limits and "
                                                   "with every marker visible")
            self.span = gui.add_slider("Trial span (rad)", *LIMITS["span"], 0.05, s.span,
                                       hint="Applies to the next Run trial motions")
            self.steps = gui.add_slider("Positions per motion", *LIMITS["n_steps"], 1, s.n_steps,
                                        hint="Applies to the next Run trial motions")
            self.run_trials = gui.add_button("Run trial motions", icon=viser.Icon.PLAYER_PLAY)
            self.plan_trials = gui.add_button(
                "Plan trial motions", icon=viser.Icon.ROUTE,
                hint="A short probe motion, fitted; then the positions that make the next fit predict "
                     "best (projkin plan), recorded")
            gui.add_markdown(HELP_TRIALS)

        with gui.add_folder("Model"):
            self.fit = gui.add_button("Fit model", icon=viser.Icon.MATH_FUNCTION, disabled=True)
            self.upload = gui.add_upload_button(
                "Upload trials (projkin-trials/1)", icon=viser.Icon.UPLOAD, mime_type="application/json",
                hint=f"A projkin-trials/1 JSON file, at most {MAX_UPLOAD_BYTES // 2**20} MB (docs/interface.md)")
            self.table = gui.add_markdown("")
            gui.add_markdown(HELP_FIT)
            with gui.add_folder("Metric upgrade", expand_by_default=False):
                self.metric = gui.add_button("Metric upgrade", icon=viser.Icon.RULER_MEASURE, disabled=True)
                gui.add_markdown(HELP_METRIC)
                self.metric_md = gui.add_markdown("")
            with gui.add_folder("Download", expand_by_default=False):
                self.dl_model = gui.add_button("Download model (JSON)", icon=viser.Icon.DOWNLOAD)
                self.dl_trials = gui.add_button("Download trials (JSON)", icon=viser.Icon.DOWNLOAD)
                self.dl_log = gui.add_button("Download servo log (CSV)", icon=viser.Icon.DOWNLOAD)
                self.dl_report = gui.add_button("Download report (JSON)", icon=viser.Icon.DOWNLOAD)

        with gui.add_folder("Servo"):
            self.random_target = gui.add_button("Random target", icon=viser.Icon.TARGET, disabled=True)
            with gui.add_folder("Goal configuration", expand_by_default=False):
                self.goal_sliders = []
                self._goal_folder_robot = None
                self.goal_container = gui.add_folder("Joints")
                self._build_goal_sliders()
                self.set_goal = gui.add_button("Set target from goal", disabled=True)
            gui.add_markdown(HELP_TARGET)
            self.method = gui.add_dropdown("Servo method", SERVO_METHODS, initial_value=s.method)
            gui.add_markdown(HELP_METHOD)
            self.gain = gui.add_dropdown("Gain mode", GAIN_MODES, initial_value=s.gain)
            self.lam = gui.add_slider("λ (constant gain, 1/s)", *LIMITS["lam"], 0.1, s.lam)
            self.lam_0 = gui.add_slider("λ₀ (adaptive gain at zero error, 1/s)", *LIMITS["lam_0"], 0.1, s.lam_0)
            self.playback = gui.add_dropdown("Playback speed", PLAYBACK, initial_value=s.playback,
                                             hint="Servo periods of dt = 0.1 s shown at this speed")
            self.start = gui.add_button("Start servo", color="green", icon=viser.Icon.PLAYER_PLAY,
                                        disabled=True)
            self.stop = gui.add_button("Stop servo", color="red", icon=viser.Icon.PLAYER_STOP, disabled=True)
            self.back = gui.add_button("Back to start", icon=viser.Icon.ARROW_BACK_UP, disabled=True,
                                       hint="The arm back to where the last servo run started")
            self.race = gui.add_button("Race all methods", icon=viser.Icon.FLAG, disabled=True,
                                       hint="All four servo methods from the same start on the same target")
            self.timeline = gui.add_slider("Timeline (servo period)", 0, 1, 1, 0, disabled=True,
                                           hint="Replay the last run: drag to a period")
            self.servo_why = gui.add_markdown("")
            self.camera_md = gui.add_markdown("")  # the real camera's readout (Setup ▸ Real camera)
            gui.add_markdown(HELP_PLAYBACK)
            gui.add_markdown(HELP_SERVO)
        self.hand = TargetsGui(self)  # ghost plate, picks, workpiece, target files

        with gui.add_folder("View", expand_by_default=False):
            self.show_frame = gui.add_checkbox("Show projective frame", True)
            self.raw = gui.add_checkbox("Raw projective frame (no alignment)", False)
            self.true_axes = gui.add_checkbox("Show true joint axes", True)
            self.trial_points = gui.add_checkbox("Show triangulated trial points", True)
            self.zoom = gui.add_checkbox("Zoom images to markers", True)
            self.silhouette = gui.add_checkbox("Arm silhouette in images", True)
            self.renderer = gui.add_dropdown("Camera images", ("realistic", "flat"),
                                             initial_value=lab.renderer_kind,
                                             hint="realistic: shaded arm, occlusion, blur and noise (MuJoCo); "
                                                  "flat: white discs on black, fast")
            self.circles = gui.add_dropdown("Predicted trial circles", ("off",) + self._joint_options(),
                                            initial_value="off")
            self.epipolar = gui.add_dropdown("Epipolar line of marker", self._marker_options(),
                                             initial_value="0")
            gui.add_markdown(HELP_FRAME)

        with gui.add_folder("Lessons", expand_by_default=False):
            self.lesson_log = LessonLog()
            self.lesson = [0, 0, False]  # lesson, step, answer revealed
            self.lesson_pick = gui.add_dropdown("Lesson", tuple(l.title for l in ALL_LESSONS),
                                                initial_value=ALL_LESSONS[0].title)
            self.lesson_md = gui.add_markdown("")
            self.lesson_reveal = gui.add_button("Reveal the answer", icon=viser.Icon.EYE,
                                                hint="The answer measured in this lab")
            self.lesson_prev = gui.add_button("Previous step", icon=viser.Icon.ARROW_LEFT, color="gray")
            self.lesson_next = gui.add_button("Next step", icon=viser.Icon.ARROW_RIGHT)

        # Images and plots in a panel of their own, so controls and pictures are seen together.
        self.panel = gui.add_panel()
        W, H = lab.image_size
        blank = np.zeros((int(H * self.options.scale), int(W * self.options.scale), 3), np.uint8)
        with self.panel.add_tab("Cameras", viser.Icon.CAMERA):
            # The status again, above the images: on a projector the control panel may be
            # scrolled away from its top.
            self.status_cameras = gui.add_markdown(self._status_md())
            self.camera_md_cameras = gui.add_markdown("")
            self.img_left = gui.add_image(blank, label="Left camera", format="jpeg", jpeg_quality=80)
            self.img_right = gui.add_image(blank, label="Right camera", format="jpeg", jpeg_quality=80)
            gui.add_markdown("Green +: detected centroid · cyan ○: model prediction P H(q) M₀ · "
                             "magenta □: target · yellow: trial-motion arcs · orange: epipolar line "
                             "of the selected marker · blue: predicted trial circle (View folder)")
        with self.panel.add_tab("Plots", viser.Icon.CHART_LINE):
            self.plot_error = gui.add_uplot(
                (np.zeros(1), np.ones(1), np.full(1, TOL_PX), np.full(1, np.nan)),
                (viser.uplot.Series(label="period"),
                 viser.uplot.Series(label="error (px)", stroke="#c83232", width=2),
                 viser.uplot.Series(label=f"tolerance {TOL_PX:g} px", stroke="#555555", width=1,
                                    dash=(6.0, 4.0)),
                 # How sure the model is along the path (docs/method.md §11).
                 viser.uplot.Series(label="model's predicted 1σ (px)", stroke="#2a9d8f", width=1.5)),
                title="Image error (log scale)", scales=_LOG_Y, axes=_axes("image error (px)"),
                aspect=1.6, padding=_PADDING)
            n = lab.n_joints
            self._plot_joints_n = n
            self.plot_joints = self._make_joint_plot(n)
            self.plot_cond = gui.add_uplot(
                (np.zeros(1), np.ones(1)),
                (viser.uplot.Series(label="period"),
                 viser.uplot.Series(label="cond(J)", stroke="#3050c0", width=2)),
                title="Condition number of the image Jacobian", scales=_LOG_Y, axes=_axes("cond(J)"),
                aspect=1.6, padding=_PADDING)
        with self.panel.add_tab("Race", viser.Icon.FLAG):
            self.race_md = gui.add_markdown("Press **Race all methods** (Servo folder) once a "
                                            "target is set.")
            self.plot_race = gui.add_uplot(
                (np.zeros(1),) + tuple(np.ones(1) for _ in SERVO_METHODS) + (np.full(1, TOL_PX),),
                (viser.uplot.Series(label="period"),)
                + tuple(viser.uplot.Series(label=m, stroke=c, width=2, spanGaps=False)
                        for m, c in zip(SERVO_METHODS, RACE_COLORS))
                + (viser.uplot.Series(label=f"tolerance {TOL_PX:g} px", stroke="#555555", width=1,
                                      dash=(6.0, 4.0)),),
                title="Race: image error per method, same start and target", scales=_LOG_Y,
                axes=_axes("image error (px)"), aspect=1.3, padding=_PADDING)
        self.panel.dock_left()
        self.panel.set_width(440)

        self._wire()

    # --- Construction helpers ----------------------------------------------------------------

    def _joint_options(self) -> tuple[str, ...]:
        return tuple(f"joint {i + 1}" for i in range(self.lab.n_joints))

    def _marker_options(self) -> tuple[str, ...]:
        return ("off",) + tuple(str(m) for m in range(self.lab.scene.n_markers))

    def _build_goal_sliders(self) -> None:
        r = self.lab.robot
        for h in self.goal_sliders:
            h.remove()
        self.goal_sliders = []
        with self.goal_container:
            for i in range(r.n_joints):
                lo, hi = float(r.q_lower[i]), float(r.q_upper[i])
                self.goal_sliders.append(self.server.gui.add_slider(
                    f"q{i + 1} (rad)", lo, hi, 0.01, float(np.clip(r.q_reference[i], lo, hi))))
        self._goal_folder_robot = self.lab.robot  # the object itself: ids get reused

    def _make_joint_plot(self, n: int):
        colors = ["#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6", "#808000"]
        return self.server.gui.add_uplot(
            tuple(np.zeros(1) for _ in range(n + 1)),
            (viser.uplot.Series(label="iteration"),)
            + tuple(viser.uplot.Series(label=f"q{i + 1}", stroke=colors[i % len(colors)], width=1.5)
                    for i in range(n)),
            title="Joint angles", scales={"x": {"time": False, "auto": True}},
            axes=_axes("joint angle (rad)"), aspect=1.6, padding=_PADDING)

    def _refuse(self, event, message: str) -> None:
        self.refused = message
        self.lab.notify(_client_id(event), "Refused", message)
        self.lab.state.version += 1  # show it

    def _allowed(self, event) -> bool:
        cid = _client_id(event)
        if cid is None or self.may_drive(cid):
            return True
        self.lab.notify(cid, "Read-only", "Presenter mode: the presenter drives this lab; you watch.")
        return False

    def _refuse_big_uploads(self) -> None:
        """Drop an upload over the size limit as soon as the browser announces it, before its
        parts arrive: Viser would otherwise hold the whole file in memory before on_upload."""
        from viser import _messages

        gui_api = self.server.gui
        upload_uuid = self.upload._impl.uuid

        def on_start(client_id, message) -> None:
            if message.source_component_uuid != upload_uuid or message.size_bytes <= MAX_UPLOAD_BYTES:
                return
            gui_api._current_file_upload_states.pop(message.transfer_uuid, None)  # parts now ignored
            try:
                check_upload_size(message.filename or "upload", message.size_bytes)
            except ValueError as e:
                self._refuse(_ClientEvent(client_id), str(e))

        try:  # Viser's internals: without them the size is still checked once the file is in
            gui_api._websock_interface.register_handler(_messages.FileTransferStartUpload, on_start)
        except AttributeError:
            pass

    def _wire(self) -> None:
        lab = self.lab

        def command(kind):
            def cb(event) -> None:
                if self._allowed(event):
                    lab.push(kind, client_id=_client_id(event))
            return cb

        self.run_trials.on_click(command(CommandKind.RUN_TRIALS))
        self.plan_trials.on_click(command(CommandKind.PLAN_TRIALS))
        self.fit.on_click(command(CommandKind.FIT))
        self.metric.on_click(command(CommandKind.METRIC))
        self.random_target.on_click(command(CommandKind.RANDOM_TARGET))
        self.start.on_click(command(CommandKind.START_SERVO))
        self.stop.on_click(command(CommandKind.STOP_SERVO))
        self.back.on_click(command(CommandKind.BACK_TO_START))
        self.race.on_click(command(CommandKind.RACE))

        @self.reset.on_click
        def _(event) -> None:
            if not self._allowed(event):
                return
            try:
                settings = self.settings_from_widgets().check()
            except ValueError as e:
                self._refuse(event, f"Reset refused: {e}")
                return
            lab.push(CommandKind.RESET, settings, client_id=_client_id(event))

        @self.set_goal.on_click
        def _(event) -> None:
            if self._allowed(event):
                goal = np.array([h.value for h in self.goal_sliders], float)
                if not np.isfinite(goal).all():
                    self._refuse(event, "goal configuration: every joint needs a finite value")
                    return
                lab.push(CommandKind.TARGET_FROM_GOAL, goal, client_id=_client_id(event))

        @self.upload.on_upload
        def _(event) -> None:
            f = self.upload.value
            name = f.name or "upload.json"
            if not self._allowed(event):
                return
            try:
                check_upload_size(name, len(f.content))
            except ValueError as e:
                self._refuse(event, str(e))
                return
            lab.push(CommandKind.LOAD_TRIALS, (name, f.content), client_id=_client_id(event))
            # Drop the handle's copy: the lab holds the bytes until they are parsed.
            self.upload._impl.value = type(f)("", b"")

        self._refuse_big_uploads()

        for button, kind in ((self.dl_model, "model"), (self.dl_trials, "trials"),
                             (self.dl_log, "log"), (self.dl_report, "report")):
            button.on_click(lambda event, kind=kind: lab.push(CommandKind.DOWNLOAD, kind,
                                                              client_id=_client_id(event)))

        def lesson_cb(action):
            def cb(event) -> None:
                names = [l.title for l in ALL_LESSONS]
                k, step, _ = self.lesson
                if action == "pick":
                    value = self.lesson_pick.value
                    if value not in names:  # a client can send anything
                        self._refuse(event, f"Lesson: refused ({value!r} is not a lesson)")
                        return
                    self.lesson = [names.index(value), 0, False]
                elif action == "reveal":
                    self.lesson[2] = True
                else:
                    n = len(ALL_LESSONS[k].steps)
                    self.lesson = [k, min(max(step + (1 if action == "next" else -1), 0), n - 1), False]
                lab.state.version += 1  # redraw (the loop renders the text)
            return cb

        self.lesson_pick.on_update(lesson_cb("pick"))
        self.lesson_reveal.on_click(lesson_cb("reveal"))
        self.lesson_prev.on_click(lesson_cb("prev"))
        self.lesson_next.on_click(lesson_cb("next"))

        @self.timeline.on_update
        def _(event) -> None:
            if self._allowed(event) and event.client_id is not None:  # a person dragged it
                lab.push(CommandKind.SCRUB, int(self.timeline.value), client_id=_client_id(event))

        # Settings: each value a browser sends is checked against LIMITS (LabSettings.check)
        # before it is used; a refused value is reported and the widget set back.
        fields = [(self.robot, "robot", str), (self.seed, "seed", None), (self.sigma, "sigma_px", float),
                  (self.real_camera, "real_camera", bool),
                  (self.auto_plan, "auto_plan", bool), (self.span, "span", float),
                  (self.steps, "n_steps", None), (self.method, "method", str), (self.gain, "gain", str),
                  (self.lam, "lam", float), (self.lam_0, "lam_0", float),
                  (self.playback, "playback", str)]
        # Robot, seed and the real camera only apply on Reset: their checked values wait here till then.
        self._pending = {"robot": lab.state.settings.robot, "seed": lab.state.settings.seed,
                         "real_camera": lab.state.settings.real_camera}

        def on_setting(event, handle, name: str, conv) -> None:
            current = self._pending[name] if name in self._pending else getattr(lab.state.settings, name)
            value = handle.value
            try:
                if not self._allowed(event):
                    raise PermissionError
                if conv is None:  # whole numbers: check the number as sent, then store an int
                    replace(lab.state.settings, **{name: float(value)}).check()
                    value = int(value)
                else:
                    value = conv(value)
                replace(lab.state.settings, **{name: value}).check()
            except (ValueError, TypeError, OverflowError, PermissionError) as e:
                if not isinstance(e, PermissionError):
                    self._refuse(event, f"{handle.label}: refused ({e}); kept {current}")
                if handle.value != current:
                    handle.value = current  # back to the value in use (its callback accepts it)
                return
            if value == current:
                return  # nothing changed (e.g. the widget set back after a refusal)
            if name in self._pending:
                self._pending[name] = value
                lab.state.version += 1  # show "Reset applies …"
            else:
                setattr(lab.state.settings, name, value)
            if self.refused and self.refused.startswith(handle.label):
                self.refused = ""
                lab.state.version += 1

        for handle, name, conv in fields:
            handle.on_update(lambda event, h=handle, n=name, c=conv: on_setting(event, h, n, c))

        def view_options(event) -> None:
            if not self._allowed(event):
                return
            self.options.zoom = bool(self.zoom.value)
            v = self.circles.value
            self.options.circles_joint = None if v == "off" else int(v.split()[-1]) - 1
            v = self.epipolar.value
            self.options.epipolar_marker = None if v == "off" else int(v)
            self.scene.show_projective = bool(self.show_frame.value)
            self.scene.raw_frame = bool(self.raw.value)
            self.scene.show_true_axes = bool(self.true_axes.value)
            self.scene.show_trial_points = bool(self.trial_points.value)
            lab.render_config.draw_arm = bool(self.silhouette.value)
            lab.renderer_kind = str(self.renderer.value)  # the loop's next capture switches renderer
            lab.state.version += 1  # redraw

        for h in (self.zoom, self.circles, self.epipolar, self.show_frame, self.raw, self.true_axes,
                  self.trial_points, self.silhouette, self.renderer):
            h.on_update(view_options)

    def settings_from_widgets(self) -> LabSettings:
        """The settings Reset applies: the checked values (never a widget's raw value)."""
        return replace(self.lab.state.settings, robot=self._pending["robot"], seed=self._pending["seed"],
                       real_camera=self._pending["real_camera"])

    # --- Update from state -------------------------------------------------------------------

    def _status_md(self) -> str:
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
                ov.trails = list(ov.trails) + [trail[:, c]]
                if st.view_index is not None:
                    ov.caption = f"{ov.caption}  |  replay: period {st.view_index + 1} of {log.iterations}"
        rois = [self.overlays.roi(c) if self.options.zoom else None for c in range(2)]
        return overlays, rois

    def render_images(self) -> list[np.ndarray]:
        """Display images with overlays, and the servo run's trail up to the period shown."""
        st = self.lab.state
        if st.frame is None:
            return self.hand.decorate(self.overlays.display_images(self.options))
        overlays, rois = self._display_overlays()
        return self.hand.decorate([compose(st.frame.images[c], ov, scale=self.options.scale, roi=rois[c])
                                   for c, ov in enumerate(overlays)])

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
        """Why each disabled button is disabled (empty for an enabled one), in words."""
        st = self.lab.state
        ph = st.phase
        sim = self.lab.on_this_rig
        busy = {Phase.TRIALS: "wait: trial motions are running", Phase.FITTING: "wait: the fit is running",
                Phase.SERVOING: "the servo is running (Stop servo first)"}.get(ph)
        if self.lab.uploading:
            busy = "wait: the uploaded file is being read"
        no_model = ("needs a model of this rig: press Fit model" if sim or st.model is None
                    else self.lab.upload_mismatch or "the model is of another rig")
        out = {}
        out["Run trial motions"] = busy or ""
        out["Plan trial motions"] = busy or ""
        out["Fit model"] = busy or ("" if st.trials is not None else "needs trial data: press Run trial "
                                    "motions or upload a trials file")
        can_target = st.model is not None and self.lab.model_drives_arm
        out["Random target"] = busy or ("" if can_target else no_model)
        out["Set target from goal"] = out["Random target"]
        no_target = "needs a target: press Random target"
        if busy:
            out["Start servo"] = busy
        elif not can_target:
            out["Start servo"] = no_model
        else:
            out["Start servo"] = no_target if st.targets is None else self.hand.start_reason()
        out["Stop servo"] = "" if ph == Phase.SERVOING else "the servo is not running"
        out["Race all methods"] = out["Start servo"]
        out["Back to start"] = busy or ("" if st.start_q is not None else "no servo run yet")
        out["Metric upgrade"] = busy if ph in (Phase.TRIALS, Phase.FITTING) else (
            "" if st.model is not None else "needs a model: press Fit model")
        out["Timeline"] = (busy if ph == Phase.SERVOING else
                           ("" if st.log.iterations > 1 else "replays a servo run: none yet"))
        return out

    def update(self, images: list[np.ndarray] | None = None) -> None:
        lab = self.lab
        st = lab.state
        self._set("status", self.status, "content", self._status_md())
        self._set("status_cameras", self.status_cameras, "content", self._status_md())
        readout = lab.camera_readout()
        self._set("camera_md", self.camera_md, "content", readout)
        self._set("camera_md_cameras", self.camera_md_cameras, "content", readout)
        self._set("progress", self.progress, "value", float(round(st.progress, 1)))
        ph = st.phase
        why = self.disabled_reasons()
        buttons = {"Run trial motions": self.run_trials, "Plan trial motions": self.plan_trials, "Fit model": self.fit,
                   "Random target": self.random_target, "Set target from goal": self.set_goal,
                   "Start servo": self.start, "Stop servo": self.stop, "Back to start": self.back,
                   "Race all methods": self.race, "Metric upgrade": self.metric, "Timeline": self.timeline}
        for label, handle in buttons.items():
            reason = why[label]
            self._set("d_" + label, handle, "disabled", bool(reason))
            # The tooltip says why while disabled (the hint line below lists them too).
            self._set("h_" + label, handle, "hint", f"Disabled: {reason}" if reason else None)
        self._set("d_upload", self.upload, "disabled",
                  ph in (Phase.TRIALS, Phase.FITTING, Phase.SERVOING) or self.lab.uploading)
        lines = [f"⚠ {self.refused}"] if self.refused else []
        waiting = [f"{label} {self._pending[k]}" for k, label in (("robot", "robot"), ("seed", "seed"))
                   if self._pending[k] != getattr(st.settings, k)]
        if self._pending["real_camera"] != st.settings.real_camera:
            waiting.append("real camera setting (" + ("on" if self._pending["real_camera"] else "off") + ")")
        if waiting:
            lines.append(f"*Reset* applies the new {' and '.join(waiting)}")
        for label in ("Fit model", "Random target", "Start servo"):
            if why[label] and not why["Run trial motions"]:
                lines.append(f"*{label}* — {why[label]}")
                break  # the next step only: the others follow from it
        self._set("why", self.why, "content", "\n\n".join(lines))
        servo_lines = [f"*{label}* — {why[label]}" for label in ("Start servo", "Back to start", "Timeline")
                       if why[label]]
        self._set("servo_why", self.servo_why, "content", "Disabled: " + "; ".join(servo_lines)
                  if servo_lines else "")
        n_log = st.log.iterations
        self._set("tl_max", self.timeline, "max", max(1, n_log - 1))
        shown = (n_log - 1 if st.view_index is None else st.view_index) if n_log else 0
        # Follows the run live; the value set here reaches the callback with no client (ignored).
        self._set("tl_value", self.timeline, "value", max(0, shown))

        if self._goal_folder_robot is not lab.robot:
            self._build_goal_sliders()
            self.circles.options = ("off",) + self._joint_options()
            self.epipolar.options = self._marker_options()
            if self._plot_joints_n != lab.n_joints:
                self.plot_joints.remove()
                self.plot_joints = self._make_joint_plot(lab.n_joints)
                self._plot_joints_n = lab.n_joints
        if st.goal_q is not None and self._last.get("goal") != st.goal_q.tobytes():
            self._last["goal"] = st.goal_q.tobytes()
            for h, v in zip(self.goal_sliders, st.goal_q):
                h.value = float(np.clip(v, h.min, h.max))

        self._set("table", self.table, "content", self._table_md())
        self._set("metric_md", self.metric_md, "content", st.metric_md)
        self.hand.update()
        self._update_plots()
        self._update_race()
        self.lesson_log.observe(lab)
        k, step, revealed = self.lesson
        self._set("lesson_md", self.lesson_md, "content",
                  step_markdown(ALL_LESSONS[k], step, revealed, lab, self.lesson_log))
        self._set("d_lprev", self.lesson_prev, "disabled", step == 0)
        self._set("d_lnext", self.lesson_next, "disabled", step == len(ALL_LESSONS[k].steps) - 1)
        self._set("h_lprev", self.lesson_prev, "hint", "Disabled: this is the first step" if step == 0 else None)
        self._set("h_lnext", self.lesson_next, "hint", "Disabled: this is the last step"
                  if step == len(ALL_LESSONS[k].steps) - 1 else None)
        if images is not None:
            for handle, image in zip((self.img_left, self.img_right), images):
                if isinstance(image, Encoded):  # encoded in the lab's worker process: sent as they are
                    handle._format = "jpeg"
                    handle._data = image.data
                else:
                    handle.image = image

    def _table_md(self) -> str:
        st = self.lab.state
        fit = st.fit
        if fit is None:
            return ""
        spans = st.plan.spans if st.plan is not None else None
        rows = ["| joint | positions | span | RMS fixed (px) | RMS free (px) |",
                "|---:|---:|---:|---:|---:|"]
        for j, n, rf, rr in fit.per_joint:
            span = f"{np.degrees(spans[j]):.0f}°" if spans is not None else "–"
            rows.append(f"| {j + 1} | {n} | {span} | {rf:.3f} | {rr:.3f} |")
        held = "n/a" if not np.isfinite(fit.held_out_median_px) else f"{fit.held_out_median_px:.3f} px"
        lines = ["\n".join(rows), "",
                 f"Residual **{fit.residual_rms_px:.3f} px** RMS, held-out median **{held}**, "
                 f"{fit.n_outliers} outliers, {fit.seconds:.1f} s. (Paper, Table 1: 0.09–0.16 px free, "
                 f"0.14–0.55 px fixed.)"]
        for w in fit.warnings:
            lines.append(f"\n⚠ {w}")
        return "\n".join(lines)

    def _update_race(self) -> None:
        race = self.lab.state.race
        key = tuple((m, log.iterations) for m, log in race.items())
        if self._last.get("race") == key:
            return
        self._last["race"] = key
        if not race:
            self.race_md.content = ("Press **Race all methods** (Servo folder) once a target is set: "
                                    "every method from the same start, one after the other.")
            self.plot_race.data = (np.zeros(1),) + tuple(np.ones(1) for _ in SERVO_METHODS) + (np.full(1, TOL_PX),)
            return
        n = max(log.iterations for log in race.values())
        x = np.arange(1, n + 1, dtype=float)
        ys = []
        for m in SERVO_METHODS:
            y = np.full(n, np.nan)  # NaN after a method stopped: its curve ends there
            if m in race and race[m].iterations:
                e = np.maximum(np.asarray(race[m].error_px, float), 1e-3)
                y[: len(e)] = e
            ys.append(y)
        self.plot_race.data = (x,) + tuple(ys) + (np.full(n, TOL_PX),)
        t1, t2 = RACE_THRESHOLDS_PX
        rows = [f"| method | periods to {t1:g} px | to {t2:g} px | final error (px) | joint path (rad) |",
                "|:---|---:|---:|---:|---:|"]
        for r in race_rows(race):
            p1, p2 = (r["periods_to_px"][f"{t:g}"] for t in RACE_THRESHOLDS_PX)
            end = "" if r["converged"] else " (did not converge)"
            rows.append(f"| {r['method']}{end} | {'–' if p1 is None else p1} | {'–' if p2 is None else p2} | "
                        f"{r['final_error_px']:.2f} | {r['joint_path']:.2f} |")
        self.race_md.content = ("\n".join(rows) + "\n\nSame start, same target, same gains "
                                f"({self.lab.state.settings.gain}). – = never reached.")

    def _update_plots(self) -> None:
        st = self.lab.state
        log = st.log
        n = log.iterations if st.view_index is None else min(st.view_index + 1, log.iterations)
        if self._last.get("plot_n") == n and self._last.get("plot_log") is log:
            return
        # While the servo runs, the plots (whole curves, resent each time) follow at
        # PLOT_PERIOD_S: the arm and the images show every period; the curves are complete at
        # the run's end, and a replay follows the timeline at once.
        now = time.monotonic()
        if (st.phase == Phase.SERVOING and self._last.get("plot_log") is log
                and now - self._last.get("plot_t", 0.0) < PLOT_PERIOD_S):
            return
        self._last["plot_t"] = now
        self._last["plot_n"], self._last["plot_log"] = n, log
        if n == 0:
            x = np.zeros(1)
            self.plot_error.data = (x, np.ones(1), np.full(1, TOL_PX), np.full(1, np.nan))
            self.plot_cond.data = (x, np.ones(1))
            self.plot_joints.data = (x,) + tuple(np.zeros(1) for _ in range(self._plot_joints_n))
            return
        x = np.arange(1, n + 1, dtype=float)
        err = np.maximum(np.asarray(log.error_px[:n], float), 1e-3)  # log scale: no zeros
        cond = np.asarray(log.cond[:n], float)
        cond = np.where(np.isfinite(cond) & (cond > 0), cond, np.nan)
        if np.isnan(cond).all():
            cond = np.ones(n)
        else:
            cond = np.where(np.isnan(cond), np.nanmax(cond), cond)
        batch = PATH_STD_BATCH if st.phase == Phase.SERVOING else 1  # complete once the run stops
        self.plot_error.data = (x, err, np.full(n, TOL_PX), self.overlays.path_std(n, batch))
        self.plot_cond.data = (x, cond)
        Q = np.stack(log.q[:n])
        self.plot_joints.data = (x,) + tuple(Q[:, i] for i in range(Q.shape[1]))


#: While the servo runs, the plots are redrawn at most this often (s): 2 Hz (each redraw resends
#: whole curves and the model's predicted 1σ along the path, which costs more than the rest of
#: an update).
PLOT_PERIOD_S = 0.5
#: While the servo runs, the model's predicted 1σ along the path (the error plot's band) is
#: computed for this many new periods at a time (its cost is mostly fixed per computation).
PATH_STD_BATCH = 20
#: The servo's convergence threshold (RMS image error), drawn as a line on the error plots.
TOL_PX = ServoConfig().tol_px
_LOG_Y = {"x": {"time": False, "auto": True}, "y": {"distr": 3, "log": 10}}
_PADDING = (14, 10, 0, 4)  # top, right, bottom, left (px): room for the top tick label


def _axes(y_label: str) -> tuple:
    """An x axis titled "servo period" and a y axis with the given title, room for the ticks."""
    return (viser.uplot.Axis(label="servo period (dt = 0.1 s)", labelSize=18, size=36),
            viser.uplot.Axis(label=y_label, labelSize=18, size=56))


class _ClientEvent:
    """Stands in for a GUI event where only the client id is known."""

    def __init__(self, client_id) -> None:
        self.client = self if client_id is not None else None
        self.client_id = client_id


def _client_id(event) -> int | None:
    return None if event is None or event.client is None else int(event.client.client_id)
