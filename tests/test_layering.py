"""The package's layers, read from its source with ast (docs/architecture.md): no lower layer
imports the command line, the module-level import graph has no cycle, and matplotlib is
imported by plots/ alone."""
from __future__ import annotations

import ast
import itertools
import sys
from pathlib import Path

import ehpy

PKG = Path(ehpy.__file__).parent


def _modules() -> dict[str, tuple[Path | None, bool]]:
    """Every module of the package: dotted name -> (file, is a package); the compiled core too."""
    mods: dict[str, tuple[Path | None, bool]] = {}
    for p in sorted(PKG.rglob("*.py")):
        parts = list(p.relative_to(PKG.parent).with_suffix("").parts)
        pkg = parts[-1] == "__init__"
        mods[".".join(parts[:-1] if pkg else parts)] = (p, pkg)
    mods["ehpy._core"] = (None, False)
    return mods


MODS = _modules()


def _targets(mod: str, pkg: bool, node: ast.Import | ast.ImportFrom) -> list[str]:
    """What one import statement names: a module, or the package or module a name comes from."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if node.level:
        base = mod.split(".") if pkg else mod.split(".")[:-1]
        base = base[:len(base) - (node.level - 1)]
        src = ".".join(base + ([node.module] if node.module else []))
    else:
        src = node.module or ""
    return [f"{src}.{a.name}" if f"{src}.{a.name}" in MODS else src for a in node.names]


def _type_checking(test: ast.expr) -> bool:
    return getattr(test, "id", None) == "TYPE_CHECKING" or getattr(test, "attr", None) == "TYPE_CHECKING"


def _imports(path: Path, mod: str, pkg: bool) -> tuple[set[str], set[str]]:
    """(names imported when the module is imported, names imported inside its functions); the
    imports under ``if TYPE_CHECKING:`` never run and are left out."""
    top: set[str] = set()
    lazy: set[str] = set()

    def walk(nodes: object, in_function: bool) -> None:
        for n in nodes:  # type: ignore[attr-defined]
            if isinstance(n, (ast.Import, ast.ImportFrom)):
                (lazy if in_function else top).update(_targets(mod, pkg, n))
            elif isinstance(n, ast.If) and _type_checking(n.test):
                walk(n.orelse, in_function)
            elif isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                walk(ast.iter_child_nodes(n), True)
            else:
                walk(ast.iter_child_nodes(n), in_function)

    walk(ast.parse(path.read_text()).body, False)
    return top, lazy


def _graphs() -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """The package's import graphs between its own modules: module level, and in functions."""
    top: dict[str, set[str]] = {}
    lazy: dict[str, set[str]] = {}
    for mod, (path, pkg) in MODS.items():
        t, f = _imports(path, mod, pkg) if path else (set(), set())
        top[mod] = {x for x in t if x in MODS and x != mod}
        lazy[mod] = {x for x in f if x in MODS and x != mod}
    return top, lazy


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = itertools.count()

    def visit(v: str) -> None:
        index[v] = low[v] = next(counter)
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

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10 * len(graph) + 100))
    try:
        for v in sorted(graph):
            if v not in index:
                visit(v)
    finally:
        sys.setrecursionlimit(limit)
    return out


def test_the_graph_sees_the_package():
    top, lazy = _graphs()
    assert len(MODS) > 40
    # a few edges known from the source, one of each kind of import statement
    assert "ehpy.scenario" in top["ehpy"]  # from .scenario import Scenario
    assert "ehpy._core" in top["ehpy.analysis.linear"]  # from .. import _core
    assert "ehpy.study.chunks" in top["ehpy.study.executors"]  # from . import chunks
    assert "ehpy.plots.servo" in lazy["ehpy.models.servo"]  # in a function
    # a cycle is found when there is one
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_analysis_study_or_model_module_imports_the_command_line():
    top, lazy = _graphs()
    bad = [(m, kind) for m in MODS if m.split(".")[1:2] in (["analysis"], ["study"], ["models"])
           for kind, g in (("module level", top), ("in a function", lazy)) if "ehpy.cli" in g[m]]
    assert not bad, f"imports ehpy.cli (move what it needs below the command line): {bad}"


def test_the_module_level_import_graph_has_no_cycle():
    top, _ = _graphs()
    assert _cycles(top) == []


def test_function_level_cycles_stay_inside_one_package():
    # Imports inside functions may close a cycle (they run after every module is loaded); today
    # the only one is study/'s modules reaching their package's __init__ for its helpers. One
    # across layers (analysis -> cli -> analysis) would hide a layer reading one above it.
    top, lazy = _graphs()
    both = {m: top[m] | lazy[m] for m in MODS}
    cycles = _cycles(both)
    print("cycles through function-level imports:", cycles)
    for comp in cycles:
        assert len({".".join(m.split(".")[:2]) for m in comp}) == 1, comp


def test_matplotlib_is_imported_in_plots_alone():
    bad = []
    for mod, (path, pkg) in MODS.items():
        if path is None or mod.startswith("ehpy.plots"):
            continue
        top, lazy = _imports(path, mod, pkg)
        bad += [(mod, x) for x in top | lazy if x == "matplotlib" or x.startswith("matplotlib.")]
    assert not bad, f"figures are drawn in plots/ (docs/architecture.md): {bad}"
