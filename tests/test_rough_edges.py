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


def test_a_missing_file_path_is_file_not_found(tmp_path, capsys, monkeypatch):
    missing = tmp_path / "mine.tml"
    assert cli.main(["simulate", str(missing)]) == 2
    err = capsys.readouterr().err
    assert "no such file" in err and "built-in" not in err, err
    monkeypatch.chdir(tmp_path)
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


# ---------------------------------------------------------------------------------------------
# output formats


def test_simulate_writes_mat_for_matlab_and_plots_to_svg_and_pdf(tmp_path, capsys):
    from scipy.io import loadmat
    mat, svg, pdf = tmp_path / "run.mat", tmp_path / "run.svg", tmp_path / "run.pdf"
    args = ["simulate", "paper", "--set", "sim.t_end=0.2", "--set", "sim.t_skip=0.1"]
    assert cli.main([*args, "--out", str(mat), "--plot", str(svg)]) == 0
    assert cli.main([*args, "--plot", str(pdf)]) == 0
    r = ehpy.simulate(ehpy.Scenario.builtin("paper").replace(**SHORT))
    m = loadmat(mat)
    np.testing.assert_array_equal(m["t"][:, 0], r.t)
    assert m["x1"].shape == (len(r.t), 1)  # column vectors
    for k in r.signals:
        np.testing.assert_array_equal(m[k][:, 0], r[k])
    assert float(m["metrics"]["rmse_e"][0, 0][0, 0]) == r.metrics["rmse_e"]
    assert int(m["status"][0, 0]) == 0 and "[plant]" in str(m["scenario"][0])
    assert b"<svg" in svg.read_bytes()[:2000]
    assert pdf.read_bytes()[:5] == b"%PDF-"
    capsys.readouterr()
    assert cli.main([*args, "--plot", str(tmp_path / "run.gif")]) == 2
    assert ".png or .svg or .pdf" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# figures: the figure objects are caught where they are saved


@pytest.fixture(scope="module")
def report_figures():
    """The report's servo figures drawn from short runs of the reproduce set."""
    import matplotlib
    matplotlib.use("Agg")
    from ehpy.plots import paper
    runs = {
        "paper_dob": ("paper", {}), "paper_bs": ("paper", {"controller.kind": "backstepping"}),
        "paper_pid": ("paper", {"controller.kind": "pid"}),
        "paper_dob_measured_v": ("paper", {"controller.velocity": "measured"}),
        "pump_dob12": ("pump-fed", {}), "pump_dob1": ("pump-fed", {"controller.l3": 0.0}),
        "pump_bs": ("pump-fed", {"controller.kind": "backstepping"}),
        "pump_dob12_measured_ps": ("pump-fed", {"controller.supply": "measured"}),
    }
    R = {k: ehpy.simulate(ehpy.Scenario.builtin(s).replace(**SHORT, **c)) for k, (s, c) in runs.items()}
    figs = {}
    mp = pytest.MonkeyPatch()
    mp.setattr(paper, "fig5_hydcyl", lambda r, path: None)
    mp.setattr(paper, "fig6_hydcyl4", lambda r, path: None)
    mp.setattr(paper, "save", lambda fig, path: figs.__setitem__(os.path.basename(path), fig))
    try:
        paper.paper_figures(__import__("pathlib").Path("."), {**R, "hydcyl": None, "hydcyl4": None}, 0.5, 0.1)
    finally:
        mp.undo()
    yield figs
    import matplotlib.pyplot as plt
    for f in figs.values():
        plt.close(f)


def _labels(ax):
    leg = ax.get_legend()
    return [] if leg is None else [t.get_text() for t in leg.get_texts()]


def test_tracking_figure_log_panel_has_a_legend_and_pid_on_top(report_figures):
    ax = report_figures["tracking.png"].axes
    assert "PID" in [ln.get_label() for ln in ax[0].get_lines()]
    assert "PID" in _labels(ax[0])
    assert ax[2].get_yscale() == "log"
    assert {"with DOB", "without DOB", "PID"} <= set(_labels(ax[2]))


def test_lyapunov_legend_does_not_cover_the_data(report_figures):
    fig = report_figures["lyapunov.png"]
    fig.canvas.draw()
    ax = fig.axes[0]
    leg = ax.get_legend().get_window_extent()
    box = ax.get_window_extent()
    assert not leg.overlaps(box), (leg, box)


def test_pump_fed_figure_names_the_controller_of_every_panel(report_figures):
    for ax in report_figures["pump_fed.png"].axes:
        leg = ax.get_legend()
        assert leg is not None
        text = " ".join([leg.get_title().get_text(), *_labels(ax)])
        assert "backstepping" in text, text


