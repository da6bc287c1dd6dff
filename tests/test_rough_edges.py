"""The rough edges a new user hit (issue 16): one test per edge, each against behaviour written
down independently of the code under test (an explicit scenario file, the file system, the
unit table of docs/keys.md)."""

import os

import ehpy
import numpy as np
import pytest
from ehpy import cli
from ehpy.errors import ScenarioError

# the paper's loop, short
SHORT = {"sim.t_end": 0.2, "sim.t_skip": 0.1}
SHORT_TOML = "[sim]\nt_end = 0.2\nt_skip = 0.1\n"


def _explicit(plant_m, model_m):
    """The scenario every change path must give, written out: the true plant's mass and the
    controller's model mass set separately in one file."""
    return ehpy.Scenario.loads(SHORT_TOML + f"[plant]\nm = {plant_m}\n[controller.model]\nm = {model_m}\n")


def _paths(key, value):
    """rmse_e of the paper's loop with `key` = value set by each of the five change paths."""
    base = ehpy.Scenario.builtin("paper").replace(**SHORT)
    out = {"replace": ehpy.simulate(base.replace(**{key: value})).metrics["rmse_e"]}
    sc = cli._scenario("paper", [f"{k}={v}" for k, v in {**SHORT, key: value}.items()])
    out["--set"] = ehpy.simulate(sc).metrics["rmse_e"]
    out["batch"] = float(ehpy.simulate_batch(base, {key: np.array([value])})["rmse_e"][0])
    study = {"scenario": "paper", "n": 1, "controllers": ["backstepping-dob"], "output": {"envelope": 0}}
    st = ehpy.montecarlo({**study, "set": {**SHORT, key: value}}, progress=False)
    out["[set]"] = float(st.metrics["rmse_e"][0])
    st = ehpy.montecarlo({**study, "set": dict(SHORT), "vary": {key: {"dist": "choice", "values": [value]}}},
                         progress=False)
    out["[vary]"] = float(st.metrics["rmse_e"][0])
    return out


@pytest.mark.parametrize("key, plant_m, model_m", [
    ("plant.m", 30.0, 10.0),             # the true plant only
    ("controller.model.m", 10.0, 30.0),  # the controller's model only
    ("plant+model.m", 30.0, 30.0),       # both
])
def test_one_rule_for_every_change_path(key, plant_m, model_m):
    want = ehpy.simulate(_explicit(plant_m, model_m)).metrics["rmse_e"]
    other = ehpy.simulate(_explicit(plant_m, plant_m if model_m != plant_m else 10.0)).metrics["rmse_e"]
    assert abs(want - other) > 1e-3 * want  # the two intents give different runs
    got = _paths(key, 30.0)
    for path, v in got.items():
        assert v == pytest.approx(want, rel=1e-12), (path, got, want)


# ---------------------------------------------------------------------------------------------
# key discovery


def _err(fn):
    with pytest.raises(ScenarioError) as ei:
        fn()
    msg = str(ei.value)
    assert "\n" not in msg, msg
    return msg


