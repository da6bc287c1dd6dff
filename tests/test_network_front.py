"""Network scenarios, the front: validation (one-line errors with suggestions), the builder, keys,
the key reference and the picture. No run here (tests/test_network.py runs networks)."""

from __future__ import annotations

import math
import warnings

import ehpy
import pytest
from ehpy import Scenario, ScenarioError
from ehpy.cli import main
from ehpy.models.network import NetworkWarning, compile_plan, node_kinds

BASE = """
model = "network"
[sim]
t_end = 0.01
dt = 1e-5
[node.T]
pressure = 0.0
[node.S]
pressure = 1e7
[node.P]
volume = 1e-5
[node.A]
[node.B]
[network.feed]
type = "orifice"
ports = { a = "S", b = "P" }
area = 1e-6
[network.V]
type = "servo-valve"
ports = { P = "P", T = "T", A = "A", B = "B" }
command = { sine = { amplitude = 0.5, frequency = 5.0 } }
[network.C]
type = "cylinder"
ports = { A = "A", B = "B", rod = "rod" }
[network.load]
type = "mass"
ports = { body = "rod" }
"""


def _sc(text: str = BASE, source: str = "net.toml") -> Scenario:
    return Scenario.loads(text, source)


def _err(text: str) -> str:
    with pytest.raises(ScenarioError) as e:
        _sc(text)
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def test_a_network_resolves_with_defaults_and_kinds():
    sc = _sc()
    assert sc.model == "network"
    assert node_kinds(sc.resolved) == {"T": "fixed", "S": "fixed", "P": "volume", "A": "volume", "B": "volume"}
    # defaults: the paper's values; the pressure range from the highest fixed pressure
    assert sc.get("network.C.aa") == 4.812e-4 and sc.get("network.load.m") == 10.0
    assert sc.get("sim.p_max") == pytest.approx(1.05e7) and sc.get("sim.p_min") == pytest.approx(-0.05e7)
    assert sc.get("network.V.command") == {"sine": {"amplitude": 0.5, "frequency": 5.0, "offset": 0.0}}
    plan = compile_plan(sc.resolved)
    assert [n["kind"] for n in plan["nodes"]] == ["fixed", "fixed", "volume", "volume", "volume"]
    assert plan["mech"] == [{"name": "rod", "kind": "translation"}]
    c = {x["name"]: x for x in plan["components"]}
    assert c["V"]["ports"] == {"P": 2, "T": 0, "A": 3, "B": 4} and c["C"]["ports"] == {"A": 3, "B": 4, "rod": 0}
    assert c["V"]["sig"]["command"] == {"kind": "sine", "amplitude": 0.5, "frequency": 5.0, "offset": 0.0}
    assert c["feed"]["sig"]["area"] == {"kind": "const", "value": 1e-6}
    assert plan["nodes"][2]["beta_e"] == sc.get("fluid.beta_e")
    # the written scenario reads back to itself
    assert Scenario.loads(sc.to_toml()).resolved == sc.resolved


def test_algebraic_node_has_no_compliance():
    text = BASE.replace("[node.P]\nvolume = 1e-5", "[node.P]")
    assert node_kinds(_sc(text).resolved)["P"] == "algebraic"


