"""Networks run by the core, against independent references: closed forms and SciPy solve_ivp
(tests/reference_network.py) written from the equations of docs/networks.md."""

from __future__ import annotations

import math

import ehpy
import numpy as np
import pytest
from ehpy import Scenario, _core
from ehpy.cli import main
from reference_network import Reference

RHO, BETA = 840.0, 1.8e9


def _net(text: str, source: str = "net.toml") -> Scenario:
    return Scenario.loads('model = "network"\n' + text, source)


def _close(got: np.ndarray, want: np.ndarray, tol: float, name: str = "", floor: float = 0.0) -> None:
    scale = max(float(np.max(np.abs(want))), floor, 1e-300)
    err = float(np.max(np.abs(np.asarray(got) - want))) / scale
    assert err <= tol, f"{name}: error {err:.3g} of scale {scale:.3g}"


def _against_reference(sc: Scenario, tol: float, floors: dict[str, float] | None = None) -> ehpy.Result:
    r = ehpy.simulate(sc)
    assert r.status == 0, r.status_text
    t, ref = Reference(sc.resolved).run()
    assert np.allclose(r.t, t, rtol=0, atol=1e-12)
    for name in r.signals:
        if name in ref:
            _close(r[name], ref[name], tol, name, (floors or {}).get(name[:2], 0.0))
    return r


# --- one component at a time: closed forms ---------------------------------------------------

SOURCE_LAMINAR = """
[sim]
t_end = 0.02
dt = 1e-5
save_every = 10
[node.T]
pressure = 0.0
[node.P]
volume = 1e-4
[network.src]
type = "flow-source"
ports = { a = "T", b = "P" }
q = 1e-4
[network.leak]
type = "laminar"
ports = { a = "P", b = "T" }
g = 1e-11
"""


def test_flow_source_laminar_volume_node_closed_form():
    r = ehpy.simulate(_net(SOURCE_LAMINAR))
    q, g, v = 1e-4, 1e-11, 1e-4
    want = q / g * (1 - np.exp(-g * BETA * r.t / v))
    _close(r["p_P"], want, 1e-9, "p_P")
    _close(r["q_src"], np.full_like(r.t, q), 1e-15, "q_src")
    _close(r["q_leak"], g * want, 1e-9, "q_leak")
    assert r.metrics["max_p_P"] == pytest.approx(want.max(), rel=1e-9)
    assert r.metrics["final_p_P"] == pytest.approx(want[-1], rel=1e-9)


def test_pump_with_leakage_closed_form():
    text = SOURCE_LAMINAR.replace('type = "flow-source"\nports = { a = "T", b = "P" }\nq = 1e-4',
                                  'type = "pump"\nports = { in = "T", out = "P" }\nd = 1e-6\nspeed = 100.0\n'
                                  'c_leak = 1e-11')
    r = ehpy.simulate(_net(text))
    q, g, v = 1e-4, 2e-11, 1e-4
    want = q / g * (1 - np.exp(-g * BETA * r.t / v))
    _close(r["p_P"], want, 1e-9, "p_P")
    _close(r["q_src"], q - 1e-11 * want, 1e-9, "q_src")


ALGEBRAIC = """
[sim]
t_end = 0.001
dt = 1e-5
save_every = 10
[node.S]
pressure = 1e7
[node.T]
pressure = 0.0
[node.N]
[network.o]
type = "orifice"
ports = { a = "S", b = "N" }
cd = 0.61
area = 1e-6
[network.line]
type = "laminar"
ports = { a = "N", b = "T" }
g = 1e-12
"""


def test_orifice_into_an_algebraic_node_closed_form():
    sc = _net(ALGEBRAIC)
    assert ehpy.models.network.node_kinds(sc.resolved)["N"] == "algebraic"
    r = ehpy.simulate(sc)
    kq, g, ps = 0.61 * 1e-6 * math.sqrt(2 / RHO), 1e-12, 1e7
    s = (-kq + math.sqrt(kq * kq + 4 * g * g * ps)) / (2 * g)
    _close(r["p_N"], np.full_like(r.t, ps - s * s), 1e-12, "p_N")
    _close(r["q_o"], np.full_like(r.t, kq * s), 1e-12, "q_o")


