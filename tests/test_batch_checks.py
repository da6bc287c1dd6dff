"""A batch checks its columns at once (`Num.passes`); each value must be judged as the one-value
check (`Num.check`, which a single scenario uses) judges it, and a batch's refused rows must be
those `Scenario.replace` refuses."""

from __future__ import annotations

import math

import ehpy
import numpy as np
import pytest
from ehpy.errors import ScenarioError
from ehpy.models.servo import SERVO_SCHEMA
from ehpy.schema import Num

EDGES = [0.0, -0.0, 1.0, -1.0, 0.5, 2.0, 3.0, 1e-21, 1e-20, 1e20, 1e21, -1e21, 5e-324, math.inf, -math.inf,
         math.nan, 1e300, 12e6, 0.001, 7.0, 2.5]


def _specs():
    out = []
    for sec, d in SERVO_SCHEMA.items():
        if isinstance(d, dict):
            out += [(f"{sec}.{k}", v) for k, v in d.items() if isinstance(v, Num)]
    out += [("int", Num(1, ge=1, integer=True)), ("choice", Num(1, integer=True, choices=(1, 2))),
            ("inf", Num(1.0, gt=0, inf=True)), ("neg_inf", Num(-math.inf, neg_inf=True))]
    return out


@pytest.mark.parametrize("key,spec", _specs())
def test_passes_judges_every_value_as_check(key, spec):
    rng = np.random.default_rng(3)
    vals = np.array(EDGES + list(rng.normal(0, 10, 20)) + list(10.0 ** rng.uniform(-25, 25, 20)))
    got = spec.passes(vals)
    for v, ok in zip(vals, got):
        try:
            spec.check("", key, float(v))
            want = True
        except ScenarioError:
            want = False
        assert ok == want, (key, v)


def test_batch_refuses_the_rows_replace_refuses():
    sc = ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.52})
    m = np.array([10.0, -1.0, 12.0, 0.0, math.inf, 1e-25])
    l0 = np.array([1490.0, 1490.0, -3.0, 1490.0, 1490.0, 1490.0])
    b = ehpy.simulate_batch(sc, {"plant.m": m, "controller.l0": l0}, threads=1)
    want = {}
    for i in range(len(m)):
        try:
            sc.replace(**{"plant.m": float(m[i]), "controller.l0": float(l0[i])})
        except ScenarioError as e:
            want[i] = str(e)
    assert sorted(b.invalid) == sorted(want) == [1, 2, 3, 4, 5]
    assert all(b.invalid[i] in want[i] for i in want)
    assert list(b.status[[0]]) == [0] and all(b.status[i] == 3 for i in want)
