"""ehpy.fit on a lab plant with friction, and its checks (docs/linear.md, "Can the fit be
trusted"): the data come from a finer-stepped run of the lab servo with fc = 150 N, fs = 250 N
and white noise of known level; a plain local fit from the lab-servo values (60 N, 90 N) stopped
in a basin left by a stick-slip event, many standard errors from the truth, with a residual far
above the noise. The runs test is checked against the exact distribution of the number of runs."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import ehpy
import numpy as np
import pytest
from ehpy.analysis.fit import FitWarning, fit, noise_level, runs_test
from scipy.stats import norm

TRUTH = {"plant.fc": 150.0, "plant.fs": 250.0}
SIGMA = {"y": 1e-6, "pa": 5e4, "pb": 5e4}
T_END = 0.6


def lab(**over: object) -> ehpy.Scenario:
    return ehpy.Scenario.builtin("lab-servo").replace(**{"sim.t_end": T_END, "sim.t_skip": 0.0, **over})


@pytest.fixture(scope="module")
def lab_data() -> dict[str, np.ndarray]:
    # the plant itself: the lab servo's closed loop at a step 5x finer than the fit's replay
    r = ehpy.simulate(lab(**TRUTH, **{"sim.dt": 2e-6, "sim.save_every": 50}))
    assert r.status == 0
    rng = np.random.default_rng(1)
    n = len(r.t)
    return {"t": r.t, "u": r["u"], "y": r["x1"] + SIGMA["y"] * rng.standard_normal(n),
            "pa": r["pa"] + SIGMA["pa"] * rng.standard_normal(n), "pb": r["pb"] + SIGMA["pb"] * rng.standard_normal(n)}


def test_the_lab_friction_fit_finds_the_truth_and_says_it_is_credible(lab_data):
    lines: list[str] = []
    res = fit(lab_data, lab(), list(TRUTH), progress=lines.append)
    assert res.initial == {"plant.fc": 60.0, "plant.fs": 90.0}
    for k, v in TRUTH.items():
        se = res.std_errors[k]
        assert 0 < se < 0.01 * v
        assert abs(res.estimates[k] - v) < 4 * se, (k, res.estimates[k], se)
    # the noise is estimated from the data, to a few per cent; the residual is that noise
    for k, s in SIGMA.items():
        assert res.noise[k] == pytest.approx(s, rel=0.05)
        assert res.checks[k]["rms_over_noise"] < 1.1
        assert res.checks[k]["runs_test"]["p"] > 0.01
    assert res.warnings == [] and res.credible
    # the covariance is keyed both ways, symmetric, and its diagonal is the standard errors squared
    keys = list(TRUTH)
    assert set(res.covariance) == set(keys) and all(set(row) == set(keys) for row in res.covariance.values())
    for k in keys:
        assert math.sqrt(res.covariance[k][k]) == pytest.approx(res.std_errors[k], rel=1e-12)
    assert res.covariance[keys[0]][keys[1]] == res.covariance[keys[1]][keys[0]]
    # a line per iteration of every local fit, and one per stage
    assert lines[0].startswith("global stage")
    assert sum("iteration" in s for s in lines) >= res.njev
    assert any(s.startswith("scan") for s in lines)


def test_a_fit_kept_from_the_truth_warns_loudly(lab_data, tmp_path):
    # bounds that exclude the truth: the fit ends at a bound with a residual far above the noise
    with pytest.warns(FitWarning) as rec:
        res = fit(lab_data, lab(), list(TRUTH), bounds={"plant.fs": (100.0, 200.0)}, noise=SIGMA,
                  global_points=8)
    assert res.bounds["plant.fs"] == (100.0, 200.0) and res.bounds["plant.fc"] == (6.0, 600.0)
    assert res.noise == SIGMA and all(res.noise_given.values())
    text = " ".join(res.warnings)
    assert "plant.fs" in text and "upper bound" in text
    assert "residual of y: rms" in text and "not white" in text
    assert len(rec) == len(res.warnings)
    res.save(tmp_path)
    out = json.loads((tmp_path / "fit.json").read_text())
    assert out["warnings"] == res.warnings
    assert out["noise_source"] == {"y": "given", "pa": "given", "pb": "given"}


def _exact_runs_pmf(n1: int, n2: int) -> dict[int, float]:
    """The exact distribution of the number of runs in a random arrangement of n1 + and n2 −."""
    total = math.comb(n1 + n2, n1)
    pmf = {}
    for r in range(2, n1 + n2 + 1):
        k, odd = divmod(r, 2)
        if not odd:
            ways = 2 * math.comb(n1 - 1, k - 1) * math.comb(n2 - 1, k - 1)
        else:
            ways = math.comb(n1 - 1, k) * math.comb(n2 - 1, k - 1) + math.comb(n1 - 1, k - 1) * math.comb(n2 - 1, k)
        if ways:
            pmf[r] = ways / total
    return pmf


@pytest.mark.parametrize("n1, n2", [(7, 5), (30, 45), (200, 200)])
def test_the_runs_test_mean_and_variance_are_the_exact_ones(n1, n2):
    pmf = _exact_runs_pmf(n1, n2)
    assert sum(pmf.values()) == pytest.approx(1.0, abs=1e-12)
    mean = sum(r * p for r, p in pmf.items())
    var = sum((r - mean) ** 2 * p for r, p in pmf.items())
    x = np.array([1.0] * n1 + [-1.0] * n2)   # two runs
    rt = runs_test(x)
    assert (rt.n_pos, rt.n_neg, rt.runs) == (n1, n2, 2)
    assert rt.expected == pytest.approx(mean, rel=1e-12)
    assert rt.std == pytest.approx(math.sqrt(var), rel=1e-12)


def test_the_runs_test_p_value_follows_the_exact_tail_for_large_samples():
    n1 = n2 = 200
    pmf = _exact_runs_pmf(n1, n2)
    rng = np.random.default_rng(3)
    for runs in (170, 186, 216):
        # a sequence with exactly this many runs: alternate blocks of +1 and -1
        cuts = np.sort(rng.choice(np.arange(1, n1), runs // 2 - 1, replace=False))
        pos = np.split(np.ones(n1), cuts)
        cuts = np.sort(rng.choice(np.arange(1, n2), runs // 2 - 1, replace=False))
        neg = np.split(-np.ones(n2), cuts)
        x = np.concatenate([b for pair in zip(pos, neg) for b in pair])
        rt = runs_test(x)
        assert rt.runs == runs
        # the normal approximation (no continuity correction) against the exact two-sided mid-p value
        below = sum(p for r, p in pmf.items() if r < runs) + 0.5 * pmf[runs]
        exact = 2 * min(below, 1 - below)
        assert rt.p == pytest.approx(exact, rel=0.1), (runs, rt.p, exact)
        assert rt.p == pytest.approx(2 * norm.sf(abs(rt.z)), rel=1e-12)


def test_the_runs_test_passes_white_noise_at_its_level():
    rng = np.random.default_rng(11)
    ps = np.array([runs_test(rng.standard_normal(2000)).p for _ in range(1000)])
    assert 0.002 <= np.mean(ps < 0.01) <= 0.025
    assert runs_test(np.sin(np.linspace(0, 20, 2000))).p < 1e-12   # a slow misfit
    assert math.isnan(runs_test(np.ones(50)).p)                      # all on one side: no test


def test_noise_level_of_white_noise_on_a_fast_smooth_signal():
    t = np.arange(20001) * 1e-4
    rng = np.random.default_rng(5)
    for s in (1e-6, 1e-4):
        x = 0.02 * np.sin(2 * np.pi * 0.5 * t) + 1e-3 * np.sin(2 * np.pi * 40 * t) + s * rng.standard_normal(len(t))
        assert noise_level(x) == pytest.approx(s, rel=0.03)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "ehpy", *args], check=False, capture_output=True, text=True)


def test_cli_bounds_noise_warnings_and_strict_json(tmp_path):
    # the paper plant from its own replay, noisy, fitted with a ten times too heavy load: not credible
    sc = ehpy.Scenario.builtin("paper").replace(**{"disturbance.offset": 0.0, "disturbance.amplitude": 0.0})
    t = np.arange(3001) * 1e-4
    u = 0.25 * np.sin(2 * np.pi * 31 * t) + 0.1 * np.sin(2 * np.pi * 5 * t)
    from ehpy.analysis.fit import replay
    r = replay(sc.replace(**{"plant.kv": 1.45e-5}), t, u)
    rng = np.random.default_rng(2)
    np.savez(tmp_path / "log.npz", t=t, u=u, y=r["x1"] + 1e-6 * rng.standard_normal(len(t)),
             x3=r["x3"] + 5e4 * rng.standard_normal(len(t)))
    (tmp_path / "rig.toml").write_text("[plant]\nm = 100.0\n[disturbance]\noffset = 0.0\namplitude = 0.0\n")
    r = _cli("fit", str(tmp_path / "log.npz"), "--scenario", str(tmp_path / "rig.toml"), "--keys", "plant.kv",
             "--bounds", "plant.kv=5e-6:5e-5", "--noise", "y=1e-6,x3=5e4", "--out", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr
    assert "iteration" in r.stderr and "ehpy: warning: residual of x3" in r.stderr
    assert "NOT CREDIBLE" in r.stdout

    def no_constants(c):
        raise AssertionError(f"bare {c} in fit.json")
    out = json.loads((tmp_path / "out" / "fit.json").read_text(), parse_constant=no_constants)
    assert out["bounds"] == {"plant.kv": [5e-6, 5e-5]}
    assert out["noise"] == {"y": 1e-6, "x3": 5e4}
    assert out["warnings"] and any("x3" in w for w in out["warnings"])
    assert math.sqrt(out["covariance"]["plant.kv"]["plant.kv"]) == pytest.approx(out["std_errors"]["plant.kv"])
    for bad, match in [(["--bounds", "plant.kv=1e-5"], "LO:HI"), (["--bounds", "plant.b=1:2"], "not a fitted key"),
                       (["--bounds", "plant.kv=-1:1"], "must not contain 0"), (["--noise", "q=1"], "no such channel"),
                       (["--noise", "y=-1"], "> 0")]:
        r = _cli("fit", str(tmp_path / "log.npz"), "--scenario", str(tmp_path / "rig.toml"), "--keys", "plant.kv",
                 *bad, "--out", str(tmp_path / "bad"))
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and match in r.stderr, (bad, r.stderr)
    assert not (tmp_path / "bad").exists()


def test_pressure_noise_of_a_load_pressure_plant_adds_in_quadrature():
    # the paper plant's x3 is pa - pb: its noise is the root sum of squares of theirs
    from ehpy.analysis.fit import replay
    sc = ehpy.Scenario.builtin("paper").replace(**{"disturbance.offset": 0.0, "disturbance.amplitude": 0.0})
    t = np.arange(1001) * 1e-4
    u = 0.2 * np.sin(2 * np.pi * 40 * t)
    r = replay(sc.replace(**{"plant.kv": 1.4e-5}), t, u)
    rng = np.random.default_rng(4)
    d = {"t": t, "u": u, "y": r["x1"] + 1e-6 * rng.standard_normal(len(t)),
         "pa": 6e6 + r["x3"] / 2 + 3e4 * rng.standard_normal(len(t)),
         "pb": 6e6 - r["x3"] / 2 + 4e4 * rng.standard_normal(len(t))}
    res = fit(d, sc, ["plant.kv"], noise={"pa": 3e4, "pb": 4e4})
    assert res.noise == {"y": pytest.approx(1e-6, rel=0.1), "x3": pytest.approx(5e4, rel=1e-12)}
    assert res.noise_given == {"y": False, "x3": True}
    assert abs(res.estimates["plant.kv"] - 1.4e-5) < 4 * res.std_errors["plant.kv"] and res.credible
