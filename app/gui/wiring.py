"""The GUI's callbacks. They only record what the user asked for: a command in the lab's queue,
or a setting checked against :data:`app.lab_state.LIMITS` (a refused value is reported and the
widget set back); the loop in ``app.server`` does the work."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from app import viser_compat
from app.lab.transfer import MAX_UPLOAD_BYTES, check_upload_size
from app.lab_state import CommandKind
from app.lessons import ALL_LESSONS
from app.text_fields import after_typing, parse_number

if TYPE_CHECKING:
    from app.gui.panel import LabGui


def wire(g: LabGui) -> None:
    """Every widget's callback: a command in the lab's queue, or a checked setting."""
    lab = g.lab

    def command(kind):
        def cb(event) -> None:
            if g.allowed(event):
                lab.push(kind, client_id=client_id(event))

        return cb

    g.run_trials.on_click(command(CommandKind.RUN_TRIALS))
    g.plan_trials.on_click(command(CommandKind.PLAN_TRIALS))
    g.fit.on_click(command(CommandKind.FIT))
    g.metric.on_click(command(CommandKind.METRIC))
    g.bump.on_click(command(CommandKind.BUMP_CAMERA))
    g.reregister.on_click(command(CommandKind.REREGISTER))
    g.compare.on_click(command(CommandKind.COMPARE_TRACKING))
    g.random_target.on_click(command(CommandKind.RANDOM_TARGET))
    g.start.on_click(command(CommandKind.START_SERVO))
    g.stop.on_click(command(CommandKind.STOP_SERVO))
    g.back.on_click(command(CommandKind.BACK_TO_START))
    g.race.on_click(command(CommandKind.RACE))

    @g.frame_button.on_click
    def _(event) -> None:  # this browser's own view: no change to the lab, so no permission needed
        g.frame_view(event.client if event is not None and event.client is not None else None)

    @g.reset.on_click
    def _(event) -> None:
        if not g.allowed(event):
            return
        try:
            settings = g.settings_from_widgets().check()
        except ValueError as e:
            g.refuse(event, f"Reset refused: {e}")
            return
        lab.push(CommandKind.RESET, settings, client_id=client_id(event))
        g.framed_for = None  # the views framed again after every Reset (a new scene frames them once more)

    @g.set_goal.on_click
    def _(event) -> None:
        if g.allowed(event):
            goal = np.array([h.value for h in g.goal_sliders], float)
            if not np.isfinite(goal).all():
                g.refuse(event, "goal configuration: every joint needs a finite value")
                return
            lab.push(CommandKind.TARGET_FROM_GOAL, goal, client_id=client_id(event))

    @g.upload.on_upload
    def _(event) -> None:
        f = g.upload.value
        name = f.name or "upload.json"
        if not g.allowed(event):
            return
        try:
            check_upload_size(name, len(f.content))
        except ValueError as e:
            g.refuse(event, str(e))
            return
        lab.push(CommandKind.LOAD_TRIALS, (name, f.content), client_id=client_id(event))
        # Drop the handle's copy: the lab holds the bytes until they are parsed.
        viser_compat.clear_upload(g.upload)

    refuse_big_uploads(g)

    def download(kind: str) -> Callable[[Any], None]:
        return lambda event: lab.push(CommandKind.DOWNLOAD, kind, client_id=client_id(event))

    for button, kind in ((g.dl_model, "model"), (g.dl_trials, "trials"), (g.dl_log, "log"), (g.dl_report, "report")):
        button.on_click(download(kind))
    for kind, button in g.dl_cameras.items():
        button.on_click(download(kind))

    def lesson_cb(action):
        def cb(event) -> None:
            names = [l.title for l in ALL_LESSONS]
            k, step, _ = g.lesson
            if action == "pick":
                value = g.lesson_pick.value
                if value not in names:  # a client can send anything
                    g.refuse(event, f"Lesson: refused ({value!r} is not a lesson)")
                    return
                g.lesson = [names.index(value), 0, False]
            elif action == "reveal":
                g.lesson[2] = True
            else:
                n = len(ALL_LESSONS[k].steps)
                g.lesson = [k, min(max(step + (1 if action == "next" else -1), 0), n - 1), False]
            lab.state.version += 1  # redraw (the loop renders the text)

        return cb

    g.lesson_pick.on_update(lesson_cb("pick"))
    g.lesson_reveal.on_click(lesson_cb("reveal"))
    g.lesson_prev.on_click(lesson_cb("prev"))
    g.lesson_next.on_click(lesson_cb("next"))

    @g.timeline.on_update
    def _(event) -> None:
        if g.allowed(event) and event.client_id is not None:  # a person dragged it
            lab.push(CommandKind.SCRUB, int(g.timeline.value), client_id=client_id(event))

    # Settings: each value a browser sends is checked against LIMITS (LabSettings.check)
    # before it is used; a refused value is reported and the widget set back.
    fields = [
        (g.robot, "robot", str),
        (g.seed, "seed", None),
        (g.sigma, "sigma_px", float),
        (g.real_camera, "real_camera", bool),
        (g.track, "track_cameras", bool),
        (g.third, "third_camera", bool),
        (g.auto_plan, "auto_plan", bool),
        (g.span, "span", float),
        (g.steps, "n_steps", None),
        (g.method, "method", str),
        (g.gain, "gain", str),
        (g.lam, "lam", float),
        (g.lam_0, "lam_0", float),
        (g.playback, "playback", str),
    ]
    # Robot, seed, the real and the third camera only apply on Reset: their checked values wait here till then.
    g.pending = {
        "robot": lab.state.settings.robot,
        "seed": lab.state.settings.seed,
        "real_camera": lab.state.settings.real_camera,
        "third_camera": lab.state.settings.third_camera,
    }

    def on_setting(event, handle, name: str, conv) -> None:
        current = g.pending[name] if name in g.pending else getattr(lab.state.settings, name)
        value = handle.value
        typed = isinstance(value, str)  # a text field (Seed): what was typed, checked here
        try:
            if not g.allowed(event):
                raise PermissionError
            if conv is None:  # whole numbers: check the number as sent, then store an int
                number = parse_number(value)
                as_float: dict[str, Any] = {name: number}
                replace(lab.state.settings, **as_float).check()
                value = int(number)
            else:
                value = conv(value)
            replace(lab.state.settings, **{name: value}).check()
        except (ValueError, TypeError, OverflowError, PermissionError) as e:
            if not isinstance(e, PermissionError):
                g.refuse(event, f"{handle.label}: refused ({e}); kept {current}")
            shown = str(current) if typed else current
            if handle.value != shown:
                handle.value = shown  # back to the value in use (its callback accepts it)
            return
        if value == current:
            return  # nothing changed (e.g. the widget set back after a refusal)
        if name in g.pending:
            g.pending[name] = value
            lab.state.version += 1  # show "Reset applies …"
        else:
            setattr(lab.state.settings, name, value)
        if g.refused and g.refused.startswith(handle.label):
            g.refused = ""
            lab.state.version += 1

    def setting(h, n: str, c) -> Callable[[Any], None]:
        return lambda event: on_setting(event, h, n, c)

    for handle, name, conv in fields:
        cb = setting(handle, name, conv)
        handle.on_update(after_typing(cb) if handle is g.seed else cb)

    def view_options(event) -> None:
        if not g.allowed(event):
            return
        g.options.zoom = bool(g.zoom.value)
        v = g.circles.value
        g.options.circles_joint = None if v == "off" else int(v.split()[-1]) - 1
        v = g.epipolar.value
        g.options.epipolar_marker = None if v == "off" else int(v)
        g.scene.show_projective = bool(g.show_frame.value)
        g.scene.raw_frame = bool(g.raw.value)
        g.scene.show_true_axes = bool(g.true_axes.value)
        g.scene.show_trial_points = bool(g.trial_points.value)
        lab.render_config.draw_arm = bool(g.silhouette.value)
        lab.renderer_kind = str(g.renderer.value)  # the loop's next capture switches renderer
        lab.state.version += 1  # redraw

    for h in (
        g.zoom,
        g.circles,
        g.epipolar,
        g.show_frame,
        g.raw,
        g.true_axes,
        g.trial_points,
        g.silhouette,
        g.renderer,
    ):
        h.on_update(view_options)


def refuse_big_uploads(g: LabGui) -> None:
    """Drop an upload over the size limit as soon as the browser announces it, before its
    parts arrive: Viser would otherwise hold the whole file in memory before on_upload."""
    gui_api = g.server.gui
    upload_uuid = viser_compat.upload_uuid(g.upload)

    def on_start(cid, message) -> None:
        if message.source_component_uuid != upload_uuid or message.size_bytes <= MAX_UPLOAD_BYTES:
            return
        viser_compat.drop_upload(gui_api, message.transfer_uuid)  # parts now ignored
        try:
            check_upload_size(message.filename or "upload", message.size_bytes)
        except ValueError as e:
            g.refuse(ClientEvent(cid), str(e))

    # Viser's internals: without them the size is still checked once the file is in
    viser_compat.on_upload_start(gui_api, g.upload, on_start)


class ClientEvent:
    """Stands in for a GUI event where only the client id is known."""

    def __init__(self, client_id) -> None:
        self.client = self if client_id is not None else None
        self.client_id = client_id


def client_id(event) -> int | None:
    """The browser of a GUI event (None: the server's own)."""
    return None if event is None or event.client is None else int(event.client.client_id)
