"""Issue 25, items 1-9: silent wrong results, tracebacks and hangs found by a fuzz and a new user's
pass. Each test failed before its fix; they are grouped by the item's number."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import ehpy
import numpy as np
import pytest
from ehpy import cli
from ehpy import study as st
from ehpy.errors import ScenarioError
from ehpy.law import LAW_ERROR, LawError

PKG = Path(ehpy.__file__).resolve().parent
TC = 1e-4
LIMIT = 120.0  # a child that does not answer by then hangs (every answer here takes seconds)


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(PKG.parent), env.get("PYTHONPATH", "")])
    return env


def run(*args: str, cwd: str | os.PathLike[str] | None = None) -> tuple[int | None, str, str]:
    """(exit code, stdout, stderr) of ``python -m ehpy ARGS`` (None: killed at LIMIT)."""
    p = subprocess.Popen([sys.executable, "-m", "ehpy", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=_env(), cwd=cwd, start_new_session=True)
    try:
        out, err = p.communicate(timeout=LIMIT)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        out, err = p.communicate()
        return None, out, err
    return p.returncode, out, err


def one_line(rc: int | None, err: str, code: int, *words: str) -> None:
    """Exit ``code``, no traceback, and one ``ehpy:`` line (beside warnings) on stderr holding every word."""
    assert rc is not None, "no answer within the limit"
    assert "Traceback" not in err, err[-2000:]
    assert rc == code, (rc, err[-1000:])
    lines = [ln for ln in err.splitlines() if ln.startswith("ehpy:") and not ln.startswith("ehpy: warning:")]
    assert len(lines) == 1, err
    for w in words:
        assert w in lines[0], (w, lines[0])


def paper(**over):
    return ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.05, "sim.t_skip": 0.0,
                                                     "sim.control_period": TC, **over})


# ---------------------------------------------------------------------------------------------
# Item 1: a non-finite u from a Python law is status 1 even where plant.u_max would clip it


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf], ids=["nan", "inf", "-inf"])
def test_item1_a_non_finite_u_stops_one_run_with_status_1_despite_the_input_limit(bad):
    sc = paper(**{"plant.u_max": 10.0})
    r = ehpy.simulate(sc, controller=lambda t, m, r, s: bad if t > 0.005 else 0.0)
    assert r.status == 1
    assert r.metrics["t_stop"] == pytest.approx(0.0051, abs=1e-12)  # the sample that returned it


@pytest.mark.parametrize("n, lane", [(3, 1), (11, 5)], ids=["alone", "in-lanes"])
def test_item1_a_non_finite_u_stops_only_its_lane_in_a_batch(n, lane):
    sc = paper(**{"plant.u_max": 10.0})

    def law(t, meas, ref, state):
        u = 2000.0 * (ref["yd"] - meas["y"])
        if t >= 0.01:
            u[lane] = np.nan
        return u

    def good(t, meas, ref, state):
        return 2000.0 * (ref["yd"] - meas["y"])

    m = np.linspace(9.0, 11.0, n)
    b = ehpy.simulate_batch(sc, {"plant.m": m}, controller=law)
    ref = ehpy.simulate_batch(sc, {"plant.m": m}, controller=good)
    want = [0] * n
    want[lane] = 1
    assert b.status.tolist() == want
    assert b.metrics["t_stop"][lane] == pytest.approx(0.01, abs=1e-12)
    others = np.arange(n) != lane
    # the other runs go on to t_end exactly as without the bad lane
    for k in ("rmse_e", "max_abs_e", "rms_u"):
        np.testing.assert_array_equal(b.metrics[k][others], ref.metrics[k][others])


# ---------------------------------------------------------------------------------------------
# Item 2: SystemExit, GeneratorExit and a huge int are the law's failure (status 5)


class _Raise:
    def __init__(self, exc, where="call"):
        self.exc, self.where = exc, where

    def reset(self, n):
        if self.where == "reset":
            raise self.exc

    def __call__(self, t, meas, ref, state):
        if self.where == "call" and t > 0.001:
            raise self.exc
        if self.where == "big" and t > 0.001:
            return 10 ** 400
        if self.where == "big0":
            return 10 ** 400
        return 0.0


CASES = [(SystemExit(0), "call", "SystemExit"), (SystemExit(3), "reset", "SystemExit"),
         (GeneratorExit(), "call", "GeneratorExit"), (None, "big", "too large"), (None, "big0", "too large")]


@pytest.mark.parametrize("exc, where, what", CASES, ids=[f"{c[2]}-{c[1]}" for c in CASES])
def test_item2_a_base_exception_or_a_huge_int_is_the_laws_failure(exc, where, what):
    law = _Raise(exc, where)
    with pytest.raises(LawError, match=what):
        ehpy.simulate(paper(), controller=law)
    if exc is None:  # a u that is no float is refused in a batch as in one run (docs/laws.md)
        with pytest.raises(LawError, match=what):
            ehpy.simulate_batch(paper(), {"plant.m": np.full(3, 10.0)}, controller=law)
        return
    b = ehpy.simulate_batch(paper(), {"plant.m": np.full(3, 10.0)}, controller=law)
    assert b.status.tolist() == [LAW_ERROR] * 3
    assert all(what in b.invalid[i] for i in range(3))


def test_item2_keyboard_interrupt_from_a_law_still_stops():
    with pytest.raises(KeyboardInterrupt):
        ehpy.simulate(paper(), controller=_Raise(KeyboardInterrupt(), "call"))


LAWS = '''
import sys
def exits(t, meas, ref, state):
    if t > 0.001:
        sys.exit(0)
    return 0.0
def gen(t, meas, ref, state):
    raise GeneratorExit
def big(t, meas, ref, state):
    return 10 ** 400
class ExitsInReset:
    def reset(self, n):
        raise SystemExit(4)
    def __call__(self, t, meas, ref, state):
        return 0.0
'''


@pytest.mark.parametrize("name", ["exits", "gen", "big", "ExitsInReset"])
def test_item2_cli_simulate_says_status_5(tmp_path, name):
    (tmp_path / "laws.py").write_text(LAWS)
    rc, _out, err = run("simulate", "paper", "--set", "sim.t_end=0.05", "--set", "sim.t_skip=0",
                       "--set", f"sim.control_period={TC}", "--controller", f"laws.py:{name}", cwd=tmp_path)
    one_line(rc, err, 3, "status 5")


@pytest.mark.parametrize("body", ["import sys\nsys.exit(0)\n", "raise SystemExit(3)\n", "raise GeneratorExit\n"],
                         ids=["exit0", "exit3", "generator"])
def test_item2_a_law_file_that_exits_at_import_is_bad_input(tmp_path, body):
    (tmp_path / "laws.py").write_text(body + "def law(t, m, r, s):\n    return 0.0\n")
    rc, _out, err = run("simulate", "paper", "--set", f"sim.control_period={TC}", "--controller", "laws.py:law",
                       cwd=tmp_path)
    one_line(rc, err, 2, "importing it failed")
    with pytest.raises(ScenarioError, match="importing it failed"):
        ehpy.law.load_law(str(tmp_path / "laws.py") + ":law")


def test_item2_a_study_gives_the_exiting_law_status_5(tmp_path):
    (tmp_path / "laws.py").write_text(LAWS)
    (tmp_path / "s.toml").write_text(
        'scenario = "paper"\nn = 3\ncontrollers = ["pid", "laws.py:exits"]\n[set]\n"sim.t_end" = 0.05\n'
        f'"sim.t_skip" = 0.0\n"sim.control_period" = {TC}\n[vary]\n"plant.m" = {{ dist = "uniform", rel = 0.1 }}\n'
        "[output]\nplots = false\nenvelope = 0\n")
    res = st.run_study(tmp_path / "s.toml", out=tmp_path / "o", progress=False)
    df = res.metrics
    assert (df[df.controller == "laws.py:exits"].status == LAW_ERROR).all()
    assert (df[df.controller == "pid"].status != LAW_ERROR).all()


# ---------------------------------------------------------------------------------------------
# Item 3: tune where no candidate is feasible; a seed beyond 32 bits

TUNE = """scenario = "paper"
n = 4
seed = 7
controllers = ["backstepping-dob"]
[set]
"sim.t_end" = 0.05
"sim.t_skip" = 0.0
{extra}
[vary]
"plant.m" = {{ dist = "uniform", low = 5.0, high = 30.0 }}
[tune]
keys = {{ "controller.k1" = [50, 2000], "controller.k3" = [20, 1000] }}
constraints = {{ {constraints} }}
budget = 8
popsize = 4
validate = 4
{tune}
[output]
plots = false
"""


@pytest.mark.parametrize("extra, constraints", [("", "max_abs_u = 0.0"), ('"plant.ps" = 1e3', "max_abs_u = 100.0")],
                         ids=["max_abs_u-0", "ps-1e3"])
def test_item3_tune_with_no_feasible_candidate_says_so(tmp_path, extra, constraints):
    (tmp_path / "t.toml").write_text(TUNE.format(extra=extra, constraints=constraints, tune=""))
    rc, _out, err = run("tune", "t.toml", "--out", "o", cwd=tmp_path)
    one_line(rc, err, 3, "no candidate was feasible")
    data = json.loads((tmp_path / "o" / "tune.json").read_text())
    assert data["feasible"] is False and data["complete"] is True


@pytest.mark.parametrize("seed", [2 ** 32, 2 ** 63])
def test_item3_a_tune_seed_beyond_32_bits_is_bad_input(tmp_path, seed):
    (tmp_path / "t.toml").write_text(TUNE.format(extra="", constraints="max_abs_u = 100.0", tune=f"seed = {seed}"))
    rc, _out, err = run("tune", "t.toml", "--out", "o", cwd=tmp_path)
    one_line(rc, err, 2, "tune.seed")
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------------------------
# Item 4: --out and --plot checked before any work, as montecarlo checks its --out

UNWRITABLE = "/proc/ehpy-no-such"  # procfs refuses new files, for root too


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs procfs")
@pytest.mark.parametrize("args", [
    ["tune", "{d}/t.toml", "--out", UNWRITABLE],
    ["fit", "{d}/log.csv", "--scenario", "paper", "--keys", "plant.kv", "--out", UNWRITABLE],
    ["linearize", "paper", "--plot", UNWRITABLE + ".png"],
    ["frequency-response", "paper", "--freqs", "5", "--out", UNWRITABLE],
    ["frequency-response", "paper", "--freqs", "5", "--plot", UNWRITABLE + ".png"],
    ["montecarlo", "robustness", "--n", "2", "--out", UNWRITABLE],
    ["simulate", "paper", "--plot", UNWRITABLE + ".png"],
], ids=["tune", "fit", "linearize", "fr-out", "fr-plot", "montecarlo", "simulate"])
def test_item4_an_unwritable_output_is_refused_before_work(tmp_path, args):
    (tmp_path / "t.toml").write_text(TUNE.format(extra="", constraints="max_abs_u = 100.0", tune=""))
    t = np.arange(200) * 1e-4
    (tmp_path / "log.csv").write_text("t,u,y\n" + "\n".join(f"{x:.6g},0.1,0.0" for x in t) + "\n")
    rc, out, err = run(*[a.format(d=tmp_path) for a in args], cwd=tmp_path)
    one_line(rc, err, 2, "ehpy: error", UNWRITABLE)
    assert out == "", out  # nothing ran


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs procfs")
def test_item4_montecarlo_and_the_other_commands_share_one_check(monkeypatch, tmp_path):
    import ehpy.result as res
    real, seen = res.check_out_dir, []

    def spy(opt, path):
        seen.append(str(path))
        return real(opt, path)

    monkeypatch.setattr(res, "check_out_dir", spy)
    d = {"scenario": "paper", "n": 2, "set": {"sim.t_end": 0.05, "sim.t_skip": 0.0},
         "vary": {"plant.m": {"dist": "uniform", "rel": 0.1}}, "output": {"plots": False}}
    with pytest.raises(ScenarioError, match="not writable"):
        st.run_study(d, out=UNWRITABLE, progress=False)
    assert seen == [UNWRITABLE]
    assert cli.check_out_dir is real


# ---------------------------------------------------------------------------------------------
# Item 5: sim.delay is bounded (a huge integer is bad input; a long delay cannot stall the analysis)


@pytest.mark.parametrize("v", [9007199254740992, 10 ** 30, 1000, 21])
def test_item5_a_delay_beyond_its_bound_is_a_scenario_error(v):
    with pytest.raises(ScenarioError, match=r"sim\.delay.*20"):
        ehpy.Scenario.builtin("lab-servo").replace(**{"sim.delay": v})


def test_item5_the_bound_is_in_the_key_reference():
    from ehpy.keyref import rows
    (row,) = [r for r in rows("servo") if r[0] == "sim.delay"]
    assert "20" in row[3], row


@pytest.mark.parametrize("cmd", [["simulate", "lab-servo"], ["stability", "lab-servo"], ["linearize", "lab-servo"]])
@pytest.mark.parametrize("v", ["1000", "9007199254740992"])
def test_item5_cli_refuses_a_huge_delay_at_once(cmd, v):
    rc, _out, err = run(*cmd, "--set", f"sim.delay={v}")
    one_line(rc, err, 2, "sim.delay")


def test_item5_the_largest_delay_still_runs():
    sc = ehpy.Scenario.builtin("lab-servo").replace(**{"sim.delay": 20, "sim.t_end": 0.01, "sim.t_skip": 0.0})
    assert ehpy.simulate(sc).status in (0, 2)


# ---------------------------------------------------------------------------------------------
# Item 6: absurd sizes refused before work; a long fit shows progress

def test_item6_sensitivity_resamples_has_an_upper_bound():
    d = {"scenario": "paper", "n": 8, "vary": {"plant.m": {"dist": "uniform", "rel": 0.1}},
         "sensitivity": {"method": "sobol", "resamples": 10 ** 11}}
    with pytest.raises(ScenarioError, match=r"sensitivity\.resamples.*10000"):
        st.load_study(d)


def test_item6_tune_validate_has_an_upper_bound(tmp_path):
    (tmp_path / "t.toml").write_text(
        TUNE.format(extra="", constraints="max_abs_u = 100.0", tune="").replace("validate = 4", "validate = 1000000000"))
    rc, _out, err = run("tune", "t.toml", "--out", "o", cwd=tmp_path)
    one_line(rc, err, 2, "tune.validate")
    assert not (tmp_path / "o").exists()


def _log(t):
    u = 0.2 * np.sin(2 * np.pi * 40 * t)
    return {"t": t, "u": u, "y": np.zeros_like(t)}


@pytest.mark.parametrize("t, what", [
    (np.arange(2000) * 1.0, "is t in seconds"),       # a 1 kHz log in ms, read as s: 2000 s of plant
    (np.arange(2_000_001) * 1e-6, "rows"),             # 2 million rows
], ids=["ms", "2M-rows"])
def test_item6_fit_refuses_an_absurd_replay_before_any_run(monkeypatch, t, what):
    from ehpy.analysis import fit as fitmod

    def no_run(*a, **k):
        raise AssertionError("a run started")

    monkeypatch.setattr(sys.modules["ehpy.simulate"], "simulate_batch", no_run)
    with pytest.raises(ScenarioError, match=what):
        fitmod.fit(_log(t), "paper", ["plant.kv"])


def test_item6_cli_fit_prints_a_line_per_iteration(tmp_path):
    sc = ehpy.Scenario.builtin("paper").replace(**{"disturbance.offset": 0.0, "disturbance.amplitude": 0.0})
    from ehpy.analysis.fit import replay
    t = np.arange(1001) * 1e-4
    u = 0.2 * np.sin(2 * np.pi * 40 * t)
    r = replay(sc.replace(**{"plant.kv": 1.4e-5}), t, u)
    lines = ["t,u,y"] + [f"{float(a)!r},{float(b)!r},{float(c)!r}" for a, b, c in zip(t, u, r["x1"])]
    (tmp_path / "log.csv").write_text("\n".join(lines) + "\n")
    (tmp_path / "rig.toml").write_text("[disturbance]\noffset = 0.0\namplitude = 0.0\n")
    rc, out, err = run("fit", "log.csv", "--scenario", "rig.toml", "--keys", "plant.kv", cwd=tmp_path)
    assert rc == 0, err
    it = [ln for ln in err.splitlines() if ln.startswith("fit: ") and ", iteration " in ln]
    nfev = int(out.split(" evaluations")[0].rsplit(" ", 1)[1])
    assert 1 <= len(it) <= nfev, err
    assert "cost" in it[0] and "plant.kv" in it[0]


# ---------------------------------------------------------------------------------------------
# Item 7: montecarlo --threads and --scheduler refused in one line

@pytest.mark.parametrize("args, what", [(["--threads", "100000"], "--threads"), (["--scheduler", "junk"], "junk")],
                         ids=["threads", "scheduler"])
def test_item7_montecarlo_refuses_bad_threads_and_scheduler(tmp_path, args, what):
    rc, _out, err = run("montecarlo", "robustness", "--n", "2", "--out", "o", *args, cwd=tmp_path)
    one_line(rc, err, 2, what)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("cmd", [["tune", "{d}/t.toml"], ["frequency-response", "paper"],
                                 ["fit", "{d}/log.csv", "--scenario", "paper", "--keys", "plant.kv"]],
                         ids=["tune", "frequency-response", "fit"])
def test_item7_every_command_refuses_too_many_threads(tmp_path, cmd):
    (tmp_path / "t.toml").write_text(TUNE.format(extra="", constraints="max_abs_u = 100.0", tune=""))
    (tmp_path / "log.csv").write_text("t,u,y\n" + "\n".join(f"{k * 1e-4:.6g},0.1,0.0" for k in range(200)) + "\n")
    rc, _out, err = run(*[a.format(d=tmp_path) for a in cmd], "--threads", "100000", cwd=tmp_path)
    one_line(rc, err, 2, "--threads")


# ---------------------------------------------------------------------------------------------
# Item 8: the Python API's internal errors


def test_item8_replacing_the_cylinder_list_by_a_number_is_a_scenario_error():
    sc = ehpy.Scenario.builtin("hydcyl")
    with pytest.raises(ScenarioError, match="cylinder"):
        sc.replace(**{"cylinder": 2.0, "cylinder[1].k": 3.0})
    with pytest.raises(ScenarioError, match="cylinder"):
        sc.replace(cylinder=2.0)


@pytest.mark.parametrize("v", [float("nan"), float("inf"), -1.0, "x"])
def test_item8_frequency_response_names_a_bad_t_settle(v):
    from ehpy.analysis.frequency import frequency_response
    with pytest.raises(ScenarioError, match="t_settle"):
        frequency_response(ehpy.Scenario.builtin("paper"), [5.0], t_settle=v)


@pytest.mark.parametrize("v", [0, -1, 1.5, True])
def test_item8_fit_names_a_bad_max_nfev(v):
    from ehpy.analysis.fit import fit
    t = np.arange(400) * 1e-4
    with pytest.raises(ScenarioError, match="max_nfev"):
        fit(_log(t), "paper", ["plant.kv"], max_nfev=v)


# ---------------------------------------------------------------------------------------------
# Item 9: SIGTERM during reproduce always ends with 143, nothing left behind, no core dump

# a reproduce-like child: runs, then matplotlib is imported and figures drawn into a temporary
# folder that is moved into place (as reproduce does); sized by the number of runs, and the
# signal is sent on what the child has done so far, never on a clock
CHILD = r"""
import sys
from ehpy import cli, reproduce
from ehpy.reproduce import Scenario, simulate

