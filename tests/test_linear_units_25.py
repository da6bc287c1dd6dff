"""Issue 25, items 11-13: python-control as a dependency, loop gain and margins, Python laws in
the linear analysis; the control period told to a Python law; units and number formats.

References: a Python law written from the equations (tests/laws/paper_laws.py) against the
core's built-in law it reproduces, closed forms (a P law's gains, an integrator's sum of
periods), and the figures' own axes."""

from __future__ import annotations

import csv
import math
import re
import subprocess
import sys
from pathlib import Path

import ehpy
import numpy as np
import pytest
from ehpy.analysis import linear

try:
    import tomllib
except ImportError:  # Python < 3.11
    import tomli as tomllib

LAWS = Path(__file__).parent / "laws"
ROOT = Path(__file__).parent.parent
sys.path.insert(0, str(LAWS))
from paper_laws import Backstepping, P

TC = 1e-4
pytestmark = pytest.mark.filterwarnings("ignore::ehpy.analysis.linear.LinearizationWarning",
                                        "ignore::ehpy.guidance.StepSizeWarning")


def paper(**over):
    return ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.6, "sim.control_period": TC, **over})


def pid_p(**over):
    return paper(**{"controller.kind": "pid", "controller.kp": 2000.0, "controller.ki": 0.0,
                    "controller.kd": 0.0, "sim.force": True, **over})


def _ehpy(*args):
    return subprocess.run([sys.executable, "-m", "ehpy", *args], check=False, capture_output=True, text=True, timeout=300)


# --- item 11 -------------------------------------------------------------------------------


def test_python_control_is_a_core_dependency():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert any(re.fullmatch(r"control>=0\.1\d*", d.replace(" ", "")) for d in meta["dependencies"])
    assert meta["optional-dependencies"].get("control", []) == []  # an alias only
    for doc in ("README.md", "docs/getting-started.md", "docs/linear.md", "docs/cli.md"):
        text = (ROOT / doc).read_text()
        assert "[control]" not in text and "needs python-control" not in text, doc


def test_margins_and_loop_gain_are_python_control_objects_with_crossovers_in_hz():
    import control
    sc = pid_p()
    m = ehpy.margins(sc, at=0.5)
    lg = ehpy.loop_gain(sc, at=0.5)
    assert isinstance(m.loop, control.StateSpace) and isinstance(lg, control.StateSpace)
    assert m.loop.dt == lg.dt == TC
    np.testing.assert_allclose(m.loop.A, lg.A, rtol=0, atol=0)
    # python-control's own margins of the same L (for a sampled loop it falls back to a
    # frequency grid, a few % off; ehpy solves its crossovers on L's response)
    gm, pm, _, wpc, wgc, _ = control.stability_margins(lg)
    assert (m.gain_margin, m.phase_margin, m.w_gain_crossover, m.w_phase_crossover) == \
        pytest.approx((gm, pm, wgc, wpc), rel=0.05)
    assert m.f_gain_crossover == pytest.approx(m.w_gain_crossover / (2 * math.pi), rel=1e-15)
    # at the gain crossover |L| = 1 and the phase margin is arg L + 180 deg; at the phase
    # crossover arg L = -180 deg and the gain margin 1/|L|
    hg = complex(lg(np.exp(1j * m.w_gain_crossover * TC)))
    assert abs(hg) == pytest.approx(1.0, rel=1e-9)
    assert (math.degrees(np.angle(hg)) % 360 - 180) == pytest.approx(m.phase_margin, abs=1e-9)
    hp = complex(lg(np.exp(1j * m.w_phase_crossover * TC)))
    assert abs(hp.imag) < 1e-9 * abs(hp) and hp.real < 0
    assert 1 / abs(hp) == pytest.approx(m.gain_margin, rel=1e-9)
    # the closed loop of this L is the linearised closed loop: its poles
    cl = ehpy.linearize(sc, "closed", 0.5)
    fb = control.feedback(lg, 1)
    np.testing.assert_allclose(np.sort_complex(fb.poles()), np.sort_complex(cl.poles()), atol=1e-9)


