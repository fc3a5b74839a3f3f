"""The GUI's widgets, created on one browser's GUI (or the server's, in presenter mode): the
folders of the control panel (Setup, Trial motions, Model, Servo, the hand targets, View,
Lessons) and the panel of images and plots. They become attributes of the :class:`LabGui`."""

from __future__ import annotations

import html
from typing import TYPE_CHECKING

import numpy as np
import viser
import viser.uplot

from app.gui.help import (
    HELP_BUMP,
    HELP_FIT,
    HELP_FRAME,
    HELP_METHOD,
    HELP_METRIC,
    HELP_PLAYBACK,
    HELP_SERVO,
    HELP_TARGET,
    HELP_TRIALS,
)
from app.gui.plots import RACE_COLORS, TOL_PX, TRACKING_COLORS, TRACKING_PROMPT
from app.lab.drift import TRACKING_RUNS
from app.lab.transfer import MAX_UPLOAD_BYTES
from app.lab_state import GAIN_MODES, LIMITS, PLAYBACK, ROBOTS, SERVO_METHODS
from app.lessons import ALL_LESSONS, LessonLog
from app.targets_gui import TargetsGui

if TYPE_CHECKING:
    from app.gui.panel import LabGui
    from app.lab import Lab

_LOG_Y = {"x": {"time": False, "auto": True}, "y": {"distr": 3, "log": 10}}
_PADDING = (14, 10, 0, 4)  # top, right, bottom, left (px): room for the top tick label


#: The camera downloads: download kind -> what the button says it holds.
CAMERA_DOWNLOADS = {
    "cameras_tf": "tf JSON",
    "cameras_urdf": "URDF",
    "cameras_opencv": "OpenCV YAML",
    "cameras_ros": "ROS YAML",
}


def _axes(y_label: str, log_y: bool = False) -> tuple:
    """An x axis titled "servo period" and a y axis with the given title, room for the ticks.

    A log axis draws no tick marks (uPlot puts one at every 2…9 × 10ᵏ: they pile up into black
    bars), only light grid lines at the decades' splits."""
    y = viser.uplot.Axis(label=y_label, labelSize=18, size=56)
    if log_y:
        y["ticks"] = {"show": False}
        y["grid"] = {"stroke": "#ececec", "width": 1}
        y["space"] = 36  # fewer splits: a grid line per 1, 2, 5 × 10ᵏ at most
    return (viser.uplot.Axis(label=f"{SERVO_PERIOD} (dt = 0.1 s)", labelSize=18, size=36), y)


#: The one name of a step of the servo (dt = 0.1 s): status, legends and axes say it.
SERVO_PERIOD = "servo period"


