"""The explicit step limits of a network's two stiff cases: a relief valve's steep opening and a
short line (docs/numerics.md, section Networks).

For each case the largest stable ``dt`` is found by bisection (to 0.5 %) for RK4 and Euler and
set beside the limit predicted from the linearisation (written here, not taken from the core):

- relief: a flow source into a node of volume V held by a relief valve in its band. At the
  steady pressure (a root of the relief's law) the node's one mode is λ = −g·βe/V with
  g = ∂q/∂p; RK4 is stable for |λ|·dt < 2.785, Euler for < 2. With a poppet lag tau the modes
  are those of (p, area), and the limit the largest dt whose amplification stays ≤ 1 on them. A run fails when it ends with
  status ≠ 0 or its pressure still moves (peak to peak over the last quarter above 1e-6 of the
  steady pressure).
- line: a line fed at a from a fixed pressure, closed at b, in n sections, with the laminar
  resistance of oil (μ = 0.03 Pa·s). Its modes are the lumped chain's eigenvalues; the limit is
  the largest dt whose RK4 (Euler) amplification stays ≤ 1 on all of them. A run fails when the
  closed end's oscillation about the supply grows (last fifth against the first). Euler is only
  predicted there: on these lightly damped modes its growth is too slow to see in a short run.

    python benches/network_stiff.py [--out benches/network_stiff.md]
"""

from __future__ import annotations

import argparse
import functools
import math
import warnings

import ehpy
import numpy as np
from scipy.optimize import brentq

RHO, BETA, MU = 850.0, 1.6e9, 0.03
FLUID = f'model = "network"\n[fluid]\nrho = {RHO}\nbeta_e = {BETA}\n'
R_RK4 = 2.785  # RK4's stability interval on the negative real axis


def _sim(dt: float, t_end: float) -> str:
    steps = max(1, math.ceil(t_end / dt))
    return f"[sim]\nmethod = \"METHOD\"\ndt = {dt!r}\nt_end = {steps * dt!r}\nsave_every = 1\np_min = -1e12\np_max = 1e12\n"


def _run(text: str) -> ehpy.Result:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return ehpy.simulate(ehpy.Scenario.loads(text, "stiff.toml"))


def _bisect(stable, guess: float) -> float:
    lo, hi = guess / 4, guess * 4
    while not stable(lo):
        lo /= 2
    while stable(hi):
        hi *= 2
    while hi / lo > 1.005:
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


# -- relief valve ------------------------------------------------------------------------------

