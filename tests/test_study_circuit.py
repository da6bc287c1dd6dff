"""Monte-Carlo studies of circuit scenarios (docs/model.md, docs/studies.md): validation, rows against single
runs, closed-form steady states, envelope, trajectories, resume, Dask, the built-in study.

Independent checks: each row equals ``ehpy.simulate`` of the scenario replaced with that row's
values (exactly); steady states p1 = p3 = Q/C2 and x = Ac·Q/(C2·K) per row; the initial pump
pressure max_p1 = Q/C2 of hydcyl4 (valves closed at t = 0); envelope bands are the percentiles
of single runs' p1(t) and x(t); sampled values stay inside the nominal ± rel range read from the
resolved scenario.
"""

import copy

import ehpy
import numpy as np
import pandas as pd
import pytest
from ehpy import cli
from ehpy import study as st
from ehpy.errors import ScenarioError
from study_helpers import assert_refused_before_work, interrupt_chunk, merged, run

# hydcyl4 to just past the flow drop at 0.05 s: 6000 steps a run
SHORT = {"sim.t_end": 0.06}


def circ(n=6, **over):
    d = {
        "scenario": "hydcyl4", "n": n, "seed": 5, "sampler": "lhs",
        "set": dict(SHORT),
        "vary": {
            "cylinder[2].k": {"dist": "uniform", "rel": 0.3},
            "cylinder[4].beta": {"dist": "loguniform", "low": 3e5, "high": 3e6},
            "pump.c2": {"dist": "uniform", "rel": 0.3},
            "pump.q_scale": {"dist": "uniform", "low": 0.8, "high": 1.2},
        },
        "output": {"envelope": 0, "plots": False},
    }
    return merged(d, over)


def _same_metrics(row, metrics):
    for m, v in metrics.items():
        assert v == row[m] or (np.isnan(v) and np.isnan(row[m])), (row["sample"], m, v, row[m])


# ---------------------------------------------------------------------------------------------
# rows against single runs, closed forms


def test_rows_equal_single_simulate(tmp_path):
    res = run(circ(n=5), tmp_path, threads=2)
    spec, df = res.spec, res.metrics
    one = ehpy.simulate(spec.scenario)
    assert list(df.columns) == ["sample", "controller", *spec.keys, *one.metrics, "reason", "dt_over_limit",
                                "dt_limit"]
    assert list(df["sample"]) == list(range(5)) and set(df["controller"]) == {"circuit"}
    assert df["status"].dtype == np.int64 and (df["status"] == 0).all()
    for _, row in df.iterrows():
        sc = spec.scenario.replace(**{k: float(row[k]) for k in spec.keys})
        _same_metrics(row, ehpy.simulate(sc).metrics)


def test_steady_state_metrics_match_the_closed_form(tmp_path):
    d = {"scenario": "hydcyl", "n": 12, "seed": 1, "sampler": "sobol",
         "set": {"sim.t_end": 0.4, "pump.flow": 0.005, "valve.area": 1e-4},
         "vary": {"pump.c2": {"dist": "uniform", "rel": 0.5}, "cylinder[1].k": {"dist": "uniform", "rel": 0.3},
                  "cylinder[1].ac": {"dist": "uniform", "rel": 0.3}},
         "output": {"envelope": 0, "plots": False}}
    df = run(d, tmp_path).metrics
    q, c2, k, ac = 0.005, df["pump.c2"], df["cylinder[1].k"], df["cylinder[1].ac"]
    assert (df["status"] == 0).all() and c2.nunique() == 12
    np.testing.assert_allclose(df["final_p1"], q / c2, rtol=1e-9, atol=0)
    np.testing.assert_allclose(df["final_p3_1"], q / c2, rtol=1e-9, atol=0)
    np.testing.assert_allclose(df["final_x_1"], ac * q / (c2 * k), rtol=1e-9, atol=0)


def test_initial_pump_pressure_is_q_over_c2(tmp_path):
    """hydcyl4 starts with every valve closed, so p1(0) = Q·q_scale/C2 is the run's peak."""
    df = run(circ(n=8), tmp_path).metrics
    np.testing.assert_allclose(df["max_p1"], 0.005 * df["pump.q_scale"] / df["pump.c2"], rtol=1e-12, atol=0)


# ---------------------------------------------------------------------------------------------
# validation


