"""The components of a network (``model = "network"``, docs/networks.md), in one table.

Each entry of :data:`COMPONENTS` is a component type: its ports in order (a two-port's flow is
positive from its first port to its second), what each port joins (a hydraulic node, or a
translational / rotational mechanical node), and its parameters with unit, meaning, default,
bounds and whether a signal of time may stand for the number. The network model
(:mod:`ehpy.models.network`) validates and compiles scenarios from this table alone, the key
reference (docs/keys.md, ``ehpy scenarios show --all``) prints it, and the core runs the law of
the same name. Adding a component is one entry here plus its law in the core.

This module imports nothing of the models (the unit table reads it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Callable

from .schema import Num, Sig

__all__ = ["COMPONENTS", "HYDRAULIC", "ROTATION", "TRANSLATION", "Component", "Param", "Port", "mech_nodes", "node_kinds"]

HYDRAULIC, TRANSLATION, ROTATION = "hydraulic", "translation", "rotation"
INF = math.inf


@dataclass(frozen=True)
class Port:
    kind: str = HYDRAULIC
    # the component brings volume (compliance) to the node it joins: such a node is never algebraic
    compliant: bool = False
    # a mechanical port whose node this component moves itself (it carries the node's states)
    carries: bool = False


@dataclass(frozen=True)
class Param:
    unit: str
    meaning: str
    spec: Num
    signal: bool = False  # a number, a table or a sine

    @property
    def default(self) -> float:
        return self.spec.default

    def schema(self) -> Num | Sig:
        return Sig(self.spec.default, self.spec) if self.signal else self.spec


@dataclass(frozen=True)
class Component:
    meaning: str
    ports: dict[str, Port]
    params: dict[str, Param]
    # signals of a run besides the nodes', "{name}" the component's name
    signals: tuple[str, ...] = ()
    # checks across parameters: (values) -> (parameter, message) of the first failure, or None
    check: Callable[[Mapping[str, Any]], tuple[str, str] | None] | None = None
    # parameters checked together with others (a batch checks these row by row)
    cross: tuple[str, ...] = field(default=())
    # (values) -> whether its flow is the same at any port pressure (a source): such a
    # component cannot determine an algebraic node's pressure
    source: Callable[[Mapping[str, Any]], bool] | None = None
    # pressure parameters the component holds a node at (a relief's setting): with the fixed and
    # initial pressures they set the default range of status 2 (sim.p_min, sim.p_max)
    sets: tuple[str, ...] = ()


def P(unit: str, meaning: str, default: float, signal: bool = False, **bounds: Any) -> Param:
    inf = bounds.pop("inf", default == INF)
    neg_inf = bounds.pop("neg_inf", default == -INF)
    return Param(unit, meaning, Num(default, inf=inf, neg_inf=neg_inf, **bounds), signal)


def _valve_check(v: Mapping[str, Any]) -> tuple[str, str] | None:
    if v["tau"] > 0 and v["wn"] > 0:
        return "wn", f"a spool is first order (tau = {v['tau']!r}) or second order (wn), not both; set one to 0"
    return None


def _cylinder_check(v: Mapping[str, Any]) -> tuple[str, str] | None:
    if not v["x_min"] < v["x_max"]:
        return "x_max", f"must be above x_min = {v['x_min']!r}"
    if math.isfinite(v["x_min"]) and not v["va0"] + v["aa"] * v["x_min"] > 0:
        return "x_min", (f"empties chamber A there (va0 + aa·x_min = {v['va0'] + v['aa'] * v['x_min']:.3g} m³); "
                         "the volumes must stay > 0 over [x_min, x_max]")
    if math.isfinite(v["x_max"]) and not v["vb0"] - v["ab"] * v["x_max"] > 0:
        return "x_max", (f"empties chamber B there (vb0 − ab·x_max = {v['vb0'] - v['ab'] * v['x_max']:.3g} m³); "
                         "the volumes must stay > 0 over [x_min, x_max]")
    return None


def _band_check(v: Mapping[str, Any]) -> tuple[str, str] | None:
    if not v["p_full"] > v["p_crack"]:
        return "p_full", f"must be above p_crack = {v['p_crack']!r} (the poppet opens over [p_crack, p_full])"
    return None


# the most sections a line takes (more resolve no resonance a step can follow)
MAX_SEGMENTS = 1000


def _line_check(v: Mapping[str, Any]) -> tuple[str, str] | None:
    if v["segments"] > MAX_SEGMENTS:
        return "segments", f"must be an integer from 1 to {MAX_SEGMENTS}"
    return None


# the paper's values where one exists (the servo's defaults), else the circuit's
_KV = P("m/V", "spool position per volt of command", 1.33e-5, ge=0)
_CD = P("-", "discharge coefficient", 0.6, ge=0)
_W = P("m", "area gradient (port width)", 0.0052, ge=0)
_U_MAX = P("V", "command limit: u is clipped to ±u_max (inf: none)", INF, gt=0)
_COMMAND = P("V", "valve command u(t)", 0.0, signal=True)

COMPONENTS: dict[str, Component] = {
    "flow-source": Component(
        "an imposed flow q(t) from a to b (a fixed-displacement pump at a given flow)",
        {"a": Port(), "b": Port()},
        {"q": P("m³/s", "flow from a to b", 0.0, signal=True)},
        ("q_{name}",), source=lambda v: True),
    "pump": Component(
        "a pump: q = d·speed − c_leak·(p_out − p_in), from in to out",
        {"in": Port(), "out": Port()},
        {"d": P("m³/rad", "displacement", 1.6e-6, ge=0),
         "speed": P("rad/s", "shaft speed", 157.0796, signal=True),
         "c_leak": P("m³/(s·Pa)", "leakage coefficient (out to in)", 0.0, ge=0)},
        ("q_{name}",), source=lambda v: v["c_leak"] == 0),
    "orifice": Component(
        "a sharp-edged orifice: q = cd·area·sqrt(2/ρ)·ssqrt(pa − pb), linear below p_lam",
        {"a": Port(), "b": Port()},
        {"cd": _CD,
         "area": P("m²", "opening", 1e-5, signal=True, ge=0),
         "p_lam": P("Pa", "pressure drop below which the flow is laminar (linear); 0: none", 0.0, ge=0)},
        ("q_{name}",)),
    "laminar": Component(
        "a laminar restriction (a line, a leakage): q = g·(pa − pb)",
        {"a": Port(), "b": Port()},
        {"g": P("m³/(s·Pa)", "conductance", 2e-8, ge=0)},
        ("q_{name}",)),
    "servo-valve": Component(
        "a four-edge servo valve (lap, leakage, static / first / second-order spool)",
        {"P": Port(), "T": Port(), "A": Port(), "B": Port()},
        {"kv": _KV, "cd": _CD, "w": _W,
         "lap": P("m", "spool lap: > 0 overlap, < 0 underlap, 0 critical centre", 0.0),
         "g_leak": P("m³/(s·Pa)", "laminar leakage from P to T", 0.0, ge=0),
         "tau": P("s", "first-order spool time constant; 0: none", 0.0, ge=0),
         "wn": P("rad/s", "second-order spool natural frequency; 0: none (excludes tau)", 0.0, ge=0),
         "zeta": P("-", "second-order spool damping ratio", 0.7, gt=0),
         "xv_max": P("m", "spool stroke limit (inf: none)", INF, gt=0),
         "u_max": _U_MAX,
         "command": _COMMAND},
        ("q_{name}_A", "q_{name}_B", "xv_{name}", "u_{name}"),
        _valve_check, ("tau", "wn")),
    "cylinder": Component(
        "a two-chamber cylinder: chambers A (cap) and B (rod), force aa·pA − ab·pB on the rod",
        {"A": Port(compliant=True), "B": Port(compliant=True), "rod": Port(TRANSLATION)},
        {"aa": P("m²", "cap-side piston area", 4.812e-4, gt=0),
         "ab": P("m²", "rod-side piston area", 4.812e-4, gt=0),
         "va0": P("m³", "chamber A volume at x = 0", 3.1e-5, gt=0),
         "vb0": P("m³", "chamber B volume at x = 0", 3.1e-5, gt=0),
         "cil": P("m³/(s·Pa)", "internal leakage A to B", 1.65815e-14, ge=0),
         "cel": P("m³/(s·Pa)", "external leakage of each chamber", 1.66e-14, ge=0),
         "x_min": P("m", "lower end stop (-inf: none)", -INF),
         "x_max": P("m", "upper end stop (inf: none)", INF),
         "stop_k": P("N/m", "end-stop contact stiffness", 1e9, ge=0),
         "stop_b": P("N·s/m", "end-stop contact damping (reached at the depth stop_delta)", 1e5, ge=0),
         "stop_delta": P("m", "penetration over which the end-stop damping is phased in", 1e-4, gt=0)},
        (), _cylinder_check, ("va0", "vb0", "aa", "ab", "x_min", "x_max")),
    "load-pressure-actuator": Component(
        "the paper's lumped valve and symmetric cylinder (state: the load pressure), supplied from P",
        {"P": Port(), "T": Port(), "rod": Port(TRANSLATION)},
        {"ap": P("m²", "piston area", 4.812e-4, gt=0),
         "vt": P("m³", "total volume of both chambers", 6.2e-5, gt=0),
         "ctl": P("m³/(s·Pa)", "total leakage coefficient", 2.48815e-14, ge=0),
         "kv": _KV, "cd": _CD, "w": _W, "u_max": _U_MAX,
         "valve_tau": P("s", "spool time constant; 0: the spool follows u at once", 0.0, ge=0),
         "command": _COMMAND},
        ("q_{name}", "x3_{name}", "xv_{name}", "u_{name}")),
    "spring-piston": Component(
        "a massless spring-loaded piston: volume v0 + ac·x and compliance ac²/k, x = ac·p/k",
        {"p": Port(compliant=True)},
        {"ac": P("m²", "piston area", 1e-3, gt=0),
         "k": P("N/m", "spring stiffness", 5e4, gt=0),
         "v0": P("m³", "volume at x = 0", 2.5e-5, gt=0)},
        ("x_{name}",)),
    "mass": Component(
        "a body on a translational node: m·v' = ΣF + force − b·v − k·x − Fs(v) (Stribeck friction)",
        {"body": Port(TRANSLATION, carries=True)},
        {"m": P("kg", "mass", 10.0, gt=0),
         "b": P("N·s/m", "viscous damping", 1000.0, ge=0),
         "k": P("N/m", "spring to x = 0", 50.0, ge=0),
         "fc": P("N", "Coulomb friction force", 0.0, ge=0),
         "fs": P("N", "static (breakaway) friction force", 0.0, ge=0),
         "vs": P("m/s", "Stribeck velocity", 1e-3, gt=0),
         "v_eps": P("m/s", "smoothing velocity of the friction's sign, tanh(v/v_eps)", 1e-4, gt=0),
         "x0": P("m", "initial position", 0.0),
         "v0": P("m/s", "initial velocity", 0.0),
         "force": P("N", "external force f(t)", 0.0, signal=True)}),
    "rod": Component(
        "a rigid rod (centre z, tilt θ) whose ends a (at z − θ·l/2) and b (z + θ·l/2) are mechanical nodes",
        {"a": Port(TRANSLATION, carries=True), "b": Port(TRANSLATION, carries=True)},
        {"m": P("kg", "rod mass", 2500.0, gt=0),
         "i": P("kg·m²", "moment of inertia about the centre", 100.0, gt=0),
         "l": P("m", "distance between the ends", 1.5, gt=0),
         "g": P("m/s²", "gravity", 9.81)},
        ("z_{name}", "z_dot_{name}", "theta_{name}", "theta_dot_{name}")),
    "relief-valve": Component(
        "a relief valve: a poppet opening over [p_crack, p_full] of pa − pb, q = orifice(area, pa − pb)",
        {"a": Port(), "b": Port()},
        {"p_crack": P("Pa", "pressure drop a − b at which it starts to open", 13e6, ge=0),
         "p_full": P("Pa", "pressure drop a − b at which it is fully open (above p_crack)", 14e6),
         "area_max": P("m²", "fully open area", 2e-5, ge=0),
         "cd": _CD,
         "tau": P("s", "poppet lag: the area follows its static value at first order; 0: none", 0.0, ge=0)},
        ("q_{name}",), _band_check, ("p_crack", "p_full"), sets=("p_full",)),
    "check-valve": Component(
        "a check valve: opens a → b only, over [p_crack, p_full] of pa − pb, plus a laminar leakage",
        {"a": Port(), "b": Port()},
        {"p_crack": P("Pa", "pressure drop a − b at which it starts to open", 5e4, ge=0),
         "p_full": P("Pa", "pressure drop a − b at which it is fully open (above p_crack)", 3e5),
         "area_max": P("m²", "fully open area", 2e-5, ge=0),
         "cd": _CD,
         "g_leak": P("m³/(s·Pa)", "leakage conductance, both ways (0: a tight seat)", 0.0, ge=0)},
        ("q_{name}",), _band_check, ("p_crack", "p_full")),
    "accumulator": Component(
        "a gas-charged accumulator: polytropic gas above the precharge, empty below (absolute: p + fluid.p_ref)",
        {"p": Port(compliant=True)},
        {"v0": P("m³", "total (gas) volume", 1e-3, gt=0),
         "p_pre": P("Pa", "gas precharge pressure (as the node's, relative to fluid.p_ref)", 8.4e6, gt=0),
         "n": P("-", "polytropic exponent (1: isothermal, 1.4: adiabatic)", 1.4, ge=1)},
        ("vf_{name}",)),
    "motor": Component(
        "a hydraulic motor: q = d·ω + c_leak·(pA − pB) from A to B, torque d·(pA − pB) on the shaft",
        {"A": Port(), "B": Port(), "shaft": Port(ROTATION)},
        {"d": P("m³/rad", "displacement", 1.6e-6, gt=0),
         "c_leak": P("m³/(s·Pa)", "leakage coefficient (A to B)", 0.0, ge=0)},
        ("q_{name}",), source=lambda v: v["c_leak"] == 0),
    "inertia": Component(
        "a rotating body on a rotational node: j·ω' = Στ + torque − b·ω − Fs(ω) (Stribeck friction)",
        {"shaft": Port(ROTATION, carries=True)},
        {"j": P("kg·m²", "moment of inertia", 0.05, gt=0),
         "b": P("N·m·s/rad", "viscous friction", 0.01, ge=0),
         "fc": P("N·m", "Coulomb friction torque", 0.0, ge=0),
         "fs": P("N·m", "static (breakaway) friction torque", 0.0, ge=0),
         "vs": P("rad/s", "Stribeck speed", 0.1, gt=0),
         "v_eps": P("rad/s", "smoothing speed of the friction's sign, tanh(ω/v_eps)", 0.01, gt=0),
         "theta0": P("rad", "initial angle", 0.0),
         "omega0": P("rad/s", "initial speed", 0.0),
         "torque": P("N·m", "external torque τ(t) (a load torque is negative)", 0.0, signal=True)}),
    "compensated-pump": Component(
        "a pressure-compensated pump: d = d_max·clamp((p_set − p_out)/p_band, 0, 1), q = d·speed − c_leak·Δp",
        {"in": Port(), "out": Port()},
        {"d_max": P("m³/rad", "full displacement", 1.6e-6, ge=0),
         "speed": P("rad/s", "shaft speed", 157.0796, signal=True),
         "p_set": P("Pa", "outlet pressure at which the displacement reaches zero", 12e6, gt=0),
         "p_band": P("Pa", "pressure band over which the displacement falls from d_max to 0", 5e5, gt=0),
         "c_leak": P("m³/(s·Pa)", "leakage coefficient (out to in)", 0.0, ge=0),
         "tau": P("s", "compensator lag: d follows its static value at first order; 0: none", 0.0, ge=0)},
        ("q_{name}", "d_{name}"), source=lambda v: v["tau"] > 0 and v["c_leak"] == 0, sets=("p_set",)),
    "line": Component(
        "a line: laminar resistance r, inertance l and volume in `segments` sections (l/n·q' = Δp − r/n·q)",
        {"a": Port(compliant=True), "b": Port(compliant=True)},
        {"r": P("Pa·s/m³", "laminar resistance of the whole line (128·μ·L/(π·d⁴))", 8.1e8, ge=0),
         "l": P("kg/m⁴", "inertance of the whole line (ρ·L/A)", 5.4e7, gt=0),
         "volume": P("m³", "volume of the whole line (A·L): half to each end node with one section", 3.9e-4, gt=0),
         "segments": P("-", "lumped sections n (n − 1 inner nodes of volume/n); fixed for a batch", 1, integer=True,
                       ge=1),
         "q0": P("m³/s", "initial flow a → b", 0.0)},
        ("q_{name}",), _line_check, ("segments",), source=lambda v: True),
}


def mech_nodes(resolved: Mapping[str, Any]) -> dict[str, str]:
    """Mechanical node name -> kind ("translation" | "rotation"), in order of first use."""
    out: dict[str, str] = {}
    for d in resolved["network"].values():
        comp = COMPONENTS[d["type"]]
        for p, node in d["ports"].items():
            if comp.ports[p].kind != HYDRAULIC:
                out.setdefault(node, comp.ports[p].kind)
    return out


def node_kinds(resolved: Mapping[str, Any]) -> dict[str, str]:
    """Hydraulic node name -> "fixed" | "volume" | "algebraic" (no compliance of its own or its
    components')."""
    compliant = set()
    for d in resolved["network"].values():
        comp = COMPONENTS[d["type"]]
        compliant.update(node for p, node in d["ports"].items() if comp.ports[p].compliant)
    out = {}
    for n, d in resolved["node"].items():
        if "pressure" in d:
            out[n] = "fixed"
        else:
            out[n] = "volume" if d["volume"] > 0 or n in compliant else "algebraic"
    return out
