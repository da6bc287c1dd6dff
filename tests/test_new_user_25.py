"""What a new user missed (issue 25, items 10 and 14 to 19): one group of tests per item, each
against behaviour written down independently of the code under test (an explicit scenario
file, the file system, a strict JSON parser, the order of an integration method)."""

from __future__ import annotations

import json
import subprocess
import sys

import ehpy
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


_ = json  # used by the groups below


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
    import numpy as np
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
