"""Robust gain tuning (``ehpy tune``, ``[tune]``): common random numbers, one batch per population,
the statistics, constraints and failures, validation, tune.json, resume, bad input.

Independent checks: a candidate's metrics in a population batch equal a one-run batch of the
scenario with that candidate's gains and one sample's values, noise seed and run index; the statistics
equal numpy's on finite data; tuning from deliberately bad gains ends far below where it started;
a resumed tuning equals an uninterrupted one.
"""

import json

import ehpy
import numpy as np
import pytest
from ehpy import cli
from ehpy import study as st
from ehpy.errors import ScenarioError
from ehpy.study import tuning


def tune_study(**tune):
    t = {"keys": {"controller.k1": [50.0, 2000.0], "controller.k3": [20.0, 1000.0]},
         "objective": {"metric": "rmse_e", "stat": "p95"}, "budget": 24, "popsize": 6, "validate": 12}
    t.update(tune)
    return {
        "scenario": "paper", "n": 8, "seed": 5, "sampler": "lhs", "controllers": ["backstepping-dob"],
        "set": {"sim.t_end": 0.3, "sim.t_skip": 0.1},
        "vary": {"plant.kv": {"dist": "uniform", "rel": 0.2}, "plant.m": {"dist": "uniform", "low": 5.0, "high": 30.0}},
        "tune": t,
        "output": {"envelope": 0, "plots": False},
    }


def spec(**tune):
    return tuning.parse(st.load_study(tune_study(**tune)))


def test_population_batch_equals_single_runs_with_the_same_samples_and_noise():
    d = tune_study()
    d["set"]["noise.position_std"] = 2e-7  # with noise, so the candidates must share its draws
    ts = tuning.parse(st.load_study(d))
    values, seeds = tuning._samples(ts.study, 3, 5)
    gains = np.array([[100.0, 50.0], [900.0, 400.0]])
    res = tuning.run_candidates(ts, gains, values, seeds)
    for p in range(2):
        for j in range(3):
            sc = ts.scenario.replace(**{"controller.k1": gains[p, 0], "controller.k3": gains[p, 1],
                                        "plant.kv": values[j, 0], "plant.m": values[j, 1],
                                        "noise.seed": int(seeds[j])})
            # sample j's noise is run j's of its seed, as in the study (a one-run batch at index j)
            r = ehpy.simulate_batch(sc, {}, first_index=j).metrics[0]
            assert res["rmse_e"][p, j] == pytest.approx(r["rmse_e"], rel=1e-12)
    alone = ehpy.simulate(ts.scenario.replace(**{"noise.seed": int(seeds[1]), "plant.kv": values[1, 0],
                                                 "plant.m": values[1, 1]}))
    assert alone.metrics["rmse_e"] != res["rmse_e"][0, 1]  # the noise did matter


def test_the_same_candidate_scores_the_same_twice_and_alone_or_in_a_population():
    ts = spec()
    values, seeds = tuning._samples(ts.study, ts.study.n, ts.study.seed)
    g = np.array([[300.0, 150.0], [1200.0, 600.0], [80.0, 30.0]])
    a = tuning.run_candidates(ts, g, values, seeds)
    b = tuning.run_candidates(ts, g[1:2], values, seeds)
    np.testing.assert_array_equal(a["rmse_e"][1], b["rmse_e"][0])
    s1 = tuning.score(ts, {"controller.k1": 1200.0, "controller.k3": 600.0})
    s2 = tuning.score(ts, {"controller.k1": 1200.0, "controller.k3": 600.0})
    assert s1 == s2
    assert s1["objective"] == tuning.statistic(a["rmse_e"][1:2], "p95")[0]


