"""The plants labs have (docs/model.md, "Plants labs have"): two-chamber cylinder, Stribeck
friction, second-order valve, end stops, quantised and delayed measurements, checked against
the symmetric reduction, an independent SciPy solve of the equations, conservation, statics
and exact sampling properties."""

from __future__ import annotations

import math

import ehpy
import numpy as np
import pytest
from scipy.integrate import solve_ivp

trapz = getattr(np, "trapezoid", None) or np.trapz  # numpy < 2 has only trapz
PS = 12e6
CTL = 2.48815e-14


def paper(**over: object) -> ehpy.Scenario:
    return ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 1.0, **over})


def test_symmetric_two_chamber_is_the_load_pressure_plant() -> None:
    base = paper()
    sym = base.replace(**{"plant.cylinder": "two-chamber", "plant.volume": "constant", "plant.cel": 0.0,
                          "plant.cil": CTL, "plant.pt": 0.0, "plant.pa0": PS / 2, "plant.pb0": PS / 2})
    a, b = ehpy.simulate(base), ehpy.simulate(sym)
    for k in ("x1", "x2", "x3", "u"):
        scale = np.max(np.abs(a[k]))
        assert np.max(np.abs(a[k] - b[k])) <= 1e-12 * scale, k
    # pA + pB = ps is invariant, and x3 = pA − pB
    assert np.max(np.abs(b["pa"] + b["pb"] - PS)) <= 1e-9 * PS
    assert np.max(np.abs(b["pa"] - b["pb"] - b["x3"])) <= 1e-9 * PS


def ssqrt(a: float) -> float:
    return math.copysign(math.sqrt(abs(a)), a)


LAB = {"m": 10.0, "k": 50.0, "b": 1000.0, "aa": 4.9087e-4, "ab": 2.8981e-4, "va0": 3.4544e-5,
       "vb0": 2.4491e-5, "beta_e": 1.8e9, "rho": 840.0, "cd": 0.6, "w": 5.2e-3, "kv": 1.33e-5, "ps": PS,
       "pt": 1e5, "cil": 1.65815e-14, "cel": 1.66e-14, "fc": 60.0, "fs": 90.0, "vs": 5e-3, "v_eps": 1e-3,
       "valve_wn": 942.5, "valve_zeta": 0.7, "x_max": 0.015, "stop_k": 1e8, "stop_b": 1e4,
       "stop_delta": 1e-4}


