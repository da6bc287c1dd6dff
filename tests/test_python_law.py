"""Controllers written in Python (docs/laws.md): a law called once per control period while the
core integrates the plant with u held.

The laws under test (tests/laws/paper_laws.py) are written from the equations of docs/model.md,
not from the core: the P law must equal the core's `pid` with ki = kd = 0, and the paper's law
(with the core's DOB and Levant values read from meas) the core's sampled backstepping law."""

import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import ehpy
import numpy as np
import pandas as pd
import pytest
from ehpy import study as st
from ehpy.errors import ScenarioError
from ehpy.law import LAW_ERROR, LawError

LAWS = Path(__file__).parent / "laws"
sys.path.insert(0, str(LAWS))
from paper_laws import Backstepping, P, Raises, SlidingMode

TC = 1e-4  # a DSP's period, ten steps of dt = 1e-5


def paper(**over):
    return ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.3, "sim.t_skip": 0.1,
                                                     "sim.control_period": TC, **over})


def pid_p(**over):
    # kp = 2000 keeps the sampled P loop stable at this period
    return paper(**{"controller.kind": "pid", "controller.kp": 2000.0, "controller.ki": 0.0,
                    "controller.kd": 0.0, "sim.force": True, **over})


@pytest.mark.filterwarnings("ignore::ehpy.guidance.StepSizeWarning")
def test_p_law_equals_the_builtin_pid_alone_and_in_a_batch():
    sc = pid_p(**{"noise.position_std": 1e-6})
    ref = ehpy.simulate(sc)
    r = ehpy.simulate(sc, controller=P(2000.0))
    assert r.status == ref.status == 0
    for s in ("x1", "x2", "x3", "u", "e", "v_hat"):
        np.testing.assert_array_equal(r[s], ref[s])
    for k, v in ref.metrics.items():
        assert r.metrics[k] == pytest.approx(v, rel=1e-14, abs=0, nan_ok=True), k
    m = np.linspace(6.0, 14.0, 19)  # 16 runs in lanes and 3 alone
    b0 = ehpy.simulate_batch(sc, {"plant.m": m}, keep="trajectories")
    b1 = ehpy.simulate_batch(sc, {"plant.m": m}, keep="trajectories", controller=P(2000.0))
    np.testing.assert_array_equal(b1["x1"], b0["x1"])
    np.testing.assert_array_equal(b1["u"], b0["u"])
    np.testing.assert_array_equal(b1.status, b0.status)
    np.testing.assert_allclose(b1.metrics["rmse_e"], b0.metrics["rmse_e"], rtol=1e-14)


def test_batch_rows_equal_single_runs():
    sc = paper(**{"noise.position_std": 2e-6})
    m = np.linspace(8.0, 12.0, 18)
    b = ehpy.simulate_batch(sc, {"plant.m": m}, keep="trajectories", controller=Backstepping())
    for i in (0, 5, 15, 16, 17):  # lanes of the wide group and the runs alone
        one = ehpy.simulate_batch(sc, {"plant.m": m[i:i + 1]}, keep="trajectories", controller=Backstepping(),
                                  first_index=i)
        np.testing.assert_array_equal(b["x1"][i], one["x1"][0])
        np.testing.assert_array_equal(b["u"][i], one["u"][0])
    # without noise a batch row is the single run of that scenario
    sc0 = paper()
    b = ehpy.simulate_batch(sc0, {"plant.m": m}, keep="trajectories", controller=Backstepping())
    for i in (3, 17):
        r = ehpy.simulate(sc0.replace(**{"plant.m": float(m[i])}), controller=Backstepping())
        np.testing.assert_array_equal(b["x1"][i], r["x1"])
        assert b.metrics["max_abs_e"][i] == r.metrics["max_abs_e"]


@pytest.mark.parametrize("over", [
    {},
    {"controller.l3": 200.0, "noise.position_std": 2e-6},
    {"sim.method": "implicit", "plant.valve_tau": 1e-3},
    {"sim.method": "euler", "sim.dt": 2e-6, "sim.save_every": 50},
])
def test_paper_law_in_python_equals_the_builtin_sampled_law(over):
    sc = paper(**{"sim.t_end": 0.6, **over})
    ref = ehpy.simulate(sc, force=True)
    r = ehpy.simulate(sc, controller=Backstepping())
    assert r.status == ref.status == 0
    assert np.max(np.abs(r["x1"] - ref["x1"])) <= 1e-9
    assert np.max(np.abs(r["d_hat"] - ref["d_hat"])) <= 1e-6 * np.max(np.abs(ref["d_hat"]))
    assert r.metrics["rmse_e"] == pytest.approx(ref.metrics["rmse_e"], rel=1e-6)