def run_all(progress=True):
    R, S = {}, {}
    for name, base, changes in reproduce._runs():
        print("run", name, file=sys.stderr, flush=True)
        S[name] = Scenario.builtin(base).replace(**changes) if changes else Scenario.builtin(base)
        R[name] = simulate(S[name])
    return R, S
reproduce.run_all = run_all
sys.exit(cli.main(["reproduce", "--out", sys.argv[1]]))
"""


@pytest.mark.parametrize("moment", ["first-run", "third-run", "figures"])
def test_item9_sigterm_during_reproduce_exits_143(tmp_path, moment):
    out = tmp_path / "rep"
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=_env(), start_new_session=True)
    err: list[str] = []
    try:
        want = {"first-run": 1, "third-run": 3}.get(moment)
        runs = 0
        assert p.stderr is not None
        for line in p.stderr:
            err.append(line)
            if line.startswith("run "):
                runs += 1
                if want is not None and runs == want:
                    break
                if want is None and runs == len(_reproduce_runs()):
                    # the runs are done: wait for the figures' temporary folder, then signal
                    t0 = time.monotonic()
                    while not list(tmp_path.glob(".ehpy-reproduce-*")) and p.poll() is None:
                        if time.monotonic() - t0 > LIMIT:
                            pytest.fail("the figures never started")
                        time.sleep(0.002)
                    break
        assert p.poll() is None, "the child ended before the signal"
        p.send_signal(signal.SIGTERM)
        _rest, more = p.communicate(timeout=LIMIT)
        err.append(more)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    text = "".join(err)
    assert p.returncode == 143, (p.returncode, text[-2000:])
    assert "Traceback" not in text and "Fatal" not in text, text[-2000:]
    assert "ehpy: interrupted (SIGTERM)" in text
    assert not list(tmp_path.glob(".ehpy-reproduce-*")), "temporary folder left behind"


def _reproduce_runs():
    from ehpy import reproduce
    return reproduce._runs()
