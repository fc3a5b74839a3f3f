"""What every benchmark script shares: where the reports go, what a run was, how the reports are
written, and one argument style.

- :data:`RESULTS` — ``benchmarks/results/``, the default of every script's ``--out``;
  :func:`stem` names a report after its options (``design_quick_sigma0.1_draws1``).
- :class:`Run` — started at the top of a script's ``main``; :meth:`Run.meta` is the run's record:
  the command line, the commit of the projkin checkout measured (``+ uncommitted changes`` when
  its tree differs, the reports folder aside), the machine, Python and numpy, the start time, the
  wall and CPU seconds, the 1-min load average at the start and now.
- :func:`write_json` (numbers through ``charts.rounded``, a ``"meta"`` block first) and
  :func:`write_markdown` (the run line under the title), both written whole or not at all.
- :func:`run_child` — one measurement in a fresh process of the script (``--child ...``), its last
  stdout line read as the JSON row; :func:`exponent` — the growth exponent of a measured series.
- :func:`parser` — argparse with the shared options: ``--quick``, ``--out DIR``, through
  ``parallel.add_arguments`` ``--jobs N`` / ``--dask ADDRESS``, and the arm sweeps' ``--robots``
  and ``--sigma``.

The scripts import it by name (``from _common import ...``): ``benchmarks/`` is the running
script's folder.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import shlex
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from charts import rounded
from parallel import add_arguments

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def use_this_checkout() -> None:
    """Import ``projkin`` and ``app`` from this checkout, ahead of an installed (or editable) copy
    and of ``PYTHONPATH`` (``bench_app.py --compare-before`` runs a copy of itself in an older
    tree: there it measures that tree's code)."""
    if str(ROOT) not in sys.path[:1]:
        sys.path.insert(0, str(ROOT))


def stem(name: str, quick: bool = False, *parts: str | None) -> str:
    """A report's file name without suffix: ``name``, ``_quick``, then the non-empty ``parts``
    (``stem("design", True, "sigma0.1_draws1")`` is ``design_quick_sigma0.1_draws1``)."""
    return name + ("_quick" if quick else "") + "".join(f"_{p}" for p in parts if p)


def machine() -> str:
    """``x86_64, 2 CPUs, Python 3.11.7, numpy 1.26.4`` (the processor's name too where the
    platform gives one that differs from the architecture)."""
    arch, proc = platform.machine(), platform.processor()
    name = arch if not proc or proc == arch else f"{arch} ({proc})"
    return f"{name}, {os.cpu_count()} CPUs, Python {platform.python_version()}, numpy {np.__version__}"


def _git(root: Path, *args: str) -> str | None:
    try:
        return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, timeout=10,
                              check=True).stdout.rstrip()
    except (OSError, subprocess.SubprocessError):
        return None


def projkin_root() -> Path:
    """The checkout whose ``projkin`` this process imports (``PYTHONPATH`` may name another)."""
    try:
        import projkin
    except ImportError:
        return ROOT
    return Path(projkin.__file__).resolve().parents[1]


def source_version(*paths: str, root: Path | None = None) -> dict:
    """The code a run measured: ``commit`` (HEAD, short), ``changed`` (files that differ from it
    in the working tree, untracked ones included; below ``paths`` if given, else anywhere but
    ``benchmarks/results/``), ``dirty`` (any changed) and ``sources_sha256`` (a digest of
    ``projkin/**/*.py``). ``root``: the checkout, by default the one projkin is imported from.
    Read-only git queries; ``commit`` is None outside a git checkout."""
    root = projkin_root() if root is None else root
    digest = hashlib.sha256()
    for f in sorted((root / "projkin").rglob("*.py")):
        digest.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes())
    spec = list(paths) or [".", ":(exclude)benchmarks/results"]
    status = _git(root, "status", "--porcelain", "--", *spec)
    # Porcelain lines are "XY path": a leading status blank must not be stripped.
    changed = [line[3:] for line in status.splitlines() if line.strip()] if status else []
    return {"commit": _git(root, "rev-parse", "--short", "HEAD"), "dirty": bool(changed), "changed": changed,
            "sources_sha256": digest.hexdigest()[:16]}


def commit_label(version: dict) -> str:
    """``abc1234``, ``abc1234 + uncommitted changes`` or ``?`` (outside a git checkout)."""
    return (version.get("commit") or "?") + (" + uncommitted changes" if version.get("dirty") else "")


def command_line(script: str | Path) -> str:
    """``python benchmarks/x.py --quick`` when ``script`` is the program running, else what called it."""
    script = Path(script).resolve()
    here = Path(sys.argv[0]).resolve() if sys.argv and sys.argv[0] else None
    if here == script:
        return shlex.join(["python", f"benchmarks/{script.name}", *sys.argv[1:]])
    return f"{script.stem}.main() from {Path(sys.argv[0]).name if sys.argv else 'python'}"


class Run:
    """One run of a benchmark script, from its construction to each :meth:`meta`.

        run = Run(__file__)
        ...
        write_json(out / "x.json", data, run.meta())
    """

    def __init__(self, script: str | Path) -> None:
        self.script = Path(script)
        self.started = datetime.now(timezone.utc)
        self._wall0, self._cpu0 = time.perf_counter(), time.process_time()
        self._load0 = os.getloadavg()[0]

    @property
    def wall_s(self) -> float:
        return time.perf_counter() - self._wall0

    def meta(self) -> dict:
        root = projkin_root()
        return {"command": command_line(self.script), **source_version(root=root),
                "projkin": str(root), "machine": machine(), "python": platform.python_version(),
                "numpy": np.__version__, "started": self.started.isoformat(timespec="seconds"),
                "wall_s": self.wall_s, "cpu_s": time.process_time() - self._cpu0,
                "load_average": [self._load0, os.getloadavg()[0]]}


