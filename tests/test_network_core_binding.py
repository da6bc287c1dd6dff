"""The network entries of the compiled core: a run against its closed form, a batch whose runs
equal single runs for any thread count, a refused run that leaves the others alone."""

import numpy as np
import pytest
from ehpy import _core


def const(v):
    return {"kind": "const", "value": v}


def rc_plan(t_end=0.1):
    return {
        "fluid": {"beta_e": 1.8e9, "rho": 850.0, "p_ref": 0.0},
        "nodes": [
            {"name": "T", "kind": "fixed", "volume": 0.0, "p0": 0.0, "beta_e": 1.8e9,
             "pressure": const(0.0)},
            {"name": "V", "kind": "volume", "volume": 1e-4, "p0": 1e7, "beta_e": 1e9,
             "pressure": None},
        ],
        "mech": [],
        "components": [
            {"name": "L", "type": "laminar", "ports": {"a": 1, "b": 0}, "num": {"g": 1e-12},
             "sig": {}},
        ],
        "sim": {"dt": 1e-4, "t_end": t_end, "method": "rk4", "save_every": 10, "t_skip": 0.0,
                "p_min": -1e9, "p_max": 1e9},
    }


def test_rc_discharge_is_the_exponential():
    r = _core.network_run(rc_plan())
    assert r["status"].tolist() == [0]
    tau = 1e-4 / (1e9 * 1e-12)
    exact = 1e7 * np.exp(-r["t"] / tau)
    assert np.max(np.abs(r["signals"]["p_V"][0] - exact)) < 1e-11 * 1e7
    assert r["signals"]["q_L"].shape == (1, r["t"].size)


def test_batch_rows_equal_single_runs_for_any_thread_count():
    g = np.array([[1e-12 * (1 + 0.1 * i)] for i in range(37)])
    g[5, 0] = -1.0  # refused alone
    runs = [_core.network_batch(rc_plan(), ["network.L.g"], g, threads=t) for t in (1, 2)]
    a, b = (r["signals"]["p_V"] for r in runs)
    assert np.array_equal(a, b, equal_nan=True)
    assert runs[0]["status"][5] == 3 and "network.L.g" in runs[0]["message"][5]
    assert np.isnan(a[5]).all()
    one = rc_plan()
    one["components"][0]["num"]["g"] = float(g[20, 0])
    single = _core.network_run(one)["signals"]["p_V"][0]
    assert np.array_equal(a[20], single)  # a lane of a group is the run alone, bit for bit
    assert (runs[0]["status"][np.arange(37) != 5] == 0).all()


def test_refusals_are_value_errors():
    p = rc_plan()
    p["components"][0]["type"] = "lamina"
    with pytest.raises(ValueError, match="laminar"):
        _core.network_check(p)
    with pytest.raises(ValueError, match="network.L.k"):
        _core.network_batch(rc_plan(), ["network.L.k"], np.ones((2, 1)))
    p = rc_plan()
    p["nodes"][1]["volume"] = 0.0
    p["components"].append({"name": "Q", "type": "flow-source", "ports": {"a": 0, "b": 1},
                            "num": {}, "sig": {"q": const(1e-5)}})
    p["components"].pop(0)
    with pytest.raises(ValueError, match="unique"):
        _core.network_check(p)
