"""Rare failures (``[reliability]`` in a study): the estimators against exact probabilities.

Independent checks: limit states in standard normal space whose failure probability follows
exactly from the distributions (a linear one, p = Phi(-beta); the chi-square tail of a sphere; a
parabola by quadrature): over 20 fixed seeds at least 16 of the 95 % intervals contain the exact
p, at p = 1e-4 and 1e-6, and plain Monte Carlo at 1e-2. Then a tiny real study: its estimate
against a plain Monte-Carlo reference of many more runs, a killed estimate resumed to the same
answer, and Dask giving the local answer.
"""

import json
import math

import ehpy
import numpy as np
import pytest
from ehpy import _toml, cli
from ehpy import study as st
from ehpy.study import reliability as rel
from scipy import integrate, stats
from study_helpers import interrupt_chunk

SEEDS = range(20)


def linear(d, p):
    """g = a·u - beta (|a| = 1): the event a·u > beta has p = Phi(-beta) exactly."""
    beta = stats.norm.isf(p)
    a = np.ones(d) / math.sqrt(d)
    return lambda U, stage: U @ a - beta


def sphere(d, p):
    """The event |u|^2 > c: p = chi2(d).sf(c) exactly (no design point: every direction is one)."""
    c = stats.chi2.isf(p, d)
    return lambda U, stage: np.sum(U * U, axis=1) - c


def parabola(b, k):
    """The event u1 > b + k (u2^2 - 1); p by quadrature over u2 (to 1e-12)."""
    p = integrate.quad(lambda x: stats.norm.pdf(x) * stats.norm.sf(b + k * (x * x - 1)), -np.inf, np.inf,
                       epsabs=1e-16, epsrel=1e-12)[0]
    return (lambda U, stage: U[:, 0] - (b + k * (U[:, 1] ** 2 - 1))), p


def coverage(method, g, d, p, n, budget, target_cov):
    hits, ests = 0, []
    for seed in SEEDS:
        e = rel.estimate(method, g, d, n, budget, target_cov, seed)
        assert e.complete and e.runs <= budget
        hits += e.ci[0] <= p <= e.ci[1]
        ests.append(e.p)
    return hits, np.array(ests)


@pytest.mark.parametrize("p", [1e-4, 1e-6])
def test_subset_intervals_cover_a_linear_limit_state(p):
    hits, ests = coverage("subset", linear(4, p), 4, p, 2000, 100000, 10.0)
    assert hits >= 16, hits
    assert abs(np.mean(ests) / p - 1) < 0.2


def test_subset_intervals_cover_the_chi_square_tail_at_1e_6():
    hits, _ests = coverage("subset", sphere(3, 1e-6), 3, 1e-6, 2000, 100000, 10.0)
    assert hits >= 16, hits


@pytest.mark.parametrize("p", [1e-4, 1e-6])
def test_form_is_intervals_cover_a_linear_limit_state_and_find_its_design_point(p):
    g = linear(3, p)
    hits, _ = coverage("form-is", g, 3, p, 500, 20000, 0.1)
    assert hits >= 16, hits
    e = rel.estimate("form-is", g, 3, 500, 20000, 0.1, 0)
    assert e.beta == pytest.approx(stats.norm.isf(p), rel=1e-3)
    np.testing.assert_allclose(e.design_u, np.full(3, stats.norm.isf(p) / math.sqrt(3)), rtol=1e-3)
    assert e.p_form == pytest.approx(p, rel=1e-2)


def test_form_is_intervals_cover_a_curved_limit_state():
    g, p = parabola(3.9, 0.3)
    assert 5e-5 < p < 2e-4
    hits, _ = coverage("form-is", g, 2, p, 500, 20000, 0.1)
    assert hits >= 16, hits
    e = rel.estimate("form-is", g, 2, 500, 20000, 0.1, 0)
    assert e.p_form > 1.2 * p  # the tangent plane overestimates a convex safe side; IS corrects it


def test_plain_mc_intervals_cover_1e_2():
    hits, _ests = coverage("mc", linear(2, 1e-2), 2, 1e-2, 1000, 30000, 0.1)
    assert hits >= 16, hits


def test_subset_needs_far_fewer_runs_than_plain_sampling_at_1e_6():
    # about 2e4 runs for a CoV of 0.2-0.3; plain sampling would need 1e8 runs for the same
    ests, runs, covs = [], [], []
    for seed in range(30):
        e = rel.estimate("subset", linear(4, 1e-6), 4, 3600, 30000, 10.0, 100 + seed)
        ests.append(e.p)
        runs.append(e.runs)
        covs.append(e.cov)
    assert max(runs) <= 25000
    spread = np.std(ests) / 1e-6
    assert 0.1 < spread < 0.4 and 0.1 < np.mean(covs) < 0.35


