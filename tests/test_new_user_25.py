"""What a new user missed (issue 25, items 10 and 14 to 19): one group of tests per item, each
against behaviour written down independently of the code under test (an explicit scenario
file, the file system, a strict JSON parser, the order of an integration method)."""

from __future__ import annotations

import json
import subprocess
import sys

import ehpy
import numpy as np
import pytest
from ehpy import cli

SHORT = {"sim.t_end": 0.2, "sim.t_skip": 0.1}


def _cli(capsys, *args):
    rc = cli.main(list(args))
    out, err = capsys.readouterr()
    return rc, out, err


def _one_error_line(err):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("ehpy: error: "), err
    return lines[0]


# ---------------------------------------------------------------------------------------------
# item 15: Scenario.save beside to_toml


def test_scenario_save_round_trips_an_explicit_file(tmp_path):
    # what the user means, written out by hand: the true plant heavier, the controller's model not
    hand = ehpy.Scenario.loads("[sim]\nt_end = 0.2\nt_skip = 0.1\n[plant]\nm = 30.0\n"
                               "[controller.model]\nm = 10.0\n")
    sc = ehpy.Scenario.builtin("paper").replace(**SHORT, **{"plant.m": 30.0})
    f = tmp_path / "sub" / "heavy.toml"
    f.parent.mkdir()
    sc.save(f)
    back = ehpy.Scenario.load(f)
    assert back.resolved == hand.resolved
    assert back.get("plant.m") == 30.0 and back.get("controller.model.m") == 10.0
    # nothing but the file itself is left in the folder (the temporary name is renamed)
    assert [p.name for p in f.parent.iterdir()] == ["heavy.toml"]
    # a circuit too
    circ = ehpy.Scenario.builtin("hydcyl4").replace(**{"cylinder[2].k": 7.5e4})
    g = tmp_path / "circ.toml"
    circ.save(g)
    assert ehpy.Scenario.load(g).resolved == circ.resolved


def test_scenario_save_refuses_another_suffix_and_leaves_nothing(tmp_path):
    with pytest.raises(ValueError, match=r"\.toml"):
        ehpy.Scenario.builtin("paper").save(tmp_path / "x.json")
    assert list(tmp_path.iterdir()) == []


def test_scenario_save_is_atomic(tmp_path, monkeypatch):
    f = tmp_path / "s.toml"
    f.write_text("# the old file\n")
    sc = ehpy.Scenario.builtin("paper")

    def broken(self):
        raise KeyboardInterrupt  # interrupted while writing

    import pathlib
    real = pathlib.Path.write_text
    monkeypatch.setattr(pathlib.Path, "write_text", lambda self, *a, **k: broken(self))
    with pytest.raises(KeyboardInterrupt):
        sc.save(f)
    monkeypatch.setattr(pathlib.Path, "write_text", real)
    assert f.read_text() == "# the old file\n"
    assert [p.name for p in tmp_path.iterdir()] == ["s.toml"]


# ---------------------------------------------------------------------------------------------
# item 17: a study needs `scenario`


@pytest.mark.parametrize("text", ["", "# a study, to be written\n\n# later\n", "n = 3\nseed = 1\n"])
def test_a_study_without_scenario_is_refused_in_one_line(tmp_path, capsys, text):
    f = tmp_path / "s.toml"
    f.write_text(text)
    out = tmp_path / "out"
    rc, _, err = _cli(capsys, "montecarlo", str(f), "--out", str(out))
    assert rc == 2
    line = _one_error_line(err)
    assert "scenario" in line and str(f) in line
    assert not out.exists()
    with pytest.raises(ehpy.ScenarioError, match="scenario"):
        ehpy.montecarlo({"n": 2}, progress=False)


# ---------------------------------------------------------------------------------------------
# item 19: what argparse refuses is one line too


@pytest.mark.parametrize("args, names", [
    (["montecarlo", "paper", "--n", "abc"], ["--n", "abc"]),
    (["linearize", "paper", "--at", "abc"], ["--at", "abc"]),
    (["frequency-response", "paper", "--freqs", "-1,5"], ["--freqs", "--freqs=VALUE"]),
    (["simulate", "paper", "--bogus"], ["--bogus"]),
    (["montecarlo", "paper", "--threads", "x"], ["--threads"]),
    (["scenarios", "bogus"], ["bogus"]),
    ([], ["COMMAND"]),
])
def test_argparse_errors_are_one_line_exit_2(capsys, args, names):
    rc, out, err = _cli(capsys, *args)
    assert rc == 2
    line = _one_error_line(err)
    assert "usage:" not in err and out == ""
    for n in names:
        assert n in line, line


