"""What a new user of networks ran into (the components a lab adds, a stopped run's metrics, the
builder's and fit's messages), each checked against a closed form or the one-line error it
should give."""

from __future__ import annotations

import math

import ehpy
import numpy as np
import pytest
from ehpy.components import COMPONENTS

RHO = 840.0
NEW = ("relief-valve", "check-valve", "accumulator", "motor", "inertia", "compensated-pump", "line")


def _orifice(cd: float, area: float, dp: float) -> float:
    return cd * area * math.sqrt(2.0 / RHO) * math.copysign(math.sqrt(abs(dp)), dp)


def _bisect(f, lo: float, hi: float) -> float:  # type: ignore[no-untyped-def]
    for _ in range(200):
        m = 0.5 * (lo + hi)
        lo, hi = (m, hi) if f(m) < 0 else (lo, m)
    return 0.5 * (lo + hi)


def _tank_supply(p_s: float = 1e7) -> ehpy.Network:
    return ehpy.Network().node("S", pressure=p_s).node("T", pressure=0.0)


# ---------------------------------------------------------------------------------------------
# the components the core has are usable from files and the builder


@pytest.mark.parametrize("typ", NEW)
def test_every_core_component_is_a_known_type(typ):
    assert typ in COMPONENTS
    # the key reference documents it (docs/keys.md has its block)
    from pathlib import Path
    keys_md = (Path(__file__).parents[1] / "docs" / "keys.md").read_text()
    assert f"network/{typ}" in keys_md


def test_relief_valve_holds_the_pressure_its_flow_needs():
    q = 1e-4
    net = ehpy.Network().node("T", pressure=0.0).node("P", volume=1e-4, p0=9e6)
    net.add("Q", "flow-source", a="T", b="P", q=q).add("R", "relief-valve", a="P", b="T", p_crack=1e7,
                                                        p_full=1.2e7, area_max=1e-5, cd=0.6)
    sc = net.scenario(sim={"t_end": 0.1, "dt": 1e-5})
    r = ehpy.simulate(sc)
    # cracks at 10 MPa, full at 12 MPa, 1e-5 m², cd 0.6
    want = _bisect(lambda p: _orifice(0.6, 1e-5 * (p - 1e7) / 2e6, p) - q, 1e7, 1.2e7)
    assert r.metrics["final_p_P"] == pytest.approx(want, rel=1e-9)
    assert r["q_R"][-1] == pytest.approx(q, rel=1e-9)
    # a relief's setting is a pressure the network holds: no status 2 for reaching it
    assert r.status == 0 and sc.get("sim.p_max") == pytest.approx(1.05 * 1.2e7)


def test_relief_band_must_open_upwards():
    net = _tank_supply().add("R", "relief-valve", a="S", b="T", p_crack=1e7, p_full=1e6)
    with pytest.raises(ehpy.ScenarioError, match=r"network\.R\.p_full = 1000000\.0: must be above p_crack"):
        net.scenario()


@pytest.mark.parametrize("dp", [-2e6, 3e5, 1e6])
def test_check_valve_opens_one_way(dp):
    g = 1e-12
    net = ehpy.Network().node("A", pressure=1e6 + dp).node("B", pressure=1e6)
    net.add("C", "check-valve", a="A", b="B", g_leak=g, p_crack=1e5, p_full=5e5, area_max=1e-5, cd=0.6)
    r = ehpy.simulate(net.scenario(sim={"t_end": 1e-3, "dt": 1e-4}))
    area = 1e-5 * min(max((dp - 1e5) / 4e5, 0.0), 1.0)  # 0.1 to 0.5 MPa
    assert r["q_C"][-1] == pytest.approx(_orifice(0.6, area, dp) + g * dp, rel=1e-12)


def test_motor_and_inertia_give_a_first_order_speed():
    d, ps, j, b, load = 1e-6, 1e7, 0.01, 0.05, -2.0
    net = _tank_supply(ps).add("M", "motor", A="S", B="T", shaft="sh", d=d)
    net.add("J", "inertia", shaft="sh", j=j, b=b, torque=load)
    r = ehpy.simulate(net.scenario(sim={"t_end": 1.0, "dt": 1e-4}))
    w_inf, tau = (d * ps + load) / b, j / b
    t = r.t
    np.testing.assert_allclose(r["omega_sh"], w_inf * (1 - np.exp(-t / tau)), rtol=0, atol=1e-9 * w_inf)
    np.testing.assert_allclose(r["theta_sh"], w_inf * (t - tau * (1 - np.exp(-t / tau))), rtol=0,
                               atol=1e-9 * w_inf)
    np.testing.assert_allclose(r["q_M"], d * r["omega_sh"], rtol=1e-12)
    assert r.metrics["max_abs_omega_sh"] == pytest.approx(r["omega_sh"].max())
    assert r.metrics["final_theta_sh"] == pytest.approx(r["theta_sh"][-1])


