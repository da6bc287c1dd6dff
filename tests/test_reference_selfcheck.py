"""Self-checks of the SciPy reference (tests/reference_servo.py) against closed forms.

These need no ehpy: they check that the reference implements docs/model.md by comparing its
trajectories with results derived by hand from the formulas of docs/model.md.
"""

import math

import numpy as np
import pytest
from reference_servo import (
    controller,
    dob1_error_closed_form,
    dob2_error_closed_form,
    error_coordinates,
    hydraulic_natural_frequency,
    initial_state,
    levant_differentiate,
    paper_params,
    simulate_fixed_step,
    simulate_reference,
)
from scipy.integrate import solve_ivp
from scipy.linalg import expm


def _z_matrix(P):
    """Error dynamics of docs/model.md (the backstepping law) with exact states: z' = A z (+ disturbance terms)."""
    apm = P["ap"] / P["m"]
    return np.array(
        [
            [-P["k1"], 1.0, 0.0],
            [-1.0, -P["k2"], apm],
            [0.0, -apm, -P["k3"]],
        ]
    )


def test_paper_scales():
    P = paper_params()
    assert hydraulic_natural_frequency(P) == pytest.approx(1640, rel=0.01)
    g = 4 * P["beta_e"] * P["cd"] * P["w"] * P["kv"] / (P["vt"] * math.sqrt(P["rho"]))
    # no-load velocity per unit u: g*sqrt(Ps)/(4 βe Ap / Vt) ≈ 0.0103 m/s
    v_noload = g * math.sqrt(P["ps"]) / (4 * P["beta_e"] * P["ap"] / P["vt"])
    assert v_noload == pytest.approx(0.0103, rel=0.01)
    assert P["ap"] * P["ps"] == pytest.approx(5.8e3, rel=0.01)


def test_dob_removes_load_and_state_is_smooth():
    """backstepping-dob tracks to ~1e-6 m after 0.5 s; without DOB the 200+100 sin load costs
    more than 100 times as much."""
    t = np.linspace(0.0, 1.0, 10001)
    with_dob = simulate_reference(1.0, t, paper_params())
    without = simulate_reference(1.0, t, paper_params(controller="backstepping"))
    late = t >= 0.5
    e_dob = np.abs(with_dob["e"][late]).max()
    e_bs = np.abs(without["e"][late]).max()
    assert e_dob < 5e-6
    assert e_bs > 1e-4
    assert e_bs > 100 * e_dob
    # d_hat follows d to the first-order lag of the observer, (ḋ max)/l0 ≈ 0.42 N
    dt_err = np.abs(with_dob["d"][late] - with_dob["d_hat"][late]).max()
    assert dt_err == pytest.approx(2 * math.pi * 100 / 1490, rel=0.01)
    # smooth: no jumps between 1e-4 s samples after the start-up transient
    for key in ("x1", "x2", "x3", "u"):
        y = with_dob[key][late]
        jump = np.abs(np.diff(y, 2)).max()
        assert jump < 1e-3 * (np.abs(y).max() + 1e-30), key
    assert np.all(np.abs(with_dob["x3"]) < 0.2 * paper_params()["ps"])


def test_dob1_error_matches_closed_form():
    """With v = x2, d̃' = −l0 d̃ + ḋ exactly: constant d decays as exp(−l0 t); sine d adds the
    first-order forced response."""
    t = np.linspace(0.0, 0.05, 501)
    for amp in (0.0, 100.0):
        P = paper_params(d_amplitude=amp)
        res = simulate_reference(0.05, t, P)
        d_tilde = res["d"] - res["d_hat"]
        want = dob1_error_closed_form(t, P)
        assert np.abs(d_tilde - want).max() < 1e-5, amp
        if amp == 0.0:
            np.testing.assert_allclose(want, 200.0 * np.exp(-1490.0 * t))
            early = t <= 0.005
            np.testing.assert_allclose(d_tilde[early], want[early], rtol=1e-7)


def test_dob2_error_matches_closed_form():
    """Constant flow disturbance, DOB 2 on (l3 = 400): D̃3 = D3 e^{−l3 t}."""
    P = paper_params(l3=400.0, qd_offset=2e-7, d_amplitude=0.0)
    t = np.linspace(0.0, 0.03, 301)
    res = simulate_reference(0.03, t, P)
    D3_tilde = error_coordinates(res, P)["D3_tilde"]
    want = dob2_error_closed_form(t, P)
    D3 = -(4 * P["beta_e"] / P["vt"]) * 2e-7
    assert want[0] == pytest.approx(D3)
    assert np.abs(D3_tilde - want).max() < 1e-7 * abs(D3)


def test_error_dynamics_exact_without_disturbance():
    """No load and no DOB (d̂ = d = 0): the error dynamics of docs/model.md z' = A z hold exactly, so
    z(t) = expm(A t) z(0)."""
    P = paper_params(controller="backstepping", d_offset=0.0, d_amplitude=0.0)
    t = np.linspace(0.0, 0.05, 251)
    res = simulate_reference(0.05, t, P)
    Z = np.vstack([res["z1"], res["z2"], res["z3"]])
    A = _z_matrix(P)
    want = np.stack([expm(A * ti) @ Z[:, 0] for ti in t], axis=1)
    # the z's are non-trivial: the reference starts moving at 0.0628 m/s while x2(0) = 0
    assert Z[1, 0] == pytest.approx(-0.02 * math.pi)
    for i, tol in enumerate((1e-13, 1e-10, 1e-5)):
        assert np.abs(Z[i] - want[i]).max() < tol + 1e-8 * np.abs(want[i]).max(), i