def test_orifice_laminar_region_closed_form():
    sc = _net(ALGEBRAIC.replace("area = 1e-6", "area = 1e-6\np_lam = 2e7"))
    r = ehpy.simulate(sc)
    kl = 0.61 * 1e-6 * math.sqrt(2 / RHO) / math.sqrt(2e7)
    pn = kl * 1e7 / (kl + 1e-12)
    _close(r["p_N"], np.full_like(r.t, pn), 1e-12, "p_N")


def test_orifice_area_table_against_scipy():
    # a volume node: dt small against its fastest mode (βe/V·∂q/∂p ≈ 8e3 1/s near the opened edge)
    text = ALGEBRAIC.replace("[node.N]", "[node.N]\nvolume = 1e-5").replace("dt = 1e-5", "dt = 1e-6").replace(
        "area = 1e-6", "area = { t = [0.0, 0.0004, 0.0004, 0.001], a = [0.0, 1e-6, 2e-7, 2e-7] }")
    _against_reference(_net(text), 1e-9)


def test_spring_piston_closed_form():
    text = """
[sim]
t_end = 0.01
dt = 1e-5
[node.T]
pressure = 0.0
[node.P]
[network.src]
type = "flow-source"
ports = { a = "T", b = "P" }
q = 1e-4
[network.spring]
type = "spring-piston"
ports = { p = "P" }
ac = 1e-3
k = 5e4
v0 = 2.5e-5
"""
    r = ehpy.simulate(_net(text))
    # ∫ C(p) dp = q·t with C = (v0 + ac²·p/k)/βe + ac²/k
    q, ac, k, v0 = 1e-4, 1e-3, 5e4, 2.5e-5
    a2 = ac * ac / (2 * k * BETA)
    b1 = v0 / BETA + ac * ac / k
    want = (-b1 + np.sqrt(b1 * b1 + 4 * a2 * q * r.t)) / (2 * a2)
    _close(r["p_P"], want, 1e-9, "p_P")
    _close(r["x_spring"], ac * want / k, 1e-9, "x_spring")


# --- mechanics and valves: solve_ivp ---------------------------------------------------------

VALVE = """
[sim]
t_end = 0.04
dt = 2e-6
save_every = 50
[node.S]
pressure = 1e7
[node.T]
pressure = 0.0
[node.A]
p0 = 5e6
[node.B]
p0 = 5e6
[network.V]
type = "servo-valve"
ports = { P = "S", T = "T", A = "A", B = "B" }
command = { sine = { amplitude = 0.8, frequency = 25.0 } }
[network.C]
type = "cylinder"
ports = { A = "A", B = "B", rod = "rod" }
[network.M]
type = "mass"
ports = { body = "rod" }
"""


# an edge that opens or a clip is a kink in time: RK4 is second order across it (1e-7)
@pytest.mark.parametrize("extra, tol", [
    ("", 1e-8),                                 # static spool, critical centre
    ("tau = 0.002\n", 1e-8),                    # first-order spool
    ("wn = 900.0\nzeta = 0.6\n", 1e-8),         # second-order spool
    ("lap = 1e-6\nu_max = 0.6\n", 1e-7),        # overlap and an input limit
    ("lap = -1e-6\nxv_max = 5e-6\n", 1e-7),     # underlap and a stroke limit
])
def test_servo_valve_cylinder_mass_against_scipy(extra, tol):
    sc = _net(VALVE.replace('[network.V]\n', '[network.V]\n' + extra))
    _against_reference(sc, tol)


def test_mass_force_table_friction_and_end_stop_against_scipy():
    text = VALVE.replace("amplitude = 0.8", "amplitude = 0.0") + (
        'force = { t = [0.0, 0.01, 0.01, 0.04], f = [0.0, 0.0, 4000.0, 4000.0] }\nfc = 40.0\nfs = 60.0\n'
        'v_eps = 1e-3\n')
    text = text.replace('[network.C]\ntype = "cylinder"\n', '[network.C]\ntype = "cylinder"\nx_max = 1e-4\n'
                        'stop_k = 1e8\nstop_b = 1e4\n')
    # the stop's force has a kink at contact (and where it lets go): RK4 loses its order across
    # it; measured 1.2e-6 at dt = 2e-6, 1.6e-7 at 5e-7
    r = _against_reference(_net(text).replace(**{"sim.dt": 5e-7, "sim.save_every": 200}), 3e-7)
    assert r.metrics["max_x_rod"] > 1e-4  # it reached the stop


