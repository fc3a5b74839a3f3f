"""The lab's typed number fields (Seed, the ghost's pose): Viser's number field blanks "abc" or
"NaN" without telling the server, which then can neither say why nor put the value back; a text
field sends what was typed, judged here once the typing pauses."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import numpy as np

#: A text field's value is judged once the typing pauses this long (s): a field being edited
#: passes through "" and "1e" on its way to "1e3", which must not be refused and put back.
TYPING_PAUSE_S = 0.6


def after_typing(callback: Callable[[Any], None], pause_s: float = TYPING_PAUSE_S) -> Callable[[Any], None]:
    """``callback`` for a text field, called once its value has stayed the same ``pause_s``
    (each keystroke reaches the server); values set by the server itself (no client) at once."""
    timer: list[threading.Timer] = []

    def cb(event) -> None:
        if event is None or event.client is None:
            callback(event)
            return
        if timer:
            timer.pop().cancel()
        t = threading.Timer(pause_s, callback, (event,))
        t.daemon = True
        timer.append(t)
        t.start()

    return cb


def parse_number(value) -> float:
    """A number typed or sent (``"12"``, ``"1e3"``, 12) as a finite float; ValueError saying
    what was wrong otherwise ("abc", "NaN", "", a list)."""
    if isinstance(value, bool):
        raise ValueError(f"{value!r} is not a number")
    try:
        x = float(value.strip() if isinstance(value, str) else value)
    except (TypeError, ValueError):
        raise ValueError(f"{str(value)!r} is not a number") from None
    if not np.isfinite(x):
        raise ValueError(f"{str(value).strip()!r} is not a finite number")
    return x
