"""The lab's controls, status line, camera images, tables and live plots, in Viser's GUI.

Callbacks only record what the user asked for (a command in the lab's queue, or a setting);
the loop in ``app.server`` does the work and then calls :meth:`LabGui.update`, which copies the
lab's state into the widgets. Every widget is created on the server's GUI, so all connected
browsers share one lab and a reconnecting browser finds it as it was.

Button labels are part of the lab's interface (tests and lecture notes use them): "Run trial
motions", "Fit model", "Random target", "Start servo", "Stop servo", "Reset".
"""

from __future__ import annotations

import numpy as np
import viser
import viser.uplot

from app.lab import Lab
from app.lab_state import GAIN_MODES, ROBOTS, SERVO_METHODS, CommandKind, LabSettings, Phase
from app.overlays import OverlayBuilder, ViewOptions
from app.scene import LabScene

HELP_TRIALS = (
    "Each joint moves alone about the reference configuration Q while the others stay put; "
    "its markers trace arcs of circles (the paper's Fig 2). In the projective frame the motion "
    "is a *projective rotation* H(θ) = I + sin θ Ĥ + (1 − cos θ) Ĥ² (eq 13), "
    "Ĥ = H_J Ĵ H_J⁻¹ (eq 14). The planner widens each motion up to the span, within the joint "
    "limits and with every marker in view: wider motions pin Ĥ down better."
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
    "at infinity and on the absolute conic (design.md §6). Fixing both upgrades the model to "
    "metric up to scale: axis angles, link lengths (largest = 1), DH rows and both cameras' K, "
    "refined by a metric bundle adjustment — shown beside the simulator's truth."
)
HELP_METHOD = (
    "Switch methods on the same target: projkin's laws use only the fitted projective model; "
    "calibrated IBVS is given the true intrinsics, camera poses and kinematics; Broyden probes "
    "each joint, then updates its Jacobian from the motion it sees."
)
HELP_FRAME = (
    "Green: markers triangulated from the detections; cyan: the model's H(q)M₀; orange: joint "
    "axes, the kernels of Ĥᵢ(q); grey: the true axes. The projective frame differs from the "
    "world by an unknown 4×4 (eq 5): one is fitted here *only to draw it* on the arm."
)

# Buttons allowed per phase (the lab rejects the others anyway; this shows it).
_ENABLED = {
    "trials": {Phase.IDLE, Phase.TRIALS_DONE, Phase.FITTED, Phase.CONVERGED},
    "fit": {Phase.TRIALS_DONE, Phase.FITTED, Phase.CONVERGED},
    "target": {Phase.FITTED, Phase.CONVERGED},
    "start": {Phase.FITTED, Phase.CONVERGED},
    "stop": {Phase.SERVOING},
}


