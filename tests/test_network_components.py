"""The components a lab adds (relief and check valves, accumulator, motor and inertia,
compensated pump, line) run by the network core, against SciPy solve_ivp references written
here from the equations of docs/networks.md."""

from __future__ import annotations

import math

import ehpy
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq, minimize_scalar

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


def _relief_acc_rhs(tau: float, q_hi: float = 4e-4, q_lo: float = 1e-4):
    def f(t, x):
        p = x[0]
        q = q_hi if t < 0.1 else q_lo
        static = _poppet(p, 12e6, 13e6, 2e-5)
        area = static if tau == 0 else x[1]
        vf, dvf = _accumulator(p, 5e-5, 6e6, 1.4)
        c = (2e-4 + vf) / BETA + dvf
        dp = (q - _orifice(0.62, area, p)) / c
        return [dp] if tau == 0 else [dp, (static - x[1]) / tau]
    return f


def _relief_steady(q: float) -> float:
    """The pressure at which the relief passes q (closed form: a root in its band)."""
    return brentq(lambda p: _orifice(0.62, _poppet(p, 12e6, 13e6, 2e-5), p) - q, 12e6, 13e6, xtol=1e-6)


@pytest.mark.parametrize("tau", [0.0, 3e-3])
def test_pump_relief_accumulator_against_scipy(tau):
    # starts above the precharge: the crossing (a jump of the node's compliance) is the next test's
    r = _run(RELIEF_ACC.replace("TAU", repr(tau)).replace("p0 = 2e6", "p0 = 7e6"))
    y = _ref(_relief_acc_rhs(tau), [7e6] if tau == 0 else [7e6, 0.0], r.t)
    _close(r["p_P"], y[0], 1e-6, "p_P")
    area = _poppet(y[0], 12e6, 13e6, 2e-5) if tau == 0 else y[1]
    _close(r["q_relief"], _orifice(0.62, area, y[0]), 1e-5, "q_relief")
    _close(r["vf_acc"], [_accumulator(p, 5e-5, 6e6, 1.4)[0] for p in y[0]], 1e-6, "vf_acc")
    # the relief held the pressure in its band while the pump delivered more than the load
    assert 12e6 < r.metrics["max_p_P"] < 13e6
    # steady: the relief passes the pump's flow at the closed form's pressure
    before = int(np.searchsorted(r.t, 0.099))  # the lagging poppet is still settling there (1e-6)
    assert r["p_P"][before] == pytest.approx(_relief_steady(4e-4), rel=1e-5)
    assert r["p_P"][-1] == pytest.approx(_relief_steady(1e-4), rel=1e-9)
    assert r["q_relief"][-1] == pytest.approx(1e-4, rel=1e-9)


def test_accumulator_polytropic_curve():
    r = _run(RELIEF_ACC.replace("TAU", "0.0").replace("p0 = 2e6", "p0 = 7e6"))
    pa, vf = r["p_P"] + P_REF, r["vf_acc"]
    # p·Vgas^n is the precharge's p_pre·v0^n along the whole run (absolute pressures)
    np.testing.assert_allclose(pa * (5e-5 - vf) ** 1.4, (6e6 + P_REF) * 5e-5**1.4, rtol=1e-12)
    assert vf.min() > 0


def test_accumulator_empty_below_precharge_and_the_crossing():
    # below the precharge the node is its own volume: p rises at q·βe/V exactly, vf = 0
    r = _run(RELIEF_ACC.replace("TAU", "0.0").replace("t_end = 0.3", "t_end = 0.08"))
    below = r["p_P"] + P_REF < 6e6 + P_REF
    assert below.sum() >= 2 and np.all(r["vf_acc"][below] == 0.0)
    np.testing.assert_allclose(r["p_P"][below], 2e6 + 4e-4 * BETA / 2e-4 * r.t[below], rtol=1e-12)
    # the crossing: the compliance jumps (here 48x), so fixed-step RK4 is first order across it,
    # its error about one step's rise at the fast rate (q·βe/V·dt), against a reference that steps down
    errs = []
    for dt, every in [(1e-5, 100), (5e-6, 200)]:
        text = RELIEF_ACC.replace("TAU", "0.0").replace("t_end = 0.3", "t_end = 0.08")
        r = _run(text.replace("dt = 2e-5", f"dt = {dt}").replace("save_every = 50", f"save_every = {every}"))
        y = _ref(_relief_acc_rhs(0.0), [2e6], r.t)
        err = float(np.max(np.abs(r["p_P"] - y[0])))
        assert err < 4e-4 * BETA / 2e-4 * dt, (dt, err)
        errs.append(err)
    assert 0.35 < errs[1] / errs[0] < 0.65, errs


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