def test_argparse_errors_one_line_from_the_command(tmp_path):
    p = subprocess.run([sys.executable, "-m", "ehpy", "montecarlo", "paper", "--n", "abc"],
                       check=False, capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and p.stderr.startswith("ehpy: error: "), p.stderr
    assert list(tmp_path.iterdir()) == []


def test_help_still_shows_usage(capsys):
    with pytest.raises(SystemExit) as ei:
        cli.main(["montecarlo", "--help"])
    assert ei.value.code == 0
    assert "usage:" in capsys.readouterr().out



# ---------------------------------------------------------------------------------------------
# item 18: sensitivity and tune without out write nothing, as montecarlo(out=None)

SENS_STUDY = """scenario = "paper"
n = 4
seed = 3
controllers = ["backstepping-dob"]
[set]
"sim.t_end" = 0.2
"sim.t_skip" = 0.1
[vary]
"plant.m" = { dist = "uniform", low = 8.0, high = 12.0 }
"plant.kv" = { dist = "uniform", rel = 0.2 }
[sensitivity]
method = "morris"
metrics = ["rmse_e"]
[output]
envelope = 0
"""

TUNE_STUDY = {
    "scenario": "paper", "n": 4, "seed": 5, "sampler": "lhs", "controllers": ["backstepping-dob"],
    "set": {"sim.t_end": 0.2, "sim.t_skip": 0.1},
    "vary": {"plant.m": {"dist": "uniform", "low": 5.0, "high": 30.0}},
    "tune": {"keys": {"controller.k1": [50.0, 2000.0], "controller.k3": [20.0, 1000.0]},
             "objective": {"metric": "rmse_e", "stat": "p95"}, "budget": 12, "popsize": 6, "validate": 4},
}


@pytest.fixture
def bare_cwd(tmp_path, monkeypatch):
    """An empty working folder and an empty temporary folder, to see what a call leaves behind."""
    import tempfile
    work, tmp = tmp_path / "work", tmp_path / "tmp"
    work.mkdir()
    tmp.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    return work, tmp


def test_sensitivity_without_out_writes_nothing_and_runs_twice(bare_cwd, tmp_path):
    work, tmp = bare_cwd
    (work / "x.toml").write_text(SENS_STUDY)
    t1 = ehpy.sensitivity("x.toml", progress=False)
    t2 = ehpy.sensitivity("x.toml", progress=False)  # a second call must not find the first's folder
    assert sorted(p.name for p in work.iterdir()) == ["x.toml"]
    assert list(tmp.iterdir()) == []
    assert set(t1["key"]) == {"plant.m", "plant.kv"} and (t1["failed"] == 0).all()
    assert t1.equals(t2)
    # the same table as a run that writes its files
    t3 = ehpy.sensitivity("x.toml", tmp_path / "written", progress=False)
    assert t1.equals(t3) and (tmp_path / "written" / "sensitivity.parquet").is_file()
    with pytest.raises(ehpy.ScenarioError, match="resume"):
        ehpy.sensitivity("x.toml", progress=False, resume=True)


def test_tune_without_out_writes_nothing_and_runs_twice(bare_cwd):
    work, tmp = bare_cwd
    r1 = ehpy.tune(TUNE_STUDY, progress=False)
    r2 = ehpy.tune(TUNE_STUDY, progress=False)
    assert list(work.iterdir()) == [] and list(tmp.iterdir()) == []
    assert r1.out is None and r1.plots == []
    assert r1.data["complete"] and r1.data["evaluations"] == 12 and r1.validation["n"] == 4
    assert r1.best == r2.best  # the same seed, the same tuning
    with pytest.raises(ehpy.ScenarioError, match="resume"):
        ehpy.tune(TUNE_STUDY, progress=False, resume=True)


# ---------------------------------------------------------------------------------------------
# item 16: tune.json, fit.json and frequency_response.json are strict JSON: null, and why


def _strict(path):
    """The file read by a parser that refuses NaN and Infinity, as strict JSON parsers do."""
    def refuse(c):
        raise ValueError(f"{path.name}: bare {c} is not JSON")
    return json.loads(path.read_text(), parse_constant=refuse)


def _nulls(d, path=""):
    """The paths (list items as []) of every null number in d."""
    out = set()
    if isinstance(d, dict):
        for k, v in d.items():
            if path or k != "nulls":
                out |= _nulls(v, f"{path}.{k}" if path else k)
    elif isinstance(d, list):
        for v in d:
            out |= _nulls(v, path + "[]")
    elif d is None:
        out.add(path)
    return out


def test_frequency_response_json_has_null_and_why_for_failed_runs(tmp_path):
    # 0.5 m of reference is beyond the stroke: those runs fail (status 1), their gain is not a number
    fr = ehpy.frequency_response("paper", [5.0, 20.0], [1e-4, 0.5], t_settle=0.05)
    assert (fr.status[1] != 0).all() and (fr.status[0] == 0).all()
    fr.save(tmp_path)
    d = _strict(tmp_path / "frequency_response.json")
    failed = [r for r in d["rows"] if r["status"] != 0]
    assert len(failed) == 2 and all(r["gain_db"] is None and r["phase_deg"] is None for r in failed)
    assert all(isinstance(r["gain_db"], float) for r in d["rows"] if r["status"] == 0)
    assert "rows[].gain_db" in d["nulls"] and "status" in d["nulls"]["rows[].gain_db"]
    # every field written null is explained
    assert {p for p in _nulls(d) if not p.startswith("notes")} <= set(d["nulls"])


def test_fit_json_has_null_and_why_for_unidentifiable_keys(tmp_path):
    # a constant u moves nothing: neither key can be told from these data
    t = np.arange(1001) * 1e-4
    sc = ehpy.Scenario.builtin("paper").replace(**{"disturbance.offset": 0.0, "disturbance.amplitude": 0.0})
    res = ehpy.fit({"t": t, "u": np.zeros_like(t), "y": np.zeros_like(t)}, sc, ["plant.kv", "plant.b"],
                   max_nfev=5)
    assert not all(np.isfinite(list(res.std_errors.values())))
    res.save(tmp_path)
    d = _strict(tmp_path / "fit.json")
    assert d["std_errors"]["plant.kv"] is None
    why = d["nulls"]["std_errors.plant.kv"]
    assert "identifiable" in why
    assert _nulls(d) <= set(d["nulls"])


def test_tune_json_has_null_and_why_for_an_infinite_objective(tmp_path, capsys):
    # the scenario's own gains (k1 = 1e6, outside the tuned range) make every run diverge:
    # their statistic is infinite; the candidates in [50, 2000] are fine
    d = {**TUNE_STUDY, "set": {**TUNE_STUDY["set"], "controller.k1": 1e6}}
    r = ehpy.tune(d, tmp_path / "t", progress=False, plots=False)
    assert r.data["baseline_objective"] == float("inf") and r.data["feasible"]
    got = _strict(tmp_path / "t" / "tune.json")
    assert got["baseline_objective"] is None and "infinite" in got["nulls"]["baseline_objective"]
    assert _nulls(got) - {"stop"} <= set(got["nulls"])  # every null is explained
    # a resumed tuning reads its nulls back, says them, and writes strict JSON again
    from ehpy._toml import dumps
    f = tmp_path / "t.toml"
    f.write_text(dumps(d))
    rc, out, err = _cli(capsys, "tune", str(f), "--out", str(tmp_path / "t"), "--resume")
    assert rc == 0, err
    assert "own gains inf" in out
    again = _strict(tmp_path / "t" / "tune.json")
    assert again["baseline_objective"] is None and "baseline_objective" in again["nulls"]


# ---------------------------------------------------------------------------------------------
# item 10: every run of a batch or a study carries its own step-size verdict


def _refused_alone(sc):
    """Whether ehpy.simulate refuses the scenario for its step size (the single run's rule)."""
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            ehpy.guidance.enforce(sc)
        except ehpy.ScenarioError:
            return True
    return False


def test_batch_marks_each_run_by_its_own_verdict_and_warns_once():
    import warnings

    # βe ×1e4 stiffens the oil column and the loop: beyond RK4 at 5e-5 s
    base = ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.2, "sim.t_skip": 0.1, "sim.dt": 5e-5})
    betas = np.array([1.8e9, 1.8e13, 1.8e9, 3.0e13])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        b = ehpy.simulate_batch(base, {"plant.beta_e": betas})
    step = [w for w in caught if issubclass(w.category, ehpy.guidance.StepSizeWarning)]
    assert len(step) == 1, [str(w.message) for w in caught]
    msg = str(step[0].message)
    assert "2 of 4 runs" in msg and "run 1" in msg and "dt_over_limit" in msg
    want = [_refused_alone(base.replace(**{"plant.beta_e": v})) for v in betas]
    assert b["dt_over_limit"].tolist() == [float(x) for x in want] == [0.0, 1.0, 0.0, 1.0]
    # each run's limit is the one its single run is refused with
    for i, v in enumerate(betas):
        assert b["dt_limit"][i] == pytest.approx(ehpy.guidance.check(base.replace(**{"plant.beta_e": v})).limit(),
                                                 rel=1e-12)
    assert b["dt_limit"][0] > 5e-5 > b["dt_limit"][1]
    df = b.to_pandas()
    assert df.attrs["units"]["dt_limit"] == "s" and "dt_over_limit" in df.attrs["long_names"]
    # a run whose values are refused is not assessed; sim.force keeps the flag and leaves the warning out
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        b2 = ehpy.simulate_batch(base.replace(**{"sim.force": True}), {"plant.beta_e": np.array([1.8e13, -1.0])})
    assert not [w for w in caught if issubclass(w.category, ehpy.guidance.StepSizeWarning)]
    assert b2["dt_over_limit"][0] == 1.0 and np.isnan(b2["dt_over_limit"][1]) and b2.status[1] == 3


