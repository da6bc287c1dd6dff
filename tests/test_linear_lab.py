"""Linear models of a lab plant (two chambers, second-order valve, Stribeck friction, the DSP's
delay) against independent references: a finite-difference Jacobian of the plant equations of
docs/model.md written out here, python-control's own feedback with a delay of z^-j, and the
nonlinear run's own oscillation."""

from __future__ import annotations

import math
import warnings

import ehpy
import numpy as np
import pytest
from ehpy.analysis import linear

control = pytest.importorskip("control")


def lab(**kw):
    return ehpy.Scenario.builtin("lab-servo").replace(**kw)


def ssqrt(a):
    return math.copysign(math.sqrt(abs(a)), a)


def lab_plant_rhs(p, z, u, d):
    """docs/model.md, "Plants labs have": the two-chamber cylinder with varying volumes, the
    four-edge valve, Stribeck friction and the second-order spool; z = (x1, x2, pA, pB, xv, xv'),
    u held, no end-stop contact, no flow disturbance."""
    x1, x2, pa, pb, xv, xvd = z
    aa, ab = p["aa"], p["ab"]
    ff = p["b"] * x2 + (p["fc"] + (p["fs"] - p["fc"]) * math.exp(-(x2 / p["vs"]) ** 2)) * math.tanh(x2 / p["v_eps"])
    acc = (aa * pa - ab * pb - p["k"] * x1 - ff - d) / p["m"]
    va, vb = p["va0"] + aa * x1, p["vb0"] - ab * x1
    q = p["cd"] * p["w"] * xv
    if xv >= 0:
        qa, qb = q * ssqrt(2 * (p["ps"] - pa) / p["rho"]), q * ssqrt(2 * (pb - p["pt"]) / p["rho"])
    else:
        qa, qb = q * ssqrt(2 * (pa - p["pt"]) / p["rho"]), q * ssqrt(2 * (p["ps"] - pb) / p["rho"])
    leak = p["cil"] * (pa - pb)
    dpa = p["beta_e"] / va * (qa - aa * x2 - leak - p["cel"] * pa)
    dpb = p["beta_e"] / vb * (-qb + ab * x2 + leak - p["cel"] * pb)
    cmd = p["kv"] * min(max(u, -p["u_max"]), p["u_max"])
    wn, zeta = p["valve_wn"], p["valve_zeta"]
    return np.array([x2, acc, dpa, dpb, xvd, wn * wn * (cmd - xv) - 2 * zeta * wn * xvd])


def fd(f, z0, steps):
    cols = []
    for j, h in enumerate(steps):
        zp, zm = z0.copy(), z0.copy()
        zp[j] += h
        zm[j] -= h
        cols.append((f(zp) - f(zm)) / (2 * h))
    return np.array(cols).T


def _quiet_linearize(sc, loop, at):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", linear.LinearizationWarning)
        return linear.linearize(sc, loop, at=at)