BAD = [
    (RELIEF_ACC, "p_full = 13e6", "p_full = 11e6", "network.relief.p_full = 11000000.0: must be above p_crack"),
    (RELIEF_ACC, "p_crack = 12e6", "p_crack = -1", "network.relief.p_crack = -1: must be a number >= 0"),
    (RELIEF_ACC, "tau = TAU", "tau = -1e-3", "network.relief.tau = -0.001: must be a number >= 0"),
    (RELIEF_ACC, "n = 1.4", "n = 0.9", "network.acc.n = 0.9: must be a number >= 1"),
    (RELIEF_ACC, "p_pre = 6e6", "p_pre = 0", "network.acc.p_pre = 0: must be a number > 0"),
    (RELIEF_ACC, "v0 = 5e-5", "v0 = 0", "network.acc.v0 = 0: must be a number > 0"),
    (RELIEF_ACC, "volume = 2e-4\n", "", "node.P.volume = 0.0: an accumulator (acc) empties below its precharge"),
    (CHECK, "p_full = 1e6", "p_full = 3e5", "network.cv.p_full = 300000.0: must be above p_crack"),
    (CHECK, "g_leak = 1e-12", "g_leak = -1e-12", "network.cv.g_leak = -1e-12: must be a number >= 0"),
    (MOTOR, "d = 1.6e-6", "d = 0", "network.m.d = 0: must be a number > 0"),
    (MOTOR, "j = 0.002", "j = 0", "network.j.j = 0: must be a number > 0"),
    (MOTOR, "vs = 2.0", "vs = 0", "network.j.vs = 0: must be a number > 0"),
    (CPUMP_LINE, "p_band = 1e6", "p_band = 0", "network.pump.p_band = 0: must be a number > 0"),
    (CPUMP_LINE, "p_set = 15e6", "p_set = -1", "network.pump.p_set = -1: must be a number > 0"),
    (CPUMP_LINE, "segments = 3", "segments = 2.5", "network.hose.segments = 2.5: must be an integer"),
    (CPUMP_LINE, "segments = 3", "segments = 2000", "network.hose.segments = 2000: must be an integer from 1 to 1000"),
    (CPUMP_LINE, "l = 4e7", "l = 0", "network.hose.l = 0: must be a number > 0"),
]


@pytest.mark.parametrize(("text", "old", "new", "message"), BAD, ids=[b[3].split(" =")[0] for b in BAD])
def test_component_refusals_are_one_line(text, old, new, message):
    bad = text.replace("TAU", "0.0") if old != "tau = TAU" else text
    assert old in bad
    with pytest.raises(ehpy.ScenarioError) as e:
        ehpy.Scenario.loads('model = "network"\n' + bad.replace(old, new), "x.toml")
    assert str(e.value).startswith("x.toml: " + message), str(e.value)
    assert "\n" not in str(e.value)


# a 5 m line of 10 mm bore, fed at a from a fixed pressure, closed at b: quarter wave c/(4L)
LINE_L, LINE_A = 5.0, math.pi * 0.005**2
LINE = f"""
[sim]
t_end = 0.5
dt = 1e-5
save_every = 2
[node.S]
pressure = 1e6
[node.E]
p0 = 0.0
[network.hose]
type = "line"
ports = {{ a = "S", b = "E" }}
r = 0.0
l = {RHO * LINE_L / LINE_A!r}
volume = {LINE_A * LINE_L!r}
segments = NSEG
"""


