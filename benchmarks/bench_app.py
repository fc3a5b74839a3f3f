"""Benchmark of the browser lab: one lab's cost per update while servoing, and a class of
simulated browsers (10 and 30), each with its own lab: server CPU with all idle, the update rate
of each servoing browser (flat renderer, and the realistic one beside it), and how long fits wait
in the shared fit pool.

The scripted browsers (``tests/fake_browser.py``) run in a child process, so the server's CPU
figures are the server's alone (a class's browsers run on other machines). The server's CPU is
its own process's and its worker processes' (``app.lab_worker``: flat images, detection, the
servo controller's step, display JPEGs), both given.

Part 1: each update is one loop step of ``app.server.LabServer`` for one lab: one servo
iteration (render both cameras, detect the markers, one control step), the display images with
overlays, and one batched scene + GUI update sent to its browser, which reads everything. CPU
milliseconds per update (process CPU, which load on the machine perturbs less than wall time),
by part (the stepping thread's CPU time).

Part 2: N browsers each get a lab. Idle: nothing pressed, server CPU over a few seconds.
Servoing: k labs servo at the plant's rate (1×, dt = 0.1 s: 10 periods/s wanted), the rest
idle; updates/s per servoing browser, and the rate a quiet 2-core machine would sustain from the
CPU each update costs (2 cores / CPU-s per update, shared by the k labs). Fit queue: labs press
Fit at once; the wait before each fit starts.

    python benchmarks/bench_app.py [--quick]

Prints tables and writes benchmarks/results/bench_app.md and bench_app.json (``--quick``:
bench_app_quick.md/json, for development and ``make bench``).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import resource
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from _common import RESULTS, ROOT, Run, machine, parser, stem, use_this_checkout, write_json, write_markdown

use_this_checkout()  # --compare-before runs a copy of this script in an older tree: that tree's code
sys.path.insert(0, str(ROOT / "tests"))  # the scripted browsers (tests/fake_browser.py)

from app.lab_state import CommandKind, LabSettings, Phase  # noqa: E402
from app.server import LabServer  # noqa: E402
from projkin.threads import limit_process_blas  # noqa: E402

TARGET_CLIENT_HZ = 10.0  # part 2: each servoing browser at the plant's 10 Hz
CORES = 2  # the machine the class server is sized for


def cpu_seconds(srv: LabServer | None = None) -> float:
    """CPU seconds of this process, and of the server's image workers when ``srv`` is given
    (the scripted browsers' process is not counted)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    pool = getattr(srv, "workers", None)  # None on code older than the worker processes
    workers = pool.cpu_seconds() if pool is not None else 0.0
    return r.ru_utime + r.ru_stime + workers


def process_cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (Linux /proc; 0.0 where unreadable)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def wait(predicate, timeout: float, what: str) -> None:
    t0 = time.perf_counter()
    while not predicate():
        if time.perf_counter() - t0 > timeout:
            raise SystemExit(f"timed out: {what}")
        time.sleep(0.05)


def run_until(srv: LabServer, lab, busy: set, timeout: float = 300.0) -> None:
    """Step the server's loop by hand until the lab leaves the busy phases."""
    t0 = time.perf_counter()
    srv.step()
    while lab.state.phase in busy:
        if time.perf_counter() - t0 > timeout:
            raise SystemExit(f"timed out: {lab.state.status}")
        if lab.state.phase == Phase.FITTING:
            time.sleep(0.02)
        srv.step()


def prepare(srv: LabServer, lab) -> None:
    """Trial motions and a fit, through the same loop step as the browser lab."""
    lab.push(CommandKind.RUN_TRIALS)
    run_until(srv, lab, {Phase.TRIALS})
    lab.push(CommandKind.FIT)
    run_until(srv, lab, {Phase.FITTING})
    if lab.state.model is None:
        raise SystemExit(f"fit failed: {lab.state.status}")


def share_fit(src, dst) -> None:
    """Give lab ``dst`` the trial data and model of ``src`` (same robot, seed and rig), as if it
    had run them: a class does not need 30 real fits to be benchmarked servoing."""
    st, so = dst.state, src.state
    st.plan, st.trials, st.held_out = so.plan, so.trials, so.held_out
    dst.fitter.accept_model(so.model, so.fit.seconds)


# --- Browsers in a child process ----------------------------------------------------------------

def _fleet_main(port: int, n: int, conn) -> None:
    sys.path.insert(0, str(ROOT / "tests"))
    from fake_browser import FakeBrowser

    browsers = []
    for _ in range(n):
        browsers.append(FakeBrowser(port))
        time.sleep(0.05)  # a class does not connect in the same millisecond
    conn.send("up")
    while True:
        cmd = conn.recv()
        if cmd == "bytes":
            conn.send([b.bytes for b in browsers])
        else:
            break
    for b in browsers:
        b.close()
    conn.send("closed")


class BrowserFleet:
    """``n`` scripted browsers in a child process (their CPU is not the server's)."""

    def __init__(self, port: int, n: int) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_fleet_main, args=(port, n, child), daemon=True)
        self._proc.start()
        if not self._conn.poll(60 + 2 * n) or self._conn.recv() != "up":
            raise SystemExit("the scripted browsers did not connect")

    def bytes(self) -> list[int]:
        self._conn.send("bytes")
        return self._conn.recv()

    def cpu_seconds(self) -> float:
        """User + system CPU seconds of the scripted browsers' process so far (they receive and
        decode every message, as a browser on another machine would)."""
        return process_cpu_seconds(self._proc.pid)

    def close(self) -> None:
        try:
            self._conn.send("close")
            self._conn.poll(10)
        finally:
            self._proc.join(timeout=10)
            if self._proc.is_alive():
                self._proc.terminate()


