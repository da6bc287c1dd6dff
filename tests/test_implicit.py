"""The implicit method (docs/numerics.md: L-stable SDIRK2) and the step-size guidance (ehpy.guidance).

- observed order 2 on smooth problems: the measured-velocity servo against the SciPy DOP853
  reference, hydcyl against a fine-step RK4;
- stiff cases beyond RK4's stability limit: RK4 diverges (or, in the circuit, where the orifice
  and the p3 >= 0 clamp keep it finite, chatters far off the solution) while the implicit method
  at the same dt stays within a stated error of a fine-step reference;
- the paper's loop with the controller sampled at 1e-4 s and the plant stepped at the same 1e-4 s;
- the guidance refuses exactly the unstable entries of a small table of scenarios, and forced
  runs confirm that those diverge and the others do not.
"""

from __future__ import annotations

import math
import warnings

import ehpy
import numpy as np
import pytest
from ehpy import guidance
from ehpy.errors import ScenarioError
from reference_servo import paper_params, simulate_reference

PAPER = ehpy.Scenario.builtin("paper")
SMOOTH = {"controller.velocity": "measured", "sim.t_end": 0.05, "sim.t_skip": 0.0}
# βe ×10 and Vt /10 on plant and model: the oil column at ω_h ≈ 16400 rad/s (paper: 1640)
STIFF = {"plant.beta_e": 1.8e10, "plant.vt": 6.2e-6, "controller.model.beta_e": 1.8e10,
         "controller.model.vt": 6.2e-6}
STIFF_PLANT = {"plant.beta_e": 1.8e10, "plant.vt": 6.2e-6}  # the law keeps the paper's model


