"""The front reads the core's vocabulary instead of re-listing it: the servo schema's numeric
defaults and bounds, the status tables and the circuit's metric names."""
from __future__ import annotations

import ast
import math
from pathlib import Path

import ehpy
import pytest
from ehpy import _core, status
from ehpy.errors import ScenarioError
from ehpy.models import servo
from ehpy.models.circuit import metric_names

SERVO_PY = Path(servo.__file__)


def _spec(key):
    return servo.ServoModel("servo").key_spec({}, key)


def test_every_core_numeric_key_is_in_the_front_schema_with_the_core_default():
    for key, default, _, _, _, kind in _core.servo_schema():
        spec = _spec(key)
        assert spec is not None, key
        assert spec.default == default, (key, spec.default, default)
        assert spec.integer == (kind == "int"), key


def test_the_front_never_accepts_what_the_core_refuses():
    for key, default, lower, inclusive, upper, kind in _core.servo_schema():
        spec = _spec(key)
        if math.isfinite(lower):
            below = lower if not inclusive else (lower - 1 if kind == "int" else math.nextafter(lower, -math.inf))
            with pytest.raises(ScenarioError):
                spec.check("t", key, below)
        if math.isfinite(upper):
            with pytest.raises(ScenarioError):
                spec.check("t", key, upper + 1)
        # the default passes both
        assert spec.check("t", key, default) == default
        assert _core.validate_servo({key: default}, {}, {}) is None, key


def test_front_bounds_only_tighten():
    rows = {r[0]: r for r in _core.servo_schema()}
    for key, bound in servo.FRONT_BOUNDS.items():
        _, default, lower, inclusive, _, _ = rows[key]
        ((op, b),) = bound.items()
        tighter = b > lower or (b == lower and op == "gt" and inclusive)
        assert tighter, (key, bound, lower, inclusive)
        # and the front's bound admits the core's default
        assert (default > b) if op == "gt" else (default >= b), key


def test_servo_py_lists_no_numeric_default():
    tree = ast.parse(SERVO_PY.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "Num":
            assert not any(isinstance(a, ast.Constant) and isinstance(a.value, (int, float)) for a in node.args), \
                ast.unparse(node) if hasattr(ast, "unparse") else node.lineno


def test_a_core_bound_is_the_front_error():
    # a core bound the front does not tighten: sim.save_every >= 1 (int)
    with pytest.raises(ScenarioError, match="save_every"):
        ehpy.Scenario.builtin("paper").replace(**{"sim.save_every": 0})


@pytest.mark.parametrize("model,table", [("servo", status.SERVO), ("circuit", status.CIRCUIT)])
def test_status_tables_are_the_core_statuses(model, table):
    rows = [(c, n, t) for m, c, n, t in _core.STATUS if m == model]
    assert sorted((s.code, s.name, s.text) for s in table.by_code.values()) == sorted(rows)
    for c, _, t in rows:
        assert table.text(c) == _core.status_text(model, c) == t
    assert table.by_code[status.OUT_OF_RANGE].name == {"servo": "pressure_range", "circuit": "chamber_volume"}[model]
    assert (status.OK, status.NON_FINITE, status.INVALID, status.CANCELLED) == (0, 1, 3, 4)


@pytest.mark.parametrize("name", ["hydcyl", "hydcyl4", "hydrod"])
def test_circuit_metric_names_are_a_real_runs(name):
    sc = ehpy.Scenario.builtin(name).replace(**{"sim.t_end": 0.002})
    r = ehpy.simulate(sc)
    assert list(r.metrics) == metric_names(sc.resolved)


def test_analysis_modules_keep_their_old_names():
    import importlib

    from ehpy.analysis import fit as fit_module
    from ehpy.analysis import frequency, linear
    for old, new in (("ehpy.linear", linear), ("ehpy.frequency", frequency), ("ehpy.fit", fit_module)):
        assert importlib.import_module(old) is new
    from ehpy.fit import replay  # noqa: F401  (the old module path)
    from ehpy.linear import linearize
    assert ehpy.fit is fit_module.fit and ehpy.linearize is linearize
    assert ehpy.frequency_response is frequency.frequency_response