def test_sliding_mode_tracks_the_reference():
    r = ehpy.simulate(paper(**{"sim.t_end": 1.0}), controller=SlidingMode())
    assert r.status == 0
    # a tenth of the reference amplitude (0.02 m) at worst after the transient
    assert r.metrics["max_abs_e"] < 2e-3


def test_reset_is_called_before_each_run_and_state_is_fresh():
    seen = []

    class Law:
        def reset(self, n_runs):
            seen.append(n_runs)

        def __call__(self, t, meas, ref, state):
            state["calls"] = state.get("calls", 0) + 1
            assert state["calls"] == round(t / TC) + 1  # a new state per run
            return 0.0

    law = Law()
    ehpy.simulate(paper(**{"sim.t_end": 0.01, "sim.t_skip": 0.0}), controller=law)
    ehpy.simulate_batch(paper(**{"sim.t_end": 0.01, "sim.t_skip": 0.0}), {"plant.m": np.ones(5) * 10}, controller=law)
    ehpy.simulate(paper(**{"sim.t_end": 0.01, "sim.t_skip": 0.0}), controller=law)
    assert seen == [1, 5, 1]


def test_meas_and_ref_are_what_the_scenario_offers():
    got = {}

    def law(t, meas, ref, state):
        got.update(meas=dict(meas), ref=dict(ref))
        return 0.0

    ehpy.simulate(paper(**{"sim.t_end": 0.001, "sim.t_skip": 0.0}), controller=law)
    assert set(got["meas"]) == {"y", "x3", "ps", "v_hat", "d_hat"}
    assert set(got["ref"]) == {"yd", "yd_dot", "yd_ddot", "yd_dddot"}
    assert got["meas"]["ps"] == 12e6
    ehpy.simulate(paper(**{"sim.t_end": 0.001, "sim.t_skip": 0.0, "controller.kind": "pid", "controller.velocity": "measured",
                           "plant.valve_tau": 1e-3}), controller=law)
    assert set(got["meas"]) == {"y", "x3", "ps", "xv", "v"}
    ehpy.simulate(paper(**{"sim.t_end": 0.001, "sim.t_skip": 0.0, "controller.l3": 100.0}), controller=law)
    assert "d3_hat" in got["meas"]
    # in a batch the fields are (N,) arrays; the sine reference at t = 0.001 s
    shapes = {}

    def vec(t, meas, ref, state):
        shapes.update({k: np.shape(v) for k, v in meas.items()})
        state["yd"] = ref["yd"].copy()
        state["t"] = t
        return np.zeros(3)

    ehpy.simulate_batch(paper(**{"sim.t_end": 0.001, "sim.t_skip": 0.0}), {"plant.m": np.ones(3) * 10}, controller=vec)
    assert set(shapes.values()) == {(3,)}
    # a spool lag in one run of a batch offers xv to the law (0 for the runs without one)
    ehpy.simulate_batch(paper(**{"sim.t_end": 0.001, "sim.t_skip": 0.0}), {"plant.valve_tau": np.array([0.0, 1e-3, 0.0])},
                        controller=vec)
    assert "xv" in shapes


def test_extra_signals_are_recorded():
    law = Backstepping()

    def rec(t, meas, ref, state):
        state["record"] = True
        return law(t, meas, ref, state)

    r = ehpy.simulate(paper(**{"sim.t_end": 0.05, "sim.t_skip": 0.0}), controller=rec)
    ls = r.law_signals
    np.testing.assert_allclose(ls["t"], np.arange(len(ls["t"])) * TC, atol=1e-15)
    assert len(ls["t"]) == 501  # samples at 0 .. t_end (u at t_end is recorded, as the built-in law records it)
    # z1 = y − yd at the samples; the saved grid (every 1e-4 s) holds e = x1 − yd at the same times
    np.testing.assert_allclose(ls["z1"], r["e"], atol=1e-15)


# ---------------------------------------------------------------------------------------------
# errors


def test_needs_a_control_period():
    with pytest.raises(ScenarioError, match="control_period"):
        ehpy.simulate(paper(**{"sim.control_period": 0.0}), controller=P())
    with pytest.raises(ScenarioError, match="control_period"):
        ehpy.simulate_batch(paper(**{"sim.control_period": 0.0}), {"plant.m": np.ones(2)}, controller=P())