def test_did_you_mean_on_an_unknown_key_in_every_path(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text("[plant]\nbeta_ee = 1.5e9\n")
    base = ehpy.Scenario.builtin("paper")
    msgs = {
        "file": _err(lambda: ehpy.Scenario.load(f)),
        "--set": _err(lambda: cli._scenario("paper", ["plant.beta_ee=1.5e9"])),
        "replace": _err(lambda: base.replace(**{"plant.beta_ee": 1.5e9})),
        "override": _err(lambda: ehpy.simulate_batch(base, {"plant.beta_ee": np.array([1.5e9])})),
        "[vary]": _err(lambda: ehpy.montecarlo({"scenario": "paper", "n": 2, "vary": {
            "plant.beta_ee": {"dist": "uniform", "rel": 0.1}}}, progress=False)),
        "[set]": _err(lambda: ehpy.montecarlo({"scenario": "paper", "n": 2, "set": {"plant.beta_ee": 1.5e9}},
                                              progress=False)),
    }
    for path, msg in msgs.items():
        assert "did you mean plant.beta_e?" in msg, (path, msg)
    # nothing close: no guess
    assert "did you mean" not in _err(lambda: base.replace(**{"plant.zzzzzz": 1.0}))


def test_a_missing_file_path_is_file_not_found(tmp_path, capsys):
    missing = tmp_path / "mine.tml"
    assert cli.main(["simulate", str(missing)]) == 2
    err = capsys.readouterr().err
    assert "no such file" in err and "built-in" not in err, err
    os.chdir(tmp_path)
    assert cli.main(["simulate", "mine.tml"]) == 2
    err = capsys.readouterr().err
    assert "mine.tml: no such file" in err and "built-in" not in err, err
    # a bare name that is neither says both
    assert cli.main(["simulate", "papr"]) == 2
    assert "no such file, and not a built-in scenario" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# studies


STUDY = {"scenario": "paper", "n": 3, "controllers": ["backstepping-dob"], "set": dict(SHORT),
         "vary": {"plant.m": {"dist": "uniform", "low": 8.0, "high": 12.0}}, "output": {"envelope": 0}}


def test_montecarlo_without_out_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp))
    import tempfile
    monkeypatch.setattr(tempfile, "tempdir", None)  # re-read TMPDIR
    st = ehpy.montecarlo({**STUDY, "output": {"envelope": 0, "keep": "trajectories"}}, progress=False)
    assert st.out is None and len(st.metrics) == 3 and st.summary.startswith("#")
    assert st.trajectories()["e"].shape[0] == 3
    assert list(tmp_path.rglob("*")) == [tmp]  # no ehpy-results, and the temporary folder is gone
    # the same rows as a study written to disk
    written = ehpy.montecarlo(STUDY, out=tmp_path / "out", progress=False)
    np.testing.assert_array_equal(written.metrics["rmse_e"], st.metrics["rmse_e"])


def test_rerunning_a_complete_study_says_it_is_complete(tmp_path, capsys):
    import json
    f = tmp_path / "s.json"
    f.write_text(json.dumps(STUDY))
    out = tmp_path / "out"
    ehpy.montecarlo(STUDY, out=out, progress=False)
    msg = _err(lambda: ehpy.montecarlo(STUDY, out=out, progress=False))
    assert "already holds this study, complete (3 runs" in msg and "nothing to run" in msg, msg
    st = ehpy.montecarlo(STUDY, out=out, progress=False, resume=True)
    assert st.runs_this_call == 0


@pytest.mark.parametrize("name", ["paper", "pump-fed", "hydcyl4", "hydrod"])
def test_scenarios_show_all_lists_every_key_with_its_unit(name, capsys, tmp_path):
    from ehpy import _toml as toml
    assert cli.main(["scenarios", "show", name, "--all"]) == 0
    text = capsys.readouterr().out
    lines = {}
    section = ""
    for ln in text.splitlines():
        if ln.startswith("["):
            section = ln.strip("[]").replace("cylinder", "cylinder[i]") + "."
        elif " = " in ln and not ln.startswith("#"):
            lines[section + ln.split(" = ", 1)[0]] = ln
    sc = ehpy.Scenario.builtin(name)
    # every resolved key but the controller's model (which defaults to the plant) is written out
    want = set()
    for top, v in sc.resolved.items():
        if isinstance(v, dict) and not set(v) <= {"t", "u", "y", "q", "a"}:
            for k, x in v.items():
                if not (isinstance(x, dict) and not set(x) <= {"t", "u", "y", "q", "a"}):
                    want.add(f"{top}.{k}")
        elif isinstance(v, list):
            want |= {f"{top}[i].{k}" for k in v[0]}
        else:
            want.add(top)
    for must in ("plant.u_max", "plant.valve_tau", "controller.kp", "controller.ki", "noise.position_std",
                 "flow_disturbance.amplitude", "reference.table") if sc.model != "circuit" else ("valve.c1",):
        assert must in want
    assert want <= set(lines), sorted(want - set(lines))
    # each with its unit where it has one
    assert "# [V] " in lines.get("plant.u_max", "# [V] ") and "# [s] " in lines["sim.dt"]
    if sc.model != "circuit":
        assert "# [Pa] " in lines["plant.beta_e"] and "# [V/m] " in lines["controller.kp"]
    # the file is a scenario, the same one
    f = tmp_path / "all.toml"
    f.write_text(text)
    assert ehpy.Scenario.load(f).resolved == sc.resolved
    assert toml.loads(text)  # plain TOML


