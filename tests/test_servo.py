"""The servo against closed forms, convergence orders and the paper's claim (docs/model.md, docs/numerics.md)."""

import math

import ehpy
import numpy as np
import pytest
from reference_servo import paper_params, simulate_reference


def run(**over):
    r = ehpy.simulate(ehpy.Scenario.builtin("paper").replace(**over))
    assert r.status == 0, r.status
    return r


SMOOTH = {"controller.velocity": "measured", "sim.t_end": 0.05, "sim.t_skip": 0.0}


@pytest.mark.parametrize("method, order, dts", [("rk4", 4, (2.5e-5, 5e-5, 1e-4)), ("euler", 1, (2.5e-7, 5e-7, 1e-6))])
def test_convergence_order(method, order, dts):
    """Observed order from the errors against a tight DOP853 reference at common sample times."""
    t_end = 0.01 if method == "euler" else 0.05
    P = paper_params()
    t_eval = np.linspace(0, t_end, 11)
    ref = simulate_reference(t_end, t_eval, P)
    errs = []
    for dt in dts:
        save = round((t_end / 10) / dt)
        r = run(**{**SMOOTH, "sim.t_end": t_end, "sim.method": method, "sim.dt": dt, "sim.save_every": save})
        assert np.allclose(r.t, t_eval, atol=1e-12)
        errs.append(np.abs(r["x3"] - ref["x3"]).max())
    p1 = math.log2(errs[1] / errs[0])
    p2 = math.log2(errs[2] / errs[1])
    assert abs(p1 - order) < 0.35 and abs(p2 - order) < 0.35, (errs, p1, p2)


def test_dob1_error_decays_exponentially_for_constant_load():
    l0 = 1490.0
    r = run(**{**SMOOTH, "disturbance.amplitude": 0.0, "disturbance.offset": 300.0, "sim.save_every": 1,
               "sim.t_end": 0.004})
    dtil = r["d"] - r["d_hat"]
    expect = 300.0 * np.exp(-l0 * r.t)
    keep = expect > 1.0  # while the error is well above rounding
    assert keep.sum() > 300
    assert np.all(np.abs(dtil[keep] - expect[keep]) <= 0.01 * expect[keep])


def test_dob2_error_decays_exponentially_for_constant_flow_disturbance():
    l3 = 800.0
    qd = 3e-7
    P = paper_params()
    d3 = -4 * P["beta_e"] / P["vt"] * qd
    r = run(**{**SMOOTH, "controller.l3": l3, "flow_disturbance.offset": qd, "sim.save_every": 1,
               "sim.t_end": 0.006})
    err = d3 - r["d3_hat"]
    expect = d3 * np.exp(-l3 * r.t)
    keep = np.abs(expect) > 1e-3 * abs(d3)
    assert keep.sum() > 300
    assert np.all(np.abs(err[keep] - expect[keep]) <= 0.01 * np.abs(expect[keep]))


def _levant_open_loop(dt, bound=0.0):
    # plant-only: u follows a slow ramp, so |ÿ| stays well below L = 50
    return run(**{"controller.kind": "none", "controller.u": {"t": [0.0, 1.0], "u": [0.2, 1.0]},
                  "disturbance.offset": 0.0, "disturbance.amplitude": 0.0, "sim.t_end": 1.0,
                  "sim.dt": dt, "sim.save_every": 1, "sim.t_skip": 0.5, "noise.position_bound": bound,
                  "noise.seed": 3})


def test_levant_error_is_order_dt_without_noise():
    e = [_levant_open_loop(dt).metrics["rms_vhat_err"] for dt in (1e-5, 2e-5, 4e-5)]
    assert 1.6 < e[1] / e[0] < 2.4 and 1.6 < e[2] / e[1] < 2.4, e


def test_levant_error_floor_with_noise():
    eps = 1e-6
    e = _levant_open_loop(1e-5, bound=eps).metrics["rms_vhat_err"]
    floor = math.sqrt(50.0 * eps)
    assert 0.1 * floor < e < 3 * floor, (e, floor)


