"""The ``projkin`` console script: signal handlers first, then the command line.

The handlers are installed before anything heavy is imported (numpy and scipy take a few tenths
of a second), so SIGINT or SIGTERM at any moment — during the imports, a fit, a write, or twice
in a row — ends a run the same way: exit 130 (SIGINT) or 143 (SIGTERM), one ``error:`` line on
stderr, no traceback, and no partial output file (regular files are written atomically with the
signals held back, see ``projkin.io.write_output``).

This module imports nothing but the standard library's ``os``, ``signal`` and ``sys`` (and
`signals`, which imports no more); the commands (`run`) are imported once the handlers are in.
"""

from __future__ import annotations

import os
import signal
import sys

from projkin.cli.signals import (
    EXIT_INTERRUPTED,
    EXIT_TERMINATED,
    SignalState,
    Terminated,
    exit_code,
    report_error,
    signal_message,
)


def _on_signal(signum, frame):
    if SignalState.done:
        return
    if SignalState.signum is None:
        # The first: unwind (temporary files are removed on the way) to the one error line.
        SignalState.signum = signum
        raise KeyboardInterrupt() if signum == signal.SIGINT else Terminated()
    # A second while unwinding from the first: stop now, the same way.
    report_error(signal_message())
    os._exit(exit_code(SignalState.signum))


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
    """Run ``projkin`` (``projkin.cli.run.main``) with the signal handling above; the exit code."""
    SignalState.signum, SignalState.reported, SignalState.done = None, False, False
    installed = install()
    try:
        try:
            from projkin.cli import run  # numpy and friends: interruptible from here on

            code = run.main(argv)
        except KeyboardInterrupt:
            SignalState.signum = SignalState.signum or signal.SIGINT
            code = EXIT_INTERRUPTED
        except Terminated:
            SignalState.signum = SignalState.signum or signal.SIGTERM
            code = EXIT_TERMINATED
        except Exception as e:
            # A library can turn the signal's exception into another one (numpy's import makes
            # an ImportError of it); without a signal this is a broken installation.
            if SignalState.signum is None:
                report_error(f"internal: cannot start: {type(e).__name__}: {e}")
            code = 2
        if SignalState.signum is not None:
            # A signal caught anywhere (imports, the command, its error handling) sets the outcome.
            report_error(signal_message())
            code = exit_code(SignalState.signum)
        try:
            sys.stdout.flush()
        except (OSError, ValueError):  # the reader went away: no complaint at exit either
            try:
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            except (OSError, ValueError, AttributeError):
                pass
        return code
    except (KeyboardInterrupt, Terminated):  # the first signal arrived in the lines above
        report_error(signal_message())
        return exit_code(SignalState.signum or signal.SIGINT)
    finally:
        SignalState.done = True
        if installed:
            _quiet_after_exit()


if __name__ == "__main__":
    raise SystemExit(main())