@pytest.mark.parametrize("edit, want", [
    (('type = "orifice"', 'type = "orifise"'), ('network.feed.type = \'orifise\': unknown component type; did you '
                                                'mean orifice?')),
    (("area = 1e-6", "aera = 1e-6"), "network.feed.aera = 1e-06: not a parameter of an orifice; did you mean area?"),
    (('ports = { a = "S", b = "P" }', 'ports = { a = "S", bb = "P" }'),
     "network.feed.ports.bb = 'P': not a port of an orifice; did you mean b?"),
    (('ports = { a = "S", b = "P" }', 'ports = { a = "S" }'), "port b left unjoined; an orifice joins a, b"),
    (('ports = { a = "S", b = "P" }', 'ports = { a = "S", b = "PP" }'),
     "network.feed.ports.b = 'PP': no such node; did you mean P?"),
    (("area = 1e-6", "area = -1e-6"), "network.feed.area = -1e-06: must be a number >= 0"),
    (('[network.load]\ntype = "mass"\nports = { body = "rod" }', ('[network.load]\ntype = "mass"\n'
      'ports = { body = "rdo" }')), "mechanical node rod has no body"),
    (('ports = { a = "S", b = "P" }', 'ports = { a = "S", b = "rod" }'),
     "network.feed.ports.b = 'rod': no such node"),
    (('ports = { A = "A", B = "B", rod = "rod" }', 'ports = { A = "A", B = "B", rod = "P" }'),
     "is a hydraulic node; port rod of a cylinder joins a mechanical (translation) node"),
    (("[node.S]\npressure = 1e7", "[node.S]\npressure = 1e7\nvolume = 1e-5"),
     "node.S.volume = 1e-05: a node with a fixed pressure takes no volume, p0 or beta_e"),
    (("[node.P]\nvolume = 1e-5", "[node.P]\nvolum = 1e-5"), "node.P.volum = 1e-05: unknown key; did you mean volume?"),
    (("[sim]", "[simm]"), "simm = "),
    (("[network.C]\n", '[network.C]\nwn = 1.0\n'), "not a parameter of a cylinder"),
    (("[network.V]\n", '[network.V]\ntau = 0.001\nwn = 600.0\n'), "network.V.wn = 600.0: a spool is first order"),
    (("[network.C]\n", '[network.C]\nx_min = 0.1\nx_max = -0.1\n'), "network.C.x_max = -0.1: must be above x_min"),
    (("[network.C]\n", '[network.C]\nx_min = -1.0\n'), "network.C.x_min = -1.0: empties chamber A there"),
    (("area = 1e-6", "area = { t = [0.0, 0.000015], a = [0.0, 1e-6] }"), "breakpoint not on the time grid"),
    (("area = 1e-6", "area = { sine = { amplitude = 2e-6, frequency = 5.0, offset = 1e-6 } }"),
     "network.feed.area.sine = "),
    (("area = 1e-6", "area = { t = [0.0, 0.01], a = [0.0, 1e-6], b = [0.0, 1.0] }"), "must be a number, a table"),
    (("[sim]", '[sim]\nmethod = "implicit"'), 'sim.method = \'implicit\': must be one of "euler", "rk4"'),
])
def test_one_line_errors(edit, want):
    old, new = edit
    assert old in BASE
    msg = _err(BASE.replace(old, new, 1))
    assert msg.startswith("net.toml: ") and want in msg, msg


def test_an_algebraic_node_fed_by_sources_only_is_refused():
    text = """model = "network"
[node.T]
pressure = 0.0
[node.N]
[network.pump]
type = "pump"
ports = { in = "T", out = "N" }
[network.src]
type = "flow-source"
ports = { a = "N", b = "T" }
"""
    msg = _err(text)
    assert "node.N = {'volume': 0.0, 'p0': 0.0}: no volume, and only flow sources join it" in msg
    # a pump with leakage determines it
    _sc(text.replace('ports = { in = "T", out = "N" }', 'ports = { in = "T", out = "N" }\nc_leak = 1e-11'))


def test_two_bodies_on_one_node_are_refused():
    msg = _err(BASE + '[network.extra]\ntype = "mass"\nports = { body = "rod" }\n')
    assert "mechanical node rod already has its body (load)" in msg


def test_a_node_with_one_connection_warns_once():
    text = BASE + "[node.dead]\nvolume = 1e-6\n[network.leak]\ntype = \"laminar\"\nports = { a = \"P\", b = \"dead\" }\n"
    with pytest.warns(NetworkWarning, match="node dead is joined by only one connection"):
        sc = _sc(text, "dead.toml")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("default")
        sc.replace(**{"network.leak.g": 1e-12})
        sc.replace(**{"network.leak.g": 2e-12})
    assert sum(issubclass(x.category, NetworkWarning) for x in w) <= 1
    # a fixed node (a tank) joined once is normal
    with warnings.catch_warnings():
        warnings.simplefilter("error", NetworkWarning)
        _sc()