def test_batch_flag_follows_the_sampled_loop_check():
    # a sampled law at a period its loop cannot hold: refused alone at a dt far below the limit
    base = ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.1, "sim.t_skip": 0.05,
                                                      "sim.control_period": 1e-4})
    periods = np.array([1e-4, 1e-3, 4e-3])
    b = ehpy.simulate_batch(base, {"sim.control_period": periods})
    want = [float(_refused_alone(base.replace(**{"sim.control_period": p}))) for p in periods]
    assert b["dt_over_limit"].tolist() == want
    assert 1.0 in want and 0.0 in want


def test_circuit_batch_flag_follows_the_single_run():
    base = ehpy.Scenario.builtin("hydcyl4").replace(**{"sim.t_end": 0.01})
    k = np.array([5e4, 5e9, 5e4])
    b = ehpy.simulate_batch(base, {"cylinder[1].k": k})
    want = [float(_refused_alone(base.replace(**{"cylinder[1].k": v}))) for v in k]
    assert b["dt_over_limit"].tolist() == want
    assert want == [0.0, 1.0, 0.0]


LAB_STUDY = """scenario = "lab-servo"
n = 8
seed = 4
controllers = ["backstepping-dob"]
[set]
"sim.t_end" = 0.05
"sim.t_skip" = 0.02
[vary]
"plant.fs" = { dist = "uniform", low = 0.0, high = 250.0 }
[output]
envelope = 0
plots = false
"""


