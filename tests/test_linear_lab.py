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