def test_sampler_honours_bounds_and_nominals_of_the_resolved_scenario():
    d = circ(n=400, sampler="random", set={**SHORT, "valve.c1": 4e-8, "cylinder[3].k": 1e5})
    d["vary"] = {
        "cylinder[2].c1": {"dist": "uniform", "rel": 0.5},      # inherits [valve] c1 = 4e-8 after [set]
        "cylinder[3].ac": {"dist": "uniform", "rel": 0.25},     # 4e-3 in hydcyl4
        "cylinder[1].beta": {"dist": "normal", "rel": 0.1, "low": 5e8, "high": 9e8},
        "pump.q_scale": {"dist": "uniform", "rel": 0.2},        # nominal 1
        "cylinder[4].beta": {"dist": "loguniform", "low": 3e5, "high": 3e6},
    }
    spec = st.load_study(d)
    assert spec.scenario.resolved["cylinder"][2]["k"] == 1e5
    x = dict(zip(spec.keys, spec.samples().T))
    lo_hi = {"cylinder[2].c1": (2e-8, 6e-8), "cylinder[3].ac": (3e-3, 5e-3), "cylinder[1].beta": (5e8, 9e8),
             "pump.q_scale": (0.8, 1.2), "cylinder[4].beta": (3e5, 3e6)}
    for k, (lo, hi) in lo_hi.items():
        assert lo <= x[k].min() and x[k].max() <= hi, k
        assert x[k].min() < lo + 0.05 * (hi - lo) and x[k].max() > hi - 0.05 * (hi - lo), k  # fills the range
    assert spec.vary[0].params == pytest.approx({"low": 2e-8, "high": 6e-8, "rel": 0.5}, rel=1e-15)
    assert abs(x["cylinder[1].beta"].mean() / 7e8 - 1) < 0.02
    hold = st.load_study({"scenario": "hydrod", "n": 2, "vary": {"cylinder[1].p3_0": {"dist": "uniform",
                                                                                       "rel": 0.1}}})
    assert hold.vary[0].nominal == pytest.approx(9.81 * 2500 / (2 * 1e-3), rel=1e-15)


BAD = [
    ({"vary": {"cylinder[5].k": {"dist": "uniform", "rel": 0.1}}}, 'vary."cylinder[5].k"'),
    ({"vary": {"plant.m": {"dist": "uniform", "rel": 0.1}}}, 'vary."plant.m"'),
    ({"vary": {"cylinder.k": {"dist": "uniform", "rel": 0.1}}}, 'vary."cylinder.k"'),
    ({"vary": {"pump.flow": {"dist": "uniform", "rel": 0.1}}}, 'vary."pump.flow"'),
    ({"vary": {"noise.seed": {"dist": "choice", "values": [1.0]}}}, 'vary."noise.seed"'),
    ({"vary": {"cylinder[1].k": {"dist": "uniform", "low": -1.0, "high": 1e4}}}, 'vary."cylinder[1].k".low'),
    ({"vary": {"pump.q_scale": {"dist": "normal", "mean": 0.1, "std": 0.5}}}, 'vary."pump.q_scale"'),
    ({"controllers": ["backstepping"]}, "controllers"),
    ({"output": {"signals": ["x_9"]}}, "output.signals"),
    ({"output": {"signals": ["e"]}}, "output.signals"),
    ({"set": {"cylinder[7].k": 1.0}}, "cylinder[7].k"),
    ({"set": {"cylinder[1].kk": 1.0}}, "cylinder[1].kk"),
]


@pytest.mark.parametrize("over,key", BAD, ids=[k for _, k in BAD])
def test_bad_circuit_studies_are_refused_before_work(tmp_path, over, key):
    d = circ()
    d.update(over)
    assert_refused_before_work(d, tmp_path, key)