def test_study_marks_runs_counts_them_in_the_summary_and_warns_once(tmp_path, capsys):
    import pandas as pd
    f = tmp_path / "lab.toml"
    f.write_text(LAB_STUDY)
    out = tmp_path / "out"
    rc, _, err = _cli(capsys, "montecarlo", str(f), "--out", str(out))
    assert rc in (0, 3), err
    df = pd.read_parquet(out / "metrics.parquet")
    from ehpy.study import load_study
    base = load_study(str(f)).scenarios["backstepping-dob"]
    want = np.array([float(_refused_alone(base.replace(**{"plant.fs": v}))) for v in df["plant.fs"]])
    np.testing.assert_array_equal(df["dt_over_limit"].to_numpy(), want)
    k = int(want.sum())
    assert 0 < k < len(df)  # the study crosses the limit inside its range
    warn = [ln for ln in err.splitlines() if ln.startswith("ehpy: warning:")]
    assert len(warn) == 1 and f"{k} of {len(df)} runs" in warn[0], err
    summary = (out / "summary.md").read_text()
    assert f"{k} of {len(df)} runs beyond their own stability limit" in summary
    assert "dt_over_limit" in summary


def test_study_of_a_stable_scenario_says_every_run_is_within_its_limit():
    st = ehpy.montecarlo({"scenario": "paper", "n": 3, "set": SHORT,
                          "vary": {"plant.m": {"dist": "uniform", "low": 8.0, "high": 12.0}},
                          "output": {"envelope": 0}}, progress=False)
    assert st.metrics["dt_over_limit"].tolist() == [0.0, 0.0, 0.0]
    assert "every run within its own stability limit" in st.summary


# ---------------------------------------------------------------------------------------------
# item 14: the accuracy check of a step