def _sim(sc, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", guidance.StepSizeWarning)
        return ehpy.simulate(sc.replace(**kw) if kw else sc)


def _order(errs):
    return [abs(math.log2(b / a)) for a, b in zip(errs, errs[1:])]


# --- order -------------------------------------------------------------------------------------

def test_implicit_is_second_order_on_the_smooth_servo():
    """Measured velocity (the smooth loop: plant, law and force DOB all in the stepper), errors
    at 11 common times against DOP853 at rtol 1e-12."""
    t_end = SMOOTH["sim.t_end"]
    t_eval = np.linspace(0.0, t_end, 11)
    ref = simulate_reference(t_end, t_eval, paper_params())
    errs = {"x1": [], "x3": []}
    for dt in (2.5e-5, 5e-5, 1e-4):
        r = _sim(PAPER, **SMOOTH, **{"sim.method": "implicit", "sim.dt": dt,
                                     "sim.save_every": round(t_end / 10 / dt)})
        assert r.status == 0
        np.testing.assert_allclose(r.t, t_eval, atol=1e-12)
        for k, e in errs.items():
            e.append(float(np.max(np.abs(r[k] - ref[k]))))
    for k, e in errs.items():
        for p in _order(e):
            assert abs(p - 2) < 0.35, (k, e)
    # and small in absolute terms: 1e-4 s is 10 steps of the paper's default dt
    assert errs["x1"][-1] < 1e-8, errs


def test_implicit_is_second_order_on_hydcyl():
    """hydcyl (jumps of Q at 0.04 and 0.05 s, on the grid) against RK4 at dt = 1e-6."""
    hyd = ehpy.Scenario.builtin("hydcyl")
    ref = _sim(hyd, **{"sim.dt": 1e-6, "sim.save_every": 1000})
    errs = []
    for dt in (1e-4, 5e-5, 2.5e-5):
        r = _sim(hyd, **{"sim.method": "implicit", "sim.dt": dt, "sim.save_every": round(1e-3 / dt)})
        assert r.status == 0 and len(r.t) == len(ref.t)
        errs.append(float(np.max(np.abs(r["p3"] - ref["p3"]))))
    ps = 0.005 / 3e-9
    for p in _order(errs):
        assert abs(p - 2) < 0.35, errs
    assert errs[0] < 1e-6 * ps, errs


# --- stiff cases -------------------------------------------------------------------------------

def test_stiff_servo_plant_rk4_diverges_implicit_tracks():
    """The stiff oil column (STIFF) driven open loop by a valve command with ramps: RK4's limit is
    ~1.6e-4 s (2.83/ω_h); at 2e-4 s it diverges, and the guidance refuses it. The implicit
    method at 2e-4 s and 1e-3 s follows the position of RK4 at 1e-6 s to 1e-6 m (0.1 % of the
    0.9 mm stroke); it damps the oil column's 2.6 kHz ringing instead of resolving it (the load
    pressure x3 is then off during the ringing, as the guidance's accuracy warning says)."""
    u = {"t": [0.0, 0.1, 0.2, 0.3], "u": [0.0, 0.5, 0.5, -0.5]}
    ol = PAPER.replace(**STIFF, **{"controller.kind": "none", "controller.u": u, "sim.t_end": 0.4,
                                   "sim.t_skip": 0.0, "disturbance.amplitude": 0.0})
    ref = _sim(ol, **{"sim.dt": 1e-6, "sim.save_every": 1000})
    assert ref.status == 0
    stroke = float(np.max(np.abs(ref["x1"])))
    assert stroke > 5e-4
    rk = ol.replace(**{"sim.dt": 2e-4, "sim.save_every": 5})
    with pytest.raises(ScenarioError, match=r"sim.dt = 0.0002: exceeds the rk4 stability limit .* oil column"):
        ehpy.simulate(rk)
    r = _sim(rk, **{"sim.force": True})
    assert r.status == 1 and r.metrics["t_stop"] < 0.4
    for dt in (2e-4, 1e-3):
        r = _sim(ol, **{"sim.method": "implicit", "sim.dt": dt, "sim.save_every": round(1e-3 / dt)})
        assert r.status == 0
        err = float(np.max(np.abs(r["x1"] - ref["x1"])))
        assert err < 1e-6, (dt, err)


def test_stiff_circuit_rk4_chatters_implicit_tracks():
    """hydcyl4 with cylinder 2's spring 1000× stiffer: its pressure mode reaches 3.7e5 1/s at
    zero valve flow, beyond RK4's radius at dt = 1e-5 (|λ|·dt ≈ 3.7 > 2.79). RK4 stays finite
    (the orifice's conductance falls as the flow grows, and p3 >= 0 is clamped) but cylinder 2
    chatters far off the solution; the implicit method at the same dt is within 1e-4 of the peak
    pressure of RK4 at dt = 1e-7 (sampled every 1e-4 s, the pump-flow ramp included)."""
    sc = ehpy.Scenario.builtin("hydcyl4")
    cyl = sc.raw["cylinder"]
    stiff = sc.replace(cylinder=[cyl[0], {**cyl[1], "k": cyl[1]["k"] * 1000}, cyl[2], cyl[3]])
    ref = _sim(stiff, **{"sim.dt": 1e-7, "sim.save_every": 1000})
    pmax = float(np.max(ref["p3"]))
    with pytest.raises(ScenarioError, match=r"exceeds the rk4 stability limit .* cylinder 2 pressure"):
        ehpy.simulate(stiff)
    rk = _sim(stiff, **{"sim.force": True, "sim.save_every": 10})
    imp = _sim(stiff, **{"sim.method": "implicit", "sim.save_every": 10})
    assert imp.status == 0
    rk_err = float(np.max(np.abs(rk["p3"] - ref["p3"]))) if rk.status == 0 else math.inf
    imp_err = float(np.max(np.abs(imp["p3"] - ref["p3"])))
    assert rk_err > 0.2 * pmax, rk_err / pmax
    assert imp_err < 1e-4 * pmax, imp_err / pmax


# --- the paper at control rate -----------------------------------------------------------------

def test_paper_sampled_at_1e4_with_the_plant_at_1e4():
    """The paper's loop with the controller and observers sampled at 1e-4 s (ZOH) and the plant
    stepped by the implicit method at the same 1e-4 s: 10× fewer plant steps than the default.
    The run agrees with RK4 at dt = 1e-5 under the same sampling to 1e-7 m, and with the
    continuous-time loop (RK4, dt = 1e-5, continuous control) to 1e-4 m (0.5 % of the 2 cm
    amplitude; sampling itself costs max|e| 4.7e-5 m against 2.4e-6 m continuous)."""
    cont = _sim(PAPER)
    sampled = PAPER.replace(**{"sim.control_period": 1e-4})
    fine = _sim(sampled)
    imp = _sim(sampled, **{"sim.method": "implicit", "sim.dt": 1e-4, "sim.save_every": 1})
    assert cont.status == fine.status == imp.status == 0
    x1 = imp["x1"]
    assert len(x1) == len(fine.t) == len(cont.t)  # all sampled every 1e-4 s
    assert np.max(np.abs(x1 - fine["x1"])) < 1e-7
    assert np.max(np.abs(x1 - cont["x1"])) < 1e-4
    assert imp.metrics["max_abs_e"] < 6e-5
    assert abs(imp.metrics["max_abs_e"] - fine.metrics["max_abs_e"]) < 1e-3 * fine.metrics["max_abs_e"]


# --- the guidance against the runs -------------------------------------------------------------

SERVO_TABLE = [
    # (overrides of `paper`, refused?)
    ({"sim.method": "euler", "sim.dt": 1e-3}, True),      # Euler limit 3.3e-4 (oscillatory loop mode)
    ({"sim.method": "euler", "sim.dt": 2e-4}, False),
    ({"sim.method": "rk4", "sim.dt": 1e-3}, True),        # RK4 limit 7.2e-4 (real loop mode −3109)
    ({"sim.method": "rk4", "sim.dt": 5e-4}, False),       # inaccurate (warns), stable
    ({"sim.method": "implicit", "sim.dt": 1e-3}, False),  # no limit (warns: the oscillation is damped)
    ({"sim.control_period": 1.5e-3}, True),                # sampled law: Euler limit 9.4e-4 (k2 = 1700)
    ({"sim.control_period": 5e-4}, False),
    ({"controller.velocity": "measured", "sim.dt": 1e-3}, False),  # the law cancels the oil column
    ({**STIFF, "sim.dt": 1e-5}, False),
    ({**STIFF, "sim.dt": 2e-4}, True),                     # RK4 limit 1.4e-4
    # a stiffer plant than the law's model, sampled: the held plant's pressure pole (~2e5 1/s)
    # makes the sampled-data loop diverge above ~1e-5 s, far below every Euler limit
    ({**STIFF_PLANT, "sim.control_period": 1e-5}, False),  # the period the guidance suggests
    ({**STIFF_PLANT, "sim.control_period": 2e-5}, True),   # spectral radius 1.5
    ({**STIFF_PLANT, "sim.control_period": 2e-4}, True),
    ({**STIFF_PLANT, "sim.control_period": 5e-4}, True),   # radius 0.99: an island, refused
    ({**STIFF_PLANT, "controller.velocity": "measured", "sim.control_period": 5e-4}, True),
]


@pytest.mark.parametrize("over, refused", SERVO_TABLE)
def test_guidance_refuses_exactly_the_diverging_servo_runs(over, refused):
    sc = PAPER.replace(**over, **{"sim.t_end": 1.2})
    g = guidance.check(sc)
    assert g.unstable == refused, g.message
    if refused:
        with pytest.raises(ScenarioError) as e:
            ehpy.simulate(sc)
        msg = str(e.value)
        assert "sim.force = true" in msg and ("sim.dt" in msg or "sim.control_period" in msg), msg
    r = _sim(sc, **{"sim.force": True})
    if refused:
        # it really diverges: stopped (non-finite, or pressure out of range) or lost
        assert r.status != 0 or r.metrics["max_abs_e"] > 1e-2, r.metrics
    else:
        assert r.status == 0 and r.metrics["max_abs_e"] < 1e-3, r.metrics


def test_sampled_loop_suggestion_runs_and_is_reported(capsys):
    """The refusal of a diverging control period names a period on the dt grid; that period runs,
    and `ehpy stability` prints the sampled loop's spectral radius."""
    sc = PAPER.replace(**STIFF_PLANT, **{"sim.control_period": 2e-4, "sim.t_end": 1.2})
    g = guidance.check(sc)
    rho, safe = g.sampled_loop
    assert g.unstable and rho > 1.0 and safe is not None and safe < 2e-4
    with pytest.raises(ScenarioError) as e:
        ehpy.simulate(sc)
    msg = str(e.value)
    assert "sim.control_period" in msg and "spectral radius" in msg, msg
    suggested = float(msg.split("use control_period <= ")[1].split(",")[0].split(" ")[0])
    assert abs(suggested / 1e-5 - round(suggested / 1e-5)) < 1e-9  # a multiple of dt
    r = _sim(sc, **{"sim.control_period": suggested})
    assert r.status == 0 and r.metrics["max_abs_e"] < 1e-3, r.metrics
    # the paper's law at 5e-4 s: stable for every period up to it
    ok = guidance.check(PAPER.replace(**{"sim.control_period": 5e-4}))
    assert ok.sampled_loop[0] < 1.0 and ok.sampled_loop[1] == pytest.approx(5e-4)
    assert any("spectral radius" in line and "up to 5.0e-4 s" in line for line in ok.lines())


def _hydcyl_const(**over):
    """hydcyl at constant pump flow (no breakpoints, so any dt fits the grid), 1 s: it settles at
    p1 = p2 = p3 = Q/C2 within ~0.2 s."""
    sc = ehpy.Scenario.builtin("hydcyl")
    return sc.replace(**{"pump.flow": 0.005, "sim.t_end": 1.0, "sim.save_every": 1, **over})


CIRCUIT_TABLE = [
    # hydcyl's mode is 130 1/s: Euler limit 0.8·2/130 = 1.2e-2 s, RK4 0.8·2.79/130 = 1.7e-2 s
    ({"sim.method": "euler", "sim.dt": 0.01}, False),
    ({"sim.method": "euler", "sim.dt": 0.02}, True),
    ({"sim.method": "rk4", "sim.dt": 0.01}, False),
    ({"sim.method": "rk4", "sim.dt": 0.025}, True),
    ({"sim.method": "rk4", "sim.dt": 0.05}, True),
    ({"sim.method": "implicit", "sim.dt": 0.05}, False),
    ({"sim.method": "implicit", "sim.dt": 0.1}, False),
]


@pytest.mark.parametrize("over, refused", CIRCUIT_TABLE)
def test_guidance_refuses_exactly_the_diverging_circuit_runs(over, refused):
    """Beyond the limit the chatter stays finite (the orifice's conductance falls with the flow,
    p3 >= 0 is clamped), so "diverges" here means: does not settle at the steady state."""
    sc = _hydcyl_const(**over)
    assert guidance.check(sc).unstable == refused
    if refused:
        with pytest.raises(ScenarioError, match="stability limit"):
            ehpy.simulate(sc)
    r = _sim(sc, **{"sim.force": True})
    assert r.status == 0
    ps = 0.005 / 3e-9
    p3 = r["p3"][:, 0]
    tail = p3[len(p3) // 2:]
    settled = abs(p3[-1] / ps - 1) < 1e-3 and np.ptp(tail) < 1e-3 * ps
    assert settled != refused, (p3[-1] / ps, np.ptp(tail) / ps)


def test_builtins_pass_and_stability_prints_the_guidance(capsys):
    from ehpy.cli import main
    for name in ehpy.scenario.builtin_names():
        g = guidance.check(name)
        if name == "lab-servo":
            # its sampled loop at 1e-4 s has spectral radius 1.00076 (the one Jacobian, as
            # linearize finds): warned as ringing, never refused
            assert g.verdict == "inaccurate" and "expect it to ring" in g.message, g.message
            continue
        assert g.verdict == "ok", (name, g.message)
    assert main(["stability", "hydcyl4"]) == 0
    out = capsys.readouterr().out
    assert "step-size guidance" in out and "cylinder 2 pressure" in out and "rk4 7.1e-4 s" in out


def test_cli_refuses_with_one_line_and_force_runs(capsys):
    from ehpy.cli import main
    args = ["simulate", "paper", "--set", 'sim.method="euler"', "--set", "sim.dt=1e-3"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("ehpy: error: builtin:paper: sim.dt = 0.001: exceeds the euler stability limit 3.3e-4 s")
    assert 'use method = "implicit", dt <= 3.3e-4, or sim.force = true' in err[0]
    assert main(args + ["--force"]) == 3  # it runs, and diverges: status 1 (exit 3)
    cap = capsys.readouterr()
    assert "status 1" in cap.out
    # the warning, then the status line of a run whose status is not 0
    assert cap.err.count("\n") == 2 and cap.err.startswith("ehpy: warning: ") and "ehpy: status 1" in cap.err
    # an inaccurate (stable) step warns on one line and runs
    assert main(["simulate", "paper", "--set", "sim.dt=5e-4", "--set", "sim.t_end=0.5",
                 "--set", "sim.t_skip=0.1"]) == 0
    cap = capsys.readouterr()
    assert cap.err.startswith("ehpy: warning: builtin:paper: dt = 5.0e-4 resolves the lightly damped")


def test_force_key_and_batches():
    sc = PAPER.replace(**{"sim.method": "euler", "sim.dt": 1e-3, "sim.t_end": 0.5, "sim.t_skip": 0.0})
    with pytest.raises(ScenarioError):
        ehpy.simulate(sc)
    assert "force" not in "".join(sc.core_args()[0])  # Python only: never reaches the core
    with pytest.raises(ScenarioError, match="must be true or false"):
        PAPER.replace(**{"sim.force": 1})
    assert "force = true" in sc.replace(**{"sim.force": True}).to_toml()
    # a batch is not refused: each run has its own status; the unstable base warns once
    with pytest.warns(guidance.StepSizeWarning, match="a batch runs anyway"):
        b = ehpy.simulate_batch(sc, {"plant.m": np.array([10.0, 12.0])})
    assert np.all(b.status != 0)
    # a stable base whose second run crosses the limit (βe ×1e4: ω_h ≈ 1.6e5 rad/s, RK4 needs
    # dt < 1.7e-5): that run alone fails, is marked by its own verdict, and the batch warns once
    base = PAPER.replace(**{"sim.t_end": 0.5, "sim.t_skip": 0.1, "sim.dt": 5e-5})
    with pytest.warns(guidance.StepSizeWarning, match="1 of 2 runs are beyond their own step-size limit"):
        b = ehpy.simulate_batch(base, {"plant.beta_e": np.array([1.8e9, 1.8e13])})
    assert b.status[0] == 0 and b.status[1] != 0
    assert b["dt_over_limit"].tolist() == [0.0, 1.0]
