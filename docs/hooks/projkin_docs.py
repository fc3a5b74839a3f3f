"""mkdocs hooks of projkin's documentation site (``mkdocs.yml``: ``hooks:``).

- The benchmark pages (``docs/benchmarks/``) include the results' markdown with
  ``pymdownx.snippets``; the plots those results show (``benchmarks/results/*.png``) are served
  beside the pages that include them. The pages and their pictures follow the results files,
  never a copy of them.
- A line ``<!-- help: projkin calibrate -->`` (or ``projkin.sim``, ``app``,
  ``examples/real_rig.py``) is replaced by that command's ``--help``, run at build time, so the
  command reference says what the installed commands say.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

from mkdocs.exceptions import PluginError
from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "benchmarks" / "results"
HELP = re.compile(r"^<!-- help: (?P<cmd>[\w./ -]+?) -->$", re.MULTILINE)
SNIPPET = re.compile(r'^--8<-- "benchmarks/results/(?P<name>[^"]+)"$', re.MULTILINE)
IMAGE = re.compile(r"!\[[^\]]*\]\((?P<src>[^)\s]+)\)")


def on_files(files, config):
    """Each picture a benchmark page includes (through its results file) is served beside the page."""
    docs = Path(config["docs_dir"])
    added = set()
    for page in sorted((docs / "benchmarks").rglob("*.md")):
        folder = page.parent.relative_to(docs).as_posix()
        for m in SNIPPET.finditer(page.read_text(encoding="utf-8")):
            result = RESULTS / m["name"]
            if not result.is_file():
                continue  # pymdownx.snippets' check_paths reports it
            for img in IMAGE.finditer(result.read_text(encoding="utf-8")):
                uri = f"{folder}/{img['src']}"
                src = RESULTS / img["src"]
                if uri not in added and src.is_file():
                    files.append(File.generated(config, uri, abs_src_path=str(src)))
                    added.add(uri)
    return files


@lru_cache(maxsize=None)
def _help(cmd: str) -> str:
    """``cmd --help`` as the installed command prints it, 80 columns wide."""
    words = cmd.split()
    if words[0] == "projkin":
        argv = [sys.executable, "-m", "projkin", *words[1:]]
    elif words[0] in ("projkin.sim", "app"):
        argv = [sys.executable, "-m", words[0], *words[1:]]
    elif words[0].endswith(".py"):
        argv = [sys.executable, words[0], *words[1:]]
    else:
        raise PluginError(f"help: unknown command {cmd!r}")
    env = {**os.environ, "COLUMNS": "80", "NO_COLOR": "1", "TERM": "dumb"}
    r = subprocess.run([*argv, "--help"], capture_output=True, text=True, cwd=ROOT, env=env, timeout=120)
    if r.returncode != 0:
        raise PluginError(f"help: `{cmd} --help` exited {r.returncode}: {r.stderr.strip()[-500:]}")
    text = r.stdout.rstrip().replace(f"{ROOT}/", "")
    return text.replace("usage: app/__main__.py", "usage: python -m app")


def on_page_markdown(markdown, page, config, files):
    """Each ``<!-- help: CMD -->`` line becomes CMD's ``--help`` in a code block."""
    return HELP.sub(lambda m: f"```text\n{_help(m['cmd'])}\n```", markdown)