def _tracking(sc, at, controller=None):
    cl = ehpy.linearize(sc, "closed", at, controller=controller)
    w = 2 * np.pi * np.logspace(0, math.log10(4000), 60)
    return cl, linear.tracking_response(cl, w)


def test_a_python_p_law_linearises_as_the_builtin_pid_it_reproduces():
    sc = pid_p()
    _, h0 = _tracking(sc, 0.5)
    cl1, h1 = _tracking(sc, 0.5, controller=P(2000.0))
    np.testing.assert_allclose(h1, h0, rtol=1e-7)
    # the P law's gains, in closed form: u = kp·(yd − y)
    iu = cl1.output_labels.index("u")
    assert cl1.C[iu, cl1.state_labels.index("x1")] == pytest.approx(-2000.0, rel=1e-7)
    assert cl1.D[iu, cl1.input_labels.index("yd")] == pytest.approx(2000.0, rel=1e-7)
    m0, m1 = ehpy.margins(sc, 0.5), ehpy.margins(sc, 0.5, controller=P(2000.0))
    assert (m1.gain_margin, m1.phase_margin, m1.w_gain_crossover) == \
        pytest.approx((m0.gain_margin, m0.phase_margin, m0.w_gain_crossover), rel=1e-6)
    assert cl1.ehpy_notes == []  # memoryless: nothing held


def test_the_papers_law_in_python_linearises_as_the_builtin_one_on_a_lab_plant_with_delay():
    # the valve and the DSP's delay: the built-in law is then the core's own law differentiated
    sc = paper(**{"plant.valve_wn": 2 * math.pi * 150, "plant.valve_zeta": 0.7, "sim.delay": 1})
    a = ehpy.linearize(sc, "closed", 0.5)
    b = ehpy.linearize(sc, "closed", 0.5, controller=Backstepping())
    assert a.state_labels == b.state_labels
    for x, y in ((a.A, b.A), (a.B, b.B), (a.C, b.C), (a.D, b.D)):
        np.testing.assert_allclose(y, x, rtol=1e-5, atol=1e-9 * np.abs(x).max())
    np.testing.assert_allclose(np.sort_complex(b.poles()), np.sort_complex(a.poles()), atol=1e-8)


def test_a_law_with_state_is_held_at_its_state_and_says_so():
    class PI:
        def __call__(self, t, meas, ref, state):
            e = ref["yd"] - meas["y"]
            state["i"] = state.get("i", 0.0) + self.control_period * e
            return 2000.0 * e + 500.0 * state["i"]

    sc = pid_p()
    cl = ehpy.linearize(sc, "closed", 0.3, controller=PI())
    assert any("held" in n and "'i'" not in n and "(i)" in n for n in cl.ehpy_notes), cl.ehpy_notes
    # held: u = 2000·e + 500·(i + Tc·e), the law's update of i at this sample included
    iu = cl.output_labels.index("u")
    assert cl.C[iu, 0] == pytest.approx(-(2000.0 + 500.0 * TC), rel=1e-7)
    assert set(cl.state_labels) == {"x1", "x2", "x3"}


def test_python_law_linearisation_refuses_what_it_cannot_model():
    with pytest.raises(ehpy.ScenarioError, match="controller.l3"):
        ehpy.linearize(paper(**{"controller.l3": 300.0}), "closed", 0.2, controller=Backstepping())
    with pytest.raises(ehpy.ScenarioError, match="control_period"):
        ehpy.linearize(paper(**{"sim.control_period": 0.0}), "closed", 0.2, controller=P(2000.0))


