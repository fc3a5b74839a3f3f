"""JSON in and out (docs/interface.md): strict reading (no duplicate keys, no NaN unless
asked, a message that names the file and the place), plain values of numpy arrays and
dataclasses, and the writers' formatting."""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from projkin.io.checks import Where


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
