"""A plant whose cameras blur and whose commands arrive late, on marker points (no rendering).

What a real camera does in motion, at the level of the marker points a detector reports: the
shutter is open over the last ``exposure`` fraction of each period, so a blurred marker is seen
at the mean of its positions over the exposure (mid-exposure, behind the joint reading), and a
marker whose image sweeps more than ``detect_max_px`` during the exposure is lost (a tag blurred
past decoding). Commands act ``latency_periods`` late, each joint at most ``max_joint_speed``.
It is the quick twin of the rendered `projkin.sim.real_camera` plant: a `projkin.baselines.ScenePlant`
(``read``, ``command``, ``true_images``, ``q``) with the reading's time ``t`` and its images' time
``t_image``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from projkin.baselines.plant import ScenePlant


@dataclass
class BlurPlant(ScenePlant):
    """Kinematic joints with command latency, cameras with motion blur, on a simulated scene.

    Args (besides `ScenePlant`'s scene, q, dt, sigma, max_joint_speed, rng):
        exposure: fraction of each period the shutter is open, at its end (0: sharp, at the
            reading).
        detect_max_px: a marker whose image moves more than this during the exposure is lost;
            inf: never.
        latency_periods: periods between a command and its action.
        sub_steps: positions averaged over the exposure.
        t: the clock (s) at the start.
    """

    exposure: float = 0.3
    detect_max_px: float = 6.0
    latency_periods: int = 1
    sub_steps: int = 8
    t: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        if not 0.0 <= self.exposure <= 1.0:
            raise ValueError(f"exposure: must be a fraction of the period from 0 to 1, got {self.exposure!r}")
        if not self.detect_max_px > 0:
            raise ValueError(f"detect_max_px: must be positive, got {self.detect_max_px!r}")
        if int(self.latency_periods) != self.latency_periods or self.latency_periods < 0:
            raise ValueError(f"latency_periods: must be a non-negative integer, got {self.latency_periods!r}")
        if int(self.sub_steps) != self.sub_steps or self.sub_steps < 2:
            raise ValueError(f"sub_steps: must be an integer >= 2, got {self.sub_steps!r}")
        self._pending: deque[np.ndarray] = deque(np.zeros(self.q.size) for _ in range(int(self.latency_periods)))
        self._q_start = self.q.copy()  # configuration at the start of the last period
        self.t_image = self.t
        self.lost = 0  # marker images lost to blur so far

    def _q_at(self, a: float) -> np.ndarray:
        """Configuration at fraction a of the last period (constant velocity within it)."""
        return self._q_start + a * (self.q - self._q_start)

    def read(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q (n,), left (M, 2), right (M, 2)): the reading at the period's end, the blurred
        marker images exposed over its last ``exposure``, NaN where lost."""
        if self.exposure == 0.0:
            self.t_image = self.t
            return super().read()
        fractions = np.linspace(1.0 - self.exposure, 1.0, int(self.sub_steps))
        tracks = np.stack([np.stack(self.scene.observe(self._q_at(a))) for a in fractions])  # (k, 2, M, 2)
        mean = tracks.mean(axis=0)
        sweep = np.linalg.norm(tracks[-1] - tracks[0], axis=-1)  # (2, M) px during the exposure
        lost = ~(sweep <= self.detect_max_px)
        self.lost += int((lost & np.isfinite(mean).all(-1)).sum())
        mean[lost] = np.nan
        if self.sigma > 0:
            mean = mean + self.rng.normal(0.0, self.sigma, mean.shape)
        self.t_image = self.t - 0.5 * self.exposure * self.dt
        return self.q.copy(), mean[0], mean[1]

    def command(self, qdot) -> None:
        """Queue the command; the one due now moves the arm for one period."""
        qdot = np.asarray(qdot, dtype=float)
        if qdot.shape != self.q.shape or not np.isfinite(qdot).all():
            raise ValueError(f"qdot: expected {self.q.size} finite numbers, got shape {qdot.shape}")
        self._pending.append(qdot.copy())
        self._q_start = self.q.copy()
        super().command(self._pending.popleft())
        self.t += self.dt
