"""Jobs for the fit pool's worker processes (module-level: they are pickled by name)."""

from __future__ import annotations

import time


def reporting(progress=None) -> int:
    """Reports twice, then answers 42."""
    for f in (0.5, 1.0):
        progress("stage", f)
    return 42


def sleeping(seconds: float) -> float:
    time.sleep(seconds)
    return seconds


def allocating(n_bytes: int) -> int:
    """Touches n_bytes of memory (a fit that would exhaust the server)."""
    block = bytearray(n_bytes)
    return len(block)


def failing() -> None:
    raise ValueError("trials.json: samples[3]: bad")