def test_an_exception_names_the_law_and_the_time():
    with pytest.raises(LawError, match=r"law 'Raises' raised at t = 0.0002 s: ZeroDivisionError: on purpose"):
        ehpy.simulate(paper(), controller=Raises())
    b = ehpy.simulate_batch(paper(), {"plant.m": np.ones(4) * 10}, controller=Raises())
    assert b.status.tolist() == [LAW_ERROR] * 4
    assert b.metrics["t_stop"].tolist() == pytest.approx([2e-4] * 4)
    assert all("Raises" in b.invalid[i] and "0.0002" in b.invalid[i] for i in range(4))
    assert np.isnan(b.metrics["rmse_e"]).all()


@pytest.mark.parametrize("u, what", [
    ("text", "str"),
    (None, "NoneType"),
    ([1.0, 2.0], r"shape \(2,\)"),
    ({"v": 1.0}, "without 'u'"),
])
def test_a_wrong_u_is_refused_before_any_work(u, what):
    calls = []

    def law(t, meas, ref, state):
        calls.append(t)
        return u

    with pytest.raises(LawError, match=what):
        ehpy.simulate(paper(), controller=law)
    assert calls == [0.0]


def test_a_wrong_shape_in_a_batch_is_refused():
    with pytest.raises(LawError, match=r"shape \(2,\).*\(3,\)"):
        ehpy.simulate_batch(paper(), {"plant.m": np.ones(3) * 10}, controller=lambda t, m, r, s: np.zeros(2))


def test_a_nan_u_is_status_1_for_that_run():
    def law(t, meas, ref, state):
        u = np.zeros(3)
        if t >= 0.01:
            u[1] = np.nan
        return u

    b = ehpy.simulate_batch(paper(), {"plant.m": np.ones(3) * 10}, controller=law)
    assert b.status.tolist() == [0, 1, 0]
    assert b.metrics["t_stop"][1] == pytest.approx(0.01)
    r = ehpy.simulate(paper(), controller=lambda t, m, r, s: float("nan") if t > 0.005 else 0.0)
    assert r.status == 1 and r.metrics["t_stop"] == pytest.approx(0.0051)


def test_ctrl_c_stops_within_a_second():
    sc = paper(**{"sim.t_end": 2000.0, "sim.save_every": 100000})
    timer = threading.Timer(0.5, lambda: os.kill(os.getpid(), signal.SIGINT))
    t0 = time.monotonic()
    timer.start()
    with pytest.raises(KeyboardInterrupt):
        ehpy.simulate_batch(sc, {"plant.m": np.ones(64) * 10}, controller=lambda t, m, r, s: np.zeros(64))
    assert time.monotonic() - t0 < 1.5


# ---------------------------------------------------------------------------------------------
# studies


def _study(tmp_path, controllers, n=10, chunk=None):
    d = tmp_path / "study"
    d.mkdir(exist_ok=True)
    shutil.copy(LAWS / "paper_laws.py", d / "my_laws.py")
    lines = ['scenario = "paper"', f"n = {n}", "seed = 4", "controllers = [" + ", ".join(f'"{c}"' for c in controllers) + "]",
             "[set]", '"sim.t_end" = 0.2', '"sim.t_skip" = 0.1', f'"sim.control_period" = {TC}',
             '"noise.position_std" = 1e-6',
             "[vary]", '"plant.m" = { dist = "uniform", rel = 0.2 }', "[output]", "plots = false", "envelope = 0"]
    (d / "study.toml").write_text("\n".join(lines) + "\n")
    return d / "study.toml"


def test_a_study_pairs_a_python_law_with_builtin_ones(tmp_path):
    f = _study(tmp_path, ["backstepping-dob", "my_laws.py:Backstepping", "my_laws.py:Raises"])
    res = st.run_study(f, out=tmp_path / "out", progress=False)
    df = res.metrics
    a = df[df.controller == "backstepping-dob"].reset_index(drop=True)
    b = df[df.controller == "my_laws.py:Backstepping"].reset_index(drop=True)
    assert (a.status == 0).all() and (b.status == 0).all()
    np.testing.assert_allclose(b.rmse_e, a.rmse_e, rtol=1e-6)
    bad = df[df.controller == "my_laws.py:Raises"]
    assert (bad.status == LAW_ERROR).all()


