"""The package's structure (issue 23), checked on the source by AST.

- No import cycles over projkin/ and app/ (lazy imports included, ``TYPE_CHECKING`` blocks left
  out; importing ``a.b.c`` runs ``a`` and ``a.b`` too).
- No module of projkin/ uses another module's ``_private`` names.
- No file of projkin/ over 650 lines, at most 8 modules directly in projkin/.
- The sub-packages depend on each other only as the pipeline goes (``PACKAGE_LAYERS``).
- Module paths written as strings (the CLI's lazy ``module("projkin.…")``, ``import_module``,
  ``sys.modules`` keys) name modules that exist.
- ``projkin.__all__`` resolves, lazily: ``import projkin`` (and the console script's modules) load
  no numpy, and ``projkin.cli.entry`` / ``projkin.cli.signals`` import only the standard library.
"""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PROJKIN = REPO / "projkin"
APP = REPO / "app"

MAX_LINES = 650
MAX_TOP_MODULES = 8

# Cycles allowed to remain, each named: (the modules of the cycle, why). app.lab imports
# app.target_tools (the hand-set targets part) and target_tools imports app.lab back, lazily, for
# check_upload_size; the Lab's split (plan 23 §E) removes it.
ALLOWED_CYCLES = {
    frozenset({"app.lab", "app.target_tools"}): "app.target_tools -> app.lab (lazy check_upload_size), "
                                                "until the Lab's split (plan 23 §E)",
}

# Which sub-packages of projkin each may import (the shared core, projkin/*.py, is open to all).
# (package, other): modules of package allowed to make that import, when only some are.
PACKAGE_LAYERS = {
    "geometry": set(),
    "estimation": {"geometry"},
    "metric": {"geometry", "estimation"},
    "control": {"geometry", "io"},
    "vision": {"io"},
    "io": {"geometry", "estimation"},  # lazily: the lens model and the uncertainty block of a model file
    "cli": {"geometry", "estimation", "metric", "control", "vision", "io"},
    "sim": {"geometry", "estimation", "metric", "control", "vision", "io",
            "baselines"},  # sim.blur_plant is a baselines.plant.ScenePlant with blur and latency on top
    "baselines": {"geometry", "control"},
}
ONLY_FROM = {
    # metric/__init__ must not reach estimation (estimation's users import metric): std.py only.
    ("metric", "estimation"): {"projkin.metric.std"},
}


def py_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*.py") if "__pycache__" not in p.parts)