# --- Part 1: one lab, step by step ------------------------------------------------------------

def bench_one(robot: str, steps: int, renderer: str = "flat") -> dict:
    srv = LabServer(port=0, verbose=False, settings=LabSettings(robot=robot, playback="as fast as possible"),
                    animate=0, renderer=renderer)
    fleet = BrowserFleet(srv.port, 1)
    try:
        wait(lambda: srv.sessions() and srv.sessions()[0].gui is not None, 30, "a lab")
        s = srv.sessions()[0]
        lab, gui, scene, api = s.lab, s.gui, s.scene, s.api
        lab.render_budget_s = None  # part 1 measures the renderer asked for, never a fallback
        prepare(srv, lab)
        # A slow constant gain: every update is one servo period (not the set-up of a new target
        # after a quick convergence), as in part 2.
        lab.state.settings.gain, lab.state.settings.lam, lab.state.settings.max_iterations = "constant", 0.1, 2000
        parts = {"servo step (render + detect + control)": [], "display images": [],
                 "scene update": [], "GUI update (images, plots)": [], "total": []}
        b0 = sum(fleet.bytes())
        t_all, c_all, s_all, f_all = time.perf_counter(), cpu_seconds(srv), cpu_seconds(), fleet.cpu_seconds()
        for _ in range(steps):
            if lab.state.phase != Phase.SERVOING:
                lab.push(CommandKind.RANDOM_TARGET)
                lab.push(CommandKind.START_SERVO)
            # The body of LabServer._step_session / _send_update, CPU-timed piece by piece.
            t0 = time.thread_time()
            lab.tick()
            t1 = time.thread_time()
            encoded = gui.render_encoded(True) if hasattr(gui, "render_encoded") else None
            if encoded is not None:  # composed and encoded in the lab's worker process
                images, small = encoded
            else:
                images = gui.render_images()
                small = [img[::2, ::2] for img in images]
            t2 = time.thread_time()
            with api.atomic():
                scene.update(small)
                t3 = time.thread_time()
                gui.update(images)
            t4 = time.thread_time()
            s.version = lab.state.version
            srv._deliver(s)
            for key, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0)):
                parts[key].append(dt)
        wall, cpu, own = time.perf_counter() - t_all, cpu_seconds(srv) - c_all, cpu_seconds() - s_all
        time.sleep(0.3)  # let the reader catch up before counting bytes (and CPU)
        browsers = fleet.cpu_seconds() - f_all
        return {
            "robot": robot,
            "renderer": lab.renderer.name,
            "steps": steps,
            "updates_per_s": steps / wall,
            "cpu_ms_per_update": 1e3 * cpu / steps,
            "server_cpu_ms_per_update": 1e3 * own / steps,  # the server process alone (no workers)
            "browsers_cpu_ms_per_update": 1e3 * browsers / steps,  # the scripted browsers' process
            "quiet_updates_per_s": CORES * steps / cpu,
            "ms": {k: (1e3 * np.mean(v), 1e3 * np.percentile(v, 95)) for k, v in parts.items()},
            "mb_per_s": (sum(fleet.bytes()) - b0) / wall / 1e6,
            "image_size": lab.image_size,
        }
    finally:
        fleet.close()
        srv.stop()


