"""Linear models (ehpy.linearize) against independent references: a Jacobian worked out by hand
from the plant equations, finite differences of the core's own closed-loop right-hand side, the
one-period map of the step-size guidance, python-control's own feedback, and the nonlinear
loop's measured frequency response."""

from __future__ import annotations

import math
import subprocess
import sys
import warnings

import ehpy
import numpy as np
import pytest
from ehpy import _core
from ehpy.analysis import linear
from ehpy.analysis.frequency import frequency_response

control = pytest.importorskip("control")

STATES = list(_core.SERVO_STATES)


def paper(**kw):
    return ehpy.Scenario.builtin("paper").replace(**kw)


def hand_plant(p, x3, xv, u):
    """The plant's Jacobian from x1' = x2, m·x2' = Ap·x3 − k·x1 − b·x2 − d,
    x3' = (4βe/Vt)(−Ap·x2 − Ctl·x3 + Cd·w·xv·sqrt((Ps − sgn(xv)·x3)/ρ)), xv = kv·u."""
    c4 = 4 * p["beta_e"] / p["vt"]
    s = 1.0 if xv >= 0 else -1.0
    head = p["ps"] - s * x3
    dq_dx3 = p["cd"] * p["w"] * xv * (-s) / (2 * math.sqrt(head * p["rho"]))
    dq_dxv = p["cd"] * p["w"] * math.sqrt(head / p["rho"])
    a = np.array([[0, 1, 0],
                  [-p["k"] / p["m"], -p["b"] / p["m"], p["ap"] / p["m"]],
                  [0, -c4 * p["ap"], c4 * (-p["ctl"] + dq_dx3)]])
    b = np.array([[0.0], [0.0], [c4 * dq_dxv * p["kv"]]])
    return a, b, c4 * dq_dxv


@pytest.mark.parametrize("at", [0.0, 0.3, 0.77])
def test_plant_matches_the_hand_jacobian(at):
    sc = paper()
    g = linear.linearize(sc, "plant", at=at)
    op = g.ehpy_at
    assert g.input_labels == ["u"] and g.output_labels == ["y", "x3"]
    a, b, _ = hand_plant(sc.resolved["plant"], op.x3, op.xv, op.u)
    assert np.allclose(g.A, a, rtol=1e-12, atol=1e-9)
    assert np.allclose(g.B, b, rtol=1e-12)
    assert np.array_equal(g.C, [[1, 0, 0], [0, 0, 1]])
    if at > 0:
        assert op.x3 != 0 and op.xv != 0  # a real operating point, not the origin


def test_plant_with_spool_lag_has_xv():
    sc = paper(**{"plant.valve_tau": 3e-4})
    g = linear.linearize(sc, "plant", at=0.4)
    op = g.ehpy_at
    p = sc.resolved["plant"]
    a3, _, kq4 = hand_plant(p, op.x3, op.xv, op.u)
    assert g.state_labels == ["x1", "x2", "x3", "xv"] and g.output_labels == ["y", "x3", "xv"]
    assert np.allclose(g.A[:3, :3], a3, rtol=1e-12, atol=1e-9)
    assert g.A[2, 3] == pytest.approx(kq4, rel=1e-12)
    assert g.A[3, 3] == pytest.approx(-1 / 3e-4)
    assert g.B[3, 0] == pytest.approx(p["kv"] / 3e-4)


def _fd_closed(sc, x, refs, d, idx, t=0.1):
    args = sc.core_args()

    def f(xx, rr, dd):
        dx, u = _core.servo_rhs(*args, t, list(xx), list(rr), dd)
        return np.array(dx)[idx], u

    n = len(idx)
    a, b, c, dm = np.zeros((n, n)), np.zeros((n, 5)), np.zeros(n), np.zeros(5)
    for j, i in enumerate(idx):
        h = 1e-7 * max(abs(x[i]), 1e3 if STATES[i] == "x3" else 1e-3)
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        (fp, up), (fm, um) = f(xp, refs, d), f(xm, refs, d)
        a[:, j], c[j] = (fp - fm) / (2 * h), (up - um) / (2 * h)
    r0 = np.r_[refs, d]
    for j in range(5):
        h = 1e-6 * max(abs(r0[j]), 1e-3)
        rp, rm = r0.copy(), r0.copy()
        rp[j] += h
        rm[j] -= h
        (fp, up), (fm, um) = f(x, rp[:4], rp[4]), f(x, rm[:4], rm[4])
        b[:, j], dm[j] = (fp - fm) / (2 * h), (up - um) / (2 * h)
    return a, b, c, dm


def _rowrel(x, ref):
    return float(np.max(np.abs(x - ref) / (np.abs(ref).max(axis=1, keepdims=True) + 1e-300)))


CLOSED_CASES = [
    {},
    {"controller.l3": 400.0},
    {"controller.kind": "backstepping"},
    {"controller.kind": "pid"},
    {"plant.valve_tau": 2e-4},
    {"plant.kv": 1.6e-5, "plant.beta_e": 1.2e9, "plant.m": 12.0},  # model mismatch
]