def test_closed_loop_bode_of_a_flat_response_is_drawn_flat():
    # the exact model and velocity: the backstepping law cancels the plant, y/yd = 1 (docs/linear.md)
    sc = ehpy.Scenario.builtin("paper").replace(**{"controller.velocity": "measured", "sim.t_end": 0.6})
    cl = ehpy.linearize(sc, "closed", 0.5)
    w = linear._omega_grid(cl.dt)
    db = 20 * np.log10(np.abs(linear.tracking_response(cl, w)))
    assert np.ptp(db) < 1e-5  # round-off only
    fig = linear.bode_figure(sc, "closed", 0.5)
    ax1, ax2 = fig.axes
    lo, hi = ax1.get_ylim()
    assert hi - lo >= 1.9 and lo < 0 < hi
    lo, hi = ax2.get_ylim()
    assert hi - lo >= 9.9
    assert ax1.yaxis.get_offset_text().get_text() == ""


def _flaky(u_nan_lane):
    """A P law, with NaN in one lane of a batch after 5 ms (that run fails, status 1)."""
    law = P(2000.0)

    def flaky(t, meas, ref, state):
        u = law(t, meas, ref, state)
        if np.ndim(u) and t > 5e-3:
            u = np.array(u, dtype=float)
            u[u_nan_lane] = np.nan
        return u
    return flaky


def test_frequency_response_takes_a_law_draws_the_linear_curve_densely_and_marks_failed_runs(tmp_path):
    sc = pid_p()
    fr = ehpy.frequency_response(sc, freqs=[5.0, 20.0, 80.0], amplitudes=[1e-4], t_settle=0.05,
                                 controller=_flaky(1))
    assert fr.status[0].tolist()[1] != 0 and fr.status[0, 0] == 0 and fr.status[0, 2] == 0
    assert len(fr.freqs_dense) == 400
    assert fr.freqs_dense[0] <= 5.0 and fr.freqs_dense[-1] >= 80.0
    # the dense curve is the linear model: it passes through the values at the measured frequencies
    np.testing.assert_allclose(np.interp(np.log(fr.freqs), np.log(fr.freqs_dense), fr.gain_dense),
                               fr.gain_linear, rtol=2e-3)
    # the good runs and the linear model are those of the built-in PID that the P law reproduces
    ok = fr.status[0] == 0
    ref = ehpy.frequency_response(sc, freqs=[5.0, 20.0, 80.0], amplitudes=[1e-4], t_settle=0.05)
    np.testing.assert_allclose(fr.gain[0, ok], ref.gain[0, ok], rtol=1e-9)
    np.testing.assert_allclose(fr.gain_linear, ref.gain_linear, rtol=1e-7)
    np.testing.assert_allclose(fr.gain_dense, ref.gain_dense, rtol=1e-7)
    fig = fr.figure("t")
    ax1 = fig.axes[0]
    lines = {ln.get_label(): ln for ln in ax1.get_lines()}
    assert len(lines["linearised"].get_xdata()) == 400
    meas = lines["measured, amplitude 0.0001 m"]
    assert sorted(meas.get_xdata()) == [5.0, 80.0]  # the failed run is not an ordinary point
    bad = [ln for k, ln in lines.items() if k.startswith("run with status")]
    assert len(bad) == 1 and list(bad[0].get_xdata()) == [20.0]
    fr.save(tmp_path)
    rows = list(csv.DictReader((tmp_path / "frequency_response.csv").open()))
    assert [int(r["status"]) != 0 for r in rows] == [False, True, False]


# --- item 12 -------------------------------------------------------------------------------


