"""Benchmark of the browser lab: one lab's update rate while servoing, and a class of simulated
browsers (10 and 30), each with its own lab: server CPU with all idle, the update rate of each
servoing browser, and how long fits wait in the shared fit pool.

Part 1: each update is one loop step of ``app.server.LabServer`` for one lab: one servo
iteration (render both cameras, detect the markers, one control step), the display images with
overlays, and one batched scene + GUI update sent to its browser, which reads everything.

Part 2: N scripted browsers (``tests/fake_browser.py``, in this process; they only read) each
get a lab. Idle: nothing pressed, CPU of the whole process over a few seconds. Servoing: k labs
servo at the plant's rate (1×, dt = 0.1 s: 10 periods/s wanted), the rest idle; updates/s per
servoing browser. Fit queue: N labs press Fit at once; the wait before each fit starts.

    python benchmarks/bench_app.py [--quick]

Prints tables and writes benchmarks/results/bench_app.md and bench_app.json (``--quick``:
bench_app_quick.md/json, for development and ``make bench``).
""" 

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from app.lab_state import CommandKind, LabSettings, Phase  # noqa: E402
from app.server import LabServer  # noqa: E402
from fake_browser import FakeBrowser  # noqa: E402
from projkin.threads import limit_process_blas  # noqa: E402

TARGET_HZ = 20.0  # part 1: one lab, as fast as possible
TARGET_CLIENT_HZ = 10.0  # part 2: each servoing browser at the plant's 10 Hz


def cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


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
    dst._accept_model(so.model, so.fit.seconds)


# --- Part 1: one lab, step by step ------------------------------------------------------------

def bench_one(robot: str, steps: int) -> dict:
    srv = LabServer(port=0, verbose=False, settings=LabSettings(robot=robot, playback="as fast as possible"),
                    animate=0)
    browser = FakeBrowser(srv.port)
    try:
        wait(lambda: srv.sessions() and srv.sessions()[0].gui is not None, 30, "a lab")
        s = srv.sessions()[0]
        lab, gui, scene, api = s.lab, s.gui, s.scene, s.api
        prepare(srv, lab)
        parts = {"servo step (render + detect + control)": [], "display images": [],
                 "scene update": [], "GUI update (images, plots)": [], "total": []}
        browser.bytes = 0
        t_all = time.perf_counter()
        for _ in range(steps):
            if lab.state.phase != Phase.SERVOING:
                lab.push(CommandKind.RANDOM_TARGET)
                lab.push(CommandKind.START_SERVO)
            # The body of LabServer._step_session, timed piece by piece.
            t0 = time.perf_counter()
            lab.tick()
            t1 = time.perf_counter()
            images = gui.render_images()
            small = [img[::2, ::2] for img in images]
            t2 = time.perf_counter()
            with api.atomic():
                scene.update(small)
                t3 = time.perf_counter()
                gui.update(images)
            t4 = time.perf_counter()
            s.version = lab.state.version
            srv._deliver(s)
            for key, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0)):
                parts[key].append(dt)
        wall = time.perf_counter() - t_all
        time.sleep(0.3)  # let the reader catch up before counting bytes
        return {
            "robot": robot,
            "steps": steps,
            "updates_per_s": steps / wall,
            "ms": {k: (1e3 * np.mean(v), 1e3 * np.percentile(v, 95)) for k, v in parts.items()},
            "mb_per_s": browser.bytes / wall / 1e6,
            "image_size": lab.image_size,
        }
    finally:
        browser.close()
        srv.stop()


# --- Part 2: a class ---------------------------------------------------------------------------