def module_name(path: Path, repo: Path = REPO) -> str:
    parts = list(path.relative_to(repo).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def type_checking_nodes(tree: ast.AST) -> set[int]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for stmt in node.body:
                out.update(id(x) for x in ast.walk(stmt))
    return out


def imported_modules(path: Path, modules: set[str], repo: Path = REPO) -> set[str]:
    """The modules (of ``modules``) that ``path`` imports anywhere, ``TYPE_CHECKING`` left out:
    ``from pkg import mod`` is the submodule, ``from mod import name`` the module, and every
    package above an imported module (its ``__init__`` runs first) outside the file's own."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    me = module_name(path, repo)
    package = me.split(".") if path.name == "__init__.py" else me.split(".")[:-1]
    skip = type_checking_nodes(tree)
    names = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            names += [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            f = node.func
            fname = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
            if fname in ("import_module", "__import__"):
                names.append(node.args[0].value)
    out = set()
    for name in names:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        if not name:
            continue
        parts = name.split(".")
        for k in range(1, len(parts) + 1):
            m = ".".join(parts[:k])
            if m in modules and not (me == m or me.startswith(m + ".")):
                out.add(m)
    out.discard(me)
    return out


def import_graph(roots: list[Path], repo: Path = REPO) -> dict[str, set[str]]:
    files = [p for r in roots for p in py_files(r)]
    modules = {module_name(p, repo) for p in files}
    return {module_name(p, repo): imported_modules(p, modules, repo) for p in files}


def strongly_connected(graph: dict[str, set[str]]) -> list[set[str]]:
    """Tarjan's algorithm (iterative): the components of more than one module."""
    index, low, on, stack, out = {}, {}, set(), [], []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in graph:
                    continue
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = set()
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.add(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(comp)
    return out


def test_no_import_cycles():
    cycles = strongly_connected(import_graph([PROJKIN, APP]))
    unexpected = [sorted(c) for c in cycles if frozenset(c) not in ALLOWED_CYCLES]
    assert not unexpected, f"import cycles: {unexpected}"
    stale = [sorted(c) for c in ALLOWED_CYCLES if set(c) not in cycles]
    assert not stale, f"allowed cycles that no longer exist (remove them from ALLOWED_CYCLES): {stale}"


def test_cycle_checker_sees_lazy_imports_and_skips_type_checking(tmp_path):
    pkg = tmp_path / "projkin" / "sub"
    pkg.mkdir(parents=True)
    (tmp_path / "projkin" / "__init__.py").write_text("", encoding="utf-8")
    (pkg / "__init__.py").write_text("from projkin.sub.a import f\n", encoding="utf-8")
    (pkg / "a.py").write_text("def f():\n    from projkin.sub import b\n", encoding="utf-8")
    (pkg / "b.py").write_text("from projkin.sub.c import g\n", encoding="utf-8")
    (pkg / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from projkin.sub import a\n"
                              "import projkin.other\n", encoding="utf-8")
    (tmp_path / "projkin" / "other.py").write_text("import projkin.sub.b\n", encoding="utf-8")
    graph = import_graph([tmp_path / "projkin"], tmp_path)
    assert graph["projkin.sub.a"] == {"projkin.sub.b"}  # lazy, and the module, not the package
    assert "projkin.sub.a" not in graph["projkin.sub.c"]  # TYPE_CHECKING only
    # projkin.other imports projkin.sub.b, which runs projkin.sub (its __init__) first.
    assert graph["projkin.other"] == {"projkin.sub", "projkin.sub.b"}
    assert sorted(map(sorted, strongly_connected(graph))) == [
        ["projkin.other", "projkin.sub", "projkin.sub.a", "projkin.sub.b", "projkin.sub.c"]]


def private_uses(root: Path, repo: Path = REPO) -> list[str]:
    """``from m import _x``, ``m._x`` and ``setattr(m, "_x", ...)`` with ``m`` another module of
    projkin/ or app/, anywhere under ``root``; dunder names are public."""
    files = py_files(root)
    modules = {module_name(p, repo) for p in py_files(repo / "projkin") + py_files(repo / "app")} | \
        {module_name(p, repo) for p in files}

    def private(name: str) -> bool:
        return name.startswith("_") and not name.startswith("__")

    def ours(name: str) -> bool:
        return name.split(".")[0] in ("projkin", "app")

    found = []
    for path in files:
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        me = module_name(path, repo)
        package = me.split(".") if path.name == "__init__.py" else me.split(".")[:-1]
        where = f"{path.relative_to(repo)}"
        aliases = {}  # local name -> module
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if ours(a.name):
                        aliases[a.asname or a.name.split(".")[0]] = a.name if a.asname else a.name.split(".")[0]
            elif isinstance(node, ast.ImportFrom):
                base = ".".join(package[: len(package) - node.level + 1] + ([node.module] if node.module else [])) \
                    if node.level else (node.module or "")
                if not ours(base):
                    continue
                for a in node.names:
                    full = f"{base}.{a.name}"
                    if full in modules:
                        aliases[a.asname or a.name] = full
                    elif private(a.name) and base != me:
                        found.append(f"{where}:{node.lineno}: from {base} import {a.name}")
        for node in ast.walk(tree):
            target = None
            if isinstance(node, ast.Attribute) and private(node.attr):
                chain, x = [node.attr], node.value
                while isinstance(x, ast.Attribute):
                    chain.append(x.attr)
                    x = x.value
                if isinstance(x, ast.Name) and x.id in aliases:
                    mod = ".".join([aliases[x.id]] + chain[:0:-1])
                    target = (mod, node.attr) if mod in modules else None
            elif isinstance(node, ast.Call) and len(node.args) >= 2 and isinstance(node.args[0], ast.Name) \
                    and node.args[0].id in aliases and isinstance(node.args[1], ast.Constant) \
                    and isinstance(node.args[1].value, str) and private(node.args[1].value):
                f = node.func
                if (f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")) in ("setattr", "getattr",
                                                                                         "hasattr", "delattr"):
                    target = (aliases[node.args[0].id], node.args[1].value)
            if target and target[0] != me:
                found.append(f"{where}:{node.lineno}: {target[0]}.{target[1]}")
    return sorted(set(found))


def test_no_cross_module_private_names_in_projkin():
    uses = private_uses(PROJKIN)
    assert not uses, "projkin/ uses other modules' private names (make them public names of a named " \
                     "internal module):\n" + "\n".join(uses)


def test_private_name_checker(tmp_path):
    pkg = tmp_path / "projkin"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("", encoding="utf-8")
    (pkg / "a.py").write_text("_x = 1\ndef _f(): return _x\n", encoding="utf-8")
    (pkg / "b.py").write_text("from projkin.a import _f\nfrom projkin import a\nimport projkin.a as aa\n"
                              "y = a._x + aa._f()\nsetattr(a, '_x', 2)\nz = a.__name__\n", encoding="utf-8")
    uses = private_uses(pkg, tmp_path)
    assert uses == ["projkin/b.py:1: from projkin.a import _f", "projkin/b.py:4: projkin.a._f",
                    "projkin/b.py:4: projkin.a._x", "projkin/b.py:5: projkin.a._x"]


@pytest.mark.parametrize("path", py_files(PROJKIN), ids=[str(p.relative_to(REPO)) for p in py_files(PROJKIN)])
def test_no_module_over_650_lines(path):
    n = len(path.read_text(encoding="utf-8").splitlines())
    assert n <= MAX_LINES, f"{path.relative_to(REPO)} has {n} lines (at most {MAX_LINES}): split it"


def test_few_modules_directly_in_projkin():
    top = sorted(p.name for p in PROJKIN.glob("*.py"))
    assert len(top) <= MAX_TOP_MODULES, f"{len(top)} modules directly in projkin/ (at most {MAX_TOP_MODULES}): {top}"


def package_of(module: str) -> str:
    parts = module.split(".")
    if len(parts) == 1 or (len(parts) == 2 and (PROJKIN / f"{parts[1]}.py").exists()):
        return "core"
    return parts[1]


def test_package_layers():
    graph = import_graph([PROJKIN])
    bad = []
    for a, targets in sorted(graph.items()):
        pa = package_of(a)
        for b in sorted(targets):
            pb = package_of(b)
            if pa == pb or pb == "core" or pa == "core" and a == "projkin.__main__" and pb == "cli":
                continue
            if pa == "core" or pb not in PACKAGE_LAYERS[pa] or a not in ONLY_FROM.get((pa, pb), {a}):
                bad.append(f"{a} -> {b}")
    assert not bad, "imports against the package layers (PACKAGE_LAYERS):\n" + "\n".join(bad)
    assert "projkin.metric.std" not in graph["projkin.metric"], "metric/__init__ must not import std (estimation)"
    assert set(PACKAGE_LAYERS) == {p.name for p in PROJKIN.iterdir() if (p / "__init__.py").exists()}


@pytest.mark.parametrize("package", sorted(p.name for p in PROJKIN.iterdir() if (p / "__init__.py").exists()))
def test_each_subpackage_says_what_it_holds(package):
    doc = ast.get_docstring(ast.parse((PROJKIN / package / "__init__.py").read_text(encoding="utf-8")))
    assert doc and len(doc.splitlines()) >= 3, f"projkin/{package}/__init__.py: a docstring naming its parts"


def test_every_name_in_all_resolves():
    import projkin

    missing = [n for n in projkin.__all__ if not hasattr(projkin, n)]
    assert not missing, f"projkin.__all__ names that do not resolve: {missing}"
    assert len(set(projkin.__all__)) == len(projkin.__all__)
    for package in ("geometry", "estimation", "metric", "control", "vision", "io", "cli"):
        mod = importlib.import_module(f"projkin.{package}")
        missing = [n for n in getattr(mod, "__all__", []) if not hasattr(mod, n)]
        assert not missing, f"projkin.{package}.__all__ names that do not resolve: {missing}"


@pytest.mark.parametrize("module", ["projkin", "projkin.cli", "projkin.cli.entry"])
def test_import_loads_no_numpy(module):
    code = f"import sys, {module}\nassert 'numpy' not in sys.modules, [m for m in sys.modules if 'numpy' in m][:3]"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, f"import {module} loads numpy:\n{r.stderr}"


@pytest.mark.parametrize("name, allowed", [
    ("signals", {"__future__", "os", "signal", "sys"}),
    ("entry", {"__future__", "os", "signal", "sys", "projkin.cli.signals"}),
])
def test_console_script_modules_import_only_the_standard_library(name, allowed):
    tree = ast.parse((PROJKIN / "cli" / f"{name}.py").read_text(encoding="utf-8"))
    top = set()
    for node in tree.body:
        if isinstance(node, ast.Import):
            top.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            top.add(node.module)
    assert top <= allowed, f"projkin/cli/{name}.py imports {sorted(top - allowed)} at module level"


def test_the_package_layers_have_no_cycle():
    declared = {a: set(bs) for a, bs in PACKAGE_LAYERS.items() if a not in ("cli", "sim")}  # the top layers
    assert not strongly_connected(declared)


IMPORTERS = {"import_module", "__import__", "module", "find_spec", "importorskip"}


def module_path_strings(roots: list[Path], repo: Path = REPO) -> list[tuple[str, str]]:
    """(where, name) of each string naming a projkin/app module in code: the first argument of
    ``import_module``, ``__import__``, the CLI's ``module``, ``find_spec`` and ``importorskip``,
    and the key of ``setitem(sys.modules, key, ...)``."""
    out = []
    for path in (p for r in roots for p in py_files(r)):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            f = node.func
            fname = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
            args = node.args
            if fname == "setitem" and len(args) >= 2 and ast.unparse(args[0]) == "sys.modules":
                arg = args[1]
            elif fname in IMPORTERS and args:
                arg = args[0]
            else:
                continue
            if isinstance(arg, ast.Constant) and isinstance(arg.value, str) and \
                    arg.value.split(".")[0] in ("projkin", "app"):
                out.append((f"{path.relative_to(repo)}:{node.lineno}", arg.value))
    return out


def module_exists(name: str, repo: Path = REPO) -> bool:
    path = repo.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def test_module_paths_in_strings_exist():
    strings = module_path_strings([REPO / d for d in ("projkin", "app", "tests", "benchmarks", "examples", "scripts")])
    assert len(strings) > 20  # the CLI's lazy imports at least
    missing = [f"{where}: {name}" for where, name in strings if not module_exists(name)]
    assert not missing, "module paths in strings that name no module:\n" + "\n".join(missing)