def test_no_event_is_loud_and_bounded():
    e = rel.estimate("mc", linear(2, 1e-9), 2, 500, 1000, 0.1, 0)
    assert e.p == 0 and e.events == 0 and e.ci[1] == pytest.approx(1 - 0.025 ** (1 / 1000), rel=1e-9)
    assert "not 0" in e.notes[0]
    e = rel.estimate("subset", linear(2, 1e-9), 2, 100, 400, 10.0, 0)
    assert not e.complete and e.p is None and "budget" in e.notes[0]


def test_a_failed_run_is_an_event():
    m = rel.Method("subset", "max_abs_e", "above", 1e-3, 0.1, 100, 0.1, 10, 0)
    y = m.y(np.array([2e-3, 5e-4, np.nan, 1e-4]), np.array([0, 0, 0, 1]))
    assert list(y > 0) == [True, False, True, True]
    b = rel.Method("subset", "max_abs_e", "below", 1e-3, 0.1, 100, 0.1, 10, 0)
    assert list(b.y(np.array([2e-3, 5e-4]), np.array([0, 0])) > 0) == [False, True]


def test_standard_normal_map_is_each_marginals_inverse_cdf():
    spec = st.load_study({"scenario": "paper", "n": 10, "vary": {
        "plant.m": {"dist": "uniform", "low": 5.0, "high": 30.0},
        "plant.kv": {"dist": "lognormal", "median": 1.33e-5, "sigma": 0.1},
        "plant.beta_e": {"dist": "normal", "mean": 1.8e9, "std": 1e8, "low": 1.5e9}},
        "reliability": {"event": {"metric": "max_abs_e", "above": 1e-3}}})
    u = np.array([[-1.0, 2.0, 0.5], [6.0, -7.0, -3.0]])
    x = rel.to_values(spec.vary, u)
    np.testing.assert_allclose(x[:, 0], 5 + 25 * stats.norm.cdf(u[:, 0]), rtol=1e-12)
    np.testing.assert_allclose(x[:, 1], 1.33e-5 * np.exp(0.1 * u[:, 1]), rtol=1e-12)
    tn = stats.truncnorm((1.5e9 - 1.8e9) / 1e8, np.inf, loc=1.8e9, scale=1e8)
    np.testing.assert_allclose(x[:, 2], tn.ppf(stats.norm.cdf(u[:, 2])), rtol=1e-10)


# ----------------------------------------------------------------------------------------------
# a real study


def tiny(method="subset", **rel_table):
    r = {"event": {"metric": "max_abs_e", "above": 6.6e-4}, "method": method, "target_cov": 5.0, "budget": 400}
    r.update(rel_table)
    return {
        "scenario": "paper", "n": 100, "seed": 3, "controllers": ["backstepping-dob"], "chunk_size": 50,
        "set": {"sim.t_end": 0.3, "sim.t_skip": 0.1},
        "vary": {"plant.kv": {"dist": "normal", "rel": 0.1}, "plant.m": {"dist": "uniform", "low": 5.0, "high": 30.0}},
        "reliability": r,
        "output": {"plots": False},
    }


