"""Reproducers of the reliability bugs of issue 17 (items 1-5 and 7), one targeted test each.

Each test states the behaviour the documentation promises and is marked xfail(strict=True) while
the bug stands: the fix makes it pass, and the strict mark then fails until it is removed.
Hangs run in a child process killed after a time limit, so they fail rather than hang pytest.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import ehpy
import numpy as np
import pytest
from ehpy.errors import ScenarioError

PKG = Path(ehpy.__file__).resolve().parent
LIMIT = 20.0  # seconds a child may take (validation answers in well under one)
HANG_LIMIT = 10.0  # for the hang reproducers (all run at once)


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(PKG.parent), env.get("PYTHONPATH", "")])
    return env


def run_child(argv: list[str], timeout: float = LIMIT, cwd: str | None = None) -> tuple[int | None, str, str, float]:
    """(exit code or None when killed at the limit, stdout, stderr, seconds)."""
    t0 = time.monotonic()
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=cwd,
                         start_new_session=True)
    try:
        out, err = p.communicate(timeout=timeout)
        rc: int | None = p.returncode
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        out, err = p.communicate()
        rc = None
    return rc, out, err, time.monotonic() - t0


def cli(*args: str, **kw):
    return run_child([sys.executable, "-m", "ehpy", *args], **kw)


def py(code: str, **kw):
    return run_child([sys.executable, "-c", textwrap.dedent(code)], **kw)


def paper(**changes):
    return ehpy.Scenario.builtin("paper").replace(**changes)


def assert_one_line_answer(rc, out, err, allowed=(0, 2, 3)):
    assert rc is not None, "no answer within the time limit (killed)"
    assert "Traceback" not in err, err[-2000:]
    assert rc in allowed, (rc, err[-1000:])
    if rc == 2:
        lines = [ln for ln in err.splitlines() if ln.startswith("ehpy: error")]
        assert len(lines) == 1, err


# ---------------------------------------------------------------------------------------------
# Item 1: in-range values that hang the step-size check (stiffness.rs balance()), GIL held

HANG_SETS = ["controller.k1=1e300", "plant.w=5e-324", "controller.model.ap=5e-324", "controller.model.m=1.7e308",
             "controller.eps=1.7e308", "reference.amplitude=-1.7e308", "sim.control_period=1e50"]
HANG_SETS.append("plant.ctl=1e40 sim.control_period=1e-4")  # found by the fuzz suite (a sampled loop)
HANG_CASES = ([("simulate", "paper", s) for s in HANG_SETS] + [("simulate", "hydrod", "rod.length=1e300")]
              + [("stability", "paper", s) for s in ("controller.k1=1e300", "plant.w=5e-324")])


HANG_CASES.append(("montecarlo", "study", "controller.k1=1e300"))


@pytest.fixture(scope="module")
def hang_results(tmp_path_factory):
    # all children at once: a hang costs the suite one time limit, not one per case
    d = tmp_path_factory.mktemp("hang")
    (d / "s.toml").write_text(STUDY_VARY.format(key="controller.k1", values="[350.0, 1e300]"))

    def one(case):
        cmd, sc, s = case
        if cmd == "montecarlo":
            return cli("montecarlo", "s.toml", "--out", "o", cwd=str(d), timeout=HANG_LIMIT)
        sets = [a for kv in s.split() + (["sim.t_end=0.6"] if sc == "paper" else []) for a in ("--set", kv)]
        return cli(cmd, sc, *sets, timeout=HANG_LIMIT)
    with ThreadPoolExecutor(len(HANG_CASES)) as ex:
        return dict(zip(HANG_CASES, ex.map(one, HANG_CASES)))


@pytest.mark.parametrize("case", HANG_CASES, ids=[f"{c}-{s}" for c, _, s in HANG_CASES])
def test_extreme_value_answers_within_seconds(case, hang_results):
    rc, out, err, _ = hang_results[case]
    assert_one_line_answer(rc, out, err)


def test_extreme_value_in_batch_answers_within_seconds():
    rc, out, err, _ = py("""
        import ehpy, numpy as np, warnings
        warnings.simplefilter("ignore")
        sc = ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.6})
        b = ehpy.simulate_batch(sc, {"controller.k1": np.array([350.0, 1e300])})
        print(b.status.tolist())
        """)
    assert_one_line_answer(rc, out, err, allowed=(0,))
    assert out.strip().startswith("[0, ")


def test_ctrl_c_during_pre_run_work_is_honoured():
    p = subprocess.Popen([sys.executable, "-m", "ehpy", "simulate", "paper", "--set", "controller.k1=1e300"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env(), start_new_session=True)
    try:
        time.sleep(3.0)
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
            try:
                p.wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                pass
        assert p.poll() in (2, 130)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.wait()


# ---------------------------------------------------------------------------------------------
# Item 2: NaN reported as ok; exit codes per outcome

def test_t_end_below_t_skip_is_bad_input():
    with pytest.raises(ScenarioError, match="t_skip|t_end"):
        ehpy.simulate(paper(**{"sim.t_end": 0.1}))


def test_t_end_below_t_skip_cli_exit_2():
    rc, _out, err, _ = cli("simulate", "paper", "--set", "sim.t_end=0.1")
    assert rc == 2 and "t_skip" in err and "Traceback" not in err


def test_circuit_t_end_below_t_skip_is_bad_input():
    with pytest.raises(ScenarioError, match="t_skip|t_end"):
        ehpy.simulate(ehpy.Scenario.builtin("hydcyl").replace(**{"sim.t_skip": 0.2}))


def test_status_0_never_has_nan_metrics_paper():
    # the claim that holds today on the nominal scenario (the property the fuzz suite checks widely)
    r = ehpy.simulate(paper(**{"sim.t_end": 0.6}))
    assert r.status == 0 and all(np.isfinite(v) for v in r.metrics.values())


def test_cli_status_2_exits_3():
    rc, _out, err, _ = cli("simulate", "paper", "--set", "sim.t_end=0.3", "--set", "sim.t_skip=0.1",
                          "--set", 'controller.kind="none"',
                          "--set", "disturbance.offset=2e4")
    assert rc == 3
    assert "status 2" in err and "t_stop" in err


def test_study_with_failed_runs_exits_3(tmp_path):
    (tmp_path / "s.toml").write_text(STUDY_FAILING.format(dist="uniform"))
    rc, _out, err, _ = cli("montecarlo", "s.toml", "--out", "o", cwd=str(tmp_path))
    assert rc == 3 and "Traceback" not in err


# ---------------------------------------------------------------------------------------------
# Item 3: simulate_batch overrides skip the schema's validation

REFUSED = [("controller.model.ctl", -1e-14), ("controller.model.k", -50.0), ("controller.model.b", -1.0),
           ("plant.cd", 0.0), ("controller.kaw", -1.0), ("reference.t0", -1.0), ("disturbance.step_time", -1.0),
           ("reference.frequency", -0.5)]


@pytest.mark.parametrize("key,value", REFUSED)
def test_replace_refuses(key, value):
    # the reference behaviour the batch must match
    with pytest.raises(ScenarioError, match=key.replace(".", r"\.")):
        paper(**{key: value})


@pytest.mark.parametrize("key,value", REFUSED)
def test_batch_override_refused_like_replace(key, value):
    b = ehpy.simulate_batch(paper(**{"sim.t_end": 0.6}), {key: np.array([value, 0.0 if value < 0 else 1.0])})
    assert b.status[0] == 3
    assert key in b.invalid[0]


def test_circuit_batch_refuses_negative_q_scale():
    # holds today: the circuit's batch validates pump.q_scale
    b = ehpy.simulate_batch(ehpy.Scenario.builtin("hydcyl"), {"pump.q_scale": np.array([-1.0, 1.0])})
    assert list(b.status) == [3, 0] and "pump.q_scale" in b.invalid[0]


@pytest.mark.parametrize("value", [10 + 5j, "12.5", True], ids=["complex", "string", "bool"])
def test_batch_override_types(value):
    sc = paper(**{"sim.t_end": 0.6})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            b = ehpy.simulate_batch(sc, {"plant.m": [value]})
        except (ScenarioError, TypeError, ValueError) as e:
            assert "plant.m" in str(e)
            return
    assert b.status[0] == 3 and "plant.m" in b.invalid[0]


# ---------------------------------------------------------------------------------------------
# Item 4: keys the study docs allow cannot be varied

STUDY_VARY = """
scenario = "paper"
n = 4
seed = 1
controllers = ["backstepping-dob"]
[set]
"sim.t_end" = 0.3
"sim.t_skip" = 0.1
[vary]
"{key}" = {{ dist = "choice", values = {values} }}
[output]
envelope = 0
plots = false
"""


@pytest.mark.parametrize("key,values", [("controller.levant_order", "[1, 2]"), ("sim.save_every", "[1, 10]")])
def test_study_varies_integer_keys(tmp_path, key, values):
    (tmp_path / "s.toml").write_text(STUDY_VARY.format(key=key, values=values))
    rc, _out, err, _ = cli("montecarlo", "s.toml", "--out", "o", cwd=str(tmp_path))
    assert rc == 0, err[-1500:]


# ---------------------------------------------------------------------------------------------
# Item 5: tracebacks or unclear messages where a one-line error belongs

def test_integer_beyond_float_is_scenario_error():
    with pytest.raises(ScenarioError, match="plant.m"):
        ehpy.Scenario.loads("[plant]\nm = 1" + "0" * 400 + "\n")


def test_table_time_thrice_is_scenario_error():
    text = ('model = "pump-fed"\n[sim]\nt_end = 0.6\n[pump]\n'
            "flow = { t = [0.0, 0.3, 0.3, 0.3], q = [1e-3, 1e-3, 0.0, 1e-3] }\n")
    with pytest.raises(ScenarioError, match="pump.flow"):
        ehpy.simulate(ehpy.Scenario.loads(text))


STUDY_FAILING = """
scenario = "paper"
n = 3
seed = 1
controllers = ["backstepping-dob"]
[set]
"sim.t_end" = 0.3
"sim.t_skip" = 0.1
[vary]
"plant.m" = {{ dist = "{dist}", low = 1e-9, high = 2e-9 }}
"plant.beta_e" = {{ dist = "uniform", low = 1e14, high = 2e14 }}
"""


def test_study_all_runs_failed_no_traceback(tmp_path):
    (tmp_path / "s.toml").write_text(STUDY_FAILING.format(dist="loguniform"))
    rc, out, err, _ = cli("montecarlo", "s.toml", "--out", "o", cwd=str(tmp_path))
    assert_one_line_answer(rc, out, err)


@pytest.mark.parametrize("where", ["dir", "under_file", "unwritable"])
def test_simulate_out_bad_place_is_bad_input(tmp_path, where):
    (tmp_path / "d.npz").mkdir()
    (tmp_path / "f").write_text("")
    target = {"dir": "d.npz", "under_file": "f/x.npz", "unwritable": "/proc/ehpy-test/x.npz"}[where]
    t0 = time.monotonic()
    rc, out, err, _ = cli("simulate", "paper", "--set", "sim.t_end=3", "--out", target, cwd=str(tmp_path))
    assert rc == 2 and "Traceback" not in err and "--out" in err
    assert "status" not in out  # refused before the run, not after it
    assert time.monotonic() - t0 < LIMIT


def test_replace_array_value_names_the_key():
    with pytest.raises(ScenarioError, match="plant.m"):
        paper(**{"plant.m": np.array([1.0, 2.0])})


def test_replace_cylinder_scalar_names_the_key():
    # holds today (the issue listed it): the message names the key and what is allowed
    with pytest.raises(ScenarioError, match="cylinder"):
        ehpy.Scenario.builtin("hydcyl").replace(cylinder=7.0)


def test_batch_fractional_threads_names_the_argument():
    # holds today: pyo3's TypeError names the argument
    with pytest.raises(TypeError, match="threads"):
        ehpy.simulate_batch(paper(**{"sim.t_end": 0.6}), {"plant.m": [10.0]}, threads=1.5)


@pytest.mark.parametrize("kw", [{"threads": -1}, {"first_index": -1}, {"first_index": 0.5}],
                         ids=["threads-neg", "first_index-neg", "first_index-frac"])
def test_batch_threads_first_index_checked(kw):
    name = next(iter(kw))
    with pytest.raises((ScenarioError, ValueError, TypeError), match=name):
        ehpy.simulate_batch(paper(**{"sim.t_end": 0.6}), {"plant.m": [10.0]}, **kw)


# ---------------------------------------------------------------------------------------------
# Item 6 (leftovers): a signal during the write of a big --out

@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["TERM", "HUP"])
def test_signal_during_out_write_leaves_nothing(tmp_path, sig):
    p = subprocess.Popen([sys.executable, "-m", "ehpy", "simulate", "paper", "--set", "sim.t_end=8",
                          "--set", "sim.save_every=1", "--out", "big.npz"], cwd=tmp_path, env=_env(),
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        t0 = time.monotonic()
        while p.poll() is None and time.monotonic() - t0 < 60:
            if any(f.name.startswith(".big.npz.") for f in tmp_path.iterdir()):
                time.sleep(0.05)
                p.send_signal(sig)
                break
            time.sleep(0.005)
        else:
            pytest.fail("the write never started")
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    left = [f.name for f in tmp_path.iterdir()]
    assert left in ([], ["big.npz"]), left


def test_study_out_existing_file_message(tmp_path):
    (tmp_path / "s.toml").write_text(STUDY_VARY.format(key="plant.m", values="[9.0, 10.0]"))
    (tmp_path / "o").write_text("not a directory")
    rc, _out, err, _ = cli("montecarlo", "s.toml", "--out", "o", cwd=str(tmp_path))
    assert rc == 2 and "already holds a study" not in err and ("file" in err or "directory" in err)


# ---------------------------------------------------------------------------------------------
# Item 7: model bugs

def test_sampled_law_sees_algebraic_pump_pressure():
    pf = ehpy.Scenario.builtin("pump-fed").replace(**{
        "sim.t_end": 1.05, "pump.vs": 0.0, "controller.supply": "measured", "sim.force": True, "sim.save_every": 1})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cont = ehpy.simulate(pf)
        samp = ehpy.simulate(pf.replace(**{"sim.control_period": 1e-5}))  # one period = one step
        nominal = ehpy.simulate(pf.replace(**{"sim.control_period": 1e-5, "controller.supply": "nominal"}))
    w = (cont.t > 1.0) & (cont.t < 1.02)  # the flow interruption, where p1 collapses
    scale = np.max(np.abs(cont["u"][w]))
    # a law sampled at every step is the continuous law to O(dt) (with vs > 0: 0.2 % of scale)
    assert np.max(np.abs(samp["u"] - cont["u"])[w]) < 0.02 * scale
    # and the measured supply must matter during the interruption
    assert np.max(np.abs(samp["u"] - nominal["u"])[w]) > 0.02 * scale


def test_disturbance_step_time_off_grid_refused():
    with pytest.raises(ScenarioError, match="step_time"):
        paper(**{"disturbance.step": 1000.0, "disturbance.step_time": 0.300005})


def test_disturbance_step_on_grid_does_not_leak_into_previous_step():
    base = paper(**{"sim.t_end": 0.4, "sim.t_skip": 0.1, "sim.save_every": 1, "controller.kind": "none", "disturbance.amplitude": 0.0})
    r0 = ehpy.simulate(base)
    r1 = ehpy.simulate(base.replace(**{"disturbance.step": 1000.0, "disturbance.step_time": 0.3}))
    upto = np.round(r0.t / 1e-5) <= 30000  # every state up to and including t = 0.3
    for s in ("x1", "x2", "x3"):
        assert np.array_equal(r0[s][upto], r1[s][upto]), s
    assert not np.array_equal(r0["x2"], r1["x2"])  # the step does act afterwards


def test_stability_uses_one_m():
    from ehpy.stability import check
    sc = paper(**{"plant.m": 20.0})  # the controller's model keeps m = 10
    rep = check(sc.resolved)
    k1, k2, l0 = 350.0, 1700.0, 1490.0

    def gamma(m):
        return (4 * m * m * l0 * k2 - 1) / (4 * m * m * k2)

    def kappa(m):
        return ((1000.0 - m * (k1 + k2)) / m - l0) / 4.812e-4

    consistent = [np.isclose(rep.gamma, gamma(m), rtol=1e-13, atol=0) and np.isclose(rep.kappa, kappa(m), rtol=1e-12)
                  for m in (10.0, 20.0)]
    assert any(consistent), (rep.gamma, rep.kappa)


def test_guidance_accepts_stable_p_only_pid():
    sc = paper(**{"controller.kind": "pid", "controller.kp": 4000.0, "controller.ki": 0.0, "controller.kd": 0.0,
                  "sim.control_period": 1e-4, "sim.t_end": 1.0})
    r = ehpy.simulate(sc)  # must not be refused
    cont = ehpy.simulate(sc.replace(**{"sim.control_period": 0.0}))
    assert r.status == 0 and abs(r.metrics["rmse_e"] - cont.metrics["rmse_e"]) < 0.05 * cont.metrics["rmse_e"]


def test_forced_p_only_pid_tracks_like_the_continuous_loop():
    # the evidence that the refusal above is wrong, independent of the guidance
    sc = paper(**{"controller.kind": "pid", "controller.kp": 4000.0, "controller.ki": 0.0, "controller.kd": 0.0,
                  "sim.control_period": 1e-4, "sim.t_end": 1.0, "sim.force": True})
    r = ehpy.simulate(sc)
    cont = ehpy.simulate(sc.replace(**{"sim.control_period": 0.0}))
    assert r.status == 0 and abs(r.metrics["rmse_e"] - cont.metrics["rmse_e"]) < 0.05 * cont.metrics["rmse_e"]


def test_study_t_skip_past_t_end_not_ok(tmp_path):
    text = STUDY_VARY.format(key="sim.t_skip", values="[0.05, 0.5]").replace('"sim.t_skip" = 0.1\n', "")
    (tmp_path / "s.toml").write_text(text)
    rc, _out, err, _ = cli("montecarlo", "s.toml", "--out", "o", cwd=str(tmp_path))
    assert "Traceback" not in err
    if rc == 2:
        return  # refused as bad input: fine
    import pandas as pd
    df = pd.read_parquet(tmp_path / "o" / "metrics.parquet")
    late = df[df["sim.t_skip"] >= 0.3]
    assert len(late) > 0 and (late["status"] != 0).all(), late[["sim.t_skip", "status", "rmse_e"]]


def test_resume_cleans_temporaries_of_a_killed_study(tmp_path):
    (tmp_path / "s.toml").write_text(STUDY_VARY.format(key="plant.m", values="[9.0, 10.0]")
                                     .replace("plots = false", "plots = true"))
    rc, _, err, _ = cli("montecarlo", "s.toml", "--out", "o", cwd=str(tmp_path))
    assert rc == 0, err
    # what a kill -9 during the plot's atomic write leaves: a 0-byte temporary beside the plot
    (tmp_path / "o" / ".ecdf.png.k9x1y2z3.png").write_bytes(b"")
    rc, _, err, _ = cli("montecarlo", "s.toml", "--out", "o", "--resume", cwd=str(tmp_path))
    assert rc == 0, err
    left = [f.name for f in (tmp_path / "o").rglob(".*")]
    assert left == [], left


def test_second_study_into_a_busy_out_is_refused(tmp_path):
    text = STUDY_VARY.format(key="plant.m", values="[9.0, 10.0, 11.0]").replace("n = 4", "n = 120") \
        .replace('"sim.t_end" = 0.3', '"sim.t_end" = 1.0')
    (tmp_path / "s.toml").write_text(text)
    a = subprocess.Popen([sys.executable, "-m", "ehpy", "montecarlo", "s.toml", "--out", "o", "--chunk-size", "4",
                          "--threads", "1"], cwd=tmp_path, env=_env(), stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        t0 = time.monotonic()
        while not (tmp_path / "o" / "study.json").exists() and a.poll() is None and time.monotonic() - t0 < 60:
            time.sleep(0.02)
        assert a.poll() is None, "the first study ended before the second started"
        rc, _, err, _ = cli("montecarlo", "s.toml", "--out", "o", "--resume", "--threads", "1", cwd=str(tmp_path))
        busy = a.poll() is None
        assert busy, "the first study ended while the second ran: the test needs a longer study"
        assert rc == 2 and "Traceback" not in err, (rc, err[-800:])
    finally:
        if a.poll() is None:
            os.killpg(a.pid, signal.SIGKILL)
        a.wait()