def _lumped_line_frequency(n: int) -> float:
    """The lowest resonance [Hz] of n sections (l/n, inner volumes V/n, V/(2n) at the closed end)."""
    ll, c_all = RHO * LINE_L / LINE_A, LINE_A * LINE_L / BETA
    m = np.zeros((2 * n, 2 * n))  # states q_1..q_n, p_1..p_n (p_n the closed end; p_0 fixed)
    for k in range(n):
        if k > 0:
            m[k, n + k - 1] = n / ll
        m[k, n + k] = -n / ll
        ck = c_all / (2 * n) if k == n - 1 else c_all / n
        m[n + k, k] = 1 / ck
        if k < n - 1:
            m[n + k, k + 1] = -1 / ck
    return float(np.min(np.abs(np.linalg.eigvals(m).imag))) / (2 * math.pi)


def _frequency(t: np.ndarray, x: np.ndarray, guess: float) -> float:
    """The frequency of the peak of x's Hann-windowed spectrum near guess."""
    w = np.hanning(len(t)) * (x - x.mean())

    def neg(f: float) -> float:
        return -abs(np.sum(w * np.exp(-2j * math.pi * f * t)))

    s = minimize_scalar(neg, bounds=(0.8 * guess, 1.1 * guess), method="bounded", options={"xatol": 1e-7})
    return float(s.x)


@pytest.mark.filterwarnings("ignore:.*joined by only one connection")  # the closed end, on purpose
@pytest.mark.parametrize(("n", "lo", "hi"), [(1, -0.11, -0.09), (4, -0.01, 0.0), (16, -0.001, 0.0)])
def test_line_converges_to_the_quarter_wave(n, lo, hi):
    quarter = math.sqrt(BETA / RHO) / (4 * LINE_L)
    r = _run(LINE.replace("NSEG", str(n)))
    f = _frequency(r.t, r["p_E"], quarter)
    # the core's resonance is the lumped chain's (written here as a matrix), which approaches c/(4L)
    assert f == pytest.approx(_lumped_line_frequency(n), rel=1e-6)
    assert lo < f / quarter - 1 < hi, f / quarter - 1


MOTOR_FIXED = """
[sim]
t_end = 0.3
dt = 1e-5
save_every = 20
[node.S]
pressure = 10e6
[node.T]
pressure = 0.0
[network.m]
type = "motor"
ports = { A = "S", B = "T", shaft = "shaft" }
d = 1.6e-6
c_leak = 1e-13
[network.j]
type = "inertia"
ports = { shaft = "shaft" }
j = 0.002
b = 0.05
torque = -1.0
"""


def test_motor_inertia_first_order_speed_response():
    r = _run(MOTOR_FIXED)
    tau, w_ss = 0.002 / 0.05, (1.6e-6 * 10e6 - 1.0) / 0.05  # j/b and (d·Δp + torque)/b
    t = r.t
    np.testing.assert_allclose(r["omega_shaft"], w_ss * (1 - np.exp(-t / tau)), rtol=0, atol=1e-9 * w_ss)
    np.testing.assert_allclose(r["theta_shaft"], w_ss * (t - tau * (1 - np.exp(-t / tau))), rtol=0,
                               atol=1e-9 * w_ss * t[-1])
    np.testing.assert_allclose(r["q_m"], 1.6e-6 * r["omega_shaft"] + 1e-13 * 10e6, rtol=1e-12)


CPUMP_FIXED = """
[sim]
t_end = 0.1
dt = 1e-5
save_every = 10
[node.T]
pressure = 0.0
[node.P]
pressure = { t = [0.0, 0.1], value = [13e6, 16e6] }
[network.pump]
type = "compensated-pump"
ports = { in = "T", out = "P" }
d_max = 2e-6
speed = 150.0
p_set = 15e6
p_band = 1e6
c_leak = 1e-13
"""


def test_compensated_pump_flow_falls_over_its_band():
    r = _run(CPUMP_FIXED)
    p = 13e6 + 3e6 * r.t / 0.1
    d = 2e-6 * np.clip((15e6 - p) / 1e6, 0.0, 1.0)
    np.testing.assert_allclose(r["d_pump"], d, rtol=0, atol=1e-12 * 2e-6)
    np.testing.assert_allclose(r["q_pump"], d * 150.0 - 1e-13 * p, rtol=0, atol=1e-10 * 3e-4)
    # full flow below p_set − p_band, only the leakage's backflow above p_set
    assert r["q_pump"][p < 13.9e6].min() > 2.9e-4 and np.all(r["q_pump"][p > 15e6] < 0)
