"""Independent benchmark cases in this process, in several (joblib), or on a Dask cluster.

Every sweep in ``benchmarks/`` is a list of independent cases (a scene, a target, a noise level):
``run_cases(fn, cases, jobs=N)`` runs ``fn(case)`` for each through joblib's process pool, and
``dask="ADDRESS"`` hands them to a running ``dask.distributed`` scheduler through joblib's dask
backend instead (for sweeps that outgrow one machine). Results come back in the order of
``cases`` whatever ran where, so a parallel run writes the same report as the serial one.

    python benchmarks/compare.py --jobs 2
    python benchmarks/compare.py --dask tcp://127.0.0.1:8786   # a scheduler started elsewhere

The Dask workers must import the same projkin and see this folder at the same path (a shared
checkout, or the same machine): the benchmark modules are imported there by name.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from typing import Any

BENCH_DIR = os.path.dirname(os.path.abspath(__file__))


def add_arguments(parser: argparse.ArgumentParser, default_jobs: int = 1) -> None:
    """Add ``--jobs N`` and ``--dask ADDRESS`` to a benchmark's argument parser."""
    parser.add_argument("--jobs", "--workers", dest="jobs", type=int, default=default_jobs,
                        help=f"worker processes for independent cases (default {default_jobs}; -1: all cores)")
    parser.add_argument("--dask", default=None, metavar="ADDRESS",
                        help="run the cases on the dask.distributed scheduler at ADDRESS instead")


def _add_bench_dir(path: str) -> None:
    if path not in sys.path:
        sys.path.insert(0, path)


def run_cases(fn: Callable[[Any], Any], cases: Iterable[Any], *, jobs: int = 1,
              dask: str | None = None) -> Iterator[Any]:
    """``fn(case)`` for every case, yielded in the order of ``cases`` as they are done.

    Args:
        fn: a module-level function (it is pickled to the workers).
        cases: the independent cases.
        jobs: 1 runs in this process; N > 1 (or -1 for every core) in a joblib process pool.
        dask: address of a dask.distributed scheduler; when given, ``jobs`` is ignored and the
            cluster's workers run the cases.

    Raises:
        ValueError: for jobs = 0 or below -1.
    """
    cases = list(cases)
    if dask is None and (not isinstance(jobs, int) or jobs == 0 or jobs < -1):
        raise ValueError(f"jobs must be a positive number of processes or -1, got {jobs!r}")
    if dask is None and jobs == 1:
        yield from map(fn, cases)
        return
    import joblib

    if dask is None:
        yield from joblib.Parallel(n_jobs=jobs, return_as="generator")(joblib.delayed(fn)(c) for c in cases)
        return
    from dask.distributed import Client

    with Client(dask) as client:
        client.run(_add_bench_dir, BENCH_DIR)  # the workers import the benchmark modules by name
        with joblib.parallel_config(backend="dask"):
            yield from joblib.Parallel(return_as="generator")(joblib.delayed(fn)(c) for c in cases)


def run_all(fn: Callable[[Any], Any], cases: Iterable[Any], what: str, *, jobs: int = 1,
            dask: str | None = None) -> list[Any]:
    """``run_cases`` collected into a list, with a progress line on stderr (``charts.Progress``)."""
    from charts import Progress

    cases = list(cases)
    prog = Progress(len(cases), what)
    out = []
    for r in run_cases(fn, cases, jobs=jobs, dask=dask):
        out.append(r)
        prog.update()
    prog.close()
    return out
