"""The stability check (docs/model.md, Stability tooling: the paper's theorem with the corrections listed there).

With exact states, V3 = ½(z1² + z2² + d̃² + z3²) obeys
V̇3 ≤ −Ṽ30 + ḋmax²/(4γ),  Ṽ30 = k1z1² + k2(z2 + d̃/(2mk2))² + γ(|d̃| − ḋmax/(2γ))² + k3z3²,
with γ = (4m²·l0·k2 − 1)/(4m²·k2). The theorem needs γ > 0 (1/l0 < 4m²k2). Outside
B_r = {θ·Ṽ30 ≤ ḋmax²/(4γ)} V3 decreases, so V3 ends below the largest V3 found on B_r.

The paper's error dynamics drop one term: α̇2 can only use the model estimate of ẋ2 (built on d̂)
and takes d̂' ≈ 0, so z3' = −(Ap/m)z2 − k3z3 + κ·d̃ with κ = (c2/m − l0)/Ap, c2 = b − m(k1+k2).
Completing the square on κ·z3·d̃ gives γ_exact = γ − κ²/(4k3), reported beside γ.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class StabilityReport:
    m: float
    k1: float
    k2: float
    k3: float
    l0: float
    gamma: float
    condition_lhs: float  # 1/l0
    condition_rhs: float  # 4 m² k2
    ddmax: float
    theta: float
    v30_level: float  # ḋmax²/(4γθ): B_r is {Ṽ30 ≤ this}
    v3_bound: float  # sup of V3 over B_r: the ultimate bound on V3
    kappa: float = math.nan  # coupling of d̃ into z3' that the paper's analysis drops
    gamma_exact: float = math.nan  # γ once that coupling is accounted for

    @property
    def holds(self) -> bool:
        return self.gamma > 0

    def verdict(self) -> str:
        if self.holds:
            return (f"condition holds: 1/l0 = {self.condition_lhs:.4g} < 4·m²·k2 = {self.condition_rhs:.4g}; "
                    f"gamma = {self.gamma:.6g}")
        return (f"condition FAILS: 1/l0 = {self.condition_lhs:.4g} >= 4·m²·k2 = {self.condition_rhs:.4g}; "
                f"gamma = {self.gamma:.6g} <= 0, the theorem gives no bound")

    def lines(self) -> list[str]:
        out = [self.verdict(), (f"m = {self.m:g} kg, k1 = {self.k1:g}, k2 = {self.k2:g}, k3 = {self.k3:g}, "
               f"l0 = {self.l0:g}"), f"ddmax (bound on |d'|) = {self.ddmax:.6g} N/s, theta = {self.theta:g}"]
        if self.holds:
            out.append(f"B_r: theta·V30~ <= ddmax²/(4·gamma) -> V30~ <= {self.v30_level:.6g}")
            out.append(f"ultimate bound: V3 <= {self.v3_bound:.6g} (|z1| <= {math.sqrt(2 * self.v3_bound):.3g} m)")
        if math.isfinite(self.kappa):
            verdict = "holds" if self.gamma_exact > 0 else "FAILS"
            out.append(f"with alpha2' on the model estimate of x2', z3' also carries kappa·d~, kappa = "
                       f"(c2/m - l0)/Ap = {self.kappa:.4g}; the same V3 then needs gamma_exact = gamma - "
                       f"kappa²/(4·k3) = {self.gamma_exact:.4g} > 0: {verdict}")
        return out


def gamma(m: float, l0: float, k2: float) -> float:
    return (4 * m * m * l0 * k2 - 1) / (4 * m * m * k2)


def disturbance_rate_bound(dist: Mapping[str, Any]) -> float:
    """max |ḋ| of offset + amplitude·sin(2πf·t + phase) (a step is not differentiable: ignored)."""
    return abs(2 * math.pi * float(dist["frequency"]) * float(dist["amplitude"]))


def v3_sup(k1: float, k2: float, k3: float, g: float, m: float, ddmax: float, theta: float,
           n_split: int = 401, n_angle: int = 4001) -> float:
    """max of V3 over {theta·Ṽ30 ≤ ḋmax²/(4γ)}, by splitting the budget between (z1, z3) and (z2, d̃)."""
    c = ddmax ** 2 / (4 * g * theta)
    if c == 0:
        return 0.0
    beta = 1 / (2 * m * k2)
    a = ddmax / (2 * g)
    s = np.linspace(0.0, 1.0, n_split)[:, None]
    phi = np.linspace(0.0, 2 * np.pi, n_angle)[None, :]
    c2 = s * c
    u = np.sqrt(c2 / k2) * np.cos(phi)
    w = np.sqrt(c2 / g) * np.sin(phi)
    dd = np.abs(a + w)  # |d̃| on the boundary; the (z2, d̃) → (−z2, −d̃) symmetry covers d̃ < 0
    z2 = u - beta * dd
    plane = np.max(z2 ** 2 + dd ** 2, axis=1)
    rest = (1 - s[:, 0]) * c / min(k1, k3)
    return float(0.5 * np.max(plane + rest))


def check(resolved: Mapping[str, Any], ddmax: float | None = None, theta: float = 0.5) -> StabilityReport:
    """The §4 check for a resolved servo scenario (``Scenario.resolved``)."""
    if not 0 < theta < 1:
        raise ValueError(f"theta = {theta}: must be in (0, 1)")
    ctl = resolved["controller"]
    mod = ctl["model"]
    # the theorem is about the design: gamma and kappa both from the controller's model
    m = float(mod["m"])
    k1, k2, k3, l0 = (float(ctl[k]) for k in ("k1", "k2", "k3", "l0"))
    if ddmax is None:
        ddmax = disturbance_rate_bound(resolved["disturbance"])
    g = gamma(m, l0, k2) if k2 > 0 else -math.inf
    rep = StabilityReport(m, k1, k2, k3, l0, g, 1 / l0 if l0 > 0 else math.inf, 4 * m * m * k2, ddmax, theta,
                          math.nan, math.nan)
    c2 = float(mod["b"]) - m * (k1 + k2)
    rep.kappa = (c2 / m - l0) / float(mod["ap"])
    rep.gamma_exact = g - rep.kappa * rep.kappa / (4 * k3) if k3 > 0 else -math.inf  # inf, never OverflowError
    if rep.holds:
        rep.v30_level = ddmax ** 2 / (4 * g * theta)
        rep.v3_bound = v3_sup(k1, k2, k3, g, m, ddmax, theta)
    return rep