def test_keys_set_and_replace():
    sc = _sc()
    s2 = sc.replace(**{"network.feed.cd": 0.7, "node.P.volume": 2e-5, "fluid.rho": 850.0, "node.P.beta_e": 1e9,
                       "network.V.command": 0.25})
    assert (s2.get("network.feed.cd"), s2.get("node.P.volume"), s2.get("fluid.rho")) == (0.7, 2e-5, 850.0)
    assert compile_plan(s2.resolved)["nodes"][2]["beta_e"] == 1e9
    assert s2.get("network.V.command") == 0.25
    # a node without its own beta_e follows fluid.beta_e
    s3 = sc.replace(**{"fluid.beta_e": 1e9})
    assert all(n["beta_e"] == 1e9 for n in compile_plan(s3.resolved)["nodes"])
    for key, want in (("network.feeed.cd", "no such component; did you mean feed?"),
                      ("node.PP.volume", "no such node; did you mean P?"),
                      ("network.feed.cdd", "not a parameter of an orifice; did you mean cd?"),
                      ("fluid.rhoo", "did you mean fluid.rho?")):
        with pytest.raises(ScenarioError, match=want.replace("?", r"\?")):
            sc.replace(**{key: 1.0})


def test_batch_keys_and_nominal():
    sc = _sc()
    m = sc.model_impl
    keys = m.batch_keys(sc.resolved)
    assert {"network.feed.cd", "network.feed.area", "node.P.volume", "fluid.beta_e",
            "network.load.force"} <= set(keys)
    assert "network.V.command" not in keys  # a sine is no number
    assert m.nominal(sc.resolved, "node.P.beta_e") == 1.8e9
    assert m.key_spec(sc.resolved, "network.feed.area").ge == 0
    with pytest.raises(ScenarioError, match="did you mean network.feed.cd"):
        ehpy.simulate_batch(sc, {"network.feed.cdd": [0.6]})


def test_builder_equals_the_toml():
    net = ehpy.Network(source="net.toml")
    net.node("T", pressure=0.0).node("S", pressure=1e7).node("P", volume=1e-5).node("A").node("B")
    net.add("feed", "orifice", a="S", b="P", area=1e-6)
    net.add("V", "servo-valve", P="P", T="T", A="A", B="B",
            command={"sine": {"amplitude": 0.5, "frequency": 5.0}})
    net.add("C", "cylinder", A="A", B="B", rod="rod")
    net.add("load", "mass", body="rod")
    sc = net.scenario(sim={"t_end": 0.01, "dt": 1e-5})
    ref = _sc()
    assert sc.resolved == ref.resolved and sc.to_toml() == ref.to_toml()
    assert compile_plan(sc.resolved) == compile_plan(ref.resolved)
    # a port that is a Python keyword, and the same errors as the file
    pump = ehpy.Network().node("T", pressure=0.0).node("P", volume=1e-5)
    pump.add("pump", "pump", in_="T", out="P").add("out", "laminar", a="P", b="T")
    assert pump.scenario().get("network.pump.ports") == {"in": "T", "out": "P"}
    with pytest.raises(ScenarioError, match="did you mean orifice"):
        ehpy.Network().add("o", "orifise")
    with pytest.raises(ScenarioError, match="port b left unjoined"):
        ehpy.Network().node("T", pressure=0.0).add("o", "orifice", a="T").scenario()