class LabGui:
    """Builds the GUI for a lab and keeps it in sync with the lab's state."""

    def __init__(self, server: viser.ViserServer, lab: Lab, scene: LabScene) -> None:
        self.server = server
        self.lab = lab
        lab.render_budget_s = 0.5  # a live lab falls back to flat images rather than lag
        lab.render_samples = 0  # live: ~2x faster realistic images, centroids ~0.07 px instead of ~0.03
        self.scene = scene
        self.options = ViewOptions()
        self.overlays = OverlayBuilder(lab)
        self._last = {}
        gui = server.gui
        s = lab.state.settings
        gui.configure_theme(dark_mode=False, control_width="large", show_logo=False)

        self.status = gui.add_markdown(self._status_md())
        self.progress = gui.add_progress_bar(0.0, animated=False)

        with gui.add_folder("Setup"):
            self.robot = gui.add_dropdown("Robot", ROBOTS, initial_value=s.robot,
                                          hint="Applied by Reset")
            self.seed = gui.add_number("Seed", s.seed, min=0, max=10**6, step=1,
                                       hint="Rig, marker plate, noise and targets; applied by Reset")
            self.sigma = gui.add_slider("Noise σ (px)", 0.0, 2.0, 0.05, s.sigma_px,
                                        hint="Marker position noise in the rendered images")
            self.reset = gui.add_button("Reset", color="gray", icon=viser.Icon.REFRESH)

        with gui.add_folder("Trial motions"):
            self.auto_plan = gui.add_checkbox("Plan spans automatically", s.auto_plan,
                                              hint="Widest motion up to the span, within limits and "
                                                   "with every marker visible")
            self.span = gui.add_slider("Trial span (rad)", 0.2, 2.0, 0.05, s.span)
            self.steps = gui.add_slider("Positions per motion", 3, 25, 1, s.n_steps)
            self.run_trials = gui.add_button("Run trial motions", icon=viser.Icon.PLAYER_PLAY)
            gui.add_markdown(HELP_TRIALS)

        with gui.add_folder("Model"):
            self.fit = gui.add_button("Fit model", icon=viser.Icon.MATH_FUNCTION, disabled=True)
            self.upload = gui.add_upload_button("Upload trials (projkin-trials/1)", icon=viser.Icon.UPLOAD,
                                                mime_type="application/json")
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
            self.lam = gui.add_slider("λ (constant gain, 1/s)", 0.1, 15.0, 0.1, s.lam)
            self.lam_0 = gui.add_slider("λ₀ (adaptive gain at zero error, 1/s)", 2.5, 15.0, 0.1, s.lam_0)
            self.start = gui.add_button("Start servo", color="green", icon=viser.Icon.PLAYER_PLAY,
                                        disabled=True)
            self.stop = gui.add_button("Stop servo", color="red", icon=viser.Icon.PLAYER_STOP, disabled=True)
            gui.add_markdown(HELP_SERVO)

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

        # Images and plots in a panel of their own, so controls and pictures are seen together.
        self.panel = gui.add_panel()
        W, H = lab.image_size
        blank = np.zeros((int(H * self.options.scale), int(W * self.options.scale), 3), np.uint8)
        with self.panel.add_tab("Cameras", viser.Icon.CAMERA):
            # The status again, above the images: on a projector the control panel may be
            # scrolled away from its top.
            self.status_cameras = gui.add_markdown(self._status_md())
            self.img_left = gui.add_image(blank, label="Left camera", format="jpeg", jpeg_quality=85)
            self.img_right = gui.add_image(blank, label="Right camera", format="jpeg", jpeg_quality=85)
            gui.add_markdown("Green +: detected centroid · cyan ○: model prediction P H(q) M₀ · "
                             "magenta □: target · yellow: trial-motion arcs · orange: epipolar line "
                             "of the selected marker · blue: predicted trial circle (View folder)")
        with self.panel.add_tab("Plots", viser.Icon.CHART_LINE):
            self.plot_error = gui.add_uplot(
                (np.zeros(1), np.ones(1)),
                (viser.uplot.Series(label="iteration"),
                 viser.uplot.Series(label="error (px)", stroke="#c83232", width=2)),
                title="Image error (log)", scales={"x": {"time": False, "auto": True},
                                                   "y": {"distr": 3, "log": 10}},
                aspect=1.6)
            n = lab.n_joints
            self._plot_joints_n = n
            self.plot_joints = self._make_joint_plot(n)
            self.plot_cond = gui.add_uplot(
                (np.zeros(1), np.ones(1)),
                (viser.uplot.Series(label="iteration"),
                 viser.uplot.Series(label="cond(J)", stroke="#3050c0", width=2)),
                title="cond(J)", scales={"x": {"time": False, "auto": True}, "y": {"distr": 3, "log": 10}},
                aspect=1.6)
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
            title="Joint angles (rad)", scales={"x": {"time": False, "auto": True}}, aspect=1.6)

    def _wire(self) -> None:
        lab = self.lab

        def command(kind):
            def cb(event) -> None:
                lab.push(kind, client_id=_client_id(event))
            return cb

        self.run_trials.on_click(command(CommandKind.RUN_TRIALS))
        self.fit.on_click(command(CommandKind.FIT))
        self.metric.on_click(command(CommandKind.METRIC))
        self.random_target.on_click(command(CommandKind.RANDOM_TARGET))
        self.start.on_click(command(CommandKind.START_SERVO))
        self.stop.on_click(command(CommandKind.STOP_SERVO))

        @self.reset.on_click
        def _(event) -> None:
            lab.push(CommandKind.RESET, self.settings_from_widgets(), client_id=_client_id(event))

        @self.set_goal.on_click
        def _(event) -> None:
            goal = np.array([h.value for h in self.goal_sliders], float)
            lab.push(CommandKind.TARGET_FROM_GOAL, goal, client_id=_client_id(event))

        @self.upload.on_upload
        def _(event) -> None:
            f = self.upload.value
            lab.push(CommandKind.LOAD_TRIALS, (f.name or "upload.json", f.content),
                     client_id=_client_id(event))

        for button, kind in ((self.dl_model, "model"), (self.dl_trials, "trials"),
                             (self.dl_log, "log"), (self.dl_report, "report")):
            button.on_click(lambda event, kind=kind: lab.push(CommandKind.DOWNLOAD, kind,
                                                              client_id=_client_id(event)))

        # Settings that take effect at once (read by the loop at the next trial/servo start).
        def live_settings(_event) -> None:
            st = lab.state.settings
            st.sigma_px = float(self.sigma.value)
            st.auto_plan = bool(self.auto_plan.value)
            st.span = float(self.span.value)
            st.n_steps = int(self.steps.value)
            st.method = str(self.method.value)
            st.gain = str(self.gain.value)
            st.lam = float(self.lam.value)
            st.lam_0 = float(self.lam_0.value)

        for h in (self.sigma, self.auto_plan, self.span, self.steps, self.method, self.gain, self.lam, self.lam_0):
            h.on_update(live_settings)

        def view_options(_event) -> None:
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
        s = self.lab.state.settings
        return LabSettings(
            robot=str(self.robot.value), seed=int(self.seed.value), sigma_px=float(self.sigma.value),
            auto_plan=bool(self.auto_plan.value), span=float(self.span.value),
            n_steps=int(self.steps.value), method=str(self.method.value), gain=str(self.gain.value),
            lam=float(self.lam.value),
            lam_0=float(self.lam_0.value), dt=s.dt, max_iterations=s.max_iterations,
            n_held_out=s.n_held_out)

    # --- Update from state -------------------------------------------------------------------

    def _status_md(self) -> str:
        # The status line ends with the lab's own status text, so it ends with "Converged"
        # exactly when the servo reached its tolerance.
        return f"**Status** — {self.lab.state.status}"

    def _set(self, key: str, handle, attr: str, value) -> None:
        """Assign only on change: every assignment is a message to every browser."""
        if self._last.get(key) != value:
            self._last[key] = value
            setattr(handle, attr, value)

    def render_images(self) -> list[np.ndarray]:
        return self.overlays.display_images(self.options)

    def update(self, images: list[np.ndarray] | None = None) -> None:
        lab = self.lab
        st = lab.state
        self._set("status", self.status, "content", self._status_md())
        self._set("status_cameras", self.status_cameras, "content", self._status_md())
        self._set("progress", self.progress, "value", float(round(st.progress, 1)))
        ph = st.phase
        sim = st.data_source == "simulated"
        self._set("d_trials", self.run_trials, "disabled", ph not in _ENABLED["trials"])
        self._set("d_fit", self.fit, "disabled", st.trials is None or ph not in _ENABLED["fit"])
        can_target = st.model is not None and sim and ph in _ENABLED["target"]
        self._set("d_target", self.random_target, "disabled", not can_target)
        self._set("d_goal", self.set_goal, "disabled", not can_target)
        self._set("d_start", self.start, "disabled", not (can_target and st.targets is not None))
        self._set("d_stop", self.stop, "disabled", ph not in _ENABLED["stop"])
        self._set("d_upload", self.upload, "disabled", ph in (Phase.TRIALS, Phase.FITTING, Phase.SERVOING))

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
        self._set("d_metric", self.metric, "disabled", st.model is None)
        self._update_plots()
        if images is not None:
            self.img_left.image = images[0]
            self.img_right.image = images[1]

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

    def _update_plots(self) -> None:
        log = self.lab.state.log
        n = log.iterations
        if self._last.get("plot_n") == n and self._last.get("plot_log") is log:
            return
        self._last["plot_n"], self._last["plot_log"] = n, log
        if n == 0:
            x = np.zeros(1)
            self.plot_error.data = (x, np.ones(1))
            self.plot_cond.data = (x, np.ones(1))
            self.plot_joints.data = (x,) + tuple(np.zeros(1) for _ in range(self._plot_joints_n))
            return
        x = np.arange(n, dtype=float)
        err = np.maximum(np.asarray(log.error_px, float), 1e-3)  # log scale: no zeros
        cond = np.asarray(log.cond, float)
        cond = np.where(np.isfinite(cond) & (cond > 0), cond, np.nan)
        if np.isnan(cond).all():
            cond = np.ones(n)
        else:
            cond = np.where(np.isnan(cond), np.nanmax(cond), cond)
        self.plot_error.data = (x, err)
        self.plot_cond.data = (x, cond)
        Q = np.stack(log.q)
        self.plot_joints.data = (x,) + tuple(Q[:, i] for i in range(Q.shape[1]))


def _client_id(event) -> int | None:
    return None if event is None or event.client is None else int(event.client.client_id)
