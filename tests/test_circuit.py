"""The pump / valve / cylinder circuit (docs/model.md, the circuit) against an independent SciPy reference and the
physics it must obey.

* Reference (tests/reference_circuit.py: brentq on p1, Radau at rtol 1e-11 restarted at every
  breakpoint): ehpy's RK4 at the built-in steps agrees to 1e-11 (hydcyl), 3e-9 (hydcyl4) and
  3e-9 (hydrod) of each signal's peak; the tests allow 1e-9, 2e-8 and 2e-8.
* Steady states p1 = p2 = p3 = Q/C2, x = Ac·Q/(C2·K), to 1e-9.
* hydcyl4: response speed ordered by the capacitance V30/β + Ac²/K.
* Conservation: pump flow = leakage + Σ cylinder flows at every sample (machine precision), and
  each cylinder's integrated flow (Simpson) equals its stored volume V30·p3/β + Ac²·p3²/(2Kβ)
  + Ac·x (the exact integral of q = (V3/β)·p3' + Ac·ẋ with V3 = V30 + Ac²p3/K), to 1e-8.
* The massless piston's velocity jumps at the pump-flow steps, to the value the loop gives.
* Breakpoints off the grid, and other bad input, are refused with a ScenarioError.
"""

from __future__ import annotations

import copy

import ehpy
import numpy as np
import pytest
import reference_circuit as rc
from ehpy.errors import ScenarioError
from ehpy.models import circuit
from scipy.integrate import cumulative_simpson

SIGNALS = ("p1", "p2", "p3", "x", "v", "q")


def _run(name: str, **changes):
    sc = ehpy.Scenario.builtin(name)
    if changes:
        sc = sc.replace(**changes)
    r = ehpy.simulate(sc)
    assert r.status == 0, r.metrics
    assert r.kind == "circuit"
    return r


def _rel_err(r, ref, names=SIGNALS):
    out = {}
    for k in names:
        a = np.asarray(r[k], float)
        b = np.asarray(ref[k], float).reshape(a.shape)
        out[k] = float(np.max(np.abs(a - b)) / np.max(np.abs(b)))
    return out


# --- the independent reference -----------------------------------------------------------------

@pytest.mark.parametrize("name, params, tol", [("hydcyl", rc.hydcyl, 1e-9), ("hydcyl4", rc.hydcyl4, 2e-8)])
def test_matches_scipy_reference(name, params, tol):
    r = _run(name)
    ref = rc.simulate_reference(params(), r.t)
    err = _rel_err(r, ref)
    assert max(err.values()) < tol, err
    # the core moves table breakpoints onto the grid's own doubles (0.051 -> 5100·1e-5 =
    # 0.051000000000000004), so a ramp's values may differ from the table's in the last bits
    np.testing.assert_allclose(r["q_pump"], ref["q_pump"], rtol=1e-14, atol=0)


def test_hydrod_matches_scipy_reference():
    t_end = 0.04
    r = _run("hydrod", **{"sim.t_end": t_end})
    ref = rc.simulate_reference(rc.hydrod(t_end), r.t, rtol=1e-10)
    err = _rel_err(r, ref, SIGNALS + ("z", "theta", "z_dot", "theta_dot"))
    assert max(err.values()) < 2e-8, err
    assert np.max(r["z"]) > 1e-3  # the rod is lifted


def test_reference_loop_is_consistent():
    """The reference's own loop: orifice flow, line and pump balance hold at the root."""
    P = rc.hydcyl4()
    kqs = [rc._kq(c, 1e-3) for c in P["cylinders"]]
    p3s = [2e5, 9e5, 0.0, 5e5]
    p1, qs = rc.loop(0.004, P["c2"], kqs, [rc.C1] * 4, p3s)
    assert abs(P["c2"] * p1 + sum(qs) - 0.004) < 1e-15
    for kq, q, p3 in zip(kqs, qs, p3s):
        p2 = p3 + q / rc.C1
        assert q == pytest.approx(kq * np.sign(p1 - p2) * np.sqrt(abs(p1 - p2)), rel=1e-12)


# --- steady states and response speeds ---------------------------------------------------------

def test_hydcyl_steady_state():
    r = _run("hydcyl", **{"sim.t_end": 0.3, "sim.save_every": 100})
    ps = 0.005 / 3e-9
    for k in ("p1", "p2", "p3"):
        assert np.asarray(r[k]).ravel()[-1] == pytest.approx(ps, rel=1e-9), k
    assert r["x"][-1, 0] == pytest.approx(1e-3 * 0.005 / (3e-9 * 5e4), rel=1e-9)
    assert abs(r["v"][-1, 0]) < 1e-9 and abs(r["q"][-1, 0]) < 1e-14
    assert r.metrics["final_x_1"] == r["x"][-1, 0]


