"""The ``projkin`` command as a user runs it: ``python -m projkin`` in a subprocess, on the sources
under test whatever the state of the installed package."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from helpers import REPO


def env() -> dict:
    """The environment with the repository first on PYTHONPATH."""
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(REPO), e.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return e


def run_projkin(*args, stdin: str | None = None, cwd: Path | None = None,
                timeout: float = 300) -> subprocess.CompletedProcess:
    """``python -m projkin *args`` (each argument str()-ed), its output captured as text."""
    return subprocess.run([sys.executable, "-m", "projkin", *map(str, args)], input=stdin, capture_output=True,
                          text=True, cwd=cwd, env=env(), timeout=timeout)


def assert_error(r: subprocess.CompletedProcess, *fragments: str) -> str:
    """A refused input: exit code 2, exactly one stderr line ``error: ...`` holding every fragment,
    no traceback, nothing on stdout. Returns the line."""
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert r.stdout == "", r.stdout
    for f in fragments:
        assert f in lines[0], lines[0]
    return lines[0]