def test_cli_errors_exit_2_with_one_line(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text(BASE.replace('type = "orifice"', 'type = "orifise"'))
    for argv in (["simulate", str(f)], ["network", "draw", str(f), "--out", str(tmp_path / "n.png")]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "did you mean orifice?" in err[0], err
    good = tmp_path / "good.toml"
    good.write_text(BASE)
    assert main(["simulate", str(good), "--set", "network.feed.cdd=0.7"]) == 2
    assert "did you mean cd?" in capsys.readouterr().err
    assert main(["network", "draw", "paper", "--out", str(tmp_path / "n.png")]) == 2
    assert 'model = "network"' in capsys.readouterr().err
    assert not (tmp_path / "n.png").exists()


def test_draw_writes_a_picture(tmp_path, capsys):
    good = tmp_path / "good.toml"
    good.write_text(BASE)
    out = tmp_path / "net.png"
    for _ in range(2):  # an existing picture is replaced
        assert main(["network", "draw", str(good), "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["network", "draw", str(good), "--out", str(tmp_path / "net.txt")]) == 2


def test_key_reference_lists_every_component_parameter(capsys):
    from ehpy.components import COMPONENTS
    from ehpy.keyref import drift, rows
    from ehpy.units import DOC, doc_entry, quantity
    assert drift() == []
    for typ, comp in COMPONENTS.items():
        listed = {r[0] for r in rows(f"network/{typ}")}
        assert listed == {"network.NAME.ports", *(f"network.NAME.{k}" for k in comp.params)}, typ
    sc = _sc()
    assert doc_entry("network.C.aa", "network", sc.resolved) == ("m²", "cap-side piston area")
    assert doc_entry("node.P.volume", "network", sc.resolved)[0] == "m³"
    assert quantity("p_P") == ("Pa", "pressure at node P")
    assert quantity("max_abs_v_rod")[0] == "m/s" and quantity("q_V_A")[0] == "m³/s"
    assert "network" in DOC
    f = __import__("pathlib").Path(ehpy.__file__).parent / "scenarios"
    assert f.is_dir()


def test_show_all_prints_units_of_network_keys(tmp_path, capsys):
    good = tmp_path / "good.toml"
    good.write_text(BASE)
    assert main(["scenarios", "show", str(good), "--all"]) == 0
    out = capsys.readouterr().out
    assert "aa = 0.0004812  # [m²] cap-side piston area" in out
    assert "volume = 1e-05  # [m³]" in out
    assert Scenario.loads(out).resolved == _sc().resolved


def test_pressure_range_default_without_pressures():
    text = BASE.replace("pressure = 1e7", "pressure = 0.0")
    sc = _sc(text)
    assert sc.get("sim.p_max") == math.inf and sc.get("sim.p_min") == -math.inf


def test_run_figure_and_files_of_a_network_result(tmp_path):
    """A network Result (here built from the SciPy reference's arrays) draws and saves as any other."""
    from ehpy.models.network import NETWORK
    from reference_network import Reference
    sc = _sc(BASE.replace("t_end = 0.01", "t_end = 0.002"))
    t, sig = Reference(sc.resolved).run()
    names = NETWORK.signal_names(sc.resolved)
    r = ehpy.Result(t, {k: sig[k] for k in names}, {"status": 0.0}, 0, sc.to_toml(), "network", NETWORK.statuses)
    NETWORK.plot(r, tmp_path / "run.png", title="run")
    assert (tmp_path / "run.png").stat().st_size > 10_000
    r.save(tmp_path / "run.csv")
    head = (tmp_path / "run.csv").read_text().splitlines()[0].split(",")
    assert head == ["t", *names]
    ds = r.to_xarray()
    assert ds["p_A"].attrs["units"] == "Pa" and ds["q_V_A"].attrs["long_name"] == "flow of V at port A"


def test_tune_refuses_a_network_in_one_line(tmp_path):
    f = tmp_path / "n.toml"
    f.write_text(BASE)
    with pytest.raises(ScenarioError, match="a network has no controller to tune"):
        ehpy.tune({"scenario": str(f), "n": 4, "tune": {"keys": {"controller.k1": [1.0, 2.0]}}}, out=tmp_path / "t")
    assert not (tmp_path / "t").exists()