def test_hydcyl4_steady_state_and_speed_order():
    r = _run("hydcyl4", **{"sim.t_end": 2.0, "sim.save_every": 100})
    ps = 0.0025 / 3e-9
    for k in ("p2", "p3"):
        np.testing.assert_allclose(r[k][-1], ps, rtol=1e-9)
    assert r["p1"][-1] == pytest.approx(ps, rel=1e-9)
    # Ac/K is 2e-8 m/Pa for every cylinder: the same final position
    np.testing.assert_allclose(r["x"][-1], 2e-8 * ps, rtol=1e-9)

    r = _run("hydcyl4", **{"sim.save_every": 1})
    x = r["x"]
    # the time each piston first reaches 5 mm: ordered by the capacitance V30/beta + Ac^2/K
    t5 = np.array([r.t[np.argmax(x[:, i] >= 5e-3)] for i in range(4)])
    cyls = rc.hydcyl4()["cylinders"]
    cap = np.array([c["v30"] / c["beta"] + c["ac"] ** 2 / c["k"] for c in cyls])
    assert list(np.argsort(t5)) == list(np.argsort(cap)) == [1, 0, 3, 2], (t5, cap)
    assert t5[3] > 1.5 * t5[0]  # beta/1000 is clearly slower than the same cylinder at beta


# --- conservation ------------------------------------------------------------------------------

def _stored_volume(r, cyls):
    p3, x = r["p3"], r["x"]
    v30 = np.array([c["v30"] for c in cyls])
    beta = np.array([c["beta"] for c in cyls])
    ac = np.array([c["ac"] for c in cyls])
    k = np.array([c["k"] for c in cyls])
    return v30 * p3 / beta + ac**2 * p3**2 / (2 * k * beta) + ac * x


def _integrated_flow(r, P):
    """Simpson's rule on the saved grid (save_every = 1), piece by piece between the pump-flow
    breakpoints; at a step the left limit of q comes from the reference's loop at ehpy's state."""
    t, q = r.t, r["q"]
    cyls = P["cylinders"]
    flow = rc.Table(*P["flow"])
    areas = [rc.Table(*c["area"]) for c in cyls]
    cuts = sorted({0, len(t) - 1, *np.flatnonzero(np.isin(np.round(t, 12), np.round(P["flow"][0], 12)))})
    out = np.zeros_like(q)
    for a, b in zip(cuts, cuts[1:]):
        y = q[a:b + 1].copy()
        kqs = [rc._kq(c, ar.value(t[b], "left")) for c, ar in zip(cyls, areas)]
        _, y[-1] = rc.loop(flow.value(t[b], "left"), P["c2"], kqs, [c["c1"] for c in cyls], list(r["p3"][b]))
        out[a:b + 1] = out[a] + cumulative_simpson(y, x=t[a:b + 1], axis=0, initial=0.0)
    return out


@pytest.mark.parametrize("name, params", [("hydcyl", rc.hydcyl), ("hydcyl4", rc.hydcyl4)])
def test_conservation(name, params):
    r = _run(name, **{"sim.save_every": 1})
    P = params()
    # pump flow = leakage + the cylinders' flows, at every sample
    lhs = r["q_pump"]
    rhs = P["c2"] * r["p1"] + r["q"].sum(axis=1)
    assert np.max(np.abs(lhs - rhs)) <= 1e-14 * np.max(lhs)
    assert r.metrics["max_loop_residual"] < 1e-14
    # each cylinder's integrated flow is its stored volume
    vol = _stored_volume(r, P["cylinders"])
    vin = _integrated_flow(r, P)
    err = np.max(np.abs(vin - (vol - vol[0])), axis=0) / np.max(np.abs(vol), axis=0)
    assert np.all(err < 1e-8), err
    # p2 sits between p3 and p1 (flow runs downhill through valve and line)
    lo = np.minimum(r["p1"][:, None], r["p3"])
    hi = np.maximum(r["p1"][:, None], r["p3"])
    assert np.all(r["p2"] >= lo - 1e-6) and np.all(r["p2"] <= hi + 1e-6)


# --- the massless piston -----------------------------------------------------------------------

