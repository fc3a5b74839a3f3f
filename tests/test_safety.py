"""Safety and limits: the speed cap holds last, time stamps are checked, ``-o`` writes into what
it names, signals end a run cleanly at any time, declared sizes are checked before allocating,
BLAS threads are limited whatever the import order, and the lab's upload reads files as the CLI.

The CLI runs as a user runs it (``python -m projkin`` in a subprocess, the sources under test).
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO
from helpers.cli import env, run_projkin
from helpers.data import RECORDED, needs_recorded
from helpers.models import projective_model  # a model with genuine projective rotations

from projkin import io as pio
from projkin.control.config import ServoConfig
from projkin.control.safety import TimeStamps, safe_command
from projkin.control.servo import Servo
from projkin.geometry.kinematics import predict


@pytest.fixture
def servo_files(tmp_path):
    model = projective_model()
    pio.save_model(model, tmp_path / "model.json")
    tl, tr = predict(model, np.zeros((1, 6)))
    (tmp_path / "target.json").write_text(json.dumps({"left": tl[0].tolist(), "right": tr[0].tolist()}))
    (tmp_path / "limits.json").write_text(json.dumps({"lower": [-0.3] * 6, "upper": [0.3] * 6}))
    return model, tmp_path


def reading(model, q) -> dict:
    left, right = predict(model, np.asarray(q, float)[None])
    return {"q": list(map(float, q)), "left": left[0].tolist(), "right": right[0].tolist()}


# ------------------------------------------------------------------------------------------------
# 1. The speed cap is applied last


def test_safe_command_caps_after_the_limits():
    rng = np.random.default_rng(0)
    lo, hi = -np.ones(6) * 0.3, np.ones(6) * 0.3
    for _ in range(500):
        q = rng.uniform(-2, 2, 6)  # mostly outside the limits
        qdot = rng.normal(scale=5.0, size=6)
        v = safe_command(q, qdot, 0.1, 0.5, lo, hi)
        assert np.all(np.abs(v) <= 0.5), v
        inside = (q >= lo) & (q <= hi)
        q_next = q + 0.1 * v
        # A joint inside its limits stays inside; one outside never moves further out.
        assert np.all((q_next[inside] >= lo[inside] - 1e-12) & (q_next[inside] <= hi[inside] + 1e-12))
        out = ~inside
        assert np.all(np.abs(np.clip(q_next[out], lo[out], hi[out]) - q_next[out])
                      <= np.abs(np.clip(q[out], lo[out], hi[out]) - q[out]) + 1e-12)
    assert np.array_equal(safe_command(np.zeros(3), [np.nan, 1.0, 0.0], 0.1, 1.0), np.zeros(3))


def test_servo_and_baselines_cap_readings_outside_the_limits(servo_files):
    from projkin.baselines import BroydenConfig, BroydenUVS

    model, _ = servo_files
    tl, tr = predict(model, np.zeros((1, 6)))
    lo, hi = -np.ones(6) * 0.3, np.ones(6) * 0.3
    servos = [Servo(model, tl[0], tr[0], ServoConfig(max_qdot=0.5, q_lower=lo, q_upper=hi, law=law))
              for law in ("model", "jacobian")]
    servos.append(BroydenUVS(6, tl[0], tr[0], BroydenConfig(max_qdot=0.5, q_lower=lo, q_upper=hi)))
    rng = np.random.default_rng(1)
    for _ in range(12):
        q = rng.uniform(-1.2, 1.2, 6)
        r = reading(model, q)
        for s in servos:
            qdot = np.asarray(s.step(q, np.array(r["left"]), np.array(r["right"])).qdot)
            assert np.all(np.abs(qdot) <= 0.5), (type(s).__name__, qdot)


def test_cli_servo_cap_holds_outside_the_limits(servo_files):
    model, d = servo_files
    rng = np.random.default_rng(2)
    lines = [json.dumps(reading(model, rng.uniform(-1.5, 1.5, 6))) for _ in range(40)]
    r = run_projkin("servo", d / "model.json", "--target", d / "target.json", "--max-qdot", "0.5",
            "--joint-limits", d / "limits.json", stdin="\n".join(lines) + "\n")
    assert r.returncode == 0, r.stderr
    answers = [json.loads(a) for a in r.stdout.splitlines()]
    assert len(answers) == 40
    assert sum(np.any(np.asarray(a["qdot"]) != 0) for a in answers) > 20  # it does move
    for a in answers:
        assert max(abs(v) for v in a["qdot"]) <= 0.5, a


# ------------------------------------------------------------------------------------------------
# 2. Time stamps


def test_time_stamps_checker():
    ts = TimeStamps()
    assert ts.check(None) == (None, None)
    assert ts.check(5) == (5.0, None)
    t, w = ts.check(5.0)
    assert t == 5.0 and "repeats" in w
    for bad, fragment in ((10**400, "digits"), (1e308, "implausible"), (float("nan"), "finite"),
                          (float("inf"), "finite"), (True, "bool"), ("3", "str"), (4.0, "out of order")):
        with pytest.raises(ValueError, match=fragment):
            ts.check(bad)
    assert ts.check(6.0) == (6.0, None)  # the refused ones changed nothing


def test_cli_servo_survives_any_time_stamp(servo_files):
    model, d = servo_files
    ok = reading(model, np.full(6, 0.05))

    def line(t_text: str) -> str:
        text = json.dumps(ok)
        return text[:-1] + f', "t": {t_text}}}'

    stdin = "\n".join([
        line("1" + "0" * 400),  # 401 digits
        line("1.0"),
        line("1e308"),
        line("NaN"),
        line("0.5"),  # out of order
        line("1.0"),  # repeated
        line("2.0"),
        json.dumps(ok),  # no t at all
    ]) + "\n"
    r = run_projkin("servo", d / "model.json", "--target", d / "target.json", stdin=stdin)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    a = [json.loads(x) for x in r.stdout.splitlines()]
    assert len(a) == 8
    for k, fragment in ((0, "digits"), (2, "implausible"), (3, "finite"), (4, "out of order")):
        assert a[k]["qdot"] == [0.0] * 6 and fragment in a[k]["error"], a[k]
        assert a[k]["error"].startswith(f"line {k + 1}: t: ")
    assert "error" not in a[1] and a[1]["t"] == 1.0 and abs(a[1]["valid_until"] - 1.1) < 1e-12
    assert np.any(np.asarray(a[1]["qdot"]) != 0)
    assert "error" not in a[5] and "repeats" in a[5]["warning"]
    assert "error" not in a[6] and "warning" not in a[6] and a[6]["t"] == 2.0
    assert "error" not in a[7] and "t" not in a[7]


# ------------------------------------------------------------------------------------------------
# 3. -o writes into what it names


def test_write_output_follows_symlinks_and_keeps_the_mode(tmp_path):
    target = tmp_path / "real.json"
    target.write_text("old")
    target.chmod(0o640)
    link = tmp_path / "link.json"
    link.symlink_to(target)
    pio.write_output(link, "new\n")
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert target.read_text() == "new\n" and stat.S_IMODE(target.stat().st_mode) == 0o640
    dangling = tmp_path / "dangling.json"
    dangling.symlink_to(tmp_path / "created.json")
    pio.write_output(dangling, "x")
    assert dangling.is_symlink() and (tmp_path / "created.json").read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["created.json", "dangling.json", "link.json", "real.json"]
    with pytest.raises(ValueError, match="does not exist"):
        pio.write_output(tmp_path / "nope" / "x.json", "x")
    with pytest.raises(ValueError, match="is a directory"):
        pio.write_output(tmp_path, "x")


def test_write_output_devices_in_place_and_stdout(tmp_path, capfd):
    pio.write_output("/dev/null", "into the device\n")
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    if os.path.exists("/dev/full"):
        with pytest.raises(ValueError, match="/dev/full: cannot write"):
            pio.write_output("/dev/full", "x" * 10)
        assert stat.S_ISCHR(os.stat("/dev/full").st_mode)
    pio.write_output("-", "to stdout\n")
    assert capfd.readouterr().out == "to stdout\n"


def read_fifo(path: Path, out: list) -> threading.Thread:
    def reader():
        with open(path, "rb") as f:
            out.append(f.read())

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    return th


def test_write_output_into_a_fifo(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got: list = []
    th = read_fifo(fifo, got)
    pio.write_output(fifo, "through the pipe\n")
    th.join(10)
    assert got == [b"through the pipe\n"] and stat.S_ISFIFO(fifo.stat().st_mode)


@pytest.mark.slow
@needs_recorded
def test_calibrate_into_a_fifo_a_symlink_and_stdout(tmp_path):
    fifo = tmp_path / "model.fifo"
    os.mkfifo(fifo)
    got: list = []
    th = read_fifo(fifo, got)
    r = run_projkin("calibrate", RECORDED, "-o", fifo, "-q")
    th.join(30)
    assert r.returncode == 0, r.stderr
    assert stat.S_ISFIFO(fifo.stat().st_mode)
    assert pio.model_from_json(json.loads(got[0]), "fifo").n_joints == 6

    target = tmp_path / "models" / "rx90.json"
    target.parent.mkdir()
    target.write_text("old")
    link = tmp_path / "current.json"
    link.symlink_to(target)
    r = run_projkin("calibrate", RECORDED, "-o", link, "-q")
    assert r.returncode == 0, r.stderr
    assert link.is_symlink() and pio.load_model(target).n_joints == 6

    for name in ("-", "/dev/stdout"):  # /dev/stdout: a pipe here, written as it is, not replaced
        r = run_projkin("calibrate", RECORDED, "-o", name, "-q")
        assert r.returncode == 0, r.stderr
        assert pio.model_from_json(json.loads(r.stdout), "stdout").n_markers == 4  # the model alone
        assert "overall RMS" in r.stderr  # the report moved to stderr


# ------------------------------------------------------------------------------------------------
# 4. Signals at any time, and twice


def handlers_installed(pid: int) -> bool:
    """Whether the process catches both SIGINT and SIGTERM (its first act, see projkin.cli.entry)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return True
    caught = int(status.split("SigCgt:")[1].split()[0], 16)
    return all(caught >> (s - 1) & 1 for s in (signal.SIGINT, signal.SIGTERM))


