"""Batches of circuit runs (docs/api.md, simulate_batch, for ``model = "circuit"``; ehcore::circuit_batch).

* A batch row equals the single ``ehpy.simulate`` run of the scenario with the same values,
  exactly (same code path per run): hydcyl4 with ``valve.cd`` (inherited by cylinders without
  their own) and ``cylinder[2].k``; hydrod with ``rod.m`` (the cylinders' holding pressure
  g·m/(2·ac) follows) and ``pump.q_scale``.
* 1 and 2 threads give the same bits.
* An invalid row (negative ``cylinder[1].k``) has status 3 and its reason; the others run.
* Steady state p1 = Q/C2 per row of a ``pump.c2`` batch, to 1e-9.
* ``Scenario.replace`` takes the batch's keys: ``cylinder[i].f`` changes exactly that cylinder
  (checked against an edit of the TOML data), ``pump.q_scale`` scales the flow table, and a
  missing cylinder or an unindexed ``cylinder.k`` is one ScenarioError line.
"""

from __future__ import annotations

import copy

import ehpy
import numpy as np
import pytest
from ehpy.errors import ScenarioError
from ehpy.scenario import Scenario


def _edit(sc: Scenario, **changes: object) -> Scenario:
    """The scenario with dotted keys set; ``cylinder[i].f`` addresses the i-th [[cylinder]]."""
    raw = copy.deepcopy(sc.raw)
    for key, v in changes.items():
        head, f = key.rsplit(".", 1)
        if head.startswith("cylinder["):
            raw["cylinder"][int(head[9:-1]) - 1][f] = v
        else:
            raw.setdefault(head, {})[f] = v
    return Scenario(raw, sc.source)


def _row(b: ehpy.BatchResult, i: int) -> dict[str, float]:
    return {m: float(b.metrics[m][i]) for m in b.metric_names}


def _same(a: dict[str, float], b: dict[str, float]) -> None:
    assert a.keys() == b.keys()
    for k, v in a.items():
        assert v == b[k] or (np.isnan(v) and np.isnan(b[k])), (k, v, b[k])


def test_rows_equal_single_runs_hydcyl4() -> None:
    sc = Scenario.builtin("hydcyl4")
    raw = copy.deepcopy(sc.raw)
    raw["cylinder"][2]["cd"] = 0.7  # its own cd: valve.cd must not reach it
    sc = Scenario(raw, sc.source)
    cd = np.array([0.5, 0.61, 0.8])
    k2 = np.array([2e4, 1.25e4, 3e4])
    b = ehpy.simulate_batch(sc, {"valve.cd": cd, "cylinder[2].k": k2}, keep="trajectories", threads=2)
    assert b.metrics.dtype.names[:2] == ("valve.cd", "cylinder[2].k")
    assert "final_x_4" in b.metrics.dtype.names and "status" in b.metrics.dtype.names
    for i in range(3):
        r = ehpy.simulate(_edit(sc, **{"valve.cd": float(cd[i]), "cylinder[2].k": float(k2[i])}))
        _same(_row(b, i), r.metrics)
        np.testing.assert_array_equal(b.trajectories["p1"][i], r["p1"])
        np.testing.assert_array_equal(b.trajectories["q_pump"][i], r["q_pump"])
        for s in ("p2", "p3", "x", "v", "q", "area"):  # (T, cylinders) per run
            np.testing.assert_array_equal(b.trajectories[s][i], r[s])
    np.testing.assert_array_equal(b.t, r.t)


def test_rows_equal_single_runs_hydrod() -> None:
    sc = _edit(Scenario.builtin("hydrod"), **{"sim.t_end": 0.02})
    m = np.array([2000.0, 3000.0])
    qs = np.array([1.0, 0.5])
    b = ehpy.simulate_batch(sc, {"rod.m": m, "pump.q_scale": qs}, keep="trajectories")
    assert list(b.status) == [0, 0]
    for i in range(2):
        r = ehpy.simulate(_edit(sc, **{"rod.m": float(m[i]), "pump.flow": {"t": [0.0], "q": [0.005 * qs[i]]}}))
        _same(_row(b, i), r.metrics)
        for s in ("z", "theta", "x", "p3"):
            np.testing.assert_array_equal(b.trajectories[s][i], r[s])