def test_velocity_jumps_at_the_flow_steps():
    r = _run("hydcyl", **{"sim.save_every": 1})
    t, v, x, p3 = r.t, r["v"][:, 0], r["x"][:, 0], r["p3"][:, 0]
    P = rc.hydcyl()
    c = P["cylinders"][0]
    for ts, q_after in ((0.04, 0.0), (0.05, 0.005)):
        j = round(ts / 1e-5)
        assert t[j] == pytest.approx(ts, abs=1e-15)
        smooth = abs(v[j - 1] - v[j - 2])
        jump = abs(v[j] - v[j - 1])
        assert jump > 0.3 and jump > 1e3 * smooth, (ts, jump, smooth)
        assert abs(x[j] - x[j - 1]) < 2e-5 * 1.0  # the position does not jump (|v|·dt)
        # the value after the step is what the loop gives with the new flow at the same p3
        kq = rc._kq(c, 0.001 * ts)
        _, (q,) = rc.loop(q_after, P["c2"], [kq], [c["c1"]], [p3[j]])
        x3 = c["ac"] * p3[j] / c["k"]
        v_expected = c["ac"] / c["k"] * q / ((c["v30"] + c["ac"] * x3) / c["beta"] + c["ac"] ** 2 / c["k"])
        assert v[j] == pytest.approx(v_expected, rel=1e-12)
    assert r["q_pump"][3999] == 0.005 and r["q_pump"][4000] == 0.0 and r["q_pump"][5000] == 0.005


def test_pressure_stays_non_negative():
    """Explicit Euler far past its accuracy (|lambda|·dt = 1.3) overshoots p3 below zero; the
    state is clamped at 0 and the run stays finite."""
    data = {"model": "circuit", "sim": {"t_end": 0.2, "dt": 0.01, "method": "euler", "save_every": 1},
            "pump": {"flow": 0.0}, "valve": {"area": 1e-3}, "cylinder": [{"p3_0": 1e6}]}
    r = circuit.simulate(circuit.resolve(data, "clamp"), "clamp")
    assert r.status == 0
    p3 = r["p3"][:, 0]
    assert np.all(p3 >= 0.0) and p3.min() == 0.0
    assert np.all(r["x"] >= 0.0)


def test_rod_at_rest_with_closed_valves():
    sc = ehpy.Scenario.builtin("hydrod")
    raw = copy.deepcopy(sc.raw)
    for c in raw["cylinder"]:
        c["area"] = 0.0
    raw["sim"]["t_end"] = 0.01
    r = ehpy.simulate(ehpy.Scenario(raw, "closed"))
    assert r.status == 0
    assert np.max(np.abs(r["z"])) < 1e-12 and np.max(np.abs(r["theta"])) < 1e-12
    np.testing.assert_allclose(r["p3"], 9.81 * 2500 / (2 * 1e-3), rtol=1e-14)


def test_rod_falling_to_the_bottom_stops_with_status_2():
    """No pump flow and open valves: the oil leaks away, the chambers cavitate (p3 clamped at 0)
    and the rod falls until a chamber volume V30 + Ac·x reaches 0; the run stops there."""
    cyl = {"ac": 1e-3, "v30": 2.5e-5, "beta": 7e8, "area": 1e-4}
    sc = ehpy.Scenario.builtin("hydrod").replace(**{"pump.flow": 0.0, "pump.c2": 3e-8, "sim.t_end": 1.0,
                                                     "sim.save_every": 1000, "cylinder": [cyl, cyl]})
    r = ehpy.simulate(sc)
    assert r.status == 2 and 0.05 < r.metrics["t_stop"] < 0.1
    z = r["z"][np.isfinite(r["z"])]
    assert -0.025 < z.min() < -0.02 and np.isnan(r["z"][-1])
    assert np.nanmin(r["p3"]) == 0.0
    assert np.isnan(r.metrics["final_z"])


# --- grid, methods, refusals -------------------------------------------------------------------

def test_grid_and_save_every():
    r = _run("hydcyl", **{"sim.save_every": 7})
    n = 10000 // 7
    assert len(r.t) == n + 1 and r["x"].shape == (n + 1, 1)
    np.testing.assert_array_equal(r.t, np.arange(n + 1) * 7 * 1e-5)
    r = _run("hydcyl4")
    assert r.t[-1] == pytest.approx(0.1, abs=1e-15) and r["p3"].shape == (1001, 4)


def test_euler_converges_to_rk4():
    ref = _run("hydcyl")
    e = _rel_err(_run("hydcyl", **{"sim.method": "euler"}), ref)
    assert 1e-7 < max(e.values()) < 1e-3, e


def test_breakpoint_off_grid_is_refused():
    sc = ehpy.Scenario.builtin("hydcyl")
    flow = {"t": [0.0, 0.040005, 0.040005], "q": [0.005, 0.005, 0.0]}
    with pytest.raises(ScenarioError) as e:
        sc.replace(**{"pump.flow": flow, "sim.dt": 1e-4})
    assert e.value.key == "pump.flow.t" and e.value.value == 0.040005
    assert "grid" in str(e.value) and "0.040005" in str(e.value)
    with pytest.raises(ScenarioError, match=r"cylinder\[2\]\.area\.t = 0\.033333"):
        ehpy.Scenario.builtin("hydcyl4").replace(cylinder=[{}, {"area": {"t": [0.0, 0.033333], "a": [0, 1e-4]}}])
    # the core refuses it too, when Python validation is bypassed
    from ehpy import _core
    numbers, texts, tables = circuit.core_args(sc.resolved)
    numbers["sim.dt"], tables["pump.flow"] = 1e-4, (flow["t"], flow["q"])
    with pytest.raises(ValueError, match="pump.flow: breakpoint t = 0.040005 is not on the time grid"):
        _core.simulate_circuit(numbers, texts, tables)