def test_statistics_match_numpy_and_failures_count_as_worst():
    rng = np.random.default_rng(0)
    y = rng.random((4, 37))
    np.testing.assert_allclose(tuning.statistic(y, "mean"), y.mean(axis=1))
    np.testing.assert_allclose(tuning.statistic(y, "p50"), np.percentile(y, 50, axis=1))
    np.testing.assert_allclose(tuning.statistic(y, "p95"), np.percentile(y, 95, axis=1))
    np.testing.assert_allclose(tuning.statistic(y, "max"), y.max(axis=1))
    worst4 = np.sort(y, axis=1)[:, -4:].mean(axis=1)  # ceil(37 / 10) = 4
    np.testing.assert_allclose(tuning.statistic(y, "cvar90"), worst4)
    z = y.copy()
    z[0, 5] = np.inf  # one failure: the mean, max and cvar are inf, the median is still finite
    s = {k: tuning.statistic(z, k)[0] for k in tuning.STATS}
    assert np.isinf(s["mean"]) and np.isinf(s["max"]) and np.isinf(s["cvar90"]) and np.isfinite(s["p50"])


def test_failed_runs_make_a_candidate_infeasible_never_dropped():
    ts = spec(keys={"controller.k1": [50.0, 2e6], "controller.k3": [20.0, 1000.0]})
    values, seeds = tuning._samples(ts.study, ts.study.n, ts.study.seed)
    res = tuning.run_candidates(ts, np.array([[350.0, 130.0], [1.5e6, 130.0]]), values, seeds)
    assert (res["status"][0] == 0).all() and (res["status"][1] != 0).any()
    ev = tuning.evaluate(ts, res)
    assert ev["feasible"][0] and not ev["feasible"][1]
    assert ev["failure_rate"][1] == np.mean(res["status"][1] != 0)
    assert ev["score"][1] > ev["score"][0] and ev["score"][1] >= tuning.BIG


def test_a_metric_constraint_is_enforced():
    ts = spec(constraints={"max_abs_u": 1e-3})
    ev = tuning.score(ts, {"controller.k1": 350.0, "controller.k3": 130.0})
    assert ev["max_abs_u"] > 1e-3 and not ev["feasible"] and ev["violation"] > 0


def test_tuning_beats_deliberately_bad_starting_gains_and_writes_tune_json(tmp_path):
    d = tune_study(start={"controller.k1": 60.0, "controller.k3": 25.0}, budget=48, popsize=8, sigma0=0.3)
    res = ehpy.tune(d, tmp_path / "t", progress=False)
    ts = spec(start={"controller.k1": 60.0, "controller.k3": 25.0})
    start = tuning.score(ts, {"controller.k1": 60.0, "controller.k3": 25.0})["objective"]
    assert res.objective < 0.2 * start
    data = json.loads((tmp_path / "t" / "tune.json").read_text())
    assert set(data["best"]) == {"controller.k1", "controller.k3"}
    assert data["objective"] == res.objective
    assert len(data["history"]) == 6 and data["history"][-1]["evaluations"] == 48
    v = data["validation"]
    assert set(v) >= {"tuned", "baseline", "n"} and v["n"] == 12
    # validation is the statistic of the best gains and of the scenario's own on fresh samples
    vv = tuning.score(ts, data["best"], validation=True)["objective"]
    vb = tuning.score(ts, data["baseline"], validation=True)["objective"]
    assert v["tuned"] == vv and v["baseline"] == vb
    assert data["baseline"] == {"controller.k1": 350.0, "controller.k3": 130.0}
    # the training objective of the best gains is what they score
    assert tuning.score(ts, data["best"])["objective"] == pytest.approx(res.objective, rel=1e-12)


def test_resumed_tuning_gives_the_same_result(tmp_path, monkeypatch):
    d = tune_study(budget=30, popsize=6)
    whole = ehpy.tune(d, tmp_path / "whole", progress=False, plots=False)
    real = tuning.run_candidates
    calls = []

    def flaky(*a, **k):
        calls.append(1)
        if len(calls) == 4:  # the baseline, then generations 1 and 2; Ctrl-C during the third
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(tuning, "run_candidates", flaky)
    with pytest.raises(KeyboardInterrupt):
        ehpy.tune(d, tmp_path / "part", progress=False, plots=False)
    kept = json.loads((tmp_path / "part" / "tune.json").read_text())
    assert len(kept["history"]) == 2 and not kept["complete"]
    monkeypatch.setattr(tuning, "run_candidates", real)
    with pytest.raises(ScenarioError, match="--resume"):
        ehpy.tune(d, tmp_path / "part", progress=False)
    res = ehpy.tune(d, tmp_path / "part", progress=False, resume=True, plots=False)
    assert res.best == whole.best and res.objective == whole.objective
    assert [h["score"] for h in res.history] == [h["score"] for h in whole.history]
    assert res.validation == whole.validation
    with pytest.raises(ScenarioError, match="different tuning"):
        ehpy.tune(tune_study(budget=36, popsize=6), tmp_path / "part", progress=False, resume=True)


