"""The scenario-key reference of the docs (docs/_ext/ehpy_keys.py) covers every key the package
accepts, with the defaults the package applies."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import ehpy
import pytest

EXT = Path(__file__).resolve().parents[1] / "docs" / "_ext" / "ehpy_keys.py"


@pytest.fixture(scope="module")
def keys():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("ehpy_keys", EXT)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _walk(tree, prefix=""):  # type: ignore[no-untyped-def]
    """Dotted leaf keys of a nested mapping (the schema, or a resolved scenario)."""
    for k, v in tree.items():
        if isinstance(v, dict) and v and not set(v) <= {"t", "u", "y", "q", "a"}:
            yield from _walk(v, f"{prefix}{k}.")
        else:
            yield prefix + k


def test_every_schema_key_has_a_unit_and_a_meaning(keys) -> None:  # type: ignore[no-untyped-def]
    schemas = keys.load_schemas()
    from ehpy.components import COMPONENTS
    assert set(schemas) == {"servo", "circuit", "network", *(f"network/{t}" for t in COMPONENTS)}
    for family, schema in schemas.items():
        found = [k.replace("cylinder.", "cylinder[i].", 1) if family == "circuit" else k for k in _walk(schema)]
        assert found, family
        for key in found:
            assert key in keys.DOC[family], f"{family}: {key} has no entry in docs/_ext/ehpy_keys.py"
            unit, meaning = keys.DOC[family][key]
            assert unit.strip() and meaning.strip(), key
        assert sorted(keys.DOC[family]) == sorted(found), f"{family}: stale entries"
    assert keys.drift() == []


def test_every_resolved_key_is_listed(keys) -> None:  # type: ignore[no-untyped-def]
    """What the resolver fills in for the built-in scenarios is all in the reference."""
    listed = {f: {r[0] for r in keys.rows(f)} for f in ("servo", "circuit")}
    for name in ("paper", "pump-fed"):
        for key in _walk(ehpy.Scenario.builtin(name).resolved):
            assert key in listed["servo"], f"{name}: {key} missing from the key reference"
    for name in ("hydcyl", "hydcyl4", "hydrod"):
        res = ehpy.Scenario.builtin(name).resolved
        for key in _walk({k: v for k, v in res.items() if k != "cylinder"}):
            assert key in listed["circuit"], f"{name}: {key} missing from the key reference"
        for cyl in res["cylinder"]:
            for k in cyl:
                assert f"cylinder[i].{k}" in listed["circuit"], f"{name}: cylinder key {k} missing"


def test_listed_defaults_are_the_applied_defaults(keys) -> None:  # type: ignore[no-untyped-def]
    """The default column agrees with what an empty scenario resolves to."""
    resolved = {"servo": ehpy.Scenario.loads("").resolved,
                "circuit": ehpy.Scenario.loads('model = "circuit"').resolved}
    checked = 0
    for family, res in resolved.items():
        for key, _unit, default, _allowed, _meaning in keys.rows(family):
            path = key.replace("cylinder[i]", "cylinder").split(".")
            node = res
            for p in path:
                node = node[0] if isinstance(node, list) else node
                if not isinstance(node, dict) or p not in node:
                    node = None
                    break
                node = node[p]
            if node is None or isinstance(node, (dict, list, str, bool)):
                continue
            if key.startswith("controller.model."):
                assert default == "plant." + path[-1]
                continue
            want = float(node)
            got = {"inf": math.inf, "-inf": -math.inf}.get(default) or float(default)
            assert got == pytest.approx(want, rel=1e-5), f"{family} {key}: listed {default}, applied {node}"
            checked += 1
    assert checked > 60
