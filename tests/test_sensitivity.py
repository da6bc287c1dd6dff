"""Global sensitivity of a study (``[sensitivity]``): Sobol (Saltelli) and Morris designs run as a
study, indices, failures, resume, circuits, the Python API.

Independent checks: the design is SALib's own ``sample`` mapped through each key's bounds; the
indices are SALib's own ``analyze`` of the metric table the study wrote; a key the model cannot
see (the Levant gain with measured velocity) has ST = 0; kv, whose mismatch the DOB has to
absorb, ranks first for the paper's controller.
"""

import copy

import ehpy
import numpy as np
import pandas as pd
import pytest
from ehpy import study as st
from ehpy.errors import ScenarioError
from ehpy.study import sensitivity as gsa
from SALib.analyze import morris as morris_analyze
from SALib.analyze import sobol as sobol_analyze
from SALib.sample import morris as morris_sample
from SALib.sample import sobol as sobol_sample
from study_helpers import interrupt_chunk, run

BOUNDS = {"plant.kv": (1.33e-5 * 0.8, 1.33e-5 * 1.2), "plant.m": (5.0, 30.0), "controller.levant_l": (20.0, 80.0)}


def sens_study(n=8, method="sobol", **sens):
    return {
        "scenario": "paper", "n": n, "seed": 11, "controllers": ["backstepping-dob"],
        "set": {"sim.t_end": 0.3, "sim.t_skip": 0.1, "controller.velocity": "measured"},
        "vary": {k: {"dist": "uniform", "low": lo, "high": hi} for k, (lo, hi) in BOUNDS.items()},
        "sensitivity": {"method": method, "metrics": ["rmse_e", "max_abs_e"], **sens},
        "output": {"envelope": 0, "plots": False},
    }


def problem():
    return {"num_vars": 3, "names": list(BOUNDS), "bounds": [list(b) for b in BOUNDS.values()]}


@pytest.fixture(scope="module")
def sobol_run(tmp_path_factory):
    d = sens_study()
    d["output"]["plots"] = True
    return st.run_study(d, out=tmp_path_factory.mktemp("sobol") / "out", progress=False)


def test_saltelli_design_is_salibs_sample_and_has_n_2d_plus_2_runs(sobol_run):
    df = sobol_run.metrics
    assert len(df) == 8 * (2 * 3 + 2)
    x = sobol_sample.sample(problem(), 8, calc_second_order=True, seed=11)
    np.testing.assert_allclose(df[list(BOUNDS)].to_numpy(), x, rtol=1e-12)


def test_sobol_indices_equal_salib_analyze_of_the_table(sobol_run):
    df = sobol_run.metrics
    table = pd.read_parquet(sobol_run.out.dir / "sensitivity.parquet")
    assert list(table.columns[:7]) == ["controller", "metric", "key", "S1", "S1_conf", "ST", "ST_conf"]
    for m in ("rmse_e", "max_abs_e"):
        ref = sobol_analyze.analyze(problem(), df[m].to_numpy(), calc_second_order=True, num_resamples=200,
                                    seed=11)
        sub = table[table["metric"] == m].set_index("key").loc[list(BOUNDS)]
        for col in ("S1", "S1_conf", "ST", "ST_conf"):
            np.testing.assert_allclose(sub[col].to_numpy(), ref[col], rtol=1e-12, atol=1e-15)
    assert (table["failed"] == 0).all() and (table["runs"] == 64).all()


def test_a_key_that_cannot_matter_has_st_zero_and_kv_ranks_first(sobol_run):
    table = pd.read_parquet(sobol_run.out.dir / "sensitivity.parquet")
    for m in ("rmse_e", "max_abs_e"):
        sub = table[table["metric"] == m].set_index("key")
        # velocity is measured, so the differentiator's gain never enters the loop
        assert abs(sub.loc["controller.levant_l", "ST"]) < 1e-9
        assert abs(sub.loc["controller.levant_l", "S1"]) < 1e-9
        assert gsa.ranked(table, "backstepping-dob", m)[0] == "plant.kv"
        assert sub.loc["plant.kv", "ST"] > 1e3 * abs(sub.loc["plant.m", "ST"])