def bench_class(n_clients: int, n_servo: int, seconds: float, n_fits: int) -> dict:
    srv = LabServer(port=0, verbose=False, animate=0, max_labs=max(32, n_clients)).start()
    browsers = []
    try:
        t0 = time.perf_counter()
        browsers = [FakeBrowser(srv.port) for _ in range(n_clients)]
        wait(lambda: sum(s.gui is not None for s in srv.sessions()) == n_clients, 60 + 2 * n_clients,
             f"{n_clients} labs")
        connect_s = time.perf_counter() - t0
        sessions = [s for s in srv.sessions() if s.gui is not None]
        time.sleep(1.0)  # first updates out

        # Idle: nobody presses anything.
        c0, w0 = cpu_seconds(), time.perf_counter()
        time.sleep(seconds)
        idle_cpu = (cpu_seconds() - c0) / (time.perf_counter() - w0)

        # A model for every lab (one real fit, shared), then k labs servo at 1×.
        src = sessions[0].lab
        with src.state.lock:
            pass
        src.push(CommandKind.RUN_TRIALS)
        wait(lambda: src.state.phase == Phase.TRIALS_DONE, 300, "trial motions")
        src.push(CommandKind.FIT)
        wait(lambda: src.state.phase == Phase.FITTED, 300, "the fit")
        servo = sessions[:n_servo]
        for s in servo[1:]:
            s.lab.push(CommandKind.RESET)  # the same rig: Reset keeps robot and seed
        time.sleep(1.0)
        for s in servo[1:]:
            share_fit(src, s.lab)
        for s in servo:
            # A slow constant gain keeps every lab servoing for the whole window.
            s.lab.state.settings.gain, s.lab.state.settings.lam = "constant", 0.1
            s.lab.push(CommandKind.RANDOM_TARGET)
            s.lab.push(CommandKind.START_SERVO)
        wait(lambda: all(s.lab.state.phase == Phase.SERVOING for s in servo), 30, "servoing")
        u0 = [s.updates for s in servo]
        p0 = [s.lab.state.log.iterations for s in servo]
        b0 = [b.bytes for b in browsers[:n_servo]]
        c0, w0 = cpu_seconds(), time.perf_counter()
        time.sleep(seconds)
        wall = time.perf_counter() - w0
        servo_cpu = (cpu_seconds() - c0) / wall
        still = sum(s.lab.state.phase == Phase.SERVOING for s in servo)
        rates = [(s.updates - u) / wall for s, u in zip(servo, u0)]
        periods = [(s.lab.state.log.iterations - p) / wall for s, p in zip(servo, p0)]
        for s in servo:
            s.lab.push(CommandKind.STOP_SERVO)
        time.sleep(0.5)

        # Fit queue: n_fits labs press Fit at once (the same trial data each).
        fitters = sessions[:n_fits]
        for s in fitters[1:]:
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
        th.join(timeout=60.0 * n_fits + 60)
        waits = sorted(starts[t] - t_press for t in starts)
        totals = sorted(ends[t] - t_press for t in ends)
        return {
            "clients": n_clients, "servoing": n_servo, "connect_s": connect_s,
            "idle_cpu_cores": idle_cpu, "servo_cpu_cores": servo_cpu,
            "updates_per_s": {"min": min(rates), "median": float(np.median(rates)), "max": max(rates)},
            "servo_periods_per_s": {"min": min(periods), "median": float(np.median(periods))},
            "still_servoing": still,
            "mb_per_s_per_browser": float(np.median([(b.bytes - x) / wall / 1e6
                                                     for b, x in zip(browsers[:n_servo], b0)])),
            "fits": len(fitters), "fit_wait_s": {"median": float(np.median(waits)), "max": waits[-1]},
            "fit_done_s": {"median": float(np.median(totals)), "max": totals[-1]},
            "fit_status_seen": sorted(queued_msgs)[:3],
        }
    finally:
        for b in browsers:
            b.close()
        srv.stop()


