"""The ``projkin`` command line (docs/interface.md).

- ``entry``: the console script, ``projkin = projkin.cli.entry:main``: the signal handlers first
  (SIGINT exits 130, SIGTERM 143), then the commands.
- ``signals``: the run's signal state (standard library only).
- ``run``: the parser and ``main``: every command exits 0 on success and 2 on bad input or
  failure with one ``error:`` line.
- ``fit``: ``calibrate`` (eq 26–29, docs/method.md §7), ``predict`` (eq 10, 16), ``plan`` (§11).
- ``servo``: ``servo`` (eq 25, §5) and ``check-target``.
- ``metric``: ``metric`` (§6) and ``report``.
- ``vision``: ``detect`` and ``trials-from-images`` (§7.1).
- ``cameras``: ``reregister`` (a moved or added camera resected from the model's markers).
- ``common``: what the commands share.

Importing this package loads no numpy (the console script installs its handlers first);
``projkin.cli.main`` is ``projkin.cli.run.main``, imported on first use.
"""

from __future__ import annotations

__all__ = ["main"]


def __getattr__(name: str):
    if name == "main":
        from projkin.cli.run import main

        return main
    raise AttributeError(f"module 'projkin.cli' has no attribute {name!r}")