def test_outputs_report_and_bar_chart(sobol_run):
    text = (sobol_run.out.dir / "sensitivity.md").read_text()
    assert "Saltelli design, 8 base samples × 8 = 64 runs" in text
    assert "| backstepping-dob | 64 | 0 | — |" in text
    assert "## backstepping-dob: rmse_e" in text
    assert any(p.name == "sensitivity.png" for p in sobol_run.out.plots)
    assert (sobol_run.out.dir / "sensitivity.png").stat().st_size > 10_000


def test_morris_indices_equal_salib_analyze_and_rank_kv_first(tmp_path):
    res = run(sens_study(n=6, method="morris"), tmp_path)
    df = res.metrics
    assert len(df) == 6 * (3 + 1)
    grid = morris_sample.sample({**problem(), "bounds": [[0, 1]] * 3}, 6, num_levels=4, seed=11)
    # levels 0, 1/3, 2/3, 1 are the medians of four equal-probability strata: 1/8, 3/8, 5/8, 7/8
    lo, hi = np.array([b[0] for b in BOUNDS.values()]), np.array([b[1] for b in BOUNDS.values()])
    u = (np.rint(grid * 3) * 2 + 1) / 8
    np.testing.assert_allclose(df[list(BOUNDS)].to_numpy(), lo + u * (hi - lo), rtol=1e-12)
    table = pd.read_parquet(res.out.dir / "sensitivity.parquet")
    assert {"mu_star", "mu_star_conf", "sigma"} <= set(table.columns)
    for m in ("rmse_e", "max_abs_e"):
        ref = morris_analyze.analyze({**problem(), "bounds": [[0, 1]] * 3}, grid, df[m].to_numpy(),
                                     num_resamples=200, num_levels=4, seed=11)
        sub = table[table["metric"] == m].set_index("key").loc[list(BOUNDS)]
        for col in ("mu_star", "mu_star_conf", "sigma"):
            np.testing.assert_allclose(sub[col].to_numpy(), ref[col], rtol=1e-12, atol=1e-20)
        assert gsa.ranked(table, "backstepping-dob", m, by="mu_star")[0] == "plant.kv"
        assert sub.loc["controller.levant_l", "mu_star"] == 0.0


def test_failed_runs_are_counted_and_block_the_indices(tmp_path):
    d = sens_study(n=4)
    d["controllers"] = ["backstepping-dob", "backstepping"]
    # k1 up to 1e6 makes some runs of the paper's loop diverge (status 1) at dt = 1e-5
    d["vary"]["controller.k1"] = {"dist": "loguniform", "low": 1e2, "high": 1e6}
    res = run(d, tmp_path)
    table = pd.read_parquet(res.out.dir / "sensitivity.parquet")
    text = (res.out.dir / "sensitivity.md").read_text()
    for c in ("backstepping-dob", "backstepping"):
        rows = res.metrics[res.metrics["controller"] == c]
        bad = int(((rows["status"] != 0) | ~np.isfinite(rows["rmse_e"])).sum())
        sub = table[table["controller"] == c]
        assert (sub["failed"] == bad).all() and (sub["runs"] == len(rows)).all()
        if bad:
            assert sub[["S1", "ST"]].isna().all().all()
            assert f"Not computed: {bad} of {len(rows)} runs failed." in text
        else:
            assert sub[["S1", "ST"]].notna().all().all()
    assert (table["failed"] > 0).any(), "the study was meant to hold failed runs"


def test_resume_and_a_different_design_is_refused(tmp_path, monkeypatch):
    d = sens_study(n=4)
    whole = run(d, tmp_path, "whole", chunk_size=32)
    interrupt_chunk(monkeypatch, 2)
    with pytest.raises(KeyboardInterrupt):
        run(d, tmp_path, chunk_size=10)
    monkeypatch.undo()
    res = run(d, tmp_path, chunk_size=7, resume=True)
    pd.testing.assert_frame_equal(res.metrics, whole.metrics, check_exact=True)
    a = pd.read_parquet(whole.out.dir / "sensitivity.parquet")
    b = pd.read_parquet(res.out.dir / "sensitivity.parquet")
    pd.testing.assert_frame_equal(a, b, check_exact=True)
    other = copy.deepcopy(d)
    other["sensitivity"]["second_order"] = False
    with pytest.raises(ScenarioError, match="different study"):
        run(other, tmp_path, resume=True)


