"""Laws written in Python for the tests: the paper's backstepping law with the core's DOB and
Levant values taken from ``meas``, written from the equations of docs/model.md (nested form), a
P law and a sliding-mode law. Vectorised: every value may be a float or an (N,) array."""

from __future__ import annotations

import numpy as np

PAPER = {"m": 10.0, "k": 50.0, "b": 1000.0, "ap": 4.812e-4, "beta_e": 1.8e9, "vt": 6.2e-5, "ctl": 2.48815e-14,
             "w": 5.2e-3, "rho": 840.0, "cd": 0.6, "kv": 1.33e-5, "ps": 12e6}


class Backstepping:
    """The paper's law (docs/model.md), the estimates read from meas."""

    def __init__(self, k1=350.0, k2=1700.0, k3=130.0, eps=1e-3, **model):
        self.k1, self.k2, self.k3, self.eps = k1, k2, k3, eps
        self.p = {**PAPER, **model}
        self.resets = 0

    def reset(self, n_runs):
        self.resets += 1

    def __call__(self, t, meas, ref, state):
        p, k1, k2, k3 = self.p, self.k1, self.k2, self.k3
        m, k, b, ap = p["m"], p["k"], p["b"], p["ap"]
        c4 = 4.0 * p["beta_e"] / p["vt"]
        x1, v, x3 = meas["y"], meas["v_hat"], meas["x3"]
        d_hat = meas.get("d_hat", 0.0)
        d3_hat = meas.get("d3_hat", 0.0)
        yd, yd1, yd2, yd3 = ref["yd"], ref["yd_dot"], ref["yd_ddot"], ref["yd_dddot"]
        c1 = k - m * (k1 * k2 + 1.0)
        c2 = b - m * (k1 + k2)
        z1 = x1 - yd
        z2 = v - yd1 + k1 * z1
        alpha2 = (c1 * x1 + c2 * v + d_hat + m * yd2 + m * (k1 + k2) * yd1 + m * (k1 * k2 + 1.0) * yd) / ap
        z3 = x3 - alpha2
        x2dot = (ap * x3 - k * x1 - b * v - d_hat) / m
        a2dot = (c1 * v + c2 * x2dot + m * yd3 + m * (k1 + k2) * yd2 + m * (k1 * k2 + 1.0) * yd1) / ap
        phi = c4 * ap * v + c4 * p["ctl"] * x3 + a2dot - k3 * z3 - (ap / m) * z2 - d3_hat
        g = c4 * p["cd"] * p["w"] * p["kv"] / np.sqrt(p["rho"])
        ps = p["ps"]
        sgn = np.where(phi >= 0.0, 1.0, -1.0)
        u = phi / (g * np.sqrt(np.maximum(ps - sgn * x3, self.eps * ps)))
        return {"u": u, "z1": z1} if state.get("record") else u


class P:
    """u = kp·(yd − y)."""

    def __init__(self, kp=2000.0):
        self.kp = kp

    def __call__(self, t, meas, ref, state):
        return self.kp * (ref["yd"] - meas["y"])


class SlidingMode:
    """A boundary-layer sliding-mode law on s = ė + λe (ė from the differentiator)."""

    def __init__(self, lam=200.0, k=1.5, phi=2e-3, kff=97.0):
        self.lam, self.k, self.phi, self.kff = lam, k, phi, kff

    def __call__(self, t, meas, ref, state):
        e = meas["y"] - ref["yd"]
        s = (meas["v_hat"] - ref["yd_dot"]) + self.lam * e
        return self.kff * ref["yd_dot"] - self.k * np.clip(s / self.phi, -1.0, 1.0)


class Raises:
    """Raises at the third sample."""

    def reset(self, n_runs):
        self.calls = 0

    def __call__(self, t, meas, ref, state):
        self.calls += 1
        if self.calls == 3:
            raise ZeroDivisionError("on purpose")
        return 0.0
