"""Mistakes a user makes writing a law in Python (docs/laws.md, Errors): each is a one-line
LawError or ScenarioError naming the law, and in a study that law's runs get status 5 while the
other controllers and the output folder are whole."""

import subprocess
import sys

import ehpy
import numpy as np
import pandas as pd
import pytest
from ehpy import study as st
from ehpy.law import LAW_ERROR, LawError

TC = 1e-4


def paper(**over):
    return ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.05, "sim.t_skip": 0.01,
                                                     "sim.control_period": TC, **over})


@pytest.mark.parametrize("later", [False, True])
def test_a_numeric_string_is_not_a_control_input(later):
    # the docs list a string among the wrong types; "1.0" is one even though float() takes it
    def law(t, meas, ref, state):
        return "1.0" if (t > 0.01 or not later) else 0.0

    with pytest.raises(LawError, match=r"law 'test_a_numeric_string.*law' returned str at t = "):
        ehpy.simulate(paper(), controller=law)
    with pytest.raises(LawError, match="returned str"):
        ehpy.simulate_batch(paper(), {"plant.m": np.array([9.0, 11.0])}, controller=law)


@pytest.mark.parametrize("value, what", [("high", "as str"), (np.zeros(3), r"as shape \(3,\)")])
def test_a_bad_law_signal_is_a_law_error_naming_the_signal(value, what):
    def law(t, meas, ref, state):
        return {"u": 0.0, "s": value if t > 0.02 else 0.0}

    with pytest.raises(LawError, match=rf"law '.*law' returned signal 's' {what} at t = 0.0201 s"):
        ehpy.simulate(paper(), controller=law)
    with pytest.raises(LawError, match=rf"signal 's' {what}"):
        ehpy.simulate_batch(paper(), {"plant.m": np.array([9.0, 11.0])}, controller=law, keep="trajectories")


def test_good_signals_are_kept_as_numbers():
    def law(t, meas, ref, state):
        return {"u": 0.0, "flag": bool(t > 0.02), "n": 3}

    r = ehpy.simulate(paper(), controller=law)
    assert r.law_signals["flag"].dtype == np.float64
    assert r.law_signals["flag"][r.law_signals["t"] > 0.025].tolist() == [1.0] * int(
        (r.law_signals["t"] > 0.025).sum())
    assert (r.law_signals["n"] == 3.0).all()


LAWS = """
import numpy as np

def good(t, meas, ref, state):
    return 500.0 * (ref["yd"] - meas["y"]) + 97.0 * ref["yd_dot"]

def none(t, meas, ref, state):
    return None

def later(t, meas, ref, state):
    return np.zeros(7) if t > 0.02 else 0.0

def text_signal(t, meas, ref, state):
    return {"u": 0.0, "s": "x"}
"""


def _study(tmp_path, controllers, envelope=0, keep="metrics"):
    (tmp_path / "laws.py").write_text(LAWS)
    lines = ['scenario = "paper"', "n = 6", "seed = 3", "chunk_size = 4",
             "controllers = [" + ", ".join(f'"{c}"' for c in controllers) + "]",
             "[set]", '"sim.t_end" = 0.05', '"sim.t_skip" = 0.01', f'"sim.control_period" = {TC}',
             "[vary]", '"plant.m" = { dist = "uniform", rel = 0.2 }',
             "[output]", "plots = false", f"envelope = {envelope}", f'keep = "{keep}"']
    f = tmp_path / "study.toml"
    f.write_text("\n".join(lines) + "\n")
    return f