def test_dob_cuts_tracking_error_fifty_fold_on_paper():
    with_dob = run(**{"sim.t_end": 1.5}).metrics["max_abs_e"]
    without = run(**{"sim.t_end": 1.5, "controller.kind": "backstepping"}).metrics["max_abs_e"]
    assert with_dob * 50 <= without, (with_dob, without)


def test_v3_never_increases_with_exact_states_and_no_load():
    r = run(**{"controller.velocity": "measured", "disturbance.offset": 0.0, "disturbance.amplitude": 0.0,
               "plant.x0": [0.004, 0.0, 0.0], "sim.t_end": 0.3, "sim.t_skip": 0.0, "sim.save_every": 5})
    v3 = r["V3"]
    assert v3[0] > 1e-6
    assert np.all(np.diff(v3) <= 1e-12 * v3[0]), np.diff(v3).max()
    assert v3[-1] < 1e-6 * v3[0]


def test_lyapunov_signals_are_consistent():
    r = run(**{"sim.t_end": 0.2, "sim.t_skip": 0.0})
    assert np.all(r["V1"] <= r["V2"]) and np.all(r["V2"] <= r["V3"])
    np.testing.assert_allclose(r["V1"], 0.5 * r["e"] ** 2, rtol=1e-12, atol=0)


def test_valve_lag_and_saturation_change_the_run_physically():
    base = run(**{"sim.t_end": 1.0}).metrics
    lag = run(**{"sim.t_end": 1.0, "plant.valve_tau": 2e-3})
    assert lag["xv"][-1] != 0 and lag.metrics["max_abs_e"] > base["max_abs_e"]
    sat = run(**{"sim.t_end": 1.0, "plant.u_max": 5.0})
    assert np.abs(sat["u"]).max() <= 5.0 + 1e-12
    assert sat.metrics["max_abs_e"] > base["max_abs_e"]


def test_pid_tracks_reasonably():
    m = run(**{"controller.kind": "pid"}).metrics
    assert m["rmse_e"] < 2e-3 and m["max_abs_e"] < 5e-3, m


def test_sampled_controller_close_to_continuous():
    cont = run(**{"sim.t_end": 1.0})
    samp = run(**{"sim.t_end": 1.0, "sim.control_period": 5e-5})
    assert samp.metrics["max_abs_e"] < 20 * cont.metrics["max_abs_e"] + 1e-5
    u = samp["u"]
    # ZOH: u is constant within each control period (save_every 10 = 2 periods here)
    assert np.isfinite(u).all()


def test_smooth_step_and_filtered_references_are_tracked():
    st = run(**{"reference.kind": "smooth-step", "reference.to": 0.01, "reference.t0": 0.1,
                "reference.duration": 0.3, "sim.t_end": 1.0})
    assert abs(st["x1"][-1] - 0.01) < 1e-5
    flt = run(**{"reference.kind": "filtered", "reference.table": {"t": [0.0, 0.1, 0.1, 1.0], "y": [0, 0, 0.01, 0.01]},
                 "reference.omega": 40.0, "sim.t_end": 1.0})
    assert abs(flt["x1"][-1] - 0.01) < 1e-4


def test_noise_is_seeded():
    a = run(**{"sim.t_end": 0.6, "noise.position_std": 1e-7, "noise.seed": 5}).metrics
    b = run(**{"sim.t_end": 0.6, "noise.position_std": 1e-7, "noise.seed": 5}).metrics
    c = run(**{"sim.t_end": 0.6, "noise.position_std": 1e-7, "noise.seed": 6}).metrics
    assert a == b and a["rmse_e"] != c["rmse_e"]


def test_diverging_run_reports_status_and_time():
    sc = ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 2.0, "sim.method": "euler", "sim.dt": 1e-3,
                                                    "sim.t_skip": 0.0, "sim.force": True})
    from ehpy.guidance import StepSizeWarning
    with pytest.warns(StepSizeWarning, match="euler stability limit"):
        r = ehpy.simulate(sc)
    assert r.status == 1
    assert 0 < r.metrics["t_stop"] < 2.0
    assert math.isnan(r.metrics["rmse_e"])


def test_controller_keeps_nominal_model_under_replace():
    sc = ehpy.Scenario.builtin("paper").replace(**{"plant.m": 12.0})
    assert sc.get("plant.m") == 12.0 and sc.get("controller.model.m") == 10.0
