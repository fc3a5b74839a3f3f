"""Benchmark of the browser lab: scene + image updates per second while servoing.

Each update is one loop step of ``app.server.LabServer``: one servo iteration (render both
cameras, detect the markers, one control step), the display images with overlays, and one
batched scene + GUI update sent to the connected browsers. A websocket client stays connected
and reads everything the server sends, so encoding and sending are part of the measurement.

    python benchmarks/bench_app.py [--robot rx90] [--steps 200]

Prints a table and writes benchmarks/results/bench_app.md. Target: ≥ 20 updates/s.
"""

from __future__ import annotations

import argparse
import platform
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.lab_state import CommandKind, LabSettings, Phase  # noqa: E402
from app.server import LabServer  # noqa: E402
from projkin.threads import limit_process_blas  # noqa: E402

TARGET_HZ = 20.0


class Reader:
    """A websocket client that registers like a browser and reads all the server sends."""

    def __init__(self, port: int) -> None:
        import msgspec.msgpack
        import viser
        from viser import _messages
        from websockets.sync.client import connect

        self.ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None)
        hello = _messages.ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0), position=(3.0, 0.0, 1.0), fov=1.0, near=0.01, far=100.0,
            image_height=1000, image_width=1600, look_at=(0.0, 0.0, 0.5), up_direction=(0.0, 0.0, 1.0))
        self.ws.send(msgspec.msgpack.encode(hello.as_serializable_dict()))
        self.bytes = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.bytes += len(self.ws.recv(timeout=0.1))
            except TimeoutError:
                continue
            except Exception:
                return

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=2)
        self.ws.close()


def prepare(srv: LabServer) -> None:
    """Trial motions and a fit, through the same loop step as the browser lab."""
    lab = srv.lab
    lab.push(CommandKind.RUN_TRIALS)
    srv.step()
    while lab.state.phase == Phase.TRIALS:
        srv.step()
    lab.push(CommandKind.FIT)
    srv.step()
    while lab.state.phase == Phase.FITTING:
        time.sleep(0.02)
        srv.step()
    if lab.state.model is None:
        raise SystemExit(f"fit failed: {lab.state.status}")


def servo_again(srv: LabServer) -> None:
    srv.lab.push(CommandKind.RANDOM_TARGET)
    srv.lab.push(CommandKind.START_SERVO)


def bench(robot: str, steps: int) -> dict:
    srv = LabServer(port=0, verbose=False, settings=LabSettings(robot=robot), animate=0)
    reader = Reader(srv.port)
    try:
        t = time.perf_counter()
        while len(srv.server.get_clients()) < 1 and time.perf_counter() - t < 10:
            time.sleep(0.02)
        prepare(srv)
        servo_again(srv)
        srv.step()
        lab, gui, scene = srv.lab, srv.gui, srv.scene
        parts = {"servo step (render + detect + control)": [], "display images": [],
                 "scene update": [], "GUI update (images, plots)": [], "total": []}
        iterations = 0
        reader.bytes = 0
        t_all = time.perf_counter()
        for _ in range(steps):
            if lab.state.phase != Phase.SERVOING:
                servo_again(srv)
            # The body of LabServer.step(), timed piece by piece.
            t0 = time.perf_counter()
            lab.tick()
            t1 = time.perf_counter()
            images = gui.render_images()
            small = [img[::2, ::2] for img in images]
            t2 = time.perf_counter()
            with srv.server.atomic():
                scene.update(small)
                t3 = time.perf_counter()
                gui.update(images)
            t4 = time.perf_counter()
            srv._version = lab.state.version
            srv._deliver()
            iterations += lab.state.phase in (Phase.SERVOING, Phase.CONVERGED)
            for key, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0)):
                parts[key].append(dt)
        wall = time.perf_counter() - t_all
        time.sleep(0.3)  # let the reader catch up before counting bytes
        return {
            "robot": robot,
            "steps": steps,
            "updates_per_s": steps / wall,
            "ms": {k: (1e3 * np.mean(v), 1e3 * np.percentile(v, 95)) for k, v in parts.items()},
            "mb_per_s": reader.bytes / wall / 1e6,
            "image_size": lab.image_size,
        }
    finally:
        reader.close()
        srv.stop()


def table(results: list[dict]) -> str:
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


def main() -> None:
    limit_process_blas()  # one BLAS thread, whatever the import order (projkin.threads)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", choices=["rx90", "ur5", "all"], default="all")
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()
    robots = ["rx90", "ur5"] if args.robot == "all" else [args.robot]
    results = [bench(r, args.steps) for r in robots]
    text = table(results)
    print(text)
    ok = all(r["updates_per_s"] >= TARGET_HZ for r in results)
    W, H = results[0]["image_size"]
    out = ROOT / "benchmarks" / "results" / "bench_app.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        "# Lab update rate while servoing (`benchmarks/bench_app.py`)\n\n"
        f"One update = one servo iteration on two rendered {W}×{H} images (detection included), "
        "the display images with overlays, and one batched Viser scene + GUI update read by a "
        "connected websocket client. Columns: mean milliseconds per part of the step.\n\n"
        f"{text}\n\n"
        f"{'PASS' if ok else 'FAIL'}: target ≥ {TARGET_HZ:.0f} updates/s. "
        f"Machine: {platform.machine()}, {platform.python_implementation()} {platform.python_version()}, "
        f"{__import__('os').cpu_count()} CPUs. The lab's loop itself runs at 25 Hz.\n")
    print(f"wrote {out.relative_to(ROOT)}")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
