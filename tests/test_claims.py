"""Claims of the documentation that no other test held (issue 17, item 6), each checked against
an independent computation: signal timing of a child process, the saved arrays themselves, closed
forms, a constrained optimiser, and a SciPy solve_ivp reference written here from the equations.
"""

from __future__ import annotations

import ast
import math
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import ehpy
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import minimize

PKG = Path(ehpy.__file__).resolve().parent


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(PKG.parent), env.get("PYTHONPATH", "")])
    return env


def _ehpy_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ehpy", *args], check=False, capture_output=True, text=True,
                          timeout=timeout, env=_env())


def paper(**changes):
    return ehpy.Scenario.builtin("paper").replace(**changes)


# ---------------------------------------------------------------------------------------------
# Ctrl-C stops a long simulate / simulate_batch within a second

def _interrupt_after_start(code: str, wait: float = 1.5, budget: float = 1.0) -> tuple[int, float, str]:
    """Runs `code` in a child that prints "go" right before the long call and "stopped T" (its
    time.monotonic(), one clock for both processes on Linux) once the call has returned;
    SIGINT `wait` s after "go".

    Returns (exit code, seconds from the signal to the call's return, stderr). What follows the
    return, the interpreter's own shutdown, scales with the machine and is only held to a loose
    bound against a hang."""
    p = subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=_env())
    try:
        line = p.stdout.readline()
        assert line.strip() == "go", (line, p.stderr.read() if p.poll() is not None else "")
        time.sleep(wait)
        assert p.poll() is None, "the run ended before the signal: make it longer"
        t0 = time.monotonic()
        p.send_signal(signal.SIGINT)
        p.wait(timeout=budget + 20)
        out = p.stdout.read().split()
        assert len(out) == 2 and out[0] == "stopped", out
        return p.returncode, float(out[1]) - t0, p.stderr.read()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


_CHILD_PRELUDE = """
import sys
import time
import numpy as np
import ehpy
"""


def test_ctrl_c_stops_long_simulate_within_a_second():
    code = _CHILD_PRELUDE + """
sc = ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 30000.0, "sim.save_every": 10000000})
print("go", flush=True)
try:
    ehpy.simulate(sc)
except KeyboardInterrupt:
    print("stopped", time.monotonic(), flush=True)
    sys.exit(130)
sys.exit(0)
"""
    rc, elapsed, err = _interrupt_after_start(code)
    assert rc == 130, err
    assert elapsed < 1.0, f"{elapsed:.2f} s from SIGINT to the call's return"


def test_ctrl_c_stops_long_simulate_batch_within_a_second():
    code = _CHILD_PRELUDE + """
# far longer than the wait on any machine (about 100 s at 8 ns a run-step): the signal ends it
sc = ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 5000.0, "sim.save_every": 10000000})
m = np.linspace(9.0, 11.0, 64)
print("go", flush=True)
try:
    ehpy.simulate_batch(sc, {"plant.m": m}, threads=2)
except KeyboardInterrupt:
    print("stopped", time.monotonic(), flush=True)
    sys.exit(130)
sys.exit(0)
"""
    rc, elapsed, err = _interrupt_after_start(code)
    assert rc == 130, err
    assert elapsed < 1.0, f"{elapsed:.2f} s from SIGINT to the call's return"


def test_ctrl_c_stops_cli_simulate_with_exit_130():
    code = """
import sys
import time
from ehpy.cli import main
print("go", flush=True)
rc = main(["simulate", "paper", "--set", "sim.t_end=30000", "--set", "sim.save_every=10000000"])
print("stopped", time.monotonic(), flush=True)
sys.exit(rc)
"""
    rc, elapsed, err = _interrupt_after_start(code)
    assert rc == 130, err
    assert elapsed < 1.0, f"{elapsed:.2f} s from SIGINT to the call's return"
    assert "Traceback" not in err


# ---------------------------------------------------------------------------------------------
# ZOH: with control_period > 0, u is held over each period

