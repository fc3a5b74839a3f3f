"""A camera knocked out of place, and its re-registration (docs/method.md §12).

*Bump a camera* turns one of the lab's simulated cameras by a few degrees about its centre and
shifts it by a few centimetres (`projkin.sim.cameras.bumped`): the images and the simulator's
ground truth follow it, the model does not, so its predictions (cyan) drift off the detected
markers (green), and a target set before the bump is the old camera's. *Re-register cameras*
fits the cameras anew from the views the lab has taken since the bump — the detections and
joint readings of every capture: the goal's view of a target, the servo's periods — by one
resection each (`projkin.estimation.resection.reregister`): the arm's operators and markers are
kept, no trial motion is needed; a target set before the bump moves with the camera
(`projkin.estimation.resection.moved_targets`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from app.lab_state import Frame
from app.render import CameraView, fundamental_from_cameras
from projkin.estimation.resection import moved_targets, reregister
from projkin.sim.cameras import bumped
from projkin.trials import TrialData

if TYPE_CHECKING:
    from app.lab.engine import Lab

BUMP_DEG = 3.0  # a knocked tripod: the camera turned by this much ...
BUMP_M = 0.03  # ... and moved by this much (metres)
MAX_VIEWS = 300  # captures kept for a re-registration (the latest)
CAMERAS = ("left", "right")


def choose_camera(camera: str | None, rng: np.random.Generator) -> str:
    """``camera`` ("left" or "right") checked, or one of them drawn from ``rng`` when None."""
    if camera is None:
        return CAMERAS[int(rng.integers(2))]
    if camera not in CAMERAS:
        raise ValueError(f"camera: expected 'left' or 'right', got {camera!r}")
    return camera


def set_scene(lab: Lab, scene) -> None:
    """The lab's world becomes ``scene`` (a camera moved): the renderer's views follow."""
    lab.scene = scene
    rig = scene.rig
    lab.views = (
        CameraView(rig.K_left, rig.T_world_left, rig.image_size),
        CameraView(rig.K_right, rig.T_world_right, rig.image_size),
    )
    lab.pipeline.views_changed()


def prediction_error_px(frame: Frame) -> float:
    """Median pixel distance between a frame's predictions and detections (NaN when none)."""
    d = np.linalg.norm(frame.predictions - frame.detections, axis=-1)
    d = d[np.isfinite(d)]
    return float(np.median(d)) if d.size else float("nan")


@dataclass
class BumpReport:
    """A bump: the camera, and the median px off the predictions after it, per camera (2,)."""

    camera: str
    off_px: list[float]


@dataclass
class ReregisterReport:
    """A re-registration: what `projkin.estimation.resection.Reregistration` found (``moved``,
    ``residual_px``, ``n_points``), from views at ``n_configurations`` readings; the median px off
    the predictions ``before`` and ``after``; the servo ``log`` of that moment (a later run is new)."""

    moved: list[str]
    residual_px: dict[str, tuple[float | None, float]]
    n_points: dict[str, int]
    n_configurations: int
    before: float
    after: float
    log: Any