def test_a_study_with_a_python_law_resumes_to_the_same_table(tmp_path, monkeypatch):
    f = _study(tmp_path, ["backstepping", "my_laws.py:SlidingMode"], n=12)
    whole = st.run_study(f, out=tmp_path / "whole", progress=False, chunk_size=12).metrics
    real = st.run_chunk
    calls = []

    def flaky(*a, **k):
        calls.append(a[4])
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(st.chunks, "run_chunk", flaky)
    with pytest.raises(KeyboardInterrupt):
        st.run_study(f, out=tmp_path / "out", progress=False, chunk_size=4)
    monkeypatch.setattr(st.chunks, "run_chunk", real)
    res = st.run_study(f, out=tmp_path / "out", progress=False, chunk_size=4, resume=True)
    pd.testing.assert_frame_equal(res.metrics, whole, check_exact=True)
    # a changed law is a different study
    (f.parent / "my_laws.py").write_text((f.parent / "my_laws.py").read_text() + "\n# changed\n")
    with pytest.raises(ScenarioError, match="different study"):
        st.run_study(f, out=tmp_path / "out", progress=False, resume=True)


def test_a_study_refuses_a_bad_law_before_work(tmp_path):
    for c, what in [("nope.py:X", "no such file"), ("my_laws.py:Missing", "no callable"),
                    ("my_laws.txt:P", "must be one of")]:
        f = _study(tmp_path, [c])
        with pytest.raises(ScenarioError, match=what):
            st.run_study(f, out=tmp_path / "out", progress=False)
        assert not (tmp_path / "out").exists()
    f = _study(tmp_path, ["my_laws.py:P"])
    f.write_text(f.read_text().replace(f'"sim.control_period" = {TC}', '"sim.control_period" = 0.0'))
    with pytest.raises(ScenarioError, match="control_period"):
        st.run_study(f, out=tmp_path / "out", progress=False)


def test_dask_workers_load_the_law_by_path(tmp_path):
    distributed = pytest.importorskip("distributed")
    f = _study(tmp_path, ["backstepping-dob", "my_laws.py:Backstepping"], n=4)
    local = st.run_study(f, out=tmp_path / "local", progress=False, chunk_size=2).metrics
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        remote = st.run_study(f, out=tmp_path / "remote", progress=False, chunk_size=2,
                              client=cluster.scheduler_address).metrics
    pd.testing.assert_frame_equal(remote, local, check_exact=True)


# ---------------------------------------------------------------------------------------------
# the lab plant (docs/model.md): two chambers, quantised position, measurement delay


def lab(**over):
    return ehpy.Scenario.builtin("lab-servo").replace(**{"sim.t_end": 0.6, "sim.t_skip": 0.1, **over})


def lab_law(sc):
    # the controller's model is the load-pressure one fitted to the cylinder (ap = aa, vt = va0 + vb0)
    return Backstepping(**{k: float(sc.get(f"plant.{k}")) for k in ("m", "k", "b", "ap", "beta_e", "vt", "ctl", "w",
                                                                  "rho", "cd", "kv", "ps")})


class Recorder:
    """Keeps every sample's meas (copies) and returns the wrapped law's u."""

    def __init__(self, law=None):
        self.law = law

    def reset(self, n_runs):
        self.meas = []

    def __call__(self, t, meas, ref, state):
        self.meas.append({k: np.array(v, copy=True) for k, v in meas.items()})
        return self.law(t, meas, ref, state) if self.law else 0.0

    def series(self, name):
        return np.array([m[name] for m in self.meas])


@pytest.mark.filterwarnings("ignore::ehpy.guidance.StepSizeWarning")
def test_paper_law_in_python_equals_the_builtin_law_on_the_lab_servo():
    # two chambers, friction, a 150 Hz valve, end stops, a 16-bit sensor, one period of delay
    sc = lab()
    assert sc.get("plant.cylinder") == "two-chamber" and sc.get("sim.delay") == 1
    assert sc.get("noise.position_quant") > 0
    ref = ehpy.simulate(sc, force=True)
    r = ehpy.simulate(sc, controller=lab_law(sc))
    assert r.status == ref.status == 0
    assert np.max(np.abs(r["x1"] - ref["x1"])) <= 1e-9
    for s in ("pa", "pb"):
        assert np.max(np.abs(r[s] - ref[s])) <= 1e-6 * np.max(np.abs(ref[s]))
    assert r.metrics["rmse_e"] == pytest.approx(ref.metrics["rmse_e"], rel=1e-6)
    m = np.linspace(8.0, 14.0, 18)  # 16 lanes and 2 alone
    b0 = ehpy.simulate_batch(sc.replace(**{"sim.force": True}), {"plant.m": m}, keep="trajectories")
    b1 = ehpy.simulate_batch(sc, {"plant.m": m}, keep="trajectories", controller=lab_law(sc))
    assert (b1.status == 0).all() and (b0.status == 0).all()
    assert np.max(np.abs(b1["x1"] - b0["x1"])) <= 1e-9


