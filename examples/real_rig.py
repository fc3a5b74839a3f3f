"""A real rig's loop: two cameras, the marker detector, the projective servo and your robot.

Two ``cv2.VideoCapture`` sources (device indices such as ``0`` and ``1``, or video files), the
detector searching each marker in a window around the model's prediction at the current joint
readings (docs/method.md §7), the servo (eq 25 and the model law), and a robot adapter with two
methods — ``read_q()`` and ``send_qdot(qdot, dt)`` — behind a watchdog that zeroes a command older
than one period. Replace :class:`PrintingRobot` with your controller's adapter.

Run on a recording (frames and joint readings) to check the pipeline without a robot::

    python examples/real_rig.py --left left.avi --right right.avi --model model.json \\
        --target target.json [--aruco DICT_4X4_50 --ids 3,7,21,42]

``record_trials`` turns two videos of trial motions plus their joint readings into trial data
(``projkin-trials/1``) for ``projkin calibrate``.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Protocol

import cv2
import numpy as np

from projkin import io as pio
from projkin.vision.images import MarkerFinder, MarkerSpec
from projkin.geometry.kinematics import predict_images
from projkin.model import ProjectiveModel
from projkin.control.servo import Servo
from projkin.control.config import ServoConfig
from projkin.control.safety import Watchdog
from projkin.trials import TrialData


class Robot(Protocol):
    """What the loop needs from a robot: joint readings and a joint-velocity command."""

    def read_q(self) -> np.ndarray: ...

    def send_qdot(self, qdot: np.ndarray, dt: float) -> None: ...


class FrameSource(Protocol):
    """A camera: ``cv2.VideoCapture`` or anything with the same ``read()``."""

    def read(self) -> tuple[bool, np.ndarray]: ...


def open_source(spec: str) -> cv2.VideoCapture:
    """A camera from a device index (``"0"``) or a video file path; ValueError when it cannot open."""
    cap = cv2.VideoCapture(int(spec)) if spec.isdigit() else cv2.VideoCapture(str(spec))
    if not cap.isOpened():
        what = f"camera device {spec}" if spec.isdigit() else f"{spec}: video file"
        raise ValueError(f"{what} cannot be opened" + ("" if spec.isdigit() or Path(spec).exists() else " (not found)"))
    return cap


def _gray(frame: np.ndarray) -> np.ndarray:
    return frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)


@dataclass
class StepLog:
    q: np.ndarray
    left: np.ndarray
    right: np.ndarray
    qdot: np.ndarray
    error_px: float
    converged: bool
    reason: str


def run_servo(left: FrameSource, right: FrameSource, robot: Robot, model: ProjectiveModel, target: dict,
              markers: MarkerSpec, *, config: ServoConfig | None = None, max_steps: int = 200,
              realtime: bool = False, on_step=None) -> list[StepLog]:
    """Close the loop: frames → markers → servo → robot, once per period, until converged.

    Args:
        left, right: camera sources.
        robot: the adapter.
        model: the projective model (``projkin calibrate``).
        target: ``{"left": (M, 2), "right": (M, 2)}`` target pixels.
        markers: how to find them (ArUco ids, or discs: ``MarkerSpec("blobs", seeds=...)``; the
            model's prediction is the search window every period, so the seeds only start it).
        config: servo settings (its ``dt`` is the period).
        max_steps: stop after this many periods.
        realtime: sleep so that each period lasts ``dt`` (a real robot); False runs as fast as the
            frames come (a recording, a simulator).
        on_step: called with each :class:`StepLog`.

    Returns:
        One log entry per period. Stops early, with zero velocity sent, when a camera has no more
        frames or the servo converges.
    """
    config = config or ServoConfig()
    M = model.n_markers
    servo = Servo(model, np.asarray(target["left"], float), np.asarray(target["right"], float), config)
    finders = {cam: MarkerFinder(markers, M, cam) for cam in ("left", "right")}
    watchdog = Watchdog(config.dt)
    log: list[StepLog] = []
    t0 = time.monotonic()
    for k in range(max_steps):
        t = k * config.dt
        q = np.asarray(robot.read_q(), float)
        frames = []
        for src in (left, right):
            ok, frame = src.read()
            if not ok:
                robot.send_qdot(np.zeros_like(q), config.dt)  # no image, no motion
                return log
            frames.append(_gray(frame))
        pl, pr = predict_images(model, q)  # windows where the (distorting) cameras see the markers
        found = {cam: finders[cam].find(img, p) for cam, img, p in zip(("left", "right"), frames, (pl, pr))}
        cmd = servo.step(q, found["left"], found["right"])
        watchdog.command(cmd.qdot, t)
        robot.send_qdot(watchdog.applied(t, len(q)), config.dt)
        entry = StepLog(q, found["left"], found["right"], cmd.qdot, cmd.error_px, cmd.converged, cmd.reason)
        log.append(entry)
        if on_step is not None:
            on_step(entry)
        if cmd.converged:
            robot.send_qdot(np.zeros_like(q), config.dt)
            break
        if realtime:
            time.sleep(max(0.0, t0 + (k + 1) * config.dt - time.monotonic()))
    return log


def record_trials(left: FrameSource, right: FrameSource, qs: np.ndarray, joints, markers: MarkerSpec,
                  image_size: tuple[int, int], reference_q=None) -> TrialData:
    """Trial data from two videos of trial motions, frame k taken at joint readings ``qs[k]``.

    Discs are followed from frame to frame from their ``markers.seeds`` in the first frames.
    """
    qs = np.asarray(qs, float)
    M = len(markers.ids) if markers.kind == "aruco" else len(markers.seeds["left"])
    finders = {cam: MarkerFinder(markers, M, cam) for cam in ("left", "right")}
    out = {"left": np.full((len(qs), M, 2), np.nan), "right": np.full((len(qs), M, 2), np.nan)}
    for k in range(len(qs)):
        for cam, src in (("left", left), ("right", right)):
            ok, frame = src.read()
            if not ok:
                raise ValueError(f"{cam} video ended after {k} frames, {len(qs)} joint readings given")
            out[cam][k] = finders[cam].find(_gray(frame))
    return TrialData(image_size=tuple(image_size), q=qs, joint=np.asarray(joints, int), left=out["left"],
                     right=out["right"], reference_q=None if reference_q is None else np.asarray(reference_q, float))


class PrintingRobot:
    """A stand-in adapter: integrates the commands and prints them (replace with your robot's)."""

    def __init__(self, q0: np.ndarray) -> None:
        self.q = np.asarray(q0, float).copy()

    def read_q(self) -> np.ndarray:
        return self.q.copy()

    def send_qdot(self, qdot: np.ndarray, dt: float) -> None:
        self.q = self.q + np.asarray(qdot, float) * dt
        print(json.dumps({"qdot": [round(float(v), 5) for v in qdot]}), flush=True)


@dataclass
class Args:
    """Options of the real-rig loop."""

    left: str
    """Left camera: device index (0, 1, ...) or video file."""
    right: str
    """Right camera: device index or video file."""
    model: Path
    """Projective model (projkin-model/1, from projkin calibrate)."""
    target: Path
    """Target images {"left": [[u, v], ...], "right": [...]}."""
    q0: Optional[str] = None
    """Initial joint readings q1,q2,... of the stand-in robot (default: the model's reference)."""
    aruco: Optional[str] = None
    """ArUco dictionary (e.g. DICT_4X4_50); without it, white discs on a dark plate."""
    ids: Optional[str] = None
    """Tag id of each marker, comma-separated (with --aruco)."""
    dt: float = 0.1
    """Control period, seconds."""
    max_steps: int = 200
    """Stop after this many periods."""
    realtime: bool = False
    """Pace the loop at one period per dt (a live robot)."""


def main(args: Args) -> int:
    model = pio.load_model(args.model)
    target_doc = pio.load_json(args.target, "target")
    target = {cam: pio.parse_points(target_doc.get(cam), f"{args.target}: {cam}", model.n_markers)
              for cam in ("left", "right")}
    q0 = (np.array([float(v) for v in args.q0.split(",")]) if args.q0 else
          (model.reference_q if model.reference_q is not None else np.zeros(model.n_joints)))
    if args.aruco:
        markers = MarkerSpec("aruco", dictionary=args.aruco, ids=[int(v) for v in (args.ids or "").split(",") if v])
    else:
        pl, pr = predict_images(model, q0)
        markers = MarkerSpec("blobs", seeds={"left": pl, "right": pr})
    left, right = open_source(args.left), open_source(args.right)
    robot = PrintingRobot(q0)
    log = run_servo(left, right, robot, model, target, markers, config=ServoConfig(dt=args.dt),
                    max_steps=args.max_steps, realtime=args.realtime,
                    on_step=lambda s: print(f"error {s.error_px:.3f} px{' converged' if s.converged else ''}",
                                            file=sys.stderr))
    return 0 if log and log[-1].converged else 1


if __name__ == "__main__":
    import tyro

    sys.exit(main(tyro.cli(Args, description=__doc__)))