def build_widgets(g: LabGui) -> None:
    """Every widget of the lab's GUI, as attributes of ``g``."""
    gui = g.server.gui
    lab = g.lab
    s = lab.state.settings
    gui.configure_theme(dark_mode=False, control_width=g.layout.control_width, show_logo=False)

    g.status = gui.add_markdown(g.status_md())
    g.progress = gui.add_progress_bar(0.0, animated=False)
    g.why = gui.add_markdown("")  # the next step's reason, refused values
    g.reason_html = {}
    # The four steps first, always in view: a newcomer reads the status, then presses these.
    g.run_trials = button(g, "Run trial motions", icon=viser.Icon.PLAYER_PLAY)
    g.fit = button(g, "Fit model", icon=viser.Icon.MATH_FUNCTION, disabled=True)
    g.random_target = button(g, "Random target", icon=viser.Icon.TARGET, disabled=True)
    g.start = button(g, "Start servo", color="green", icon=viser.Icon.PLAYER_PLAY, disabled=True)
    g.stop = button(g, "Stop servo", color="red", icon=viser.Icon.PLAYER_STOP, disabled=True)
    g.main_why = gui.add_markdown("")  # "Disabled: …" for these five

    with gui.add_folder("Lessons", expand_by_default=False):
        g.lesson_log = LessonLog()
        g.lesson = [0, 0, False]  # lesson, step, answer revealed
        g.lesson_pick = gui.add_dropdown(
            "Lesson", tuple(l.title for l in ALL_LESSONS), initial_value=ALL_LESSONS[0].title
        )
        g.lesson_md = gui.add_markdown("")
        g.lesson_reveal = gui.add_button(
            "Reveal the answer", icon=viser.Icon.EYE, hint="The answer measured in this lab"
        )
        g.lesson_prev = gui.add_button("Previous step", icon=viser.Icon.ARROW_LEFT, color="gray")
        g.lesson_next = gui.add_button("Next step", icon=viser.Icon.ARROW_RIGHT)

    with gui.add_folder("Setup"):
        g.robot = gui.add_dropdown("Robot", ROBOTS, initial_value=s.robot, hint="Applied by Reset")
        # A text field: Viser's number field blanks "abc" without telling the server, which
        # could then neither say why nor put the value back.
        g.seed = gui.add_text(
            "Seed",
            str(s.seed),
            hint=f"A whole number in [{LIMITS['seed'][0]}, {LIMITS['seed'][1]}]: rig, marker plate, noise and "
            "targets; applied by Reset",
        )
        g.sigma = gui.add_slider(
            "Noise σ (px)",
            *LIMITS["sigma_px"],
            0.05,
            s.sigma_px,
            hint="The markers' image noise as the detector finds it, px per coordinate, on flat and realistic "
            "images alike; realistic images cannot go below their detector's own ~0.03 px (a notice above "
            "the status says so). Applies to the next images",
        )
        g.real_camera = gui.add_checkbox(
            "Real camera",
            s.real_camera,
            hint="A real camera: lens, off-centre principal points, sensor noise, vignetting; "
            "while servoing motion blur over the last 30 % of each period and commands one "
            "period late. Applied by Reset (the trial images go through the same lens)",
        )
        g.third = gui.add_checkbox(
            "Third camera",
            s.third_camera,
            hint="A third camera beside the stereo pair, higher up and to the side: its images in the Cameras "
            "tab, recorded by the trial motions, in the fit and the servo (projkin's methods, on every pair "
            "of cameras). Applied by Reset; not with Real camera",
        )
        g.track = gui.add_checkbox(
            "Track cameras while servoing",
            s.track_cameras,
            hint="projkin servo --track-cameras: a camera that moved (Model ▸ Cameras that move) is "
            "re-estimated from the servo's readings as it runs, its target moved with it (projkin's "
            "methods). Applies to the next Start servo",
        )
        g.reset = button(g, "Reset", color="gray", icon=viser.Icon.REFRESH)
        g.frame_button = gui.add_button(
            "Frame view",
            color="gray",
            icon=viser.Icon.FOCUS_CENTERED,
            hint="The arm, the plate and the cameras in view",
        )

    with gui.add_folder("Trial motions"):
        g.auto_plan = gui.add_checkbox(
            "Plan spans automatically",
            s.auto_plan,
            hint="Widest motion up to the span, within limits and with every marker visible",
        )
        g.span = gui.add_slider(
            "Trial span (rad)", *LIMITS["span"], 0.05, s.span, hint="Applies to the next Run trial motions"
        )
        g.steps = gui.add_slider(
            "Positions per motion", *LIMITS["n_steps"], 1, s.n_steps, hint="Applies to the next Run trial motions"
        )
        g.plan_trials = button(
            g,
            "Plan trial motions",
            icon=viser.Icon.ROUTE,
            hint="A short probe motion, fitted; then the positions that make the next fit predict "
            "best (projkin plan), recorded",
        )
        help_folder(gui, HELP_TRIALS)

    with gui.add_folder("Model"):
        g.upload = gui.add_upload_button(
            "Upload trials (projkin-trials/1)",
            icon=viser.Icon.UPLOAD,
            mime_type="application/json",
            hint=f"A projkin-trials/1 JSON file, at most {MAX_UPLOAD_BYTES // 2**20} MB (docs/interface.md)",
        )
        g.reason_html["Upload trials (projkin-trials/1)"] = reason_overlay(gui)
        g.table = gui.add_markdown("")
        help_folder(gui, HELP_FIT)
        with gui.add_folder("Metric upgrade", expand_by_default=False):
            g.metric = button(g, "Metric upgrade", icon=viser.Icon.RULER_MEASURE, disabled=True)
            help_folder(gui, HELP_METRIC)
            g.metric_md = gui.add_markdown("")
        with gui.add_folder("Cameras that move", expand_by_default=False):
            g.bump = button(
                g,
                "Bump a camera",
                icon=viser.Icon.HAND_STOP,
                disabled=True,
                hint="Turn one simulated camera by a few degrees and move it a few centimetres",
            )
            g.reregister = button(
                g,
                "Re-register cameras",
                icon=viser.Icon.CAMERA,
                disabled=True,
                hint="Fit the moved camera anew from the views seen since (one resection, the arm's model kept)",
            )
            g.compare = button(
                g,
                "Compare tracking (drifting camera)",
                icon=viser.Icon.ARROWS_SPLIT,
                disabled=True,
                hint="One camera drifts a few degrees and centimetres while projkin's servo runs to the target, "
                "twice from the same start: without camera tracking, then with it (Race tab)",
            )
            help_folder(gui, HELP_BUMP)
        with gui.add_folder("Download", expand_by_default=False):
            g.dl_model = button(g, "Download model (JSON)", icon=viser.Icon.DOWNLOAD, disabled=True)
            g.dl_trials = button(g, "Download trials (JSON)", icon=viser.Icon.DOWNLOAD, disabled=True)
            g.dl_log = button(g, "Download servo log (CSV)", icon=viser.Icon.DOWNLOAD, disabled=True)
            g.dl_report = button(g, "Download report (JSON)", icon=viser.Icon.DOWNLOAD)
            # The cameras in the robot's frame (the metric upgrade with the arm's URDF), as
            # `projkin export --to tf|urdf|opencv|ros` writes them (docs/cli.md, export).
            g.dl_cameras = {
                kind: button(g, f"Download cameras ({what})", icon=viser.Icon.DOWNLOAD, disabled=True)
                for kind, what in CAMERA_DOWNLOADS.items()
            }

    with gui.add_folder("Servo"):
        with gui.add_folder("Goal configuration", expand_by_default=False):
            g.goal_sliders = []
            g.goal_folder_robot = None
            g.goal_container = gui.add_folder("Joints")
            build_goal_sliders(g)
            g.set_goal = button(g, "Set target from goal", disabled=True)
        g.method = gui.add_dropdown("Servo method", SERVO_METHODS, initial_value=s.method)
        g.gain = gui.add_dropdown("Gain mode", GAIN_MODES, initial_value=s.gain)
        g.lam = gui.add_slider("λ (constant gain, 1/s)", *LIMITS["lam"], 0.1, s.lam)
        g.lam_0 = gui.add_slider("λ₀ (adaptive gain at zero error, 1/s)", *LIMITS["lam_0"], 0.1, s.lam_0)
        g.playback = gui.add_dropdown(
            "Playback speed", PLAYBACK, initial_value=s.playback, hint="Servo periods of dt = 0.1 s shown at this speed"
        )
        g.back = button(
            g,
            "Back to start",
            icon=viser.Icon.ARROW_BACK_UP,
            disabled=True,
            hint="The arm back to where the last servo run started",
        )
        g.race = button(
            g,
            "Race all methods",
            icon=viser.Icon.FLAG,
            disabled=True,
            hint="All four servo methods from the same start on the same target",
        )
        g.timeline = gui.add_slider(
            "Timeline (servo period)", 0, 1, 1, 0, disabled=True, hint="Replay the last run: drag to a period"
        )
        g.servo_why = gui.add_markdown("")
        g.camera_md = gui.add_markdown("")  # the real camera's readout (Setup ▸ Real camera)
        help_folder(gui, HELP_TARGET, HELP_METHOD, HELP_PLAYBACK, HELP_SERVO)
    g.hand = TargetsGui(g)  # ghost plate, picks, workpiece, target files

    with gui.add_folder("View", expand_by_default=False):
        g.show_frame = gui.add_checkbox("Show projective frame", True)
        g.raw = gui.add_checkbox("Raw projective frame (no alignment)", False)
        g.true_axes = gui.add_checkbox("Show true joint axes", True)
        g.trial_points = gui.add_checkbox("Show triangulated trial points", True)
        g.zoom = gui.add_checkbox("Zoom images to markers", True)
        g.silhouette = gui.add_checkbox("Arm silhouette in images", True)
        g.renderer = gui.add_dropdown(
            "Camera images",
            ("realistic", "flat"),
            initial_value=lab.renderer_kind,
            hint="realistic: shaded arm, occlusion, blur and noise (MuJoCo); flat: white discs on black, fast",
        )
        g.circles = gui.add_dropdown("Predicted trial circles", ("off",) + joint_options(lab), initial_value="off")
        g.epipolar = gui.add_dropdown("Epipolar line of marker", marker_options(lab), initial_value="0")
        help_folder(gui, HELP_FRAME)

    # Images and plots in a panel of their own, so controls and pictures are seen together.
    g.panel = gui.add_panel()
    W, H = lab.image_size
    blank = np.zeros((int(H * g.options.scale), int(W * g.options.scale), 3), np.uint8)
    with g.panel.add_tab("Cameras", viser.Icon.CAMERA):
        # The status again, above the images: on a projector the control panel may be
        # scrolled away from its top.
        g.status_cameras = gui.add_markdown(g.status_md())
        g.camera_md_cameras = gui.add_markdown("")
        g.img_left = gui.add_image(blank, label="Left camera", format="jpeg", jpeg_quality=80)
        g.img_right = gui.add_image(blank, label="Right camera", format="jpeg", jpeg_quality=80)
        # Setup ▸ Third camera: shown while the lab has one.
        g.img_third = gui.add_image(blank, label="Third camera", format="jpeg", jpeg_quality=80, visible=False)
        gui.add_markdown(
            "Green +: detected centroid · cyan ○: model prediction P H(q) M₀ · "
            "magenta □: target · yellow: trial-motion arcs · orange: epipolar line "
            "of the selected marker · blue: predicted trial circle (View folder)"
        )
    with g.panel.add_tab("Plots", viser.Icon.CHART_LINE):
        g.plot_error = gui.add_uplot(
            (np.zeros(1), np.ones(1), np.full(1, TOL_PX), np.full(1, np.nan)),
            (
                viser.uplot.Series(label=SERVO_PERIOD),
                viser.uplot.Series(label="error (px)", stroke="#c83232", width=2),
                viser.uplot.Series(label=f"tolerance {TOL_PX:g} px", stroke="#555555", width=1, dash=(6.0, 4.0)),
                # How sure the model is along the path (docs/method.md §11).
                viser.uplot.Series(label="model's predicted 1σ (px)", stroke="#2a9d8f", width=1.5),
            ),
            title="Image error (log scale)",
            scales=_LOG_Y,
            axes=_axes("image error (px)", log_y=True),
            aspect=1.6,
            padding=_PADDING,
        )
        n = lab.n_joints
        g.plot_joints_n = n
        g.plot_joints = make_joint_plot(g, n)
        g.plot_cond = gui.add_uplot(
            (np.zeros(1), np.ones(1)),
            (viser.uplot.Series(label=SERVO_PERIOD), viser.uplot.Series(label="cond(J)", stroke="#3050c0", width=2)),
            title="Condition number of the image Jacobian",
            scales=_LOG_Y,
            axes=_axes("cond(J)", log_y=True),
            aspect=1.6,
            padding=_PADDING,
        )
    with g.panel.add_tab("Race", viser.Icon.FLAG):
        g.race_md = gui.add_markdown("Press **Race all methods** (Servo folder) once a target is set.")
        g.plot_race = gui.add_uplot(
            (np.zeros(1),) + tuple(np.ones(1) for _ in SERVO_METHODS) + (np.full(1, TOL_PX),),
            (viser.uplot.Series(label=SERVO_PERIOD),)
            + tuple(
                # eq 25 dashed: with the adaptive or constant gain it coincides with the model law
                viser.uplot.Series(label=m, stroke=c, width=2, spanGaps=False, **_dash(m))
                for m, c in zip(SERVO_METHODS, RACE_COLORS, strict=True)
            )
            + (viser.uplot.Series(label=f"tolerance {TOL_PX:g} px", stroke="#555555", width=1, dash=(6.0, 4.0)),),
            title="Race: image error per method, same start and target",
            scales=_LOG_Y,
            axes=_axes("image error (px)", log_y=True),
            aspect=1.3,
            padding=_PADDING,
        )
        g.tracking_md = gui.add_markdown(TRACKING_PROMPT)
        g.plot_tracking = gui.add_uplot(
            (np.zeros(1), np.ones(1), np.ones(1), np.full(1, TOL_PX)),
            (viser.uplot.Series(label=SERVO_PERIOD),)
            + tuple(
                viser.uplot.Series(label=r.label, stroke=c, width=2, spanGaps=False)
                for r, c in zip(TRACKING_RUNS, TRACKING_COLORS, strict=True)
            )
            + (viser.uplot.Series(label=f"tolerance {TOL_PX:g} px", stroke="#555555", width=1, dash=(6.0, 4.0)),),
            title="A drifting camera: image error without and with camera tracking",
            scales=_LOG_Y,
            axes=_axes("image error (px)", log_y=True),
            aspect=1.3,
            padding=_PADDING,
        )
    g.panel.dock_left()
    g.panel.set_width(g.layout.panel_px)