def test_a_python_law_is_told_the_control_period():
    class Integrator:
        """Sums the period at every call: after k + 1 calls, (k + 1)·Tc = t_k + Tc."""

        def __call__(self, t, meas, ref, state):
            state["i"] = state.get("i", 0.0) + self.control_period
            return {"u": 0.0, "i": state["i"], "tc": self.control_period}

    for tc in (1e-4, 2e-4):
        r = ehpy.simulate(paper(**{"sim.t_end": 0.01, "sim.t_skip": 0.0, "sim.control_period": tc,
                                   "controller.kind": "none"}), controller=Integrator())
        ls = r.law_signals
        assert np.all(ls["tc"] == tc)
        np.testing.assert_allclose(ls["i"], ls["t"] + tc, rtol=1e-12)

    def fn(t, meas, ref, state):
        return 0.0 * fn.control_period

    b = ehpy.simulate_batch(paper(**{"sim.t_end": 0.01, "sim.t_skip": 0.0, "controller.kind": "none"}),
                            {"plant.m": [9.0, 11.0]}, controller=fn)
    assert fn.control_period == TC and list(b.status) == [0, 0]


def test_a_law_without_attributes_gets_the_period_through_reset():
    class Slotted:
        __slots__ = ("tc",)

        def reset(self, n_runs, control_period):
            self.tc = control_period

        def __call__(self, t, meas, ref, state):
            return 0.0 * self.tc

    law = Slotted()
    ehpy.simulate(paper(**{"sim.t_end": 0.01, "sim.t_skip": 0.0, "sim.control_period": 5e-5,
                           "controller.kind": "none"}), controller=law)
    assert law.tc == 5e-5


def test_the_laws_page_example_does_not_hard_code_the_period():
    text = (ROOT / "docs" / "laws.md").read_text()
    assert "1e-4" not in text.split("## A class")[1].split("## Batches")[0]
    assert "self.control_period" in text


# --- item 13 -------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["pid", "backstepping", "none"])
def test_rms_dhat_err_is_empty_without_an_observer(kind):
    sc = ehpy.Scenario.builtin("paper").replace(**{"controller.kind": kind, "sim.t_end": 0.8})
    r = ehpy.simulate(sc)
    assert math.isnan(r.metrics["rms_dhat_err"])
    assert math.isfinite(r.metrics["rms_vhat_err"])
    b = ehpy.simulate_batch(sc, {"plant.m": [9.0, 11.0]})
    assert np.all(np.isnan(b.metrics["rms_dhat_err"]))
    # with the observer: the rms of d_hat - d over t >= t_skip from the saved signals
    d = ehpy.simulate(sc.replace(**{"controller.kind": "backstepping-dob", "sim.save_every": 1}))
    keep = d.t >= sc.get("sim.t_skip") - 1e-12
    ref = math.sqrt(np.mean((d["d_hat"] - d["d"])[keep] ** 2))
    assert d.metrics["rms_dhat_err"] == pytest.approx(ref, rel=1e-6)


def test_a_python_law_without_an_observer_has_no_rms_dhat_err():
    r = ehpy.simulate(pid_p(**{"sim.t_end": 0.3, "sim.t_skip": 0.1}), controller=P(2000.0))
    assert math.isnan(r.metrics["rms_dhat_err"])


def test_cli_metric_list_has_units_4_digits_and_a_blank_rms_dhat_err():
    out = _ehpy("simulate", "paper", "--set", "controller.kind=pid", "--set", "sim.t_end=0.8").stdout
    lines = {ln.split()[0]: ln for ln in out.splitlines()[1:]}
    r = ehpy.simulate(ehpy.Scenario.builtin("paper").replace(**{"controller.kind": "pid", "sim.t_end": 0.8}))
    assert lines["rmse_e"].split()[1:] == [f"{r.metrics['rmse_e']:.4g}", "m"]
    assert lines["rms_u"].split()[1:] == [f"{r.metrics['rms_u']:.4g}", "V"]
    assert lines["iae"].split()[2] == "m·s"
    assert lines["status"].split()[1:] == ["0"]
    dh = lines["rms_dhat_err"]
    assert not re.search(r"\d|nan", dh.split("rms_dhat_err", 1)[1]), dh