# --- Part 2: a class ---------------------------------------------------------------------------

def bench_class(n_clients: int, n_servo: int, seconds: float, n_fits: int, renderer: str = "flat") -> dict:
    srv = LabServer(port=0, verbose=False, animate=0, max_labs=max(32, n_clients), renderer=renderer).start()
    fleet = None
    try:
        t0 = time.perf_counter()
        fleet = BrowserFleet(srv.port, n_clients)
        wait(lambda: sum(s.gui is not None for s in srv.sessions()) == n_clients, 60 + 2 * n_clients,
             f"{n_clients} labs")
        connect_s = time.perf_counter() - t0
        sessions = [s for s in srv.sessions() if s.gui is not None]
        if getattr(srv, "workers", None) is not None:
            srv.workers.ping()  # the image workers are up (not starting) before idle is measured
        time.sleep(1.0)  # first updates out

        # Idle: nobody presses anything.
        c0, w0 = cpu_seconds(srv), time.perf_counter()
        time.sleep(seconds)
        idle_cpu = (cpu_seconds(srv) - c0) / (time.perf_counter() - w0)

        # A model for every lab (one real fit, shared), then k labs servo at 1×.
        src = sessions[0].lab
        src.push(CommandKind.RUN_TRIALS)
        wait(lambda: src.state.phase == Phase.TRIALS_DONE, 300, "trial motions")
        src.push(CommandKind.FIT)
        wait(lambda: src.state.phase == Phase.FITTED, 300, "the fit")
        servo = sessions[:n_servo]
        for s in servo[1:]:
            s.lab.push(CommandKind.RESET)  # the same rig: Reset keeps robot and seed
        wait(lambda: all(not s.lab.state.commands and s.lab.state.status.startswith("Ready")
                         for s in servo[1:]), 120, "the resets")
        time.sleep(0.5)
        for s in servo[1:]:
            with s.lab.state.lock:
                share_fit(src, s.lab)
                s.lab.changed()
        for s in servo:
            # A slow constant gain keeps every lab servoing for the whole window.
            st = s.lab.state
            st.settings.gain, st.settings.lam, st.settings.max_iterations = "constant", 0.1, 2000
        for attempt in range(10):  # a random goal may hide a marker behind the arm (realistic images)
            for s in servo:
                if s.lab.state.targets is None:
                    s.lab.state.status = "waiting for a target"
                    s.lab.push(CommandKind.RANDOM_TARGET)
            wait(lambda: all(s.lab.state.targets is not None or s.lab.state.status.startswith("Error")
                             for s in servo), 120, "the targets")
            if all(s.lab.state.targets is not None for s in servo):
                break
        else:
            raise SystemExit("no target for every lab: " + "; ".join(
                sorted({s.lab.state.status for s in servo if s.lab.state.targets is None})))
        for s in servo:
            s.lab.push(CommandKind.START_SERVO)
        try:  # started (a realistic run may stop early: a marker hidden behind the arm)
            wait(lambda: all(s.lab.state.log.iterations > 0 for s in servo), 120, "servoing")
        except SystemExit as e:
            raise SystemExit(f"{e}: " + "; ".join(sorted({s.lab.state.status for s in servo}))) from None
        time.sleep(1.0)  # past the first periods (the realistic labs settle their image level)
        u0 = [s.updates for s in servo]
        p0 = [s.lab.state.log.iterations for s in servo]
        b0 = sum(fleet.bytes())
        f0 = fleet.cpu_seconds()
        c0, s0, w0 = cpu_seconds(srv), cpu_seconds(), time.perf_counter()
        time.sleep(seconds)
        wall = time.perf_counter() - w0
        cpu, own = cpu_seconds(srv) - c0, cpu_seconds() - s0
        browsers = fleet.cpu_seconds() - f0
        n_updates = sum(s.updates for s in servo) - sum(u0)
        still = sum(s.lab.state.phase == Phase.SERVOING for s in servo)
        # Rates of the labs that servoed through the whole window (a realistic run can stop early:
        # a marker hidden behind the arm); all of them if none did.
        live = [k for k, s in enumerate(servo) if s.lab.state.phase == Phase.SERVOING] or list(range(n_servo))
        rates = [(servo[k].updates - u0[k]) / wall for k in live]
        periods = [(servo[k].lab.state.log.iterations - p0[k]) / wall for k in live]
        mb = (sum(fleet.bytes()) - b0) / wall / 1e6 / n_servo
        levels = Counter(s.lab.render_level for s in servo)
        for s in servo:
            s.lab.push(CommandKind.STOP_SERVO)
        time.sleep(0.5)
        cpu_ms = 1e3 * cpu / max(n_updates, 1)
        own_ms = 1e3 * own / max(n_updates, 1)
        out = {
            "clients": n_clients, "servoing": n_servo, "renderer": renderer, "connect_s": connect_s,
            "window_s": wall,
            "idle_cpu_cores": idle_cpu, "servo_cpu_cores": cpu / wall,
            "cpu_ms_per_update": cpu_ms,
            "server_cpu_ms_per_update": own_ms, "server_cpu_cores": own / wall,
            "browsers_cpu_ms_per_update": 1e3 * browsers / max(n_updates, 1),
            # Both limits: the machine's cores (all processes), and the server process's
            # interpreter lock: its CPU per update at one core (or at the cores it was seen to use,
            # if more: the parts that release the lock).
            "quiet_updates_per_s_per_client": min(CORES / (cpu_ms / 1e3),
                                                  max(1.0, own / wall) / (own_ms / 1e3)) / n_servo,
            "updates_per_s": {"min": min(rates), "median": float(np.median(rates)), "max": max(rates)},
            "servo_periods_per_s": {"min": min(periods), "median": float(np.median(periods))},
            "still_servoing": still, "image_levels": dict(levels),
            "mb_per_s_per_browser": mb,
            "fits": 0, "fit_wait_s": None, "fit_done_s": None, "fit_status_seen": [],
            "load_average": os.getloadavg()[0],
        }
        if n_fits:
            out.update(fit_queue(sessions[:n_fits], src))
        return out
    finally:
        if fleet is not None:
            fleet.close()
        srv.stop()