@pytest.mark.parametrize("bad, what", [
    ("laws.py:none", "law 'none' returned NoneType at t = 0 s"),
    ("laws.py:later", r"law 'later' returned u of shape \(7,\) at t = 0.0201 s"),
])
def test_a_study_gives_a_law_returning_no_u_status_5_and_finishes(tmp_path, bad, what):
    f = _study(tmp_path, ["backstepping-dob", bad, "laws.py:good"])
    res = st.run_study(f, out=tmp_path / "out", progress=False)
    df = res.metrics
    assert len(df) == 18
    b = df[df.controller == bad]
    assert (b.status == LAW_ERROR).all()
    assert b.reason.str.contains(what).all()
    others = df[df.controller != bad]
    assert (others.status == 0).all() and (others.reason == "").all()
    assert (tmp_path / "out" / "summary.md").is_file() and not (tmp_path / "out" / "chunks").exists()
    # the good controllers' numbers are those of the study without the bad law
    alone = st.run_study(_study(tmp_path, ["backstepping-dob", "laws.py:good"]), out=tmp_path / "alone",
                         progress=False).metrics
    pd.testing.assert_frame_equal(others.reset_index(drop=True), alone, check_exact=True)


def test_a_study_with_trajectories_and_a_bad_law(tmp_path):
    f = _study(tmp_path, ["backstepping-dob", "laws.py:none"], keep="trajectories")
    res = st.run_study(f, out=tmp_path / "out", progress=False)
    assert (res.metrics[res.metrics.controller == "laws.py:none"].status == LAW_ERROR).all()
    tr = res.trajectories()
    assert np.isfinite(tr["e"][np.asarray(tr["controller"]) == "backstepping-dob"]).all()


def test_the_cli_study_with_a_bad_law_is_one_line_and_exit_3(tmp_path):
    f = _study(tmp_path, ["backstepping-dob", "laws.py:text_signal", "laws.py:none"], envelope=2)
    p = subprocess.run([sys.executable, "-m", "ehpy", "montecarlo", str(f), "--out", str(tmp_path / "out")],
                       check=False, capture_output=True, text=True, timeout=120)
    assert p.returncode == 3, p.stderr
    assert "Traceback" not in p.stderr
    assert (tmp_path / "out" / "metrics.parquet").is_file() and (tmp_path / "out" / "summary.md").is_file()


def test_the_cli_names_the_option_for_a_missing_law(tmp_path):
    (tmp_path / "laws.py").write_text(LAWS)
    p = subprocess.run([sys.executable, "-m", "ehpy", "simulate", "paper", "--set", f"sim.control_period={TC}",
                        "--controller", "laws.py:Missing"], check=False, capture_output=True, text=True, timeout=60,
                       cwd=tmp_path)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == [
        "ehpy: error: --controller: --controller = 'laws.py:Missing': laws.py has no callable 'Missing'"]
    f = _study(tmp_path, ["laws.py:Missing"])
    p = subprocess.run([sys.executable, "-m", "ehpy", "montecarlo", str(f), "--out", str(tmp_path / "out")],
                       check=False, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "controllers = 'laws.py:Missing'" in p.stderr  # as the study file writes it
    assert not (tmp_path / "out").exists()


def test_a_class_that_needs_arguments_is_bad_input(tmp_path):
    (tmp_path / "k.py").write_text("class K:\n    def __init__(self, gain):\n        self.gain = gain\n"
                                   "    def __call__(self, t, meas, ref, state):\n        return 0.0\n")
    p = subprocess.run([sys.executable, "-m", "ehpy", "simulate", "paper", "--set", f"sim.control_period={TC}",
                        "--controller", "k.py:K"], check=False, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    assert "K() with no arguments failed: TypeError" in p.stderr


class BadReset:
    def reset(self, n_runs):
        raise ValueError("no reset")

    def __call__(self, t, meas, ref, state):
        return 0.0


def test_a_reset_that_raises_is_a_law_error():
    with pytest.raises(LawError, match=r"law 'BadReset' raised in reset\(1\): ValueError: no reset"):
        ehpy.simulate(paper(), controller=BadReset())
    b = ehpy.simulate_batch(paper(), {"plant.m": np.array([9.0, 11.0])}, controller=BadReset())
    assert b.status.tolist() == [LAW_ERROR] * 2
    assert all("raised in reset(2)" in b.invalid[i] for i in range(2))
