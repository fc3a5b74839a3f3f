"""Reading and writing the files of ``docs/interface.md``: trial data and projective models.

Every reader validates strictly and raises a ``ValueError`` whose message names the file and the
place in it, e.g. ``trials.json: samples[12].left[3]: expected [u, v] or null, got "abc"``: these
files come from other programs (a robot's logger, a tracker), and a clear message at load time is
worth more than a NaN deep inside a fit. Every writer goes through ``write_output`` (the ``-o``
contract of docs/interface.md): a regular file is replaced atomically (temporary file in the same
directory, then ``os.replace``), so an interrupted run never leaves a half-written file; symlinks
are followed, FIFOs and devices written in place, ``-`` is stdout.
"""

from __future__ import annotations

import io
import json
import math
import os
import stat as stat_mod
import tempfile
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from projkin.model import FORMAT_MODEL, JointReport, ProjectiveModel
from projkin.trials import FORMAT_TRIALS, TrialData

__all__ = [
    "FORMAT_MODEL",
    "FORMAT_TRIALS",
    "JOINT_TYPES",
    "MAX_ABS_ANGLE",
    "MAX_ABS_PIXEL",
    "MIN_MARKERS",
    "MIN_SAMPLES_PER_JOINT",
    "dumps",
    "load_json",
    "load_model",
    "load_trials",
    "loads",
    "model_from_json",
    "model_to_json",
    "parse_joint_types",
    "parse_joints",
    "parse_json_bytes",
    "parse_points",
    "save_model",
    "save_trials",
    "trials_from_bytes",
    "trials_from_json",
    "trials_to_json",
    "is_stdout",
    "output_target",
    "write_atomic",
    "write_output",
]

MAX_ABS_PIXEL = 1e7  # beyond this a "pixel" is a unit or parsing bug, not an image point
MAX_ABS_ANGLE = 1e3  # radians; ~160 turns, far past any joint's range
MAX_IMAGE_SIDE = 100_000
MIN_SAMPLES_PER_JOINT = 3  # a rotation operator needs at least three positions of its joint
MIN_MARKERS = 3  # fewer markers than this do not pin down a rigid motion


# --------------------------------------------------------------------------------------------
# Locations and checks of single values


class Where:
    """A place in a JSON document, for error messages: ``file: samples[3].left[1]``."""

    def __init__(self, file: str | os.PathLike | None, path: str = "") -> None:
        self.file = "" if file is None else str(file)
        self.path = path

    def key(self, name: str) -> Where:
        return Where(self.file, f"{self.path}.{name}" if self.path else name)

    def index(self, i: int) -> Where:
        return Where(self.file, f"{self.path}[{i}]")

    def error(self, message: str) -> ValueError:
        parts = [p for p in (self.file, self.path) if p]
        return ValueError(": ".join([*parts, message]))


def show(x: Any, limit: int = 40) -> str:
    """Short JSON-like text of a value for messages (``"abc"``, ``NaN``, ``true``)."""
    try:
        text = json.dumps(x, allow_nan=True)
    except (TypeError, ValueError):
        text = repr(x)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_number(x: Any) -> bool:
    # bool is an int in Python, but `true` is never a number in these files.
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def _number(x: Any, where: Where, *, limit: float | None = None, what: str = "a number") -> float:
    if not _is_number(x):
        raise where.error(f"expected {what}, got {show(x)}")
    try:
        v = float(x)
    except OverflowError:  # an integer with hundreds of digits
        raise where.error(f"expected {what}, got a huge integer") from None
    if not math.isfinite(v):
        raise where.error(f"expected a finite number, got {show(x)}")
    if limit is not None and abs(v) > limit:
        raise where.error(f"implausible value {v!r} (|x| > {limit:g})")
    return v


def _number_or_null(x: Any, where: Where, *, nonnegative: bool = False) -> float:
    """A finite number, or ``null`` read as NaN (a statistic that was not computed)."""
    if x is None:
        return float("nan")
    v = _number(x, where)
    if nonnegative and v < 0:
        raise where.error(f"expected a number >= 0, got {show(x)}")
    return v


def integer(x: Any, where: Where, lo: int | None = None, hi: int | None = None, what: str = "an integer") -> int:
    """An integer in [lo, hi]; integral floats such as ``2.0`` are accepted (MATLAB, numpy writers)."""
    if not _is_number(x):
        raise where.error(f"expected {what}, got {show(x)}")
    try:
        v = float(x)
    except OverflowError:
        raise where.error(f"expected {what}, got a huge integer") from None
    if not math.isfinite(v) or v != int(v):
        raise where.error(f"expected {what}, got {show(x)}")
    i = int(x)
    if (lo is not None and i < lo) or (hi is not None and i > hi):
        rng = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise where.error(f"{i} out of range, expected {what} in {rng}")
    return i