def fit_queue(fitters: list, src) -> dict:
    """The labs press Fit at once (the same trial data each): the wait before each fit starts."""
    for s in fitters[1:]:
        with s.lab.state.lock:
            st = s.lab.state
            st.plan, st.trials, st.held_out = src.state.plan, src.state.trials, src.state.held_out
            st.phase = Phase.TRIALS_DONE
    t_press = time.perf_counter()
    starts, ends = {}, {}
    for s in fitters:
        s.lab.push(CommandKind.FIT)
    queued_msgs = set()

    def poll():
        while len(ends) < len(fitters):
            now = time.perf_counter()
            for s in fitters:
                st = s.lab.state
                if "queued" in st.status:
                    queued_msgs.add(st.status.split(" (")[0])
                if s.token not in starts and st.phase == Phase.FITTING and "queued" not in st.status:
                    starts[s.token] = now
                if s.token not in ends and st.phase == Phase.FITTED and s.token in starts:
                    ends[s.token] = now
            time.sleep(0.05)

    th = threading.Thread(target=poll, daemon=True)
    th.start()
    th.join(timeout=60.0 * len(fitters) + 60)
    waits = sorted(starts[t] - t_press for t in starts)
    totals = sorted(ends[t] - t_press for t in ends)
    return {"fits": len(fitters), "fit_wait_s": {"median": float(np.median(waits)), "max": waits[-1]},
            "fit_done_s": {"median": float(np.median(totals)), "max": totals[-1]},
            "fit_status_seen": sorted(queued_msgs)[:3]}


