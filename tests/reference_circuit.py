"""Independent SciPy reference of the pump / valve / cylinder circuit (docs/model.md, the circuit).

Written from the specification only, never from ehpy code, so that the Rust core can be checked
against it. Plain Python / NumPy / SciPy:

* the algebraic loop: p1 is root-found with ``scipy.optimize.brentq`` on
  g(p1) = C2·p1 + Σ qi(p1) − Q, bracketed by [min(0, min p3), max(Q/C2, max p3)]; for a given p1
  each qi comes from the orifice (qi = kq·ssqrt(p1 − p2)) in series with the line
  (p2 = p3 + qi/C1), solved as a quadratic in s = ssqrt(p1 − p2): s² + (kq/C1)·s = p1 − p3;
* the states: ``solve_ivp`` with Radau at tight tolerances, restarted at every table breakpoint,
  with the tables evaluated as the straight line of each piece (so a step is never smeared);
* outputs at the sample times from the states, with the tables' right limits (the value after a
  step), as ehpy records them.

Massless cylinders (no rod): x = Ac·p3/K, p3' = q/(V3/β + Ac²/K), V3 = V30 + Ac·x, v = Ac·p3'/K.
Rod (hydrod): states p3,A, p3,B, z, ż, θ, θ̇; xa,b = z ∓ θ·L/2; p3' = β(q − Ac·ẋ)/(V30 + Ac·x);
M·z'' = Ac·(p3,A + p3,B) − g·M; I·θ'' = (L/2)·Ac·(p3,B − p3,A).
p3 ≥ 0: when p3 ≤ 0 and p3' < 0, p3' = 0 (not reached by the built-in scenarios).

Parameters are plain dicts (see :func:`hydcyl`, :func:`hydcyl4`, :func:`hydrod`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

__all__ = ["Table", "hydcyl", "hydcyl4", "hydrod", "jacobian_eigs", "loop", "rhs", "simulate_reference"]

CD, RHO, C1, C2, K, AC, V30, BETA, QMAX = 0.61, 800.0, 2e-8, 3e-9, 5e4, 1e-3, 2.5e-5, 7e8, 0.005


def _cyl(**over: Any) -> dict[str, Any]:
    c = {"k": K, "ac": AC, "v30": V30, "beta": BETA, "cd": CD, "rho": RHO, "c1": C1, "p3_0": 0.0}
    c.update(over)
    return c


def hydcyl() -> dict[str, Any]:
    """`hydcyl` (docs/model.md): Q = 0.005, 0 on [0.04, 0.05); A = 0.001·t; t_end 0.1 s."""
    area = ([0.0, 0.1], [0.0, 1e-4])
    return {"c2": C2, "flow": ([0.0, 0.04, 0.04, 0.05, 0.05], [QMAX, QMAX, 0.0, 0.0, QMAX]),
            "cylinders": [_cyl(area=area)], "rod": None, "t_end": 0.1}


def hydcyl4() -> dict[str, Any]:
    """`hydcyl4` (docs/model.md): Q 0.005 → 0.0025 on [0.05, 0.051]; A = 0.02·t; four cylinders."""
    area = ([0.0, 0.1], [0.0, 0.002])
    cyls = [_cyl(area=area), _cyl(k=K / 4, ac=AC / 4, area=area), _cyl(k=4 * K, ac=4 * AC, area=area),
            _cyl(beta=BETA / 1000, area=area)]
    return {"c2": C2, "flow": ([0.0, 0.05, 0.051], [QMAX, QMAX, QMAX / 2]), "cylinders": cyls, "rod": None,
            "t_end": 0.1}


def hydrod(t_end: float = 0.1) -> dict[str, Any]:
    """`hydrod` (docs/model.md) with constant pump flow Qmax and triangle valve areas (period 0.02 s,
    peak 1e-5 m²), A opening from 0 at t = 0, B closing from the peak at t = 0."""
    n = round(t_end / 0.01)
    tt = [0.01 * i for i in range(n + 1)]
    a = [0.0 if i % 2 == 0 else 1e-5 for i in range(n + 1)]
    b = [1e-5 - v for v in a]
    m, g = 2500.0, 9.81
    p0 = g * m / (2 * AC)
    cyls = [_cyl(area=(tt, a), p3_0=p0), _cyl(area=(tt, b), p3_0=p0)]
    return {"c2": C2 / 10, "flow": ([0.0], [QMAX]), "cylinders": cyls,
            "rod": {"m": m, "inertia": 100.0, "length": 1.5, "g": g}, "t_end": t_end}


class Table:
    """Piecewise-linear table; a repeated time is a step. ``value(t, side)`` with side "right"
    (after a step) or "left" (before it)."""

    def __init__(self, t: Sequence[float], v: Sequence[float]):
        self.t, self.v = [float(x) for x in t], [float(x) for x in v]

    def value(self, t: float, side: str = "right") -> float:
        ts, vs = self.t, self.v
        if t < ts[0] or (t == ts[0] and side == "left"):
            return vs[0]
        if t > ts[-1] or (t == ts[-1] and side == "right"):
            return vs[-1]
        if side == "right":
            # last index with ts[i] <= t
            i = max(j for j in range(len(ts)) if ts[j] <= t)
            if i == len(ts) - 1:
                return vs[-1]
        else:
            # last index with ts[i] < t
            i = max(j for j in range(len(ts)) if ts[j] < t)
        t0, t1 = ts[i], ts[i + 1]
        return vs[i] + (t - t0) / (t1 - t0) * (vs[i + 1] - vs[i])


def _kq(c: dict[str, Any], area: float) -> float:
    return c["cd"] * area * math.sqrt(2.0 / c["rho"])


def branch(kq: float, c1: float, d: float) -> float:
    """Flow through orifice kq and line c1 under p1 − p3 = d: s² + (kq/c1)·s − |d| = 0, q = kq·s."""
    if kq == 0.0 or d == 0.0:
        return 0.0
    b, c = kq / c1, abs(d)
    disc = b * b + 4.0 * c
    # the root of larger magnitude first, the positive one from Vieta (no cancellation)
    big = -(b + math.sqrt(disc)) / 2.0
    s = -c / big
    return math.copysign(kq * s, d)


def loop(q_pump: float, c2: float, kqs: Sequence[float], c1s: Sequence[float], p3s: Sequence[float]
         ) -> tuple[float, list[float]]:
    """Pump pressure p1 (brentq) and the cylinder flows."""
    def g(p1: float) -> float:
        return c2 * p1 + sum(branch(kq, c1, p1 - p3) for kq, c1, p3 in zip(kqs, c1s, p3s)) - q_pump

    lo = min(0.0, min(p3s))
    hi = max(q_pump / c2, max(p3s))
    glo, ghi = g(lo), g(hi)
    if glo == 0.0:
        p1 = lo
    elif ghi == 0.0:
        p1 = hi
    else:
        p1 = brentq(g, lo, hi, xtol=1e-300, rtol=4 * np.finfo(float).eps, maxiter=500)
    return p1, [branch(kq, c1, p1 - p3) for kq, c1, p3 in zip(kqs, c1s, p3s)]


def rhs(P: dict[str, Any], t: float, y: Sequence[float], flow: Any, areas: Sequence[Any]
        ) -> tuple[np.ndarray, dict[str, Any]]:
    """Derivatives and the algebraic signals at (t, y); `flow(t)` and `areas[i](t)` give the inputs."""
    cyls, rod = P["cylinders"], P["rod"]
    n = len(cyls)
    p3s = [max(y[i], 0.0) for i in range(n)]
    q_pump = flow(t)
    kqs = [_kq(c, areas[i](t)) for i, c in enumerate(cyls)]
    p1, qs = loop(q_pump, P["c2"], kqs, [c["c1"] for c in cyls], p3s)
    dy = np.zeros(len(y))
    xs, vs = [], []
    for i, c in enumerate(cyls):
        if rod is None:
            x = c["ac"] * p3s[i] / c["k"]
            v3 = c["v30"] + c["ac"] * x
            d = qs[i] / (v3 / c["beta"] + c["ac"] ** 2 / c["k"])
        else:
            half = rod["length"] / 2
            sgn = -1.0 if i == 0 else 1.0
            x = y[n] + sgn * half * y[n + 2]
            xd = y[n + 1] + sgn * half * y[n + 3]
            d = c["beta"] * (qs[i] - c["ac"] * xd) / (c["v30"] + c["ac"] * x)
        if y[i] <= 0.0 and d < 0.0:
            d = 0.0
        dy[i] = d
        xs.append(x)
        vs.append(c["ac"] * d / c["k"] if rod is None else xd)
    if rod is not None:
        fa, fb = cyls[0]["ac"] * p3s[0], cyls[1]["ac"] * p3s[1]
        dy[n] = y[n + 1]
        dy[n + 1] = (fa + fb) / rod["m"] - rod["g"]
        dy[n + 2] = y[n + 3]
        dy[n + 3] = rod["length"] / 2 * (fb - fa) / rod["inertia"]
    p2 = [p3s[i] + qs[i] / cyls[i]["c1"] for i in range(n)]
    return dy, {"q_pump": q_pump, "p1": p1, "p2": p2, "p3": p3s, "x": xs, "v": vs, "q": qs}


def _pieces(P: dict[str, Any]) -> list[float]:
    times = set(P["flow"][0])
    for c in P["cylinders"]:
        times.update(c["area"][0])
    return sorted({0.0, P["t_end"], *[t for t in times if 0.0 < t < P["t_end"]]})


def _line(tb: Table, a: float, b: float) -> Any:
    """The table on the open piece (a, b) as one straight line (right limit at a, left at b)."""
    va, vb = tb.value(a, "right"), tb.value(b, "left")
    return lambda t: va + (t - a) / (b - a) * (vb - va)


def simulate_reference(P: dict[str, Any], t_samples: np.ndarray, rtol: float = 1e-11) -> dict[str, np.ndarray]:
    """States by Radau, restarted at every breakpoint; outputs at `t_samples` (right limits)."""
    cyls, rod = P["cylinders"], P["rod"]
    n = len(cyls)
    flow = Table(*P["flow"])
    areas = [Table(*c["area"]) for c in cyls]
    y = np.array([c["p3_0"] for c in cyls] + ([0.0, 0.0, 0.0, 0.0] if rod is not None else []), float)
    atol = np.array([1e-6] * n + ([1e-14, 1e-12, 1e-14, 1e-12] if rod is not None else []))
    pieces = _pieces(P)
    t_samples = np.asarray(t_samples, float)
    states = np.full((len(t_samples), len(y)), np.nan)
    for a, b in zip(pieces, pieces[1:]):
        fl, ar = _line(flow, a, b), [_line(tb, a, b) for tb in areas]
        sol = solve_ivp(lambda t, yy, fl=fl, ar=ar: rhs(P, t, yy, fl, ar)[0], (a, b), y, method="Radau", rtol=rtol,
                        atol=atol, dense_output=True)
        assert sol.success, sol.message
        sel = (t_samples >= a) & (t_samples <= b)
        states[sel] = sol.sol(t_samples[sel]).T
        y = sol.y[:, -1]
    out: dict[str, list[Any]] = {k: [] for k in ("q_pump", "p1", "p2", "p3", "x", "v", "q")}
    for t, s in zip(t_samples, states):
        _, sig = rhs(P, float(t), s, flow.value, [tb.value for tb in areas])
        for k, vals in out.items():
            vals.append(sig[k])
    res = {k: np.asarray(v) for k, v in out.items()}
    if rod is not None:
        res.update({"z": states[:, n], "z_dot": states[:, n + 1], "theta": states[:, n + 2],
                    "theta_dot": states[:, n + 3]})
    return res


def jacobian_eigs(P: dict[str, Any], t: float, y: Sequence[float], rel: float = 1e-7) -> np.ndarray:
    """Eigenvalues of the state Jacobian at (t, y) by central differences (for step-size choices)."""
    flow = Table(*P["flow"]).value
    areas = [Table(*c["area"]).value for c in P["cylinders"]]
    y = np.asarray(y, float)
    J = np.zeros((len(y), len(y)))
    for j in range(len(y)):
        h = rel * max(abs(y[j]), 1.0)
        yp, ym = y.copy(), y.copy()
        yp[j] += h
        ym[j] -= h
        J[:, j] = (rhs(P, t, yp, flow, areas)[0] - rhs(P, t, ym, flow, areas)[0]) / (2 * h)
    return np.linalg.eigvals(J)