def relief_case(volume: float, band: float, q: float = 4e-4, p_crack: float = 13e6, area: float = 2e-5,
                cd: float = 0.6, tau: float = 0.0):
    k = cd * area * math.sqrt(2 / RHO)

    def law(p: float) -> float:
        return k * min(max((p - p_crack) / band, 0.0), 1.0) * math.sqrt(p)

    p_ss = brentq(lambda p: law(p) - q, p_crack, p_crack + band, xtol=1e-9)
    a_ss = q / (k * math.sqrt(p_ss))  # the open fraction of area_max
    g = k * math.sqrt(p_ss) / band + k * a_ss / (2 * math.sqrt(p_ss))
    lam = g * BETA / volume
    # with a poppet lag the modes of (p, area): C·p' = q − k·a·sqrt(p), tau·a' = a_static(p) − a
    c = volume / BETA
    jac = np.array([[-k * a_ss / (2 * math.sqrt(p_ss)) / c, -k * math.sqrt(p_ss) / c],
                    [1 / (band * tau), -1 / tau]]) if tau > 0 else np.array([[-lam]])
    lams = np.linalg.eigvals(jac)
    body = f"""
[node.T]
pressure = 0.0
[node.P]
volume = {volume!r}
p0 = {p_ss * 0.99!r}
[network.pump]
type = "flow-source"
ports = {{ a = "T", b = "P" }}
q = {q!r}
[network.relief]
type = "relief-valve"
ports = {{ a = "P", b = "T" }}
p_crack = {p_crack!r}
p_full = {p_crack + band!r}
area_max = {area!r}
cd = {cd!r}
tau = {tau!r}
"""
    t_end = 40 / np.min(np.abs(lams.real)) + 2e-3

    def tail(method: str, dt: float) -> tuple[int, np.ndarray]:
        r = _run(FLUID + _sim(dt, t_end).replace("METHOD", method) + body)
        return r.status, r["p_P"][-max(4, len(r.t) // 4):]

    def stable(method: str, dt: float) -> bool:
        status, p = tail(method, dt)
        return bool(status == 0 and np.ptp(p) < 1e-6 * p_ss and abs(p[-1] - p_ss) < 1e-6 * p_ss)

    return p_ss, lams, stable, tail


# -- line --------------------------------------------------------------------------------------

def _chain(n: int, r: float, ll: float, vol: float) -> np.ndarray:
    """The n-section line's matrix, states q_1..q_n, p_1..p_n (p_n the closed end)."""
    c_all = vol / BETA
    m = np.zeros((2 * n, 2 * n))
    for j in range(n):
        if j > 0:
            m[j, n + j - 1] = n / ll
        m[j, n + j] = -n / ll
        m[j, j] = -r / ll
        cj = c_all / (2 * n) if j == n - 1 else c_all / n
        m[n + j, j] = 1 / cj
        if j < n - 1:
            m[n + j, j + 1] = -1 / cj
    return m


def _amp_limit(lams: np.ndarray, method: str) -> float:
    def amp(z: np.ndarray) -> np.ndarray:
        if method == "euler":
            return np.abs(1 + z)
        return np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)

    def ok(dt: float) -> bool:
        return bool(np.all(amp(lams * dt) <= 1 + 1e-12))

    lo, hi = 1e-12, 10 / np.max(np.abs(lams))
    for _ in range(200):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


def line_case(length: float, n: int, bore: float = 0.01):
    area = math.pi * bore**2 / 4
    ll, vol, r = RHO * length / area, area * length, 128 * MU * length / (math.pi * bore**4)
    lams = np.linalg.eigvals(_chain(n, r, ll, vol))
    body = f"""
[node.S]
pressure = 1e7
[node.E]
p0 = 9e6
[network.hose]
type = "line"
ports = {{ a = "S", b = "E" }}
r = {r!r}
l = {ll!r}
volume = {vol!r}
segments = {n}
"""
    w_max = float(np.max(np.abs(lams)))
    t_end = 400 / w_max

    def stable(method: str, dt: float) -> bool:
        res = _run(FLUID + _sim(dt, t_end).replace("METHOD", method) + body)
        if res.status != 0:
            return False
        x = np.abs(res["p_E"] - 1e7)
        m = max(2, len(x) // 5)
        return bool(np.isfinite(x).all() and x[-m:].max() <= x[:m].max())

    return lams, stable


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benches/network_stiff.md")
    args = ap.parse_args()
    lines = ["# Explicit step limits of a network's stiff cases", "",
             "Largest stable dt by bisection (0.5 %), against the limit from the linearisation.", "",
             "Relief valve (flow source 4e-4 m³/s into node P, p_crack = 13 MPa, area_max = 2e-5 m², cd = 0.6):",
             "", ("| node volume [m³] | band p_full − p_crack [Pa] | tau [s] | modes λ [1/s] | rk4 measured | rk4 predicted "
                  "| euler measured | euler predicted | rk4 at 1.05× its limit: status, p over the last quarter "
                  "− steady [Pa] |"), "|---|---|---|---|---|---|---|---|---|"]
    for volume, band, tau in [(1e-4, 1e6, 0.0), (1e-4, 1e5, 0.0), (1e-5, 1e6, 0.0), (1e-5, 1e5, 0.0),
                              (1e-5, 1e4, 0.0), (1e-5, 1e5, 1e-3), (1e-5, 1e4, 1e-3)]:
        p_ss, lams, stable, tail = relief_case(volume, band, tau=tau)
        pred = {m: _amp_limit(lams, m) for m in ("rk4", "euler")}
        got = {m: _bisect(functools.partial(stable, m), pred[m]) for m in ("rk4", "euler")}
        status, p = tail("rk4", 1.05 * got["rk4"])
        modes = ", ".join(f"{x:.3g}" for x in lams[lams.imag >= 0])
        lines.append(f"| {volume:g} | {band:g} | {tau:g} | {modes} | {got['rk4']:.3g} | {pred['rk4']:.3g} "
                     f"| {got['euler']:.3g} | {pred['euler']:.3g} | {status}, {p.min() - p_ss:.3g} to "
                     f"{p.max() - p_ss:.3g} |")
        print(lines[-1], flush=True)
    lines += ["", "Line (10 mm bore, oil μ = 0.03 Pa·s, fed at 10 MPa, closed end started at 9 MPa):", "",
              ("| length [m] | segments | fastest mode abs(λ) [rad/s] | rk4 measured | rk4 predicted "
               "| euler predicted |"), "|---|---|---|---|---|---|"]
    for length, n in [(5.0, 16), (0.5, 1), (0.5, 4), (0.1, 1), (0.1, 4), (0.1, 16)]:
        lams, stable = line_case(length, n)
        pred = {m: _amp_limit(lams, m) for m in ("rk4", "euler")}
        got = _bisect(functools.partial(stable, "rk4"), pred["rk4"])
        lines.append(f"| {length:g} | {n} | {np.max(np.abs(lams)):.4g} | {got:.3g} | {pred['rk4']:.3g} "
                     f"| {pred['euler']:.3g} |")
        print(lines[-1], flush=True)
    with open(args.out, "w", encoding="utf-8") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