class CameraBumps:
    """The lab's bumped camera and the views it has seen since (:meth:`note`, every capture).

    Attributes:
        moved: the camera bumped and not re-registered since (None: the model's cameras are where
            the cameras are, as far as the lab moved them).
        n_bumps: bumps since the last Reset (seeds each bump's direction).
        last_bump: the last bump (for the lesson's answers), None before one.
        last_fit: the last re-registration, None before one.
    """

    def __init__(self, lab: Lab) -> None:
        self.lab = lab
        self.moved: str | None = None
        self.n_bumps = 0
        self.last_bump: BumpReport | None = None
        self.last_fit: ReregisterReport | None = None
        self._old_targets: np.ndarray | None = None  # the target of the cameras as the model has them
        self._views: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=MAX_VIEWS)

    def reset(self) -> None:
        """A new world: nothing bumped, nothing seen."""
        self.moved = None
        self.n_bumps = 0
        self.last_bump = self.last_fit = None
        self._old_targets = None
        self._views.clear()

    def note(self, frame: Frame) -> None:
        """Keep a capture's joint reading and detections (views before a bump are dropped by it)."""
        if np.isfinite(frame.detections).any():
            self._views.append((np.array(frame.q, float), np.array(frame.detections, float)))

    @property
    def n_configurations(self) -> int:
        """Distinct joint readings among the views kept."""
        if not self._views:
            return 0
        return len(np.unique(np.round(np.stack([q for q, _ in self._views]), 6), axis=0))

    def observations(self) -> TrialData:
        """The views kept as `projkin.trials.TrialData` (samples taken anywhere: joint -1)."""
        lab = self.lab
        q = np.stack([q for q, _ in self._views])
        det = np.stack([d for _, d in self._views])
        return TrialData(
            image_size=lab.image_size,
            q=q,
            joint=np.full(len(q), -1),
            left=det[:, 0],
            right=det[:, 1],
            camera_names=list(lab.state.model.camera_names[:2]) if lab.state.model is not None else list(CAMERAS),
        )

    def bump(self, camera: str | None = None) -> None:
        """Bump ``camera`` ("left", "right"; None: one of them at random) by `BUMP_DEG` and
        `BUMP_M` in a random direction; the renderer's views follow, the model stays."""
        lab = self.lab
        st = lab.state
        rng = np.random.default_rng([st.settings.seed, 25, self.n_bumps])  # not lab.rng: targets stay
        camera = choose_camera(camera, rng)
        self.n_bumps += 1
        set_scene(lab, bumped(lab.scene, camera, BUMP_DEG, BUMP_M, rng))
        self.moving(camera)
        st.frame = lab.capture(st.q)
        d = np.linalg.norm(st.frame.predictions - st.frame.detections, axis=-1)
        off = [float(np.nanmedian(d[c])) if np.isfinite(d[c]).any() else float("nan") for c in range(2)]
        self.last_bump = BumpReport(camera, off)
        st.status = (
            f"Camera {camera} bumped ({BUMP_DEG:g}° and {100 * BUMP_M:g} cm): the model's predictions are "
            f"{prediction_error_px(st.frame):.1f} px off the detected markers. Once the cameras have seen the "
            "arm at another configuration (press Random target), press Re-register cameras"
        )
        lab.changed()

    def moving(self, camera: str) -> None:
        """Camera ``camera`` moved (bumped, or drifting) and the model does not know: the views
        seen before are dropped, a target set now is the cameras' the model has."""
        if self.moved is None:  # a target set now was seen by the cameras the model has
            self._old_targets = self.lab.state.targets
        self.moved = camera
        self._views.clear()  # what the cameras saw before no longer holds for the moved one

    @property
    def target_after_bump(self) -> bool:
        """The target was set since a bump not yet re-registered: the moved camera's image of the
        goal as it is now (a tracker must not move it)."""
        st = self.lab.state
        return self.moved is not None and st.targets is not None and st.targets is not self._old_targets

    def tracked(self, targets: np.ndarray, names: list[str]) -> None:
        """A tracked servo re-estimated cameras ``names`` of the lab's model (in place) and moved
        the targets (2, M, 2) with them: the lab's targets, epipolar geometry and metric report
        follow."""
        st = self.lab.state
        st.targets = np.array(targets, float)
        if st.model is not None:
            st.F = fundamental_from_cameras(st.model.P_left, st.model.P_right)
        self.moved = None
        self._old_targets = None
        self.lab.fitter.cameras_moved(names)

    def reregister(self) -> None:
        """Fit the moved cameras anew from the views kept (`projkin.estimation.resection.reregister`)."""
        lab = self.lab
        st = lab.state
        assert st.model is not None  # refused without a model (preconditions)
        before = prediction_error_px(st.frame) if st.frame is not None else float("nan")
        n_configurations = self.n_configurations
        result = reregister(st.model, self.observations())
        if st.targets is not None and st.targets is self._old_targets:
            # Recorded by the cameras before the bump: the goal as the re-registered cameras see it.
            st.targets = np.stack(moved_targets(st.model, result.model, st.targets[0], st.targets[1]))
        self._old_targets = None
        st.model = result.model
        st.F = fundamental_from_cameras(result.model.P_left, result.model.P_right)
        self.moved = None
        st.frame = lab.capture(st.q)
        after = prediction_error_px(st.frame)
        self.last_fit = ReregisterReport(
            list(result.moved), dict(result.residual_px), dict(result.n_points), n_configurations, before, after, st.log
        )
        if result.moved:
            lab.fitter.cameras_moved(list(result.moved))
            fits = ", ".join(
                f"camera {n}: RMS {result.residual_px[n][0]:.2f} → {result.residual_px[n][1]:.2f} px "
                f"over {result.n_points[n]} marker images"
                for n in result.moved
            )
            st.status = (
                f"Re-registered {fits} (one resection, the arm's model kept). The predictions are "
                f"{after:.2f} px off the detected markers (were {before:.1f} px)"
            )
        else:
            st.status = (
                f"No camera moved: every camera's markers are where the model predicts ({after:.2f} px off the "
                "detected markers); the model is kept"
            )
        lab.changed()
