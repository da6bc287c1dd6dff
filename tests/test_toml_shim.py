"""TOML is read through one shim (tomllib on 3.11+, tomli before), so that the package works on
the Python versions it claims; a bare ``import tomllib`` elsewhere breaks 3.9 and 3.10."""

from __future__ import annotations

import ast
from pathlib import Path

import ehpy
from ehpy import _toml

PACKAGE = Path(ehpy.__file__).parent
READERS = {"tomllib", "tomli"}


def _toml_imports(path: Path) -> list[int]:
    lines = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name.split(".")[0] for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module.split(".")[0]]
        else:
            continue
        if READERS & set(names):
            lines.append(node.lineno)
    return lines


def test_only_the_shim_imports_a_toml_reader():
    files = sorted(PACKAGE.rglob("*.py"))
    assert len(files) > 10  # the whole package is scanned
    offenders = {str(p.relative_to(PACKAGE)): ln for p in files if p.name != "_toml.py"
                 for ln in [_toml_imports(p)] if ln}
    assert offenders == {}
    assert _toml_imports(PACKAGE / "_toml.py")  # and the shim itself does


def test_shim_reads_what_it_writes_and_command_line_values():
    data = {"model": "circuit", "sim": {"dt": 1e-5, "force": False},
            "pump": {"flow": {"t": [0.0, 0.04], "q": [0.005, 0.0]}}, "cylinder": [{"k": 5e4}, {"k": 6e4}]}
    assert _toml.loads(_toml.dumps(data)) == data
    assert _toml.parse_value("12") == 12 and _toml.parse_value('"rk4"') == "rk4"
    assert _toml.parse_value("[1.5, 2]") == [1.5, 2] and _toml.parse_value("rk4") == "rk4"
