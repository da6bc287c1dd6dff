"""Independent SciPy reference of networks (docs/networks.md), written from the equations only.

It reads a network scenario as a plain dict (the tables of the file, defaults filled) and
integrates it with ``solve_ivp`` (Radau, tight tolerances), restarted at every table breakpoint.

* Hydraulic node: C·p' = Σ q_in − dV/dt, C = V/βe + Σ component compliances, V = own volume +
  component volumes, dV/dt the mechanically driven part (aa·v of a chamber A).
* Algebraic node (no compliance): Σ q_in(p) = 0 solved at every evaluation (brentq; several
  coupled ones by Newton on finite differences, polished to round-off).
* orifice(A, Δp) = cd·A·sqrt(2/ρ)·ssqrt(Δp); with p_lam > 0 linear (and continuous) below it.
* Servo valve: xv = kv·sat(u) (static), xv' = (kv·sat(u) − xv)/tau, or
  xv'' = wn²·(kv·sat(u) − xv) − 2·zeta·wn·xv'; the edges see xv clipped to ±xv_max (and the
  recorded xv and u are the clipped ones);
  A_PA = A_BT = w·max(0, xv − lap), A_AT = A_PB = w·max(0, −xv − lap);
  QA = orf(A_PA, pP − pA) − orf(A_AT, pA − pT) into A, QB = orf(A_BT, pB − pT) − orf(A_PB, pP − pB) out of B.
* Cylinder: VA = va0 + aa·x, VB = vb0 − ab·x, leakages −cil·(pA − pB) − cel·pA into A and
  +cil·(pA − pB) − cel·pB into B, force aa·pA − ab·pB + end-stop force on the rod.
* Spring-piston: volume v0 + ac·x, x = ac·p/k, compliance ac²/k.
* Mass: m·v' = ΣF + f(t) − b·v − k·x − (fc + (fs − fc)·exp(−(v/vs)²))·tanh(v/v_eps).
* Load-pressure actuator (the paper's lumped plant): x3' = 4βe/Vt·(−ap·v − ctl·x3 + QL),
  QL = cd·w·xv·ssqrt((pP − sgn(xv)·x3)/ρ), force ap·x3 on the rod; the supply flow
  Qs = cd·w·|xv|·sqrt(max(pP − sgn(xv)·x3, 0)/ρ) from P into T.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

__all__ = ["Reference", "orifice", "ssqrt"]


def ssqrt(x: float) -> float:
    return math.copysign(math.sqrt(abs(x)), x)


def orifice(cd: float, area: float, dp: float, rho: float, p_lam: float = 0.0) -> float:
    k = cd * area * math.sqrt(2.0 / rho)
    if p_lam > 0 and abs(dp) < p_lam:
        return k * dp / math.sqrt(p_lam)
    return k * ssqrt(dp)


class Signal:
    """A number, a table {t, NAME} (right limit at a repeated time) or a sine."""

    def __init__(self, v: Any):
        self.kind = "const"
        self.breaks: list[float] = []
        if isinstance(v, Mapping) and "sine" in v:
            self.kind, s = "sine", v["sine"]
            self.a, self.f, self.o = s["amplitude"], s["frequency"], s.get("offset", 0.0)
        elif isinstance(v, Mapping):
            col = next(k for k in v if k != "t")
            self.kind, self.t, self.v = "table", list(v["t"]), list(v[col])
            self.breaks = sorted(set(self.t))
        else:
            self.value = float(v)

    def __call__(self, t: float, piece: tuple[float, float] | None = None) -> float:
        if self.kind == "const":
            return self.value
        if self.kind == "sine":
            return self.o + self.a * math.sin(2 * math.pi * self.f * t)
        ts, vs = self.t, self.v
        # on a piece [t0, t1] between breakpoints: the straight line of that piece
        mid = t if piece is None else 0.5 * (piece[0] + piece[1])
        if mid <= ts[0]:
            return vs[0]
        if mid >= ts[-1]:
            return vs[-1]
        i = max(j for j in range(len(ts) - 1) if ts[j] <= mid)
        while ts[i + 1] == ts[i]:
            i += 1
        t0, t1, v0, v1 = ts[i], ts[i + 1], vs[i], vs[i + 1]
        return v0 + (v1 - v0) * (t - t0) / (t1 - t0)


class Reference:
    """One network scenario (tables as in the file, defaults filled), integrated by SciPy."""

    def __init__(self, sc: Mapping[str, Any]):
        self.sc = sc
        self.rho = sc["fluid"]["rho"]
        self.beta = sc["fluid"]["beta_e"]
        self.nodes = sc["node"]
        self.comps = sc["network"]
        self.sig = {}
        for n, d in self.nodes.items():
            if "pressure" in d:
                self.sig[("node", n)] = Signal(d["pressure"])
        for c, d in self.comps.items():
            for k in ("q", "speed", "area", "command", "force"):
                if k in d:
                    self.sig[(c, k)] = Signal(d[k])
        compliant = set()
        for d in self.comps.values():
            if d["type"] == "cylinder":
                compliant |= {d["ports"]["A"], d["ports"]["B"]}
            if d["type"] == "spring-piston":
                compliant.add(d["ports"]["p"])
        self.kind = {n: "fixed" if "pressure" in d else ("volume" if d.get("volume", 0) > 0 or n in compliant
                                                           else "algebraic") for n, d in self.nodes.items()}
        self.layout: list[tuple[str, str]] = []  # (owner, state)
        y0: list[float] = []
        for n, k in self.kind.items():
            if k == "volume":
                self.layout.append((n, "p"))
                y0.append(self.nodes[n].get("p0", 0.0))
        for c, d in self.comps.items():
            t = d["type"]
            if t == "mass":
                self.layout += [(c, "x"), (c, "v")]
                y0 += [d["x0"], d["v0"]]
            elif t == "rod":
                self.layout += [(c, "z"), (c, "zd"), (c, "th"), (c, "thd")]
                y0 += [0.0, 0.0, 0.0, 0.0]
            elif t == "servo-valve" and d["tau"] > 0:
                self.layout.append((c, "xv"))
                y0.append(0.0)
            elif t == "servo-valve" and d["wn"] > 0:
                self.layout += [(c, "xv"), (c, "xvd")]
                y0 += [0.0, 0.0]
            elif t == "load-pressure-actuator":
                self.layout.append((c, "x3"))
                y0.append(0.0)
                if d["valve_tau"] > 0:
                    self.layout.append((c, "xv"))
                    y0.append(0.0)
        self.index = {k: i for i, k in enumerate(self.layout)}
        self.y0 = np.array(y0, dtype=float)
        self.alg = [n for n, k in self.kind.items() if k == "algebraic"]
        self.body = {}  # mech node -> ("mass", comp) | ("rod", comp, port)
        for c, d in self.comps.items():
            if d["type"] == "mass":
                self.body[d["ports"]["body"]] = ("mass", c)
            if d["type"] == "rod":
                self.body[d["ports"]["a"]] = ("rod", c, "a")
                self.body[d["ports"]["b"]] = ("rod", c, "b")

    # --- the model -------------------------------------------------------------------------
    def _s(self, y: np.ndarray, owner: str, state: str) -> float:
        return float(y[self.index[(owner, state)]])

    def mech(self, y: np.ndarray) -> dict[str, tuple[float, float]]:
        out = {}
        for m, b in self.body.items():
            if b[0] == "mass":
                out[m] = (self._s(y, b[1], "x"), self._s(y, b[1], "v"))
            else:
                c, port = b[1], b[2]
                sign = -1.0 if port == "a" else 1.0
                half = 0.5 * self.comps[c]["l"]
                z, zd = self._s(y, c, "z"), self._s(y, c, "zd")
                th, thd = self._s(y, c, "th"), self._s(y, c, "thd")
                out[m] = (z + sign * th * half, zd + sign * thd * half)
        return out

    def spool(self, t: float, y: np.ndarray, c: str, piece: Any) -> tuple[float, float]:
        d = self.comps[c]
        u = self.sig[(c, "command")](t, piece)
        us = min(max(u, -d["u_max"]), d["u_max"])
        if d["type"] == "load-pressure-actuator":
            return u, (self._s(y, c, "xv") if d["valve_tau"] > 0 else d["kv"] * us)
        if d["tau"] > 0 or d["wn"] > 0:
            return u, self._s(y, c, "xv")
        return u, d["kv"] * us

    def flows(self, t: float, y: np.ndarray, p: Mapping[str, float], piece: Any) -> dict[str, Any]:
        """Net inflow, mechanical dV/dt, volume and extra compliance per node; forces per mech
        node; each component's flow signals."""
        q = dict.fromkeys(self.nodes, 0.0)
        dv = dict.fromkeys(self.nodes, 0.0)
        vol = {n: d.get("volume", 0.0) for n, d in self.nodes.items()}
        comp = dict.fromkeys(self.nodes, 0.0)
        force = dict.fromkeys(self.body, 0.0)
        sigs: dict[str, float] = {}
        mech = self.mech(y)
        rho = self.rho
        for c, d in self.comps.items():
            t_ = d["type"]
            pt = d["ports"]
            if t_ in ("flow-source", "pump", "orifice", "laminar"):
                a, b = pt.get("a", pt.get("in")), pt.get("b", pt.get("out"))
                if t_ == "flow-source":
                    f = self.sig[(c, "q")](t, piece)
                elif t_ == "pump":
                    f = d["d"] * self.sig[(c, "speed")](t, piece) - d["c_leak"] * (p[b] - p[a])
                elif t_ == "orifice":
                    f = orifice(d["cd"], self.sig[(c, "area")](t, piece), p[a] - p[b], rho, d["p_lam"])
                else:
                    f = d["g"] * (p[a] - p[b])
                q[a] -= f
                q[b] += f
                sigs[f"q_{c}"] = f
            elif t_ == "servo-valve":
                u, xv = self.spool(t, y, c, piece)
                xe = min(max(xv, -d["xv_max"]), d["xv_max"])
                w, lap, cd = d["w"], d["lap"], d["cd"]
                a_pa = w * max(0.0, xe - lap)
                a_at = w * max(0.0, -xe - lap)
                P, T, A, B = pt["P"], pt["T"], pt["A"], pt["B"]
                pa_ = orifice(cd, a_pa, p[P] - p[A], rho)
                at_ = orifice(cd, a_at, p[A] - p[T], rho)
                bt_ = orifice(cd, a_pa, p[B] - p[T], rho)
                pb_ = orifice(cd, a_at, p[P] - p[B], rho)
                qa, qb = pa_ - at_, bt_ - pb_
                q[P] -= pa_ + pb_
                q[T] += at_ + bt_
                q[A] += qa
                q[B] -= qb
                # recorded as the valve acts on them: the command clipped at u_max, the spool at xv_max
                us = min(max(u, -d["u_max"]), d["u_max"])
                sigs.update({f"q_{c}_A": qa, f"q_{c}_B": qb, f"xv_{c}": xe, f"u_{c}": us})
            elif t_ == "cylinder":
                A, B, rod = pt["A"], pt["B"], pt["rod"]
                x, v = mech[rod]
                vol[A] += d["va0"] + d["aa"] * x
                vol[B] += d["vb0"] - d["ab"] * x
                dv[A] += d["aa"] * v
                dv[B] -= d["ab"] * v
                li = d["cil"] * (p[A] - p[B])
                q[A] += -li - d["cel"] * p[A]
                q[B] += li - d["cel"] * p[B]
                fs = 0.0
                if x > d["x_max"]:
                    de = x - d["x_max"]
                    fs = -max(0.0, d["stop_k"] * de + d["stop_b"] * min(1.0, de / d["stop_delta"]) * v)
                elif x < d["x_min"]:
                    de = d["x_min"] - x
                    fs = max(0.0, d["stop_k"] * de - d["stop_b"] * min(1.0, de / d["stop_delta"]) * v)
                force[rod] += d["aa"] * p[A] - d["ab"] * p[B] + fs
            elif t_ == "spring-piston":
                n = pt["p"]
                x = d["ac"] * p[n] / d["k"]
                vol[n] += d["v0"] + d["ac"] * x
                comp[n] += d["ac"] ** 2 / d["k"]
                sigs[f"x_{c}"] = x
            elif t_ == "load-pressure-actuator":
                u, xv = self.spool(t, y, c, piece)
                x3 = self._s(y, c, "x3")
                ps = p[pt["P"]]
                head = ps - math.copysign(1.0, xv) * x3
                ql = d["cd"] * d["w"] * xv * ssqrt(head / rho)
                # the supply flow, drawn from P into T
                qs = d["cd"] * d["w"] * abs(xv) * math.sqrt(max(head, 0.0) / rho)
                q[pt["P"]] -= qs
                q[pt["T"]] += qs
                force[pt["rod"]] += d["ap"] * x3
                sigs.update({f"q_{c}": qs, f"x3_{c}": x3, f"xv_{c}": xv, f"u_{c}": u, f"ql_{c}": ql})
        return {"q": q, "dv": dv, "vol": vol, "comp": comp, "force": force, "sigs": sigs, "mech": mech}

    def pressures(self, t: float, y: np.ndarray, piece: Any) -> dict[str, float]:
        p = {}
        for n, k in self.kind.items():
            if k == "fixed":
                p[n] = self.sig[("node", n)](t, piece)
            elif k == "volume":
                p[n] = self._s(y, n, "p")
        if not self.alg:
            return p
        scale = max([abs(v) for v in p.values()] + [1.0])

        def resid(x: np.ndarray) -> np.ndarray:
            pp = dict(p)
            pp.update(zip(self.alg, x))
            f = self.flows(t, y, pp, piece)["q"]
            return np.array([f[n] for n in self.alg])

        if len(self.alg) == 1:
            # a balance at a neighbour's pressure exactly (no flow anywhere): brentq would stop
            # within its tolerance, which ssqrt(Δp) near 0 magnifies
            for c in sorted(set(p.values())):
                if float(resid(np.array([c]))[0]) == 0.0:
                    p[self.alg[0]] = c
                    return p
            lo, hi = -10 * scale, 10 * scale
            x = brentq(lambda v: float(resid(np.array([v]))[0]), lo, hi, xtol=1e-14 * scale, rtol=1e-15,
                       maxiter=500)
            p[self.alg[0]] = x
            return p
        # damped Newton on a finite-difference Jacobian (steps of at least 1 Pa: flows of
        # conductances ~1e-12 m³/(s·Pa) must not cancel to zero in the difference)
        x = np.full(len(self.alg), float(np.mean(list(p.values()))) if p else 0.0)
        r = resid(x)
        for _ in range(200):
            J = np.empty((len(x), len(x)))
            for j in range(len(x)):
                h = max(1e-7 * abs(x[j]), 1.0)
                e = x.copy()
                e[j] += h
                J[:, j] = (resid(e) - r) / h
            step = np.linalg.lstsq(J, -r, rcond=None)[0]
            lam, best = 1.0, float(np.max(np.abs(r)))
            while lam > 1e-6:
                xn = x + lam * step
                rn = resid(xn)
                if float(np.max(np.abs(rn))) < best or lam < 2e-6:
                    break
                lam *= 0.5
            x, r = xn, rn
            if np.max(np.abs(lam * step)) <= 1e-15 * scale:
                break
        p.update(zip(self.alg, x))
        return p

    def rhs(self, t: float, y: np.ndarray, piece: Any = None) -> np.ndarray:
        p = self.pressures(t, y, piece)
        f = self.flows(t, y, p, piece)
        dy = np.zeros_like(y)
        for n, k in self.kind.items():
            if k == "volume":
                beta = self.nodes[n].get("beta_e", self.beta)
                cap = f["vol"][n] / beta + f["comp"][n]
                dy[self.index[(n, "p")]] = (f["q"][n] - f["dv"][n]) / cap
        mech = f["mech"]
        for c, d in self.comps.items():
            t_ = d["type"]
            if t_ == "mass":
                m = d["ports"]["body"]
                x, v = mech[m]
                fr = (d["fc"] + (d["fs"] - d["fc"]) * math.exp(-(v / d["vs"]) ** 2)) * math.tanh(v / d["v_eps"])
                tot = f["force"][m] + self.sig[(c, "force")](t, piece) - d["b"] * v - d["k"] * x - fr
                dy[self.index[(c, "x")]] = v
                dy[self.index[(c, "v")]] = tot / d["m"]
            elif t_ == "rod":
                fa, fb = f["force"][d["ports"]["a"]], f["force"][d["ports"]["b"]]
                dy[self.index[(c, "z")]] = self._s(y, c, "zd")
                dy[self.index[(c, "zd")]] = (fa + fb - d["m"] * d["g"]) / d["m"]
                dy[self.index[(c, "th")]] = self._s(y, c, "thd")
                dy[self.index[(c, "thd")]] = 0.5 * d["l"] * (fb - fa) / d["i"]
            elif t_ == "servo-valve" and (d["tau"] > 0 or d["wn"] > 0):
                u = self.sig[(c, "command")](t, piece)
                target = d["kv"] * min(max(u, -d["u_max"]), d["u_max"])
                xv = self._s(y, c, "xv")
                if d["tau"] > 0:
                    dy[self.index[(c, "xv")]] = (target - xv) / d["tau"]
                else:
                    xvd = self._s(y, c, "xvd")
                    dy[self.index[(c, "xv")]] = xvd
                    dy[self.index[(c, "xvd")]] = d["wn"] ** 2 * (target - xv) - 2 * d["zeta"] * d["wn"] * xvd
            elif t_ == "load-pressure-actuator":
                _, v = mech[d["ports"]["rod"]]
                ql = f["sigs"][f"ql_{c}"]
                x3 = self._s(y, c, "x3")
                dy[self.index[(c, "x3")]] = 4 * self.beta / d["vt"] * (-d["ap"] * v - d["ctl"] * x3 + ql)
                if d["valve_tau"] > 0:
                    u = self.sig[(c, "command")](t, piece)
                    target = d["kv"] * min(max(u, -d["u_max"]), d["u_max"])
                    dy[self.index[(c, "xv")]] = (target - self._s(y, c, "xv")) / d["valve_tau"]
        return dy

    def outputs(self, t: float, y: np.ndarray, piece: Any) -> dict[str, float]:
        p = self.pressures(t, y, piece)
        f = self.flows(t, y, p, piece)
        out = {f"p_{n}": v for n, v in p.items()}
        for m, (x, v) in f["mech"].items():
            out[f"x_{m}"], out[f"v_{m}"] = x, v
        for c, d in self.comps.items():
            if d["type"] == "rod":
                out.update({f"z_{c}": self._s(y, c, "z"), f"z_dot_{c}": self._s(y, c, "zd"),
                            f"theta_{c}": self._s(y, c, "th"), f"theta_dot_{c}": self._s(y, c, "thd")})
        out.update(f["sigs"])
        return out

    # --- integration ------------------------------------------------------------------------
    def run(self, rtol: float = 1e-10, atol: np.ndarray | float | None = None,
            method: str = "Radau") -> tuple[np.ndarray, dict[str, np.ndarray]]:
        sim = self.sc["sim"]
        n_steps = round(sim["t_end"] / sim["dt"])
        every = sim["save_every"]
        t_s = np.arange(0, n_steps + 1, every) * sim["dt"]
        breaks = sorted({b for s in self.sig.values() for b in s.breaks if 0 < b < sim["t_end"]})
        edges = [0.0, *breaks, sim["t_end"]]
        y = self.y0.copy()
        if atol is None:
            atol = 1e-12 * np.maximum(np.abs(self.y0), 1.0)
        rows: list[dict[str, float]] = [{}] * len(t_s)
        for t0, t1 in zip(edges, edges[1:]):
            piece = (t0, t1)
            eps = 1e-6 * sim["dt"]  # a sample k·save_every·dt may fall a rounding below its breakpoint
            inside = [k for k, tk in enumerate(t_s) if t0 - eps <= tk <= t1 + eps]
            if y.size:
                sol = solve_ivp(lambda t, yy, piece=piece: self.rhs(t, yy, piece), (t0, t1), y, method=method, rtol=rtol,
                                atol=atol, dense_output=True)
                assert sol.success, sol.message
                for k in inside:
                    if t_s[k] < t1 - eps or t1 == sim["t_end"] or not rows[k]:
                        tk = min(max(t_s[k], t0), t1)
                        rows[k] = self.outputs(tk, sol.sol(tk), piece)
                y = sol.y[:, -1]
            else:
                for k in inside:
                    if t_s[k] < t1 - eps or t1 == sim["t_end"] or not rows[k]:
                        rows[k] = self.outputs(min(max(t_s[k], t0), t1), y, piece)
        names = list(rows[0])
        return t_s, {n: np.array([r[n] for r in rows]) for n in names}
