"""The lab's source layout (issue 23): no file in app/ over 650 lines, no import cycle among
app's modules, and no `_private` name of one module used by another (Viser's own internals are
reached only in app/viser_compat.py). Checked on the source by AST, lazy imports included,
``if TYPE_CHECKING:`` blocks left out (annotations only)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
APP = REPO / "app"
MAX_LINES = 650
#: The one module that may use Viser's private internals (it says which, and falls back).
VISER_COMPAT = APP / "viser_compat.py"


def py_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*.py") if "__pycache__" not in p.parts)


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_type_checking(node: ast.AST) -> bool:
    t = node.test if isinstance(node, ast.If) else None
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def _nodes(tree: ast.AST):
    """Every node, without the bodies of ``if TYPE_CHECKING:``."""
    stack = [tree]
    while stack:
        node = stack.pop()
        yield node
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                stack.extend(child.orelse)
                continue
            stack.append(child)


def imported_modules(path: Path, modules: set[str]) -> set[str]:
    """The modules of ``modules`` that ``path`` imports (``from a import b``: ``a.b`` when that is
    a module, else ``a``), anywhere in the file."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = module_name(path).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    found = set()
    for node in _nodes(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
            for a in node.names:
                full = f"{base}.{a.name}"
                found.add(full if full in modules else base)
    return found & modules


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's components with more than one module (the import cycles)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def import_graph(root: Path) -> dict[str, set[str]]:
    files = py_files(root)
    modules = {module_name(p) for p in files}
    return {module_name(p): imported_modules(p, modules) - {module_name(p)} for p in files}


def private_uses(path: Path, modules: set[str]) -> list[str]:
    """``from m import _x`` of another module, and ``obj._x`` on anything but ``self``/``cls``."""
    me = module_name(path)
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            for a in node.names:
                if a.name.startswith("_") and not a.name.startswith("__") and node.module != me:
                    out.append(f"{path.relative_to(REPO)}:{node.lineno}: from {node.module} import {a.name}")
        elif isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            if isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"):
                continue
            out.append(f"{path.relative_to(REPO)}:{node.lineno}: {ast.unparse(node)}")
    return out


def test_no_file_in_app_is_over_650_lines():
    long = {str(p.relative_to(REPO)): n for p in py_files(APP)
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_LINES}
    assert not long, f"over {MAX_LINES} lines: {long}"


def test_no_import_cycles_in_app():
    cycles = strongly_connected(import_graph(APP))
    assert not cycles, f"import cycles: {cycles}"


def test_the_lab_and_its_hand_targets_import_one_way():
    graph = import_graph(APP)
    assert "app.lab.transfer" in graph["app.lab.hand_targets"]
    assert not graph["app.lab.hand_targets"] & {"app.lab", "app.lab.engine"}


def test_no_private_names_across_app_modules():
    modules = {module_name(p) for p in py_files(APP)}
    uses = [u for p in py_files(APP) if p != VISER_COMPAT for u in private_uses(p, modules)]
    assert not uses, "private names of other modules (Viser's go through app/viser_compat.py):\n" + "\n".join(uses)


def test_the_checkers_see_cycles_private_names_and_skip_type_checking(tmp_path, monkeypatch):
    """The checkers themselves, on a small package: a lazy import cycle, one only under
    TYPE_CHECKING (not a cycle), a private name of another module."""
    import sys

    pkg = tmp_path / "app"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from app.sub import b\n")
    (pkg / "sub" / "b.py").write_text("def later():\n    from app import a\n    return a._hidden\n")
    (pkg / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from app import d\n")
    (pkg / "d.py").write_text("import app.c\n")
    monkeypatch.setattr(sys.modules[__name__], "REPO", tmp_path)
    assert strongly_connected(import_graph(pkg)) == [["app.a", "app.sub.b"]]
    assert private_uses(pkg / "sub" / "b.py", set()) == ["app/sub/b.py:3: a._hidden"]


@pytest.mark.parametrize("name", ["Lab", "MAX_UPLOAD_BYTES", "check_upload_size", "RACE_THRESHOLDS_PX", "race_rows",
                                  "VISIBILITY_MARGIN_PX", "playback_factor", "MAX_LAG_S", "blur_lag",
                                  "camera_summary", "first_motion", "periods_to", "camera_period"])
def test_the_lab_package_keeps_the_names_others_import(name):
    import app.lab

    assert hasattr(app.lab, name) and name in app.lab.__all__
