"""ehpy's servo against the independent SciPy reference (tests/reference_servo.py).

The reference is written from docs/model.md only. With measured velocity the closed loop is smooth,
so ehpy's RK4 at dt = 1e-5 must agree with a tight-tolerance DOP853 solution to well below 1e-9 m
(the RK4 truncation error there is ~1e-14 m). The Levant loop (the `paper` default) has sign
switches and is compared with the reference's own fixed-step RK4 on the same grid.
"""

import ehpy
import numpy as np
import pytest
from reference_servo import paper_params, simulate_fixed_step, simulate_reference

T_END = 0.2
DT = 1e-5
SAVE_EVERY = 10
BASE = {
    "controller.velocity": "measured",
    "sim.t_end": T_END,
    "sim.t_skip": 0.0,
    "sim.dt": DT,
    "sim.save_every": SAVE_EVERY,
    "sim.method": "rk4",
}


def _ehpy(**over):
    sc = ehpy.Scenario.builtin("paper").replace(**{**BASE, **over})
    r = ehpy.simulate(sc)
    assert r.status == 0
    t = np.asarray(r.t, dtype=float)
    n = round(T_END / DT) // SAVE_EVERY
    np.testing.assert_allclose(t, np.arange(n + 1) * SAVE_EVERY * DT, rtol=0, atol=1e-15)
    return r, t


def _compare(r, ref, x1_tol=1e-9, rel_tol=1e-8):
    """Position to x1_tol [m]; x2, x3, u relative to their peak. The reference itself is good to
    ~1e-14 m in x1 and ~1e-10 relative in x3 (RK4 at 1e-5 vs DOP853 differ by 2e-15 m, 2e-10)."""
    x1 = np.asarray(r["x1"])
    assert np.all(np.isfinite(x1))
    assert np.abs(x1 - ref["x1"]).max() < x1_tol
    for key in ("x2", "x3", "u"):
        got = np.asarray(r[key])
        err = np.abs(got - ref[key]).max() / np.abs(ref[key]).max()
        assert err < rel_tol, (key, err)
    np.testing.assert_allclose(np.asarray(r["yd"]), ref["yd"], rtol=0, atol=1e-14)


@pytest.mark.parametrize(
    "over, ref_over",
    [
        ({}, {}),
        ({"controller.kind": "backstepping"}, {"controller": "backstepping"}),
        (
            {"controller.l3": 400.0, "flow_disturbance.offset": 2e-7},
            {"l3": 400.0, "qd_offset": 2e-7},
        ),
    ],
    ids=["backstepping-dob", "backstepping", "dob2-flow-disturbance"],
)
def test_measured_velocity_matches_scipy(over, ref_over):
    r, t = _ehpy(**over)
    P = paper_params(**ref_over)
    ref = simulate_reference(T_END, t, P)
    _compare(r, ref)
    d_hat = np.asarray(r["d_hat"])
    if P["controller"] == "backstepping":
        assert np.all(d_hat == 0.0)
    else:
        assert np.abs(d_hat - ref["d_hat"]).max() < 1e-5  # N; d(0) = 200 N, d̂(0) = 0
        assert d_hat[0] == 0.0


def test_input_limit_matches_scipy():
    """u limited to ±6.5 (|u| reaches 7.45 unlimited): the flow switches between the law's form
    and the spool at its limit, DOB 2's model valve too. The limit puts kinks in the right-hand
    side, which RK4 crosses at first order, so the agreement is looser than above, and it must
    improve as dt is halved (a different model would not converge to the reference)."""
    over = {"plant.u_max": 6.5, "controller.l3": 400.0}
    r, t = _ehpy(**over)
    ref = simulate_reference(T_END, t, paper_params(u_max=6.5, l3=400.0))
    u = np.asarray(r["u"])
    assert np.abs(u).max() <= 6.5 and np.mean(np.abs(u) == 6.5) > 0.1
    _compare(r, ref, x1_tol=1e-9, rel_tol=3e-6)
    fine = ehpy.simulate(ehpy.Scenario.builtin("paper").replace(
        **{**BASE, **over, "sim.dt": DT / 2, "sim.save_every": 2 * SAVE_EVERY}))

    def err(res, key):
        return np.abs(np.asarray(res[key]) - ref[key]).max() / np.abs(ref[key]).max()

    for key in ("x2", "x3"):
        assert err(fine, key) < err(r, key) / 4, key


def test_levant_paper_matches_fixed_step_reference():
    """The `paper` scenario itself (Levant velocity): same RK4 grid, controller at each stage."""
    over = {"controller.velocity": "levant"}
    r, t = _ehpy(**over)
    ref = simulate_fixed_step(
        paper_params(velocity="levant"), dt=DT, n_steps=round(T_END / DT),
        save_every=SAVE_EVERY,
    )
    np.testing.assert_allclose(ref["t"], t, rtol=0, atol=1e-15)
    # relative perturbations of 1e-15 in the parameters move x1 by < 1e-17 m here: the
    # differentiator's sign switches do not amplify rounding, so the same 1e-9 m holds
    _compare(r, ref, x1_tol=1e-9)