@pytest.mark.parametrize("kind,period_steps", [("backstepping-dob", 10), ("pid", 3), ("backstepping", 7)])
def test_zoh_holds_u_over_each_control_period(kind, period_steps):
    dt = 1e-5
    sc = paper(**{"sim.t_end": 0.05, "sim.save_every": 1, "sim.control_period": period_steps * dt,
                  "controller.kind": kind, "sim.t_skip": 0.0, "sim.force": True})
    r = ehpy.simulate(sc)
    assert r.status == 0
    u = r["u"]
    i = np.round(r.t / dt).astype(int)
    assert np.array_equal(i, np.arange(len(u)))  # every step saved
    changed = np.nonzero(u[1:] != u[:-1])[0] + 1  # indices where a new value appears
    assert len(changed) > 0.8 * (len(u) // period_steps), "u barely changes: the test would be vacuous"
    off_grid = changed[changed % period_steps != 0]
    assert off_grid.size == 0, f"u changes between updates at steps {off_grid[:10]}"


# ---------------------------------------------------------------------------------------------
# Stability tooling: gamma and the ultimate bound of the paper's theorem

def _gamma(m, l0, k2):
    # the same gamma simplified by hand: l0 − 1/(4 m² k2)
    return l0 - 1.0 / (4.0 * m * m * k2)


def _v3_sup_numeric(k1, k2, k3, g, m, ddmax, theta):
    """max ½(z1² + z2² + d² + z3²) subject to θ·Ṽ30 ≤ ḋmax²/(4γ), by SLSQP from many starts."""
    c = ddmax ** 2 / (4 * g * theta)
    a = ddmax / (2 * g)

    def v30(x):
        z1, z2, d, z3 = x
        return k1 * z1 ** 2 + k2 * (z2 + d / (2 * m * k2)) ** 2 + g * (abs(d) - a) ** 2 + k3 * z3 ** 2

    rng = np.random.default_rng(1)
    best = 0.0
    scale = np.sqrt(c / np.array([k1, k2, g, k3]))
    for _ in range(60):
        x0 = rng.normal(size=4) * scale
        x0[2] = abs(x0[2]) + a
        res = minimize(lambda x: -0.5 * float(np.dot(x, x)), x0, method="SLSQP",
                       constraints=[{"type": "ineq", "fun": lambda x: c - v30(x)}],
                       options={"ftol": 1e-14, "maxiter": 500})
        if res.success and v30(res.x) <= c * (1 + 1e-9):
            best = max(best, -res.fun)
    return best


def test_stability_gamma_and_bound_against_closed_form():
    from ehpy.stability import check
    sc = ehpy.Scenario.builtin("paper")
    rep = check(sc.resolved, theta=0.5)
    m, k1, k2, k3, l0 = 10.0, 350.0, 1700.0, 130.0, 1490.0
    g = (4 * m ** 2 * l0 * k2 - 1) / (4 * m ** 2 * k2)
    assert math.isclose(g, _gamma(m, l0, k2), rel_tol=1e-14)
    ddmax = 2 * math.pi * 1.0 * 100.0  # |d'| of 200 + 100 sin(2π·1·t)
    assert rep.holds
    assert math.isclose(rep.gamma, g, rel_tol=1e-12)
    assert math.isclose(rep.ddmax, ddmax, rel_tol=1e-12)
    assert math.isclose(rep.v30_level, ddmax ** 2 / (4 * g * 0.5), rel_tol=1e-12)
    sup = _v3_sup_numeric(k1, k2, k3, g, m, ddmax, 0.5)
    assert math.isclose(rep.v3_bound, sup, rel_tol=2e-3), (rep.v3_bound, sup)


@pytest.mark.parametrize("m,k2,l0,theta,ddmax", [(10.0, 1700.0, 1490.0, 0.3, 50.0), (2.0, 10.0, 5.0, 0.8, 300.0),
                                                  (30.0, 500.0, 0.5, 0.5, 1000.0)])
def test_stability_bound_other_gains(m, k2, l0, theta, ddmax):
    from ehpy.stability import check
    sc = paper(**{"plant+model.m": m, "controller.k2": k2, "controller.l0": l0})
    rep = check(sc.resolved, ddmax=ddmax, theta=theta)
    g = (4 * m ** 2 * l0 * k2 - 1) / (4 * m ** 2 * k2)
    assert math.isclose(rep.gamma, g, rel_tol=1e-12)
    assert math.isclose(rep.v30_level, ddmax ** 2 / (4 * g * theta), rel_tol=1e-12)
    sup = _v3_sup_numeric(350.0, k2, 130.0, g, m, ddmax, theta)
    assert math.isclose(rep.v3_bound, sup, rel_tol=2e-3), (rep.v3_bound, sup)


def test_stability_condition_fails_when_gamma_not_positive():
    from ehpy.stability import check
    # 1/l0 ≥ 4 m² k2  <=>  gamma ≤ 0
    m, k2 = 0.1, 1.0
    l0 = 0.9 / (4 * m * m * k2)  # 4 m² l0 k2 = 0.9 < 1
    sc = paper(**{"plant+model.m": m, "controller.k2": k2, "controller.l0": l0})
    rep = check(sc.resolved)
    assert (4 * m ** 2 * l0 * k2 - 1) < 0
    assert not rep.holds and rep.gamma < 0


def test_stability_cli_prints_the_closed_form_values():
    r = _ehpy_cli("stability", "paper", "--theta", "0.5")
    assert r.returncode == 0, r.stderr
    m, k2, l0 = 10.0, 1700.0, 1490.0
    g = (4 * m ** 2 * l0 * k2 - 1) / (4 * m ** 2 * k2)
    ddmax = 2 * math.pi * 100.0
    got_g = float(re.search(r"gamma = ([0-9.eE+-]+)", r.stdout).group(1))
    got_level = float(re.search(r"V30~ <= ([0-9.eE+-]+)", r.stdout).group(1))
    assert math.isclose(got_g, g, rel_tol=1e-5)
    assert math.isclose(got_level, ddmax ** 2 / (4 * g * 0.5), rel_tol=1e-5)


# ---------------------------------------------------------------------------------------------
# Levant differentiator: accuracy orders

def _slope(x, y):
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def _vhat_err(order: int, **changes) -> float:
    sc = paper(**{"sim.t_end": 1.0, "sim.save_every": 1, "controller.kind": "none",
                  "controller.levant_order": order, "sim.force": True, **changes})
    r = ehpy.simulate(sc)
    assert r.status == 0
    keep = r.t >= 0.5
    return float(np.max(np.abs(r["v_hat"] - r["x2"])[keep]))


@pytest.mark.parametrize("order", [1, 2])
def test_levant_sampled_accuracy_order_in_the_period(order):
    # Levant's discrete differentiator of order n with sampling step τ: |v̂ − ẏ| = O(L·τ^n)
    # (no noise); open loop (kind = "none") so the motion does not depend on v̂
    periods = np.array([1e-4, 2e-4, 4e-4, 8e-4])
    errs = np.array([_vhat_err(order, **{"sim.control_period": float(p)}) for p in periods])
    assert abs(_slope(periods, errs) - order) < 0.15, (order, errs)


def test_levant_noise_sensitivity_orders():
    # with bounded noise ε, the theory's worst-case velocity error is O(ε^(1/2)) for order 1 and
    # O(ε^(2/3)) for order 2. Independent uniform noise per step is not the worst case (the
    # differentiator averages it), so the observed exponents are upper-bounded by the theory's,
    # the second order's is the larger, and it is the more accurate at every level.
    eps = np.array([1e-8, 1e-7, 1e-6, 1e-5])
    e1 = np.array([_vhat_err(1, **{"noise.position_bound": float(x)}) for x in eps])
    e2 = np.array([_vhat_err(2, **{"noise.position_bound": float(x)}) for x in eps])
    s1, s2 = _slope(eps, e1), _slope(eps, e2)
    assert 0.2 < s1 < 0.5 + 0.05, s1
    assert 0.35 < s2 < 2 / 3 + 0.05, s2
    assert s2 > s1 + 0.05
    assert np.all(e2 < e1)


# ---------------------------------------------------------------------------------------------
# Pump-fed supply against solve_ivp written from the equations (servo §1 + pump state §6)

def _pump_fed_reference(t_eval):
    m, k, b, ap, be, vt, ctl = 10.0, 50.0, 1000.0, 4.812e-4, 1.8e9, 6.2e-5, 2.48815e-14
    w, rho, cd, kv = 5.2e-3, 840.0, 0.6, 1.33e-5
    c2, vs, beta = 8.333333333333333e-11, 1e-3, 1.8e9

    def ssqrt(a):
        return math.copysign(math.sqrt(abs(a)), a)

    def rhs(t, s, q):
        x1, x2, x3, p1 = s
        xv = kv * min(t / 0.05, 1.0)
        sg = 1.0 if xv >= 0 else -1.0
        ql = cd * w * xv * ssqrt((p1 - sg * x3) / rho)
        qs = cd * w * abs(xv) * math.sqrt(max(p1 - sg * x3, 0.0) / rho)
        d = 200.0 + 100.0 * math.sin(2 * math.pi * t)
        return [x2, (ap * x3 - k * x1 - b * x2 - d) / m, 4 * be / vt * (-ap * x2 - ctl * x3 + ql),
                beta / vs * (q - c2 * p1 - qs)]

    s = np.array([0.0, 0.0, 0.0, 1e-3 / c2])  # p1(0): the no-draw steady state Q/C2
    out = np.empty((4, len(t_eval)))
    # pieces without a discontinuity: the u ramp's kink, and the flow interruption [1.0, 1.01)
    for a, bnd, q in ((0.0, 0.05, 1e-3), (0.05, 1.0, 1e-3), (1.0, 1.01, 0.0), (1.01, t_eval[-1], 1e-3)):
        sol = solve_ivp(rhs, (a, bnd), s, args=(q,), method="DOP853", rtol=1e-11,
                        atol=[1e-14, 1e-12, 1e-3, 1e-3], dense_output=True)
        assert sol.success
        sel = (t_eval >= a) & (t_eval <= bnd)
        out[:, sel] = sol.sol(t_eval[sel])
        s = sol.y[:, -1]
    x1, _x2, x3, p1 = out
    xv = kv * np.minimum(t_eval / 0.05, 1.0)
    qs = cd * w * np.abs(xv) * np.sqrt(np.maximum(p1 - np.where(xv >= 0, 1, -1) * x3, 0.0) / rho)
    return x1, x3, p1, qs


def test_pump_fed_supply_against_solve_ivp():
    sc = ehpy.Scenario.builtin("pump-fed").replace(**{
        "sim.t_end": 1.1, "sim.save_every": 100, "controller.kind": "none",
        "controller.u": {"t": [0.0, 0.05], "u": [0.0, 1.0]}})
    r = ehpy.simulate(sc)
    assert r.status == 0
    x1, x3, p1, qs = _pump_fed_reference(r.t)
    assert np.max(np.abs(r["ps"] - p1)) < 1e-6 * 12e6
    assert np.max(np.abs(r["qs"] - qs)) < 1e-6 * np.max(qs)
    assert np.max(np.abs(r["x3"] - x3)) < 1e-6 * 12e6
    assert np.max(np.abs(r["x1"] - x1)) < 1e-6 * np.max(np.abs(x1))
    # the interruption is felt: p1 falls by over half during the 10 ms without flow
    assert p1[np.searchsorted(r.t, 1.0099)] < 0.6 * p1[np.searchsorted(r.t, 0.99)]


# ---------------------------------------------------------------------------------------------
# Servo status 2: |x3| left the physical range

def test_servo_status_2_when_the_load_pressure_exceeds_supply():
    # open loop, valve closed, a 20 kN load on a 5.8 kN stall force: the trapped oil is
    # compressed until Ap·x3 balances d, i.e. x3 → 2e4/Ap ≈ 4.2e7 Pa > Ps = 1.2e7 Pa
    sc = paper(**{"sim.t_end": 0.2, "sim.save_every": 1, "sim.t_skip": 0.0, "controller.kind": "none",
                  "disturbance.offset": 2e4, "disturbance.amplitude": 0.0})
    r = ehpy.simulate(sc)
    assert np.max(np.abs(r["x3"])) > 12e6  # from the trajectory, not from the status logic
    assert r.status == 2
    assert math.isclose(r.metrics["t_stop"], 0.2, rel_tol=1e-12)  # a flag: the run went on
    assert r.metrics["max_abs_x3_over_ps"] > 1.0
    # the same load within the stall force stays in range: status 0
    ok = ehpy.simulate(sc.replace(**{"disturbance.offset": 2e3}))
    assert ok.status == 0 and np.max(np.abs(ok["x3"])) < 12e6


def test_batch_reports_status_2_per_run():
    sc = paper(**{"sim.t_end": 0.2, "controller.kind": "none", "sim.t_skip": 0.0, "disturbance.amplitude": 0.0})
    b = ehpy.simulate_batch(sc, {"disturbance.offset": np.array([2e3, 2e4, 0.0, -3e4])})
    assert list(b.status) == [0, 2, 0, 2]


# ---------------------------------------------------------------------------------------------
# Metrics against a direct computation from the saved trajectory

@pytest.mark.parametrize("changes", [
    {},
    {"sim.control_period": 1e-4},
    {"noise.position_std": 1e-6, "controller.kind": "pid"},
    {"sim.t_skip": 0.123456},
])
def test_metrics_against_saved_trajectory(changes):
    dt = 1e-5
    sc = paper(**{"sim.t_end": 0.7, "sim.save_every": 1, "sim.force": True, **changes})
    r = ehpy.simulate(sc)
    assert r.status == 0
    t_skip = sc.get("sim.t_skip")
    i = np.round(r.t / dt)
    keep = i >= math.ceil(t_skip / dt - 1e-9)
    e = (r["x1"] - r["yd"])[keep]
    u = r["u"][keep]
    n = keep.sum()
    want = {
        "iae": np.sum(np.abs(e)) * dt,
        "ise": np.sum(e * e) * dt,
        "tv_u": np.sum(np.abs(np.diff(u))),
        "max_abs_u": np.max(np.abs(u)),
        "rmse_e": math.sqrt(np.sum(e * e) / n),
        "max_abs_e": np.max(np.abs(e)),
        "mean_abs_e": np.mean(np.abs(e)),
        "rms_u": math.sqrt(np.mean(u * u)),
        "max_abs_x3_over_ps": np.max(np.abs(r["x3"][keep])) / 12e6,
        "rms_vhat_err": math.sqrt(np.mean((r["v_hat"] - r["x2"])[keep] ** 2)),
        "rms_dhat_err": math.sqrt(np.mean((r["d_hat"] - r["d"])[keep] ** 2)),
    }
    if sc.get("controller.kind") != "backstepping-dob":
        want["rms_dhat_err"] = math.nan  # no observer, so nothing estimated: the metric is empty
    for k, v in want.items():
        if math.isnan(v):
            assert math.isnan(r.metrics[k]), (k, r.metrics[k])
            continue
        assert math.isclose(r.metrics[k], v, rel_tol=1e-9, abs_tol=1e-300), (k, r.metrics[k], v)


def test_batch_metrics_against_saved_trajectories():
    dt = 1e-5
    sc = paper(**{"sim.t_end": 0.6, "sim.save_every": 1})
    b = ehpy.simulate_batch(sc, {"plant.m": np.array([8.0, 10.0, 14.0])}, keep="trajectories")
    keep = np.round(b.t / dt) >= 50000
    for j in range(3):
        e = (b["x1"][j] - b["yd"][j])[keep]
        u = b["u"][j][keep]
        assert math.isclose(b["iae"][j], np.sum(np.abs(e)) * dt, rel_tol=1e-9)
        assert math.isclose(b["ise"][j], np.sum(e * e) * dt, rel_tol=1e-9)
        assert math.isclose(b["tv_u"][j], np.sum(np.abs(np.diff(u))), rel_tol=1e-9)
        assert math.isclose(b["max_abs_u"][j], np.max(np.abs(u)), rel_tol=1e-12)


# ---------------------------------------------------------------------------------------------
# Python >= 3.9: no module imports tomllib (3.11+) without a fallback

def _unguarded_tomllib_imports(path: Path) -> list[int]:
    tree = ast.parse(path.read_text())
    parents: dict[ast.AST, ast.AST] = {}
    for node in ast.walk(tree):
        for child in ast.iter_child_nodes(node):
            parents[child] = node

    def guarded(node: ast.AST) -> bool:
        while node in parents:
            node = parents[node]
            if isinstance(node, ast.If) and "version_info" in ast.unparse(node.test):
                return True
            if isinstance(node, ast.Try) and any(
                    h.type is not None and re.search(r"ImportError|ModuleNotFoundError", ast.unparse(h.type))
                    for h in node.handlers):
                return True
        return False

    bad = []
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module]
        if any(n.split(".")[0] == "tomllib" for n in names) and not guarded(node):
            bad.append(node.lineno)
    return bad


def test_the_scan_finds_a_bare_import():
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "m.py"
        p.write_text("import sys\nif sys.version_info >= (3, 11):\n    import tomllib\nelse:\n"
                     "    import tomli as tomllib\n\ndef f():\n    import tomllib\n")
        assert _unguarded_tomllib_imports(p) == [8]


def test_no_bare_tomllib_import_in_the_package():
    bad = {str(p.relative_to(PKG)): lines for p in sorted(PKG.rglob("*.py"))
           if (lines := _unguarded_tomllib_imports(p))}
    assert bad == {}
