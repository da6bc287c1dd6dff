"""The core's exported vocabulary: statuses, the servo schema, circuit metric names."""
from __future__ import annotations

import math

from ehpy import _core


def test_status_table_has_one_meaning_per_code_and_model():
    seen = {}
    for model, code, name, text in _core.STATUS:
        assert (model, code) not in seen, (model, code)
        seen[(model, code)] = name
        assert _core.status_text(model, code) == text
    # 5: a controller written in Python raised (servo only)
    assert sorted(c for m, c in seen if m == "servo") == [0, 1, 2, 3, 4, 5]
    assert sorted(c for m, c in seen if m == "circuit") == [0, 1, 2, 3, 4]
    assert seen[("servo", 2)] == "pressure_range"
    assert seen[("circuit", 2)] == "chamber_volume"


STRUCTURES = [{}, {"model": "pump-fed"}, {"reference.kind": "smooth-step"},
              {"reference.kind": "filtered"}]


def test_schema_bounds_are_what_validation_enforces():
    schema = _core.servo_schema()
    assert [s[0] for s in schema] == _core.SERVO_NUMERIC_KEYS
    for key, default, lower, inclusive, upper, kind in schema:
        assert _core.validate_servo({key: default}, {}, {}) is None, key
        if math.isfinite(lower):
            below = lower - 1.0 if kind == "int" or inclusive else lower
            errs = []
            for texts in STRUCTURES:
                try:
                    errs.append(_core.validate_servo({key: below}, texts, {}))
                except ValueError:
                    errs.append("refused by the setter")
            # some structure that reads the key refuses a value past the bound
            assert any(e is not None for e in errs), (key, below)
            if inclusive:
                try:
                    ok = _core.validate_servo({key: lower}, {}, {})
                except ValueError as e:  # pragma: no cover - a failure message
                    ok = str(e)
                # a bound of one key alone; other keys may still constrain it (t_skip < t_end)
                assert ok is None or key.startswith("sim."), (key, ok)


def test_circuit_metric_names_start_with_status():
    names = _core.circuit_metric_names(2)
    assert names[:2] == ["status", "t_stop"]
    assert len(_core.circuit_metric_names(2, True)) > len(names)