def as_list(x: Any, where: Where, what: str, n: int | None = None) -> list:
    if not isinstance(x, list):
        raise where.error(f"expected {what}, got {show(x)}")
    if n is not None and len(x) != n:
        raise where.error(f"expected {what}, got a list of {len(x)}")
    return x


def as_object(x: Any, where: Where, what: str = "an object") -> dict:
    if not isinstance(x, dict):
        raise where.error(f"expected {what}, got {show(x)}")
    return x


def require(obj: dict, name: str, where: Where, what: str) -> Any:
    if name not in obj:
        raise where.key(name).error(f"missing (expected {what})")
    return obj[name]


def _vector(x: Any, where: Where, n: int, what: str, limit: float | None = None) -> np.ndarray:
    items = as_list(x, where, what, n)
    return np.array([_number(v, where.index(i), limit=limit) for i, v in enumerate(items)], dtype=float)


def _matrix(x: Any, where: Where, rows: int, cols: int) -> np.ndarray:
    what = f"a {rows}x{cols} matrix (list of {rows} rows of {cols} numbers)"
    items = as_list(x, where, what, rows)
    out = np.empty((rows, cols))
    for r, row in enumerate(items):
        if not isinstance(row, list) or len(row) != cols:
            raise where.index(r).error(f"expected a row of {cols} numbers, got {show(row)}")
        out[r] = [_number(v, where.index(r).index(c)) for c, v in enumerate(row)]
    return out


def check_format(obj: Any, where: Where, expected: str) -> dict:
    obj = as_object(obj, where, f'a JSON object with "format": "{expected}"')
    if "format" not in obj:
        raise where.key("format").error(f'missing (expected "{expected}")')
    tag = obj["format"]
    if tag != expected:
        hint = ""
        if tag == FORMAT_TRIALS:
            hint = " (this is a trial data file)"
        elif tag == FORMAT_MODEL:
            hint = " (this is a model file)"
        raise where.key("format").error(f'expected "{expected}", got {show(tag)}{hint}')
    return obj


def _image_size(x: Any, where: Where) -> tuple[int, int]:
    items = as_list(x, where, "[width, height] in pixels", 2)
    w, h = (integer(v, where.index(i), 1, MAX_IMAGE_SIDE, "a positive integer") for i, v in enumerate(items))
    return (w, h)


# --------------------------------------------------------------------------------------------
# Shared pieces: image points and joint vectors (also used for q-files, targets, servo lines)


def parse_points(x: Any, where: Where | str | None, n_markers: int) -> np.ndarray:
    """(n_markers, 2) pixels from a JSON list of ``[u, v]`` or ``null`` (NaN) per marker.

    Args:
        x: the decoded JSON value.
        where: a location for messages (a string is taken as the prefix, e.g. ``"line 3: left"``).
        n_markers: expected number of markers.
    """
    where = where if isinstance(where, Where) else Where(None, where or "")
    items = as_list(x, where, f"a list of {n_markers} markers ([u, v] or null)")
    if len(items) != n_markers:
        raise where.error(f"expected {n_markers} markers (n_markers), got {len(items)}")
    out = np.full((n_markers, 2), np.nan)
    for m, p in enumerate(items):
        if p is None:
            continue
        if not isinstance(p, list) or len(p) != 2:
            raise where.index(m).error(f"expected [u, v] or null, got {show(p)}")
        out[m] = [_number(v, where.index(m).index(k), limit=MAX_ABS_PIXEL) for k, v in enumerate(p)]
    return out


def parse_joints(x: Any, where: Where | str | None, n_joints: int) -> np.ndarray:
    """(n_joints,) joint readings (radians; metres for prismatic joints) from a JSON list of numbers."""
    where = where if isinstance(where, Where) else Where(None, where or "")
    items = as_list(x, where, f"a list of {n_joints} joint angles")
    if len(items) != n_joints:
        raise where.error(f"expected {n_joints} joint angles, got {len(items)}")
    return np.array([_number(v, where.index(i), limit=MAX_ABS_ANGLE) for i, v in enumerate(items)])


# --------------------------------------------------------------------------------------------
# JSON files


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict:
    # Python keeps the last of duplicated keys silently; a file with two "q" is ambiguous.
    out: dict = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f'duplicated key "{k}" in a JSON object')
        out[k] = v
    return out


def _decode(text: str) -> Any:
    return json.loads(text, object_pairs_hook=_no_duplicate_keys)


