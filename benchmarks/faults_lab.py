"""The fault campaign's parts beyond the JSON inputs (benchmarks/faults.py runs them):

- **images**: hostile image files through ``detect`` and ``trials-from-images`` — a PNG header
  declaring 30000×30000 pixels, a sparse 300 MB file behind a PNG header, truncated PNGs, random
  bytes, an empty file, index paths outside the folder (``..``, absolute, a symlink out): exit 0,
  or exit 2 with exactly one ``error:`` line (decoder noise included: fd 2 is what is judged),
  never ``internal:``;
- **models**: operators scaled by 1e300 or all zero through ``predict`` and ``check-target``:
  refused at load, the one line naming the file;
- **killed writers**: temporary files of dead writers beside an output are gone after a run;
- **the lab**: a presenter's lab on a loopback server, a watcher, a connection that never
  finishes the handshake and a garbage sender sending forged GUI updates (any attribute, any
  value, to any widget), forged uploads (lying sizes, oversize) and undecodable bytes: the
  presenter's widgets keep their callbacks, props and values, no loop error, each misbehaving
  connection logged at most once and closed, and the presenter's button still works.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import struct
import sys
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def png_header(width: int, height: int) -> bytes:
    """A PNG declaring width × height 1-bit pixels, with a few bytes of data."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


@contextlib.contextmanager
def fd_captured():
    """stdout and stderr of this process, at the file descriptors too (C libraries write there)."""
    out, err = io.StringIO(), io.StringIO()
    with tempfile.TemporaryFile() as raw:
        saved = os.dup(2)
        os.dup2(raw.fileno(), 2)
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                yield out, err
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            raw.seek(0)
            err.write(raw.read().decode("utf-8", "replace"))


def run_cli_fd(args: list[str]) -> tuple[object, str, str]:
    from projkin import cli

    with fd_captured() as (out, err):
        try:
            code: object = cli.main(args)
        except BaseException as e:  # anything escaping main is a violation
            code = f"escaped {type(e).__name__}: {e}"
    return code, out.getvalue(), err.getvalue()


def _one_line(t, label: str, code, err: str, *fragments: str) -> None:
    t.tried += 1
    where = f"{label}: exit {code}, stderr {err.strip()[:200]!r}"
    t.check(code in (0, 2), where)
    t.check("Traceback" not in err and "internal:" not in err, where)
    if code == 2:
        lines = err.splitlines()
        t.check(len(lines) == 1 and lines[0].startswith("error: "), where)
        for f in fragments:
            t.check(f in err, f"{where} (expected {f!r})")


def image_faults(t, folder: Path, rng: np.random.Generator, n_random: int) -> None:
    import cv2

    d = folder / "images"
    d.mkdir()
    ok, buf = cv2.imencode(".png", rng.integers(0, 255, (96, 128), dtype=np.uint8))
    good = buf.tobytes()
    (d / "good.png").write_bytes(good)
    files = {"big.png": png_header(30000, 30000), "wide.png": png_header(2**31 - 1, 1), "empty.png": b""}
    for k in range(n_random):
        cut = int(rng.integers(1, len(good)))
        files[f"cut{k}.png"] = good[:cut]
        files[f"noise{k}.png"] = bytes(rng.integers(0, 256, int(rng.integers(1, 4000)), dtype=np.uint8))
        files[f"flip{k}.png"] = bytes(b ^ (0xFF if rng.random() < 0.01 else 0) for b in good)
    for name, data in files.items():
        (d / name).write_bytes(data)
    with open(d / "sparse.png", "wb") as f:
        f.write(png_header(100, 100))
        f.truncate(300 * 2**20)
    for name in [*files, "sparse.png"]:
        code, _out, err = run_cli_fd(["detect", str(d / name), str(d / "good.png"), "--n-markers", "1", "--aruco",
                                      "DICT_4X4_50", "--ids", "0"])
        _one_line(t, f"detect {name}", code, err, name)
    outside = folder / "outside.png"
    outside.write_bytes(good)
    os.symlink(outside, d / "link.png")
    for name in ("../outside.png", str(outside), "link.png", "big.png", "cut0.png", "sparse.png"):
        index = {"format": "projkin-images/1", "n_markers": 1, "markers": {"aruco": "DICT_4X4_50", "ids": [0]},
                 "samples": [{"q": [0.0], "joint": 0, "left": name, "right": "good.png"}]}
        (d / "index.json").write_text(json.dumps(index))
        code, _out, err = run_cli_fd(["trials-from-images", str(d / "index.json"), "-o", str(folder / "t.json")])
        _one_line(t, f"trials-from-images {name}", code, err)
        t.check(code == 2, f"trials-from-images {name}: exit {code}")


def model_faults(t, folder: Path, model: dict, target: dict) -> None:
    (folder / "target.json").write_text(json.dumps(target))
    for name, scale in (("huge", 1e300), ("zero", 0.0), ("overflow", 1e80)):
        bad = dict(model, operators=(np.asarray(model["operators"]) * scale).tolist())
        path = folder / f"m_{name}.json"
        path.write_text(json.dumps(bad))
        q = ",".join(["0"] * int(model["n_joints"]))
        for args in (["predict", str(path), "--q", q], ["check-target", str(path), str(folder / "target.json")]):
            code, _out, err = run_cli_fd(args)
            _one_line(t, " ".join([args[0], name]), code, err, path.name)
            t.check(code == 2, f"{args[0]} {name}: exit {code} (an unusable model must be refused)")


