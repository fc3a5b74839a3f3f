"""A third camera beside the stereo pair (Setup ▸ Third camera; docs/interface.md, "More than two
cameras").

The simulated rig gets one more camera looking at the plate from higher up and to the side
(`projkin.sim.cameras.extra_camera`). Its images are captured with the pair's
(``Frame.extra_*``), the trial motions record them (`projkin.trials.TrialData.more`), the fit
resects it and refines the chain on every camera's images
(`projkin.estimation.more_cameras.refine_with_more_cameras`, as ``projkin calibrate`` does with
three cameras), and projkin's servo runs on every pair of cameras
(`projkin.control.more_cameras.MultiCameraServo`): the first two while both see the markers, else
the pair that sees them best. The lab's other parts keep to the first two (the baselines, the
epipolar overlay, hand-set targets, Bump a camera); the third camera's target is the first two's
transferred (`projkin.control.more_cameras.transferred_targets`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from projkin.control.camera_watch import WatchedServo
from projkin.control.config import ServoCommand
from projkin.control.more_cameras import MultiCameraServo
from projkin.estimation.calibration import calibrate
from projkin.estimation.more_cameras import refine_with_more_cameras
from projkin.geometry.kinematics import predict_all_images
from projkin.sim.cameras import SimCamera, extra_camera
from projkin.sim.rig import project_points

if TYPE_CHECKING:
    from app.lab.engine import Lab

#: The cameras after the first two, by name.
EXTRA_NAMES = ("third",)


def make_extra(scene, seed: int, n: int) -> list[SimCamera]:
    """``n`` (0 or 1) more cameras of ``scene``, placed per seed (not from the lab's generator:
    targets and noise stay those of the pair)."""
    rng = np.random.default_rng([seed, 33])
    return [extra_camera(scene, rng) for _ in range(n)]


def extra_images(cameras: list[SimCamera], markers_world: np.ndarray, image_size) -> np.ndarray:
    """(E, M, 2) the simulator's noise-free marker images of ``markers_world (M, 3)`` in each
    camera, NaN outside its image."""
    M = len(markers_world)
    if not cameras:
        return np.zeros((0, M, 2))
    return np.stack([project_points(c.P, markers_world, image_size) for c in cameras])


def predicted(model, names: list[str], q: np.ndarray, n_markers: int) -> np.ndarray:
    """(E, M, 2) the model's predictions of cameras ``names`` at q (NaN for a camera it lacks)."""
    out = np.full((len(names), n_markers, 2), np.nan)
    if model is None or not any(n in model.camera_names for n in names):
        return out
    images = predict_all_images(model, np.asarray(q, float))
    for e, name in enumerate(names):
        if name in images:
            out[e] = images[name]
    return out


def fit_all_cameras(trials, progress=None):
    """`calibrate` on the first two cameras, then the others resected and the chain refined on
    every camera's images (``projkin calibrate`` with three cameras; in the pool)."""
    model = calibrate(trials, progress=progress)
    if len(trials.camera_names) > 2:
        model = refine_with_more_cameras(model, trials)
    return model


class MoreCamerasServo(WatchedServo):
    """projkin's servo over every camera of the model (`MultiCameraServo`), watched (tracked with
    ``track``) as ``projkin servo`` watches it, stepped as the lab steps a two-camera servo:
    ``step(q, left, right)``, the other cameras' points read from the lab's current frame."""

    def __init__(self, lab: Lab, model, target_left: np.ndarray, target_right: np.ndarray, config, **watch) -> None:
        names = list(model.camera_names)
        super().__init__(MultiCameraServo(model, {names[0]: target_left, names[1]: target_right}, config), **watch)
        self.lab = lab

    def step(self, q, left, right, t: float | None = None, t_image: float | None = None):
        names = self.watch.names
        frame = self.lab.state.frame
        points = {names[0]: np.asarray(left, float), names[1]: np.asarray(right, float)}
        extra = frame.extra_detections if frame is not None else np.zeros((0, 0, 2))
        for e, name in enumerate(self.lab.extra_names):
            if name in names and e < len(extra):
                points[name] = extra[e]
        before = dict(self.watch.updates)
        held = self.watch.observe(np.asarray(q, float), points)
        if held is not None:
            self.servo.hold()
            e = np.stack([left, right]) - np.stack([self.servo.target_left, self.servo.target_right])
            used = np.isfinite(e).all(-1)
            rms = float(np.sqrt(np.mean(np.sum(e[used] ** 2, axis=-1)))) if used.any() else float("nan")
            return ServoCommand(np.zeros(len(q)), rms, False, reason=held)
        cmd = self.servo.step(q, points, t=t, t_image=t_image)
        moved = [n for n in names if self.watch.updates[n] > before.get(n, 0)]
        if moved:
            cmd.reason = f"{cmd.reason}; camera {', '.join(moved)} re-estimated"
        return cmd
