"""The package claims Python >= 3.9 (pyproject's requires-python): every module of the package and
of the tests must parse as 3.9 and use nothing newer. This machine runs one newer Python, so the
claim is held by a static scan: the grammar at feature_version (3, 9), plus the 3.10+ constructs
the grammar check alone lets through."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import ehpy
import pytest

PKG = Path(ehpy.__file__).resolve().parent
ROOT = Path(__file__).resolve().parents[1]  # the repository (the package may be installed elsewhere)


def _name(p: Path) -> str:
    return str(p.relative_to(PKG.parent) if p.is_relative_to(PKG) else p.relative_to(ROOT))


FILES = sorted(PKG.rglob("*.py")) + sorted((ROOT / "tests").rglob("*.py")) + sorted((ROOT / "benches").glob("*.py"))

# names from the standard library that 3.9 does not have
NEW_IMPORTS = {("itertools", "pairwise"), ("typing", "TypeAlias"), ("typing", "ParamSpec"), ("typing", "Concatenate"),
               ("typing", "TypeGuard"), ("typing", "Self"), ("typing", "Never"), ("typing", "LiteralString"),
               ("typing", "Required"), ("typing", "NotRequired"), ("typing", "Unpack"), ("typing", "TypeVarTuple"),
               ("typing", "assert_never"), ("typing", "reveal_type"), ("typing", "override")}
NEW_MODULES = {"tomllib"}  # allowed only under a version check or try/except ImportError
TYPE_NAMES = {"int", "float", "str", "bool", "bytes", "list", "dict", "tuple", "set", "frozenset", "type", "object"}


def _is_type(node: ast.AST) -> bool:
    if isinstance(node, ast.Constant) and node.value is None:
        return True
    if isinstance(node, ast.Name) and node.id in TYPE_NAMES:
        return True
    if isinstance(node, ast.Subscript):
        return _is_type(node.value)
    return isinstance(node, ast.BinOp) and isinstance(node.op, ast.BitOr) and (_is_type(node.left) or _is_type(node.right))


def _annotations(tree: ast.AST):
    for n in ast.walk(tree):
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
            args = n.args
            for a in [*args.posonlyargs, *args.args, *args.kwonlyargs, args.vararg, args.kwarg]:
                if a is not None and a.annotation is not None:
                    yield a.annotation
            if n.returns is not None:
                yield n.returns
        elif isinstance(n, ast.AnnAssign):
            yield n.annotation


def _guarded_lines(tree: ast.AST) -> set[int]:
    """Lines under `if sys.version_info ...` or a `try` that catches ImportError."""
    lines: set[int] = set()
    for n in ast.walk(tree):
        guarded = (isinstance(n, ast.If) and "version_info" in ast.dump(n.test)) or (
            isinstance(n, ast.Try) and any("ImportError" in ast.dump(h.type) or "ModuleNotFoundError" in ast.dump(h.type)
                                           for h in n.handlers if h.type is not None))
        if guarded:
            for m in ast.walk(n):
                if hasattr(m, "lineno"):
                    lines.add(m.lineno)
    return lines


def problems(src: str, name: str = "<src>") -> list[str]:
    """What keeps `src` from running on Python 3.9 (empty when nothing does)."""
    try:
        tree = ast.parse(src, name, feature_version=(3, 9))
    except SyntaxError as e:
        return [f"{name}:{e.lineno}: not 3.9 syntax: {e.msg}"]
    out = []
    future = any(isinstance(n, ast.ImportFrom) and n.module == "__future__" and any(a.name == "annotations" for a in n.names)
                 for n in tree.body)
    in_annotation = {id(m) for a in _annotations(tree) for m in ast.walk(a)}
    guarded = _guarded_lines(tree)
    for n in ast.walk(tree):
        if isinstance(n, ast.Match if sys.version_info >= (3, 10) else ()):  # type: ignore[arg-type]
            out.append(f"{name}:{n.lineno}: match statement")
        if isinstance(n, (ast.With, ast.AsyncWith)) and len(n.items) > 1:
            first = src.splitlines()[n.lineno - 1][n.col_offset:]
            if first.split(None, 1)[-1].startswith("(") and "\n" in ast.get_source_segment(src, n).split(":", 1)[0]:
                out.append(f"{name}:{n.lineno}: parenthesised context managers (3.10)")
        if isinstance(n, ast.BinOp) and isinstance(n.op, ast.BitOr) and _is_type(n):
            if id(n) not in in_annotation:
                out.append(f"{name}:{n.lineno}: X | Y of types evaluated at run time (3.10)")
            elif not future:
                out.append(f"{name}:{n.lineno}: X | Y in an annotation without from __future__ import annotations")
        if isinstance(n, ast.ImportFrom) and n.module:
            for a in n.names:
                if (n.module, a.name) in NEW_IMPORTS and n.lineno not in guarded:
                    out.append(f"{name}:{n.lineno}: {n.module}.{a.name} is 3.10+")
        if isinstance(n, (ast.Import, ast.ImportFrom)):
            mods = [a.name for a in n.names] if isinstance(n, ast.Import) else [n.module or ""]
            if any(m.split(".")[0] in NEW_MODULES for m in mods) and n.lineno not in guarded:
                out.append(f"{name}:{n.lineno}: {mods} is 3.11+ (import it through ehpy._toml)")
        if isinstance(n, ast.Call):
            f = n.func
            if isinstance(f, ast.Name) and f.id == "zip" and any(k.arg == "strict" for k in n.keywords):
                out.append(f"{name}:{n.lineno}: zip(strict=) is 3.10+")
            if isinstance(f, ast.Attribute) and f.attr == "bit_count":
                out.append(f"{name}:{n.lineno}: int.bit_count is 3.10+")
            is_dc = (isinstance(f, ast.Name) and f.id == "dataclass") or (isinstance(f, ast.Attribute)
                                                                        and f.attr == "dataclass")
            if is_dc and any(k.arg in ("slots", "kw_only", "match_args") for k in n.keywords):
                out.append(f"{name}:{n.lineno}: dataclass(slots / kw_only / match_args) is 3.10+")
            if isinstance(f, ast.Name) and f.id in ("aiter", "anext"):
                out.append(f"{name}:{n.lineno}: {f.id} is 3.10+")
    return out


@pytest.mark.parametrize("path", FILES, ids=[_name(p) for p in FILES])
def test_module_runs_on_python_3_9(path):
    assert problems(path.read_text(encoding="utf-8"), _name(path)) == []


@pytest.mark.parametrize("src", [
    "match x:\n    case 1:\n        pass\n",
    "with (open('a') as f,\n      open('b') as g):\n    pass\n",
    "def f(x: int | None) -> None: ...\n",
    "T = int | None\n",
    "isinstance(1, int | float)\n",
    "from itertools import pairwise\n",
    "import tomllib\n",
    "list(zip([1], [2], strict=True))\n",
    "from dataclasses import dataclass\n@dataclass(slots=True)\nclass A:\n    x: int\n",
])
def test_the_scan_finds_3_10_constructs(src):
    assert problems(src) != []


@pytest.mark.parametrize("src", [
    "from __future__ import annotations\ndef f(x: int | None) -> None: ...\n",
    "from __future__ import annotations\nx: dict[str, int | None] = {}\n",
    "a = 1 | 2\nflags = a | 4\n",
    "with open('a') as f, open('b') as g:\n    pass\n",
    "import sys\nif sys.version_info >= (3, 11):\n    import tomllib\nelse:\n    import tomli as tomllib\n",
    "try:\n    import tomllib\nexcept ImportError:\n    import tomli as tomllib\n",
])
def test_the_scan_passes_3_9_code(src):
    assert problems(src) == []


def test_requires_python_is_what_the_scan_holds():
    from ehpy._toml import loads
    project = loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["requires-python"] == ">=3.9"
