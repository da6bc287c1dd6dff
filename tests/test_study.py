"""Monte-Carlo studies (docs/studies.md): validation, sampling, rows vs single runs, failures, outputs, resume."""

import copy

import ehpy
import numpy as np
import pandas as pd
import pytest
from ehpy import study as st
from ehpy.errors import ScenarioError
from study_helpers import SHORT, assert_refused_before_work, interrupt_chunk, merged, run, servo_study


def small(n=12, **over):
    d = servo_study(n, 7, "lhs", "disturbance.amplitude", {"dist": "normal", "mean": 100.0, "std": 30.0})
    return merged(d, over)


# ---------------------------------------------------------------------------------------------
# validation: every error is one ScenarioError line, raised before anything is written

BAD = [
    ({"nn": 3}, "nn"),
    ({"n": 0}, "n"),
    ({"n": 2.5}, "n"),
    ({"seed": -1}, "seed"),
    ({"sampler": "halton"}, "sampler"),
    ({"controllers": ["backstepping", "lqr"]}, "controllers"),
    ({"controllers": ["pid", "pid"]}, "controllers"),
    ({"chunk_size": 0}, "chunk_size"),
    ({"scenario": "no-such-scenario"}, "scenario"),
    ({"scenario": "missing.toml"}, "scenario"),
    ({"output": {"keep": "everything"}}, "output.keep"),
    ({"output": {"colour": "red"}}, "output.colour"),
    ({"output": {"signals": ["e", "x9"]}}, "output.signals"),
    ({"output": {"stride": 0}}, "output.stride"),
    ({"set": {"sim.t_endd": 1.0}}, "sim.t_endd"),
    ({"set": {"plant.m": -3.0}}, "plant.m"),
    ({"vary": {"controller.kind": {"dist": "choice", "values": [1.0]}}}, 'vary."controller.kind"'),
    ({"vary": {"plant.mass": {"dist": "uniform", "low": 1.0, "high": 2.0}}}, 'vary."plant.mass"'),
    ({"vary": {"noise.seed": {"dist": "choice", "values": [1.0, 2.0]}}}, 'vary."noise.seed"'),
    ({"vary": {"sim.t_end": {"dist": "uniform", "low": 0.3, "high": 0.4}}}, 'vary."sim.t_end"'),
    ({"vary": {"plant.k": {"dist": "gamma"}}}, 'vary."plant.k".dist'),
    ({"vary": {"plant.k": 5.0}}, 'vary."plant.k"'),
    ({"vary": {"plant.k": {"dist": "uniform", "low": 2.0, "high": 1.0}}}, 'vary."plant.k".high'),
    ({"vary": {"plant.k": {"dist": "uniform", "low": 1.0}}}, 'vary."plant.k"'),
    ({"vary": {"plant.k": {"dist": "uniform", "low": 1.0, "high": 2.0, "rel": 0.1}}}, 'vary."plant.k"'),
    ({"vary": {"plant.k": {"dist": "uniform", "lo": 1.0, "high": 2.0}}}, 'vary."plant.k".lo'),
    ({"vary": {"plant.m": {"dist": "uniform", "low": -1.0, "high": 2.0}}}, 'vary."plant.m".low'),
    ({"vary": {"plant.ap": {"dist": "uniform", "low": 0.0, "high": 1e-3}}}, 'vary."plant.ap".low'),
    ({"vary": {"plant.x0_1": {"dist": "uniform", "rel": 0.1}}}, 'vary."plant.x0_1".rel'),
    ({"vary": {"plant.m": {"dist": "normal", "mean": 5.0, "std": 5.0}}}, 'vary."plant.m"'),
    ({"vary": {"plant.m": {"dist": "normal", "mean": 5.0}}}, 'vary."plant.m"'),
    ({"vary": {"plant.m": {"dist": "normal", "mean": 5.0, "std": 1.0, "low": 9.0, "high": 8.0}}},
     'vary."plant.m".high'),
    ({"vary": {"plant.m": {"dist": "lognormal", "mu": 1.0, "median": 2.0, "sigma": 0.1}}}, 'vary."plant.m"'),
    ({"vary": {"plant.m": {"dist": "lognormal", "mean": 1.0, "sigma": 0.1}}}, 'vary."plant.m".mean'),
    ({"vary": {"plant.m": {"dist": "lognormal", "median": 10.0, "sigma": 0.0}}}, 'vary."plant.m".sigma'),
    ({"vary": {"plant.ctl": {"dist": "loguniform", "low": 0.0, "high": 1e-13}}}, 'vary."plant.ctl".low'),
    ({"vary": {"plant.m": {"dist": "choice", "values": []}}}, 'vary."plant.m".values'),
    ({"vary": {"plant.m": {"dist": "choice", "values": [1.0, -2.0]}}}, 'vary."plant.m".values[1]'),
    ({"vary": {"plant.m": {"dist": "choice", "values": [1.0, 2.0], "weights": [1.0]}}}, 'vary."plant.m".weights'),
    ({"vary": {"controller.levant_order": {"dist": "uniform", "low": 1.0, "high": 2.0}}},
     'vary."controller.levant_order".dist'),
    ({"vary": {"controller.levant_order": {"dist": "choice", "values": [1.0, 3.0]}}},
     'vary."controller.levant_order".values[1]'),
    ({"vary": {"plant.m": {"dist": "uniform", "low": 5.0, "high": 6.0}}, "set": {**SHORT, "plant.m": 5.5}},
     'vary."plant.m"'),
    ({"vary": {"sim.dt": {"dist": "choice", "values": [1e-5, 2e-5]}}, "output": {"keep": "trajectories"}},
     'vary."sim.dt"'),
]


