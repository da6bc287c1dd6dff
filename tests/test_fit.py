"""ehpy.fit recovers plant parameters from data written by an independent reference: a SciPy
solve_ivp of the load-pressure plant written here from its equations."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import ehpy
import numpy as np
import pytest
from ehpy.analysis.fit import fit
from scipy.integrate import solve_ivp

KEYS = ["plant.kv", "plant.beta_e", "plant.b"]
TRUTH = {"plant.kv": 1.45e-5, "plant.beta_e": 1.5e9, "plant.b": 1300.0}


def scenario():
    # no load force: the rig replays u against the spring and damper only
    return ehpy.Scenario.builtin("paper").replace(**{"disturbance.offset": 0.0, "disturbance.amplitude": 0.0})


def reference_data(duration=0.3, h=1e-4):
    """x1' = x2, m·x2' = Ap·x3 − k·x1 − b·x2, x3' = (4βe/Vt)(−Ap·x2 − Ctl·x3 + QL),
    QL = Cd·w·xv·ssqrt((Ps − sgn(xv)·x3)/ρ), xv = kv·u, u linear between the samples."""
    p = {"m": 10.0, "k": 50.0, "b": TRUTH["plant.b"], "ap": 4.812e-4, "beta_e": TRUTH["plant.beta_e"], "vt": 6.2e-5,
             "ctl": 2.48815e-14, "w": 5.2e-3, "rho": 840.0, "cd": 0.6, "kv": TRUTH["plant.kv"], "ps": 12e6}
    t = np.arange(round(duration / h) + 1) * h
    u = 0.25 * np.sin(2 * np.pi * 31 * t) + 0.12 * np.sin(2 * np.pi * 233 * t + 1.0) + 0.1 * np.sin(2 * np.pi * 5 * t)
    c4 = 4 * p["beta_e"] / p["vt"]

    def rhs(tt, x):
        xv = p["kv"] * np.interp(tt, t, u)
        s = 1.0 if xv >= 0 else -1.0
        a = (p["ps"] - s * x[2]) / p["rho"]
        ql = p["cd"] * p["w"] * xv * math.copysign(math.sqrt(abs(a)), a)
        return [x[1], (p["ap"] * x[2] - p["k"] * x[0] - p["b"] * x[1]) / p["m"],
                c4 * (-p["ap"] * x[1] - p["ctl"] * x[2] + ql)]

    sol = solve_ivp(rhs, (0, t[-1]), [0.0, 0.0, 0.0], method="DOP853", t_eval=t, rtol=1e-11,
                    atol=[1e-13, 1e-11, 1e-4], max_step=h)
    assert sol.success
    return {"t": t, "u": u, "y": sol.y[0], "x3": sol.y[2]}


@pytest.fixture(scope="module")
def data():
    return reference_data()


def test_noise_free_fit_recovers_the_truth_within_1_percent(data):
    res = fit(data, scenario(), KEYS)
    assert res.success
    for k in KEYS:
        assert res.estimates[k] == pytest.approx(TRUTH[k], rel=1e-2), k
        assert res.initial[k] != pytest.approx(TRUTH[k], rel=1e-2)  # it had somewhere to go
    # the reference and the core agree far better than 1 %
    for k in KEYS:
        assert abs(res.estimates[k] / TRUTH[k] - 1) < 1e-3


def test_with_noise_the_error_bars_cover_the_truth(data):
    rng = np.random.default_rng(7)
    noisy = dict(data)
    noisy["y"] = data["y"] + 0.02 * np.std(data["y"]) * rng.standard_normal(len(data["t"]))
    noisy["x3"] = data["x3"] + 0.02 * np.std(data["x3"]) * rng.standard_normal(len(data["t"]))
    res = fit(noisy, scenario(), KEYS)
    for k in KEYS:
        se = res.std_errors[k]
        assert 0 < se < 0.05 * TRUTH[k]
        assert abs(res.estimates[k] - TRUTH[k]) < 3 * se, (k, res.estimates[k], se)


def test_position_only_fits_kv(data):
    d = {k: data[k] for k in ("t", "u", "y")}
    known = scenario().replace(**{"plant.beta_e": TRUTH["plant.beta_e"], "plant.b": TRUTH["plant.b"]})
    res = fit(d, known, ["plant.kv"])
    assert res.estimates["plant.kv"] == pytest.approx(TRUTH["plant.kv"], rel=1e-2)


def test_pa_pb_give_the_load_pressure(data):
    d = {k: data[k] for k in ("t", "u", "y")}
    d["pa"], d["pb"] = 6e6 + data["x3"] / 2, 6e6 - data["x3"] / 2
    known = scenario().replace(**{"plant.beta_e": TRUTH["plant.beta_e"], "plant.kv": TRUTH["plant.kv"]})
    res = fit(d, known, ["plant.b"])
    assert "x3" in res.measured
    assert res.estimates["plant.b"] == pytest.approx(TRUTH["plant.b"], rel=1e-2)


@pytest.mark.parametrize("change, match", [
    (lambda d: d["t"].__setitem__(5, d["t"][5] + 3e-5), "uniform"),
    (lambda d: d["y"].__setitem__(7, np.nan), "NaN"),
    (lambda d: d.pop("u"), "no column 'u'"),
])
def test_bad_data_is_refused(data, change, match):
    d = {k: np.array(v) for k, v in data.items()}
    change(d)
    with pytest.raises(ehpy.ScenarioError, match=match):
        fit(d, scenario(), KEYS)


def test_too_few_samples_and_unknown_keys(data):
    short = {k: v[:15] for k, v in data.items()}
    with pytest.raises(ehpy.ScenarioError, match="too few samples"):
        fit(short, scenario(), ["plant.kv"])
    with pytest.raises(ehpy.ScenarioError, match="plant.kvv"):
        fit(data, scenario(), ["plant.kvv"])
    with pytest.raises(ehpy.ScenarioError, match="controller.k1"):
        fit(data, scenario(), ["controller.k1"])


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "ehpy", *args], check=False, capture_output=True, text=True)


def test_cli_writes_fit_json_and_png(tmp_path, data):
    import pandas as pd
    csv = tmp_path / "log.csv"
    pd.DataFrame(data).to_csv(csv, index=False)
    sc = tmp_path / "rig.toml"
    sc.write_text("[plant]\nbeta_e = 1.5e9\n[disturbance]\noffset = 0.0\namplitude = 0.0\n")
    r = _cli("fit", str(csv), "--scenario", str(sc), "--keys", "plant.kv,plant.b", "--out", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr
    out = json.loads((tmp_path / "out" / "fit.json").read_text())
    assert set(out["estimates"]) == {"plant.kv", "plant.b"} == set(out["std_errors"])
    assert out["estimates"]["plant.kv"] == pytest.approx(TRUTH["plant.kv"], rel=1e-2)
    assert (tmp_path / "out" / "fit.png").stat().st_size > 0
    npz = tmp_path / "log.npz"
    d = dict(data)
    d["t"] = d["t"].copy()
    d["t"][3] += 1e-5
    np.savez(npz, **d)
    r = _cli("fit", str(npz), "--scenario", str(sc), "--keys", "plant.kv", "--out", str(tmp_path / "bad"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "uniform" in r.stderr
    assert not (tmp_path / "bad").exists()
    r = _cli("fit", str(csv), "--scenario", str(sc), "--keys", "plant.nope")
    assert r.returncode == 2 and "plant.nope" in r.stderr and r.stderr.count("\n") == 1


def test_a_rig_with_a_dsp_delay_is_replayed_with_it():
    # lab-servo logs the law's u, which reaches the valve one control period later (sim.delay = 1):
    # the closed-loop run's own log must be fitted back to its own parameters, from a wrong start
    lab = ehpy.Scenario.builtin("lab-servo").replace(**{"sim.t_end": 0.3, "sim.t_skip": 0.0})
    r = ehpy.simulate(lab)
    data = {"t": r.t, "u": r["u"], "y": r["x1"], "x3": r["x3"]}
    res = fit(data, lab.replace(**{"plant.kv": 1.2e-5}), ["plant.kv"], threads=1)
    assert res.estimates["plant.kv"] == pytest.approx(1.33e-5, rel=1e-6)