def test_two_chamber_friction_valve_stop_under_pid_matches_scipy() -> None:
    """Closed loop with the PID (kp, ki; its equations written here) pushing the piston into the
    upper stop; the reference solves the equations of docs/model.md with Radau."""
    p = LAB
    kp, ki = 5000.0, 2e5
    A, f = 0.02, 0.5
    pb0 = PS / 2
    pa0 = p["ab"] / p["aa"] * pb0
    t_end = 0.6
    sc = paper(**{"sim.t_end": t_end, "sim.dt": 1e-6, "sim.save_every": 100, "controller.kind": "pid",
                  "controller.kp": kp, "controller.ki": ki, "controller.kd": 0.0,
                  "plant.cylinder": "two-chamber", "plant.ap": p["aa"],
                  **{f"plant.{k}": v for k, v in p.items()}})
    r = ehpy.simulate(sc)
    assert r.status == 0

    def rhs(t: float, s: np.ndarray) -> list[float]:
        x1, x2, pa, pb, xv, xvd, integ = s
        e = A * math.sin(2 * math.pi * f * t) - x1
        u = kp * e + ki * integ
        d = 200.0 + 100.0 * math.sin(2 * math.pi * 1.0 * t)
        if xv >= 0:
            qa = p["cd"] * p["w"] * xv * ssqrt(2 * (PS - pa) / p["rho"])
            qb = p["cd"] * p["w"] * xv * ssqrt(2 * (pb - p["pt"]) / p["rho"])
        else:
            qa = p["cd"] * p["w"] * xv * ssqrt(2 * (pa - p["pt"]) / p["rho"])
            qb = p["cd"] * p["w"] * xv * ssqrt(2 * (PS - pb) / p["rho"])
        ff = p["b"] * x2 + (p["fc"] + (p["fs"] - p["fc"]) * math.exp(-(x2 / p["vs"]) ** 2)) * math.tanh(x2 / p["v_eps"])
        dl = x1 - p["x_max"]
        fstop = -max(0.0, p["stop_k"] * dl + p["stop_b"] * min(1.0, dl / p["stop_delta"]) * x2) if dl > 0 else 0.0
        va, vb = p["va0"] + p["aa"] * x1, p["vb0"] - p["ab"] * x1
        qi = p["cil"] * (pa - pb)
        return [x2,
                (p["aa"] * pa - p["ab"] * pb - p["k"] * x1 - ff - d + fstop) / p["m"],
                p["beta_e"] / va * (qa - p["aa"] * x2 - qi - p["cel"] * pa),
                p["beta_e"] / vb * (-qb + p["ab"] * x2 + qi - p["cel"] * pb),
                xvd,
                p["valve_wn"] ** 2 * (p["kv"] * u - xv) - 2 * p["valve_zeta"] * p["valve_wn"] * xvd,
                e]

    sol = solve_ivp(rhs, (0.0, t_end), [0, 0, pa0, pb0, 0, 0, 0], method="Radau", t_eval=np.asarray(r.t),
                    rtol=1e-11, atol=[1e-13, 1e-11, 1e-3, 1e-3, 1e-15, 1e-12, 1e-14])
    assert sol.success
    assert np.max(r["x1"]) > p["x_max"]  # the stop was reached
    err = np.max(np.abs(sol.y[0] - r["x1"]))
    assert err < 1e-9, err
    # pA pressed to ps against the stop: the valve root's infinite slope there limits both solvers
    assert np.max(np.abs(sol.y[2] - r["pa"])) < 1e-5 * PS


def test_integrated_chamber_flows_are_the_volume_changes() -> None:
    """Mass balance of chamber A from the recorded signals: ∫(QA − leaks) dt = ΔVA + ∫VA/βe dpA."""
    p = LAB
    sc = paper(**{"sim.t_end": 0.4, "sim.t_skip": 0.0, "sim.save_every": 1, "plant.cylinder": "two-chamber", "plant.ap": p["aa"],
                  **{f"plant.{k}": v for k, v in p.items() if k not in ("x_max",)}})
    r = ehpy.simulate(sc)
    t, x1, pa, pb, xv = (np.asarray(r[k]) if k != "t" else np.asarray(r.t) for k in ("t", "x1", "pa", "pb", "xv"))
    cdw = p["cd"] * p["w"]
    head = np.where(xv >= 0, PS - pa, pa - p["pt"])
    qa = cdw * xv * np.sign(head) * np.sqrt(2 * np.abs(head) / p["rho"])
    net = qa - p["cil"] * (pa - pb) - p["cel"] * pa
    va = p["va0"] + p["aa"] * x1
    lhs = trapz(net, t)
    rhs = va[-1] - va[0] + trapz(va / p["beta_e"] * np.gradient(pa, t), t)
    assert abs(lhs - rhs) <= 1e-3 * trapz(np.abs(net), t)


def test_pushed_into_a_stop_it_rests_within_the_penetration() -> None:
    x_max, k_stop = 0.002, 1e9
    sc = paper(**{"sim.t_end": 0.5, "sim.t_skip": 0.0, "controller.kind": "none", "controller.u": {"t": [0.0], "u": [0.5]},
                  "plant.x_max": x_max, "plant.stop_k": k_stop, "disturbance.offset": 0.0,
                  "disturbance.amplitude": 0.0, "plant.k": 0.0})
    r = ehpy.simulate(sc)
    assert r.status == 0
    x1, x3 = r["x1"][-1], r["x3"][-1]
    force = 4.812e-4 * x3  # the net hydraulic force holding it there (k = 0, d = 0, v = 0)
    # at rest up to the creep the leakage allows (the stop's damping term is then negligible)
    assert abs(r["x2"][-1]) * 1e5 < 1e-3 * force
    assert x1 - x_max == pytest.approx(force / k_stop, rel=1e-3)