def test_a_lab_law_reads_the_chamber_pressures_and_the_load_pressure():
    sc = lab(**{"sim.delay": 0, "noise.position_quant": 0.0, "sim.t_end": 0.05, "sim.t_skip": 0.0})
    rec = Recorder(lab_law(sc))
    r = ehpy.simulate(sc, controller=rec)
    assert {"pa", "pb", "xv"} <= set(rec.meas[0])
    # samples every control period = every saved point (save_every = control_steps here)
    pa, pb, x3 = rec.series("pa"), rec.series("pb"), rec.series("x3")
    np.testing.assert_array_equal(pa, r["pa"])
    np.testing.assert_array_equal(pb, r["pb"])
    ratio = sc.get("plant.ab") / sc.get("plant.aa")
    np.testing.assert_array_equal(x3, r["x3"])  # the load pressure the built-in law sees
    np.testing.assert_allclose(x3, r["pa"] - ratio * r["pb"], rtol=1e-12, atol=1e-3)
    # the load-pressure cylinder offers neither
    rec0 = Recorder()
    ehpy.simulate(paper(**{"sim.t_end": 0.001, "sim.t_skip": 0.0}), controller=rec0)
    assert "pa" not in rec0.meas[0] and "pb" not in rec0.meas[0]


def test_quantised_y_takes_only_multiples_of_q():
    q = 1e-6
    sc = paper(**{"sim.t_end": 0.2, "sim.t_skip": 0.0, "noise.position_quant": q, "noise.position_std": 3e-7})
    rec = Recorder(Backstepping())
    r = ehpy.simulate(sc, controller=rec)
    assert r.status == 0
    y = rec.series("y")
    k = y / q
    np.testing.assert_allclose(k, np.round(k), rtol=0, atol=1e-6)
    assert len(np.unique(k)) > 100  # the reference sweeps many levels
    # in a batch too, each run with its own q
    qs = np.array([1e-6, 2.5e-6, 1e-5])
    recb = Recorder(Backstepping())
    ehpy.simulate_batch(sc, {"noise.position_quant": qs}, controller=recb)
    kb = recb.series("y") / qs
    np.testing.assert_allclose(kb, np.round(kb), rtol=0, atol=1e-6)


@pytest.mark.parametrize("j", [1, 3])
def test_a_delay_of_j_periods_is_an_exact_shift_of_what_the_law_sees(j):
    # noise off: y = x1 at the samples; the saved grid is the sample grid
    base = lab(**{"sim.t_end": 0.1, "sim.t_skip": 0.0, "noise.position_quant": 0.0})
    got = {}
    for d in (0, j):
        rec = Recorder(lab_law(base))
        r = ehpy.simulate(base.replace(**{"sim.delay": d}), controller=rec)
        assert r.status == 0
        got[d] = (rec, r)
    rec, r = got[j]
    x1 = r["x1"]
    y = rec.series("y")
    assert len(y) == len(x1)
    # the sample k reads the plant at k - j (the first sample stands in for those before it)
    np.testing.assert_array_equal(y[j:], x1[:-j])
    np.testing.assert_array_equal(y[:j], np.full(j, x1[0]))
    for s in ("pa", "pb"):
        np.testing.assert_array_equal(rec.series(s)[j:], r[s][:-j])
    # the same law without the delay sees the undelayed plant
    np.testing.assert_array_equal(got[0][0].series("y"), got[0][1]["x1"])
    # quantised and delayed: q·round(x1/q) of j periods ago
    q = 1.5259e-6
    recq = Recorder(lab_law(base))
    rq = ehpy.simulate(base.replace(**{"sim.delay": j, "noise.position_quant": q}), controller=recq)
    np.testing.assert_array_equal(recq.series("y")[j:], q * np.round(rq["x1"][:-j] / q))
