"""``python -m projkin``: the same as the ``projkin`` console script."""

import os
import sys

from projkin.cli import entry, signals

if __name__ == "__main__":
    code = entry.main()
    if signals.signal_received():
        # CPython under -m exits by SIGINT (-2, not 130) once a KeyboardInterrupt went through an
        # exec() of a string (scipy's imports do that): leave with our code, streams flushed.
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)
    raise SystemExit(code)
