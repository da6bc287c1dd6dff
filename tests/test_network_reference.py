"""The SciPy network reference (tests/reference_network.py) checked on its own against closed forms
and against the servo core's two-chamber plant, so that the core is held to a reference that is
itself right."""

from __future__ import annotations

import math

import ehpy
import numpy as np
from reference_network import Reference


def _resolved(text: str) -> dict:
    return ehpy.Scenario.loads('model = "network"\n' + text).resolved


def test_reference_flow_source_laminar_closed_form():
    r = _resolved("""
[sim]
t_end = 0.01
dt = 1e-5
[node.T]
pressure = 0.0
[node.P]
volume = 1e-4
[network.src]
type = "flow-source"
ports = { a = "T", b = "P" }
q = 1e-4
[network.leak]
type = "laminar"
ports = { a = "P", b = "T" }
g = 1e-11
""")
    t, s = Reference(r).run()
    want = 1e-4 / 1e-11 * (1 - np.exp(-1e-11 * 1.8e9 * t / 1e-4))
    assert np.max(np.abs(s["p_P"] - want)) < 1e-9 * want.max()


def test_reference_algebraic_node_closed_form():
    r = _resolved("""
[sim]
t_end = 0.0001
dt = 1e-5
[node.S]
pressure = 1e7
[node.T]
pressure = 0.0
[node.N]
[network.o]
type = "orifice"
ports = { a = "S", b = "N" }
cd = 0.61
area = 1e-6
[network.line]
type = "laminar"
ports = { a = "N", b = "T" }
g = 1e-12
""")
    _, s = Reference(r).run()
    kq, g, ps = 0.61e-6 * math.sqrt(2 / 840.0), 1e-12, 1e7
    root = (-kq + math.sqrt(kq * kq + 4 * g * g * ps)) / (2 * g)
    assert np.max(np.abs(s["p_N"] - (ps - root * root))) < 1e-12 * ps


def test_reference_valve_cylinder_equals_the_servo_two_chamber_plant():
    """The paper's servo with the two-chamber plant, open loop with a sine input table, run by the
    servo core, equals the reference's valve + cylinder + mass network."""
    t_end, dt = 0.04, 2e-6
    tt = np.linspace(0.0, t_end, 401)
    u = 0.8 * np.sin(2 * np.pi * 25.0 * tt)
    servo = ehpy.Scenario.builtin("paper").replace(**{
        "plant.cylinder": "two-chamber", "controller.kind": "none", "sim.t_end": t_end, "sim.dt": dt,
        "sim.save_every": 50, "sim.t_skip": 0.0, "disturbance.offset": 0.0, "disturbance.amplitude": 0.0,
        "controller.u": {"t": tt.tolist(), "u": u.tolist()}, "plant.pa0": 6e6, "plant.pb0": 6e6})
    r = ehpy.simulate(servo)
    net = _resolved(f"""
[sim]
t_end = {t_end}
dt = {dt}
save_every = 50
[node.S]
pressure = 12e6
[node.T]
pressure = 0.0
[node.A]
p0 = 6e6
[node.B]
p0 = 6e6
[network.V]
type = "servo-valve"
ports = {{ P = "S", T = "T", A = "A", B = "B" }}
command = {{ t = {tt.tolist()}, u = {u.tolist()} }}
[network.C]
type = "cylinder"
ports = {{ A = "A", B = "B", rod = "rod" }}
[network.M]
type = "mass"
ports = {{ body = "rod" }}
""")
    t, s = Reference(net).run()
    assert np.allclose(t, r.t)
    for ours, theirs in (("x_rod", "x1"), ("v_rod", "x2"), ("p_A", "pa"), ("p_B", "pb")):
        scale = np.max(np.abs(r[theirs]))
        # measured: 1.6e-11 (v), 8e-13 (x, pA, pB)
        assert np.max(np.abs(s[ours] - r[theirs])) < 1e-9 * scale, ours