@pytest.mark.parametrize("kw", CLOSED_CASES)
def test_closed_loop_matches_finite_differences_of_the_core(kw):
    sc = paper(**{"controller.velocity": "measured", **kw})
    x = np.zeros(len(STATES))
    x[:3] = [3e-3, 4e-3, 2e6]
    x[STATES.index("p")] = 20.0
    x[STATES.index("r")] = -1e5
    x[STATES.index("pd")] = 1e-4
    x[STATES.index("pi")] = 1e-5
    refs, d = np.array([2e-3, 1e-2, 0.1, 1.0]), 150.0
    p, ctl = sc.resolved["plant"], sc.resolved["controller"]
    lag = p["valve_tau"] > 0
    _, u = _core.servo_rhs(*sc.core_args(), 0.1, list(x), list(refs), d)
    if lag:
        x[STATES.index("xv")] = 0.9 * p["kv"] * u  # the spool behind the command
    idx = [0, 1, 2] + ([3] if lag else [])
    if ctl["kind"] == "backstepping-dob":
        idx += [STATES.index("p")] + ([STATES.index("r")] if ctl["l3"] > 0 else [])
    elif ctl["kind"] == "pid":
        idx += [STATES.index("pd"), STATES.index("pi")]
    _, u = _core.servo_rhs(*sc.core_args(), 0.1, list(x), list(refs), d)
    xv = x[3] if lag else p["kv"] * u
    m = linear.closed_matrices(sc, x[2], xv, u)
    assert m.states == [STATES[i] for i in idx]
    a, b, c, dm = _fd_closed(sc, x, refs, d, idx)
    assert _rowrel(m.a, a) < 1e-5
    assert _rowrel(m.b, b) < 1e-5
    assert np.max(np.abs(m.c[1] - c)) < 1e-5 * np.max(np.abs(c))
    assert np.max(np.abs(m.d[1] - dm)) < 1e-5 * np.max(np.abs(dm))


@pytest.mark.parametrize("period", [1e-4, 4e-4])
@pytest.mark.parametrize("kw", [{}, {"controller.kind": "pid"}, {"controller.l3": 300.0}])
def test_sampled_loop_matches_the_guidance_one_period_map(period, kw):
    sc = paper(**{"sim.control_period": period, **kw})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", linear.LinearizationWarning)
        cl = linear.linearize(sc, "closed", at=0.25)
    assert cl.dt == pytest.approx(period)
    op = cl.ehpy_at
    ref = _core.servo_sampled_map(*sc.core_args(), op.x3, op.xv, period)
    mine = np.sort_complex(np.linalg.eigvals(cl.A))
    theirs = np.sort_complex(np.linalg.eigvals(ref))
    assert np.max(np.abs(mine - theirs)) < 1e-9


def test_levant_is_linearised_with_exact_velocity_and_says_so():
    sc = paper()
    with pytest.warns(linear.LinearizationWarning, match="v_hat = x2"):
        cl = linear.linearize(sc, "closed", at=0.2)
    assert any("v_hat = x2" in n for n in cl.ehpy_notes)
    assert cl.input_labels == list(linear.CLOSED_INPUTS) and cl.output_labels == ["y", "u"]
    # with the exact model and velocity, the law cancels the plant: the error dynamics and −l0
    c = sc.resolved["controller"]
    k1, k2, k3 = c["k1"], c["k2"], c["k3"]
    a = sc.resolved["plant"]["ap"] / sc.resolved["plant"]["m"]
    err = np.linalg.eigvals([[-k1, 1, 0], [-1, -k2, a], [0, -a, -k3]])
    want = np.sort_complex(np.r_[err, -c["l0"]])
    assert np.allclose(np.sort_complex(cl.poles()), want, rtol=1e-6)


def test_lab_effects_left_out_of_the_linear_model_are_said():
    # a lab plant's valve, chambers, friction and delay are in the linear model
    # (tests/test_linear_lab.py); its quantisation, end stops and friction's stick are not
    lab = ehpy.Scenario.builtin("lab-servo").replace(**{"sim.t_end": 0.1, "sim.t_skip": 0.0, "plant.fc": 0.0})
    with pytest.warns(linear.LinearizationWarning, match="not in the linear model"):
        g = linear.linearize(lab, "plant", at=0.0)
    note = next(n for n in g.ehpy_notes if n.startswith("not in the linear model"))
    for key in ("plant.fs", "Stribeck friction at rest", "plant.x_min", "noise.position_quant"):
        assert key in note
    for key in ("plant.cylinder", "plant.valve_wn", "sim.delay"):
        assert key not in note
    assert g.state_labels == ["x1", "x2", "pa", "pb", "xv", "xvd"]
    with warnings.catch_warnings():
        warnings.simplefilter("error", linear.LinearizationWarning)
        assert linear.linearize(paper(), "plant").ehpy_notes == []
    r = _cli("linearize", "paper")  # stable poles, a negative phase margin at one of three 0 dB crossings
    assert r.returncode == 0 and "stable" in r.stdout and "phase margin -" in r.stdout
    assert "note: a negative margin beside stable poles" in r.stdout
    r = _cli("linearize", "lab-servo", "--loop", "plant", "--set", "sim.t_end=0.1", "--set", "sim.t_skip=0")
    # the run to `at` warns of lab-servo's sampled loop (it rings by design, docs/numerics.md);
    # the notes are printed, not warned
    other = [ln for ln in r.stderr.splitlines() if "the sampled loop" not in ln]
    assert r.returncode == 0 and "note: not in the linear model" in r.stdout and "warning" not in "\n".join(other)