@pytest.mark.parametrize("over,key", BAD, ids=[k for _, k in BAD])
def test_bad_studies_are_refused_before_work(tmp_path, over, key):
    d = small()
    d.update(over)
    assert_refused_before_work(d, tmp_path, key)


def test_study_file_errors_name_the_file(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('scenario = "paper"\nn = 3\n[vary]\n"plant.m" = { dist = "uniform", low = 5.0, hihg = 6.0 }\n')
    with pytest.raises(ScenarioError) as ei:
        st.load_study(p)
    assert str(p) in str(ei.value) and "hihg" in str(ei.value)
    p.write_text("n = [")
    with pytest.raises(ScenarioError, match="TOML syntax"):
        st.load_study(p)
    with pytest.raises(ScenarioError, match="no such study"):
        st.load_study(tmp_path / "nope.toml")


def test_scenario_path_is_relative_to_the_study_file(tmp_path):
    sub = tmp_path / "sub"
    sub.mkdir()
    (sub / "sc.toml").write_text(ehpy.Scenario.builtin("paper").replace(**{"plant.m": 12.0}).to_toml())
    (sub / "s.toml").write_text('scenario = "sc.toml"\nn = 2\n[vary]\n"plant.k" = { dist = "uniform", rel = 0.5 }\n')
    spec = st.load_study(sub / "s.toml")
    assert spec.scenario.get("plant.m") == 12.0
    assert spec.vary[0].params["low"] == 25.0 and spec.vary[0].params["high"] == 75.0


def test_dotted_and_nested_keys_are_the_same_study():
    a = small()
    b = copy.deepcopy(a)
    b["vary"] = {"plant": {"beta_e": a["vary"]["plant.beta_e"], "m": a["vary"]["plant.m"]},
                 "disturbance": {"amplitude": a["vary"]["disturbance.amplitude"]}}
    b["set"] = {"sim": {"t_end": 0.4, "t_skip": 0.1}}
    sa, sb = st.load_study(a), st.load_study(b)
    assert sa.keys == sb.keys and sa.hash() == sb.hash()


def test_builtin_robustness_study_validates():
    spec = st.load_study("robustness")
    assert spec.n == 200 and spec.sampler == "lhs"
    assert spec.controllers == ["backstepping-dob", "backstepping-dob2", "backstepping", "pid"]
    assert set(spec.keys) == {"plant.kv", "plant.beta_e", "plant.m", "plant.cil", "plant.fc", "plant.fs",
                              "disturbance.amplitude"}
    # "backstepping-dob2" is the paper's controller with DOB 2 on
    assert spec.scenarios["backstepping-dob2"].get("controller.l3") > 0
    assert spec.scenarios["backstepping-dob"].get("controller.l3") == 0
    assert spec.scenario.get("sim.t_end") < 2.0


# ---------------------------------------------------------------------------------------------
# sampling


@pytest.mark.parametrize("sampler", st.SAMPLERS)
def test_unit_samples_are_seeded_and_inside(sampler):
    u = st.sample_unit(sampler, 64, 3, 5)
    assert u.shape == (64, 3) and np.all((u > 0) & (u < 1))
    np.testing.assert_array_equal(u, st.sample_unit(sampler, 64, 3, 5))
    assert not np.array_equal(u, st.sample_unit(sampler, 64, 3, 6))
    if sampler != "random":  # LHS always, Sobol' at n = 2^k: one point in each 1/n stratum per dimension
        for j in range(3):
            assert sorted(np.floor(u[:, j] * 64).astype(int)) == list(range(64))


def test_lhs_stratifies_any_n():
    u = st.sample_unit("lhs", 37, 4, 1)
    for j in range(4):
        assert sorted(np.floor(u[:, j] * 37).astype(int)) == list(range(37))


def test_distributions_honour_bounds_and_parameters():
    d = small(n=2000, sampler="random")
    d["vary"] = {
        "plant.beta_e": {"dist": "uniform", "rel": 0.3},
        "plant.m": {"dist": "uniform", "low": 5.0, "high": 30.0},
        "plant.ctl": {"dist": "loguniform", "low": 1e-14, "high": 3e-13},
        "disturbance.amplitude": {"dist": "normal", "mean": 100.0, "std": 30.0},
        "disturbance.offset": {"dist": "normal", "std": 10.0, "low": 190.0, "high": 230.0},
        "plant.kv": {"dist": "lognormal", "median": 1.33e-5, "sigma": 0.2},
        "plant.b": {"dist": "lognormal", "mu": np.log(1000.0), "sigma": 0.3, "high": 1500.0},
        "controller.k1": {"dist": "choice", "values": [250.0, 350.0, 450.0], "weights": [1.0, 0.0, 3.0]},
        "controller.levant_order": {"dist": "choice", "values": [1, 2]},
    }
    spec = st.load_study(d)
    x = dict(zip(spec.keys, spec.samples().T))
    assert x["plant.beta_e"].min() >= 1.8e9 * 0.7 and x["plant.beta_e"].max() <= 1.8e9 * 1.3
    assert x["plant.m"].min() >= 5.0 and x["plant.m"].max() <= 30.0
    assert x["plant.ctl"].min() >= 1e-14 and x["plant.ctl"].max() <= 3e-13
    assert abs(np.median(np.log10(x["plant.ctl"])) - np.log10(np.sqrt(1e-14 * 3e-13))) < 0.1
    assert abs(x["disturbance.amplitude"].mean() - 100.0) < 3.0 and abs(x["disturbance.amplitude"].std() - 30.0) < 3
    assert x["disturbance.offset"].min() >= 190.0 and x["disturbance.offset"].max() <= 230.0
    assert abs(np.median(x["plant.kv"]) / 1.33e-5 - 1) < 0.03
    assert x["plant.b"].max() <= 1500.0
    assert set(np.unique(x["controller.k1"])) == {250.0, 450.0}
    assert 0.7 < np.mean(x["controller.k1"] == 450.0) < 0.8
    assert set(np.unique(x["controller.levant_order"])) == {1.0, 2.0}
    # same seed, same samples; another seed, others
    np.testing.assert_array_equal(spec.samples(), st.load_study(d).samples())
    assert not np.array_equal(spec.samples(), st.load_study({**d, "seed": 8}).samples())


def test_noise_seeds_are_exact_distinct_integers():
    s = st.noise_seeds(42, np.arange(100000))
    assert np.all(s == np.floor(s)) and s.max() < 2 ** 52 and len(np.unique(s)) == len(s)
    np.testing.assert_array_equal(s[10:20], st.noise_seeds(42, np.arange(10, 20)))
    assert not np.array_equal(s[:10], st.noise_seeds(43, np.arange(10)))


# ---------------------------------------------------------------------------------------------
# rows against single runs; failures stay per run


@pytest.mark.parametrize("n", [3, 16])  # below and at ehpy._core.LANES: scalar and SIMD-lane batches
def test_rows_equal_single_simulate(tmp_path, n):
    res = run(small(n=n), tmp_path)
    spec = res.spec
    assert len(res.metrics) == 2 * n
    for _, row in res.metrics.iloc[:: max(1, n // 4)].iterrows():
        # the controller keeps its nominal model, as replace() pins it
        sc = spec.scenarios[row["controller"]].replace(**{k: float(row[k]) for k in spec.keys})
        r = ehpy.simulate(sc)
        for m in ehpy._core.SERVO_METRICS:
            assert r.metrics[m] == row[m] or (np.isnan(r.metrics[m]) and np.isnan(row[m])), (row["sample"], m)


def test_diverging_runs_keep_every_other_row():
    sc = ehpy.Scenario.builtin("paper").replace(**SHORT)
    beta = np.array([1.8e9, -1.0, 1.8e9, 1.8e9, 2.0e9])
    k1 = np.array([350.0, 350.0, 1e12, 350.0, 350.0])
    b = ehpy.simulate_batch(sc, {"plant.beta_e": beta, "controller.k1": k1})
    assert list(b.status) == [0, 3, 1, 0, 0]
    assert 1 in b.invalid and 0 < b.metrics["t_stop"][2] < 0.4
    good = ehpy.simulate_batch(sc, {"plant.beta_e": beta[[0, 3, 4]], "controller.k1": k1[[0, 3, 4]]})
    assert b.metrics[[0, 3, 4]].tolist() == good.metrics.tolist()


def test_study_with_failing_samples(tmp_path):
    d = small(n=10, sampler="random", output={"envelope": 4, "plots": True})
    d["vary"] = {"controller.k1": {"dist": "choice", "values": [350.0, 1e12], "weights": [2.0, 1.0]},
                 "plant.m": {"dist": "uniform", "low": 8.0, "high": 12.0}}
    res = run(d, tmp_path)
    df = res.metrics
    bad = df["controller.k1"] == 1e12
    assert bad.any() and (~bad).any()
    assert (df.loc[bad, "status"] == 1).all() and (df.loc[~bad, "status"] == 0).all()
    assert np.isfinite(df.loc[~bad, "rmse_e"]).all()
    # the good rows are the numbers of a batch that never saw the bad ones
    spec = res.spec
    for c in spec.controllers:
        rows = df[(df["controller"] == c) & ~bad]
        b = ehpy.simulate_batch(spec.scenarios[c], {"controller.k1": rows["controller.k1"].to_numpy(),
                                                    "plant.m": rows["plant.m"].to_numpy()})
        np.testing.assert_array_equal(b.metrics["rmse_e"], rows["rmse_e"].to_numpy())
    n_bad = int(bad.sum() // 2)
    assert f"| backstepping-dob | 10 | {n_bad} |" in res.summary
    assert {p.name for p in res.out.plots} == {"envelope.png", "ecdf.png", "scatter.png"}


# ---------------------------------------------------------------------------------------------
# outputs, trajectories, resume


def test_outputs_and_columns(tmp_path):
    d = small(n=6, output={"envelope": 3, "plots": True})
    res = run(d, tmp_path)
    out = tmp_path / "out"
    for f in ("metrics.parquet", "summary.md", "study.json", "envelope.npz", "envelope.png", "ecdf.png",
              "scatter.png"):
        assert (out / f).is_file(), f
    assert not (out / "chunks").exists()
    df = pd.read_parquet(out / "metrics.parquet")
    assert list(df.columns) == ["sample", "controller", *res.spec.keys, *ehpy._core.SERVO_METRICS, "reason",
                                "dt_over_limit", "dt_limit"]
    assert list(df["sample"]) == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5]
    assert list(df["controller"][:2]) == ["backstepping-dob", "backstepping"]
    assert df["status"].dtype == np.int64
    pd.testing.assert_frame_equal(df, res.metrics)
    assert (out / "summary.md").read_text() == res.summary
    for head in ("## Failures", "## Metrics (p5 / p50 / p95)", "## Paired comparison against backstepping-dob"):
        assert head in res.summary
    # paired: the same parameters under both controllers
    piv = df.pivot(index="sample", columns="controller", values="plant.m")
    np.testing.assert_array_equal(piv["backstepping"], piv["backstepping-dob"])


def test_trajectories_keep_and_match_metrics_only(tmp_path):
    d = small(n=5, output={"keep": "trajectories", "stride": 4, "signals": ["u", "x3"]})
    res = run(d, tmp_path, "traj", chunk_size=2)
    tr = res.trajectories()
    assert set(tr) == {"t", "sample", "controller", "e", "u", "x3"}
    T = len(tr["t"])
    assert T == round(0.4 / (1e-5 * 10 * 4)) + 1
    assert tr["e"].shape == (10, T) and list(tr["sample"]) == list(res.metrics["sample"])
    sc = res.spec.scenarios["backstepping"].replace(**{k: float(res.metrics[k][3]) for k in res.spec.keys})
    r = ehpy.simulate(sc)
    np.testing.assert_array_equal(tr["e"][3], r["e"][::4])
    np.testing.assert_array_equal(tr["u"][3], r["u"][::4])
    # metrics do not depend on what is kept
    d2 = small(n=5)
    res2 = run(d2, tmp_path, "metrics")
    pd.testing.assert_frame_equal(res.metrics, res2.metrics)


def test_resume_completes_without_redoing_chunks(tmp_path, monkeypatch):
    d = small(n=48)
    whole = run(d, tmp_path, "whole", chunk_size=48).metrics
    calls = interrupt_chunk(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        run(d, tmp_path, chunk_size=16)
    out = tmp_path / "out"
    assert sorted(p.name for p in (out / "chunks").iterdir()) == ["rows-000000000-000000016.parquet",
                                                                  "rows-000000016-000000032.parquet"]
    assert not (out / "metrics.parquet").exists()
    with pytest.raises(ScenarioError, match="--resume"):
        run(d, tmp_path, chunk_size=16)
    calls.clear()
    res = run(d, tmp_path, chunk_size=32, resume=True)  # any chunk size completes it
    assert calls == [32]
    pd.testing.assert_frame_equal(res.metrics, whole, check_exact=True)
    # resuming a complete study runs nothing and gives the same tables
    calls.clear()
    again = run(d, tmp_path, resume=True)
    assert calls == [] and again.runs_this_call == 0
    pd.testing.assert_frame_equal(again.metrics, whole, check_exact=True)
    assert again.summary == res.summary


def test_resume_refuses_a_different_study(tmp_path):
    d = small(n=2)
    run(d, tmp_path)
    for other in (small(n=3), small(n=2, seed=8), small(n=2, set={"sim.t_end": 0.5})):
        with pytest.raises(ScenarioError, match="different study"):
            run(other, tmp_path, resume=True)
