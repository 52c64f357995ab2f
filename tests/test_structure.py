"""The layering of the packages, read statically from the source (no module is imported).

spinehil.core is the leaf; vertebra_model and platform_ctrl build on it and on nothing else of
spinehil; the application (spinehil.cli and the rest of spinehil) sits on top; nothing imports the
CLI; and there is no import cycle anywhere. Every ``import`` statement counts, also one inside a
function (a lazy import still ties the modules together).
"""

from __future__ import annotations

import ast
import fnmatch
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("spinehil", "vertebra_model", "platform_ctrl", "protocols")
CORE = "spinehil.core"
MODELS = ("vertebra_model", "platform_ctrl")
CLI = "spinehil.cli"
TEST_FILE_PATTERNS = ("test_*.py", "*_test.py")    # pytest's default python_files


def _files(pkg: str) -> list[Path]:
    return sorted(f for f in (REPO / pkg).rglob("*.py") if "__pycache__" not in f.parts)


def find_modules(repo: Path = REPO, packages=PACKAGES) -> dict[str, Path]:
    """Dotted module name -> file, for every .py file of the packages (a package is its __init__)."""
    mods = {}
    for pkg in packages:
        for f in sorted((repo / pkg).rglob("*.py")):
            if "__pycache__" in f.parts:
                continue
            parts = list(f.relative_to(repo).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = f
    return mods


def imported_names(source: str, module: str, is_package: bool) -> set[str]:
    """Every dotted name an ``import`` or ``from ... import`` of the source can load (absolute;
    relative imports resolved against ``module``)."""
    pkg = module if is_package else module.rpartition(".")[0]
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = pkg.split(".")
                up = up[: len(up) - (node.level - 1)]
                base = ".".join(up + ([base] if base else []))
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names if a.name != "*")
    return names


def resolve(name: str, mods) -> str | None:
    """The project module NAME loads: itself, or the longest enclosing module (``from pkg import f``)."""
    while name and name not in mods:
        name = name.rpartition(".")[0]
    return name or None


def import_graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    edges = {}
    for m, f in mods.items():
        names = imported_names(f.read_text(), m, f.name == "__init__.py")
        edges[m] = {t for t in (resolve(n, mods) for n in names) if t and t != m}
    return edges


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative), each sorted."""
    index, low, on, stack, out = {}, {}, set(), [], []
    counter = 0
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(edges.get(w, ())))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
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
    return sorted(out)


def _in(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _listing(pairs) -> str:
    return "\n  " + "\n  ".join(f"{m} imports {t}" for m, t in sorted(pairs))


@pytest.fixture(scope="module")
def modules() -> dict[str, Path]:
    return find_modules()


@pytest.fixture(scope="module")
def graph(modules) -> dict[str, set[str]]:
    return import_graph(modules)


# ------------------------------------------------------------------ the walker itself

def test_walker_sees_the_project(modules, graph):
    """Guards the checks below against passing on an empty or misread tree."""
    for pkg in PACKAGES:
        assert pkg in modules, f"package {pkg} not found under {REPO}"
    for m in (CORE, "spinehil.core.units", "spinehil.hil.nodes", CLI, "vertebra_model.model"):
        assert m in modules, f"module {m} not found"
    assert "spinehil.core.errors" in graph[CLI], "spinehil.cli's import of spinehil.core.errors not seen"
    lazy = {t for t in graph[CLI] if _in(t, "vertebra_model")}
    assert lazy, "spinehil.cli's imports inside functions (vertebra_model) not seen"


def test_relative_imports_and_cycles_are_found():
    src = "from . import b\nfrom .sub import c\ndef f():\n    import pkg.d\n"
    assert imported_names(src, "pkg.a", False) == {"pkg", "pkg.b", "pkg.sub", "pkg.sub.c", "pkg.d"}
    assert imported_names("from .. import top\n", "pkg.sub.a", False) == {"pkg", "pkg.top"}
    assert imported_names("from .x import y\n", "pkg", True) >= {"pkg.x", "pkg.x.y"}
    edges = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e"}, "f": set()}
    assert cycles(edges) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
    mods = {"pkg": None, "pkg.b": None}
    assert resolve("pkg.b.f", mods) == "pkg.b" and resolve("pkg.zz", mods) == "pkg"
    assert resolve("numpy.linalg", mods) is None


# ------------------------------------------------------------------ the rules

def test_no_import_cycle(graph):
    found = cycles(graph)
    detail = []
    for comp in found:
        inner = sorted((m, t) for m in comp for t in graph[m] if t in comp)
        detail.append(f"cycle of {len(comp)} modules: {', '.join(comp)}" + _listing(inner))
    assert not found, "import cycles among the product modules:\n" + "\n".join(detail)


def test_core_is_a_leaf(graph):
    bad = {(m, t) for m, ts in graph.items() if _in(m, CORE) for t in ts if not _in(t, CORE)}
    assert not bad, f"{CORE} must import nothing of the project outside {CORE}:" + _listing(bad)


def test_models_use_only_core_of_spinehil(graph):
    bad = {(m, t) for m, ts in graph.items() if any(_in(m, p) for p in MODELS)
           for t in ts if _in(t, "spinehil") and not _in(t, CORE)}
    assert not bad, f"{' and '.join(MODELS)} may import only {CORE} of spinehil:" + _listing(bad)


def test_importing_core_loads_nothing_else(graph):
    """``import spinehil.core.x`` first runs spinehil/__init__.py: it must stay within the leaf too,
    or vertebra_model and platform_ctrl would load the application through it."""
    bad = {("spinehil", t) for t in graph["spinehil"] if not _in(t, CORE)}
    assert not bad, "spinehil/__init__.py runs on every import of spinehil.core:" + _listing(bad)


def test_nothing_imports_the_cli(graph):
    bad = {(m, t) for m, ts in graph.items() for t in ts if _in(t, CLI)}
    assert not bad, f"{CLI} is the top: no module may import it:" + _listing(bad)


def test_no_test_files_in_the_packages():
    bad = sorted(str(f.relative_to(REPO)) for pkg in PACKAGES for f in _files(pkg)
                 if any(fnmatch.fnmatch(f.name, p) for p in TEST_FILE_PATTERNS))
    assert not bad, (f"files matching pytest's {' / '.join(TEST_FILE_PATTERNS)} inside the packages "
                     f"(they belong in tests/): {', '.join(bad)}")