def button(g: LabGui, label: str, **kwargs) -> viser.GuiButtonHandle:
    """A button and, right after it, its reason overlay (:func:`reason_overlay`)."""
    handle = g.server.gui.add_button(label, **kwargs)
    g.reason_html[label] = reason_overlay(g.server.gui)
    return handle


def reason_overlay(gui) -> viser.GuiHtmlHandle:
    """An empty element laid over the button before it while that button is disabled: its
    ``title`` is the reason, so hovering the disabled button shows why (Viser's buttons show no
    hint, and a disabled button gets no hover events). Hidden while the button is enabled."""
    return gui.add_html("", visible=False)


def reason_html(reason: str) -> str:
    """The overlay's HTML for a disabled button (a transparent box of the button's size, taking
    no room: its negative top margin puts it over the button before it)."""
    text = html.escape(f"Disabled: {reason}", quote=True)
    style = (
        f"position:relative;z-index:3;height:{BUTTON_PX}px;"
        f"margin:-{BUTTON_PX + BUTTON_GAP_PX}px 0.6rem {BUTTON_GAP_PX}px;cursor:not-allowed"
    )
    return f'<div class="projkin-disabled-reason" title="{text}" style="{style}"></div>'


#: A button's height and the gap below it (px) in Viser's control panel (``app.gui.view``'s
#: screenshots measure them): the overlay covers exactly the button.
BUTTON_PX, BUTTON_GAP_PX = 26, 7