def test_a_tiny_real_study_agrees_with_plain_sampling_and_resumes_to_the_same_answer(tmp_path, monkeypatch):
    whole = st.run_study(tiny(), out=tmp_path / "whole", progress=False)
    e = whole.reliability["controllers"]["backstepping-dob"]
    assert e["p_f"] is not None and e["runs"] <= 400 and len(e["levels"]) >= 2
    # the reference: plain sampling of the same distributions, 4000 runs apart
    rng = np.random.default_rng(12345)
    kv = 1.33e-5 * (1 + 0.1 * rng.standard_normal(4000))
    m = rng.uniform(5.0, 30.0, 4000)
    sc = st.load_study(tiny()).scenarios["backstepping-dob"]
    y = ehpy.simulate_batch(sc, {"plant.kv": kv, "plant.m": m}).metrics["max_abs_e"]
    p_ref = float(np.mean(y > 6.6e-4))
    assert 0.003 < p_ref < 0.03
    assert e["ci95"][0] <= p_ref <= e["ci95"][1], (e, p_ref)
    # rows: every run the estimator made, with its stage and whether it is in the event
    df = whole.metrics
    assert len(df) == e["runs"] and set(df["stage"]) >= {"rep 0 level 0", "rep 0 level 1"}
    last = df[df["stage"] == df["stage"].iloc[-1]]
    assert (last["event"] == (last["max_abs_e"] > 6.6e-4)).all()
    text = (tmp_path / "whole" / "reliability.json").read_text()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"not strict JSON: {c}"))
    assert (tmp_path / "whole" / "reliability.md").read_text().count("| backstepping-dob |") == 1
    # killed in its third chunk, then resumed: the same answer, without redoing what finished
    interrupt_chunk(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        st.run_study(tiny(), out=tmp_path / "killed", progress=False)
    assert len(list((tmp_path / "killed" / "chunks").iterdir())) == 2
    again = st.run_study(tiny(), out=tmp_path / "killed", progress=False, resume=True)
    assert again.runs_this_call == e["runs"] - 100
    r = again.reliability["controllers"]["backstepping-dob"]
    assert r["p_f"] == e["p_f"] and r["cov"] == e["cov"] and r["runs"] == e["runs"]


def test_dask_gives_the_local_estimate(tmp_path):
    distributed = pytest.importorskip("distributed")
    local = st.run_study(tiny(budget=300), out=tmp_path / "local", progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        remote = st.run_study(tiny(budget=300), out=tmp_path / "remote", progress=False,
                              client=cluster.scheduler_address)
    a = local.reliability["controllers"]["backstepping-dob"]
    b = remote.reliability["controllers"]["backstepping-dob"]
    assert a["p_f"] == b["p_f"] and a["cov"] == b["cov"] and a["levels"] == b["levels"]


def test_form_is_on_a_real_study_reports_a_design_point(tmp_path):
    res = ehpy.reliability(tiny("form-is", budget=300, n=100), out=tmp_path / "f", progress=False)
    e = res["controllers"]["backstepping-dob"]
    assert e["beta"] > 0 and set(e["design_point"]) == {"plant.kv", "plant.m"}
    assert e["p_f"] is not None and 0 <= e["ci95"][0] <= e["p_f"] <= e["ci95"][1]


@pytest.mark.parametrize(("table", "key"), [
    ({"event": {"metric": "max_abs_e"}}, "reliability.event"),
    ({"event": {"metric": "nope", "above": 1.0}}, "reliability.event.metric"),
    ({"method": "importance"}, "reliability.method"),
    ({"n": 105}, "reliability.n"),
    ({"target_cov": -1}, "reliability.target_cov"),
    ({"p0": 0.9}, "reliability.p0"),
])
def test_bad_reliability_table_is_one_line_before_any_run(tmp_path, capsys, table, key):
    d = tiny(**table)
    p = tmp_path / "s.toml"
    p.write_text(_toml.dumps(d))
    rc = cli.main(["montecarlo", str(p), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and key in err and err.count("\n") == 1, err
    assert not (tmp_path / "out").exists()


def test_the_command_says_loudly_when_no_event_was_seen(tmp_path, capsys):
    d = tiny("mc", event={"metric": "max_abs_e", "above": 1.0}, budget=100, n=50)
    p = tmp_path / "s.toml"
    p.write_text(_toml.dumps(d))
    rc = cli.main(["montecarlo", str(p), "--out", str(tmp_path / "out")])
    cap = capsys.readouterr()
    assert rc == 3 and "no event seen" in cap.err
    assert "p_f = 0," in cap.out and "95 % [0, 0.0362]" in cap.out
    assert "not 0" in (tmp_path / "out" / "reliability.md").read_text()


def test_failed_runs_are_events_and_are_counted_apart(tmp_path, monkeypatch):
    # runs with kv more than 2 standard deviations low fail (status 1, NaN metric): p = Phi(-2)
    names = st.load_study(tiny()).metric_names

    def run_chunk(scenarios, keys, values, seeds, first, trajectories=False, signals=(), threads=None,
                  progress=None):
        u = (values[:, 0] / 1.33e-5 - 1) / 0.1
        out = np.zeros((1, len(values), len(names)))
        bad = u < -2.0
        out[0, :, names.index("max_abs_e")] = np.where(bad, np.nan, 1e-5)
        out[0, :, names.index("status")] = np.where(bad, 1, 0)
        return {"first": first, "metrics": out, "t": None, "traj": {},
                "reasons": np.full((1, len(values)), "", dtype=object)}

    monkeypatch.setattr(st.chunks, "run_chunk", run_chunk)
    res = ehpy.reliability(tiny("mc", budget=4000, n=1000, target_cov=0.01), out=tmp_path / "r", progress=False)
    e = res["controllers"]["backstepping-dob"]
    assert e["runs"] == 4000 and e["events"] == e["failed_runs"] > 0
    assert e["failed_by_status"] == {"1": e["failed_runs"]}
    assert e["ci95"][0] <= stats.norm.cdf(-2.0) <= e["ci95"][1]
    assert any("counted as events" in n for n in e["notes"])
