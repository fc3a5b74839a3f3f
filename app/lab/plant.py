"""The plant: the arm's joint controller, seen through the cameras. Each servo period integrates
the velocity command over ``dt``; with the real camera the command acts ``latency_periods``
periods late (a queue of commands in flight) and the images are exposed over the end of the
period's motion (motion blur), stamped mid-exposure."""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from app.lab.engine import Lab


class Plant:
    """The joint controller of one lab's arm, one servo period at a time."""

    def __init__(self, lab: Lab) -> None:
        self.lab = lab

    def reset(self) -> None:
        """The arm at rest at the current configuration, no command in flight, the clock at 0."""
        lab = self.lab
        n = lab.robot.n_joints
        latency = 0 if lab.camera is None else lab.camera.latency_periods
        self._in_flight: deque = deque(np.zeros(n) for _ in range(latency))
        self._motion = (lab.state.q.copy(), np.zeros(n))  # the last period's start and velocity
        self._clock = 0.0  # the joint reading's time (s)

    def exposure(self) -> np.ndarray | None:
        """(S, n) configurations the arm passed through while the real camera's shutter was open
        (the end of the last period's motion), or None: a sharp image at the reading."""
        lab = self.lab
        if lab.camera is None:
            return None
        q0, v = self._motion
        if not np.any(v):
            return None
        offsets = lab.camera.exposure_offsets(lab.state.settings.dt)
        return np.clip(q0 + offsets[:, None] * v, lab.robot.q_lower, lab.robot.q_upper)

    def times(self) -> tuple[float, float] | tuple[()]:
        """``(t, t_image)`` of this period: the joint reading's time and the images'
        (mid-exposure); ``()`` without the real camera."""
        lab = self.lab
        if lab.camera is None:
            return ()
        dt = lab.state.settings.dt
        t = self._clock
        return t, t - dt + float(lab.camera.exposure_offsets(dt).mean())

    def integrate(self, qdot: np.ndarray) -> None:
        """One servo period of the robot's joint controller: the velocity command integrated
        (the real camera's: the command of ``latency_periods`` periods ago)."""
        lab = self.lab
        st, dt = lab.state, lab.state.settings.dt
        if lab.camera is None:
            st.q = np.clip(st.q + qdot * dt, lab.robot.q_lower, lab.robot.q_upper)
            return
        self._in_flight.append(np.array(qdot, float))
        v = self._in_flight.popleft()
        self._motion = (st.q.copy(), v)
        st.q = np.clip(st.q + v * dt, lab.robot.q_lower, lab.robot.q_upper)
        self._clock += dt
