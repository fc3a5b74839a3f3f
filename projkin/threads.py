"""BLAS threads limited at run time around projkin's hot paths (calibration, servo step, metric).

projkin's matrices are small (tens of columns): multi-threaded BLAS only adds overhead, and with a
fit running beside a server or a render loop its spinning threads cost twice the CPU and several
times the wall time. Environment variables such as ``OPENBLAS_NUM_THREADS`` act only if set
before numpy is imported, so the limit is applied here at run time with threadpoolctl, whatever
the import order. ``PROJKIN_BLAS_THREADS=N`` sets another limit (e.g. for a large fit alone on a
big machine).
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
from collections.abc import Callable, Iterator
from typing import TypeVar

F = TypeVar("F", bound=Callable)

_cache: dict[str, object] = {}


def blas_threads() -> int:
    """The limit: ``PROJKIN_BLAS_THREADS`` if it is a positive integer, else 1."""
    try:
        n = int(os.environ.get("PROJKIN_BLAS_THREADS", "1"))
    except ValueError:
        return 1
    return n if n >= 1 else 1


def _controller():
    # Scanning the loaded libraries costs ~0.5 ms; rescan only when modules were imported since
    # (a library imported later may bring its own BLAS).
    n_modules = len(sys.modules)
    if _cache.get("n_modules") != n_modules:
        from threadpoolctl import ThreadpoolController

        _cache["controller"] = ThreadpoolController()
        _cache["n_modules"] = n_modules
    return _cache["controller"]


@contextlib.contextmanager
def limited_blas() -> Iterator[None]:
    """Context: BLAS libraries loaded in this process run on ``blas_threads()`` threads."""
    try:
        limiter = _controller().limit(limits=blas_threads(), user_api="blas")
    except Exception:  # threadpoolctl missing or unable to inspect: run as we are
        yield
        return
    with limiter:
        yield


def single_threaded(func: F) -> F:
    """Decorator: ``func`` runs inside ``limited_blas()``."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with limited_blas():
            return func(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


def limit_process_blas() -> None:
    """Limit BLAS threads for the rest of this process (scripts, benchmarks), whatever the
    import order; new libraries loaded later are covered by ``limited_blas`` on the hot paths."""
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=blas_threads(), user_api="blas")
    except Exception:  # threadpoolctl missing or unable to inspect: run as we are
        pass