def loads(text: str, where: str | None = None) -> Any:
    """Decode one JSON text strictly (no duplicated keys); errors are ``ValueError("where: ...")``."""
    w = Where(where)
    try:
        return _decode(text)
    except json.JSONDecodeError as e:
        raise w.error(f"not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    except RecursionError:
        raise w.error("not valid JSON: nested too deeply") from None
    except ValueError as e:  # duplicated keys, integers beyond Python's digit limit
        raise w.error(f"not valid JSON: {e}") from None


def load_json(path: str | os.PathLike, what: str = "JSON") -> Any:
    """Read a JSON file; every failure is a ``ValueError("<path>: ...")``.

    Args:
        path: the file.
        what: what the file should be, for messages (``"trials"``, ``"model"``, ``"target"``).
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file (expected a {what} file)") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a directory (expected a {what} file)") from None
    except PermissionError:
        raise ValueError(f"{path}: permission denied") from None
    except OSError as e:
        raise ValueError(f"{path}: cannot read: {e.strerror or e}") from None
    return parse_json_bytes(data, path, what)


def parse_json_bytes(data: bytes | bytearray | str, name: str | os.PathLike, what: str = "JSON") -> Any:
    """Decode the content of a JSON file read or uploaded elsewhere (the lab's upload), exactly
    as ``load_json`` does: a UTF-8 BOM is accepted, and every failure (empty, binary, not UTF-8,
    not JSON, duplicated keys) is a ``ValueError("<name>: ...")``.
    """
    if isinstance(data, str):
        data = data.encode("utf-8", "surrogatepass")
    data = bytes(data)
    path = str(name)
    kind = "JSON file" if what == "JSON" else f"JSON {what} file"
    if not data.strip():
        raise ValueError(f"{path}: empty file (expected a {kind})")
    if b"\x00" in data[:4096]:
        raise ValueError(f"{path}: not a {kind}: binary data (NUL bytes)")
    try:
        text = data.decode("utf-8-sig")  # tolerate a BOM from Windows editors
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not a {kind}: not UTF-8 text (byte {e.start})") from None
    try:
        return _decode(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not a {kind}: {e.msg} at line {e.lineno} column {e.colno}") from None
    except RecursionError:
        raise ValueError(f"{path}: not a {kind}: nested too deeply") from None
    except ValueError as e:
        raise ValueError(f"{path}: not a valid {kind}: {e}") from None


def plain(x: Any) -> Any:
    """JSON-ready copy: numpy arrays and scalars to lists and Python numbers, NaN/inf to null."""
    if isinstance(x, np.ndarray):
        return plain(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, dict):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if is_dataclass(x) and not isinstance(x, type):
        return plain(asdict(x))
    if x is None or isinstance(x, str):
        return x
    raise TypeError(f"cannot write a {type(x).__name__} to JSON")


def dumps(obj: Any) -> str:
    """JSON text, one top-level field per line and one row per line for lists of rows.

    Floats are written with ``repr`` precision (round trip exact); NaN and inf become ``null``.
    """
    obj = plain(obj)

    def compact(v: Any) -> str:
        return json.dumps(v, allow_nan=False, ensure_ascii=False)

    if not isinstance(obj, dict):
        return compact(obj) + "\n"
    lines = []
    for k, v in obj.items():
        if isinstance(v, list) and v and all(isinstance(e, (list, dict)) for e in v):
            rows = ",\n".join("    " + compact(e) for e in v)
            lines.append(f"  {compact(k)}: [\n{rows}\n  ]")
        else:
            lines.append(f"  {compact(k)}: {compact(v)}")
    return "{\n" + ",\n".join(lines) + "\n}\n"


STDOUT = "-"  # ``-o -``: write to standard output


def _blocked_signals():
    """Context: SIGINT/SIGTERM held back (delivered right after) while a regular file is
    replaced, so an interrupt never leaves a temporary file behind nor half a rename."""
    import contextlib
    import signal

    @contextlib.contextmanager
    def held():
        sigs = {signal.SIGINT, signal.SIGTERM}
        try:
            old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
        except (AttributeError, OSError, ValueError):  # not POSIX
            yield
            return
        try:
            yield
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)

    return held()


def is_stdout(path: str | os.PathLike) -> bool:
    """Whether ``-o path`` means standard output: ``-``, or the very file (or pipe) that stdout
    is (``/dev/stdout``, ``/proc/self/fd/1``, or the file stdout is redirected to)."""
    if str(path) == STDOUT:
        return True
    import sys

    try:
        a, b = os.stat(path), os.fstat(sys.stdout.fileno())
    except (OSError, ValueError, AttributeError, io.UnsupportedOperation):
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def output_target(path: str | os.PathLike) -> Path | None:
    """Where ``-o PATH`` writes, checked before any long work: the file a symlink chain leads to
    (created if new), or None for ``-`` (stdout). ValueError naming ``path`` if it cannot be
    written: its directory is missing, it is a directory, or a symlink loop."""
    if is_stdout(path):
        return None
    p = Path(path)
    try:
        if p.exists() and not p.is_dir() and not stat_mod.S_ISREG(os.stat(p).st_mode):
            # A FIFO or device, however linked (``/dev/stdout`` → ``/proc/self/fd/1`` → a pipe
            # that names no path): opened as given, the kernel follows the links.
            return p
    except OSError:
        pass
    try:
        target = Path(os.path.realpath(p, strict=False))
    except (OSError, RuntimeError) as e:  # a symlink loop
        raise ValueError(f"{path}: cannot write: {getattr(e, 'strerror', None) or e}") from None
    if not target.parent.is_dir():
        own = p.parent if str(p.parent) else Path(".")
        where = f"directory {str(own)!r}" if not own.is_dir() else f"its target's directory {str(target.parent)!r}"
        raise ValueError(f"{path}: cannot write: {where} does not exist")
    if target.is_dir():
        raise ValueError(f"{path}: cannot write: is a directory")
    return target


def write_output(path: str | os.PathLike, text: str | bytes) -> None:
    """Write ``text`` to ``path`` as every ``-o PATH`` does (docs/interface.md).

    - ``-``: standard output (flushed).
    - A symlink is followed: its target is written, the link is kept.
    - A FIFO, character or block device (``/dev/stdout``, a pipe to a logger) is written in
      place: opened and written, never replaced.
    - A regular file, or a new one, is replaced atomically: a temporary file in the same
      directory, then a rename, with the old file's permissions kept. Readers never see a
      partial file, and on any error (or a signal) the old file is untouched.

    Errors are ``ValueError("<path>: cannot write: ...")``.
    """
    data = text.encode("utf-8") if isinstance(text, str) else bytes(text)
    target = output_target(path)
    if target is None:
        import sys

        stream = getattr(sys.stdout, "buffer", None)
        if stream is None:
            sys.stdout.write(data.decode("utf-8"))
        else:
            sys.stdout.flush()
            stream.write(data)
        sys.stdout.flush()
        return
    try:
        st = os.stat(target)
    except FileNotFoundError:
        st = None
    except OSError as e:
        raise ValueError(f"{path}: cannot write: {e.strerror or e}") from None
    if st is not None and not stat_mod.S_ISREG(st.st_mode):
        # A FIFO or a device: writing is the point; a rename would replace the node.
        if stat_mod.S_ISSOCK(st.st_mode):
            raise ValueError(f"{path}: cannot write: is a socket")
        try:
            fd = os.open(target, os.O_WRONLY | getattr(os, "O_NOCTTY", 0))
            try:
                view = memoryview(data)
                while view:
                    view = view[os.write(fd, view):]
            finally:
                os.close(fd)
        except OSError as e:
            raise ValueError(f"{path}: cannot write: {e.strerror or e}") from None
        return
    parent = target.parent
    with _blocked_signals():
        try:
            fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{target.name}.", suffix=".tmp")
        except OSError as e:
            raise ValueError(f"{path}: cannot write: {e.strerror or e}") from None
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            if st is not None:
                mode = stat_mod.S_IMODE(st.st_mode)
            else:  # mkstemp makes the file 0600; give it the mode a plain open() would
                umask = os.umask(0)
                os.umask(umask)
                mode = 0o666 & ~umask
            os.chmod(tmp, mode)
            os.replace(tmp, target)
        except BaseException as e:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            if isinstance(e, OSError):
                raise ValueError(f"{path}: cannot write: {e.strerror or e}") from None
            raise


write_atomic = write_output  # the historical name (same contract)


# --------------------------------------------------------------------------------------------
# Trial data: projkin-trials/1

_TRIALS_KEYS = ("format", "image_size", "n_markers", "reference_q", "samples", "joint_types")
JOINT_TYPES = ("revolute", "prismatic")


def parse_joint_types(x: Any, where: Where, n_joints: int) -> list[str]:
    """``joint_types``: one of "revolute" / "prismatic" per joint; ``null`` or absent: all revolute."""
    if x is None:
        return ["revolute"] * n_joints
    items = as_list(x, where, f'a list of {n_joints} joint types ("revolute" or "prismatic")')
    if len(items) != n_joints:
        raise where.error(f"expected {n_joints} joint types (one per joint), got {len(items)}")
    for i, v in enumerate(items):
        if v not in JOINT_TYPES:
            raise where.index(i).error(f'expected "revolute" or "prismatic", got {show(v)}')
    return list(items)


def _parse_distortion(x: Any, where: Where, image_size=(1024, 768)) -> dict | None:
    """``distortion``: the lens model per camera (`projkin.geometry.camera`), or ``null`` for pinhole cameras."""
    if x is None:
        return None
    from projkin.geometry.camera import lens_pair_from_json

    obj = as_object(x, where, "an object (the lens model per camera) or null")
    try:
        lens_pair_from_json(obj, image_size)
    except ValueError as e:
        raise where.error(str(e).split(": ", 1)[-1]) from None
    return obj


def trials_from_json(obj: Any, where: str | os.PathLike | None = "trials") -> TrialData:
    """Validate a decoded ``projkin-trials/1`` document and build a ``TrialData``.

    Args:
        obj: the decoded JSON.
        where: the file name (prefix of every error message).

    Returns:
        TrialData with ``q (S, n)``, ``joint (S,)`` (-1 for ``null``), ``left, right (S, M, 2)``
        (NaN for ``null``). Unknown top-level fields are kept in ``meta``.
    """
    w = Where(where)
    obj = check_format(obj, w, FORMAT_TRIALS)
    image_size = _image_size(require(obj, "image_size", w, "[width, height]"), w.key("image_size"))
    n_markers = integer(require(obj, "n_markers", w, "the number of markers"), w.key("n_markers"), 1, None,
                         "a positive integer")
    samples = as_list(require(obj, "samples", w, "a list of samples"), w.key("samples"), "a list of samples")
    if not samples:
        raise w.key("samples").error("empty, expected at least one sample")

    S = len(samples)
    n_joints = None
    q = left = right = None
    joint = np.full(S, -1, dtype=int)
    for s, sample in enumerate(samples):
        ws = w.key("samples").index(s)
        sample = as_object(sample, ws, 'a sample {"q": [...], "joint": i, "left": [...], "right": [...]}')
        raw_q = as_list(require(sample, "q", ws, "joint readings"), ws.key("q"), "a list of joint angles")
        if n_joints is None:
            n_joints = len(raw_q)
            if n_joints == 0:
                raise ws.key("q").error("empty, expected at least one joint angle")
            # Check the declared size against the data before allocating (S, n_markers, 2) arrays.
            for cam in ("left", "right"):
                pts = sample.get(cam)
                if isinstance(pts, list) and len(pts) != n_markers:
                    raise ws.key(cam).error(f"expected {n_markers} markers (n_markers), got {len(pts)}")
            q = np.empty((S, n_joints))
            left = np.empty((S, n_markers, 2))
            right = np.empty((S, n_markers, 2))
        elif len(raw_q) != n_joints:
            raise ws.key("q").error(f"expected {n_joints} joint angles (as in samples[0].q), got {len(raw_q)}")
        q[s] = parse_joints(raw_q, ws.key("q"), n_joints)
        # Required even when null: a misspelt key must not silently drop a trial sample.
        j = require(sample, "joint", ws, "a joint index or null")
        if j is not None:
            joint[s] = integer(j, ws.key("joint"), 0, n_joints - 1, "a joint index or null")
        for cam, arr in (("left", left), ("right", right)):
            arr[s] = parse_points(require(sample, cam, ws, "marker images"), ws.key(cam), n_markers)

    reference_q = None
    if obj.get("reference_q") is not None:
        reference_q = parse_joints(obj["reference_q"], w.key("reference_q"), n_joints)

    joint_types = None
    if obj.get("joint_types") is not None:
        joint_types = parse_joint_types(obj["joint_types"], w.key("joint_types"), n_joints)
    t = TrialData(image_size=image_size, q=q, joint=joint, left=left, right=right, reference_q=reference_q,
                  meta={k: v for k, v in obj.items() if k not in _TRIALS_KEYS}, joint_types=joint_types)
    _check_trials_usable(t, w)
    return t


def _check_trials_usable(t: TrialData, w: Where) -> None:
    """Data-level checks: enough markers seen, enough samples for every moved joint."""
    vis = t.visible()
    if not (np.isfinite(t.left).any() or np.isfinite(t.right).any()):
        raise w.key("samples").error("all markers lost (every left and right entry is null)")
    seen = vis.any(axis=0)
    if seen.sum() < MIN_MARKERS:
        ids = [int(i) for i in np.flatnonzero(seen)]
        raise w.key("samples").error(
            f"only {int(seen.sum())} of {t.n_markers} markers are ever seen in both images {ids}, "
            f"need at least {MIN_MARKERS}")
    useful = vis.any(axis=1)  # samples with at least one stereo observation
    for j in np.unique(t.joint[t.joint >= 0]):
        rows = t.joint == j
        n_all, n_use = int(rows.sum()), int((rows & useful).sum())
        if n_use < MIN_SAMPLES_PER_JOINT:
            extra = "" if n_use == n_all else f" ({n_all - n_use} of its {n_all} have no marker seen in both images)"
            raise w.key("samples").error(
                f"joint {int(j)} has {n_use} usable trial samples{extra}, need at least {MIN_SAMPLES_PER_JOINT}")


def load_trials(path: str | os.PathLike) -> TrialData:
    """Load and validate a ``projkin-trials/1`` file."""
    return trials_from_json(load_json(path, "trials"), str(path))


def trials_from_bytes(data: bytes | bytearray | str, name: str) -> TrialData:
    """A ``projkin-trials/1`` file's content (e.g. uploaded in the lab), read as ``load_trials``
    reads the file ``name``: the same decoding and checks, the same messages."""
    return trials_from_json(parse_json_bytes(data, name, "trials"), name)


def _point_list(points: np.ndarray) -> list:
    return [None if not np.isfinite(p).all() else [float(p[0]), float(p[1])] for p in points]


def _trials_shapes(t: TrialData) -> None:
    q = np.asarray(t.q)
    S = q.shape[0] if q.ndim == 2 else -1
    left, right, joint = np.asarray(t.left), np.asarray(t.right), np.asarray(t.joint)
    if q.ndim != 2 or left.ndim != 3 or left.shape[0] != S or left.shape[2] != 2 or right.shape != left.shape \
            or joint.shape != (S,):
        raise ValueError(
            f"TrialData: inconsistent shapes q {q.shape}, joint {joint.shape}, left {left.shape}, right {right.shape}; "
            "expected (S, n), (S,), (S, M, 2), (S, M, 2)")


def trials_to_json(t: TrialData) -> dict:
    """The ``projkin-trials/1`` document of ``t`` (plain Python types, NaN markers as ``None``)."""
    _trials_shapes(t)
    out: dict[str, Any] = {
        "format": FORMAT_TRIALS,
        "image_size": [int(t.image_size[0]), int(t.image_size[1])],
        "n_markers": t.n_markers,
    }
    if t.reference_q is not None:
        out["reference_q"] = [float(v) for v in np.asarray(t.reference_q, dtype=float)]
    if t.joint_types is not None:
        out["joint_types"] = [str(v) for v in t.joint_types]
    out["samples"] = [
        {
            "q": [float(v) for v in t.q[s]],
            "joint": int(t.joint[s]) if t.joint[s] >= 0 else None,
            "left": _point_list(t.left[s]),
            "right": _point_list(t.right[s]),
        }
        for s in range(t.n_samples)
    ]
    # meta is free-form (e.g. the simulator's ground truth): keep what JSON can hold, without
    # letting it shadow a format field.
    for k, v in (t.meta or {}).items():
        if str(k) in out or str(k) in _TRIALS_KEYS:
            continue
        try:
            out[str(k)] = plain(v)
        except TypeError:
            pass
    return out


def save_trials(t: TrialData, path: str | os.PathLike) -> None:
    """Write ``t`` as ``projkin-trials/1`` atomically; refuses data that would not load back."""
    obj = trials_to_json(t)
    trials_from_json(obj, f"{path} (not written)")
    write_atomic(path, dumps(obj))


# --------------------------------------------------------------------------------------------
# Model: projkin-model/1


def model_to_json(m: ProjectiveModel) -> dict:
    """The ``projkin-model/1`` document of ``m``: the fields of docs/interface.md, then the reports."""
    n, M = m.n_joints, m.n_markers
    per_joint = list(m.per_joint_rms_px) if len(m.per_joint_rms_px) else [None] * n
    # The geometry keeps NaN (so saving names it as an error); statistics turn NaN into null.
    geometry = {name: np.asarray(getattr(m, name), dtype=float).tolist()
                for name in ("operators", "markers", "P_left", "P_right")}
    return {"format": FORMAT_MODEL, "n_joints": n, "n_markers": M, **geometry} | plain({
        "residual_rms_px": m.residual_rms_px,
        "per_joint_rms_px": per_joint,
        "n_outliers": int(m.n_outliers),
        "n_observations": int(m.n_observations),
        "image_size": [int(m.image_size[0]), int(m.image_size[1])],
        "reference_q": None if m.reference_q is None else np.asarray(m.reference_q, dtype=float),
        "outliers": [[int(v) for v in o] for o in m.outliers],
        "joints": [asdict(r) if is_dataclass(r) else dict(r) for r in m.joints],
        "warnings": [str(s) for s in m.warnings],
        "joint_types": [str(v) for v in m.joint_types],
        "distortion": m.distortion,
    }) | ({} if m.uncertainty is None else {"uncertainty": _uncertainty_to_json(m.uncertainty)})


def _uncertainty_to_json(u: Any) -> dict:
    """The fit's covariance block (optional field ``uncertainty``, see projkin.estimation.uncertainty)."""
    out = {"parameters": "chart coordinates per operator at reference_q (10 revolute, 6 prismatic), "
                         "3 per marker, 7 of the right camera"
                         + ("" if u.lens is None else ", then the lens: " + (
                             "the centres (left u, v, right u, v) and " if u.free_lens_centre else "")
                            + "lambda (left, right)"),
           "joint_types": [str(t) for t in u.joint_types],
           "sigma_px": float(u.sigma_px), "n_residuals": int(u.n_residuals),
           "effective_parameters": float(u.effective_parameters), "gauge_dims": int(u.gauge_dims)}
    for name in ("reference_q", "operators", "markers", "cameras", "camera_basis", "covariance",
                 "prior_information"):
        a = getattr(u, name)
        out[name] = None if a is None else np.asarray(a, dtype=float).tolist()
    out["operator_basis"] = [np.asarray(b, dtype=float).tolist() for b in u.operator_basis]  # dof_i × 4 × 4
    if u.lens is not None:  # optional: without it the covariance is the pinhole cameras'
        out["lens"] = {"lambda": [float(v) for v in u.lens], "centre": np.asarray(u.lens_centre, float).tolist(),
                       "scale": float(u.lens_scale), "centre_free": bool(u.free_lens_centre)}
    return out


def _uncertainty_lens(x: Any, where: Where) -> dict:
    """The optional ``lens`` of an uncertainty block: the linearisation point of its lens
    parameters (ModelUncertainty's lens fields; {} when absent: pinhole cameras)."""
    if x is None:
        return {}
    x = as_object(x, where, "a lens object (lambda, centre, scale, centre_free)")
    free = x.get("centre_free", False)
    if not isinstance(free, bool):
        raise where.key("centre_free").error(f"expected true or false, got {show(free)}")
    try:
        lam = np.asarray(require(x, "lambda", where, "[left, right]"), dtype=float)
        centre = np.asarray(require(x, "centre", where, "[[u, v], [u, v]]"), dtype=float)
    except (TypeError, ValueError):
        raise where.error("lambda and centre: expected lists of numbers") from None
    return {"lens": lam, "lens_centre": centre, "free_lens_centre": free,
            "lens_scale": _number(require(x, "scale", where, "R in pixels"), where.key("scale"))}


def _uncertainty(x: Any, where: Where) -> Any:
    """Parse the optional ``uncertainty`` block of a model (shapes checked together)."""
    from projkin.estimation.uncertainty import ModelUncertainty

    x = as_object(x, where, "an uncertainty object")
    arrays: dict[str, Any] = {}
    for name in ("reference_q", "operators", "markers", "cameras", "operator_basis", "camera_basis",
                 "covariance", "prior_information"):
        v = x.get(name)
        if v is None and name == "camera_basis":
            arrays[name] = None
            continue
        if name == "operator_basis":  # one (dof_i, 4, 4) basis per joint: sizes differ by kind
            v = require(x, name, where, "a list of chart bases")
            if not isinstance(v, list):
                raise where.key(name).error("expected a list of chart bases (one per joint)")
            try:
                arrays[name] = [np.asarray(b, dtype=float) for b in v]
            except (TypeError, ValueError):
                raise where.key(name).error("expected a (nested) list of numbers") from None
            continue
        try:
            arrays[name] = np.asarray(require(x, name, where, "an array of numbers"), dtype=float)
        except (TypeError, ValueError):
            raise where.key(name).error("expected a (nested) list of numbers") from None
    u = ModelUncertainty(
        **arrays, sigma_px=_number(require(x, "sigma_px", where, "σ̂ in pixels"), where.key("sigma_px")),
        n_residuals=integer(x.get("n_residuals", 0), where.key("n_residuals"), 0, None, "a count"),
        effective_parameters=_number(x.get("effective_parameters", 0.0), where.key("effective_parameters")),
        gauge_dims=integer(x.get("gauge_dims", 0), where.key("gauge_dims"), 0, None, "a count"),
        joint_types=None if x.get("joint_types") is None else parse_joint_types(
            x["joint_types"], where.key("joint_types"), len(arrays["operators"])),
        **_uncertainty_lens(x.get("lens"), where.key("lens")))
    try:
        u.check()
    except (ValueError, IndexError) as e:
        raise where.error(str(e).removeprefix("uncertainty.")) from None
    return u


def _camera(x: Any, where: Where) -> np.ndarray:
    P = _matrix(x, where, 3, 4)
    if np.linalg.matrix_rank(P) < 3:
        raise where.error("camera matrix of rank < 3")
    return P


def _joint_report(x: Any, where: Where, n_joints: int) -> JointReport:
    x = as_object(x, where, "a joint report object")
    rd = x.get("rank_deficient", False)
    if not isinstance(rd, bool):
        raise where.key("rank_deficient").error(f"expected true or false, got {show(rd)}")
    return JointReport(
        joint=integer(require(x, "joint", where, "a joint index"), where.key("joint"), 0, n_joints - 1,
                       "a joint index"),
        n_positions=integer(x.get("n_positions", 0), where.key("n_positions"), 0, None, "a count"),
        rms_fixed_px=_number_or_null(x.get("rms_fixed_px"), where.key("rms_fixed_px"), nonnegative=True),
        rms_free_px=_number_or_null(x.get("rms_free_px"), where.key("rms_free_px"), nonnegative=True),
        rank_deficient=rd,
    )


def model_from_json(obj: Any, where: str | os.PathLike | None = "model") -> ProjectiveModel:
    """Validate a decoded ``projkin-model/1`` document and build a ``ProjectiveModel``.

    Required: the fields of docs/interface.md. Optional (defaults of ``ProjectiveModel``):
    ``outliers, joints, warnings, image_size, reference_q, n_observations, uncertainty``.
    """
    w = Where(where)
    obj = check_format(obj, w, FORMAT_MODEL)
    n = integer(require(obj, "n_joints", w, "the number of joints"), w.key("n_joints"), 1, None,
                 "a positive integer")
    M = integer(require(obj, "n_markers", w, "the number of markers"), w.key("n_markers"), 1, None,
                 "a positive integer")

    wo = w.key("operators")
    ops = as_list(require(obj, "operators", w, f"{n} 4x4 operators"), wo, f"a list of {n} 4x4 operators")
    if len(ops) != n:
        raise wo.error(f"expected {n} operators (n_joints), got {len(ops)}")
    operators = np.stack([_matrix(H, wo.index(i), 4, 4) for i, H in enumerate(ops)])

    wm = w.key("markers")
    mk = as_list(require(obj, "markers", w, f"{M} homogeneous 4-vectors"), wm, f"a list of {M} 4-vectors")
    if len(mk) != M:
        raise wm.error(f"expected {M} markers (n_markers), got {len(mk)}")
    markers = np.stack([_vector(X, wm.index(i), 4, "a homogeneous point [x, y, z, w]") for i, X in enumerate(mk)])
    zero = np.flatnonzero(~np.abs(markers).any(axis=1))
    if zero.size:
        raise wm.index(int(zero[0])).error("the zero vector is not a homogeneous point")

    P_left = _camera(require(obj, "P_left", w, "a 3x4 camera matrix"), w.key("P_left"))
    P_right = _camera(require(obj, "P_right", w, "a 3x4 camera matrix"), w.key("P_right"))

    rms = _number_or_null(require(obj, "residual_rms_px", w, "the residual RMS in pixels"),
                          w.key("residual_rms_px"), nonnegative=True)
    wp = w.key("per_joint_rms_px")
    pj = as_list(require(obj, "per_joint_rms_px", w, f"{n} RMS values"), wp, f"a list of {n} RMS values")
    if len(pj) != n:
        raise wp.error(f"expected {n} values (n_joints), got {len(pj)}")
    per_joint = [_number_or_null(v, wp.index(i), nonnegative=True) for i, v in enumerate(pj)]
    n_outliers = integer(require(obj, "n_outliers", w, "the number of outliers"), w.key("n_outliers"), 0, None,
                          "a count")

    kwargs: dict[str, Any] = {}
    if obj.get("image_size") is not None:
        kwargs["image_size"] = _image_size(obj["image_size"], w.key("image_size"))
    if obj.get("reference_q") is not None:
        kwargs["reference_q"] = parse_joints(obj["reference_q"], w.key("reference_q"), n)
    # Optional on reading: model files written before these fields existed still load.
    kwargs["joint_types"] = parse_joint_types(obj.get("joint_types"), w.key("joint_types"), n)
    kwargs["distortion"] = _parse_distortion(obj.get("distortion"), w.key("distortion"),
                                             kwargs.get("image_size", (1024, 768)))
    if obj.get("n_observations") is not None:
        kwargs["n_observations"] = integer(obj["n_observations"], w.key("n_observations"), 0, None, "a count")
    outliers = []
    wl = w.key("outliers")
    for i, o in enumerate(as_list(obj.get("outliers", []), wl, "a list of [sample, marker, camera]")):
        if not isinstance(o, list) or len(o) != 3:
            raise wl.index(i).error(f"expected [sample, marker, camera], got {show(o)}")
        outliers.append([
            integer(o[0], wl.index(i).index(0), 0, None, "a sample index"),
            integer(o[1], wl.index(i).index(1), 0, M - 1, "a marker index"),
            integer(o[2], wl.index(i).index(2), 0, 1, "a camera index (0 left, 1 right)"),
        ])
    wj = w.key("joints")
    joints = [_joint_report(r, wj.index(i), n) for i, r in enumerate(as_list(obj.get("joints", []), wj,
                                                                             "a list of joint reports"))]
    ww = w.key("warnings")
    warnings = as_list(obj.get("warnings", []), ww, "a list of strings")
    for i, s in enumerate(warnings):
        if not isinstance(s, str):
            raise ww.index(i).error(f"expected a string, got {show(s)}")

    if obj.get("uncertainty") is not None:
        kwargs["uncertainty"] = _uncertainty(obj["uncertainty"], w.key("uncertainty"))
        if kwargs["uncertainty"].n_joints != n or kwargs["uncertainty"].n_markers != M:
            raise w.key("uncertainty").error(f"is for another model (not {n} joints, {M} markers)")
    return ProjectiveModel(
        operators=operators, markers=markers, P_left=P_left, P_right=P_right, residual_rms_px=rms,
        per_joint_rms_px=per_joint, n_outliers=n_outliers, outliers=outliers, joints=joints,
        warnings=list(warnings), **kwargs)


def load_model(path: str | os.PathLike) -> ProjectiveModel:
    """Load and validate a ``projkin-model/1`` file."""
    return model_from_json(load_json(path, "model"), str(path))


def save_model(m: ProjectiveModel, path: str | os.PathLike) -> None:
    """Write ``m`` as ``projkin-model/1`` atomically; refuses a model that would not load back."""
    obj = model_to_json(m)
    model_from_json(obj, f"{path} (not written)")
    write_atomic(path, dumps(obj))