def test_error_dynamics_with_dob_and_load():
    """Paper load and DOB: z follows the error dynamics of docs/model.md driven by the closed-form d̃,

        z1' = −k1 z1 + z2
        z2' = −z1 − k2 z2 + (Ap/m) z3 − d̃/m
        z3' = −(Ap/m) z2 − k3 z3 + (c2/m − l0)·d̃/Ap

    The last term is there because α̇2 uses the model ẋ2 with d̂ in place of d and takes
    d̂' ≈ 0 (docs/model.md), while with v = x2 truly d̂' = l0 d̃:
    α̇2,model − α̇2,true = (c2 (d − d̂)/m − l0 d̃)/Ap, c2 = b − m(k1 + k2)."""
    P = paper_params()
    A = _z_matrix(P)
    c2 = P["b"] - P["m"] * (P["k1"] + P["k2"])
    B = np.array([0.0, -1.0 / P["m"], (c2 / P["m"] - P["l0"]) / P["ap"]])
    t = np.linspace(0.0, 0.2, 2001)
    res = simulate_reference(0.2, t, P)
    Z = np.vstack([res["z1"], res["z2"], res["z3"]])

    def rhs(tt, z):
        return A @ z + B * float(dob1_error_closed_form(tt, P))

    sol = solve_ivp(rhs, (0.0, 0.2), Z[:, 0], t_eval=t, method="Radau", rtol=1e-12,
                    atol=[1e-15, 1e-13, 1e-6])
    for i in range(3):
        scale = np.abs(sol.y[i]).max()
        assert np.abs(Z[i] - sol.y[i]).max() < 1e-8 * scale, i
    # dropping the z3 term breaks the agreement by orders of magnitude
    B0 = np.array([0.0, -1.0 / P["m"], 0.0])
    sol0 = solve_ivp(lambda tt, z: A @ z + B0 * float(dob1_error_closed_form(tt, P)),
                     (0.0, 0.2), Z[:, 0], t_eval=t, method="Radau", rtol=1e-12,
                     atol=[1e-15, 1e-13, 1e-6])
    assert np.abs(Z[0] - sol0.y[0]).max() > 1e-3 * np.abs(Z[0]).max()


def test_initial_state_and_controller_at_zero():
    P = paper_params()
    s0 = initial_state(P)
    c = controller(0.0, s0, P)
    assert c["d_hat"] == 0.0 and c["d3_hat"] == 0.0
    assert c["z1"] == 0.0
    Pl = paper_params(velocity="levant")
    s0l = initial_state(Pl)
    assert len(s0l) == 7 and s0l[5] == 0.0 and s0l[6] == 0.0
    assert controller(0.0, s0l, Pl)["d_hat"] == 0.0


def test_fixed_step_rk4_matches_solve_ivp():
    """The reference's own fixed-step RK4 at dt = 1e-5 agrees with DOP853 to ~1e-14 m."""
    P = paper_params()
    fx = simulate_fixed_step(P, dt=1e-5, n_steps=5000, save_every=10)
    ref = simulate_reference(0.05, fx["t"], P, max_step=1e-4)
    assert np.abs(fx["x1"] - ref["x1"]).max() < 1e-13
    assert np.abs(fx["x3"] - ref["x3"]).max() < 1e-8 * np.abs(ref["x3"]).max()


def test_levant_accuracy_and_order():
    """First-order Levant differentiator on a smooth signal with |ÿ| ≤ L: after convergence
    |z0 − y| = O(L dt²), |z1 − ẏ| = O(L dt)."""

    def y(t):
        return 0.02 * math.sin(math.pi * t) + 0.001 * math.sin(20 * t)

    def ydot(t):
        return 0.02 * math.pi * np.cos(math.pi * t) + 0.02 * np.cos(20 * t)

    L = 50.0
    errs = {}
    for dt in (2e-5, 1e-5):
        t, z0, z1 = levant_differentiate(y, 0.1, dt, L=L)
        late = t >= 0.03
        e1 = np.abs(z1 - ydot(t))[late].max()
        e0 = np.abs(z0 - np.vectorize(y)(t))[late].max()
        assert e1 < L * dt
        assert e0 < L * dt * dt
        errs[dt] = e1
    assert 1.5 < errs[2e-5] / errs[1e-5] < 2.7
    # converged in finite time: at t=0 z1 = 0 while ẏ = 0.0828 m/s
    t, z0, z1 = levant_differentiate(y, 0.03, 1e-5, L=L)
    assert abs(z1[0] - ydot(0.0)) > 0.08
    assert np.abs(z1 - ydot(t))[t >= 0.01].max() < L * 1e-5


def test_model_mismatch_option():
    """`model` overrides what the controller and observers believe; equal values change nothing,
    and DOB 1 absorbs a 30 % heavier load (the (m − m̂)·ẋ2 term joins the lumped disturbance)."""
    t = np.linspace(0.0, 0.7, 1401)
    late = t >= 0.5
    nominal = simulate_reference(0.7, t, paper_params())
    same = simulate_reference(0.7, t, paper_params(model={"m": 10.0, "beta_e": 1.8e9}))
    np.testing.assert_array_equal(nominal["x1"], same["x1"])
    heavy = simulate_reference(0.7, t, paper_params(m=13.0, model={"m": 10.0}))
    assert np.abs(heavy["e"][late]).max() < 1.1 * np.abs(nominal["e"][late]).max()
    leaky = simulate_reference(0.7, t, paper_params(ctl=3e-13, model={"ctl": 2.48815e-14}))
    assert np.abs(leaky["e"][late]).max() > 2.0 * np.abs(nominal["e"][late]).max()
