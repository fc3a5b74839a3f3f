"""A camera that drifts slowly while the servo runs, and the same servo run twice on it: without
camera tracking and with it (Model ▸ Cameras that move ▸ Compare tracking).

From the same start, on the same target, the same camera turns by `DRIFT_DEG` about its centre
and moves `DRIFT_M` over `DRIFT_PERIODS` servo periods of each run (the same path
both times: a tripod settling, a mount warming up). Without tracking, projkin's servo watches
its cameras (`projkin.control.camera_watch.CameraWatch`, as ``projkin servo`` does): once the
drifting camera's markers stay off the model's prediction it holds the arm still, naming the
camera. With tracking (`projkin.control.camera_watch.WatchedServo`, ``--track-cameras``) the camera
is re-estimated from the servo's own readings as it drifts, its target moved with it, and the
servo goes on to the goal. The two runs are a race (`app.lab.servo.Race`): the second starts
from the first's start, the camera, the model and the target put back as they were.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from app.lab.camera_bump import choose_camera, set_scene
from app.lab.race import race_rows
from app.lab.servo import Race, RaceRun
from app.lab_state import SERVO_METHODS
from app.render import fundamental_from_cameras
from projkin.sim.cameras import rotation

if TYPE_CHECKING:
    from app.lab.engine import Lab

DRIFT_DEG = 1.5  # the camera turns by this much ...
DRIFT_M = 0.015  # ... and moves this far (metres) ...
#: ... over this many servo periods of each run, then stays: while the arm still moves (near the
#: goal a tracker's window holds readings at nearly one configuration, a poor resection).
DRIFT_PERIODS = 40
#: Both runs' servo: projkin's model law at a constant gain, whose run lasts long enough for the
#: drift (the planned gain reaches the goal in a few periods, before the camera has drifted)
#: and spreads the tracker's window of readings along the path (a resection from readings at one
#: configuration is poorly determined).
TRACKING_SERVO = {"method": SERVO_METHODS[0], "gain": "constant", "lam": 0.7}
#: The comparison's runs: projkin's servo watched without tracking, then with tracking.
TRACKING_RUNS = (
    RaceRun("tracking off", {**TRACKING_SERVO, "track_cameras": False}, watch=True),
    RaceRun("tracking on", {**TRACKING_SERVO, "track_cameras": True}),
)


def drift_pose(T0: np.ndarray, axis: np.ndarray, direction: np.ndarray, fraction: float) -> np.ndarray:
    """(4, 4) the camera pose ``T0`` turned by ``fraction`` of `DRIFT_DEG` about ``axis (3,)``
    through its centre and moved ``fraction`` of `DRIFT_M` along the unit ``direction (3,)``."""
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction: expected a number in [0, 1], got {fraction}")
    T = np.array(T0, dtype=float)
    out = T.copy()
    out[:3, :3] = rotation(axis, np.deg2rad(fraction * DRIFT_DEG)) @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + fraction * DRIFT_M * np.asarray(direction, float)
    return out


def outcome(row: dict) -> str:
    """A run's end in words: converged, or held still / stopped and why."""
    n = row["periods"]
    if row["converged"]:
        return f"converged: {row['final_error_px']:.2f} px after {n} periods"
    end = row["end"]
    if "moved?" in end:
        return f"held still after {n} periods: {end}"
    return f"stopped after {n} periods at {row['final_error_px']:.2f} px: {end}"


def tracking_summary(results: dict) -> str:
    """The comparison's status line: each run's outcome."""
    return (
        "Drifting camera, same start and target: "
        + "; ".join(f"{r['method']}: {outcome(r)}" for r in race_rows(results))
        + "."
    )


class CameraDrift:
    """The drifting camera of one lab's tracking comparison.

    Attributes:
        camera: the camera drifting ("left" or "right"), None outside a comparison.
        n_runs: comparisons since the last Reset (seeds each drift's direction).
    """

    def __init__(self, lab: Lab) -> None:
        self.lab = lab
        self.camera: str | None = None
        self.n_runs = 0
        self._race: Race | None = None

    def reset(self) -> None:
        """A new world: nothing drifts."""
        self.camera = None
        self.n_runs = 0
        self._race = None

    @property
    def active(self) -> bool:
        """A comparison's run is servoing (its camera drifts)."""
        servo = self.lab.servo
        return self._race is not None and servo.race is self._race and bool(servo.race_queue)

    def start(self, camera: str | None = None) -> None:
        """Run the comparison: ``camera`` ("left", "right"; None: one at random) drifts."""
        lab = self.lab
        st = lab.state
        rng = np.random.default_rng([st.settings.seed, 26, self.n_runs])  # not lab.rng: targets stay
        camera = choose_camera(camera, rng)
        assert st.model is not None and st.targets is not None  # refused without (preconditions)
        self.n_runs += 1
        self.camera = camera
        self._axis = rng.normal(size=3)
        d = rng.normal(size=3)
        self._direction = d / np.linalg.norm(d)
        self._scene = lab.scene
        self._model = copy.deepcopy(st.model)
        self._targets = st.targets.copy()
        st.tracking = {}
        self._race = Race(list(TRACKING_RUNS), st.tracking, tracking_summary, before_run=self.put_back)
        lab.bumps.moving(camera)
        lab.servo.run_race(self._race)

    def put_back(self) -> None:
        """Before the second run: the camera, the model and the target as the first run found them."""
        lab = self.lab
        st = lab.state
        set_scene(lab, self._scene)
        st.model = copy.deepcopy(self._model)
        st.targets = self._targets.copy()
        st.F = fundamental_from_cameras(st.model.P_left, st.model.P_right)
        lab.bumps.moved = None
        assert self.camera is not None
        lab.bumps.moving(self.camera)

    def advance(self, period: int) -> None:
        """Before servo period ``period`` (0-based) of a comparison's run: the camera where the
        drift has taken it by then (nothing outside a comparison)."""
        if not self.active or self.camera is None:
            return
        lab = self.lab
        key = f"T_world_{self.camera}"
        T = drift_pose(getattr(self._scene.rig, key), self._axis, self._direction, min(period / DRIFT_PERIODS, 1.0))
        rig = dataclasses.replace(lab.scene.rig)
        setattr(rig, key, T)
        set_scene(lab, dataclasses.replace(lab.scene, rig=rig))