def run_line(meta: dict) -> str:
    """The report's line on its run, from :meth:`Run.meta`."""
    where = "" if meta.get("projkin") in (None, str(ROOT)) else f" (projkin from `{meta['projkin']}`)"
    started = meta["started"].replace("T", " ").split("+")[0][:16]
    load = meta["load_average"]
    return (f"Run: `{meta['command']}` at commit `{commit_label(meta)}`{where}, {started} UTC, "
            f"{meta['wall_s']:.0f} s wall; {meta['machine']}; 1-min load average {load[0]:.1f} → {load[1]:.1f}.")


def _write(path: Path, text: str) -> Path:
    """``text`` to ``path`` whole or not at all (a temporary file beside it, then renamed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
    return path


def dumps(data, *, one_line: str | None = None) -> str:
    """JSON text of ``data`` through ``charts.rounded`` (floats to 5 significant digits, NaN and
    inf as null), indented by one, with a trailing newline; ``one_line``: a key of a dict whose
    list items are written one compact line each (long lists of runs)."""
    data = rounded(data)
    if one_line is None or not isinstance(data, dict) or one_line not in data:
        return json.dumps(data, indent=1, ensure_ascii=False) + "\n"
    head = {k: v for k, v in data.items() if k != one_line}
    items = ",\n  ".join(json.dumps(v, ensure_ascii=False, separators=(",", ":")) for v in data[one_line])
    text = (json.dumps(head, indent=1, ensure_ascii=False)[:-2] + ",") if head else "{"
    return text + f'\n {json.dumps(one_line)}: [\n  {items}\n ]\n}}\n'


def write_json(path: Path, data, meta: dict | None = None, *, one_line: str | None = None) -> Path:
    """``data`` as JSON (:func:`dumps`); a dict gets ``meta`` as its first key, ``"meta"``."""
    if meta is not None and isinstance(data, dict):
        data = {"meta": meta, **data}
    return _write(path, dumps(data, one_line=one_line))


def write_markdown(path: Path, text: str | list[str], meta: dict | None = None) -> Path:
    """A markdown report (``text`` or its lines) ending in one newline, the run line of ``meta``
    under its title (a first line ``# ...``), or first."""
    text = ("\n".join(text) if isinstance(text, list) else text).rstrip("\n") + "\n"
    if meta is not None:
        line = run_line(meta)
        title, _, rest = text.partition("\n")
        if title.startswith("# "):
            text = f"{title}\n\n{line}\n\n{rest.lstrip(chr(10))}"
        else:
            text = f"{line}\n\n{text}"
    return _write(path, text.rstrip("\n") + "\n")


def description(doc: str | None) -> str:
    """A module docstring's first paragraph on one line."""
    return " ".join((doc or "").strip().split("\n\n")[0].split())


def parser(doc: str | None, *, quick: str | None = None, out: bool = True, jobs: int | None = None,
           robots: list[str] | None = None, sigma: float | None = None) -> argparse.ArgumentParser:
    """An argument parser described by ``doc``'s first paragraph, with the shared options:

    - ``quick``: the help of ``--quick`` / ``--no-quick`` (None: no such option);
    - ``out``: ``--out DIR``, the folder of the reports (default ``benchmarks/results``);
    - ``jobs``: the default of ``--jobs N`` (``--workers``), with ``--dask ADDRESS``
      (``parallel.add_arguments``; None: the script runs its cases in this process);
    - ``robots``: the default of ``--robots ARM ...``, the arms a sweep runs;
    - ``sigma``: the default of ``--sigma PX``, the image noise.
    """
    ap = argparse.ArgumentParser(description=description(doc))
    if quick is not None:
        ap.add_argument("--quick", action=argparse.BooleanOptionalAction, default=False, help=quick)
    if out:
        ap.add_argument("--out", type=Path, default=RESULTS, metavar="DIR",
                        help="folder of the reports (default benchmarks/results)")
    if jobs is not None:
        add_arguments(ap, default_jobs=jobs)
    if robots is not None:
        ap.add_argument("--robots", nargs="*", default=list(robots), metavar="ARM",
                        help=f"arms to run (default {' '.join(robots)})")
    if sigma is not None:
        ap.add_argument("--sigma", type=float, default=sigma, metavar="PX",
                        help=f"image noise σ, px per coordinate (default {sigma:g})")
    return ap


def exponent(xs: list[float], ys: list[float]) -> float:
    """Slope of log y against log x (least squares); NaN with fewer than two points."""
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys, strict=True) if x > 0 and y > 0]
    if len(pts) < 2:
        return float("nan")
    a = np.array(pts)
    return float(np.polyfit(a[:, 0], a[:, 1], 1)[0])


def run_child(script: str | Path, args: list[str], timeout: float) -> dict:
    """Run ``python script --child *args`` (a fresh process: its peak RSS is the measurement's own)
    and return the JSON row its last stdout line holds, or ``{"seconds": None, "note": why}`` when
    it ran past ``timeout`` s or failed."""
    try:
        r = subprocess.run([sys.executable, str(script), "--child", *args], check=False,
                           capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return {"seconds": None, "note": f"stopped after {timeout:.0f} s"}
    if r.returncode != 0:
        return {"seconds": None, "note": f"failed: {r.stderr.strip().splitlines()[-1:]}"}
    return json.loads(r.stdout.strip().splitlines()[-1])