def table_one(results: list[dict]) -> str:
    lines = ["| robot | renderer | updates/s (measured) | CPU ms per update (all; server process) | updates/s a "
             "quiet 2-core machine sustains (2 cores / CPU-s per update) | step CPU ms (mean / p95) | servo | images "
             "| scene | GUI | sent MB/s | scripted browser's CPU ms per update |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        ms = r["ms"]
        keys = list(ms)
        lines.append(
            f"| {r['robot']} | {r.get('renderer', 'flat')} | {r['updates_per_s']:.1f} | {r['cpu_ms_per_update']:.1f}; "
            f"{r.get('server_cpu_ms_per_update', r['cpu_ms_per_update']):.1f} | "
            f"{r['quiet_updates_per_s']:.0f} | {ms['total'][0]:.1f} / {ms['total'][1]:.1f} | "
            + " | ".join(f"{ms[k][0]:.1f}" for k in keys[:4])
            + f" | {r['mb_per_s']:.2f} | {_ms(r.get('browsers_cpu_ms_per_update'))} |")
    return "\n".join(lines)


def _paced_in_window(r: dict) -> bool:
    """The slowest servoing browser's updates in the window are those of exact 10 Hz pacing, to
    within one: floor(10 W) − 1 or more in a window of W s (a lab paced at exactly 10 Hz sends
    floor or ceil of 10 W, one fewer while it catches up a late period)."""
    w = r.get("window_s")
    if w is None:
        return r["updates_per_s"]["min"] >= TARGET_CLIENT_HZ
    return round(r["updates_per_s"]["min"] * w) >= int(np.floor(TARGET_CLIENT_HZ * w)) - 1


def _ms(v) -> str:
    return "–" if v is None else f"{v:.2f}"


def table_class(results: list[dict]) -> str:
    lines = ["| browsers | servoing | renderer | CPU all idle (cores) | CPU servoing (cores; server process) | "
             "CPU ms per update (all; server process) | "
             "updates/s per servoing browser, measured (min / median) | updates/s per browser a quiet 2-core "
             "machine sustains | servo periods/s (min / median) | images at the end | MB/s per servoing browser | "
             "fits pressed at once | wait before fit starts (median / max, s) | fit done (median / max, s) | "
             "scripted browsers' CPU ms per update | load average (1 min, at the end) |",
             "|---:|---:|---|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        u, p, w, d = r["updates_per_s"], r["servo_periods_per_s"], r["fit_wait_s"], r["fit_done_s"]
        levels = ", ".join(f"{n} {k}" for k, n in sorted(r["image_levels"].items()))
        fits = ("– | – | –" if not r["fits"] else
                f"{r['fits']} | {w['median']:.1f} / {w['max']:.1f} | {d['median']:.1f} / {d['max']:.1f}")
        lines.append(f"| {r['clients']} | {r['servoing']} ({r['still_servoing']} throughout) | {r['renderer']} | {r['idle_cpu_cores']:.3f} | "
                     f"{r['servo_cpu_cores']:.2f}; {r.get('server_cpu_cores', r['servo_cpu_cores']):.2f} | "
                     f"{r['cpu_ms_per_update']:.1f}; {r.get('server_cpu_ms_per_update', r['cpu_ms_per_update']):.1f} | "
                     f"{u['min']:.1f} / {u['median']:.1f} | {r['quiet_updates_per_s_per_client']:.1f} | "
                     f"{p['min']:.1f} / {p['median']:.1f} | {levels} | {r['mb_per_s_per_browser']:.2f} | {fits} | "
                     f"{_ms(r.get('browsers_cpu_ms_per_update'))} | {r.get('load_average', float('nan')):.1f} |")
    return "\n".join(lines)


def compare_before(old_tree: Path, commit: str, robot: str, steps: int, repeats: int) -> dict:
    """Part 1 (flat) and a class of 10 servoing browsers (flat) on the older code and on this
    code, alternately ``repeats`` times each, so that both see the same load on the machine: the
    same script runs in both trees."""
    import shutil
    import subprocess
    import tempfile

    for name in ("bench_app.py", "_common.py", "charts.py", "parallel.py"):  # this script and what it imports
        shutil.copy(Path(__file__).parent / name, old_tree / "benchmarks" / name)
    runs = {"before": [], "after": []}
    for _ in range(repeats):
        for key, tree in (("after", ROOT), ("before", old_tree)):
            with tempfile.TemporaryDirectory() as tmp:
                out = Path(tmp) / "one.json"
                subprocess.run([sys.executable, str(tree / "benchmarks" / "bench_app.py"), "--one-lab-only",
                                str(out), "--robot", robot, "--steps", str(steps), "--with-class"], cwd=tree,
                               check=True, stdout=subprocess.DEVNULL)
                r = json.loads(out.read_text())
            run = r["one_lab"][0]
            k = r["class"][0]
            runs[key].append({"cpu_ms_per_update": run["cpu_ms_per_update"], "load_average": r["load_average"],
                              "ms": run["ms"], "class": k})
            print(f"{key}: {run['cpu_ms_per_update']:.1f} CPU ms per update alone, "
                  f"{k['cpu_ms_per_update']:.1f} with 10 servoing at {k['updates_per_s']['median']:.1f} "
                  f"updates/s each (load {r['load_average']:.1f})", flush=True)
    return {"commit": commit, "robot": robot, "steps": steps, **runs,
            "note": "part 1 of benchmarks/bench_app.py (flat) and 10 browsers servoing (flat) run "
                    f"alternately on the code of commit {commit} (before) and on this code (after), "
                    f"{repeats} times each"}


def before_after_table(before: dict) -> str:
    b = [r["cpu_ms_per_update"] for r in before["before"]]
    a = [r["cpu_ms_per_update"] for r in before["after"]]
    loads = [r["load_average"] for r in before["before"] + before["after"]]
    parts = list(before["before"][0]["ms"])[:4]
    rows = ["| | CPU ms per update (median, runs) | updates/s a quiet 2-core machine sustains | "
            + " | ".join(f"{k} (step CPU ms)" for k in parts) + " |",
            "|---|---:|---:|" + "---:|" * len(parts)]
    for label, key, v in ((f"before (commit {before['commit']})", "before", b), ("after (this code)", "after", a)):
        med = {k: float(np.median([r["ms"][k][0] for r in before[key]])) for k in parts}
        rows.append(f"| {label} | {np.median(v):.1f} ({', '.join(f'{x:.1f}' for x in v)}) | "
                    f"{CORES / (np.median(v) / 1e3):.0f} | " + " | ".join(f"{med[k]:.1f}" for k in parts) + " |")
    out = (f"Before / after, {before['robot']}, flat: part 1 run alternately on the older code and on this "
           f"code, {len(b)} times each, so that both see the same load (load average "
           f"{min(loads):.1f}–{max(loads):.1f}; `--compare-before`, `benchmarks/results/bench_app_before.json`). "
           f"CPU per update, all processes: {np.median(b):.1f} ms before, {np.median(a):.1f} ms after "
           "(the stepping thread's columns: the server process's share of a step, by part).\n\n"
           + "\n".join(rows))
    if "class" not in before["before"][0]:
        return out
    rows = ["| | CPU ms per update, all processes (runs) | of it in the server process | "
            "updates/s per browser, measured (runs) | updates/s per browser a quiet 2-core machine sustains |",
            "|---|---:|---:|---:|---:|"]
    for label, key in ((f"before (commit {before['commit']})", "before"), ("after (this code)", "after")):
        ks = [r["class"] for r in before[key]]
        cpu = [k["cpu_ms_per_update"] for k in ks]
        own = [k.get("server_cpu_ms_per_update", k["cpu_ms_per_update"]) for k in ks]
        rate = [k["updates_per_s"]["median"] for k in ks]
        quiet = [k["quiet_updates_per_s_per_client"] for k in ks]
        rows.append(f"| {label} | {np.median(cpu):.1f} ({', '.join(f'{x:.1f}' for x in cpu)}) | "
                    f"{np.median(own):.1f} | {np.median(rate):.1f} ({', '.join(f'{x:.1f}' for x in rate)}) | "
                    f"{np.median(quiet):.1f} |")
    return (out + "\n\nThe same runs, 10 browsers servoing at once for 6 s (flat, each at 1×: 10 "
            "updates/s wanted):\n\n" + "\n".join(rows))


def why_rate(r: dict) -> str:
    """The measured rate of a class run and what a quiet machine would give, in words."""
    cpu, own = r["cpu_ms_per_update"], r.get("server_cpu_ms_per_update", r["cpu_ms_per_update"])
    cores_limit = CORES * 1e3 / cpu
    lock_limit = max(1.0, r.get("server_cpu_cores", 1.0)) * 1e3 / own
    binds = "the machine's cores bind" if cores_limit <= lock_limit else "the server's interpreter lock binds"
    return (f"**{r['clients']} browsers, {r['servoing']} servoing ({r['renderer']})**: measured here "
            f"{r['updates_per_s']['median']:.1f} updates/s per servoing browser at load average "
            f"{r['load_average']:.1f} on {CORES} cores (other work ran meanwhile; the server and its "
            f"workers got {r['servo_cpu_cores']:.2f} cores). Each update cost {cpu:.1f} ms of CPU in all, "
            f"{own:.1f} ms of it in the server process: with the machine to itself, its {CORES} cores allow "
            f"{cores_limit:.0f} updates/s and the server's interpreter lock {lock_limit:.0f} updates/s, so "
            f"{min(cores_limit, lock_limit) / r['servoing']:.1f} per servoing browser ({binds} first)."
            + ("" if r.get("browsers_cpu_ms_per_update") is None else
               f" The scripted browsers (another process on this machine, not counted above) took "
               f"{r['browsers_cpu_ms_per_update']:.2f} ms of CPU per update, "
               f"{100 * r['browsers_cpu_ms_per_update'] / cpu:.0f} % of the server's."))


def write_report(data: dict, quick: bool, folder: Path = RESULTS) -> Path:
    """bench_app.md (or _quick.md) in ``folder`` from the results (``--report-only`` rebuilds it
    from the JSON), with ``bench_app_before.json`` there when ``--compare-before`` wrote one."""
    one, klass, failed = data["one_lab"], data["class"], data.get("failed", [])
    t1, t2 = table_one(one), table_class(klass) + "".join(f"\n\n{f}" for f in failed)
    before_file = folder / "bench_app_before.json"
    before = json.loads(before_file.read_text()) if before_file.exists() else None
    before_txt = "" if before is None or "before" not in before else "\n\n" + before_after_table(before)
    ten = [r for r in klass if r["servoing"] == 10 and r["renderer"] == "flat"]
    alone = [r for r in klass if r["servoing"] == 1]
    pacing = "".join(
        f"**One lab alone at 1×**: {r['servo_periods_per_s']['median']:.2f} servo periods/s and "
        f"{r['updates_per_s']['median']:.2f} updates/s measured (10 wanted).\n\n" for r in alone)
    ok_measured = all(_paced_in_window(r) for r in ten)
    ok_quiet = all(r["quiet_updates_per_s_per_client"] >= TARGET_CLIENT_HZ for r in ten)
    W, H = one[0]["image_size"]
    return write_markdown(
        folder / f"{stem('bench_app', quick)}.md",
        "# The browser lab under load (`benchmarks/bench_app.py`)\n\n"
        "The scripted browsers run in a child process: every CPU figure is the lab server's alone "
        "unless labelled *scripted browsers* (their process's own CPU, given beside: they receive "
        "and decode every message, standing in for browsers on other machines) "
        "(1.0 = one core busy): its own process and its worker processes (`app/lab_worker.py`: "
        "flat images, marker detection, the servo controller's step and the display JPEGs run "
        "there, off the server's interpreter lock). **CPU ms per update** is that CPU time over the "
        "updates sent; **updates/s a quiet 2-core machine sustains** = the lower of 2 cores / CPU-s "
        "per update (all processes) and 1 core / the server process's CPU-s per update (its "
        "interpreter lock; the cores it was seen to use if more), shared by the servoing labs in "
        "part 2: the rate this server would reach with the machine to itself. Other work shares "
        "this machine's 2 cores, so the *measured* rates are lower; both are shown, labelled. CPU "
        "time per update also grows with the machine's load (shared caches and cores): it varied "
        "by about ±25 % between runs here. While a servo runs, each update carries the arm, both "
        "camera images and the status; the plots and the frustum textures follow at 2 Hz "
        "(complete again once the run stops).\n\n"
        "## One lab, servo as fast as possible\n\n"
        f"One update = one servo iteration on two rendered {W}×{H} images (detection included), "
        "the display images with overlays, and one batched Viser scene + GUI update read by a "
        "connected websocket client (a slow constant gain: every update is a servo period). "
        "Step columns: mean CPU milliseconds of the server's stepping thread per "
        "part of the step (what the lab's worker process does for it — flat images, detection, the "
        "controller's step, composing and encoding the display images — and the realistic "
        "renderer's images, made on the shared GL thread, are in the CPU per update, not in the "
        "step's).\n\n"
        f"{t1}{before_txt}\n\n"
        "## A class: one lab per browser\n\n"
        "Servoing labs run at the plant's rate (1×: 10 periods/s wanted, one update per period). "
        "The loop hands each lab to the stepping threads as soon as it has work (not after the "
        "slowest lab of a round) and sleeps until the next lab's period is due; a lab that falls "
        "behind catches up, one period per update, while it is less than 0.5 s late "
        "(`app.lab.MAX_LAG_S`). The first row is one lab alone: the pacing, with nothing else to "
        "wait for. "
        "rates are of the labs that servoed through the whole window (*throughout*); "
        "the other labs stay idle. With the realistic renderer each live lab renders smaller, then "
        "flat, images when its stereo pairs exceed the frame-time budget (`app/render_policy.py`); "
        "*images at the end* counts the servoing labs per level. Fits: that many labs press Fit at "
        "once on the same trial data; one shared worker runs them one after the other, the rest "
        "queue (their status says \"Fit queued, N fits ahead\").\n\n"
        f"{t2}\n\n"
        + pacing + "".join(f"{why_rate(r)}\n\n" for r in ten) +
        f"{'PASS' if ok_quiet else 'FAIL'}: ≥ {TARGET_CLIENT_HZ:.0f} updates/s per browser with 10 servoing "
        "(flat) on a quiet 2-core machine (from the CPU per update). "
        f"{'PASS' if ok_measured else 'FAIL'}: the same, measured here under the other work's load "
        "(the slowest servoing browser's updates in the 8 s window, to within one of exact 10 Hz "
        "pacing: 79 or more; a lab paced at exactly 10 Hz sends 80 or 81, one fewer while it "
        "catches up a late period).\n\n"
        "" + "".join(f"{note}\n\n" for note in data.get("notes", []))
        + f"Machine: {data['machine']}. Quick run: {quick}.\n", data.get("meta"))


def main() -> None:
    run = Run(__file__)
    limit_process_blas()  # one BLAS thread, whatever the import order (projkin.threads)
    ap = parser(__doc__, quick="short runs, 10 browsers only (development)")
    ap.add_argument("--robot", choices=["rx90", "ur5", "all"], default="all")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--one-lab-only", type=Path, default=None, metavar="JSON",
                    help="run part 1 (flat) only and write its results to JSON")
    ap.add_argument("--with-class", action="store_true",
                    help="with --one-lab-only: also 10 browsers servoing (flat, 6 s)")
    ap.add_argument("--compare-before", nargs=2, default=None, metavar=("TREE", "COMMIT"),
                    help="part 1 alternately in TREE (a checkout of COMMIT, the older code) and here; "
                         "writes bench_app_before.json in --out")
    ap.add_argument("--repeats", type=int, default=3, help="runs per side of --compare-before")
    ap.add_argument("--report-only", action="store_true", help="rebuild the markdown from the JSON in --out")
    args = ap.parse_args()
    robots = ["rx90", "ur5"] if args.robot == "all" else [args.robot]
    steps = 40 if args.quick else args.steps
    if args.compare_before is not None:
        tree, commit = Path(args.compare_before[0]).resolve(), args.compare_before[1]
        data = compare_before(tree, commit, robots[0], steps, args.repeats)
        write_json(args.out / "bench_app_before.json", data, run.meta())
        print(before_after_table(data))
        return
    if args.report_only:
        data = json.loads((args.out / f"{stem('bench_app', args.quick)}.json").read_text())
        print(f"wrote {write_report(data, args.quick, args.out)}")
        return
    one = [bench_one(r, steps) for r in robots]
    if args.one_lab_only is not None:
        print(table_one(one))
        klass = [bench_class(10, 10, 6.0, 0, "flat")] if args.with_class else []
        write_json(args.one_lab_only, {"one_lab": one, "class": klass, "load_average": os.getloadavg()[0]})
        return
    one.append(bench_one("rx90", steps // 2, renderer="realistic"))
    print(table_one(one), flush=True)
    # (browsers, servoing, seconds per measurement, fits pressed at once, renderer)
    # One lab at 1× first: the pacing alone (it must reach the plant's 10 periods/s).
    cases = ([(1, 1, 4.0, 0, "flat"), (10, 10, 4.0, 3, "flat")] if args.quick else
             [(1, 1, 8.0, 0, "flat"), (10, 10, 8.0, 6, "flat"), (30, 10, 8.0, 6, "flat"), (30, 30, 8.0, 0, "flat"),
              (10, 10, 8.0, 0, "realistic"), (30, 30, 8.0, 0, "realistic")])
    klass, failed = [], []
    for n, k, secs, fits, renderer in cases:
        try:
            r = bench_class(n, k, secs, fits, renderer)
        except SystemExit as e:
            if renderer == "flat":
                raise
            failed.append(f"{n} browsers, {k} servoing, {renderer}: not measured ({e})")
            print(failed[-1], flush=True)
            continue
        klass.append(r)
        print(table_class([r]).splitlines()[-1], flush=True)
    print(table_class(klass))
    load = os.getloadavg()
    shared = (f"{machine()}, shared with other work: load average {load[0]:.1f} at the end "
              "(a load above the CPU count means every measured rate here is lower than on a quiet machine)")
    data = {"meta": run.meta(), "one_lab": one, "class": klass, "failed": failed, "machine": shared,
            "quick": args.quick}
    out = write_report(data, args.quick, args.out)
    write_json(out.with_suffix(".json"), data)
    print(f"wrote {out} and {out.with_suffix('.json').name}")
    ten = [r for r in klass if r["servoing"] == 10 and r["renderer"] == "flat"]
    sys.exit(0 if all(r["quiet_updates_per_s_per_client"] >= TARGET_CLIENT_HZ for r in ten) else 1)


if __name__ == "__main__":
    main()