def test_load_pressure_actuator_is_the_papers_plant():
    text = """
[sim]
t_end = 0.05
dt = 2e-6
save_every = 50
[node.S]
pressure = 12e6
[node.T]
pressure = 0.0
[network.act]
type = "load-pressure-actuator"
ports = { P = "S", T = "T", rod = "rod" }
command = { sine = { amplitude = 1.0, frequency = 10.0 } }
[network.M]
type = "mass"
ports = { body = "rod" }
"""
    _against_reference(_net(text), 1e-8)


# --- the network unlike every built-in -------------------------------------------------------

def test_pump_orifice_algebraic_line_valve_cylinder_friction_against_scipy():
    """A pump feeding through an orifice an algebraic node, a laminar line to a servo valve
    (sine command) and a two-chamber cylinder moving a mass with Stribeck friction."""
    sc = Scenario.builtin("pump-valve-cylinder").replace(**{"sim.t_end": 0.1, "sim.dt": 2e-6,
                                                            "sim.save_every": 50})
    assert ehpy.models.network.node_kinds(sc.resolved)["F"] == "algebraic"
    r = _against_reference(sc, 1e-8)
    assert np.ptp(r["x_rod"]) > 1e-4 and np.ptp(r["p_F"]) > 1e4


def test_signal_names_are_the_cores():
    for sc in (Scenario.builtin("pump-valve-cylinder"), _net(VALVE), _net(ALGEBRAIC)):
        info = _core.network_check(sc.core_args())
        assert sorted(info["signals"]) == sorted(sc.model_impl.signal_names(sc.resolved))
        # an algebraic node between an orifice and a line the core eliminates in closed form
        assert sorted([*info["algebraic"], *info["eliminated"]]) == sorted(
            n for n, k in ehpy.models.network.node_kinds(sc.resolved).items() if k == "algebraic")


# --- keys in every path ---------------------------------------------------------------------

def test_set_and_batch_overrides_move_the_network():
    sc = _net(ALGEBRAIC)
    areas = np.array([5e-7, 1e-6, 2e-6])
    b = ehpy.simulate_batch(sc, {"network.o.area": areas, "network.line.g": np.array([1e-12, 2e-12, 5e-13]),
                                 "fluid.rho": np.array([800.0, 840.0, 900.0])}, keep="trajectories")
    assert b.status.tolist() == [0, 0, 0]
    ps = 1e7
    for i, (a, g, rho) in enumerate(zip(areas, [1e-12, 2e-12, 5e-13], [800.0, 840.0, 900.0])):
        kq = 0.61 * a * math.sqrt(2 / rho)
        s = (-kq + math.sqrt(kq * kq + 4 * g * g * ps)) / (2 * g)
        _close(b["p_N"][i], np.full(b["p_N"].shape[1], ps - s * s), 1e-12, f"p_N[{i}]")
        assert b["final_p_N"][i] == pytest.approx(ps - s * s, rel=1e-12)
        one = ehpy.simulate(sc.replace(**{"network.o.area": a, "network.line.g": g, "fluid.rho": rho}))
        assert np.array_equal(one["p_N"], b["p_N"][i])


def test_batch_beta_reaches_nodes_and_refuses_bad_rows():
    sc = _net(SOURCE_LAMINAR)
    b = ehpy.simulate_batch(sc, {"fluid.beta_e": np.array([1e9, 2e9])}, keep="trajectories")
    for i, beta in enumerate((1e9, 2e9)):
        want = 1e-4 / 1e-11 * (1 - np.exp(-1e-11 * beta * b.t / 1e-4))
        _close(b["p_P"][i], want, 1e-9)
    b = ehpy.simulate_batch(sc, {"node.P.volume": np.array([1e-4, 0.0, -1.0]),
                                 "network.leak.g": np.array([1e-11, 1e-11, 1e-11])})
    assert b.status.tolist() == [0, 3, 3] and "must be > 0" in b.invalid[1] and 2 in b.invalid


