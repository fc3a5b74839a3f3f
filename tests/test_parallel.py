"""Benchmark sweeps through joblib and a local dask.distributed cluster give the serial results."""

import sys

import numpy as np
import pytest

from helpers import REPO

sys.path.insert(0, str(REPO / "benchmarks"))

import compare  # noqa: E402
from parallel import run_cases  # noqa: E402


def _without_timings(r: dict) -> dict:
    return {k: v for k, v in r.items() if k != "step_ms"}


@pytest.fixture(scope="module")
def tasks():
    key = compare.QUICK_SCENES[0]
    model = compare.fit(key)["model"]
    setting = compare.Setting()
    return [(key, t, m, setting, 15, model) for t in range(2) for m in ("projkin", "IBVS")]


@pytest.mark.slow
def test_joblib_and_dask_runs_equal_the_serial_run(tasks):
    distributed = pytest.importorskip("distributed")
    serial = [_without_timings(r) for r in run_cases(compare.run_one, tasks)]
    assert [r["method"] for r in serial] == ["projkin", "IBVS", "projkin", "IBVS"]  # in order
    assert all(np.isfinite(r["final_px"]) for r in serial)
    pooled = [_without_timings(r) for r in run_cases(compare.run_one, tasks, jobs=2)]
    assert pooled == serial
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  host="127.0.0.1") as cluster:
        on_dask = [_without_timings(r) for r in run_cases(compare.run_one, tasks, dask=cluster.scheduler_address)]
    assert on_dask == serial


def test_bad_jobs_raise():
    with pytest.raises(ValueError, match="jobs"):
        list(run_cases(abs, [1, 2], jobs=0))
    assert list(run_cases(abs, [-1, -2], jobs=1)) == [1, 2]