def test_circuit_study_gets_indices(tmp_path):
    d = {"scenario": "hydcyl4", "n": 4, "seed": 2, "set": {"sim.t_end": 0.06},
         "vary": {"pump.c2": {"dist": "uniform", "rel": 0.3}, "cylinder[2].k": {"dist": "uniform", "rel": 0.3}},
         "sensitivity": {"metrics": ["max_p1"], "second_order": False},
         "output": {"envelope": 0, "plots": False}}
    res = run(d, tmp_path)
    assert len(res.metrics) == 4 * (2 + 2)
    table = pd.read_parquet(res.out.dir / "sensitivity.parquet")
    ref = sobol_analyze.analyze({"num_vars": 2, "names": ["a", "b"], "bounds": [[0, 1]] * 2},
                                res.metrics["max_p1"].to_numpy(), calc_second_order=False, num_resamples=200,
                                seed=2)
    np.testing.assert_allclose(table["ST"].to_numpy(), ref["ST"], rtol=1e-12)
    assert set(table["controller"]) == {"circuit"}


def test_python_api_returns_the_table(tmp_path, sobol_run):
    t1 = ehpy.sensitivity(sobol_run)
    t2 = pd.read_parquet(sobol_run.out.dir / "sensitivity.parquet")
    pd.testing.assert_frame_equal(t1, t2, check_exact=True)
    d = sens_study(n=4)
    del d["sensitivity"]
    t3 = ehpy.sensitivity(d, tmp_path / "api", progress=False, method="morris", metrics=["rmse_e"])
    assert set(t3["metric"]) == {"rmse_e"} and "mu_star" in t3.columns


def test_a_study_file_with_a_python_law_finds_it_beside_itself_from_any_folder(tmp_path, monkeypatch):
    # the law's path is relative to the study file, also when ehpy.sensitivity changes [sensitivity]
    from ehpy._toml import dumps
    d = sens_study(n=2)
    d["controllers"] = ["laws.py:pd"]
    d["set"]["sim.control_period"] = 1e-4
    del d["sensitivity"]
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "laws.py").write_text("def pd(t, meas, ref, state):\n    return 500.0 * (ref['yd'] - meas['y'])\n")
    (tmp_path / "s" / "study.toml").write_text(dumps(d))
    monkeypatch.chdir(tmp_path)
    t = ehpy.sensitivity("s/study.toml", tmp_path / "o", progress=False, method="morris", metrics=["rmse_e"])
    assert len(t) == 3 and t["controller"].str.endswith("laws.py:pd").all() and (t["failed"] == 0).all()


@pytest.mark.parametrize("sens, key", [
    ({"method": "fast"}, "sensitivity.method"),
    ({"metrics": ["rmse"]}, "sensitivity.metrics"),
    ({"levels": 3}, "sensitivity.levels"),
    ({"bogus": 1}, "sensitivity.bogus"),
])
def test_bad_sensitivity_tables_are_refused(tmp_path, sens, key):
    d = sens_study()
    d["sensitivity"] = sens
    with pytest.raises(ScenarioError) as ei:
        st.run_study(d, out=tmp_path / "out", progress=False)
    assert key in str(ei.value) and "\n" not in str(ei.value)
    assert not (tmp_path / "out").exists()


def test_builtin_sensitivity_study_validates():
    spec = st.load_study("sensitivity")
    assert spec.sensitivity is not None and spec.n == spec.sensitivity.rows


def test_dask_cluster_gives_the_local_indices(tmp_path):
    distributed = pytest.importorskip("distributed")
    d = sens_study(n=4, method="morris")
    local = run(d, tmp_path, "local", chunk_size=5)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        remote = run(d, tmp_path, "remote", client=cluster.scheduler_address, chunk_size=5)
    pd.testing.assert_frame_equal(pd.read_parquet(remote.out.dir / "sensitivity.parquet"),
                                  pd.read_parquet(local.out.dir / "sensitivity.parquet"), check_exact=True)