def test_cli_set_changes_a_component(tmp_path, capsys):
    f = tmp_path / "n.toml"
    f.write_text('model = "network"\n' + SOURCE_LAMINAR)
    out = tmp_path / "r.npz"
    assert main(["simulate", str(f), "--set", "network.leak.g=2e-11", "--out", str(out),
                 "--plot", str(tmp_path / "r.png")]) == 0
    assert (tmp_path / "r.png").stat().st_size > 10_000
    r = np.load(out)
    want = 1e-4 / 2e-11 * (1 - np.exp(-2e-11 * BETA * r["t"] / 1e-4))
    _close(r["p_P"], want, 1e-9)


def test_pressure_range_flag_is_status_2():
    r = ehpy.simulate(_net(SOURCE_LAMINAR.replace("[sim]", "[sim]\np_max = 5e6")))
    assert r.status == 2 and r.metrics["max_p_P"] > 5e6


def test_a_study_of_a_network_runs(tmp_path):
    f = tmp_path / "n.toml"
    f.write_text('model = "network"\n' + ALGEBRAIC)
    st = ehpy.montecarlo({"scenario": str(f), "n": 8, "seed": 1, "set": {"network.line.g": 2e-12},
                          "vary": {"network.o.area": {"dist": "uniform", "low": 5e-7, "high": 2e-6}}},
                         progress=False)
    assert len(st.metrics) == 8 and (st.metrics["status"] == 0).all()
    # [set] and [vary] reached the run: the closed form of each sample
    for a, pn in zip(st.metrics["network.o.area"], st.metrics["final_p_N"]):
        kq, g = 0.61 * a * math.sqrt(2 / RHO), 2e-12
        s = (-kq + math.sqrt(kq * kq + 4 * g * g * 1e7)) / (2 * g)
        assert pn == pytest.approx(1e7 - s * s, rel=1e-12)
    assert "network" in st.summary


def test_fit_recovers_a_network_parameter():
    """Data from a network with a known orifice opening; the fit starts 30 % off and finds it."""
    sc = _net(ALGEBRAIC.replace("[node.N]", "[node.N]\nvolume = 1e-6").replace("t_end = 0.001", "t_end = 0.004"))
    truth = sc.replace(**{"network.o.area": 1.3e-6})
    r = ehpy.simulate(truth)
    res = ehpy.fit({"t": r.t, "p_N": r["p_N"]}, sc, ["network.o.area"])
    assert res.estimates["network.o.area"] == pytest.approx(1.3e-6, rel=1e-6)
    with pytest.raises(ehpy.ScenarioError, match="did you mean network.o.area"):
        ehpy.fit({"t": r.t, "p_N": r["p_N"]}, sc, ["network.o.aera"])


def test_sensitivity_of_a_network_study(tmp_path):
    """Sobol indices of the algebraic node's pressure over the orifice opening, the line's
    conductance and fluid.p_ref, which no law of this network reads (its index is 0)."""
    import pandas as pd
    from study_helpers import run
    f = tmp_path / "n.toml"
    f.write_text('model = "network"\n' + ALGEBRAIC)
    d = {"scenario": str(f), "n": 4, "seed": 2,
         "vary": {"network.o.area": {"dist": "uniform", "rel": 0.3}, "network.line.g": {"dist": "uniform", "rel": 0.3},
                  "fluid.p_ref": {"dist": "uniform", "low": 0.0, "high": 1e5}},
         "sensitivity": {"metrics": ["final_p_N"], "second_order": False},
         "output": {"envelope": 0, "plots": False}}
    res = run(d, tmp_path)
    assert len(res.metrics) == 4 * (3 + 2) and (res.metrics["status"] == 0).all()
    table = pd.read_parquet(res.out.dir / "sensitivity.parquet").set_index("key")
    # p_ref enters no law of this network: its total index is 0
    assert table.loc["fluid.p_ref", "ST"] == pytest.approx(0.0, abs=1e-12)
    assert set(table.index) == {"network.o.area", "network.line.g", "fluid.p_ref"}
