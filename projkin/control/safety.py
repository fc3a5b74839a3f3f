"""What keeps a robot safe whatever the servo answers: joint limits and the speed cap on every
command (`safe_command`), time stamps and joint readings checked line after line (`TimeStamps`),
and a command that goes stale after one period (`Watchdog`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def safe_command(
    q: np.ndarray,
    qdot: np.ndarray,
    dt: float,
    max_qdot: float | None,
    q_lower: np.ndarray | None = None,
    q_upper: np.ndarray | None = None,
) -> np.ndarray:
    """The command a robot may apply: joint limits first, the speed cap last, always.

    The limits cut the step so that one period ends within [q_lower, q_upper] (a reading outside
    them is steered back towards them); the cap then scales the whole vector (keeping its
    direction) so that no component exceeds ``max_qdot``. In that order the cap holds whatever
    the readings: snapping a joint back from outside its limits in one period could otherwise
    ask for any speed. Scaling a step that ends within the limits keeps it within them.

    Args:
        q: (n,) joint readings.
        qdot: (n,) proposed joint velocity; a non-finite one gives zero (stop).
        dt: control period (s).
        max_qdot: speed cap (rad/s or m/s per joint), or None for none.
        q_lower, q_upper: optional (n,) joint limits.

    Returns:
        (n,) joint velocity with every |component| <= max_qdot.
    """
    q = np.asarray(q, dtype=float)
    qdot = np.array(qdot, dtype=float)
    if not np.isfinite(qdot).all() or not np.isfinite(q).all():
        return np.zeros_like(qdot)
    if q_lower is not None or q_upper is not None:
        lo = np.full_like(q, -np.inf) if q_lower is None else np.asarray(q_lower, float)
        hi = np.full_like(q, np.inf) if q_upper is None else np.asarray(q_upper, float)
        qdot = (np.clip(q + dt * qdot, lo, hi) - q) / dt
        if not np.isfinite(qdot).all():
            return np.zeros_like(qdot)
    if max_qdot is not None and qdot.size:
        peak = float(np.max(np.abs(qdot)))
        if peak > max_qdot:
            qdot = qdot * (max_qdot / peak)
        # Rounding of the scaling can overshoot by an ulp: the cap is a promise, so clip too.
        qdot = np.clip(qdot, -max_qdot, max_qdot)
    return qdot


MAX_ABS_TIME = 1e12  # s (~31,700 years): beyond this t + dt == t in floats, or a ns clock sent as s
#: A joint reading that moved farther than this from the previous line's (rad, or m for a
#: prismatic joint) is a glitch, not motion: a revolute reading that wraps round moves 2π.
MAX_JOINT_JUMP = 2 * np.pi + 1.0


@dataclass
class TimeStamps:
    """Checks the optional time stamps ``t`` (s) of a servo's input, line after line.

    A stamp that is not a finite number of seconds of plausible size, or that goes back in time
    (a stale reading delivered late), is refused: that line must be answered with a stop. A
    stamp equal to the previous one is accepted with a warning (a repeated reading). A line whose
    joint readings jumped more than ``max_jump`` from the previous line's (:meth:`check_jump`)
    is refused the same way (docs/safety.md).
    """

    last: float | None = None
    last_q: np.ndarray | None = None
    max_jump: float = MAX_JOINT_JUMP

    def check_jump(self, q) -> None:
        """ValueError when the readings ``q`` (n,) jumped impossibly far since the previous
        line's; the next line is compared with these readings (a robot really moved by hand
        is served again from its second reading there)."""
        q = np.asarray(q, dtype=float)
        last, self.last_q = self.last_q, q.copy()
        if last is None or last.shape != q.shape:
            return
        jump = np.abs(q - last)
        j = int(np.argmax(jump)) if jump.size else 0
        if jump.size and jump[j] > self.max_jump:
            raise ValueError(
                f"q: joint {j} jumped {jump[j]:.4g} since the previous line (more than {self.max_jump:.4g}: "
                "a glitch in the readings, not motion); stopped"
            )

    def check(self, t) -> tuple[float | None, str | None]:
        """(t as a float, or None when there is none, warning or None); ValueError if refused."""
        if t is None:
            return None, None
        if isinstance(t, (bool, np.bool_)) or not isinstance(t, (int, float, np.integer, np.floating)):
            raise ValueError(f"t: expected a time in seconds, got a {type(t).__name__}")
        try:
            v = float(t)
        except OverflowError:  # an integer with hundreds of digits
            raise ValueError(
                f"t: implausible time stamp, an integer of about {int(int(t).bit_length() * 0.30103) + 1} "
                f"digits (expected seconds, |t| <= {MAX_ABS_TIME:g})"
            ) from None
        if not np.isfinite(v):
            raise ValueError(f"t: expected a finite time in seconds, got {v}")
        if abs(v) > MAX_ABS_TIME:
            raise ValueError(f"t: implausible time stamp {v:g} (expected seconds, |t| <= {MAX_ABS_TIME:g})")
        warning = None
        if self.last is not None:
            if v < self.last:
                raise ValueError(
                    f"t: {v!r} is before the previous line's t = {self.last!r} "
                    "(out of order: a stale reading is not served)"
                )
            if v == self.last:
                warning = f"t: {v!r} repeats the previous line's time stamp"
        self.last = v
        return v, warning


@dataclass
class Watchdog:
    """The command a robot may apply now: the last one, while it is younger than one period.

    A late or lost answer must never keep the arm moving on an old velocity, so a command older
    than `period` seconds reads as zero.
    """

    period: float
    qdot: np.ndarray | None = None
    stamp: float = float("-inf")

    def __post_init__(self):
        if not (np.isfinite(self.period) and self.period > 0):
            raise ValueError(f"period: must be a positive number of seconds, got {self.period}")

    def command(self, qdot: np.ndarray, t: float) -> None:
        """Record a new command (n,) issued at time t (s)."""
        self.qdot = np.array(qdot, dtype=float)
        self.stamp = float(t)

    def applied(self, t: float, n_joints: int | None = None) -> np.ndarray:
        """(n,) joint velocity to apply at time t: the last command, or zero if it is stale."""
        if self.qdot is None:
            return np.zeros(0 if n_joints is None else n_joints)
        if t - self.stamp > self.period + 1e-9 or t < self.stamp:
            return np.zeros_like(self.qdot)
        return self.qdot