def test_cli_bad_key_and_controllers_exit_2_with_one_line(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text('scenario = "hydcyl4"\nn = 2\n[vary]\n"cylinder[9].beta" = { dist = "uniform", rel = 0.1 }\n')
    assert cli.main(["montecarlo", str(f), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    # the file, the key, the value and the allowed keys
    assert str(f) in err and 'vary."cylinder[9].beta"' in err and "rel" in err
    assert "cylinder[4].beta" in err and "pump.q_scale" in err
    f.write_text('scenario = "hydcyl"\nn = 2\ncontrollers = ["pid"]\n')
    assert cli.main(["montecarlo", str(f), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "controllers" in err and "pid" in err and "no controller" in err
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------------------------
# outputs: summary, envelope, plots, trajectories


def test_outputs_summary_and_envelope_against_single_runs(tmp_path):
    res = run(circ(n=6, output={"envelope": 4, "plots": True}), tmp_path)
    out = tmp_path / "out"
    for f in ("metrics.parquet", "summary.md", "study.json", "envelope.npz", "envelope.png", "ecdf.png",
              "scatter.png"):
        assert (out / f).is_file(), f
    pd.testing.assert_frame_equal(pd.read_parquet(out / "metrics.parquet"), res.metrics)
    s = res.summary
    assert "## Failures" in s and "## Metrics" in s and "Paired" not in s
    assert "| 6 | 0 | 0.0 % |" in s
    line = next(x for x in s.splitlines() if x.startswith("| final_x_3 [m] |"))
    p5, p50, p95 = np.percentile(res.metrics["final_x_3"], (5, 50, 95))
    assert line == f"| final_x_3 [m] | {p5:.4g} | {p50:.4g} | {p95:.4g} |"
    # the envelope: p1(t) and x_1(t) of the first 4 samples, as single runs give them
    runs = [ehpy.simulate(res.spec.scenario.replace(**{k: float(row[k]) for k in res.spec.keys}))
            for _, row in res.metrics.iloc[:4].iterrows()]
    with np.load(out / "envelope.npz") as z:
        np.testing.assert_array_equal(z["p1"], np.stack([r["p1"] for r in runs]))
        np.testing.assert_array_equal(z["x_1"], np.stack([r["x"][:, 0] for r in runs]))
        np.testing.assert_array_equal(z["t"], runs[0].t)
    # a rerun of the same directory reuses the cached envelope
    again = run(circ(n=6, output={"envelope": 4, "plots": False}), tmp_path, resume=True)
    assert again.runs_this_call == 0 and again.out.envelope == out / "envelope.npz"


def test_trajectories_match_single_runs(tmp_path):
    d = circ(n=3, output={"keep": "trajectories", "stride": 2, "signals": ["p3_2", "q_pump"]})
    res = run(d, tmp_path, chunk_size=2)
    tr = res.trajectories()
    assert set(tr) == {"t", "sample", "controller", "p1", "x_1", "p3_2", "q_pump"}
    for i, row in res.metrics.iterrows():
        r = ehpy.simulate(res.spec.scenario.replace(**{k: float(row[k]) for k in res.spec.keys}))
        np.testing.assert_array_equal(tr["p1"][i], r["p1"][::2])
        np.testing.assert_array_equal(tr["x_1"][i], r["x"][::2, 0])
        np.testing.assert_array_equal(tr["p3_2"][i], r["p3"][::2, 1])
        np.testing.assert_array_equal(tr["q_pump"][i], r["q_pump"][::2])
    pd.testing.assert_frame_equal(res.metrics, run(circ(n=3), tmp_path, "m").metrics, check_exact=True)


def test_hydrod_study_envelope_is_p1_and_z(tmp_path):
    d = {"scenario": "hydrod", "n": 2, "seed": 3, "set": {"sim.t_end": 0.01},
         "vary": {"rod.m": {"dist": "uniform", "rel": 0.1}}, "output": {"envelope": 2, "plots": True}}
    res = run(d, tmp_path)
    assert res.spec.envelope_signals == ["p1", "z"]
    r = ehpy.simulate(res.spec.scenario.replace(**{"rod.m": float(res.metrics["rod.m"][1])}))
    _same_metrics(res.metrics.iloc[1], r.metrics)
    with np.load(res.out.envelope) as z:
        np.testing.assert_array_equal(z["z"][1], r["z"])
    assert {p.name for p in res.out.plots} == {"envelope.png", "ecdf.png", "scatter.png"}


# ---------------------------------------------------------------------------------------------
# resume, Dask, the built-in study


def test_resume_after_a_partial_run_gives_the_whole_table(tmp_path, monkeypatch):
    d = circ(n=12)
    whole = run(d, tmp_path, "whole", chunk_size=12).metrics
    calls = interrupt_chunk(monkeypatch, 2)  # the second chunk is interrupted, once
    with pytest.raises(KeyboardInterrupt):
        run(d, tmp_path, chunk_size=4)
    out = tmp_path / "out"
    assert [p.name for p in (out / "chunks").iterdir()] == ["rows-000000000-000000004.parquet"]
    calls.clear()
    res = run(d, tmp_path, chunk_size=5, resume=True)
    assert calls == [4, 5, 10]
    pd.testing.assert_frame_equal(res.metrics, whole, check_exact=True)
    other = copy.deepcopy(d)
    other["vary"]["pump.c2"]["rel"] = 0.2
    with pytest.raises(ScenarioError, match="different study"):
        run(other, tmp_path, resume=True)


def test_dask_cluster_gives_the_local_table(tmp_path):
    distributed = pytest.importorskip("distributed")
    d = circ(n=8, output={"envelope": 3, "plots": False})
    local = run(d, tmp_path, "local", chunk_size=3)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        remote = run(d, tmp_path, "remote", client=cluster.scheduler_address, chunk_size=3)
    pd.testing.assert_frame_equal(remote.metrics, local.metrics, check_exact=True)
    assert remote.summary == local.summary
    with np.load(local.out.envelope) as a, np.load(remote.out.envelope) as b:
        np.testing.assert_array_equal(a["x_1"], b["x_1"])


def test_builtin_circuit_study_is_listed_and_validates():
    assert "hydcyl4-robustness" in st.builtin_study_names()
    spec = st.load_study("hydcyl4-robustness")
    assert spec.circuit and spec.controllers == ["circuit"] and spec.n == 256 and spec.sampler == "sobol"
    assert set(spec.keys) == {"pump.c2", "cylinder[1].k", "cylinder[2].k", "cylinder[3].k", "cylinder[1].beta",
                              "cylinder[4].beta"}
    assert spec.vary[1].params["low"] == pytest.approx(3.5e4) and spec.vary[1].params["high"] == pytest.approx(6.5e4)
    assert spec.envelope_signals == ["p1", "x_1"]
