"""How the arm responds to the servo's commands, measured from its own joint readings.

A real arm applies a velocity command late (bus and trajectory-generator latency) and not at
once (its drives have a bandwidth). A servo that ignores the motion still in flight commands the
same correction again and again, overshoots, and with two periods of latency at a high gain it
never settles. ``MotionResponse`` learns, from the commands the servo sent and the joint readings
that followed, the fraction of a command that shows up in each later period: the measured motion
of period k is modelled as ``Δq_k ≈ Σ_l w_l dt q̇_{k−l}`` (l = 0 … max_lag, w ≥ 0, non-negative
least squares over a sliding window). What is still to come from the commands already sent,
``Σ_{j≥1} (Σ_{l≥j} w_l) dt q̇_{k−j}``, is where the arm will be when the next command acts: the
servo plans from there (a Smith predictor with the delay measured instead of told).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import nnls


@dataclass
class MotionResponse:
    """Per-period response of the arm to the servo's velocity commands.

    Args:
        dt: control period (s).
        max_lag: longest latency considered, in periods.
        window: periods of history the estimate uses.
        min_motion: least commanded travel (rad, summed over the window) before the data are
            trusted; until then the arm is taken to follow at once (w = [1, 0, …]).
        fixed_lag: a known latency in periods: w is then that pure delay, never estimated.
    """

    dt: float
    max_lag: int = 3
    window: int = 30
    min_motion: float = 0.02
    fixed_lag: int | None = None
    _q: deque = field(default_factory=deque, repr=False)
    _u: deque = field(default_factory=deque, repr=False)
    _w: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self):
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt: must be a positive number, got {self.dt!r}")
        if int(self.max_lag) != self.max_lag or self.max_lag < 0:
            raise ValueError(f"max_lag: must be a non-negative integer, got {self.max_lag!r}")
        if self.fixed_lag is not None and (int(self.fixed_lag) != self.fixed_lag or self.fixed_lag < 0):
            raise ValueError(f"latency periods: must be a non-negative integer, got {self.fixed_lag!r}")
        if self.fixed_lag is not None:
            self.max_lag = max(self.max_lag, int(self.fixed_lag))
        self._q = deque(maxlen=self.window + self.max_lag + 1)
        self._u = deque(maxlen=self.window + self.max_lag + 1)

    @property
    def weights(self) -> np.ndarray:
        """(max_lag + 1,) fraction of a command's displacement seen 0, 1, … periods later."""
        if self.fixed_lag is not None:
            w = np.zeros(self.max_lag + 1)
            w[int(self.fixed_lag)] = 1.0
            return w
        if self._w is None:
            w = np.zeros(self.max_lag + 1)
            w[0] = 1.0
            return w
        return self._w

    def record(self, q: np.ndarray, qdot: np.ndarray) -> None:
        """The reading ``q (n,)`` a step was given and the command ``qdot (n,)`` it sent."""
        q = np.asarray(q, dtype=float)
        if self._q and self._q[-1].shape != q.shape:  # another arm: start afresh
            self.reset()
        self._q.append(q.copy())
        self._u.append(np.asarray(qdot, dtype=float).copy())
        if self.fixed_lag is None:
            self._estimate()

    def reset(self) -> None:
        """Forget the history (after a pause, or when the robot was moved by hand)."""
        self._q.clear()
        self._u.clear()
        self._w = None

    def last_command(self) -> np.ndarray | None:
        """(n,) the last command recorded, or None."""
        return self._u[-1].copy() if self._u else None

    def in_flight(self, q: np.ndarray | None = None) -> np.ndarray:
        """(n,) joint displacement still to come from the commands already sent.

        Args:
            q: (n,) the new reading. Until the response is measured, it gives the prior: of all
                the commands sent so far, whatever the readings do not show yet is still to come
                (so a late arm is not commanded twice while the estimate builds).
        """
        if not self._u:
            return np.zeros(0)
        u = list(self._u)
        if self._w is None and self.fixed_lag is None and q is not None and np.shape(q) == u[-1].shape:
            sent = self.dt * np.sum(u, axis=0)
            moved = np.asarray(q, dtype=float) - self._q[0]
            # Per joint, the part of what was sent that has not shown up, never beyond it, and
            # never more than the last max_lag + 1 commands: an older one has acted or never will.
            rest = np.where(np.sign(sent) * (sent - moved) > 0, sent - moved, 0.0)
            recent = self.dt * np.sum(u[-(self.max_lag + 1) :], axis=0)
            return np.where(
                np.abs(rest) > np.abs(recent), np.where(np.sign(rest) == np.sign(recent), recent, 0.0), rest
            )
        w = self.weights
        tail = np.r_[np.cumsum(w[::-1])[::-1], 0.0]  # tail[j] = Σ_{l≥j} w_l
        out = np.zeros_like(u[-1])
        # u[-1] was sent one reading ago: of it, only the share w_0 is in the new reading; of
        # u[-j], the shares w_0 … w_{j-1}. What remains is tail[j].
        for j in range(1, min(len(w), len(u)) + 1):
            out += tail[j] * self.dt * u[-j]
        return out

    def _estimate(self) -> None:
        L = self.max_lag
        q, u = np.array(self._q), np.array(self._u)
        K = len(q) - 1  # periods with a measured motion Δq_k = q_{k+1} - q_k
        if K - L < 3:
            return
        ks = np.arange(L, K)
        if np.sum(np.abs(u[ks - 0]).max(axis=1)) * self.dt < self.min_motion:
            return  # not enough motion to tell anything
        dq = q[ks + 1] - q[ks]  # (k, n)
        A = np.stack([self.dt * u[ks - lag] for lag in range(L + 1)], axis=-1)  # (k, n, L+1)
        w, _ = nnls(A.reshape(-1, L + 1), dq.reshape(-1))
        if 0.5 <= w.sum() <= 1.5:  # a plausible response; otherwise keep the last estimate
            self._w = w