def help_folder(gui, *texts: str) -> None:
    """A group's explanations, folded behind a "Help" toggle: the controls come first."""
    with gui.add_folder("Help", expand_by_default=False):
        for t in texts:
            gui.add_markdown(t)


def _dash(method: str) -> dict:
    return {"dash": (7.0, 5.0)} if method == "projkin (eq 25)" else {}


def joint_options(lab: Lab) -> tuple[str, ...]:
    """The joints, as the View folder's dropdowns name them ("joint 1", …)."""
    return tuple(f"joint {i + 1}" for i in range(lab.n_joints))


def marker_options(lab: Lab) -> tuple[str, ...]:
    """ "off" and the markers' numbers (the epipolar line's dropdown)."""
    return ("off",) + tuple(str(m) for m in range(lab.scene.n_markers))


def build_goal_sliders(g: LabGui) -> None:
    """The goal configuration's sliders, one per joint of the lab's robot (again after a Reset)."""
    r = g.lab.robot
    for h in g.goal_sliders:
        h.remove()
    g.goal_sliders = []
    with g.goal_container:
        for i in range(r.n_joints):
            lo, hi = float(r.q_lower[i]), float(r.q_upper[i])
            g.goal_sliders.append(
                g.server.gui.add_slider(f"q{i + 1} (rad)", lo, hi, 0.01, float(np.clip(r.q_reference[i], lo, hi)))
            )
    g.goal_folder_robot = g.lab.robot  # the object itself: ids get reused


def make_joint_plot(g: LabGui, n: int):
    """The joint angles' plot for ``n`` joints."""
    colors = ["#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6", "#808000"]
    return g.server.gui.add_uplot(
        tuple(np.zeros(1) for _ in range(n + 1)),
        (viser.uplot.Series(label=SERVO_PERIOD),)
        + tuple(viser.uplot.Series(label=f"q{i + 1}", stroke=colors[i % len(colors)], width=1.5) for i in range(n)),
        title="Joint angles",
        scales={"x": {"time": False, "auto": True}},
        axes=_axes("joint angle (rad)"),
        aspect=1.6,
        padding=_PADDING,
    )
