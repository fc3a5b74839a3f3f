"""The ``projkin`` console script: signal handlers first, then the command line.

The handlers are installed before anything heavy is imported (numpy and scipy take a few tenths
of a second), so SIGINT or SIGTERM at any moment — during the imports, a fit, a write, or twice
in a row — ends a run the same way: exit 130 (SIGINT) or 143 (SIGTERM), one ``error:`` line on
stderr, no traceback, and no partial output file (regular files are written atomically with the
signals held back, see ``projkin.io.write_output``).

This module imports nothing but the standard library's ``os``, ``signal`` and ``sys``.
"""

from __future__ import annotations

import os
import signal
import sys

EXIT_INTERRUPTED = 130  # 128 + SIGINT, what shells report for Ctrl-C
EXIT_TERMINATED = 143  # 128 + SIGTERM
_MESSAGES = {signal.SIGINT: "interrupted", signal.SIGTERM: "terminated"}


class Terminated(BaseException):
    """SIGTERM, raised like KeyboardInterrupt so that ``finally`` blocks clean up."""


class _State:
    signum: int | None = None  # the first signal received
    reported = False  # an ``error:`` line has been printed
    done = False  # the run is over: later signals change nothing


def signal_received() -> bool:
    """Whether the last ``main()`` was ended by SIGINT or SIGTERM."""
    return _State.signum is not None


def signal_message() -> str:
    """The error line's text for the signal received (``interrupted`` / ``terminated``)."""
    return _MESSAGES.get(_State.signum, "interrupted")


def exit_code(signum: int) -> int:
    return EXIT_TERMINATED if signum == signal.SIGTERM else EXIT_INTERRUPTED


def report_error(message: str) -> None:
    """Print the run's one ``error:`` line on stderr (later calls print nothing)."""
    if _State.reported:
        return
    _State.reported = True
    line = "error: " + (" ".join(str(message).split()) or "unknown error") + "\n"
    try:
        sys.stderr.flush()
        os.write(2, line.encode("utf-8", "replace"))  # unbuffered: also safe inside a handler
    except (OSError, ValueError, AttributeError):
        pass


def _on_signal(signum, frame):
    if _State.done:
        return
    if _State.signum is None:
        # The first: unwind (temporary files are removed on the way) to the one error line.
        _State.signum = signum
        raise KeyboardInterrupt() if signum == signal.SIGINT else Terminated()
    # A second while unwinding from the first: stop now, the same way.
    report_error(_MESSAGES.get(_State.signum, "interrupted"))
    os._exit(exit_code(_State.signum))


def install() -> bool:
    """Install the SIGINT/SIGTERM handlers; False when not in the main thread (nothing done)."""
    try:
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, _on_signal)
    except ValueError:  # not the main thread
        return False
    return True


def _quiet_after_exit() -> None:
    # The run is over (its result written or its error reported): a signal arriving while the
    # interpreter shuts down must not add a traceback or change the outcome.
    for s in (signal.SIGINT, signal.SIGTERM):
        try:
            signal.signal(s, signal.SIG_IGN)
        except (ValueError, OSError):
            pass


def main(argv: list[str] | None = None) -> int:
    """Run ``projkin`` (``projkin.cli.main``) with the signal handling above; the exit code."""
    _State.signum, _State.reported, _State.done = None, False, False
    installed = install()
    try:
        try:
            from projkin import cli  # numpy and friends: interruptible from here on

            code = cli.main(argv)
        except KeyboardInterrupt:
            _State.signum = _State.signum or signal.SIGINT
            code = EXIT_INTERRUPTED
        except Terminated:
            _State.signum = _State.signum or signal.SIGTERM
            code = EXIT_TERMINATED
        except Exception as e:
            # A library can turn the signal's exception into another one (numpy's import makes
            # an ImportError of it); without a signal this is a broken installation.
            if _State.signum is None:
                report_error(f"internal: cannot start: {type(e).__name__}: {e}")
            code = 2
        if _State.signum is not None:
            # A signal caught anywhere (imports, the command, its error handling) sets the outcome.
            report_error(_MESSAGES.get(_State.signum, "interrupted"))
            code = exit_code(_State.signum)
        try:
            sys.stdout.flush()
        except (OSError, ValueError):  # the reader went away: no complaint at exit either
            try:
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            except (OSError, ValueError, AttributeError):
                pass
        return code
    except (KeyboardInterrupt, Terminated):  # the first signal arrived in the lines above
        report_error(_MESSAGES.get(_State.signum, "interrupted"))
        return exit_code(_State.signum or signal.SIGINT)
    finally:
        _State.done = True
        if installed:
            _quiet_after_exit()


if __name__ == "__main__":
    raise SystemExit(main())
