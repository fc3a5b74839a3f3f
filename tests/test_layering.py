"""Import layering (docs/method.md §8), checked on the source by AST, lazy imports included.

- projkin/ is the library: it never imports viser (nor the app).
- Only projkin/sim/ imports Pinocchio, so estimation and servo code runs on a real robot's logs.
- app/ (the Viser lab) imports projkin, never the other way round.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

from helpers import REPO

PROJKIN = REPO / "projkin"
APP = REPO / "app"

# example_robot_data and the collision libraries load Pinocchio themselves.
PINOCCHIO = {"pinocchio", "example_robot_data", "hppfcl", "coal"}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path) -> set[str]:
    """Absolute names of every module `path` may import, anywhere in the file.

    ``from a.b import c`` yields ``a.b`` and ``a.b.c`` (c may be a submodule); relative imports are
    resolved against the file's package; ``importlib.import_module("x")`` and ``__import__("x")``
    with a literal name count too.
    """
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module_name(path).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                base_name = ".".join(base + ([node.module] if node.module else []))
            else:
                base_name = node.module or ""
            found.add(base_name)
            found.update(f"{base_name}.{alias.name}" for alias in node.names if alias.name != "*")
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
            if name in ("import_module", "__import__"):
                found.add(node.args[0].value)
    return {n for n in found if n}


def top(name: str) -> str:
    return name.split(".")[0]


def py_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*.py") if "__pycache__" not in p.parts)


LIBRARY = py_files(PROJKIN)
CORE = [p for p in LIBRARY if (PROJKIN / "sim") not in p.parents]


def ids(paths):
    return [str(p.relative_to(REPO)) for p in paths]


def test_sources_found():
    assert (PROJKIN / "io" / "__init__.py") in LIBRARY and (PROJKIN / "cli" / "__init__.py") in CORE
    assert all((PROJKIN / "sim") not in p.parents for p in CORE)


@pytest.mark.parametrize("path", LIBRARY, ids=ids(LIBRARY))
def test_projkin_never_imports_viser_or_app(path):
    bad = sorted(n for n in imports_of(path) if top(n) in ("viser", "app"))
    assert not bad, f"{path.relative_to(REPO)} imports {bad}: the library must not depend on the lab"


@pytest.mark.parametrize("path", CORE, ids=ids(CORE))
def test_only_sim_imports_pinocchio(path):
    names = imports_of(path)
    bad = sorted(n for n in names if top(n) in PINOCCHIO)
    # Importing the simulator would load Pinocchio too.
    bad += sorted(n for n in names if n == "projkin.sim" or n.startswith("projkin.sim."))
    assert not bad, (f"{path.relative_to(REPO)} imports {bad}: only projkin/sim/ may use Pinocchio, so that "
                     "estimation and servoing work on a real robot's logs")


@pytest.mark.parametrize("path", py_files(APP), ids=ids(py_files(APP)))
def test_app_does_not_import_pinocchio_directly(path):
    bad = sorted(n for n in imports_of(path) if top(n) in PINOCCHIO)
    assert not bad, f"{path.relative_to(REPO)} imports {bad}: the lab reaches the robot through projkin.sim"


def test_app_imports_projkin():
    files = py_files(APP)
    assert files, f"no Python files found under {APP}"
    users = [p for p in files if any(top(n) == "projkin" for n in imports_of(p))]
    assert users, "app/ never imports projkin: the lab should drive the library, not reimplement it"
    # Every projkin module the lab names exists (catches renames breaking the lab).
    modules = {module_name(p) for p in LIBRARY}
    for p in users:
        for name in imports_of(p):
            if top(name) != "projkin":
                continue
            parent = name.rsplit(".", 1)[0]
            assert name in modules or parent in modules, f"{p.relative_to(REPO)} imports missing module {name}"


def test_import_scanner_sees_lazy_and_relative_imports(tmp_path, monkeypatch):
    """The checker itself: function-level, relative and importlib imports are all caught."""
    pkg = tmp_path / "projkin" / "sub"
    pkg.mkdir(parents=True)
    f = pkg / "mod.py"
    f.write_text(
        "from . import sibling\n"
        "from ..sim.robot import load_robot\n"
        "def later():\n"
        "    import viser\n"
        "    importlib.import_module('pinocchio')\n",
        encoding="utf-8")
    monkeypatch.setattr(sys.modules[__name__], "REPO", tmp_path)
    names = imports_of(f)
    assert {"projkin.sub.sibling", "projkin.sim.robot", "projkin.sim.robot.load_robot", "viser",
            "pinocchio"} <= names