@pytest.mark.parametrize("change, key", [
    ({"sim.method": "radau"}, "sim.method"),
    ({"sim.t_end": 0.100005}, "sim.t_end"),
    ({"pump.c2": -1.0}, "pump.c2"),
    ({"pump.colour": 1.0}, "pump.colour"),
    ({"valve.area": {"t": [0.0, 1.0], "a": [0.0, -1.0]}}, "valve.area.a[1]"),
    ({"valve.area": {"t": [0.0, 0.01, 0.01, 0.01], "a": [0.0, 1.0, 2.0, 3.0]}}, "valve.area.t"),
    ({"cylinder": [{"k": 0.0}]}, "cylinder[1].k"),
    ({"cylinder": [{}, {"beta": "big"}]}, "cylinder[2].beta"),
    ({"cylinder": [{"spring": 1.0}]}, "cylinder[1].spring"),
    ({"cylinder": []}, "cylinder"),
    ({"plant": {"m": 1.0}}, "plant"),
])
def test_bad_input_is_refused(change, key):
    with pytest.raises(ScenarioError) as e:
        ehpy.Scenario.builtin("hydcyl").replace(**change)
    assert e.value.key == key
    assert str(e.value).startswith(f"builtin:hydcyl: {key} = ")


def test_rod_needs_two_cylinders_without_springs():
    sc = ehpy.Scenario.builtin("hydrod")
    with pytest.raises(ScenarioError, match="exactly two"):
        sc.replace(cylinder=[{}, {}, {}])
    with pytest.raises(ScenarioError, match=r"cylinder\[1\]\.k = .*no spring"):
        sc.replace(cylinder=[{"k": 5e4}, {}])
    # the default p3_0 is the holding pressure of the rod's weight, and follows rod.m
    r = ehpy.simulate(sc.replace(**{"rod.m": 1000.0, "sim.t_end": 1e-5}))
    np.testing.assert_allclose(r["p3"][0], 9.81 * 1000 / (2 * 1e-3))


def test_defaults_are_hydcyl():
    a = ehpy.simulate(ehpy.Scenario({"model": "circuit"}, "defaults"))
    b = _run("hydcyl")
    for k in SIGNALS:
        np.testing.assert_array_equal(a[k], b[k])


# --- command line, files, figures --------------------------------------------------------------

def test_cli_simulate_writes_results_and_plot(tmp_path, capsys):
    from ehpy.cli import main
    out, png = tmp_path / "x.npz", tmp_path / "p.png"
    assert main(["simulate", "hydcyl4", "--out", str(out), "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    assert "final_x_4" in text and "max_loop_residual" in text
    z = np.load(out)
    assert z["p3"].shape == (1001, 4) and z["t"].shape == (1001,) and int(z["status"]) == 0
    assert 'model = "circuit"' in str(z["scenario"])
    assert png.stat().st_size > 20_000
    # the stored scenario text is a scenario again, and gives the same run
    again = ehpy.simulate(ehpy.Scenario.loads(str(z["scenario"]), "again"))
    np.testing.assert_array_equal(again["x"], z["x"])
    csv = tmp_path / "x.csv"
    assert main(["simulate", "hydcyl", "--out", str(csv)]) == 0
    assert csv.read_text().splitlines()[0].startswith("t,q_pump,p1,p2_1,p3_1,x_1")


def test_cli_bad_circuit_input_exits_2(tmp_path, capsys):
    from ehpy.cli import main
    f = tmp_path / "bad.toml"
    f.write_text('model = "circuit"\n[sim]\ndt = 1e-4\n[pump]\nflow = { t = [0.0, 0.04005], q = [0.005, 0.0] }\n')
    assert main(["simulate", str(f)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "bad.toml: pump.flow.t = 0.04005" in err and "grid" in err


def test_figures(tmp_path):
    from ehpy.plots.circuit import fig5_hydcyl, fig6_hydcyl4, plot_circuit
    fig5_hydcyl(_run("hydcyl"), tmp_path / "f5.png")
    fig6_hydcyl4(_run("hydcyl4"), tmp_path / "f6.png")
    plot_circuit(_run("hydrod", **{"sim.t_end": 0.02}), tmp_path / "rod.png")
    for f in ("f5.png", "f6.png", "rod.png"):
        assert (tmp_path / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_builtins_listed():
    from ehpy.scenario import builtin_names
    assert {"hydcyl", "hydcyl4", "hydrod"} <= set(builtin_names())