def test_a_shaft_without_inertia_is_told_to_join_one():
    net = _tank_supply().add("M", "motor", A="S", B="T", shaft="sh")
    with pytest.raises(ehpy.ScenarioError, match=r'join an inertia to it .*type = "inertia", ports = \{ shaft = "sh" \}'):
        net.scenario()
    net = _tank_supply().add("M", "motor", A="S", B="T", shaft="sh").add("m", "mass", body="sh")
    with pytest.raises(ehpy.ScenarioError, match=r"network\.m\.ports\.body = 'sh': joins a rotation node"):
        net.scenario()


def test_compensated_pump_settles_in_its_band():
    dmax, speed, p_set, band, g = 2e-6, 150.0, 2e7, 1e6, 1e-11
    net = ehpy.Network().node("T", pressure=0.0).node("P", volume=1e-4, p0=1.5e7)
    net.add("cp", "compensated-pump", in_="T", out="P", d_max=dmax, speed=speed, p_set=p_set, p_band=band)
    net.add("load", "laminar", a="P", b="T", g=g)
    r = ehpy.simulate(net.scenario(sim={"t_end": 0.5, "dt": 1e-5}))
    # d·speed = g·p with d = dmax·(p_set − p)/band
    k = dmax * speed / band
    p = p_set * k / (g + k)
    assert r.metrics["final_p_P"] == pytest.approx(p, rel=1e-9)
    assert r["d_cp"][-1] == pytest.approx(g * p / speed, rel=1e-9)
    assert r.status == 0  # p_set counts as a set pressure of the range


def test_accumulator_follows_its_polytropic_curve():
    v0, p_pre, n = 1e-3, 5e6, 1.4
    net = ehpy.Network().node("T", pressure=0.0).node("P", volume=1e-4, p0=6e6)
    net.add("Q", "flow-source", a="T", b="P", q=1e-3).add("acc", "accumulator", p="P", v0=v0, p_pre=p_pre, n=n)
    r = ehpy.simulate(net.scenario(sim={"t_end": 0.2, "dt": 1e-5, "save_every": 100}))
    np.testing.assert_allclose(r["vf_acc"], v0 * (1 - (p_pre / r["p_P"]) ** (1 / n)), rtol=1e-12)
    # the fluid stored: the node's compression plus the accumulator's take, Q·t (βe default)
    beta = 1.8e9
    stored = 1e-4 * (r["p_P"] - 6e6) / beta + r["vf_acc"] - r["vf_acc"][0]
    # the accumulator's fluid is compressed too: (vf/βe)·dp, integrated along the run
    stored += np.concatenate([[0.0], np.cumsum(0.5 * (r["vf_acc"][1:] + r["vf_acc"][:-1]) * np.diff(r["p_P"]))]) / beta
    np.testing.assert_allclose(stored, 1e-3 * r.t, rtol=1e-4, atol=1e-9)


def test_accumulator_on_a_node_without_volume_says_so():
    net = ehpy.Network().node("T", pressure=0.0).node("P", p0=6e6)
    net.add("Q", "flow-source", a="T", b="P", q=1e-3).add("acc", "accumulator", p="P")
    with pytest.raises(ehpy.ScenarioError, match=r"node\.P\.volume = 0\.0: an accumulator \(acc\) empties below "
                       r"its precharge, so node P needs a volume > 0 of its own"):
        net.scenario()


def test_line_passes_the_laminar_flow_between_fixed_pressures():
    r_line, dp = 1e11, 2e6
    net = ehpy.Network().node("S", pressure=dp).node("T", pressure=0.0)
    net.add("W", "line", a="S", b="T", r=r_line, segments=3)
    r = ehpy.simulate(net.scenario(sim={"t_end": 0.05, "dt": 1e-6, "save_every": 100}))
    assert r.status == 0
    assert r["q_W"][-1] == pytest.approx(dp / r_line, rel=1e-9)


@pytest.mark.parametrize("seg", [0, 2.5, 1001])
def test_line_segments_are_an_integer_in_range(seg):
    net = _tank_supply().add("W", "line", a="S", b="T", segments=seg)
    with pytest.raises(ehpy.ScenarioError, match=r"network\.W\.segments = .*: must be an integer (>= 1|from 1 to 1000)"):
        net.scenario()