# ---------------------------------------------------------------------------------------------
# tables with units


def test_result_to_pandas_has_every_signal_and_its_units():
    r = ehpy.simulate(ehpy.Scenario.builtin("paper").replace(**SHORT))
    df = r.to_pandas()
    assert df.index.name == "t"
    np.testing.assert_array_equal(df.index.to_numpy(), r.t)
    for k in r.signals:
        np.testing.assert_array_equal(df[k].to_numpy(), r[k])
    # units as docs/metrics.md lists them
    assert {k: df.attrs["units"][k] for k in ("t", "x1", "x2", "x3", "u", "d_hat", "qs")} == {
        "t": "s", "x1": "m", "x2": "m/s", "x3": "Pa", "u": "V", "d_hat": "N", "qs": "m³/s"}
    assert set(df.attrs["long_names"]) >= set(r.signals)
    assert df.attrs["metrics"] == r.metrics and df.attrs["status"] == 0
    c = ehpy.simulate(ehpy.Scenario.builtin("hydcyl4").replace(**{"sim.t_end": 0.01}))
    dc = c.to_pandas()
    np.testing.assert_array_equal(dc["x_3"].to_numpy(), c["x"][:, 2])
    assert dc.attrs["units"]["p3_2"] == "Pa" and "cylinder 2" in dc.attrs["long_names"]["p3_2"]


def test_batch_to_xarray_has_trajectories_units_and_long_names():
    sc = ehpy.Scenario.builtin("paper").replace(**SHORT)
    m = np.array([8.0, 12.0])
    b = ehpy.simulate_batch(sc, {"plant.m": m}, keep="trajectories")
    ds = b.to_xarray()
    assert ds.sizes["run"] == 2 and ds.sizes["t"] == len(b.t)
    np.testing.assert_array_equal(ds["e"].values, b.trajectories["e"])
    np.testing.assert_array_equal(ds["plant.m"].values, m)
    np.testing.assert_array_equal(ds["rmse_e"].values, b["rmse_e"])
    assert ds["e"].attrs == {"units": "m", "long_name": "tracking error x1 - yd"}
    assert ds["plant.m"].attrs["units"] == "kg" and ds["rmse_e"].attrs["units"] == "m"
    assert ds["t"].attrs["units"] == "s"
    # circuits: per-cylinder trajectories over a cylinder dimension
    c = ehpy.simulate_batch(ehpy.Scenario.builtin("hydcyl4").replace(**{"sim.t_end": 0.01}),
                            {"cylinder[1].k": np.array([4e4, 5e4])}, keep="trajectories").to_xarray()
    assert c["x"].dims == ("run", "t", "cylinder") and list(c["cylinder"].values) == [1, 2, 3, 4]
    assert c["cylinder[1].k"].attrs["units"] == "N/m" and c["p1"].attrs["units"] == "Pa"


def test_study_metrics_parquet_carries_units(tmp_path):
    import json

    import pyarrow.parquet as pq
    st = ehpy.montecarlo(STUDY, out=tmp_path / "out", progress=False)
    schema = pq.read_schema(st.out.metrics)
    assert schema.field("rmse_e").metadata[b"unit"] == b"m"
    assert schema.field("plant.m").metadata[b"unit"] == b"kg"
    meta = json.loads(schema.metadata[b"ehpy"])
    assert meta["units"]["max_abs_u"] == "V" and meta["long_names"]["plant.m"].startswith("moving mass")
    # the table itself is unchanged
    assert list(pq.read_table(st.out.metrics).to_pandas()["rmse_e"]) == list(st.metrics["rmse_e"])