@pytest.mark.parametrize("kw", [{"controller.kind": "pid"},
                                {"controller.velocity": "measured", "sim.control_period": 2e-4}])
def test_margins_are_of_the_loop_broken_at_u(kw):
    sc = paper(**kw)
    cl = linear.linearize(sc, "closed", at=0.3)
    op = cl.ehpy_at
    lg = linear.to_statespace(linear.loop_gain_matrices(sc, op.x3, op.xv, op.u), "L")
    # python-control's own negative feedback of L has the closed loop's poles
    fb = control.feedback(lg, 1)
    assert np.allclose(np.sort_complex(fb.poles()), np.sort_complex(cl.poles()), rtol=1e-6, atol=1e-9)
    s = linear.summarize(sc, 0.3)
    gm, pm, _, _, _, _ = control.stability_margins(lg)
    assert s.gain_margin == pytest.approx(gm) and s.phase_margin == pytest.approx(pm)
    assert s.stable


def test_pid_bandwidth_is_where_the_gain_falls_3_db():
    sc = paper(**{"controller.kind": "pid"})
    s = linear.summarize(sc, 0.3)
    cl = linear.linearize(sc, "closed", at=0.3)
    h0 = abs(linear.tracking_response(cl, np.array([0.1]))[0])
    hb = abs(linear.tracking_response(cl, np.array([s.bandwidth]))[0])
    assert 20 * math.log10(hb / h0) == pytest.approx(-3.01, abs=0.05)


@pytest.mark.parametrize("kw", [
    {"controller.kind": "pid"},
    # the paper's law on a mismatched plant, sampled: the response is not flat
    {"controller.velocity": "measured", "plant.kv": 1.6e-5, "plant.beta_e": 1.2e9, "sim.control_period": 1e-4},
])
def test_measured_response_at_small_amplitude_matches_the_bode_plot(kw):
    sc = paper(**kw)
    f = np.array([2.0, 8.0, 20.0, 45.0, 90.0, 160.0])
    fr = frequency_response(sc, f, [1e-4], periods=2)
    assert np.all(fr.status == 0)
    db = 20 * np.log10(fr.gain[0] / fr.gain_linear)
    assert np.max(np.abs(db)) < 1.0
    assert np.max(np.abs(fr.phase[0] - fr.phase_linear)) < 5.0
    # not a flat response that would match anything
    assert np.ptp(20 * np.log10(fr.gain_linear)) > 2.0 or np.ptp(fr.phase_linear) > 20.0


def test_missing_control_gives_the_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "control", None)
    with pytest.raises(ehpy.ScenarioError, match=r"a dependency of ehpy.*pip install"):
        linear.linearize(paper(), "plant")


def test_bad_input_is_one_line():
    with pytest.raises(ehpy.ScenarioError, match="loop"):
        linear.linearize(paper(), "open")
    with pytest.raises(ehpy.ScenarioError, match="at"):
        linear.linearize(paper(), "plant", at=-1.0)
    with pytest.raises(ehpy.ScenarioError, match="no law"):
        linear.linearize(paper(**{"controller.kind": "none"}), "closed")
    with pytest.raises(ehpy.ScenarioError, match="servo"):
        linear.linearize(ehpy.Scenario.builtin("hydcyl"), "plant")


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "ehpy", *args], check=False, capture_output=True, text=True)


def test_cli_linearize_and_frequency_response(tmp_path):
    r = _cli("linearize", "paper", "--at", "0.2", "--plot", str(tmp_path / "bode.png"),
             "--set", "controller.kind=\"pid\"")
    assert r.returncode == 0, r.stderr
    assert "poles" in r.stdout and "gain margin" in r.stdout and "bandwidth" in r.stdout
    assert (tmp_path / "bode.png").stat().st_size > 0
    r = _cli("frequency-response", "paper", "--freqs", "5,50", "--amplitudes", "1e-4", "--periods", "2",
             "--out", str(tmp_path / "fr"), "--plot", str(tmp_path / "fr.png"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "fr" / "frequency_response.csv").read_text().count("\n") == 3
    assert (tmp_path / "fr.png").stat().st_size > 0
    r = _cli("frequency-response", "paper", "--freqs", "5,-1")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "positive" in r.stderr