def test_summary_md_names_units_and_leaves_rms_dhat_err_blank_for_a_pid():
    spec = {"scenario": "paper", "n": 3, "controllers": ["backstepping-dob", "pid"],
            "set": {"sim.t_end": 0.6, "sim.t_skip": 0.5},
            "vary": {"plant.m": {"dist": "uniform", "low": 9.0, "high": 11.0}}}
    st = ehpy.montecarlo(spec, progress=False)
    rows = {ln.split("|")[1].strip(): [c.strip() for c in ln.strip().strip("|").split("|")]
            for ln in st.summary.splitlines() if ln.startswith("| ")}
    assert "rmse_e [m]" in rows and "rms_u [V]" in rows and "max_abs_x3_over_ps" in rows
    dob, pid = rows["rms_dhat_err [N]"][1:]
    assert re.fullmatch(r"[0-9.e+-]+ / [0-9.e+-]+ / [0-9.e+-]+", dob) and pid == ""
    v = st.metrics.loc[st.metrics["controller"] == "pid", "rmse_e"].to_numpy()
    assert rows["rmse_e [m]"][2] == " / ".join(f"{x:.4g}" for x in np.percentile(v, (5, 50, 95)))


def test_linearize_prints_margins_and_bandwidth_in_hz():
    out = _ehpy("linearize", "paper", "--set", "controller.kind=pid", "--at", "0.5").stdout
    line = next(ln for ln in out.splitlines() if "gain margin" in ln)
    assert "rad/s" not in out
    sc = ehpy.Scenario.builtin("paper").replace(**{"controller.kind": "pid"})
    m = ehpy.margins(sc, 0.5)
    assert f"at {m.f_gain_crossover:.4g} Hz" in line and f"at {m.f_phase_crossover:.4g} Hz" in line
    assert re.search(r"tracking bandwidth .*: [0-9.e+]+ Hz", out)


def test_every_printed_mode_frequency_says_its_unit():
    out = _ehpy("stability", "lab-servo").stdout
    modes = [ln for ln in out.splitlines() if "ω ≈" in ln]
    assert modes and all(re.search(r"ω ≈ [0-9.e+]+ rad/s = [0-9.e+]+ Hz", ln) for ln in modes)


def test_u_is_in_volts_in_the_reports_figure_and_table():
    from ehpy import reproduce
    from ehpy.plots import paper as paper_plots
    src = Path(paper_plots.__file__).read_text() + Path(reproduce.__file__).read_text()
    assert "u [-]" not in src and "| rms u |" not in src
    from ehpy import units
    assert units.label("u") == "u [V]"
    assert reproduce._blank(float("nan")) == "" and reproduce._json_metrics({"a": float("nan")}) == {"a": None}


def test_cli_linearize_and_frequency_response_take_a_python_law(tmp_path):
    sets = ["--set", "controller.kind=pid", "--set", "sim.control_period=1e-4", "--set", "sim.force=true",
            "--set", "controller.ki=0", "--set", "controller.kd=0", "--set", "controller.kp=2000"]
    r = _ehpy("linearize", "paper", *sets, "--at", "0.5", "--controller", f"{LAWS / 'paper_laws.py'}:P")
    assert r.returncode == 0, r.stderr
    m = ehpy.margins(pid_p(), 0.5)  # the built-in PID the P law reproduces
    assert f"phase margin {m.phase_margin:.4g} deg at {m.f_gain_crossover:.4g} Hz" in r.stdout
    bad = _ehpy("linearize", "paper", "--set", "sim.control_period=1e-4", "--controller",
                f"{LAWS / 'paper_laws.py'}:Raises")
    assert bad.returncode == 3 and bad.stderr.count("\n") == 1 and "law_error" in bad.stderr
    fr = _ehpy("frequency-response", "paper", *sets, "--freqs", "5,20", "--controller",
               f"{LAWS / 'paper_laws.py'}:P", "--out", str(tmp_path / "fr"))
    assert fr.returncode == 0, fr.stderr
    assert (tmp_path / "fr" / "frequency_response.csv").exists()