@pytest.mark.parametrize("over, key", [
    ({"keys": {"plant.m": [1.0, 2.0]}}, "tune.keys"),
    ({"keys": {"controller.k1": [10.0, 5.0]}}, "tune.keys"),
    ({"keys": {"controller.k1": [-10.0, 5.0]}}, "tune.keys"),
    ({"objective": {"metric": "rmse_e", "stat": "p99"}}, "tune.objective.stat"),
    ({"constraints": {"bogus": 1.0}}, "tune.constraints.bogus"),
    ({"optimizer": "nelder-mead"}, "tune.optimizer"),
    ({"budget": 3}, "tune.budget"),
    ({"start": {"controller.k1": 1e5}}, "tune.start.controller.k1"),
    ({"colour": 1}, "tune.colour"),
])
def test_bad_tune_tables_are_refused_with_one_line(tmp_path, over, key):
    with pytest.raises(ScenarioError) as ei:
        ehpy.tune(tune_study(**over), tmp_path / "t", progress=False)
    assert key in str(ei.value) and "\n" not in str(ei.value)
    assert not (tmp_path / "t").exists()


def test_log_scale_for_bounds_spanning_a_decade():
    ts = spec(keys={"controller.k1": [50.0, 2000.0], "controller.k3": [100.0, 500.0]})
    k1, k3 = ts.keys
    assert k1.log and not k3.log
    assert k1.value(0.5) == pytest.approx(np.sqrt(50.0 * 2000.0))
    assert k3.value(0.5) == pytest.approx(300.0)


def test_cli_tune_writes_outputs_and_exit_codes(tmp_path, capsys):
    f = tmp_path / "t.toml"
    f.write_text("""
scenario = "paper"
n = 6
seed = 1
controllers = ["backstepping-dob"]
[set]
"sim.t_end" = 0.3
"sim.t_skip" = 0.1
[vary]
"plant.kv" = { dist = "uniform", rel = 0.2 }
[tune]
keys = { "controller.k1" = [50, 2000] }
budget = 8
popsize = 4
validate = 6
""")
    assert cli.main(["tune", str(f), "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert "validation on 6 fresh samples" in out
    for name in ("tune.json", "convergence.png", "ecdf.png"):
        assert (tmp_path / "o" / name).is_file()
    f.write_text(f.read_text().replace("budget = 8", "budget = 1"))
    assert cli.main(["tune", str(f), "--out", str(tmp_path / "o2")]) == 2
    assert "tune.budget" in capsys.readouterr().err


def test_builtin_tune_study_validates():
    ts = tuning.parse(st.load_study("tune"))
    assert [k.key for k in ts.keys] == ["controller.k1", "controller.k3", "controller.l0"]
    assert all(k.log for k in ts.keys) and ts.study.n == 48


def test_a_python_law_is_refused_for_tuning_not_silently_replaced(tmp_path):
    # its gains are not scenario keys: tuning controller.k1 would tune the built-in law instead
    (tmp_path / "laws.py").write_text("def pd(t, meas, ref, state):\n    return 500.0 * (ref['yd'] - meas['y'])\n")
    d = tune_study()
    d["controllers"] = ["laws.py:pd"]
    d["set"]["sim.control_period"] = 1e-4
    f = tmp_path / "t.toml"
    from ehpy._toml import dumps
    f.write_text(dumps(d))
    with pytest.raises(ScenarioError, match="law written in Python") as ei:
        ehpy.tune(str(f), tmp_path / "t", progress=False)
    assert "controllers" in str(ei.value) and "\n" not in str(ei.value)
    assert not (tmp_path / "t").exists()