@pytest.mark.parametrize("at", [0.0, 0.12, 0.3])
def test_lab_plant_matches_a_jacobian_of_its_equations(at):
    # 0: at rest (friction's stick left out: viscous b only); later: moving, the Stribeck slope in
    sc = lab(**{"sim.t_end": 0.4, "sim.t_skip": 0.0})
    g = _quiet_linearize(sc, "plant", at)
    assert g.state_labels == ["x1", "x2", "pa", "pb", "xv", "xvd"]
    assert g.input_labels == ["u"] and g.output_labels == ["y", "x3", "xv"]
    op = g.ehpy_at
    p = dict(sc.resolved["plant"])
    r = ehpy.simulate(sc.replace(**{"sim.t_end": max(at, 1e-5), "sim.save_every": 1}), force=True)
    i = int(np.argmin(np.abs(r.t - op.t)))
    # the spool's velocity is not a signal: the valve is linear in it, so any value gives the same A
    z0 = np.array([r["x1"][i], r["x2"][i], r["pa"][i], r["pb"][i], r["xv"][i], 0.0])
    moving = abs(z0[1]) >= 3 * p["v_eps"]
    assert moving == (at > 0)
    if not moving:
        p["fc"] = p["fs"] = 0.0
    scale = np.array([1e-2, 1e-2, p["ps"], p["ps"], p["kv"], p["kv"] * p["valve_wn"]])
    steps = 1e-6 * np.maximum(np.abs(z0), scale)
    a = fd(lambda z: lab_plant_rhs(p, z, op.u, op.d), z0, steps)
    hu = 1e-6
    b = (lab_plant_rhs(p, z0, op.u + hu, op.d) - lab_plant_rhs(p, z0, op.u - hu, op.d)) / (2 * hu)
    rel = np.abs(g.A - a) / (np.abs(a).max(axis=1, keepdims=True) + 1e-300)
    assert rel.max() < 1e-6
    assert np.allclose(g.B[:, 0], b, rtol=1e-6, atol=0)
    mine, theirs = np.sort_complex(np.linalg.eigvals(g.A)), np.sort_complex(np.linalg.eigvals(a))
    assert np.max(np.abs(mine - theirs) / np.abs(theirs)) < 1e-6
    # the law sees the load pressure pA − (aB/aA)·pB
    assert np.allclose(g.C[1], [0, 0, 1, -p["ab"] / p["aa"], 0, 0])
    note = " ".join(g.ehpy_notes)
    assert "valve_wn" not in note and "cylinder" not in note and "sim.delay" not in note
    assert ("Stribeck friction at rest" in note) == (not moving)
    assert "position_quant" in note


def _u_peak(r, t0, t1):
    """The frequency [Hz] of the largest peak of u's spectrum over [t0, t1) above 50 Hz, and the
    rms of u about its mean there."""
    t, u = r.t, r["u"]
    m = (t >= t0) & (t < t1)
    uu = u[m] - u[m].mean()
    dt = t[1] - t[0]
    f = np.fft.rfftfreq(len(uu), dt)
    spec = np.abs(np.fft.rfft(uu * np.hanning(len(uu))))
    spec[f < 50.0] = 0.0
    return float(f[np.argmax(spec)]), float(uu.std())


def _dominant(cl):
    """The oscillatory pole of largest |z| above 50 Hz: (|z|, its frequency [Hz])."""
    p = np.asarray(cl.poles())
    f = np.abs(np.angle(p)) / (2 * math.pi * cl.dt)
    p, f = p[f > 50.0], f[f > 50.0]
    k = int(np.argmax(np.abs(p)))
    return float(abs(p[k])), float(f[k])


def test_lab_servo_linear_model_predicts_the_runs_oscillation():
    # lab-servo's u rings at about 250 Hz with several volts while the piston extends (the cap
    # side fed) and stays quiet while it retracts; the sampled linear model with the valve, the
    # two chambers and the delay must say the same: a pole outside the unit circle at that
    # frequency while extending, inside while retracting
    sc = lab(**{"sim.save_every": 1})
    r = ehpy.simulate(sc, force=True)
    assert r.status == 0
    f_ext, rms_ext = _u_peak(r, 1.6, 2.0)   # x2 > 0
    _, rms_ret = _u_peak(r, 0.9, 1.1)       # x2 < 0
    assert rms_ext > 2.0 and rms_ret < 0.3
    assert 200.0 < f_ext < 300.0
    z_ext, fz_ext = _dominant(_quiet_linearize(sc, "closed", 1.8))
    z_ret, fz_ret = _dominant(_quiet_linearize(sc, "closed", 1.0))
    assert z_ext > 1.0 > z_ret
    # the run rings at a finite amplitude (u limited, friction, the valve's root): its frequency
    # sits within 15 % of the linear pole's
    assert abs(fz_ext - f_ext) < 0.15 * f_ext
    assert abs(fz_ret - f_ext) < 0.15 * f_ext
    # and so does ehpy linearize's verdict (before the lab effects were modelled: "stable")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # python-control's margin method remarks
        s = linear.summarize(sc, 1.8)
    assert not s.stable


