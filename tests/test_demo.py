"""The README's examples run on data the project makes itself (`python -m projkin.sim`), and the
repository's docs and code cite only what ships with it."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from helpers import REPO
from helpers.cli import env


def run(*args, cwd, stdin: str | None = None):
    """``python *args`` in ``cwd``, on the sources under test."""
    return subprocess.run([sys.executable, *args], cwd=cwd, input=stdin, capture_output=True, text=True, env=env(),
                          timeout=300)


@pytest.mark.slow
def test_demo_data_set_drives_every_readme_command(tmp_path):
    r = run("-m", "projkin.sim", "--out", "demo", "--positions", "5", "--images", "discs", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    demo = tmp_path / "demo"
    for name in ("trials.json", "qs.json", "target.json", "goal_q.json", "start.jsonl", "limits.json",
                 "images/index.json", "start_left.png", "start_right.png"):
        assert (demo / name).is_file(), name
    r = run("-m", "projkin", "calibrate", "trials.json", "-o", "model.json", "-q", cwd=demo)
    assert r.returncode == 0, r.stderr
    model = json.loads((demo / "model.json").read_text())
    assert model["residual_rms_px"] < 0.2  # σ = 0.1 px: the floor is 0.14
    r = run("-m", "projkin", "check-target", "model.json", "target.json", cwd=demo)
    assert r.returncode == 0 and json.loads(r.stdout)["reachable"] is True
    goal = np.array(json.loads((demo / "goal_q.json").read_text())["q"][0])
    assert np.abs(np.array(json.loads(r.stdout)["q"]) - goal).max() < 0.05
    r = run("-m", "projkin", "servo", "model.json", "--target", "target.json", cwd=demo,
            stdin=(demo / "start.jsonl").read_text())
    answer = json.loads(r.stdout.splitlines()[0])
    assert r.returncode == 0 and not answer["converged"] and np.abs(answer["qdot"]).max() > 0
    r = run("-m", "projkin", "trials-from-images", "images/index.json", "-o", "img.trials.json", cwd=demo)
    assert r.returncode == 0, r.stderr
    r = run("-m", "projkin", "detect", "start_left.png", "start_right.png", "--n-markers", "4", "--model",
            "model.json", "--q=" + ",".join(str(v) for v in json.loads((demo / "start.jsonl").read_text())["q"]),
            cwd=demo)
    assert r.returncode == 0, r.stderr
    seen = np.array(json.loads(r.stdout)["left"], dtype=float)
    truth = np.array(json.loads((demo / "start.jsonl").read_text())["left"], dtype=float)
    assert np.nanmax(np.abs(seen - truth)) < 1.0  # the start line's images carry σ = 0.1 px noise


def test_bad_demo_options_exit_2(tmp_path):
    r = run("-m", "projkin.sim", "--out", "d", "--sigma", "-1", cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.startswith("error:") and "sigma" in r.stderr
    r = run("-m", "projkin.sim", "--out", "d", "--robot", "nosuch", cwd=tmp_path)
    assert r.returncode == 2 and "nosuch" in r.stderr


def test_docs_and_code_cite_only_what_ships():
    # The team's notes beside the repository are not the users': cite docs/method.md instead.
    files = [REPO / "README.md", *(REPO / "docs").glob("*.md"), *(REPO / "projkin").rglob("*.py"),
             *(REPO / "app").rglob("*.py"), *(REPO / "examples").rglob("*.py")]
    bad = []
    for f in files:
        for k, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1):
            if re.search(r"(?<![\w/])design\.md|\.\./shared|shared/(data|design|interface)", line):
                bad.append(f"{f.relative_to(REPO)}:{k}: {line.strip()[:100]}")
    assert not bad, "\n".join(bad)
