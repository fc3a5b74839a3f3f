"""How a live lab's camera images degrade when the server is crowded, and recover when it is not.

Many labs on one server share its cores: a realistic stereo pair that takes 60 ms alone takes
ten times as long with ten labs rendering. Rather than let every lab's servo crawl, each lab
steps down one level at a time — realistic images rendered smaller (then scaled up for the
detector and the display), then the flat renderer — when its stereo pairs take longer than a
frame-time budget, and steps back up when the level above would fit the budget again.

The only signal is the wall-clock time of this lab's own stereo pairs: it includes every other
lab's load on the shared cores, which is what matters. The level above is judged by the cost
ratio between the two levels, measured when the lab stepped down (the pair times just before
and just after), so no renderer's speed is assumed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: The levels, best first: realistic at full size, realistic rendered smaller, flat.
LEVELS = ("realistic", "realistic, smaller", "flat")
#: Size of the smaller realistic images relative to the cameras' (a quarter of the pixels).
REDUCED_SCALE = 0.5

_WHY = {
    1: "the server is busy: realistic images are rendered at half size",
    2: "the server is busy: flat images (white discs on black) instead of realistic ones",
}


@dataclass
class RenderPolicy:
    """Chooses the rendering level of one lab from the times of its stereo pairs.

    Attributes:
        budget_s: a stereo pair may take this long (running median of ``window`` pairs).
        window: pairs per median.
        recover_margin: step up once the level above is predicted to take less than this
            fraction of the budget (room so that the lab does not step straight back down).
        hold_s: time at a level before stepping up; doubled at every step up that had to be
            taken back (at most ``max_hold_s``), halved back once a level holds.
        level: index into :data:`LEVELS`.
    """

    budget_s: float
    window: int = 5
    recover_margin: float = 0.6
    hold_s: float = 5.0
    max_hold_s: float = 120.0
    level: int = 0
    _times: list = field(default_factory=list)
    _ratio: dict = field(default_factory=dict)  # level -> pair time at level - 1 / at level
    _drop_median: float | None = None  # median at the level just left (for the ratio)
    _since: float | None = None  # when the level was entered
    _stepped_up_at: float | None = None

    def __post_init__(self) -> None:
        if not self.budget_s > 0:
            raise ValueError(f"budget_s must be > 0, got {self.budget_s}")
        if self.window < 1:
            raise ValueError(f"window must be >= 1, got {self.window}")

    @property
    def name(self) -> str:
        return LEVELS[self.level]

    @property
    def notice(self) -> str:
        """What the lab's status says about its images ("" at full quality)."""
        return _WHY.get(self.level, "")

    def observe(self, seconds: float, now: float) -> str | None:
        """Record one stereo pair's time; returns a notice when the level changed, else None."""
        if self._since is None:
            self._since = now
        self._times = (self._times + [float(seconds)])[-self.window :]
        if len(self._times) < self.window:
            return None
        med = float(np.median(self._times))
        if self._drop_median is not None:  # first full window after stepping down: the ratio
            self._ratio[self.level] = max(self._drop_median / max(med, 1e-9), 1.0)
            self._drop_median = None
        if med > self.budget_s and self.level < len(LEVELS) - 1:
            if self._stepped_up_at is not None and now - self._stepped_up_at < 2 * self.hold_s:
                self.hold_s = min(2 * self.hold_s, self.max_hold_s)  # the step up did not hold
            self._drop_median = med
            return self._enter(
                self.level + 1,
                now,
                f"stereo pairs took {med:.2f} s (budget {self.budget_s:.2f} s): {_WHY[self.level + 1]}",
            )
        ratio = self._ratio.get(self.level)
        if (
            self.level > 0
            and ratio is not None
            and now - self._since >= self.hold_s
            and med * ratio < self.recover_margin * self.budget_s
        ):
            self._stepped_up_at = now
            self._ratio.pop(self.level, None)  # measured anew at the next step down
            text = (
                f"the server has room again: back to {LEVELS[self.level - 1]} images "
                f"(expected {med * ratio:.2f} s per pair, budget {self.budget_s:.2f} s)"
            )
            return self._enter(self.level - 1, now, text)
        if self._stepped_up_at is not None and now - self._stepped_up_at > 4 * self.hold_s:
            self.hold_s = max(self.hold_s / 2, 1.0)  # the last step up held
            self._stepped_up_at = None
        return None

    def _enter(self, level: int, now: float, text: str) -> str:
        self.level = level
        self._since = now
        self._times = []
        return text


__all__ = ["LEVELS", "REDUCED_SCALE", "RenderPolicy"]