def test_new_components_from_a_toml_file_and_its_keys(tmp_path):
    text = '''
model = "network"
[sim]
t_end = 0.05
dt = 1e-5
[node.T]
pressure = 0.0
[node.P]
volume = 1e-4
p0 = 9e6
[network.Q]
type = "flow-source"
ports = { a = "T", b = "P" }
q = 1e-4
[network.R]
type = "relief-valve"
ports = { a = "P", b = "T" }
p_crack = 1e7
p_full = 1.2e7
'''
    sc = ehpy.Scenario.loads(text, "relief.toml")
    assert sc.get("network.R.p_crack") == 1e7
    b = ehpy.simulate_batch(sc, {"network.R.area_max": np.array([5e-6, 1e-5, 2e-5])})
    assert list(b.metrics["status"]) == [0, 0, 0]
    p = b.metrics["final_p_P"]
    assert p[0] > p[1] > p[2]  # a larger poppet passes the flow at a lower pressure
    with pytest.raises(ehpy.ScenarioError, match=r"network\.R\.p_crak = .*did you mean p_crack\?"):
        sc.replace(**{"network.R.p_crak": 1e6})


# ---------------------------------------------------------------------------------------------
# a run that stopped: its final values are its last samples that are numbers


def test_final_metrics_of_a_stopped_run_are_its_last_numbers():
    sc = ehpy.Scenario.builtin("pump-valve-cylinder").replace(
        **{"sim.dt": 1e-3, "sim.method": "euler", "sim.save_every": 1})
    r = ehpy.simulate(sc)
    assert r.status == 1
    # the tank is fixed at 0: its final pressure is 0, not NaN
    assert r.metrics["final_p_T"] == 0.0
    keep = (r.t <= r.metrics["t_stop"]) & np.isfinite(r["x_rod"])
    assert np.isfinite(r.metrics["final_x_rod"]) and r.metrics["final_x_rod"] == r["x_rod"][keep][-1]
    b = ehpy.simulate_batch(sc, {"network.load.m": np.array([10.0, 10.0])})
    assert list(b.metrics["final_p_T"]) == [0.0, 0.0]


# ---------------------------------------------------------------------------------------------
# messages


def test_builder_names_a_misspelt_port_as_a_port():
    net = _tank_supply()
    with pytest.raises(ehpy.ScenarioError, match=r"network\.o\.bb = 'T': not a port or parameter of an orifice; "
                       r"did you mean b\? ports: a, b; parameters: cd, area, p_lam"):
        net.add("o", "orifice", a="S", bb="T")


def test_fit_names_the_unknown_key_as_given():
    sc = ehpy.Scenario.builtin("pump-valve-cylinder")
    from ehpy.analysis.fit import _check_network_keys
    with pytest.raises(ehpy.ScenarioError) as e:
        _check_network_keys(sc, ["network.filtr.area"])
    assert "'network.filtr.area'" in str(e.value) and "'unknown'" not in str(e.value)
    assert "did you mean network.filter.area?" in str(e.value)


def test_cli_docs_list_every_built_in_scenario():
    from pathlib import Path

    from ehpy.scenario import builtin_names
    text = (Path(__file__).parents[1] / "docs" / "cli.md").read_text()
    head = text.split("## `ehpy reproduce`")[0]
    for name in builtin_names():
        assert f"`{name}`" in head, name