def test_threads_bit_identical_and_invalid_row() -> None:
    sc = _edit(Scenario.builtin("hydcyl"), **{"sim.t_end": 0.05})
    k = np.array([5e4, -1.0, 2e4, 8e4, 1e5])
    one = ehpy.simulate_batch(sc, {"cylinder[1].k": k}, threads=1)
    two = ehpy.simulate_batch(sc, {"cylinder[1].k": k}, threads=2)
    assert one.metrics.tobytes() == two.metrics.tobytes()
    assert list(one.status) == [0, 3, 0, 0, 0]
    assert list(one.invalid) == [1] and "cylinder[1].k" in one.invalid[1]
    assert np.all(np.isfinite(one["final_p1"][[0, 2, 3, 4]])) and np.isnan(one["final_p1"][1])


def test_steady_state_p1_is_q_over_c2() -> None:
    sc = _edit(Scenario.builtin("hydcyl"), **{"sim.t_end": 0.4, "pump.flow": 0.005, "valve.area": 1e-4})
    c2 = np.array([3e-9, 6e-9, 1.2e-8, 2.4e-8])
    b = ehpy.simulate_batch(sc, {"pump.c2": c2})
    np.testing.assert_allclose(b["final_p1"], 0.005 / c2, rtol=1e-9, atol=0)


def test_unknown_keys_are_refused() -> None:
    sc = Scenario.builtin("hydcyl")
    for bad in ("plant.m", "cylinder[2].k", "pump.flow", "rod.m"):
        with pytest.raises(ScenarioError, match=r"cylinder\[1\]\.k") as e:
            ehpy.simulate_batch(sc, {bad: [1.0]})
        assert bad in str(e.value)
    with pytest.raises(ScenarioError, match="rod"):
        ehpy.simulate_batch(Scenario.builtin("hydrod"), {"cylinder[1].k": [1.0]})


def test_replace_indexed_key_changes_exactly_that_cylinder() -> None:
    sc = Scenario.builtin("hydcyl4")
    new = sc.replace(**{"cylinder[2].k": np.float64(2e4), "cylinder[3].beta": 5e8})
    want = _edit(sc, **{"cylinder[2].k": 2e4, "cylinder[3].beta": 5e8})
    assert new.resolved == want.resolved
    for i, (a, b) in enumerate(zip(sc.resolved["cylinder"], new.resolved["cylinder"])):
        changed = {k for k in a if a[k] != b[k]}
        assert changed == ({"k"} if i == 1 else {"beta"} if i == 2 else set()), (i, changed)
    assert new.resolved["cylinder"][1]["k"] == 2e4 and isinstance(new.resolved["cylinder"][1]["k"], float)
    assert sc.resolved["cylinder"][1]["k"] == 1.25e4  # the original is untouched
    # a scenario file without [[cylinder]] tables: the default cylinder(s) get the value
    bare = Scenario({"model": "circuit"}).replace(**{"cylinder[1].ac": 2e-3})
    assert bare.resolved["cylinder"][0]["ac"] == 2e-3 and len(bare.resolved["cylinder"]) == 1


def test_replace_q_scale_and_rod_keys() -> None:
    sc = Scenario.builtin("hydcyl4")
    half = sc.replace(**{"pump.q_scale": 0.5})
    assert half.resolved["pump"]["flow"] == {"t": [0.0, 0.05, 0.051], "q": [0.0025, 0.0025, 0.00125]}
    rod = Scenario.builtin("hydrod").replace(**{"rod.m": 2000.0, "cylinder[2].p3_0": 1e6})
    assert rod.resolved["rod"]["m"] == 2000.0 and rod.resolved["cylinder"][1]["p3_0"] == 1e6
    assert "p3_0" not in rod.resolved["cylinder"][0]  # still the (new) holding pressure


@pytest.mark.parametrize("key,value,needle", [
    ("cylinder[5].k", 1.0, r"cylinder\[1\] … cylinder\[4\]"),
    ("cylinder[0].k", 1.0, r"cylinder\[1\] … cylinder\[4\]"),
    ("cylinder.k", 1.0, r"cylinder\[i\]\.FIELD with i = 1\.\.4"),
    ("cylinder[2].kk", 1.0, "unknown key"),
    ("cylinder[2].k", -1.0, "> 0"),
    ("pump.q_scale", -1.0, ">= 0"),
    ("pump.c3", 1.0, "unknown key"),
])
def test_replace_bad_circuit_keys(key: str, value: float, needle: str) -> None:
    with pytest.raises(ScenarioError, match=needle) as e:
        Scenario.builtin("hydcyl4").replace(**{key: value})
    msg = str(e.value)
    assert "\n" not in msg and key.split(".")[0] in msg and "builtin:hydcyl4" in msg


def test_replace_servo_initial_state_key() -> None:
    sc = Scenario.builtin("paper").replace(**{"plant.x0_2": 0.01})
    assert sc.resolved["plant"]["x0"] == [0.0, 0.01, 0.0]
