"""Headless scripted mode: ``python -m app --headless --out DIR`` converges for every robot the
lab offers, at the default noise, and writes its report and pictures (its run time is a benchmark
number, benchmarks/bench_app.py, not a test: a loaded CI machine would make it flaky)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from app.lab_state import ROBOTS
from helpers import REPO


# The project's own two arms and the Panda (a hand in front of the flange: the plate is mounted
# beyond it) on the default (realistic) images; the other arms on flat images, which cost a third
# of the CPU (a realistic run is ~12 s of CPU on 2 cores).
RENDERERS = {robot: "realistic" if robot in ("rx90", "ur5", "panda") else "flat" for robot in ROBOTS}


@pytest.mark.slow
@pytest.mark.parametrize("robot", ROBOTS)
def test_headless_converges(robot: str, tmp_path: Path):
    out = tmp_path / robot
    proc = subprocess.run(
        [sys.executable, "-m", "app", "--headless", "--out", str(out), "--robot", robot, "--seed", "1",
         "--renderer", RENDERERS[robot]],
        cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"

    report = json.loads((out / "report.json").read_text())
    cal, servo = report["calibration"], report["servo"]
    assert cal["residual_rms_px"] < 0.5
    assert cal["held_out_median_px"] < 1.0
    assert servo["converged"] is True
    assert 1 <= servo["iterations"] <= 300
    assert servo["final_error_px"] < 0.5
    for name in ("left.png", "right.png", "convergence.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[0] > 100 and img.shape[1] > 100, name


def test_headless_exits_non_zero_when_the_servo_does_not_converge(tmp_path: Path):
    from app.headless import run_headless
    from app.lab_state import LabSettings

    # Three iterations are not enough to converge: the report says so and main() returns 1.
    report = run_headless(LabSettings(robot="rx90", max_iterations=3), tmp_path)
    assert report["servo"]["converged"] is False
    assert report["servo"]["iterations"] == 3
    assert json.loads((tmp_path / "report.json").read_text())["servo"]["converged"] is False


def test_cli_arguments(tmp_path: Path):
    from app.__main__ import main, parse_args

    args = parse_args(["--robot", "ur5", "--port", "9001", "--seed", "4", "--headless", "--out", str(tmp_path)])
    assert (args.robot, args.port, args.seed, args.headless, args.host) == ("ur5", 9001, 4, True, "127.0.0.1")
    assert main(["--headless"]) == 2  # --out is required
    with pytest.raises(SystemExit):
        parse_args(["--robot", "puma"])


@pytest.mark.parametrize("method", ["projkin (eq 25)", "calibrated IBVS", "Broyden UVS"])
def test_every_servo_method_converges_on_the_lab_target(method: str, tmp_path: Path):
    from app.headless import run_headless
    from app.lab_state import LabSettings

    report = run_headless(LabSettings(robot="rx90", seed=1, method=method), tmp_path)
    assert report["servo"]["converged"] is True, report["servo"]
    assert report["servo"]["final_error_px"] < 0.5


def test_an_unknown_servo_method_is_refused():
    from app.lab_state import LabSettings

    with pytest.raises(ValueError, match="method"):
        LabSettings(method="magic").check()