def table_one(results: list[dict]) -> str:
    lines = ["| robot | updates/s | target | step ms (mean / p95) | servo | images | scene | GUI | sent MB/s |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        ms = r["ms"]
        keys = list(ms)
        lines.append(
            f"| {r['robot']} | {r['updates_per_s']:.1f} | ≥ {TARGET_HZ:.0f} | "
            f"{ms['total'][0]:.1f} / {ms['total'][1]:.1f} | "
            + " | ".join(f"{ms[k][0]:.1f}" for k in keys[:4])
            + f" | {r['mb_per_s']:.2f} |")
    return "\n".join(lines)


def table_class(results: list[dict]) -> str:
    lines = ["| browsers | servoing | CPU all idle (cores) | CPU servoing (cores) | updates/s per servoing "
             "browser (min / median) | servo periods/s (min / median) | MB/s per browser | fits pressed "
             "at once | wait before fit starts (median / max, s) | fit done (median / max, s) |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        u, p, w, d = r["updates_per_s"], r["servo_periods_per_s"], r["fit_wait_s"], r["fit_done_s"]
        lines.append(f"| {r['clients']} | {r['servoing']} | {r['idle_cpu_cores']:.3f} | {r['servo_cpu_cores']:.2f} | "
                     f"{u['min']:.1f} / {u['median']:.1f} | {p['min']:.1f} / {p['median']:.1f} | "
                     f"{r['mb_per_s_per_browser']:.2f} | {r['fits']} | {w['median']:.1f} / {w['max']:.1f} | "
                     f"{d['median']:.1f} / {d['max']:.1f} |")
    return "\n".join(lines)


def main() -> None:
    limit_process_blas()  # one BLAS thread, whatever the import order (projkin.threads)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", choices=["rx90", "ur5", "all"], default="all")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--quick", action="store_true", help="short runs, 10 browsers only (development)")
    args = parser.parse_args()
    robots = ["rx90", "ur5"] if args.robot == "all" else [args.robot]
    steps = 40 if args.quick else args.steps
    one = [bench_one(r, steps) for r in robots]
    t1 = table_one(one)
    print(t1, flush=True)
    # (browsers, servoing, seconds per measurement, fits pressed at once)
    cases = [(10, 10, 3.0, 3)] if args.quick else [(10, 10, 8.0, 6), (30, 10, 8.0, 6), (30, 30, 8.0, 6)]
    klass = []
    for n, k, secs, fits in cases:
        r = bench_class(n, k, secs, fits)
        klass.append(r)
        print(table_class([r]).splitlines()[-1], flush=True)
    t2 = table_class(klass)
    print(t2)
    ok1 = all(r["updates_per_s"] >= TARGET_HZ for r in one)
    ten = [r for r in klass if r["servoing"] == 10]
    ok2 = all(r["updates_per_s"]["min"] >= TARGET_CLIENT_HZ for r in ten)
    W, H = one[0]["image_size"]
    load = os.getloadavg()
    machine = (f"{platform.machine()}, {platform.python_implementation()} {platform.python_version()}, "
               f"{os.cpu_count()} CPUs shared with other work: load average {load[0]:.1f} at the end "
               "(a load above the CPU count means every figure here is lower than on a quiet machine)")
    # A quick run never overwrites the full one's report.
    out = ROOT / "benchmarks" / "results" / ("bench_app_quick.md" if args.quick else "bench_app.md")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        "# The browser lab under load (`benchmarks/bench_app.py`)\n\n"
        "## One lab, servo as fast as possible\n\n"
        f"One update = one servo iteration on two rendered {W}×{H} images (detection included), "
        "the display images with overlays, and one batched Viser scene + GUI update read by a "
        "connected websocket client. Columns: mean milliseconds per part of the step.\n\n"
        f"{t1}\n\n{'PASS' if ok1 else 'FAIL'}: target ≥ {TARGET_HZ:.0f} updates/s.\n\n"
        "## A class: one lab per browser\n\n"
        "Scripted browsers in the benchmark's own process (they read every byte; their threads "
        "count in the CPU figures, which are of the whole process: 1.0 = one core busy). Servoing "
        "labs run at the plant's rate (1×: 10 periods/s wanted) with the flat renderer "
        "(`app/render.py`); the other labs stay idle. Fits: that many labs press Fit at once on "
        "the same trial data; one shared worker runs them one after the other, the rest queue "
        "(their status says \"Fit queued, N fits ahead\").\n\n"
        f"{t2}\n\n{'PASS' if ok2 else 'FAIL'}: ≥ {TARGET_CLIENT_HZ:.0f} updates/s for every browser with "
        "10 servoing. The realistic renderer's figure is not measured here: that renderer is not "
        "on this branch.\n\n"
        f"Machine: {machine}. Quick run: {args.quick}.\n")
    (out.with_suffix(".json")).write_text(json.dumps({"one_lab": one, "class": klass, "machine": machine,
                                                      "quick": args.quick}, indent=2, default=float) + "\n")
    print(f"wrote {out.relative_to(ROOT)} and {out.with_suffix('.json').name}")
    sys.exit(0 if ok1 and ok2 else 1)


if __name__ == "__main__":
    main()
