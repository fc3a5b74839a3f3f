"""The Viser lab for the loopback tests: a browser on a served lab, waits that fail with the lab's
status, and a lab fitted without a server. Needs viser (the callers importorskip it)."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from fake_browser import FakeBrowser

    from app.lab import Lab
    from app.server import LabServer, LabSession


def wait_for(predicate, timeout: float, what: str, srv: LabServer, lab=None) -> float:
    """Poll ``predicate`` until it holds; fail at once on a loop error, or after ``timeout`` s
    saying what was awaited and the lab's status. Returns the seconds waited."""
    t0 = time.perf_counter()
    while not predicate():
        if srv.loop_error is not None:
            raise AssertionError(f"loop error while waiting for {what}: {srv.loop_error!r}")
        if time.perf_counter() - t0 > timeout:
            status = lab.state.status if lab is not None else "?"
            raise AssertionError(f"timed out waiting for {what}; status: {status}")
        time.sleep(0.02)
    return time.perf_counter() - t0


def open_lab(srv: LabServer, storage: dict | None = None) -> tuple[FakeBrowser, LabSession]:
    """A browser and the lab the server gave it."""
    from fake_browser import FakeBrowser

    before = set(srv.server.get_clients())
    browser = FakeBrowser(srv.port, storage)
    wait_for(lambda: set(srv.server.get_clients()) - before, 10, "the browser to register", srv)
    (cid,) = set(srv.server.get_clients()) - before
    wait_for(lambda: srv.session_of(cid) is not None and srv.session_of(cid).gui is not None, 20,
             "its lab", srv)
    return browser, srv.session_of(cid)


def rss_mb() -> float:
    """This process's resident memory, MB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def fitted_lab(seed: int = 0, fit_timeout_s: float = 60.0, **settings) -> Lab:
    """A lab (no server) after Run trial motions and Fit model at its default settings (or the
    ``LabSettings`` fields given)."""
    from app.headless import run_until
    from app.lab import Lab
    from app.lab_state import CommandKind, LabSettings, Phase

    lab = Lab(LabSettings(seed=seed, **settings), animate=0)
    lab.push(CommandKind.RUN_TRIALS)
    run_until(lab, {Phase.TRIALS}, 60, "trial motions")
    lab.push(CommandKind.FIT)
    run_until(lab, {Phase.FITTING}, fit_timeout_s, "fit")
    assert lab.state.model is not None, lab.state.status
    return lab


def wait_metric(lab: Lab, timeout_s: float = 120.0) -> None:
    """Tick the lab until a running metric upgrade's result is in."""
    t0 = time.perf_counter()
    lab.tick()
    while lab.fitter.metric_running:
        assert time.perf_counter() - t0 < timeout_s, f"the metric upgrade did not finish: {lab.state.metric_md}"
        time.sleep(0.05)
        lab.tick()


def run_metric(lab: Lab, timeout_s: float = 120.0) -> None:
    """Press Metric upgrade and wait for its result."""
    from app.lab_state import CommandKind

    lab.push(CommandKind.METRIC)
    wait_metric(lab, timeout_s)
