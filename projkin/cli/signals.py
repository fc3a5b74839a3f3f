"""The run's signal state, shared by the console script (`entry`) and the commands (`run`).

This module imports nothing but the standard library's ``os``, ``signal`` and ``sys``."""

from __future__ import annotations

import os
import signal
import sys

EXIT_INTERRUPTED = 130  # 128 + SIGINT, what shells report for Ctrl-C
EXIT_TERMINATED = 143  # 128 + SIGTERM
MESSAGES: dict[int, str] = {signal.SIGINT: "interrupted", signal.SIGTERM: "terminated"}


class Terminated(BaseException):
    """SIGTERM, raised like KeyboardInterrupt so that ``finally`` blocks clean up."""


class SignalState:
    """The run's state (class attributes: one run per process at a time)."""

    signum: int | None = None  # the first signal received
    reported = False  # an ``error:`` line has been printed
    done = False  # the run is over: later signals change nothing


def signal_received() -> bool:
    """Whether the last ``main()`` was ended by SIGINT or SIGTERM."""
    return SignalState.signum is not None


def signal_message() -> str:
    """The error line's text for the signal received (``interrupted`` / ``terminated``)."""
    signum = SignalState.signum
    return "interrupted" if signum is None else MESSAGES.get(signum, "interrupted")


def exit_code(signum: int) -> int:
    return EXIT_TERMINATED if signum == signal.SIGTERM else EXIT_INTERRUPTED


def mark_reported() -> None:
    """The run's one ``error:`` line has been printed (by the command): a signal adds none."""
    SignalState.reported = True


def report_error(message: str) -> None:
    """Print the run's one ``error:`` line on stderr (later calls print nothing)."""
    if SignalState.reported:
        return
    SignalState.reported = True
    line = "error: " + (" ".join(str(message).split()) or "unknown error") + "\n"
    try:
        sys.stderr.flush()
        os.write(2, line.encode("utf-8", "replace"))  # unbuffered: also safe inside a handler
    except (OSError, ValueError, AttributeError):
        pass
