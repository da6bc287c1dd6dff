"""The components a lab adds (relief and check valves, accumulator, motor and inertia,
compensated pump, line) run by the network core, against SciPy solve_ivp references written
here from the equations of docs/networks.md."""

from __future__ import annotations

import math

import ehpy
import numpy as np
import pytest
from scipy.integrate import solve_ivp

RHO, BETA, P_REF = 850.0, 1.6e9, 1e5
FLUID = f"[fluid]\nrho = {RHO}\nbeta_e = {BETA}\np_ref = {P_REF}\n"


def _run(text: str) -> ehpy.Result:
    if "p_max" not in text:  # the flag's default range is from p0 and the fixed pressures
        text = text.replace("[sim]\n", "[sim]\np_min = -1e8\np_max = 1e8\n")
    r = ehpy.simulate(ehpy.Scenario.loads('model = "network"\n' + FLUID + text, "components.toml"))
    assert r.status == 0, r.status_text
    return r


def _ref(f, x0, t: np.ndarray) -> np.ndarray:
    s = solve_ivp(f, (0.0, t[-1]), x0, t_eval=t, method="LSODA", rtol=1e-11, atol=1e-14, max_step=1e-4)
    assert s.success, s.message
    return s.y


def _close(got, want, tol: float, name: str) -> None:
    scale = float(np.max(np.abs(want)))
    err = float(np.max(np.abs(np.asarray(got) - want))) / scale
    assert err <= tol, f"{name}: error {err:.3g} of scale {scale:.3g}"


def _orifice(cd: float, area, dp):
    return cd * area * math.sqrt(2 / RHO) * np.sign(dp) * np.sqrt(np.abs(dp))


def _poppet(dp, p_crack: float, p_full: float, area_max: float):
    return area_max * np.clip((dp - p_crack) / (p_full - p_crack), 0.0, 1.0)


def _accumulator(p, v0: float, p_pre: float, n: float):
    """(fluid volume, its d/dp) of the polytropic gas, empty below the precharge."""
    pa, pre = p + P_REF, p_pre + P_REF
    if pa <= pre:
        return 0.0, 0.0
    gas = v0 * (pre / pa) ** (1 / n)
    return v0 - gas, gas / (n * pa)


RELIEF_ACC = """
[sim]
t_end = 0.3
dt = 2e-5
save_every = 50
[node.T]
pressure = 0.0
[node.P]
volume = 2e-4
p0 = 2e6
[network.pump]
type = "flow-source"
ports = { a = "T", b = "P" }
q = { t = [0.0, 0.1, 0.1, 0.3], q = [4e-4, 4e-4, 1e-4, 1e-4] }
[network.relief]
type = "relief-valve"
ports = { a = "P", b = "T" }
p_crack = 12e6
p_full = 13e6
area_max = 2e-5
cd = 0.62
tau = TAU
[network.acc]
type = "accumulator"
ports = { p = "P" }
v0 = 5e-5
p_pre = 6e6
n = 1.4
"""


@pytest.mark.parametrize("tau", [0.0, 3e-3])
def test_pump_relief_accumulator_against_scipy(tau):
    r = _run(RELIEF_ACC.replace("TAU", repr(tau)))
    vn, q_hi, q_lo = 2e-4, 4e-4, 1e-4

    def f(t, x):
        p = x[0]
        q = q_hi if t < 0.1 else q_lo
        static = _poppet(p, 12e6, 13e6, 2e-5)
        area = static if tau == 0 else x[1]
        vf, dvf = _accumulator(p, 5e-5, 6e6, 1.4)
        c = (vn + vf) / BETA + dvf
        dp = (q - _orifice(0.62, area, p)) / c
        return [dp] if tau == 0 else [dp, (static - x[1]) / tau]

    y = _ref(f, [2e6] if tau == 0 else [2e6, 0.0], r.t)
    _close(r["p_P"], y[0], 1e-6, "p_P")
    area = _poppet(y[0], 12e6, 13e6, 2e-5) if tau == 0 else y[1]
    _close(r["q_relief"], _orifice(0.62, area, y[0]), 1e-5, "q_relief")
    _close(r["vf_acc"], [_accumulator(p, 5e-5, 6e6, 1.4)[0] for p in y[0]], 1e-6, "vf_acc")
    # the relief held the pressure in its band while the pump delivered more than the load
    assert 12e6 < r.metrics["max_p_P"] < 13e6


CHECK = """
[sim]
t_end = 0.05
dt = 1e-5
save_every = 20
p_min = -1e8
p_max = 1e8
[node.S]
pressure = 5e6
[node.T]
pressure = 0.0
[node.P]
volume = 1e-5
p0 = 4.5e6
[network.cv]
type = "check-valve"
ports = { a = "S", b = "P" }
p_crack = 3e5
p_full = 1e6
area_max = 1e-6
cd = 0.6
g_leak = 1e-12
[network.load]
type = "flow-source"
ports = { a = "P", b = "T" }
q = { sine = { amplitude = 2e-5, frequency = 40.0, offset = 5e-6 } }
[network.leak]
type = "laminar"
ports = { a = "P", b = "T" }
g = 1e-12
"""


def test_check_valve_against_scipy():
    r = _run(CHECK)

    def q_cv(dp):
        return _orifice(0.6, _poppet(dp, 3e5, 1e6, 1e-6), dp) + 1e-12 * dp

    def f(t, x):
        p = x[0]
        q = 5e-6 + 2e-5 * math.sin(2 * math.pi * 40 * t)
        return [(q_cv(5e6 - p) - q - 1e-12 * p) * BETA / 1e-5]

    y = _ref(f, [4.5e6], r.t)
    _close(r["p_P"], y[0], 1e-6, "p_P")
    _close(r["q_cv"], q_cv(5e6 - y[0]), 1e-5, "q_cv")
    # it opens S -> P only: when the load pushes back, P rises above S and only the leakage returns
    assert r["p_P"].max() > 5e6 + 1e6
    back = r["p_P"] > 5e6
    assert np.all(r["q_cv"][back] == pytest.approx(1e-12 * (5e6 - r["p_P"][back]), rel=1e-12))


