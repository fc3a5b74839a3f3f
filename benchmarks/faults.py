"""Fault campaign: mutated inputs through every command, a servo stream with garbage, signals.

Tries what a careful user and a hostile client would, and counts violations of the command-line
contract (docs/interface.md):

- **mutated inputs** (trial data, models, q-files, targets, joint limits, options; deleted keys,
  wrong types, NaN, 1e400, 401-digit integers, huge declared sizes, truncation, binary garbage, a
  BOM, duplicated keys) through ``calibrate``, ``predict``, ``servo``, ``metric`` and ``report``:
  exit 0 with a valid result, or exit 2 with exactly one ``error:`` line that is not an
  ``internal:`` failure; never a traceback; the output file untouched and no temporary file left
  on error;
- **the servo stream**: one process fed valid lines, garbage bytes, broken JSON, huge and
  out-of-order time stamps, readings outside the joint limits: one JSON answer per line, flushed,
  zero ``qdot`` with an ``"error"`` field for a line it cannot use, every component within
  ``--max-qdot``, exit 0 at the end;
- **signals**: SIGINT and SIGTERM at delays from 0.02 s to 1 s during ``calibrate``, and twice
  20 ms apart: exit 130 / 143, one ``error:`` line, no traceback, no partial or temporary file
  (a signal arriving after the model was written leaves that complete file).
  Delays count from the moment projkin's handlers are installed (its first act); signals during
  the interpreter's own start-up are tried and reported separately (``--startup``);
- **images, models, killed writers and the lab**: ``benchmarks/faults_lab.py`` (hostile image
  files and index paths, unusable operators, dead writers' temporary files, forged and garbage
  websocket messages against a presenter's lab).

    python benchmarks/faults.py            # the whole campaign (a few minutes)
    python benchmarks/faults.py --quick    # a small subset (seconds)

Prints cases tried / violations per part, writes ``benchmarks/results/faults.md`` and ``.json``,
and exits 1 if there was any violation.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from projkin.threads import limit_process_blas

ROOT = Path(__file__).resolve().parents[1]
SENTINEL = "sentinel: must survive any failed run\n"


@dataclass
class Tally:
    tried: int = 0
    violations: list[str] = field(default_factory=list)

    def check(self, ok: bool, what: str) -> None:
        if not ok:
            self.violations.append(what)

    def as_dict(self) -> dict:
        return {"tried": self.tried, "violations": len(self.violations), "examples": self.violations[:20]}


# ------------------------------------------------------------------------------------------------
# Valid inputs


def synthetic_trials(seed: int = 0) -> dict:
    """A small simulated RX90 trial data document (fast to calibrate)."""
    from projkin import io as pio
    from projkin.sim.scene import make_scene
    from projkin.sim.trials import make_trials

    t = make_trials(make_scene("rx90"), span=0.6, n_positions=5, sigma=0.1, rng=np.random.default_rng(seed),
                    truth=False)
    return pio.trials_to_json(t)


@dataclass
class Inputs:
    folder: Path
    trials: dict
    model: dict
    qs: dict
    target: dict
    limits: dict


def make_inputs(folder: Path) -> Inputs:
    from projkin import io as pio
    from projkin.estimation.calibration import calibrate
    from projkin.geometry.kinematics import predict

    trials = synthetic_trials()
    model = calibrate(pio.trials_from_json(trials, "trials"))
    ref = np.asarray(model.reference_q)
    tl, tr = predict(model, ref[None])
    return Inputs(folder, trials, pio.model_to_json(model), {"q": [list(map(float, ref + 0.05 * k)) for k in range(3)]},
                  {"left": tl[0].tolist(), "right": tr[0].tolist()},
                  {"lower": list(map(float, ref - 0.5)), "upper": list(map(float, ref + 0.5))})


# ------------------------------------------------------------------------------------------------
# Mutations of a JSON document (as text or bytes)

GARBAGE_VALUES = [None, "abc", True, [], {}, -1, 0, 1e9, 1000000000, float("nan"), float("inf"), -1e308,
                  10**400, [[[[[]]]]], "NaN", 1.5, [None, None]]


def _paths(obj, prefix=()):
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list) and obj:
        # A few elements, not all: samples are many and alike.
        for i in sorted({0, len(obj) - 1, len(obj) // 2}):
            yield from _paths(obj[i], prefix + (i,))


def _set(obj, path, value):
    for p in path[:-1]:
        obj = obj[p]
    obj[path[-1]] = value


def _delete(obj, path):
    for p in path[:-1]:
        obj = obj[p]
    del obj[path[-1]]


def _dump(obj) -> str:
    return json.dumps(obj, allow_nan=True)  # NaN / Infinity literals as a sloppy writer sends them


def mutate(doc: dict, rng: np.random.Generator) -> tuple[str, bytes]:
    """(description, file content) of one random mutation of doc."""
    kind = rng.choice(["value", "value", "value", "delete", "truncate", "binary", "bom", "empty", "duplicate",
                       "deep", "huge_size", "wrap"])
    text = _dump(doc)
    if kind == "truncate":
        k = int(rng.integers(0, len(text)))
        return f"truncated at {k}", text[:k].encode()
    if kind == "binary":
        return "binary garbage", bytes(rng.integers(0, 256, int(rng.integers(1, 4000)), dtype=np.uint8))
    if kind == "bom":
        return "UTF-8 BOM", b"\xef\xbb\xbf" + text.encode()
    if kind == "empty":
        return "empty", b"" if rng.random() < 0.5 else b"  \n"
    if kind == "duplicate":
        return "duplicated key", ("{" + text[1:].split(",", 1)[0] + "," + text[1:]).encode()
    if kind == "deep":
        return "deep nesting", ("[" * 100000 + "]" * 100000).encode()
    if kind == "wrap":
        return "wrapped in a list", f"[{text}]".encode()
    paths = [p for p in _paths(doc) if p]
    path = paths[int(rng.integers(len(paths)))]
    d = copy.deepcopy(doc)
    if kind == "delete":
        _delete(d, path)
        return f"deleted {path}", _dump(d).encode()
    if kind == "huge_size":
        key = next((k for k in ("n_markers", "n_joints") if k in d), None)
        if key is not None:
            d[key] = int(rng.choice([10**9, 10**12, 2**63, 10**400]))
            return f"{key} = {d[key]}"[:60], _dump(d).encode()
    value = GARBAGE_VALUES[int(rng.integers(len(GARBAGE_VALUES)))]
    _set(d, path, value)
    return f"{path} = {str(value)[:20]}", _dump(d).encode()


# ------------------------------------------------------------------------------------------------
# Running a command (in this process: same code path as the console script's, much faster)


def run_cli(args: list[str], stdin: bytes = b"") -> tuple[int, str, str]:
    from projkin import cli

    out, err = io.StringIO(), io.StringIO()
    saved = sys.stdin
    sys.stdin = io.TextIOWrapper(io.BytesIO(stdin), encoding="utf-8")
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = cli.main(args)
    except BaseException as e:  # anything escaping main is a violation
        code = f"escaped {type(e).__name__}: {e}"
    finally:
        sys.stdin = saved
    return code, out.getvalue(), err.getvalue()


def judge(t: Tally, label: str, code, out: str, err: str, output: Path | None, valid_output) -> None:
    t.tried += 1
    where = f"{label}: exit {code}, stderr {err.strip()[:160]!r}"
    t.check(isinstance(code, int) and code in (0, 2), where)
    t.check("Traceback" not in err, where)
    if code == 2:
        lines = err.splitlines()
        t.check(len(lines) == 1 and lines[0].startswith("error: "), where)
        t.check("internal:" not in err, where)
        if output is not None:
            t.check(output.read_text() == SENTINEL, f"{label}: output overwritten on error")
    if output is not None:
        left = [p for p in os.listdir(output.parent) if p != output.name]
        t.check(not left, f"{label}: files left behind {left}")
        if code == 0:
            t.check(valid_output(output), f"{label}: exit 0 but the output is not valid")


def mutated_inputs(inp: Inputs, n_cases: int, rng: np.random.Generator) -> Tally:
    from projkin import io as pio

    t = Tally()
    d = inp.folder
    files = {}
    for name, doc in (("trials", inp.trials), ("model", inp.model), ("qs", inp.qs), ("target", inp.target),
                      ("limits", inp.limits)):
        files[name] = d / f"{name}.json"
        files[name].write_text(_dump(doc))
    out = d / "out" / "result.json"
    out.parent.mkdir(exist_ok=True)

    def model_ok(p: Path) -> bool:
        try:
            return pio.load_model(p).n_joints == inp.model["n_joints"]
        except ValueError:
            return False

    def report_ok(p: Path) -> bool:
        return p.read_text().startswith("#")

    servo_stdin = (json.dumps({"q": inp.qs["q"][0], "left": inp.target["left"], "right": inp.target["right"]})
                   + "\n").encode()
    # (which input is mutated, the command line with {m} for the mutated file, the output checked)
    plans = [
        ("trials", ["calibrate", "{m}", "-o", str(out), "-q"], model_ok, 0.22),
        ("trials", ["report", "{m}", "--model", str(files["model"]), "-o", str(out), "-q"], report_ok, 0.06),
        ("model", ["predict", "{m}", "--q-file", str(files["qs"])], None, 0.16),
        ("qs", ["predict", str(files["model"]), "--q-file", "{m}"], None, 0.12),
        ("model", ["metric", "{m}"], None, 0.1),
        ("model", ["servo", "{m}", "--target", str(files["target"])], None, 0.1),
        ("target", ["servo", str(files["model"]), "--target", "{m}"], None, 0.1),
        ("limits", ["servo", str(files["model"]), "--target", str(files["target"]), "--joint-limits", "{m}"],
         None, 0.08),
        ("args", None, None, 0.06),
    ]
    weights = np.array([p[3] for p in plans])
    docs = {"trials": inp.trials, "model": inp.model, "qs": inp.qs, "target": inp.target, "limits": inp.limits}
    bad_options = [["servo", str(files["model"]), "--target", str(files["target"]), "--dt", v]
                   for v in ("0", "-1", "nan", "inf", "1e400", "abc", "")] + \
                  [["servo", str(files["model"]), "--target", str(files["target"]), "--max-qdot", v]
                   for v in ("0", "-0.5", "nan", "1" + "0" * 400)] + \
                  [["calibrate", str(files["trials"]), "-o", str(d / "missing" / "m.json")],
                   ["calibrate", str(files["trials"]), "-o", str(out.parent)],
                   ["calibrate", str(files["trials"]), "-o", str(files["trials"])],
                   ["calibrate", str(files["trials"]), "--rigidity", "-1", "-o", str(out)],
                   ["predict"], ["fly"], [], ["metric", str(d)], ["predict", "/dev/null", "--q-file", "/dev/null"]]
    for k in range(n_cases):
        which, argv, valid, _ = plans[int(rng.choice(len(plans), p=weights / weights.sum()))]
        out.write_text(SENTINEL)
        if which == "args":
            args = bad_options[k % len(bad_options)]
            code, so, se = run_cli(args, servo_stdin)
            judge(t, f"options {args[-2:]}", code, so, se, None, None)
            continue
        desc, content = mutate(docs[which], rng)
        m = d / f"mutated_{which}.json"
        m.write_bytes(content)
        args = [a.replace("{m}", str(m)) for a in argv]
        code, so, se = run_cli(args, servo_stdin)
        checked = out if "-o" in args else None
        judge(t, f"{args[0]} with {which} {desc}", code, so, se, checked, valid)
        if args[0] == "servo" and code == 0:
            answers = so.splitlines()
            t.check(len(answers) == 1 and "qdot" in json.loads(answers[0]), f"servo with {which} {desc}: answers")
    return t


# ------------------------------------------------------------------------------------------------
# The servo stream


def servo_stream(inp: Inputs, n_lines: int, rng: np.random.Generator, max_qdot: float = 0.5) -> Tally:
    from projkin import io as pio
    from projkin.geometry.kinematics import predict

    t = Tally()
    d = inp.folder
    for name, doc in (("model", inp.model), ("target", inp.target), ("limits", inp.limits)):
        (d / f"s_{name}.json").write_text(_dump(doc))
    model = pio.model_from_json(inp.model, "model")
    n = model.n_joints
    lo, hi = np.array(inp.limits["lower"]), np.array(inp.limits["upper"])
    lines: list[bytes] = []
    jumps: set[int] = set()  # the lines whose joints jumped from the last reading's
    reading = last_reading = "valid"  # the kind of the last line with a served reading
    clock = 0.0
    for k in range(n_lines):
        kind = rng.choice(["valid", "valid", "outside", "garbage", "json", "time", "time", "shape", "long", "jump"],
                          p=[0.23, 0.1, 0.2, 0.1, 0.1, 0.08, 0.07, 0.09, 0.01, 0.02])
        q = rng.uniform(lo, hi) if kind != "outside" else rng.uniform(lo - 1.5, hi + 1.5)
        last_reading, reading = reading, (kind if kind in ("valid", "outside", "jump") else reading)
        left, right = predict(model, q[None])
        obj = {"q": q.tolist(), "left": left[0].tolist(), "right": right[0].tolist()}
        if kind in ("valid", "outside"):
            clock += 0.1
            obj["t"] = clock
            lines.append(json.dumps(obj).encode())
        elif kind == "jump":  # every joint 100 rad from the last reading: a glitch, to be stopped
            clock += 0.1
            obj["t"], obj["q"] = clock, (q + 100.0).tolist()
            if last_reading != "jump":  # after another jump line it is no jump from that reading
                jumps.add(len(lines))
            lines.append(json.dumps(obj).encode())
        elif kind == "garbage":
            g = bytes(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8)).replace(b"\n", b" ")
            lines.append(g)
        elif kind == "json":
            text = json.dumps(obj)
            lines.append(rng.choice([text[: int(rng.integers(1, len(text)))], "[]", "null", "{}", '"q"', "1e400",
                                     "{" + text[1:].split(",", 1)[0] + "," + text[1:]]).encode())
        elif kind == "time":
            obj["t"] = rng.choice(["10" + "0" * 400, "1e308", "NaN", "-Infinity", str(clock - 5.0), str(clock), '"x"',
                                   "true", "-1e400"])
            text = json.dumps({k: v for k, v in obj.items() if k != "t"})
            lines.append((text[:-1] + f', "t": {obj["t"]}}}').encode())
        elif kind == "shape":
            bad = copy.deepcopy(obj)
            key = rng.choice(["q", "left", "right"])
            options = [[], [0.0] * (n + 1), "x", [[1e400, 0]] * len(obj["left"]), None]
            bad[key] = options[int(rng.integers(len(options)))]
            lines.append(json.dumps(bad, allow_nan=True).encode())
        else:  # a long line (1 MB of spaces inside valid JSON)
            text = json.dumps(obj)
            lines.append((text[:1] + " " * 1_000_000 + text[1:]).encode())
    stdin = b"\n".join(lines) + b"\n"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-m", "projkin", "servo", str(d / "s_model.json"), "--target",
                        str(d / "s_target.json"), "--joint-limits", str(d / "s_limits.json"), "--max-qdot",
                        str(max_qdot)], input=stdin, capture_output=True, env=env, timeout=900)
    answers = r.stdout.decode("utf-8", "replace").splitlines()
    t.tried = len(lines)
    t.check(r.returncode == 0, f"servo stream: exit {r.returncode}, stderr {r.stderr[-300:]!r}")
    t.check(r.stderr == b"", f"servo stream: stderr {r.stderr[-300:]!r}")
    t.check(len(answers) == len(lines), f"servo stream: {len(answers)} answers to {len(lines)} lines")
    for k, a in enumerate(answers):
        try:
            obj = json.loads(a)
            qdot = np.asarray(obj["qdot"], dtype=float)
        except (ValueError, KeyError, TypeError):
            t.check(False, f"servo stream: line {k + 1}: answer is not a command: {a[:100]!r}")
            continue
        t.check(qdot.shape == (n,) and np.isfinite(qdot).all(), f"line {k + 1}: qdot {qdot}")
        t.check(bool(np.all(np.abs(qdot) <= max_qdot)), f"line {k + 1}: |qdot| {np.abs(qdot).max():.3f} > cap")
        if k in jumps:
            t.check("jumped" in obj.get("error", ""), f"line {k + 1}: a 100 rad jump was not stopped: {a[:120]!r}")
        if "error" in obj:
            t.check(not np.any(qdot), f"line {k + 1}: an error with a non-zero qdot")
            t.check("internal" not in obj["error"], f"line {k + 1}: {obj['error'][:120]}")
    return t


# ------------------------------------------------------------------------------------------------
# Signals


def _caught(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return True
    mask = int(status.split("SigCgt:")[1].split()[0], 16)
    return all(mask >> (s - 1) & 1 for s in (signal.SIGINT, signal.SIGTERM))


def _valid_model(path: Path) -> bool:
    from projkin import io as pio

    try:
        pio.load_model(path)
        return True
    except ValueError:
        return False


def signal_sweep(inp: Inputs, delays: list[float], doubles: list[float], startup: int) -> tuple[Tally, dict]:
    t = Tally()
    d = inp.folder / "sig"
    d.mkdir(exist_ok=True)
    trials = d / "trials.json"
    trials.write_text(_dump(inp.trials))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    early: dict = {}
    cases = [(s, dl, None, True) for s in (signal.SIGINT, signal.SIGTERM) for dl in delays]
    cases += [(s, dl, 0.02, True) for s in (signal.SIGINT, signal.SIGTERM) for dl in doubles]
    cases += [(s, 0.0, None, False) for s in (signal.SIGINT, signal.SIGTERM) for _ in range(startup)]
    for k, (sig, delay, second, wait_handlers) in enumerate(cases):
        out_dir = d / f"run{k}"
        out_dir.mkdir()
        out = out_dir / "model.json"
        p = subprocess.Popen([sys.executable, "-m", "projkin", "calibrate", str(trials), "-o", str(out), "-q"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        t0 = time.monotonic()
        while wait_handlers and not _caught(p.pid) and time.monotonic() - t0 < 10:
            time.sleep(0.001)
        time.sleep(delay)
        handled = _caught(p.pid)
        p.send_signal(sig)
        if second is not None:
            time.sleep(second)
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(sig)
        stdout, stderr = p.communicate(timeout=120)
        label = f"{signal.Signals(sig).name} at {delay:.2f} s{' twice' if second else ''}"
        left = os.listdir(out_dir)
        if not wait_handlers and not handled:
            # The interpreter's own start-up, before projkin runs: Python's default behaviour.
            key = f"{signal.Signals(sig).name}: exit {p.returncode}, traceback {'Traceback' in stderr}"
            early[key] = early.get(key, 0) + 1
            t.check(not left, f"{label} (start-up): files {left}")
            continue
        t.tried += 1
        expected = {signal.SIGINT: (130, "error: interrupted\n"), signal.SIGTERM: (143, "error: terminated\n")}[sig]
        if p.returncode == 0:  # finished first: then complete
            t.check(left == ["model.json"], f"{label}: exit 0, files {left}")
            continue
        t.check((p.returncode, stderr) == expected, f"{label}: exit {p.returncode}, stderr {stderr[-200:]!r}")
        if left:  # the signal came after the write: the file must then be complete, and alone
            t.check(left == ["model.json"] and _valid_model(out), f"{label}: files {left}")
        else:
            t.check(stdout == "", f"{label}: stdout {stdout[:80]!r} without a model")
    return t, early


# ------------------------------------------------------------------------------------------------


def main(quick: bool = False, seed: int = 0, startup: int = 0, write: bool = True, out: Path | None = None) -> dict:
    """The campaign; with ``write``, its report in ``out`` (default benchmarks/results)."""
    if write:
        # Here, not at the top: tests/test_safety.py loads this file by path (benchmarks/ not on
        # sys.path) and writes nothing.
        from _common import RESULTS, Run, stem, write_json, write_markdown

        run = Run(__file__)
    limit_process_blas()  # one BLAS thread, whatever the import order (projkin.threads)
    rng = np.random.default_rng(seed)
    n_cases, n_lines = (40, 300) if quick else (360, 10_000)
    delays = [0.02, 0.2, 0.6] if quick else [0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0]
    doubles = [0.1] if quick else [0.02, 0.1, 0.3, 0.6]
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="projkin-faults-") as tmp:
        inp = make_inputs(Path(tmp))
        print("mutated inputs ...", file=sys.stderr, flush=True)
        parts = {"mutated inputs": mutated_inputs(inp, n_cases, rng)}
        print("servo stream ...", file=sys.stderr, flush=True)
        parts["servo stream lines"] = servo_stream(inp, n_lines, rng)
        print("signals ...", file=sys.stderr, flush=True)
        parts["signals"], early = signal_sweep(inp, delays, doubles, startup)
        # Images, unusable models, killed writers and the lab (benchmarks/faults_lab.py).
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        import faults_lab

        print("images, models, killed writers ...", file=sys.stderr, flush=True)
        parts["images"] = Tally()
        faults_lab.image_faults(parts["images"], Path(tmp), rng, 3 if quick else 20)
        parts["models and writers"] = Tally()
        faults_lab.model_faults(parts["models and writers"], Path(tmp), inp.model, inp.target)
        faults_lab.killed_writer_faults(parts["models and writers"], Path(tmp), inp.trials)
        print("the lab ...", file=sys.stderr, flush=True)
        parts["lab messages"] = Tally()
        faults_lab.lab_faults(parts["lab messages"], rng, 60 if quick else 3000)
    result = {name: p.as_dict() for name, p in parts.items()}
    result["startup_signals"] = early
    result["seconds"] = time.perf_counter() - t_start
    lines = ["# Fault campaign", "",
             f"`python benchmarks/faults.py{' --quick' if quick else ''}` (seed {seed}); "
             f"{result['seconds']:.0f} s.", "",
             "| part | cases tried | violations |", "|---|---:|---:|"]
    for name, p in parts.items():
        lines.append(f"| {name} | {p.tried} | {len(p.violations)} |")
    total = sum(len(p.violations) for p in parts.values())
    lines += ["", f"**{sum(p.tried for p in parts.values())} cases, {total} violations.**", ""]
    for name, p in parts.items():
        for v in p.violations[:10]:
            lines.append(f"- {name}: {v}")
    if early:
        lines += ["", "Signals during the interpreter's own start-up (before projkin's handlers exist; "
                      "Python's default behaviour, nothing written yet):", ""]
        lines += [f"- {k}: {v}" for k, v in sorted(early.items())]
    text = "\n".join(lines) + "\n"
    print(text)
    if write:
        meta, folder = run.meta(), RESULTS if out is None else out
        write_markdown(folder / f"{stem('faults', quick)}.md", text, meta)
        write_json(folder / f"{stem('faults', quick)}.json", result, meta)
    result["total_violations"] = total
    return result


if __name__ == "__main__":
    from _common import parser

    ap = parser(__doc__, quick="a small subset (40 inputs, 300 lines, 7 signals)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--startup", type=int, default=3,
                    help="signals per kind sent at once after exec, before the interpreter runs projkin")
    a = ap.parse_args()
    sys.exit(1 if main(a.quick, a.seed, a.startup, out=a.out)["total_violations"] else 0)