# an open loop with u > 0 throughout: the valve never crosses zero, every right-hand side is smooth
SMOOTH = """[sim]
t_end = 0.2
t_skip = 0.05
dt = {dt}
method = "{method}"
[controller]
kind = "none"
u = {{ t = [0.0, 0.2], u = [0.2, 0.6] }}
"""


@pytest.mark.parametrize("method, dt, p, maxima", [("rk4", 1e-4, 4.0, ("max_abs_e", "max_abs_x3_over_ps")),
                                                   ("implicit", 1e-4, 2.0, ("max_abs_e", "max_abs_x3_over_ps")),
                                                   ("euler", 2e-6, 1.0, ("max_abs_e",))])
def test_observed_order_is_the_method_order_on_a_smooth_scenario(method, dt, p, maxima):
    c = ehpy.convergence(ehpy.Scenario.loads(SMOOTH.format(dt=dt, method=method)))
    assert c.ok and c.dts.tolist() == [dt, dt / 2, dt / 4] and c.dt_over_limit.tolist() == [0.0, 0.0, 0.0]
    # the largest |e| and pressure are reached smoothly: they converge at the integrator's order
    # (RK4 4, the 2-stage SDIRK 2, Euler 1)
    for m in maxima:
        assert c.order[m] == pytest.approx(p, abs=0.15 * p), m
    # the averaged metrics are sums over the steps (a rectangle rule): first order for any method
    for m in ("rmse_e", "mean_abs_e", "iae", "ise", "rms_u"):
        assert c.order[m] == pytest.approx(1.0, abs=0.1), m


def test_the_change_of_iae_is_the_rectangle_rule_in_closed_form():
    # iae = h Σ|e_k| over the steps from t_skip to t_end, both included: h (|e(t_skip)| + |e(t_end)|) / 2
    # above the integral (the trapezoid rule, O(h²)), so halving h changes it by h (|e_a| + |e_b|) / 4
    sc = ehpy.Scenario.loads(SMOOTH.format(dt=1e-4, method="rk4"))
    c = ehpy.convergence(sc)
    r = ehpy.simulate(sc.replace(**{"sim.dt": 2.5e-5}))
    e = r["e"]
    ea, eb = abs(e[np.searchsorted(r.t, 0.05 - 1e-12)]), abs(e[-1])
    d1 = c.values["iae"][0] - c.values["iae"][1]
    assert d1 == pytest.approx(1e-4 * (ea + eb) / 4, rel=1e-3)


def test_convergence_runs_one_batch_for_a_servo(monkeypatch):
    import sys
    sim_mod = sys.modules["ehpy.simulate"]
    calls = []
    real = sim_mod.simulate_batch

    def counting(*a, **k):
        calls.append(a[1])
        return real(*a, **k)
    monkeypatch.setattr(sim_mod, "simulate_batch", counting)
    c = ehpy.convergence(ehpy.Scenario.builtin("paper").replace(**SHORT))
    assert len(calls) == 1 and sorted(calls[0]) == ["sim.dt", "sim.save_every"]
    every = ehpy.Scenario.builtin("paper").get("sim.save_every")
    assert calls[0]["sim.save_every"].tolist() == [every, 2.0 * every, 4.0 * every]
    assert c.ok and "rmse_e" in c.values and "status" not in c.values


def test_convergence_of_a_circuit():
    c = ehpy.convergence(ehpy.Scenario.builtin("hydcyl4").replace(**{"sim.t_end": 0.02}))
    assert c.ok and c.dts.tolist() == [1e-5, 5e-6, 2.5e-6]
    assert "max_p1" in c.values and abs(c.change["max_p1"][0]) < 0.05


def test_cli_convergence_prints_the_table_and_exit_codes(capsys):
    rc, out, err = _cli(capsys, "convergence", "paper", "--set", "sim.t_end=0.2", "--set", "sim.t_skip=0.1")
    assert rc == 0, err
    assert "order p" in out and "dt/2->dt/4" in out
    line = next(ln for ln in out.splitlines() if ln.strip().startswith("rmse_e"))
    assert " m " in line and "%" in line
    assert "halving dt moves the metrics by up to" in out
    # a step that diverges: its runs fail, the check says so and exits 3
    rc, out, err = _cli(capsys, "convergence", "paper", "--set", "sim.t_end=0.2", "--set", "sim.t_skip=0.1",
                        "--set", "sim.method=euler", "--set", "sim.dt=1e-3", "--set", "sim.force=true")
    assert rc == 3 and err.startswith("ehpy: status ") and err.count("\n") == 1
    assert "dt_over_limit = 1" in out
