"""The ``projkin`` command (interface.md), run as a user runs it: ``python -m projkin`` in a subprocess.

Bad input of every kind must give exit code 2, exactly one stderr line ``error: ...``, no
traceback, and leave the output file untouched. The end-to-end tests calibrate the recorded data.
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import warnings
from importlib.metadata import entry_points
from pathlib import Path

import numpy as np
import pytest
from helpers.cli import assert_error, env, run_projkin
from helpers.data import RECORDED, needs_recorded
from helpers.models import projective_model

from projkin import cli
from projkin import io as pio
from projkin.cli import common as cli_common
from projkin.io import jsonfile

SENTINEL = "sentinel: must survive any failed run\n"


# ------------------------------------------------------------------------------------------------
# Inputs


def trials_doc(n_joints: int = 6, n_markers: int = 4, per_joint: int = 5) -> dict:
    """A valid projkin-trials/1 document (random images: fine for everything but fitting)."""
    rng = np.random.default_rng(0)
    ref = [0.1 * (i + 1) for i in range(n_joints)]
    samples = []
    for j in range(n_joints):
        for k in range(per_joint):
            q = list(ref)
            q[j] += 0.15 * (k - per_joint // 2)
            pts = rng.uniform(100, 900, (2, n_markers, 2)).tolist()
            samples.append({"q": q, "joint": j, "left": pts[0], "right": pts[1]})
    return {"format": "projkin-trials/1", "image_size": [1024, 768], "n_markers": n_markers,
            "reference_q": ref, "samples": samples}


def dump(path: Path, obj) -> Path:
    path.write_text(obj if isinstance(obj, str) else json.dumps(obj), encoding="utf-8")
    return path


@pytest.fixture
def sentinel(tmp_path) -> Path:
    out = tmp_path / "out" / "model.json"
    out.parent.mkdir()
    out.write_text(SENTINEL)
    return out


def assert_untouched(out: Path) -> None:
    assert out.read_text() == SENTINEL
    assert sorted(os.listdir(out.parent)) == [out.name], "temporary files left behind"


# ------------------------------------------------------------------------------------------------
# Usage


def test_help_and_version():
    r = run_projkin("--help")
    assert r.returncode == 0 and r.stderr == ""
    for command in ("calibrate", "predict", "servo", "metric"):
        assert command in r.stdout
    r = run_projkin("servo", "--help")
    assert r.returncode == 0 and "--target" in r.stdout and "--max-qdot" in r.stdout
    r = run_projkin("--version")
    assert r.returncode == 0 and r.stdout.startswith("projkin ")


def test_console_script_is_declared():
    scripts = {e.name: e.value for e in entry_points(group="console_scripts")}
    assert scripts.get("projkin") == "projkin.cli.entry:main"


@pytest.mark.parametrize("args, fragment", [
    ([], "missing command"),
    (["fly"], "invalid choice: 'fly'"),
    (["calibrate"], "the following arguments are required"),
    (["calibrate", "t.json"], "-o/--output"),
    (["predict", "m.json"], "--q-file"),
    (["servo", "m.json"], "--target"),
    (["servo", "m.json", "--target", "t.json", "--dt", "-1"], "argument --dt: expected a finite number > 0"),
    (["servo", "m.json", "--target", "t.json", "--lam", "nan"], "argument --lam"),
    (["servo", "m.json", "--target", "t.json", "--gain", "fast"], "argument --gain: invalid choice"),
    (["calibrate", "t.json", "-o", "m.json", "--bogus"], "unrecognized arguments: --bogus"),
])
def test_usage_errors(tmp_path, args, fragment):
    assert_error(run_projkin(*args, cwd=tmp_path), fragment)


# ------------------------------------------------------------------------------------------------
# calibrate: bad inputs never touch the output


def _doc_with(change) -> dict:
    doc = trials_doc()
    change(doc)
    return doc


def _lose_all(doc):
    for s in doc["samples"]:
        s["left"] = [None] * 4
        s["right"] = [None] * 4


BAD_TRIALS = {
    "missing file": (None, "no such file"),
    "not JSON": ('{"format": "projkin-trials/1", samples: [}', "not a JSON trials file"),
    "empty file": ("", "empty file"),
    "JSON but not an object": ("[1, 2, 3]", "expected a JSON object"),
    "wrong format tag": (_doc_with(lambda d: d.update(format="projkin-model/1")), 'format: expected "projkin-trials/1"'),
    "missing format tag": (_doc_with(lambda d: d.pop("format")), "format: missing"),
    "q length": (_doc_with(lambda d: d["samples"][7]["q"].pop()), "samples[7].q: expected 6 joint angles"),
    "marker count": (_doc_with(lambda d: d["samples"][3]["left"].pop()), "samples[3].left: expected 4 markers"),
    "point shape": (_doc_with(lambda d: d["samples"][3]["right"].__setitem__(1, [1.0])),
                    "samples[3].right[1]: expected [u, v] or null"),
    "NaN pixel": (_doc_with(lambda d: d["samples"][2]["left"][0].__setitem__(1, float("nan"))),
                  "samples[2].left[0][1]: expected a finite number, got NaN"),
    "bool angle": (_doc_with(lambda d: d["samples"][2]["q"].__setitem__(0, True)), "samples[2].q[0]: expected a number"),
    "huge pixel": (_doc_with(lambda d: d["samples"][2]["left"][0].__setitem__(0, 3e9)), "implausible value"),
    "joint out of range": (_doc_with(lambda d: d["samples"][0].update(joint=6)), "samples[0].joint: 6 out of range"),
    "too few samples": (_doc_with(lambda d: d.update(samples=d["samples"][:12] + d["samples"][15:])),
                        "joint 3 has 2 usable trial samples, need at least 3"),
    "all markers lost": (_doc_with(_lose_all), "all markers lost"),
    "joint never moved": (_doc_with(lambda d: [s.update(joint=None) for s in d["samples"] if s["joint"] == 5]),
                          "joint 6 has no trial samples"),
    "duplicated key": ('{"format": "projkin-trials/1", "format": "projkin-trials/1"}', 'duplicated key "format"'),
}


@pytest.mark.parametrize("case", list(BAD_TRIALS))
def test_calibrate_bad_trials(tmp_path, sentinel, case):
    content, fragment = BAD_TRIALS[case]
    trials = tmp_path / "trials.json"
    if content is not None:
        dump(trials, content)
    line = assert_error(run_projkin("calibrate", trials, "-o", sentinel, cwd=tmp_path), fragment)
    assert str(trials) in line  # names the file
    assert_untouched(sentinel)


def test_calibrate_refuses_to_overwrite_its_input(tmp_path):
    trials = dump(tmp_path / "trials.json", trials_doc())
    before = trials.read_text()
    assert_error(run_projkin("calibrate", "trials.json", "-o", "./trials.json", cwd=tmp_path), "refusing to overwrite")
    assert trials.read_text() == before


def test_calibrate_output_directory_missing(tmp_path):
    trials = dump(tmp_path / "trials.json", trials_doc())
    assert_error(run_projkin("calibrate", trials, "-o", tmp_path / "nope" / "m.json"), "does not exist")
    assert_error(run_projkin("calibrate", trials, "-o", tmp_path), "is a directory")


# ------------------------------------------------------------------------------------------------
# calibrate, in process, with a stand-in calibration (plumbing only: report, errors, Ctrl-C)


class FakeCalibration:
    def __init__(self, behaviour):
        self.behaviour = behaviour

    def calibrate(self, trials, progress=None, **kwargs):
        self.kwargs = kwargs
        for k in range(5):
            progress("step 2/3 chain", k / 4)
        return self.behaviour(trials)


def _run_main(monkeypatch, capsys, behaviour, args):
    monkeypatch.setitem(sys.modules, "projkin.estimation.calibration", FakeCalibration(behaviour))
    code = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def test_calibrate_report_and_progress(tmp_path, sentinel, monkeypatch, capsys):
    trials = dump(tmp_path / "trials.json", trials_doc())
    model = projective_model()
    model.warnings = ["joint 5: nearly unobservable"]
    model.n_outliers, model.outliers = 1, [[3, 2, 1]]

    def fit(t):
        warnings.warn("overflow in matmul", RuntimeWarning)
        return model

    code, out, err = _run_main(monkeypatch, capsys, fit, ["calibrate", trials, "-o", sentinel])
    assert code == 0, err
    assert "[calibrate] step 2/3 chain   0%" in err and "[calibrate] step 2/3 chain 100%" in err
    assert "error" not in err and "Traceback" not in err
    for fragment in ("overall RMS: 0.100 px", "outliers: 1", "joint 5: nearly unobservable",
                     "numerical warnings during the fit: 1 (first: overflow in matmul)", "    6          5"):
        assert fragment in out, out
    rows = [line.split()[0] for line in out.splitlines()[1:] if line[:5].strip().isdigit()]
    assert rows == [str(j) for j in range(1, 7)], out  # joints 1..n in words, 0-based in JSON
    back = pio.load_model(sentinel)
    np.testing.assert_array_equal(back.operators, model.operators)


def test_calibrate_rigidity_option(tmp_path, sentinel, monkeypatch, capsys):
    trials = dump(tmp_path / "trials.json", trials_doc())
    fake = FakeCalibration(lambda t: projective_model())
    monkeypatch.setitem(sys.modules, "projkin.estimation.calibration", fake)
    assert cli.main(["calibrate", str(trials), "-o", str(sentinel), "--rigidity", "0"]) == 0
    assert fake.kwargs["rigidity"] == 0.0
    assert cli.main(["calibrate", str(trials), "-o", str(sentinel)]) == 0
    assert fake.kwargs["rigidity"] == 1000.0
    capsys.readouterr()
    for bad in ("-1", "nan", "stiff"):
        assert cli.main(["calibrate", str(trials), "-o", str(sentinel), "--rigidity", bad]) == 2
        assert "error: projkin calibrate: argument --rigidity" in capsys.readouterr().err


def test_progress_on_a_terminal_rewrites_one_line():
    import io

    class Tty(io.StringIO):
        def isatty(self):
            return True

    stream = Tty()
    p = cli_common.Progress(stream)
    p("step 1/3 joints", 0.25)
    p("step 1/3 joints", float("nan"))  # a broken fraction never breaks the fit
    p("step 2/3 chain", 1.0)
    p.close()
    text = stream.getvalue()
    assert text.count("\n") == 1 and text.endswith("\n")
    assert "\r[calibrate] step 1/3 joints  25%" in text and "\r[calibrate] step 2/3 chain 100%" in text


@pytest.mark.parametrize("exc, code, fragment", [
    (KeyboardInterrupt(), 130, "error: interrupted"),
    (ValueError("degenerate motion of joint 3"), 2, "error: calibrate: {trials}: degenerate motion of joint 3"),
    (np.linalg.LinAlgError("Singular matrix"), 2, "numerical failure: Singular matrix"),
    (RuntimeError("boom\nsecond line"), 2, "error: internal: RuntimeError: boom second line"),
])
def test_calibrate_failures_keep_output(tmp_path, sentinel, monkeypatch, capsys, exc, code, fragment):
    trials = dump(tmp_path / "trials.json", trials_doc())

    def fail(t):
        raise exc

    got, out, err = _run_main(monkeypatch, capsys, fail, ["calibrate", trials, "-o", sentinel, "--quiet"])
    assert got == code
    assert err.splitlines() == [err.strip()] and fragment.format(trials=trials) in err, err
    assert out == ""
    assert_untouched(sentinel)


def test_calibrate_bad_model_from_fit_is_not_written(tmp_path, sentinel, monkeypatch, capsys):
    trials = dump(tmp_path / "trials.json", trials_doc())
    model = projective_model()
    model.operators[0, 0, 0] = np.nan
    code, out, err = _run_main(monkeypatch, capsys, lambda t: model, ["calibrate", trials, "-o", sentinel, "-q"])
    assert code == 2 and "(not written): operators[0][0][0]: expected a finite number" in err
    assert_untouched(sentinel)


# ------------------------------------------------------------------------------------------------
# predict and servo on a stand-in model (no calibration needed)


@pytest.fixture
def model_file(tmp_path) -> Path:
    path = tmp_path / "model.json"
    pio.save_model(projective_model(), path)
    return path


@pytest.mark.parametrize("content, fragment", [
    (None, "no such file"),
    ("{", "not a JSON q file"),
    ('{"qs": []}', "q: missing"),
    ('{"q": [0, 0, 0, 0, 0, 0]}', "q[0]: expected a list of 6 joint angles, got 0"),
    ('{"q": [[0, 0, 0, 0, 0]]}', "q[0]: expected 6 joint angles, got 5"),
    ('{"q": [[0, 0, 0, 0, 0, NaN]]}', "q[0][5]: expected a finite number, got NaN"),
    ('{"q": [[0, 0, 0, 0, 0, "0"]]}', 'q[0][5]: expected a number, got "0"'),
])
def test_predict_bad_q_file(tmp_path, model_file, content, fragment):
    qs = tmp_path / "qs.json"
    if content is not None:
        dump(qs, content)
    line = assert_error(run_projkin("predict", model_file, "--q-file", qs), fragment)
    assert str(qs) in line


def test_predict_bad_model(tmp_path):
    qs = dump(tmp_path / "qs.json", {"q": [[0.0] * 6]})
    assert_error(run_projkin("predict", tmp_path / "nope.json", "--q-file", qs), "no such file (expected a model file)")
    trials = dump(tmp_path / "trials.json", trials_doc())
    assert_error(run_projkin("predict", trials, "--q-file", qs), 'format: expected "projkin-model/1"', "trial data file")
    doc = pio.model_to_json(projective_model())
    doc["operators"] = doc["operators"][:5]
    bad = dump(tmp_path / "bad.json", doc)
    assert_error(run_projkin("predict", bad, "--q-file", qs), f"{bad}: operators: expected 6 operators")


def test_predict_output_format(tmp_path, model_file):
    q = np.linspace(-0.3, 0.3, 6)
    qs = dump(tmp_path / "qs.json", {"q": [q.tolist(), (q * 0).tolist()]})
    r = run_projkin("predict", model_file, "--q-file", qs)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) == {"left", "right"}
    assert np.asarray(out["left"], dtype=float).shape == (2, 4, 2)
    r = run_projkin("predict", model_file, "--q-file", dump(tmp_path / "none.json", {"q": []}))
    assert r.returncode == 0 and json.loads(r.stdout) == {"left": [], "right": []}


@pytest.mark.parametrize("content, fragment", [
    (None, "no such file (expected a target file)"),
    ("nope", "not a JSON target file"),
    ('{"left": [[1, 2], [3, 4], [5, 6], [7, 8]]}', "right: missing"),
    ('{"left": [[1, 2], [3, 4], [5, 6]], "right": [[1, 2], [3, 4], [5, 6], [7, 8]]}', "left: expected 4 markers"),
    ('{"left": [[1, 2], null, null, [7, 8]], "right": [[1, 2], [3, 4], [5, 6], [7, 8]]}',
     "only 2 markers have a target in both images"),
    ('{"left": [[1, 2], [3, 4], [5, 6], [7, Infinity]], "right": [[1, 2], [3, 4], [5, 6], [7, 8]]}',
     "left[3][1]: expected a finite number, got Infinity"),
])
def test_servo_bad_target(tmp_path, model_file, content, fragment):
    target = tmp_path / "target.json"
    if content is not None:
        dump(target, content)
    line = assert_error(run_projkin("servo", model_file, "--target", target, stdin=""), fragment)
    assert str(target) in line


def test_servo_protocol_survives_garbage(tmp_path, model_file):
    from projkin.geometry.kinematics import predict

    model = pio.load_model(model_file)
    tl, tr = predict(model, np.zeros((1, 6)))
    target = dump(tmp_path / "target.json", {"left": tl[0].tolist(), "right": tr[0].tolist()})
    q = np.full(6, 0.05)
    l, r = predict(model, q[None])
    good = json.dumps({"q": q.tolist(), "left": l[0].tolist(), "right": r[0].tolist()})
    lost = json.dumps({"q": q.tolist(), "left": [None] * 4, "right": r[0].tolist()})
    lines = [good, "this is not json", '{"q": [1, 2], "left": [], "right": []}', '{"q": [NaN, 0, 0, 0, 0, 0]}',
             '[1, 2, 3]', "", lost, good]
    res = run_projkin("servo", model_file, "--target", target, stdin="\n".join(lines) + "\n")
    assert res.returncode == 0 and res.stderr == "", res.stderr
    answers = [json.loads(s) for s in res.stdout.splitlines()]
    assert len(answers) == len(lines)
    for k in (1, 2, 3, 4, 5):
        a = answers[k]
        assert a["qdot"] == [0.0] * 6 and a["error_px"] is None and a["converged"] is False, a
        assert a["error"].startswith(f"line {k + 1}: "), a
    assert "q: expected 6 joint angles, got 2" in answers[2]["error"]
    assert "expected a finite number, got NaN" in answers[3]["error"]
    for k in (0, 7):
        a = answers[k]
        assert "error" not in a and len(a["qdot"]) == 6 and a["error_px"] > 0 and a["converged"] is False
        assert np.any(np.asarray(a["qdot"]) != 0)
    assert answers[6]["qdot"] == [0.0] * 6  # markers lost: stop, do not guess


def test_servo_ctrl_c_exits_130(tmp_path, model_file):
    import signal

    from projkin.geometry.kinematics import predict

    model = pio.load_model(model_file)
    tl, tr = predict(model, np.zeros((1, 6)))
    target = dump(tmp_path / "target.json", {"left": tl[0].tolist(), "right": tr[0].tolist()})
    proc = subprocess.Popen([sys.executable, "-m", "projkin", "servo", str(model_file), "--target", str(target)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
    try:
        proc.stdin.write(json.dumps({"q": [0.0] * 6, "left": tl[0].tolist(), "right": tr[0].tolist()}) + "\n")
        proc.stdin.flush()
        ready, _, _ = select.select([proc.stdout], [], [], 60)
        assert ready and json.loads(proc.stdout.readline())["converged"] is True  # the loop is running
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 130 and err == "error: interrupted\n" and out == ""
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# ------------------------------------------------------------------------------------------------
# End to end on the recorded data (needs projkin.estimation.calibration and projkin.control.servo)


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    out = tmp_path_factory.mktemp("cal") / "rx90.model.json"
    r = run_projkin("calibrate", RECORDED, "-o", out)
    return r, out


@needs_recorded
def test_calibrate_recorded_data(calibrated):
    r, out = calibrated
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr and "error" not in r.stderr
    assert "[calibrate]" in r.stderr  # progress
    assert "overall RMS" in r.stdout and "outliers" in r.stdout and "warnings" in r.stdout
    doc = json.loads(out.read_text())
    for key in ("format", "n_joints", "n_markers", "operators", "markers", "P_left", "P_right",
                "residual_rms_px", "per_joint_rms_px", "n_outliers"):
        assert key in doc, key
    assert doc["format"] == "projkin-model/1" and doc["n_joints"] == 6 and doc["n_markers"] == 4
    assert np.asarray(doc["operators"]).shape == (6, 4, 4)
    assert doc["residual_rms_px"] < 0.16  # the paper's noise floor with free points (Table 1)
    assert len(doc["per_joint_rms_px"]) == 6


@needs_recorded
def test_predict_reproduces_recorded_images(calibrated, tmp_path):
    r, model = calibrated
    assert r.returncode == 0, r.stderr
    t = pio.load_trials(RECORDED)
    qs = dump(tmp_path / "qs.json", {"q": t.q.tolist()})
    res = run_projkin("predict", model, "--q-file", qs)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    for cam, data in (("left", t.left), ("right", t.right)):
        pred = np.array([[p if p is not None else [np.nan, np.nan] for p in row] for row in out[cam]], dtype=float)
        assert pred.shape == data.shape
        err = np.linalg.norm(pred - data, axis=-1)
        assert np.isfinite(err).all()
        assert err.max() < 1.0, f"{cam}: max error {err.max():.3f} px"


def _line(t, s):
    return json.dumps({"q": t.q[s].tolist(), "left": jsonfile.plain(t.left[s]), "right": jsonfile.plain(t.right[s])})


@needs_recorded
def test_servo_json_lines(calibrated, tmp_path):
    r, model = calibrated
    assert r.returncode == 0, r.stderr
    t = pio.load_trials(RECORDED)
    # Samples 4, 13, 22, ... are all at reference_q (the middle of each trial), with their own noise.
    at_ref = [s for s in range(t.n_samples) if np.allclose(t.q[s], t.reference_q)]
    assert len(at_ref) >= 2
    target = dump(tmp_path / "target.json", {"left": jsonfile.plain(t.left[at_ref[0]]),
                                             "right": jsonfile.plain(t.right[at_ref[0]])})
    far = int(np.flatnonzero(t.joint == 0)[0])  # joint 0 at reference - 0.6 rad
    lines = [_line(t, far), "}{ garbage", _line(t, at_ref[1])]
    # The default (no settle): the third line alone is within --tol-px, so converged, holding still
    # (tests/test_servo_settle.py has the settle's).
    res = run_projkin("servo", model, "--target", target, "--tol-px", "1.0", "--gain", "adaptive",
              stdin="\n".join(lines) + "\n")
    assert res.returncode == 0 and res.stderr == "", res.stderr
    a = [json.loads(s) for s in res.stdout.splitlines()]
    assert len(a) == 3
    assert a[0]["converged"] is False and a[0]["error_px"] > 10 and "error" not in a[0]
    assert a[0]["qdot"][0] > 0  # joint 0 must turn back up towards the reference
    assert a[1]["qdot"] == [0.0] * 6 and a[1]["converged"] is False and a[1]["error"].startswith("line 2: ")
    assert a[2]["converged"] is True and a[2]["error_px"] < 1.0 and a[2]["qdot"] == [0.0] * 6


@needs_recorded
def test_servo_closed_loop_answers_each_line_at_once(calibrated, tmp_path):
    """A robot sends a line and waits for the answer before the next: every answer must be flushed.

    The model itself plays the robot and cameras; the loop must reach the target.
    """
    from projkin.geometry.kinematics import predict

    r, model_path = calibrated
    assert r.returncode == 0, r.stderr
    model = pio.load_model(model_path)
    t = pio.load_trials(RECORDED)
    tl, tr = predict(model, t.reference_q[None])
    target = dump(tmp_path / "target.json", {"left": jsonfile.plain(tl[0]), "right": jsonfile.plain(tr[0])})
    dt = 0.1
    proc = subprocess.Popen([sys.executable, "-m", "projkin", "servo", str(model_path), "--target", str(target),
                             "--dt", str(dt), "--gain", "adaptive"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
    try:
        q = t.reference_q + np.array([0.2, -0.15, 0.1, 0.2, -0.2, 0.25])
        converged, errors = False, []
        for _ in range(200):
            l, rr = predict(model, q[None])
            proc.stdin.write(json.dumps({"q": q.tolist(), "left": jsonfile.plain(l[0]),
                                         "right": jsonfile.plain(rr[0])}) + "\n")
            proc.stdin.flush()
            ready, _, _ = select.select([proc.stdout], [], [], 60)
            assert ready, "no answer within 60 s: the servo does not flush each line"
            a = json.loads(proc.stdout.readline())
            assert "error" not in a, a
            errors.append(a["error_px"])
            if a["converged"]:
                converged = True
                break
            q = q + dt * np.asarray(a["qdot"])
        assert converged, f"not converged after 200 steps, errors {errors[:3]} ... {errors[-3:]}"
        assert errors[-1] < errors[0]
        proc.stdin.close()
        assert proc.wait(timeout=60) == 0
        assert proc.stderr.read() == ""
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@needs_recorded
def test_metric_command(calibrated):
    r, model = calibrated
    assert r.returncode == 0, r.stderr
    res = run_projkin("metric", model)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert len(out["axis_angles_deg"]) == 5 and len(out["link_lengths"]) == 5
    assert np.asarray(out["K_left"]).shape == (3, 3) and np.asarray(out["K_right"]).shape == (3, 3)


@needs_recorded
def test_servo_options_time_stamps_and_joint_limits(calibrated, tmp_path):
    r, model = calibrated
    assert r.returncode == 0, r.stderr
    t = pio.load_trials(RECORDED)
    at_ref = [s for s in range(t.n_samples) if np.allclose(t.q[s], t.reference_q)]
    target = dump(tmp_path / "target.json", {"left": jsonfile.plain(t.left[at_ref[0]]),
                                             "right": jsonfile.plain(t.right[at_ref[0]])})
    far = int(np.flatnonzero(t.joint == 0)[0])  # joint 0 at reference - 0.6 rad
    q = t.q[far]
    limits = dump(tmp_path / "limits.json", {"lower": (q - 0.01).tolist(), "upper": (q + 0.01).tolist()})
    line = json.dumps({"q": q.tolist(), "left": jsonfile.plain(t.left[far]), "right": jsonfile.plain(t.right[far]),
                       "t": 12.5})
    for law in ("model", "jacobian"):
        res = run_projkin("servo", model, "--target", target, "--law", law, "--lam-0", "6", "--lam-inf", "2",
                  "--joint-limits", limits, "--dt", "0.05", stdin=line + "\n")
        assert res.returncode == 0 and res.stderr == "", res.stderr
        a = json.loads(res.stdout)
        assert a["t"] == 12.5 and a["valid_until"] == pytest.approx(12.55)
        # One period may not leave the limits: |qdot| · dt ≤ 0.01 rad.
        assert np.all(np.abs(np.array(a["qdot"])) * 0.05 <= 0.01 + 1e-9) and any(a["qdot"])
    bad = dump(tmp_path / "bad_limits.json", {"lower": [0.0] * 6, "upper": [0.0] * 6})
    res = run_projkin("servo", model, "--target", target, "--joint-limits", bad, stdin="")
    assert res.returncode == 2 and res.stderr.startswith("error: ") and "lower limit" in res.stderr
    res = run_projkin("servo", model, "--target", target, stdin=line.replace("12.5", '"soon"') + "\n")
    assert "error" in json.loads(res.stdout) and "t" in json.loads(res.stdout)["error"]


def test_servo_lines_with_image_times_and_the_camera_options(tmp_path, model_file):
    from projkin.geometry.kinematics import predict

    model = pio.load_model(model_file)
    tl, tr = predict(model, np.zeros((1, 6)))
    target = dump(tmp_path / "target.json", {"left": tl[0].tolist(), "right": tr[0].tolist()})
    q = np.full(6, 0.05)
    l, r = predict(model, q[None])

    def line(**extra):
        return json.dumps({"q": q.tolist(), "left": l[0].tolist(), "right": r[0].tolist(), **extra})

    lost = json.dumps({"q": q.tolist(), "left": [None] * 4, "right": [None] * 4, "t": 0.4})
    lines = [line(t=0.1, t_image=0.085), line(t=0.2, t_image=0.25), line(t_image=0.3), line(t=0.3, t_image="x"),
             lost]
    res = run_projkin("servo", model_file, "--target", target, "--max-image-speed", "5", "--exposure-s", "0.03",
              stdin="\n".join(lines) + "\n")
    assert res.returncode == 0 and res.stderr == "", res.stderr
    a = [json.loads(s) for s in res.stdout.splitlines()]
    assert "error" not in a[0] and np.any(np.asarray(a[0]["qdot"]) != 0)
    # The told image speed bounds the predicted motion of every marker (to first order).
    moved = np.stack(predict(model, (q + 0.1 * np.asarray(a[0]["qdot"]))[None])) - np.stack(predict(model, q[None]))
    assert np.nanmax(np.linalg.norm(moved, axis=-1)) <= 5.0 * 1.05
    assert "t_image" in a[1]["error"] and "after" in a[1]["error"] and a[1]["qdot"] == [0.0] * 6
    assert "error" not in a[2] and "t_image ignored" in a[2]["warning"]
    assert "t_image" in a[3]["error"] and a[3]["qdot"] == [0.0] * 6
    # Nothing seen: error_px is null (the command only undoes what is still in flight, capped).
    assert a[4]["error_px"] is None and "lost" in a[4]["reason"] and max(map(abs, a[4]["qdot"])) <= 1.0
    for bad in (["--exposure-s", "-1"], ["--max-image-speed", "0"]):
        assert_error(run_projkin("servo", model_file, "--target", target, *bad, stdin=""), bad[0])