@pytest.mark.parametrize("j", [1, 3])
@pytest.mark.parametrize("kw", [{"controller.kind": "pid"}, {"controller.velocity": "measured"},
                                {"controller.velocity": "measured", "controller.l3": 300.0}])
def test_delay_is_the_loop_gain_times_z_to_the_minus_j(j, kw):
    # measurements delayed by j periods: the loop broken at u is z^-j times the undelayed one,
    # closed here by python-control's own feedback
    sc = ehpy.Scenario.builtin("paper").replace(**{"sim.control_period": 2e-4, **kw})
    cl0 = linear.linearize(sc, "closed", at=0.3)
    op = cl0.ehpy_at
    l0 = linear.to_statespace(linear.loop_gain_matrices(sc, op.x3, op.xv, op.u, op), "L0")
    zj = control.tf([1.0], [1.0] + [0.0] * j, sc.resolved["sim"]["control_period"])
    want = np.asarray(control.feedback(l0 * zj, 1).poles())
    scj = sc.replace(**{"sim.delay": j})
    m = linear.closed_matrices(scj, op.x3, op.xv, op.u, op)
    mine = np.linalg.eigvals(m.a)
    # the past samples of what the law reads: PID the position only
    channels = ["y"] if kw.get("controller.kind") == "pid" else ["y", "x3", "x2"]
    assert m.states[:len(cl0.state_labels)] == cl0.state_labels
    assert m.states[len(cl0.state_labels):] == [f"{c}_d{k}" for k in range(1, j + 1) for c in channels]
    for z in want[np.abs(want) > 1e-3]:
        assert np.min(np.abs(mine - z)) < 1e-7 * max(1.0, abs(z))
    # linearize itself has the delay in the model: no note about it
    if kw.get("controller.kind") == "pid":
        with warnings.catch_warnings():
            warnings.simplefilter("error", linear.LinearizationWarning)
            clj = linear.linearize(scj, "closed", at=0.3)
        assert clj.state_labels == m.states and clj.ehpy_notes == []


@pytest.mark.parametrize("kw", [{}, {"controller.kind": "pid"}, {"controller.l3": 300.0},
                                {"plant.valve_tau": 2e-4}, {"sim.control_period": 1e-4}])
def test_differences_of_the_core_match_the_closed_form_on_the_paper_plant(kw):
    # the route a lab plant takes (the core's plant and law differentiated) against the
    # closed-form load-pressure model, on a plant both describe
    sc = ehpy.Scenario.builtin("paper").replace(**{"controller.velocity": "measured", **kw})
    op = linear.operating_point(sc, 0.3)
    plant, bd, _ = linear.plant_fd(sc, op)
    closed_form = linear.plant_matrices(sc, op.x3, op.xv, op.u)
    rel = np.abs(plant.a - closed_form.a) / np.abs(closed_form.a).max(axis=1, keepdims=True)
    assert rel.max() < 1e-6
    assert np.allclose(plant.b, closed_form.b, rtol=1e-6, atol=0)
    assert bd[1, 0] == pytest.approx(-1 / sc.resolved["plant"]["m"], rel=1e-6)
    lm = linear.law_model(sc, op.x3, op.xv, op.u)
    km, ko, kr, gm, go, gr = linear.law_fd(sc, op)
    for fd_, cf in ((km, lm.km), (ko, lm.ko), (kr, lm.kr), (gm, lm.gm), (go, lm.go), (gr, lm.gr)):
        assert np.allclose(fd_, cf, rtol=1e-5, atol=1e-6 * (np.abs(cf).max() if cf.size else 0.0))