def test_simulate_plot_has_a_readable_title_and_a_log_error_panel(monkeypatch, tmp_path):
    from ehpy.plots import servo
    got = []
    monkeypatch.setattr(servo, "save", lambda fig, path: got.append(fig))
    sc = ehpy.Scenario.builtin("paper").replace(**SHORT)
    r = ehpy.simulate(sc)
    sc.model_impl.plot(r, tmp_path / "x.png", title=sc.source)
    fig = got[0]
    title = fig._suptitle.get_text()
    assert "builtin:" not in title and "paper" in title and "backstepping with DOB 1" in title, title
    logs = [a for a in fig.axes if a.get_yscale() == "log"]
    assert len(logs) == 1
    # the steady error sets the scale, not the dips at the zero crossings
    steady = np.median(np.abs(r["e"][r.t >= 0.1]))
    assert logs[0].get_ylim()[0] == pytest.approx(1e-2 * steady)
    assert any("metrics from t = 0.1 s" in t for t in _labels(logs[0]))


def test_study_scatter_axes_carry_units(tmp_path, monkeypatch):
    from ehpy.plots import study as sp
    got = []
    monkeypatch.setattr(sp, "_save", lambda fig, path: got.append(fig) or path)
    d = {**STUDY, "vary": {"plant.beta_e": {"dist": "uniform", "rel": 0.2}, "controller.k1": {
        "dist": "uniform", "low": 300.0, "high": 400.0}}, "output": {"envelope": 0, "plots": True}}
    ehpy.montecarlo(d, out=tmp_path / "s", progress=False)
    xl = [a.get_xlabel() for f in got for a in f.axes if a.get_visible()]
    assert "plant.beta_e [Pa]" in xl and "controller.k1 [1/s]" in xl, xl
    got.clear()
    c = {"scenario": "hydcyl4", "n": 3, "set": {"sim.t_end": 0.01}, "output": {"envelope": 0},
         "vary": {"cylinder[2].k": {"dist": "uniform", "rel": 0.1}}}
    ehpy.montecarlo(c, out=tmp_path / "c", progress=False)
    xl = [a.get_xlabel() for f in got for a in f.axes if a.get_visible()]
    assert "cylinder[2].k [N/m]" in xl, xl


# ---------------------------------------------------------------------------------------------
# a missing optional dependency


def test_a_missing_dependency_keeps_the_subcommand_and_says_what_to_install(monkeypatch, capsys):
    real = cli._load

    def load(mod):
        if mod == "study.tuning":
            raise ModuleNotFoundError("No module named 'cma'", name="cma")
        return real(mod)
    monkeypatch.setattr(cli, "_load", load)
    assert cli.main(["tune", "tune", "--out", "x"]) == 2  # what to install, not a bug
    err = capsys.readouterr().err
    assert "invalid choice" not in err and "ehpy tune needs the Python package 'cma'" in err
    assert "pip install cma" in err
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    assert "tune" in capsys.readouterr().out
    assert cli.main(["scenarios"]) == 0  # the rest still works


# ---------------------------------------------------------------------------------------------
# package metadata


def test_package_metadata_is_complete_and_honest():
    from pathlib import Path

    from ehpy import _toml
    root = Path(__file__).resolve().parents[1]
    project = _toml.loads((root / "pyproject.toml").read_text())["project"]
    assert project["authors"] and all(a.get("name") for a in project["authors"])
    licence = (root / "LICENSE").read_text()
    assert licence.startswith("MIT License") and project["license"] == {"text": "MIT"}
    classifiers = project["classifiers"]
    assert "License :: OSI Approved :: MIT License" in classifiers
    assert any(c.startswith("Development Status ::") for c in classifiers)
    assert any(c.startswith("Topic :: Scientific/Engineering") for c in classifiers)
    # a URL is listed only where one exists: no placeholders
    for name, url in project.get("urls", {}).items():
        assert url.startswith("https://") and not any(w in url for w in ("example", "TODO", "XXX", "your")), name
    assert project["requires-python"] == ">=3.9"


def test_a_study_without_finite_metrics_draws_its_figures_without_warnings(tmp_path):
    import warnings
    d = {"scenario": "paper", "n": 3, "set": {"sim.t_end": 0.1, "sim.t_skip": 0.0}, "output": {"envelope": 2},
         "vary": {"plant.m": {"dist": "loguniform", "low": 1e-9, "high": 2e-9},
                  "plant.beta_e": {"dist": "uniform", "low": 1e14, "high": 2e14}}}  # every run fails
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        st = ehpy.montecarlo(d, out=tmp_path / "s", progress=False)
    # no warning from the figures; one from the study: its runs are beyond their step-size limit
    kinds = [w.category.__name__ for w in caught]
    assert kinds == ["StepSizeWarning"], [str(w.message) for w in caught]
    assert "3 of 3 runs are beyond their own step-size limit" in str(caught[0].message)
    # no envelope figure: every run failed, so no trajectory to draw; the other two say so in a note
    assert sorted(p.name for p in st.out.plots) == ["ecdf.png", "scatter.png"]
