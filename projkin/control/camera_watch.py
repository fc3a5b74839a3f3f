"""Cameras that move while the servo runs (docs/interface.md, "Cameras that move").

The model's markers at every joint reading are known points H(q) M of its frame, so the readings
the servo is given are, period after period, the data of a resection (`projkin.estimation.resection`).
`CameraWatch` looks at them before each step (the resection is `projkin.geometry.resection`):

- without tracking, a camera whose markers all stay off the model's prediction — each by more
  than ``moved_px``, their median several times the other cameras', for ``periods`` periods running —
  is named (``"camera right moved? ..."``) and the arm is held still: its images no longer say
  where the arm is. A bump far enough to be an image jump stops the servo at once; the period's
  answer names the camera then too (`CameraWatch.moved_now`), not the jump;
- with tracking, each camera is resected on a sliding window of the last readings (each
  observation weighted by the model's uncertainty of that prediction), and the new estimate
  replaces the camera only when it explains the window clearly better (the test of
  `projkin reregister`); the camera's targets move with it (the goal's points, triangulated once
  from the targets, projected by the new camera), so the arm still goes where it was asked to.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from projkin.control.config import ServoCommand
from projkin.control.servo import IMAGE_JUMP
from projkin.geometry.camera import camera_lens
from projkin.geometry.resection import MOVED_MIN_PX, MOVED_SIGMAS, camera_observations, clearly_better, project, resect
from projkin.geometry.stereo import triangulate

MOVED_PX = 5.0  # a camera whose markers are this far off the prediction (median) ...
MOVED_FACTOR = 4.0  # ... and this many times more than the others' ...
MOVED_PERIODS = 3  # ... for this many periods running is named
MIN_SEEN = 2  # markers a camera must see for its images to say it moved
WINDOW = 15  # periods of readings a tracked camera is resected from
COVARIANCE_REUSE_RAD = 0.1  # the prediction covariance is recomputed once the arm moved this far


@dataclass
class CameraWatch:
    """Watches (and with ``track``, re-estimates) the cameras of a running `Servo`.

    Args:
        servo: the servo (its model's cameras and its targets are updated in place when tracking);
            a `projkin.control.more_cameras.MultiCameraServo` for more than two cameras.
        track: re-estimate the cameras from the readings (``--track-cameras``).
        window: periods of readings for each resection.
        moved_px: how far off a moved camera's markers are (default max(5 px, 10 σ̂)).
        periods: periods running before a camera is named.
        prior_px: how far (px) a tracked camera may move in one update (`resect`'s prior).
        covariance: ``covariance(q (S, n)) -> (S, 2, M, 2, 2)``, the model's prediction
            covariance of its first two cameras (px², e.g. from its uncertainty block:
            `projkin.estimation.uncertainty.prediction_covariance`), to weigh the observations;
            None: each weighed by the noise alone.
        move_targets: a re-estimated camera's targets move with it (the targets were recorded
            before the camera moved); False keeps them (recorded by the cameras as they are now,
            after the move: they already show the goal where the moved camera sees it).
    """

    servo: object
    track: bool = False
    window: int = WINDOW
    moved_px: float | None = None
    periods: int = MOVED_PERIODS
    prior_px: float = 2.0
    covariance: Callable[[np.ndarray], np.ndarray] | None = None
    move_targets: bool = True
    updates: dict[str, int] = field(default_factory=dict)  # re-estimates taken, per camera

    def __post_init__(self) -> None:
        model = self.servo.model  # type: ignore[attr-defined]
        self.model = model
        self.names = list(model.camera_names)
        u = model.uncertainty
        sigma = float(u.sigma_px) if u is not None else float(model.residual_rms_px)
        self.sigma = sigma if np.isfinite(sigma) else 0.0
        self.off_px = max(MOVED_PX, 10.0 * self.sigma) if self.moved_px is None else float(self.moved_px)
        self.threshold_px = max(MOVED_MIN_PX, MOVED_SIGMAS * self.sigma)
        self._samples: deque = deque(maxlen=max(int(self.window), 2))
        self._off = dict.fromkeys(self.names, 0)
        self._dev: dict[str, float] = {}  # the last period's median deviation per camera (px)
        self._variance_at: tuple[np.ndarray, np.ndarray] | None = None
        self.updates = dict.fromkeys(self.names, 0)
        self.lenses = {name: camera_lens(model, name) for name in self.names}
        # The goal's points in the frame: triangulated once from the (pinhole) targets.
        tl, tr = self.servo.target_left, self.servo.target_right  # type: ignore[attr-defined]
        both = np.isfinite(tl).all(-1) & np.isfinite(tr).all(-1)
        self.goal_points = np.full((model.n_markers, 4), np.nan)
        if both.any():
            self.goal_points[both] = triangulate(model.P_left, model.P_right, tl[both], tr[both])

    def deviation(self, q: np.ndarray, points: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Per camera, the pixel distances (K,) of the K markers it measured (M, 2) to the model's
        prediction at the reading q (n,) (empty for a camera that sees none)."""
        out = {}
        for name in self.names:
            x = points.get(name)
            if x is None:
                out[name] = np.zeros(0)
                continue
            X, seen, _ = camera_observations(self.model, q[None], x[None])
            out[name] = self._distances(self.model.camera(name), name, X, seen)
        return out

    def _distances(self, P: np.ndarray, name: str, X: np.ndarray, x: np.ndarray) -> np.ndarray:
        uv = project(P, X)
        lens = self.lenses[name]
        return np.linalg.norm((uv if lens is None else lens.distort(uv)) - x, axis=1)

    def observe(self, q: np.ndarray, points: dict[str, np.ndarray]) -> str | None:
        """This period's reading q (n,) and measured points per camera (M, 2), before the step:
        a reason to hold the arm still (a camera moved, not tracked), or None."""
        q = np.asarray(q, dtype=float)
        if self.track:
            # (reading, points per camera, the model's prediction variance there: filled when first needed)
            self._samples.append([q.copy(), {n: np.asarray(p, float).copy() for n, p in points.items()}, None])
            self._track()
            return None
        dist = self.deviation(q, points)
        dev = {n: float(np.median(d)) if len(d) else float("nan") for n, d in dist.items()}
        for name in self.names:
            others = [v for n, v in dev.items() if n != name and np.isfinite(v)]
            floor = max(float(np.median(others)) if others else 0.0, 0.25)
            d = dist[name]
            # All its markers off (at least MIN_SEEN of them: one wrong detection is no moved camera).
            off = len(d) >= MIN_SEEN and float(d.min()) > self.off_px and dev[name] > MOVED_FACTOR * floor
            self._off[name] = self._off[name] + 1 if off else 0
        self._dev = dev
        return self._named(self.periods)

    def moved_now(self) -> str | None:
        """The reason naming a camera whose markers were all off the model's prediction in the
        period last observed (while the other cameras agree), however few periods running; None
        when there is none. For a servo that stopped on an image jump that period: the jump is
        that camera's, and the answer says so (docs/interface.md, "Cameras that move")."""
        return None if self.track else self._named(1)

    def _named(self, periods: int) -> str | None:
        suspects = [n for n in self.names if self._off[n] >= periods]
        if not suspects:
            return None
        name = suspects[0]
        runs = self._off[name]
        return (
            f"camera {name} moved? its markers are {self._dev[name]:.1f} px (median) off the model's prediction "
            f"for {runs} period{'' if runs == 1 else 's'} while the other cameras agree; holding still: "
            "re-register it (projkin reregister) or servo with --track-cameras"
        )

    def _weights(self, name: str, seen: np.ndarray) -> np.ndarray:
        """(N,) 1 / the predicted error's standard deviation of each observation of the window
        (the noise and, for the first two cameras with ``covariance``, the prediction's own; each
        reading's computed once)."""
        c = self.names.index(name)
        var = np.full(seen.shape, self.sigma**2 + 0.01)  # (S, M)
        if self.covariance is not None and c < 2:
            for k, sample in enumerate(self._samples):
                if sample[2] is None:
                    sample[2] = self._prediction_variance(sample[0], seen.shape[1])
                var[k] += sample[2][c]
        return 1.0 / np.sqrt(var[seen])

    def _prediction_variance(self, q: np.ndarray, n_markers: int) -> np.ndarray:
        """(2, M) half the trace of the model's prediction covariance at q (px²): the last one
        computed while the arm stays within ``COVARIANCE_REUSE_RAD`` of where it was (it varies
        slowly with q, and costs as much as a resection)."""
        last = self._variance_at
        if last is not None and np.max(np.abs(q - last[0])) < COVARIANCE_REUSE_RAD:
            return last[1]
        assert self.covariance is not None
        try:
            C = self.covariance(q[None])[0]  # (2, M, 2, 2)
            v = 0.5 * np.nan_to_num(np.trace(C, axis1=-2, axis2=-1))
        except (ValueError, np.linalg.LinAlgError):
            v = np.zeros((2, n_markers))
        self._variance_at = (q.copy(), v)
        return v

    def _track(self) -> None:
        if len(self._samples) < 2:
            return
        q = np.stack([s[0] for s in self._samples])
        for name in self.names:
            if any(name not in s[1] for s in self._samples):
                continue
            x = np.stack([s[1][name] for s in self._samples])
            X, xs, config = camera_observations(self.model, q, x)
            if len(X) == 0:
                continue
            P = self.model.camera(name)
            before = float(np.sqrt(np.mean(self._distances(P, name, X, xs) ** 2)))
            if np.isfinite(before) and before < self.threshold_px:
                continue  # the camera still explains the window: nothing to re-estimate
            seen = np.isfinite(x).all(-1)
            try:
                fit = resect(
                    X,
                    xs,
                    config,
                    self.lenses[name],
                    weights=self._weights(name, seen),
                    prior=P,
                    prior_px=self.prior_px,
                    what=name,
                )
            except ValueError:
                continue  # too few markers seen in the window: keep the camera
            if np.isfinite(before) and not clearly_better(before, fit.rms_px, self.sigma):
                continue
            self._replace(name, fit.P)

    def _replace(self, name: str, P: np.ndarray) -> None:
        """The camera ``name`` becomes P: in the model and, for the servo's two cameras, in its
        targets (the goal's points seen by the new camera)."""
        model, servo = self.model, self.servo
        c = self.names.index(name)
        if hasattr(servo, "replace_camera"):  # more than two cameras: every pair with it
            servo.replace_camera(name, P, self.goal_points)
        elif c >= 2:
            model.more_cameras[name] = P
        else:
            setattr(model, "P_left" if c == 0 else "P_right", P)
            if not self.move_targets:
                self.updates[name] += 1
                return
            attr = "target_left" if c == 0 else "target_right"
            target = getattr(servo, attr)
            known = np.isfinite(self.goal_points).all(-1)
            moved = target.copy()
            moved[known] = project(P, self.goal_points[known])
            setattr(servo, attr, moved)
        self.updates[name] += 1


class WatchedServo:
    """A two-camera `Servo` stepped as `projkin servo` steps it: its `CameraWatch` sees each
    period's reading first.

    ``step(q, left, right, t=None, t_image=None)`` holds the arm still (a zero command, the
    watch's reason) when a camera moved and is not tracked; with ``track`` the moved camera is
    re-estimated from the readings (its targets moved with it, the servo's model changed in place)
    and the servo steps on, its reason saying so in the period a camera was re-estimated.

    Args:
        servo: the servo (`projkin.control.servo.Servo`).
        track: re-estimate the cameras (``--track-cameras``).
        covariance, move_targets: as `CameraWatch`'s.
    """

    def __init__(
        self,
        servo,
        *,
        track: bool = False,
        covariance: Callable[[np.ndarray], np.ndarray] | None = None,
        move_targets: bool = True,
    ):
        self.servo = servo
        self.watch = CameraWatch(servo, track=track, covariance=covariance, move_targets=move_targets)

    @property
    def config(self):
        return self.servo.config

    def step(self, q, left, right, t: float | None = None, t_image: float | None = None):
        """The servo's `ServoCommand` for this period (or the watch's hold)."""
        names = self.watch.names
        before = dict(self.watch.updates)
        held = self.watch.observe(np.asarray(q, float), {names[0]: left, names[1]: right})
        if held is not None:
            self.servo.hold()
            return _held_command(self.servo, q, left, right, held)
        cmd = self.servo.step(q, left, right, t=t, t_image=t_image)
        named = self.watch.moved_now() if is_image_jump(cmd) else None
        if named is not None:
            return dataclasses.replace(cmd, reason=named)  # the jump is one camera's: name it
        moved = [n for n in names if self.watch.updates[n] > before.get(n, 0)]
        if moved:
            cmd = dataclasses.replace(cmd, reason=f"{cmd.reason}; camera {', '.join(moved)} re-estimated")
        return cmd


def is_image_jump(cmd) -> bool:
    """Whether the servo's command ``cmd`` stopped the arm on an image jump (zero ``qdot``)."""
    return str(getattr(cmd, "reason", "")).startswith(IMAGE_JUMP) and not np.any(getattr(cmd, "qdot", 0.0))


def _held_command(servo, q, left, right, reason: str):
    """A zero command holding the arm, with the image error of the (pinhole) points to the targets."""
    e = np.stack([left, right]) - np.stack([servo.target_left, servo.target_right])
    used = np.isfinite(e).all(-1)
    rms = float(np.sqrt(np.mean(np.sum(e[used] ** 2, axis=-1)))) if used.any() else float("nan")
    return ServoCommand(np.zeros(len(q)), rms, False, reason=reason)