def interrupted_run(out: Path, sig: int, delay: float, second: float | None = None) -> tuple:
    p = subprocess.Popen([sys.executable, "-m", "projkin", "calibrate", str(RECORDED), "-o", str(out), "-q"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
    # Delays count from the moment projkin runs (the interpreter's own start-up, ~30 ms, is
    # Python's: see README "Safety").
    t0 = time.monotonic()
    while not handlers_installed(p.pid) and time.monotonic() - t0 < 10:
        time.sleep(0.001)
    time.sleep(delay)
    p.send_signal(sig)
    if second is not None:
        time.sleep(second)
        try:
            p.send_signal(sig)
        except ProcessLookupError:
            pass
    stdout, stderr = p.communicate(timeout=60)
    return p.returncode, stdout, stderr


@pytest.mark.slow
@needs_recorded
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_sweep(tmp_path, sig):
    expected = {signal.SIGINT: (130, "error: interrupted\n"), signal.SIGTERM: (143, "error: terminated\n")}[sig]
    cases = [(d, None) for d in (0.0, 0.02, 0.05, 0.1, 0.2, 0.35, 0.6, 1.0)] + [(0.05, 0.02), (0.3, 0.02)]
    finished = []
    for delay, second in cases:
        out_dir = tmp_path / f"{delay}-{second}"
        out_dir.mkdir()
        out = out_dir / "model.json"
        code, stdout, stderr = interrupted_run(out, sig, delay, second)
        assert "Traceback" not in stderr, (delay, second, stderr)
        if code == 0:  # finished before the signal: then complete
            assert pio.load_model(out).n_joints == 6
            finished.append((delay, second))
            continue
        assert (code, stderr) == expected, (delay, second, code, stderr)
        left = os.listdir(out_dir)
        if left:  # the signal came after the write: then the file is complete, and nothing else is there
            assert left == ["model.json"] and pio.load_model(out).n_joints == 6, (delay, second, left)
        else:
            assert stdout == ""
    # The sweep tests signals only if they land. The calibration of the recorded data takes over a
    # second of CPU after the handlers are installed (1.5 s for the whole process here), so a run
    # never finishes within 0.2 s of them, on any machine, at any load: those signals all land.
    early = [c for c in cases if c[0] <= 0.2]
    assert not set(early) & set(finished), f"runs that finished before an early signal: {finished}"


# ------------------------------------------------------------------------------------------------
# 5. Declared sizes


def test_huge_n_markers_is_refused_before_allocating(tmp_path):
    doc = {"format": "projkin-trials/1", "image_size": [640, 480], "n_markers": 1000000000,
           "samples": [{"q": [0.1 * k, 0.0], "joint": 0, "left": [[1, 2]] * 4, "right": [[1, 2]] * 4}
                       for k in range(4)]}
    path = tmp_path / "t.json"
    path.write_text(json.dumps(doc))
    r = run_projkin("calibrate", path, "-o", tmp_path / "m.json")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.startswith(f"error: {path}: samples[0].left: expected 1000000000 markers (n_markers), got 4")
    assert "MemoryError" not in r.stderr and not (tmp_path / "m.json").exists()


# ------------------------------------------------------------------------------------------------
# 6. BLAS threads


def test_hot_paths_limit_blas_threads_whatever_the_import_order():
    from threadpoolctl import threadpool_info, threadpool_limits

    from projkin import threads
    from projkin.estimation.calibration import calibrate
    from projkin.metric import self_calibrate

    for f in (calibrate, self_calibrate, Servo.step):
        assert getattr(f, "__wrapped__", None) is not None, f  # decorated with single_threaded
    seen = []

    @threads.single_threaded
    def probe():
        seen.extend(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")

    with threadpool_limits(limits=2, user_api="blas"):  # as if numpy had started 2 threads
        probe()
        after = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
    if seen:  # no BLAS loaded: nothing to limit
        assert set(seen) == {1}
        assert set(after) <= {2} and after  # restored on the way out


# ------------------------------------------------------------------------------------------------
# 7. One loader for the CLI and the lab's upload


@needs_recorded
def test_lab_upload_reads_as_the_cli(tmp_path):
    from app.lab import Lab

    content = RECORDED.read_bytes()
    bom = tmp_path / "bom.json"
    bom.write_bytes(b"\xef\xbb\xbf" + content)
    assert pio.load_trials(bom).n_samples == pio.trials_from_bytes(b"\xef\xbb\xbf" + content, "bom.json").n_samples
    lab = Lab()
    lab.transfer.load_trials("bom.json", b"\xef\xbb\xbf" + content)
    assert lab.state.trials.n_samples == pio.load_trials(RECORDED).n_samples
    garbage = bytes(range(256)) * 4
    (tmp_path / "g.bin").write_bytes(garbage)
    r = run_projkin("calibrate", tmp_path / "g.bin", "-o", tmp_path / "m.json")
    with pytest.raises(ValueError) as e:
        lab.transfer.load_trials("g.bin", garbage)
    assert str(e.value).startswith("g.bin: not a JSON trials file")
    assert r.stderr == f"error: {tmp_path / 'g.bin'}: {str(e.value)[len('g.bin: '):]}\n"


# ------------------------------------------------------------------------------------------------
# 5. Many samples: the large-problem solver (normal equations in chunks) finds what scipy's does


def test_large_problem_solver_matches_scipy(monkeypatch):
    from projkin.estimation import bundle, chunked
    from projkin.estimation.calibration import calibrate
    from projkin.sim.scene import make_scene
    from projkin.sim.trials import make_trials, observe_many, random_configurations
    from projkin.trials import TrialData

    rng = np.random.default_rng(4)
    scene = make_scene("rx90")
    t = make_trials(scene, span=0.6, n_positions=9, sigma=0.1, rng=rng, truth=False)
    q = random_configurations(scene, 60, max_offset=0.3, rng=rng)
    left, right = observe_many(scene, q, sigma=0.1, rng=rng)
    t = TrialData(image_size=t.image_size, q=np.r_[t.q, q], joint=np.r_[t.joint, -np.ones(60, int)],
                  left=np.r_[t.left, left], right=np.r_[t.right, right], reference_q=t.reference_q)
    assert t.n_samples * 16 < bundle.LARGE_PROBLEM_RESIDUALS  # scipy's trf by default
    reference = calibrate(t)
    monkeypatch.setattr(bundle, "LARGE_PROBLEM_RESIDUALS", 0)
    monkeypatch.setattr(chunked, "CHUNK_SAMPLES", 40)  # several chunks
    large = calibrate(t)
    assert large.residual_rms_px < 0.16  # the noise floor (σ = 0.1 px → ~0.14 px RMS)
    assert abs(large.residual_rms_px - reference.residual_rms_px) < 1e-3 * reference.residual_rms_px
    held_out = random_configurations(scene, 30, max_offset=0.3, rng=rng)
    a, b = np.stack(predict(reference, held_out)), np.stack(predict(large, held_out))
    assert np.nanmax(np.linalg.norm(a - b, axis=-1)) < 0.05  # px: the same model


# ------------------------------------------------------------------------------------------------
# The fault campaign (benchmarks/faults.py), its quick subset


@pytest.mark.slow
def test_fault_campaign_quick_subset_has_no_violations():
    import importlib.util

    spec = importlib.util.spec_from_file_location("faults_campaign", REPO / "benchmarks" / "faults.py")
    faults = importlib.util.module_from_spec(spec)
    sys.modules["faults_campaign"] = faults  # its dataclasses look their module up
    try:
        spec.loader.exec_module(faults)
    finally:
        sys.modules.pop("faults_campaign", None)
    result = faults.main(quick=True, seed=1, startup=0, write=False)
    assert result["mutated inputs"]["tried"] == 40 and result["servo stream lines"]["tried"] == 300
    assert result["signals"]["tried"] == 8
    assert result["total_violations"] == 0, {k: v for k, v in result.items() if isinstance(v, dict)}


def test_progress_says_a_long_stage_is_still_working():
    import io as stdio

    from projkin.cli import common as cli_common

    stream = stdio.StringIO()
    p = cli_common.Progress(stream)
    p.HEARTBEAT_S = 0.05
    p._stop.set()  # restart the heartbeat with the short period
    p._thread.join(5)
    p._stop.clear()
    p._thread = threading.Thread(target=p._heartbeat, daemon=True)
    p._thread.start()
    p("step 3: chain and markers free", 0.6)
    t0 = time.monotonic()  # a heartbeat every 0.05 s: wait for one, however loaded the machine
    while stream.getvalue().count("\n") < 2 and time.monotonic() - t0 < 10:
        time.sleep(0.01)
    p.close()
    p._thread.join(5)
    lines = stream.getvalue().splitlines()
    assert lines[0] == "[calibrate] step 3: chain and markers free  60%"
    assert any(line.startswith("[calibrate] step 3: chain and markers free (still working, 0m00s)") for line in lines[1:])
    n = len(stream.getvalue())
    time.sleep(0.2)
    assert len(stream.getvalue()) == n  # silent once closed