def test_breakaway_at_the_static_friction() -> None:
    """A slowly rising load force on a nearly force-free piston: it starts to slide at fs."""
    fs = 90.0
    sc = paper(**{"sim.t_end": 2.5, "controller.kind": "none", "plant.ap": 1e-12, "plant.k": 0.0,
                  "plant.b": 1.0, "plant.fs": fs, "plant.fc": 60.0, "plant.vs": 1e-2, "plant.v_eps": 1e-4,
                  "disturbance.offset": 0.0, "disturbance.amplitude": 2 * fs, "disturbance.frequency": 0.05})
    r = ehpy.simulate(sc)
    moving = np.flatnonzero(np.abs(r["x2"]) > 1e-3)
    assert moving.size
    d_start = abs(r["d"][moving[0]])
    assert d_start == pytest.approx(fs, rel=0.03)
    assert np.all(np.abs(r["x2"][: max(moving[0] - 200, 1)]) < 1e-3)


def test_quantised_position_takes_only_multiples_of_q() -> None:
    q, kp = 1e-5, 5000.0
    sc = paper(**{"sim.t_end": 0.2, "sim.t_skip": 0.0, "controller.kind": "pid", "controller.ki": 0.0, "controller.kd": 0.0,
                  "controller.kp": kp, "noise.position_quant": q, "noise.position_std": 3e-6, "noise.seed": 1})
    r = ehpy.simulate(sc)
    y = (r["yd"] - r["u"] / kp) / q  # u = kp·(yd − y)
    assert np.max(np.abs(y - np.round(y))) < 1e-6
    assert len(np.unique(np.round(y))) > 10


@pytest.mark.parametrize("j", [1, 3])
def test_delay_is_an_exact_shift_of_what_the_law_sees(j: int) -> None:
    over = {"sim.t_end": 0.3, "sim.t_skip": 0.0, "sim.control_period": 1e-4, "sim.save_every": 10, "controller.kind": "none",
            "controller.u": {"t": [0.0, 0.1, 0.3], "u": [0.0, 1.0, -0.5]}}
    a = ehpy.simulate(paper(**over))
    b = ehpy.simulate(paper(**over, **{"sim.delay": j}))
    np.testing.assert_array_equal(a["x1"], b["x1"])  # open loop: the plant does not see it
    va, vb = np.asarray(a["v_hat"]), np.asarray(b["v_hat"])
    assert np.any(va != 0)
    np.testing.assert_array_equal(vb[j:], va[:-j])


def test_delay_needs_a_control_period() -> None:
    with pytest.raises(ehpy.ScenarioError, match="sim.delay"):
        paper(**{"sim.delay": 1})


def test_lab_servo_alone_equals_its_row_in_a_16_lane_batch() -> None:
    sc = ehpy.Scenario.builtin("lab-servo").replace(**{"sim.t_end": 0.6})
    one = ehpy.simulate(sc)
    fs = np.linspace(60.0, 120.0, 16)
    fs[5] = 90.0
    b = ehpy.simulate_batch(sc, {"plant.fs": fs, "plant.valve_wn": np.where(np.arange(16) == 5, 942.5, 700.0)},
                            keep="trajectories", threads=1)
    for k in ("x1", "u", "pa", "pb"):
        np.testing.assert_array_equal(np.asarray(b[k])[5], one[k])
    assert b.metrics["rmse_e"][5] == one.metrics["rmse_e"]


def test_lab_servo_runs_and_tracks() -> None:
    r = ehpy.simulate(ehpy.Scenario.builtin("lab-servo"))
    assert r.status == 0
    assert r.metrics["rmse_e"] < 1e-3