MOTOR = """
[sim]
t_end = 0.5
dt = 1e-5
save_every = 50
[node.S]
pressure = 10e6
[node.T]
pressure = 0.0
[node.A]
volume = 1e-4
[node.B]
volume = 1e-4
[network.in]
type = "orifice"
ports = { a = "S", b = "A" }
cd = 0.6
area = 2e-6
[network.out]
type = "orifice"
ports = { a = "B", b = "T" }
cd = 0.6
area = 2e-6
[network.m]
type = "motor"
ports = { A = "A", B = "B", shaft = "shaft" }
d = 1.6e-6
c_leak = 1e-13
[network.j]
type = "inertia"
ports = { shaft = "shaft" }
j = 0.002
b = 0.002
fc = 0.2
fs = 0.4
vs = 2.0
v_eps = 0.05
torque = -1.0
"""


def test_motor_inertia_between_orifices_against_scipy():
    r = _run(MOTOR)
    d, c, j, b = 1.6e-6, 1e-13, 0.002, 0.002

    def f(t, x):
        pa, pb, _th, w = x
        qin = _orifice(0.6, 2e-6, 10e6 - pa)
        qout = _orifice(0.6, 2e-6, pb)
        qm = d * w + c * (pa - pb)
        fr = (0.2 + 0.2 * math.exp(-((w / 2.0) ** 2))) * math.tanh(w / 0.05)
        return [(qin - qm) * BETA / 1e-4, (qm - qout) * BETA / 1e-4, w,
                (d * (pa - pb) - 1.0 - b * w - fr) / j]

    y = _ref(f, [0.0, 0.0, 0.0, 0.0], r.t)
    for k, name in enumerate(["p_A", "p_B", "theta_shaft", "omega_shaft"]):
        _close(r[name], y[k], 1e-6, name)
    _close(r["q_m"], d * y[3] + c * (y[0] - y[1]), 1e-6, "q_m")


CPUMP_LINE = """
[sim]
t_end = 0.4
dt = 1e-5
save_every = 50
[node.T]
pressure = 0.0
[node.P]
volume = 5e-5
p0 = 1e6
[node.E]
volume = 2e-5
p0 = 1e6
[network.pump]
type = "compensated-pump"
ports = { in = "T", out = "P" }
d_max = 2e-6
speed = 150.0
p_set = 15e6
p_band = 1e6
c_leak = 1e-13
tau = 4e-3
[network.hose]
type = "line"
ports = { a = "P", b = "E" }
r = 2e9
l = 4e7
volume = 2e-4
segments = 3
[network.load]
type = "laminar"
ports = { a = "E", b = "T" }
g = 1e-11
"""


def test_compensated_pump_and_line_against_scipy():
    r = _run(CPUMP_LINE)
    n, vl, rl, ll = 3, 2e-4, 2e9, 4e7
    vp, ve = 5e-5 + vl / (2 * n), 2e-5 + vl / (2 * n)

    def f(t, x):
        pp, pe, dd = x[0], x[1], x[2]
        q = x[3:3 + n]
        pin = x[3 + n:]
        target = 2e-6 * min(max((15e6 - pp) / 1e6, 0.0), 1.0)
        qp = dd * 150.0 - 1e-13 * pp
        ps = [pp, *pin, pe]
        dq = [(ps[k] - ps[k + 1] - rl / n * q[k]) * n / ll for k in range(n)]
        dpin = [(q[k] - q[k + 1]) * BETA * n / vl for k in range(n - 1)]
        return [(qp - q[0]) * BETA / vp, (q[-1] - 1e-11 * pe) * BETA / ve, (target - dd) / 4e-3, *dq, *dpin]

    x0 = [1e6, 1e6, 2e-6, 0.0, 0.0, 0.0, 1e6, 1e6]
    y = _ref(f, x0, r.t)
    _close(r["p_P"], y[0], 1e-6, "p_P")
    _close(r["p_E"], y[1], 1e-6, "p_E")
    _close(r["d_pump"], y[2], 1e-6, "d_pump")
    _close(r["q_hose"], y[3], 1e-6, "q_hose")
    # it settles in its band: p_E = p_set − band·q_load/(d_max·speed), with q_load through the line
    pe = r["p_E"][-1]
    q_load = 1e-11 * pe + 1e-13 * r["p_P"][-1]
    assert r["p_P"][-1] == pytest.approx(15e6 - 1e6 * q_load / (2e-6 * 150.0), rel=1e-5)


def test_component_refusals_are_one_line():
    with pytest.raises(ehpy.ScenarioError, match=r"network\.relief\.p_full"):
        ehpy.Scenario.loads('model = "network"\n' + RELIEF_ACC.replace("TAU", "0.0").replace(
            "p_full = 13e6", "p_full = 11e6"), "x.toml")
    with pytest.raises(ehpy.ScenarioError, match=r"segments"):
        ehpy.Scenario.loads('model = "network"\n' + CPUMP_LINE.replace("segments = 3", "segments = 2.5"),
                            "x.toml")
    with pytest.raises(ehpy.ScenarioError, match=r"node\.P\.volume"):
        ehpy.Scenario.loads('model = "network"\n' + RELIEF_ACC.replace("TAU", "0.0").replace(
            "volume = 2e-4\n", ""), "x.toml")