def killed_writer_faults(t, folder: Path, trials: dict) -> None:
    d = folder / "writers"
    d.mkdir()
    (d / "t.json").write_text(json.dumps(trials))
    stale = [d / f".model.json.{pid}.abcd{k}.tmp" for k, pid in enumerate((999_999_991, 999_999_992))]
    for p in stale:
        p.write_text("{")
    code, _out, err = run_cli_fd(["calibrate", str(d / "t.json"), "-o", str(d / "model.json")])
    _one_line(t, "calibrate after killed writers", code, err)
    t.check(not any(p.exists() for p in stale), "stale temporary files of killed writers left")


def lab_faults(t, rng: np.random.Generator, n_messages: int) -> None:
    """Forged and garbage messages against a presenter's lab (see the module docstring)."""
    sys.path.insert(0, str(ROOT / "tests"))
    from fake_browser import FakeBrowser
    from helpers.lab import open_lab, wait_for
    from viser import _messages

    from app.lab_state import Phase
    from app.server import LabServer

    logged: list[str] = []
    srv = LabServer(port=0, verbose=False, animate=0, rate_hz=30.0, presenter=True, worker_processes=0,
                    handshake_timeout_s=3.0).start()
    srv.guard.log = logged.append
    try:
        presenter, s = open_lab(srv)
        wait_for(lambda: srv.presenter_id is not None, 10, "a presenter", srv)
        watcher, _ = open_lab(srv)
        half_open = FakeBrowser(srv.port, hello=False)
        garbage, _ = open_lab(srv)
        gui = s.gui
        from viser._gui_handles import _GuiInputHandle

        handles = [h for h in vars(gui).values() if isinstance(h, _GuiInputHandle)]  # the input widgets
        handles += list(gui.goal_sliders)
        before = {id(h): (list(h._impl.update_cb), h._impl.props, h.value) for h in handles}
        attrs = ["value", "update_cb", "removed", "props", "sync_cb", "is_button", "update_timestamp", "uuid"]
        values = [None, 1, -1e308, "x" * 1000, [], {}, True, [1, 2, 3], float("nan"), 10**30]

        def send(who, message) -> None:
            t.tried += 1
            with contextlib.suppress(Exception):  # closed by the server meanwhile: as it should
                who.send(message)

        for k in range(n_messages):
            h = handles[int(rng.integers(len(handles)))]
            value = values[int(rng.integers(len(values)))]
            if k % 3 == 0:  # the watcher: values only (read-only: dropped, it stays connected)
                send(watcher, _messages.GuiUpdateMessage(h._impl.uuid, {"value": value}))
                continue
            who = (garbage, half_open)[k % 2]  # any attributes: misbehaving, closed
            keys = rng.choice(attrs, size=int(rng.integers(1, 3)), replace=False)
            send(who, _messages.GuiUpdateMessage(h._impl.uuid, {str(key): value for key in keys}))
        for who in (watcher, half_open):  # a lying upload: 1 KB declared, 8 MB sent
            tid = f"forged-upload-{id(who)}"
            send(who, _messages.FileTransferStartUpload(source_component_uuid=gui.upload._impl.uuid, transfer_uuid=tid,
                                                        filename="x.json", mime_type="application/json",
                                                        part_count=8, size_bytes=1024))
            for i in range(8):
                send(who, _messages.FileTransferPart(source_component_uuid=gui.upload._impl.uuid, transfer_uuid=tid,
                                                     part_index=i, content=b"x" * 2**20))
        with contextlib.suppress(Exception):
            garbage.ws.send(b"\x00\xff not msgpack")  # undecodable: Viser drops the connection
        t.tried += 1
        wait_for(lambda: srv.guard.dropped >= n_messages // 3, 30, "the forged messages", srv)
        time.sleep(1.0)
        for h in handles:
            cbs, props, value = before[id(h)]
            same_value = value == h.value or (isinstance(value, float) and np.isnan(value) and np.isnan(h.value))
            t.check(h._impl.update_cb == cbs and h._impl.props is props and same_value,
                    f"lab: the presenter's widget {h._impl.uuid} was changed by a forged message")
            t.check(not h._impl.removed, f"lab: widget {h._impl.uuid} removed by a forged message")
        t.check(s.lab.state.phase == Phase.IDLE, f"lab: forged messages moved the lab to {s.lab.state.phase}")
        t.check(srv.loop_error is None, f"lab: loop error {srv.loop_error!r}")
        held = sum(len(api.gui._current_file_upload_states) for api in [srv.server, *srv.server.get_clients().values()])
        t.check(held == 0, f"lab: {held} forged uploads held")
        # the garbage sender is closed (the presenter is not); the silent one after the handshake timeout
        try:
            wait_for(lambda: garbage.closed and half_open.closed, 10, "the misbehaving connections to close", srv)
        except AssertionError as e:
            t.check(False, f"lab: {e}")
        # one line per misbehaving connection, and one for the undecodable bytes (no traceback)
        t.check(len(logged) <= 4, f"lab: {len(logged)} log lines for 3 misbehaving connections: {logged}")
        t.check(not presenter.closed and not watcher.closed, "lab: the presenter or the watcher was closed")
        # 100 connections that register and never answer the lab's localStorage read: they hold no
        # lab and do not delay the presenter's click
        mutes = [FakeBrowser(srv.port, answers=False) for _ in range(100)]
        t.tried += len(mutes)
        labs = len(srv.sessions())
        presenter.click(gui.run_trials)
        try:
            wait_for(lambda: s.lab.state.phase != Phase.IDLE, 10, "the presenter's click", srv, s.lab)
        except AssertionError as e:
            t.check(False, f"lab: {e}")
        t.check(len(srv.sessions()) == labs, f"lab: mute connections took {len(srv.sessions()) - labs} labs")
        t.tried += 1
        for b in (presenter, watcher, half_open, garbage, *mutes):
            b.close()
    finally:
        srv.stop()
