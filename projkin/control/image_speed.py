"""What a real camera does in motion, as the servo sees it: when an image was taken, how fast its
markers may move and still be detected, and markers bridged over short losses by the model.

- `ReadingHistory`: the joint readings with their times, so an image exposed before its reading
  (mid-exposure, ``t_image``) is matched with the configuration it shows, not the later reading.
- `ImageSpeedLimit`: the fastest image motion (px per period, over every marker) the detections
  survive: told (``max_image_speed_px``) or learned from the images — markers lost while the
  model says they moved fast and stayed inside the image lower it; sharp detections at speed let
  it creep back up, never past the speed at which markers were lost.
- `LostMarkers`: a marker lost for a few periods while its image moved fast (a loss the speed
  explains) is predicted from the joint reading by the model (its prediction plus the offset it
  had when last seen), within a bound on how long and how far it moved since, instead of ending
  the motion. A marker lost at rest is lost: the servo does not guess.

Every image here is the servo's pinhole image (lens removed), (2, M, 2) for the two cameras.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np


@dataclass
class ReadingHistory:
    """Joint readings ``q (n,)`` at times ``t`` (s), the last ``size`` of them.

    Args:
        size: readings kept.
    """

    size: int = 8
    _t: deque = field(default_factory=deque, repr=False)
    _q: deque = field(default_factory=deque, repr=False)

    def __post_init__(self):
        if int(self.size) != self.size or self.size < 2:
            raise ValueError(f"size: must be an integer >= 2, got {self.size!r}")
        self._t = deque(maxlen=int(self.size))
        self._q = deque(maxlen=int(self.size))

    def add(self, t: float, q: np.ndarray) -> None:
        """Record the reading ``q (n,)`` taken at time ``t``; a new arm (other n) starts afresh."""
        q = np.asarray(q, dtype=float)
        if self._q and self._q[-1].shape != q.shape:
            self.clear()
        if self._t and t <= self._t[-1]:  # a repeated stamp: the newer reading replaces it
            self._t.pop()
            self._q.pop()
        self._t.append(float(t))
        self._q.append(q.copy())

    def clear(self) -> None:
        self._t.clear()
        self._q.clear()

    def q_at(self, t: float) -> np.ndarray:
        """(n,) configuration at time ``t``: linear between the readings around it, the oldest
        reading before them and the newest after (no extrapolation)."""
        if not self._q:
            raise ValueError("q_at: no reading recorded yet")
        times = np.fromiter(self._t, float, len(self._t))
        if t >= times[-1]:
            return self._q[-1].copy()
        if t <= times[0]:
            return self._q[0].copy()
        k = int(np.searchsorted(times, t))
        t0, t1 = times[k - 1], times[k]
        a = (t - t0) / (t1 - t0)
        return (1.0 - a) * self._q[k - 1] + a * self._q[k]


def marker_motion(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """(2, M) px each marker image moved between two predictions (2, M, 2); NaN where unknown."""
    return np.linalg.norm(np.asarray(after, float) - np.asarray(before, float), axis=-1)


@dataclass
class ImageSpeedLimit:
    """The fastest image motion per period (px, the fastest marker) that detection survives.

    Args:
        fixed_px: a limit told by the user (``--max-image-speed``): never learned, never changed.
        learn: learn a limit from losses when none is told.
        min_px: losses while the markers moved less than this per period are not blamed on
            speed (occlusion, the image border), and no limit is learned below it.
        back_off: the new limit after a loss at speed v is ``back_off · v`` (halving: a few
            losses find a blur tolerance anywhere in a wide range).
        grow: after ``grow_after`` periods with every marker found while moving at least 80 %
            of the limit, the limit grows by this factor, never past ``ceiling`` × the slowest
            speed at which markers were lost (a loss there lowers that speed, and so the
            ceiling: it settles just under what detection survives).
        grow_after: see ``grow``.
        ceiling: see ``grow``.
        memory: periods over which each marker's fastest detection is remembered.

    A loss is blamed on speed only when the lost markers moved faster than every marker found
    in the same period and faster than they themselves were found at recently (by 10 %): blur
    takes the fastest markers first, while a flaky detection (a grazing view, a marker lost at
    rest too) loses a marker at speeds it survived before.
    """

    fixed_px: float | None = None
    learn: bool = True
    min_px: float = 4.0
    back_off: float = 0.5
    grow: float = 1.25
    grow_after: int = 2
    ceiling: float = 0.85
    memory: int = 10
    limit_px: float = float("inf")
    slowest_loss_px: float = float("inf")
    losses: int = 0
    _fast_ok: int = field(default=0, repr=False)
    _found: deque = field(default_factory=deque, repr=False)  # (2, M) speeds markers were found at

    def __post_init__(self):
        if self.fixed_px is not None:
            if not (np.isfinite(self.fixed_px) and self.fixed_px > 0):
                raise ValueError(f"max_image_speed_px: must be a positive number, got {self.fixed_px!r}")
            self.limit_px = float(self.fixed_px)
        if not 0 < self.back_off < 1 or not self.grow >= 1 or not self.min_px > 0 or not 0 < self.ceiling <= 1:
            raise ValueError("ImageSpeedLimit: needs 0 < back_off < 1, grow >= 1, min_px > 0 and 0 < ceiling <= 1")
        self._found = deque(maxlen=max(1, int(self.memory)))

    def observe(self, moved_px: np.ndarray, expected: np.ndarray, seen_now: np.ndarray, inside_now: np.ndarray) -> bool:
        """Learn from one period; True when markers were lost to speed this period.

        Args:
            moved_px: (2, M) each marker's image motion over the last period (px), from the
                joint readings (the speed the images were taken at, whatever was commanded).
            expected: (2, M) bool, detected (or bridged) in the last period's images.
            seen_now: (2, M) bool, detected in this period's images.
            inside_now: (2, M) bool, predicted well inside this period's images and in front
                of the camera (so a loss is not the image border's).
        """
        moved = np.where(np.isfinite(moved_px), moved_px, 0.0)
        tracked = expected & inside_now
        if not tracked.any():
            return False
        speed = float(moved[tracked].max())
        found = tracked & seen_now
        fast_found = float(moved[found].max()) if found.any() else 0.0
        if self._found and self._found[-1].shape == moved.shape:
            survived = np.max(np.stack(self._found), axis=0)  # (2, M) each marker's fastest detection
        else:
            self._found.clear()
            survived = np.zeros(moved.shape)
        self._found.append(np.where(found, moved, 0.0))
        lost = tracked & ~seen_now & (moved >= self.min_px) & (moved > 1.1 * fast_found) & (moved > 1.1 * survived)
        if self.fixed_px is not None or not self.learn:
            return bool(lost.any())
        if lost.any():
            v = float(moved[lost].min())  # the slowest marker blur took
            self.losses += 1
            self.slowest_loss_px = min(self.slowest_loss_px, v)
            self.limit_px = max(self.min_px, min(self.limit_px, self.back_off * v))
            self._fast_ok = 0
            return True
        if not (tracked & ~seen_now).any() and np.isfinite(self.limit_px) and speed >= 0.8 * self.limit_px:
            self._fast_ok += 1
            if self._fast_ok >= self.grow_after:
                self._fast_ok = 0
                self.limit_px = min(self.limit_px * self.grow, self.ceiling * self.slowest_loss_px)
        return False

    def scale(self, predicted_px: float) -> float:
        """Factor (≤ 1) for a command whose fastest marker would move ``predicted_px`` a period."""
        if not np.isfinite(self.limit_px) or not np.isfinite(predicted_px) or predicted_px <= self.limit_px:
            return 1.0
        return self.limit_px / predicted_px


@dataclass
class LostMarkers:
    """Markers lost for a period or two, predicted from the joint reading by the model.

    A marker last detected ``k ≤ max_periods`` periods ago, whose model image has moved between
    ``min_px`` and ``max_px`` since, is put where the model predicts it now plus the offset
    (measured − model) it had when last seen: the model's own prediction corrected by what the
    images last said.

    Args:
        max_periods: longest loss bridged, in periods (0: none).
        max_px: longest image motion since the last detection that is bridged (px).
        min_px: shortest: a marker that barely moved was not lost to speed (px).
    """

    max_periods: int = 3
    max_px: float = 300.0
    min_px: float = 4.0
    _offset: np.ndarray | None = field(default=None, repr=False)  # (2, M, 2) measured − model
    _model: np.ndarray | None = field(default=None, repr=False)  # (2, M, 2) model at last seen
    _age: np.ndarray | None = field(default=None, repr=False)  # (2, M) periods since seen

    def __post_init__(self):
        if int(self.max_periods) != self.max_periods or not 0 <= self.max_periods <= 10:
            raise ValueError(f"max_periods: must be an integer from 0 to 10, got {self.max_periods!r}")
        if not (np.isfinite(self.max_px) and self.max_px >= 0):
            raise ValueError(f"max_px: must be a non-negative number, got {self.max_px!r}")

    def reset(self) -> None:
        self._offset = self._model = self._age = None

    def fill(self, measured: np.ndarray, model_now: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(images (2, M, 2) with bridged markers filled in, bridged (2, M) bool).

        Args:
            measured: (2, M, 2) this period's detections, NaN where lost.
            model_now: (2, M, 2) the model's prediction at the configuration the images show.
        """
        measured = np.asarray(measured, float)
        model_now = np.asarray(model_now, float)
        seen = np.isfinite(measured).all(-1)
        if self._age is None or self._offset is None or self._model is None or self._age.shape != seen.shape:
            self._offset = np.full(measured.shape, np.nan)
            self._model = np.full(measured.shape, np.nan)
            self._age = np.full(seen.shape, np.inf)
        out = measured.copy()
        bridged = np.zeros_like(seen)
        if self.max_periods > 0:
            age = self._age + 1
            moved = np.linalg.norm(model_now - self._model, axis=-1)
            ok = (
                ~seen
                & (age <= self.max_periods)
                & np.isfinite(moved)
                & (moved <= self.max_px)
                & (moved >= self.min_px)
                & np.isfinite(model_now).all(-1)
                & np.isfinite(self._offset).all(-1)
            )
            out[ok] = model_now[ok] + self._offset[ok]
            bridged = ok
        # Only real detections become the reference of later bridges.
        fresh = seen & np.isfinite(model_now).all(-1)
        self._offset[fresh] = measured[fresh] - model_now[fresh]
        self._model[fresh] = model_now[fresh]
        self._age = np.where(fresh, 0.0, self._age + 1)
        return out, bridged


@dataclass
class ImageLag:
    """How far behind its joint reading an image shows the arm, learned from the images.

    A blurred image shows each marker where it was mid-exposure, a camera may expose before the
    joint reading is taken: the measured marker then sits ``τ`` periods behind the model's
    prediction at the reading, along its image motion: ``s − ŝ(q) ≈ −τ v`` with ``v`` the image
    motion over the last period from the readings. ``τ`` is the least-squares fit of that over
    the recent periods in which the markers moved at least ``min_px``; static model errors and
    noise do not correlate with the motion and average out.

    Args:
        window: periods of evidence kept.
        min_px: periods whose fastest marker moved less than this (px) carry no evidence.
        min_periods: periods of evidence before the estimate is used (until then 0).
        max_lag: the estimate is clipped to [0, max_lag] periods.
    """

    window: int = 12
    min_px: float = 2.0
    min_periods: int = 3
    max_lag: float = 2.0
    _rv: deque = field(default_factory=deque, repr=False)
    _vv: deque = field(default_factory=deque, repr=False)

    def __post_init__(self):
        if int(self.window) != self.window or self.window < 1:
            raise ValueError(f"window: must be a positive integer, got {self.window!r}")
        self._rv = deque(maxlen=int(self.window))
        self._vv = deque(maxlen=int(self.window))

    @property
    def periods(self) -> float:
        """The lag in periods (0 until enough evidence)."""
        if len(self._vv) < self.min_periods:
            return 0.0
        vv = float(np.sum(self._vv))
        return float(np.clip(-float(np.sum(self._rv)) / vv, 0.0, self.max_lag)) if vv > 0 else 0.0

    def observe(self, residual: np.ndarray, motion: np.ndarray) -> None:
        """One period's evidence.

        Args:
            residual: (2, M, 2) measured − the model's prediction at the joint reading (px),
                NaN where not detected.
            motion: (2, M, 2) each marker's image motion over the last period (px), from the
                readings.
        """
        ok = np.isfinite(residual).all(-1) & np.isfinite(motion).all(-1)
        if not ok.any() or float(np.linalg.norm(motion[ok], axis=-1).max()) < self.min_px:
            return
        r, v = residual[ok], motion[ok]
        self._rv.append(float(np.sum(r * v)))
        self._vv.append(float(np.sum(v * v)))
