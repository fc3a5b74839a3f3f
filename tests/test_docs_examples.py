"""The command lines of the README and the docs, pasted as written: each ``$ `` line of their
``console`` blocks runs in a scratch folder, in the order the page gives them, on the data the
simulator writes there (``python -m projkin.sim ...``, itself one of the lines), and exits 0.

``.venv/bin/python`` and ``.venv/bin/projkin`` stand for this interpreter and its ``-m projkin``;
a command without ``<`` gets empty input (the servo typed by hand ends at once). Not run: the real
rig's example (cameras and a robot) and the headless lab, which tests/test_app_headless.py runs.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import REPO
from helpers.cli import env
from helpers.gl import needs_gl

NOT_HERE = ("examples/real_rig.py", "-m app ")


def commands(page: str) -> list[str]:
    """The ``$ `` lines of ``page``'s console blocks, in order, each with the lines it continues
    onto (a line ending in ``\\``)."""
    text = (REPO / page).read_text(encoding="utf-8")
    out = []
    for block in re.findall(r"```console\n(.*?)```", text, flags=re.S):
        for line in re.sub(r"\\\n\s*", " ", block).splitlines():
            if line.startswith("$ "):
                out.append(line[2:].strip())
    return out


def run(command: str, cwd: Path) -> subprocess.CompletedProcess:
    python = shlex.quote(sys.executable)
    line = re.sub(r"\.venv/bin/(projkin|python)\b", lambda m: python + (" -m projkin" if m[1] == "projkin" else ""), command)
    stdin = None if "<" in command else subprocess.DEVNULL
    return subprocess.run(
        ["bash", "-c", line], cwd=cwd, env=env(), stdin=stdin, capture_output=True, text=True, timeout=240
    )


def run_page(page: str, cwd: Path, only=None, skip=()) -> list[str]:
    """Run the commands of ``page`` in ``cwd`` (those holding ``only`` when given, none holding a
    string of ``skip``); the commands run."""
    ran = []
    for command in commands(page):
        if any(s in command for s in NOT_HERE + tuple(skip)) or (only is not None and only not in command):
            continue
        r = run(command, cwd)
        assert r.returncode == 0, f"{page}: {command}\nexit {r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
        assert "Traceback" not in r.stderr and not re.search(r"^warning:", r.stderr, re.M), f"{command}\n{r.stderr}"
        if " detect " in command:  # every marker found: the issue's `null`s and 8 px errors
            assert "null" not in r.stdout, f"{page}: {command}\n{r.stdout}"
        ran.append(command)
    return ran


def test_the_pages_hold_console_examples():
    assert commands("README.md")[0].startswith(".venv/bin/python -m projkin.sim")
    assert any("-m projkin.sim" in c for c in commands("docs/getting-started.md"))
    for page in ("docs/cli.md", "docs/uncertainty.md"):
        assert commands(page), page


@pytest.mark.slow
def test_readme_examples_run_as_written(tmp_path):
    assert len(run_page("README.md", tmp_path)) >= 5


SIM = "-m projkin.sim"


@pytest.fixture(scope="module")
def demo_folder(tmp_path_factory):
    """A folder after docs/getting-started.md's simulator commands: its demo/ (with ArUco images)
    and discs/, the data every page's other commands use (~30 s: the images are rendered)."""
    folder = tmp_path_factory.mktemp("docs")
    assert len(run_page("docs/getting-started.md", folder, only=SIM)) == 2
    return folder


@needs_gl
@pytest.mark.slow
def test_getting_started_examples_run_as_written(demo_folder):
    ran = run_page("docs/getting-started.md", demo_folder, skip=(SIM,))
    assert any(" detect " in c and "--model" in c for c in ran) and any("trials-from-images" in c for c in ran)


@needs_gl
@pytest.mark.slow
@pytest.mark.parametrize("page", ["docs/cli.md", "docs/uncertainty.md"])
def test_reference_pages_examples_run_as_written(demo_folder, page):
    assert run_page(page, demo_folder)


@needs_gl
@pytest.mark.slow
def test_detect_with_a_model_on_the_demos_aruco_images_measures_the_tags(demo_folder):
    """The issue's paste: `detect --model … --q …` on the demo's ArUco images gave `null` and
    ~8 px errors, exit 0, no warning (bright-blob detection on tags). Now: the tags' centres,
    ordered by the model's prediction, as `--aruco` finds them, and a note saying so."""
    import json

    from helpers.cli import run_projkin

    demo = demo_folder / "demo"
    assert run_projkin("calibrate", demo / "trials.json", "-o", demo / "tags.model.json", "-q").returncode == 0
    q = ",".join(str(v) for v in json.loads((demo / "start.jsonl").read_text())["q"])
    images = (demo / "start_left.png", demo / "start_right.png")
    by_model = run_projkin("detect", *images, "--n-markers", "4", "--model", demo / "tags.model.json", f"--q={q}")
    by_id = run_projkin("detect", *images, "--n-markers", "4", "--aruco", "DICT_4X4_50", "--ids", "3,7,21,42")
    assert by_model.returncode == 0 and by_id.returncode == 0, by_model.stderr
    assert "shows ArUco tags (DICT_4X4_50, ids 3,7,21,42)" in by_model.stderr
    a, b = json.loads(by_model.stdout), json.loads(by_id.stdout)
    for cam in ("left", "right"):
        assert None not in a[cam]
        assert max(abs(u - v) for p, r in zip(a[cam], b[cam], strict=True) for u, v in zip(p, r)) < 1e-6