@pytest.mark.parametrize("table", [
    '[worst_case]\nmetric = "max_x_rd"\nbudget = 32\n',
    '[reliability]\nevent = { metric = "max_x_rodd", above = 1e-4 }\nmethod = "mc"\n',
])
def test_a_misspelt_study_metric_gets_the_closest(tmp_path, capsys, table):
    from ehpy import cli
    study = tmp_path / "s.toml"
    study.write_text('scenario = "pump-valve-cylinder"\nn = 8\n[vary]\n'
                     '"network.load.m" = { dist = "uniform", rel = 0.1 }\n' + table)
    command = "worst-case" if "worst_case" in table else "montecarlo"
    assert cli.main([command, str(study), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert "no such metric; did you mean max_x_rod? metrics:" in err and "\n" not in err
    assert not (tmp_path / "out").exists()


def test_stability_of_a_network_does_not_call_an_unestimated_step_ok():
    from ehpy.guidance import guidance_lines
    # a step at which the run diverges (status 1): the guidance has no estimate, so no verdict
    sc = ehpy.Scenario.builtin("pump-valve-cylinder").replace(**{"sim.dt": 1e-3, "sim.method": "euler"})
    lines = guidance_lines(sc)
    assert lines[0].endswith(": NOT ESTIMATED"), lines
    assert not any(line.rstrip().endswith(("OK", "modes (fastest first):")) for line in lines)
    assert "ehpy convergence" in "\n".join(lines)


def test_a_network_batch_and_study_do_not_claim_runs_within_a_step_limit(tmp_path):
    sc = ehpy.Scenario.builtin("pump-valve-cylinder").replace(**{"sim.t_end": 0.01})
    b = ehpy.simulate_batch(sc, {"network.load.m": np.array([8.0, 12.0])})
    assert np.isnan(b.metrics["dt_over_limit"]).all()  # not assessed, rather than 0 (within)
    from ehpy import cli
    study = tmp_path / "s.toml"
    study.write_text('scenario = "pump-valve-cylinder"\nn = 4\n[set]\n"sim.t_end" = 0.01\n[vary]\n'
                     '"network.load.m" = { dist = "uniform", rel = 0.1 }\n')
    assert cli.main(["montecarlo", str(study), "--out", str(tmp_path / "out")]) == 0
    summary = (tmp_path / "out" / "summary.md").read_text()
    assert "- step size: not assessed" in summary and "within its own stability limit" not in summary


def test_a_type_changed_by_set_names_every_parameter_the_new_type_lacks():
    sc = ehpy.Scenario.builtin("pump-valve-cylinder")
    with pytest.raises(ehpy.ScenarioError, match=r"network\.filter\.type = 'laminar': a laminar has no parameter "
                       r"cd, area of the orifice it replaces; change the type in the file \(parameters of a "
                       r"laminar: g\)"):
        sc.replace(**{"network.filter.type": "laminar"})
    # a type that takes the same parameters is a change like any other
    assert sc.replace(**{"network.line.g": 2e-10}).get("network.line.g") == 2e-10


@pytest.mark.filterwarnings("ignore::ehpy.models.network.NetworkWarning")
@pytest.mark.parametrize("sim", [{}, {"p_max": 1.5e7}])
def test_a_batch_run_gets_the_pressure_range_it_would_have_alone(sim):
    # a closed volume holds its initial pressure: 1.05 × p0 is its default range, row by row
    net = ehpy.Network().node("T", pressure=0.0).node("P", volume=1e-4, p0=1e7)
    net.add("leak", "laminar", a="P", b="T", g=1e-15)
    sc = net.scenario(sim={"t_end": 0.01, **sim})
    p0 = np.array([1e7, 2e7, 1e7, 3e7])
    b = ehpy.simulate_batch(sc, {"node.P.p0": p0})
    alone = [ehpy.simulate(sc.replace(**{"node.P.p0": float(v)})).status for v in p0]
    assert list(b.metrics["status"]) == alone
    assert alone == ([0, 0, 0, 0] if not sim else [0, 2, 0, 2])
    np.testing.assert_array_equal(b.metrics["max_p_P"], p0)
    # a relief's setting moves the range too
    net = ehpy.Network().node("T", pressure=0.0).node("P", volume=1e-4, p0=1e6)
    net.add("Q", "flow-source", a="T", b="P", q=1e-4).add("R", "relief-valve", a="P", b="T", p_crack=5e6,
                                                            p_full=6e6)
    sc = net.scenario(sim={"t_end": 0.2, "dt": 1e-5})
    full = np.array([6e6, 1.2e7])
    b = ehpy.simulate_batch(sc, {"network.R.p_crack": full - 1e6, "network.R.p_full": full})
    alone = [ehpy.simulate(sc.replace(**{"network.R.p_crack": float(v - 1e6), "network.R.p_full": float(v)})).status
             for v in full]
    assert list(b.metrics["status"]) == alone == [0, 0]


def test_worst_case_of_a_network_defaults_to_its_headline_not_a_tank(tmp_path):
    from ehpy.study.spec import load_study
    from ehpy.study.worst_case import parse
    study = tmp_path / "s.toml"
    study.write_text('scenario = "pump-valve-cylinder"\nn = 8\n[vary]\n'
                     '"network.load.m" = { dist = "uniform", rel = 0.1 }\n[worst_case]\nbudget = 32\n')
    ws = parse(load_study(str(study)))
    assert ws.metric == "max_x_rod"  # it was max_p_T, the tank's constant 0 Pa


def test_a_saved_network_keeps_following_its_pressures():
    sc = ehpy.Scenario.builtin("pump-valve-cylinder")
    text = sc.to_toml()
    again = ehpy.Scenario.loads(text, "saved.toml")
    assert again.resolved == sc.resolved
    # the derived range is not frozen into the file: a higher supply moves it
    edited = ehpy.Scenario.loads(text.replace("p0 = 10000000.0", "p0 = 20000000.0"), "edited.toml")
    assert edited.get("sim.p_max") == pytest.approx(1.05 * 2e7)
    # a range the file gives stays
    given = ehpy.Scenario.loads(ehpy.Scenario.loads(text.replace("[sim]\n", "[sim]\np_max = 3e7\n")).to_toml())
    assert given.get("sim.p_max") == 3e7
