"""Networks: the user's own hydraulic system, components joined at named nodes (docs/networks.md).

A network scenario (every key but the components' ``type`` and ``ports`` optional)::

    model = "network"
    [fluid]              # beta_e, rho, p_ref
    [sim]                # dt, t_end, method ("euler" | "rk4"), save_every, t_skip, p_min, p_max, force
    [node.P]             # a hydraulic node: volume, p0, beta_e (default fluid.beta_e)
    [node.T]
    pressure = 0.0       # a fixed node (a tank, a supply): a number, a table or a sine
    [network.V]          # a component: its type, its ports joined to nodes, its parameters
    type = "orifice"
    ports = { a = "P", b = "T" }
    area = { t = [0.0, 0.1], a = [0.0, 1e-5] }

The component types, their ports and parameters are one table, :data:`ehpy.components.COMPONENTS`.
Mechanical nodes (a cylinder's ``rod``, a mass's ``body``, a motor's ``shaft``) are the names
mechanical ports join; a ``mass`` (or a ``rod``) on each translational one and an ``inertia`` on
each rotational one carries its states. A hydraulic node without volume whose components bring
none (no cylinder chamber, no spring-piston, no line end) is algebraic: its pressure solves
the flow balance at every evaluation.

The front validates the scenario, compiles it to a plan (a plain dict: nodes, mechanical nodes,
components with node indices, numbers and signals) and hands that to the core
(``network_check``, ``network_run``, ``network_batch``).

Signals: ``p_<node>`` (every hydraulic node), ``x_<m>``, ``v_<m>`` (every translational mechanical
node), then each component's own (:data:`ehpy.components.COMPONENTS`): ``q_<component>`` (two-port
flows, positive from the first port to the second), ``q_<valve>_A``, ``q_<valve>_B``, ``xv_<valve>``,
``u_<valve>``, a spring-piston's ``x_``, an actuator's ``x3_``, a rod's ``z_``, ``theta_``, an
accumulator's ``vf_``, a compensated pump's ``d_``, …; ``theta_<m>``, ``omega_<m>`` for a
rotational node. Metrics (over t ≥ t_skip, on the
saved samples): ``status``, ``t_stop``, ``max_p_<node>``, ``min_p_<node>``, ``final_p_<node>``,
``max_x_<m>``, ``min_x_<m>``, ``final_x_<m>``, ``max_abs_v_<m>``.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from collections.abc import Mapping
from typing import Any, Callable

import numpy as np

from .. import _core
from ..components import COMPONENTS, HYDRAULIC, ROTATION, TRANSLATION, Component, mech_nodes, node_kinds
from ..errors import ScenarioError
from ..result import BatchResult, Result
from ..schema import Bool, Num, Sig, Text, did_you_mean, resolve_section
from ..status import INVALID
from ..status import NETWORK as NETWORK_STATUS
from .base import Model, Scenario, set_dotted

__all__ = ["FLUID", "NETWORK", "NODE", "SIM", "NetworkModel", "NetworkWarning", "compile_plan", "metric_names",
           "signal_names"]

FLUID: dict[str, Any] = {"beta_e": Num(1.8e9, gt=0), "rho": Num(840.0, gt=0), "p_ref": Num(0.0)}
SIM: dict[str, Any] = {
    "t_end": Num(0.1, gt=0), "dt": Num(1e-5, gt=0), "method": Text("rk4", ("euler", "rk4")),
    "save_every": Num(10, gt=0, integer=True), "t_skip": Num(0.0, ge=0),
    # default: -0.05 and 1.05 × the highest fixed, initial or set pressure (none > 0: no bound)
    "p_min": Num(-math.inf, neg_inf=True, inf=True), "p_max": Num(math.inf, inf=True, neg_inf=True),
    "force": Bool(False),
}
NODE: dict[str, Any] = {"volume": Num(0.0, ge=0), "p0": Num(0.0), "beta_e": Num(1.8e9, gt=0),
                        "pressure": Sig(0.0, Num(0.0))}
TOP = ("model", "sim", "fluid", "node", "network")
NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")
# relative tolerances of "t_end is a multiple of dt"; the most steps a run may take
MULTIPLE_TOL = 1e-6
MAX_STEPS = 1e10
RANGE_MARGIN = 0.05


class NetworkWarning(UserWarning):
    """A network that runs but is probably not what was meant (a node joined by one connection)."""


def _names(source: str, key: str, data: Any, what: str) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise ScenarioError(source, key, data, f"must be a table of {what} tables ([{key}.NAME])")
    for name, v in data.items():
        if not NAME.fullmatch(name):
            raise ScenarioError(source, f"{key}.{name}", v, "a name is a letter followed by letters, digits or _")
        if not isinstance(v, dict):
            raise ScenarioError(source, f"{key}.{name}", v, f"must be a table ([{key}.{name}])")
    return data


def _nodes(source: str, data: Any) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for name, d in _names(source, "node", data, "node").items():
        for k in d:
            if k not in NODE:
                raise ScenarioError(source, f"node.{name}.{k}", d[k], "unknown key"
                                    + (did_you_mean(k, NODE) or ";") + " allowed: " + ", ".join(NODE))
        if "pressure" in d:
            extra = [k for k in d if k != "pressure"]
            if extra:
                raise ScenarioError(source, f"node.{name}.{extra[0]}", d[extra[0]],
                                    "a node with a fixed pressure takes no volume, p0 or beta_e")
            out[name] = {"pressure": NODE["pressure"].check(source, f"node.{name}.pressure", d["pressure"])}
            continue
        node = {k: NODE[k].check(source, f"node.{name}.{k}", d.get(k, NODE[k].default))
                for k in ("volume", "p0")}
        if "beta_e" in d:  # absent: fluid.beta_e, so that a change of it reaches this node
            node["beta_e"] = NODE["beta_e"].check(source, f"node.{name}.beta_e", d["beta_e"])
        out[name] = node
    return out


def _component(source: str, name: str, d: dict[str, Any]) -> tuple[Component, dict[str, Any]]:
    key = f"network.{name}"
    if "type" not in d:
        raise ScenarioError(source, f"{key}.type", None, "missing; types: " + ", ".join(COMPONENTS))
    typ = d["type"]
    if typ not in COMPONENTS:
        raise ScenarioError(source, f"{key}.type", typ, "unknown component type"
                            + (_suggest(str(typ), COMPONENTS) or ";") + " types: " + ", ".join(COMPONENTS))
    comp = COMPONENTS[typ]
    for k, v in d.items():
        if k not in ("type", "ports") and k not in comp.params:
            raise ScenarioError(source, f"{key}.{k}", v, f"not a parameter of {_a(typ)}"
                                + (_suggest(k, comp.params) or ";") + " parameters: " + ", ".join(comp.params))
    ports = d.get("ports")
    if not isinstance(ports, dict):
        raise ScenarioError(source, f"{key}.ports", ports, "must be a table { " + ", ".join(
            f'{p} = "NODE"' for p in comp.ports) + " }")
    for p, node in ports.items():
        if p not in comp.ports:
            raise ScenarioError(source, f"{key}.ports.{p}", node, f"not a port of {_a(typ)}"
                                + (_suggest(p, comp.ports) or ";") + " ports: " + ", ".join(comp.ports))
        if not isinstance(node, str) or not NAME.fullmatch(node):
            raise ScenarioError(source, f"{key}.ports.{p}", node, "must be the name of a node")
    for p in comp.ports:
        if p not in ports:
            raise ScenarioError(source, f"{key}.ports", ports, f"port {p} left unjoined; {_a(typ)} joins "
                                + ", ".join(comp.ports))
    out: dict[str, Any] = {"type": typ, "ports": {p: ports[p] for p in comp.ports}}
    for k, par in comp.params.items():
        out[k] = par.schema().check(source, f"{key}.{k}", d[k]) if k in d else par.default
    if comp.check is not None:
        bad = comp.check(out)
        if bad is not None:
            raise ScenarioError(source, f"{key}.{bad[0]}", out[bad[0]], bad[1])
    return comp, out


def _a(typ: str) -> str:
    return ("an " if typ[0] in "aeiou" else "a ") + typ


def _suggest(word: str, known: Any) -> str:
    """"; did you mean X?" over a list of names (component, port, node or parameter names)."""
    import difflib
    close = difflib.get_close_matches(word, list(known), n=1, cutoff=0.6)
    if not close:  # a case slip ("p" for "P")
        close = [k for k in known if k.lower() == word.lower()]
    return f"; did you mean {close[0]}?" if close else ""


def _signal_values(v: Any) -> list[float]:
    if isinstance(v, dict) and "sine" in v:
        s = v["sine"]
        return [s["offset"] - abs(s["amplitude"]), s["offset"] + abs(s["amplitude"])]
    if isinstance(v, dict):
        return [float(y) for k, col in v.items() if k != "t" for y in col]
    return [float(v)]


def _signals_of(r: Mapping[str, Any]) -> list[tuple[str, Any]]:
    """(key, signal) of every signal parameter and fixed pressure of a resolved network."""
    out = [(f"node.{n}.pressure", d["pressure"]) for n, d in r["node"].items() if "pressure" in d]
    for c, d in r["network"].items():
        out += [(f"network.{c}.{k}", d[k]) for k, par in COMPONENTS[d["type"]].params.items() if par.signal]
    return out


def resolve(data: Mapping[str, Any], source: str) -> dict[str, Any]:
    """Validates a network scenario (the parsed TOML) and returns it with the defaults filled.

    Raises :class:`ehpy.ScenarioError` naming the source, the key, the value and what is
    allowed; warns (:class:`NetworkWarning`) of a node joined by fewer than two connections."""
    if not isinstance(data, Mapping):
        raise ScenarioError(source, "", data, "a scenario must be a table")
    for k in data:
        if k not in TOP:
            raise ScenarioError(source, k, data[k], "unknown key for a network scenario"
                                + (did_you_mean(k, TOP) or ";") + " allowed: " + ", ".join(TOP))
    out: dict[str, Any] = {"model": Text("network", ("network",)).check(source, "model", data.get("model", "network"))}
    raw_sim = data.get("sim", {})
    out["sim"] = resolve_section(SIM, raw_sim, source, "sim")
    out["fluid"] = resolve_section(FLUID, data.get("fluid", {}), source, "fluid")
    out["node"] = _nodes(source, data.get("node", {}))
    comps = _names(source, "network", data.get("network", {}), "component")
    if not comps:
        raise ScenarioError(source, "network", comps, "a network needs components: [network.NAME] with type and "
                            "ports; types: " + ", ".join(COMPONENTS))
    out["network"] = {}
    hyd = out["node"]
    mech: dict[str, str] = {}  # name -> kind
    carriers: dict[str, list[str]] = {}
    joins = {n: 0 for n in hyd}
    for name, d in comps.items():
        comp, resolved = _component(source, name, d)
        for p, node in resolved["ports"].items():
            port = comp.ports[p]
            where = f"network.{name}.ports.{p}"
            if port.kind == HYDRAULIC:
                if node not in hyd:
                    if node in mech:
                        raise ScenarioError(source, where, node, f"is a mechanical node; port {p} of "
                                            f"{_a(resolved['type'])} joins a hydraulic node ([node.NAME])")
                    raise ScenarioError(source, where, node, "no such node" + (_suggest(node, hyd) or ";")
                                        + " nodes: " + (", ".join(hyd) or "none (add [node.NAME] tables)"))
                joins[node] += 1
            else:
                if node in hyd:
                    raise ScenarioError(source, where, node, f"is a hydraulic node; port {p} of "
                                        f"{_a(resolved['type'])} joins a mechanical ({port.kind}) node")
                if mech.setdefault(node, port.kind) != port.kind:
                    raise ScenarioError(source, where, node, f"joins a {mech[node]} node; port {p} is {port.kind}")
                carriers.setdefault(node, [])
                if port.carries:
                    carriers[node].append(name)
        out["network"][name] = resolved
    for m, who in carriers.items():
        if not who:
            others = [x for x in mech if x != m]
            hint = _suggest(m, others)
            body = ("an inertia", "inertia", "shaft") if mech[m] == ROTATION else ("a mass", "mass", "body")
            raise ScenarioError(source, "network", m, f"mechanical node {m} has no body: join {body[0]} to it "
                                f'([network.NAME] type = "{body[1]}", ports = {{ {body[2]} = "{m}" }})'
                                + (f" or fix a misspelt node name{hint}" if hint else ""))
        if len(who) > 1:
            raise ScenarioError(source, f"network.{who[1]}.ports", m, f"mechanical node {m} already has its body "
                                f"({who[0]}); one mass, inertia or rod end per mechanical node")
    for name, d in out["network"].items():
        if d["type"] == "accumulator":
            n = d["ports"]["p"]
            if "pressure" not in hyd[n] and not hyd[n]["volume"] > 0:
                raise ScenarioError(source, f"node.{n}.volume", hyd[n]["volume"], f"an accumulator ({name}) empties "
                                    f"below its precharge, so node {n} needs a volume > 0 of its own")
    _check_determined(out, source)
    _check_names(out, source)
    _check_sim(out, source, "p_min" in raw_sim if isinstance(raw_sim, dict) else False,
               "p_max" in raw_sim if isinstance(raw_sim, dict) else False)
    for n, c in joins.items():
        if c < 2 and "pressure" not in hyd[n]:
            warnings.warn(f"{source}: node {n} is joined by {'only one connection' if c else 'no component'}; "
                          "check the ports that should join it", NetworkWarning, stacklevel=4)
    return out


def _check_names(r: Mapping[str, Any], source: str) -> None:
    """Every signal has its own name (a spring-piston "rod" would record x_rod beside the
    mechanical node rod's)."""
    seen: set[str] = set()
    for s in signal_names(r):
        if s in seen:
            raise ScenarioError(source, "network", s, f"two signals would be named {s}; rename a component or node")
        seen.add(s)


def _check_determined(r: Mapping[str, Any], source: str) -> None:
    """An algebraic node's pressure is fixed by the flows only when a component whose flow
    depends on pressure joins it, through algebraic nodes, to a node with a volume or a fixed
    pressure; else (only flow sources) it has no unique solution."""
    kinds = node_kinds(r)
    near: dict[str, set[str]] = {n: set() for n in r["node"]}
    for d in r["network"].values():
        comp = COMPONENTS[d["type"]]
        if comp.source is not None and comp.source(d):
            continue
        hyd = [n for p, n in d["ports"].items() if comp.ports[p].kind == HYDRAULIC]
        for a in hyd:
            near[a].update(x for x in hyd if x != a)
    for n, k in kinds.items():
        if k != "algebraic":
            continue
        seen, todo = {n}, [n]
        while todo:
            m = todo.pop()
            if kinds[m] != "algebraic":
                break
            todo += [x for x in near[m] if x not in seen]
            seen.update(near[m])
        else:
            raise ScenarioError(source, f"node.{n}", r["node"][n], "no volume, and only flow sources join it to "
                                "nodes with a pressure: its pressure has no unique solution; give it a volume")


def _check_sim(r: dict[str, Any], source: str, has_min: bool, has_max: bool) -> None:
    from .circuit import off_grid  # one definition of "on the grid" (the core's)
    sim = r["sim"]
    dt, t_end = sim["dt"], sim["t_end"]
    n = t_end / dt
    if abs(n - round(n)) > MULTIPLE_TOL * max(n, 1.0) or round(n) < 1:
        raise ScenarioError(source, "sim.t_end", t_end, f"must be a multiple of sim.dt = {dt!r}")
    if round(n) > MAX_STEPS:
        raise ScenarioError(source, "sim.dt", dt, f"gives {n:.3g} steps to t_end = {t_end!r}: at most 1e10")
    if sim["t_skip"] >= t_end:
        raise ScenarioError(source, "sim.t_skip", sim["t_skip"],
                            f"must be below sim.t_end = {t_end!r} (the metrics are over t >= t_skip)")
    for key, sig in _signals_of(r):
        if isinstance(sig, dict) and "t" in sig:
            bad = off_grid(sig["t"], dt, t_end)
            if bad is not None:
                raise ScenarioError(source, f"{key}.t", bad,
                                    f"breakpoint not on the time grid i·dt (dt = {dt!r}); move it or change sim.dt")
    lo, hi = default_range(_highest(r, {}))
    if not has_min:
        sim["p_min"] = lo
    if not has_max:
        sim["p_max"] = hi
    if not sim["p_min"] < sim["p_max"]:
        raise ScenarioError(source, "sim.p_max", sim["p_max"], f"must be above sim.p_min = {sim['p_min']!r}")


def _range_keys(r: Mapping[str, Any]) -> dict[str, float]:
    """The batch keys the default pressure range depends on, with their values: every initial
    pressure and every set pressure (a relief's p_full, a compensated pump's p_set)."""
    out = {f"node.{n}.p0": float(d["p0"]) for n, d in r["node"].items() if "p0" in d}
    for c, d in r["network"].items():
        out.update({f"network.{c}.{k}": float(d[k]) for k in COMPONENTS[d["type"]].sets})
    return out


def _highest(r: Mapping[str, Any], changed: Mapping[str, float]) -> float:
    """The highest fixed, initial or set pressure, with `changed` over the scenario's values."""
    fixed = [x for key, sig in _signals_of(r) if key.startswith("node.") for x in _signal_values(sig)]
    return max(fixed + [float(changed.get(k, v)) for k, v in _range_keys(r).items()] + [0.0])


def default_range(highest: float) -> tuple[float, float]:
    """The default [sim.p_min, sim.p_max] of a network whose highest pressure is `highest`."""
    if highest > 0:
        return -RANGE_MARGIN * highest, (1 + RANGE_MARGIN) * highest
    return -math.inf, math.inf


def _row_ranges(sc: Scenario, keys: list[str], values: np.ndarray) -> np.ndarray | None:
    """(n, 2) default pressure range of each batch row, as each run alone would get it, or None
    when every row has the scenario's own (the range is given, or no key it depends on varies)."""
    raw_sim = sc.raw.get("sim", {})
    given = [k for k in ("p_min", "p_max") if isinstance(raw_sim, dict) and k in raw_sim]
    deps = _range_keys(sc.resolved)
    cols = [j for j, k in enumerate(keys) if k in deps]
    if len(given) == 2 or not cols:
        return None
    sim = sc.resolved["sim"]
    # the highest pressure of the keys that stay, then of each row's varied ones
    rest = _highest(sc.resolved, {keys[j]: -math.inf for j in cols})
    highest = np.maximum(rest, np.max(values[:, cols], axis=1))
    has = highest > 0
    lo = np.where(has, -RANGE_MARGIN * highest, -math.inf)
    hi = np.where(has, (1 + RANGE_MARGIN) * highest, math.inf)
    if "p_min" in given:
        lo[:] = sim["p_min"]
    if "p_max" in given:
        hi[:] = sim["p_max"]
    return np.column_stack([lo, hi])


def _batch_by_range(plan: dict[str, Any], keys: list[str], values: np.ndarray, threads: int,
                    ranges: np.ndarray | None) -> dict[str, Any]:
    """The core's batch, one call per distinct pressure range of the rows (the plan's range is
    one pair), its outputs put back in row order."""
    run = _core_fn("network_batch")
    if ranges is None or len(values) == 0:
        return dict(run(plan, keys, values, threads))
    pairs, which = np.unique(ranges, axis=0, return_inverse=True)
    which = which.reshape(-1)
    n = len(values)
    out: dict[str, Any] = {}
    for g, (lo, hi) in enumerate(pairs):
        rows = np.flatnonzero(which == g)
        part = dict(plan, sim={**plan["sim"], "p_min": float(lo), "p_max": float(hi)})
        o = run(part, keys, np.ascontiguousarray(values[rows]), threads)
        if not out:
            out = {"t": np.asarray(o["t"]), "message": [""] * n,
                   "signals": {k: np.full((n, *np.asarray(v).shape[1:]), np.nan) for k, v in o["signals"].items()},
                   "status": np.zeros(n, dtype=np.asarray(o["status"]).dtype), "t_stop": np.full(n, np.nan)}
        for k, v in o["signals"].items():
            out["signals"][k][rows] = np.asarray(v)
        out["status"][rows] = np.asarray(o["status"])
        out["t_stop"][rows] = np.asarray(o["t_stop"], dtype=np.float64)
        for i, msg in zip(rows, o["message"]):
            out["message"][int(i)] = msg
    return out


# ----------------------------------------------------------------------------------------------
# the plan: what the core takes

def _signal(v: Any) -> dict[str, Any]:
    if isinstance(v, dict) and "sine" in v:
        return {"kind": "sine", **{k: float(x) for k, x in v["sine"].items()}}
    if isinstance(v, dict):
        col = next(k for k in v if k != "t")
        return {"kind": "table", "t": [float(x) for x in v["t"]], "v": [float(x) for x in v[col]]}
    return {"kind": "const", "value": float(v)}


def compile_plan(resolved: Mapping[str, Any]) -> dict[str, Any]:
    """The core's plan of a resolved network scenario (docs/architecture.md)."""
    fluid = {k: float(v) for k, v in resolved["fluid"].items()}
    kinds = node_kinds(resolved)
    index = {n: i for i, n in enumerate(resolved["node"])}
    mech = mech_nodes(resolved)
    mindex = {m: i for i, m in enumerate(mech)}
    nodes = []
    for n, d in resolved["node"].items():
        fixed = kinds[n] == "fixed"
        nodes.append({"name": n, "kind": kinds[n], "volume": 0.0 if fixed else float(d["volume"]),
                      "p0": 0.0 if fixed else float(d["p0"]), "beta_e": float(d.get("beta_e", fluid["beta_e"])),
                      "pressure": _signal(d["pressure"]) if fixed else None})
    comps = []
    for name, d in resolved["network"].items():
        comp = COMPONENTS[d["type"]]
        ports = {p: (index[node] if comp.ports[p].kind == HYDRAULIC else mindex[node]) for p, node in d["ports"].items()}
        num = {k: float(d[k]) for k, par in comp.params.items() if not par.signal}
        sig = {k: _signal(d[k]) for k, par in comp.params.items() if par.signal}
        comps.append({"name": name, "type": d["type"], "ports": ports, "num": num, "sig": sig})
    sim = resolved["sim"]
    return {"fluid": fluid, "nodes": nodes, "mech": [{"name": m, "kind": k} for m, k in mech.items()],
            "components": comps,
            "sim": {"dt": float(sim["dt"]), "t_end": float(sim["t_end"]), "method": sim["method"],
                    "save_every": int(sim["save_every"]), "t_skip": float(sim["t_skip"]),
                    "p_min": float(sim["p_min"]), "p_max": float(sim["p_max"])}}


def signal_names(resolved: Mapping[str, Any]) -> list[str]:
    """Every signal of a run: node pressures, mechanical states, then each component's own."""
    names = [f"p_{n}" for n in resolved["node"]]
    for m, kind in mech_nodes(resolved).items():
        names += [f"x_{m}", f"v_{m}"] if kind == TRANSLATION else [f"theta_{m}", f"omega_{m}"]
    for c, d in resolved["network"].items():
        names += [s.format(name=c) for s in COMPONENTS[d["type"]].signals]
    return names


def metric_names(resolved: Mapping[str, Any]) -> list[str]:
    """status, t_stop, then per node and mechanical node the extremes and final values."""
    names = ["status", "t_stop"]
    for n in resolved["node"]:
        names += [f"max_p_{n}", f"min_p_{n}", f"final_p_{n}"]
    for m, kind in mech_nodes(resolved).items():
        if kind == TRANSLATION:
            names += [f"max_x_{m}", f"min_x_{m}", f"final_x_{m}", f"max_abs_v_{m}"]
        else:
            assert kind == ROTATION
            names += [f"max_abs_theta_{m}", f"final_theta_{m}", f"max_abs_omega_{m}"]
    return names


def _metrics(resolved: Mapping[str, Any], t: np.ndarray, signals: Mapping[str, np.ndarray],
             status: np.ndarray, t_stop: np.ndarray) -> np.ndarray:
    """(n, M) metrics from (n, T) signals over the saved samples with t >= t_skip (a stopped run:
    those before t_stop)."""
    names = metric_names(resolved)
    n = len(status)
    out = np.full((n, len(names)), np.nan)
    out[:, 0] = status
    out[:, 1] = t_stop
    keep = t >= resolved["sim"]["t_skip"] - 1e-12 * resolved["sim"]["dt"]
    # a stopped run's samples after t_stop are not its own (the core leaves NaN there)
    valid = keep[None, :] & (t[None, :] <= t_stop[:, None] + 1e-12)
    with warnings.catch_warnings(), np.errstate(invalid="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN run gives NaN metrics
        for j, name in enumerate(names[2:], 2):
            kind, _, sig = name.partition("_")
            if sig.startswith("abs_"):
                kind, sig = kind + "_abs", sig[4:]
            a = np.where(valid, signals[sig], np.nan)
            if kind == "max":
                out[:, j] = np.nanmax(a, axis=1)
            elif kind == "min":
                out[:, j] = np.nanmin(a, axis=1)
            elif kind == "max_abs":
                out[:, j] = np.nanmax(np.abs(a), axis=1)
            else:  # final: the last valid sample that is a number (a stopped run's sample at t_stop is not)
                ok = valid & np.isfinite(a)
                last = np.where(ok.any(axis=1), ok.shape[1] - 1 - np.argmax(ok[:, ::-1], axis=1), 0)
                out[:, j] = np.where(ok.any(axis=1), a[np.arange(n), last], np.nan)
    return out


# ----------------------------------------------------------------------------------------------
# keys: network.NAME.PARAM, node.NAME.PARAM, fluid.PARAM

def _parts(key: str) -> list[str]:
    return key.split(".")


def key_spec(resolved: Mapping[str, Any], key: str) -> Num | None:
    p = _parts(key)
    if p[0] == "network" and len(p) == 3 and p[1] in resolved["network"]:
        par = COMPONENTS[resolved["network"][p[1]]["type"]].params.get(p[2])
        return None if par is None else par.spec
    if p[0] == "node" and len(p) == 3 and p[1] in resolved["node"]:
        spec = NODE.get(p[2])
        return spec.value if isinstance(spec, Sig) else spec
    if p[0] in ("fluid", "sim") and len(p) == 2:
        spec = (FLUID if p[0] == "fluid" else SIM).get(p[1])
        return spec if isinstance(spec, Num) else None
    return None


def nominal(resolved: Mapping[str, Any], key: str) -> float:
    p = _parts(key)
    if p[0] == "node" and len(p) == 3 and p[2] == "beta_e" and p[1] in resolved["node"]:
        return float(resolved["node"][p[1]].get("beta_e", resolved["fluid"]["beta_e"]))
    d: Any = resolved
    for x in p:
        if not isinstance(d, dict) or x not in d:
            raise KeyError(key)
        d = d[x]
    if isinstance(d, dict):
        raise KeyError(key)  # a signal that is not a constant
    return float(d)


def batch_keys(resolved: Mapping[str, Any]) -> list[str]:
    """Numeric keys a batch may override: every numeric component parameter (and every signal
    parameter given as a number), the volume / p0 / beta_e of every volume node, and fluid.*.
    (A fixed pressure is no batch key: vary it with single runs or a study of replaced scenarios.)"""
    keys = []
    kinds = node_kinds(resolved)
    for n in resolved["node"]:
        if kinds[n] == "volume":
            keys += [f"node.{n}.{k}" for k in ("volume", "p0", "beta_e")]
    for c, d in resolved["network"].items():
        for k, par in COMPONENTS[d["type"]].params.items():
            if not (par.signal and isinstance(d[k], dict)):
                keys.append(f"network.{c}.{k}")
    keys += [f"fluid.{k}" for k in FLUID]
    return keys


def core_override_columns(resolved: Mapping[str, Any], overrides: Mapping[str, np.ndarray]
                          ) -> tuple[list[str], list[np.ndarray]]:
    """The core's keys and columns for scenario-level overrides: fluid.beta_e also reaches
    every node without its own beta_e (nor an override of it), as resolution gives it."""
    keys, cols = [], []
    for k, a in overrides.items():
        keys.append(k)
        cols.append(a)
        if k == "fluid.beta_e":
            for n, d in resolved["node"].items():
                nk = f"node.{n}.beta_e"
                if "pressure" not in d and "beta_e" not in d and nk not in overrides:
                    keys.append(nk)
                    cols.append(a)
    return keys, cols


def _core_fn(name: str) -> Any:
    fn = getattr(_core, name, None)
    if fn is None:
        raise ScenarioError("", "model", "network", f"this build of ehpy's core has no {name}; rebuild the core")
    return fn


class NetworkModel(Model):
    """``network``: components joined at nodes; no controller, no noise."""

    name = "network"
    statuses = NETWORK_STATUS
    has_controller = False
    noisy = False
    noun = "network"
    study_figures = "signals"

    def resolve(self, raw: Mapping[str, Any], source: str) -> dict[str, Any]:
        resolved = resolve(raw, source)
        try:  # what only the core can tell (a unique solution of the algebraic nodes)
            _core_fn("network_check")(compile_plan(resolved))
        except ValueError as e:
            raise ScenarioError(source, "", "", str(e)) from None
        return resolved

    def set_key(self, raw: dict[str, Any], resolved: Mapping[str, Any], key: str, value: Any,
                source: str) -> None:
        p = _parts(key)
        if p[0] == "network" and len(p) >= 2 and p[1] not in resolved["network"]:
            raise ScenarioError(source, key, value, "no such component" + (_suggest(p[1], resolved["network"])
                                or ";") + " components: " + ", ".join(resolved["network"]))
        if p[0] == "node" and len(p) >= 2 and p[1] not in resolved["node"]:
            raise ScenarioError(source, key, value, "no such node" + (_suggest(p[1], resolved["node"]) or ";")
                                + " nodes: " + ", ".join(resolved["node"]))
        if (p[0] == "network" and len(p) == 3 and p[2] == "type" and value in COMPONENTS
                and isinstance(raw.get("network", {}).get(p[1]), dict)):
            # a new type keeps the file's parameters: say which the new type lacks, not just the first
            old = raw["network"][p[1]]
            lacks = [k for k in old if k not in ("type", "ports") and k not in COMPONENTS[value].params]
            if lacks:
                raise ScenarioError(source, key, value, f"{_a(value)} has no parameter {', '.join(lacks)} of the "
                                    f"{old.get('type')} it replaces; change the type in the file (parameters of "
                                    f"{_a(value)}: {', '.join(COMPONENTS[value].params)})")
        set_dotted(raw, key, value, source)

    def describe(self, resolved: Mapping[str, Any]) -> str:
        return f"network, {len(resolved['node'])} nodes, {len(resolved['network'])} components"

    def core_args(self, resolved: Mapping[str, Any]) -> Any:
        return compile_plan(resolved)

    def run(self, sc: Scenario) -> Result:
        self.check_fits(sc, 1, True)
        try:
            out = _core_fn("network_run")(sc.core_args())
        except ValueError as e:
            raise ScenarioError(sc.source, "", "", str(e)) from None
        t = np.asarray(out["t"])
        sig = {k: np.asarray(v) for k, v in out["signals"].items()}
        names = self.signal_names(sc.resolved)
        one = {k: (v[0] if v.ndim == 2 else v) for k, v in sig.items()}
        status = np.atleast_1d(np.asarray(out["status"]))
        t_stop = np.atleast_1d(np.asarray(out["t_stop"], dtype=np.float64))
        row = _metrics(sc.resolved, t, {k: v[None, :] for k, v in one.items()}, status, t_stop)[0]
        metrics = {m: float(row[i]) for i, m in enumerate(self.metric_names(sc.resolved))}
        signals = {n: one[n] for n in names}
        return Result(t, signals, metrics, int(status[0]), sc.to_toml(), sc.model, self.statuses)

    def batch(self, sc: Scenario, overrides: dict[str, np.ndarray], n: int, keep: bool, threads: int | None,
              progress: Callable[[int], None] | None, first_index: int) -> BatchResult:
        keys, cols = core_override_columns(sc.resolved, overrides)
        values = np.ascontiguousarray(np.column_stack(cols)) if cols else np.zeros((n, 0))
        # a volume node whose own volume is its only compliance must keep it above 0 (a plan's
        # node kinds are fixed; a single run may make such a node algebraic)
        refused: dict[int, str] = {}
        kinds, plan = node_kinds(sc.resolved), sc.core_args()
        only_volume = {nn for nn, k in kinds.items() if k == "volume" and not _has_compliant_port(sc.resolved, nn)}
        for j, k in enumerate(keys):
            p = _parts(k)
            if p[0] == "node" and p[2] == "volume" and p[1] in only_volume:
                for i in map(int, np.flatnonzero(~(values[:, j] > 0))):
                    refused.setdefault(i, f"{k} = {values[i, j]!r}: must be > 0 in a batch (the node has no other "
                                          "compliance; vary it in single runs to make it algebraic)")
        if refused:
            values = values.copy()
            values[list(refused)] = np.nan
        try:  # each row with the default pressure range it would have alone (status 2)
            out = _batch_by_range(plan, keys, values, int(threads or os.cpu_count() or 1),
                                  _row_ranges(sc, keys, values))
        except ValueError as e:
            raise ScenarioError(sc.source, "", "", str(e)) from None
        if progress is not None:
            progress(n)
        t = np.asarray(out["t"])
        signals = {k: np.asarray(v) for k, v in out["signals"].items()}
        status = np.asarray(out["status"]).astype(np.int64)
        t_stop = np.asarray(out["t_stop"], dtype=np.float64)
        for i in refused:
            status[i] = INVALID
        metrics = _metrics(sc.resolved, t, signals, status, t_stop)
        invalid = [(i, msg) for i, msg in enumerate(out["message"]) if status[i] == INVALID and msg]
        invalid = [(i, m) for i, m in invalid if i not in refused] + sorted(refused.items())
        names = self.signal_names(sc.resolved)
        traj = np.stack([signals[s] for s in names], axis=1) if keep else None
        return BatchResult(overrides, metrics, t if keep else None, traj, invalid, self.metric_names(sc.resolved),
                           names)

    def batch_keys(self, resolved: Mapping[str, Any]) -> list[str]:
        return batch_keys(resolved)

    def metric_names(self, resolved: Mapping[str, Any]) -> list[str]:
        return metric_names(resolved)

    def signal_names(self, resolved: Mapping[str, Any]) -> list[str]:
        return signal_names(resolved)

    def guidance(self, sc: Scenario) -> Mapping[str, Any]:
        # no step-size estimate for networks yet: a dt beyond the method's limit ends the run with
        # status 1 (a non-finite state) and its t_stop
        sim = sc.resolved["sim"]
        return {"method": sim["method"], "dt": sim["dt"], "verdict": "ok", "warnings": [], "modes": [],
                "message": "no step-size estimate for networks (a diverging run ends with status 1)",
                "limits": {m: (math.inf, None) for m in ("euler", "rk4", "implicit")}}

    def written(self, resolved: Mapping[str, Any]) -> Mapping[str, Any]:
        # the default pressure range follows the initial and set pressures: written out, an edit of
        # p0 or a relief's setting would keep the old range (status 2)
        lo, hi = default_range(_highest(resolved, {}))
        sim = {k: v for k, v in resolved["sim"].items()
               if not (k == "p_min" and v == lo) and not (k == "p_max" and v == hi)}
        return {**resolved, "sim": sim}

    def guidance_batch(self, sc: Scenario, overrides: Mapping[str, np.ndarray], n: int,
                       threads: int | None) -> tuple[np.ndarray, np.ndarray]:
        # no estimate (guidance above): every run is "not assessed", never "within its limit"
        return np.full(n, -1, dtype=np.int8), np.full(n, np.nan)

    def key_spec(self, resolved: Mapping[str, Any], key: str) -> Num | None:
        return key_spec(resolved, key)

    def nominal(self, resolved: Mapping[str, Any], key: str) -> float:
        return nominal(resolved, key)

    def checked_alone(self, key: str) -> bool:
        p = _parts(key)
        if p[0] == "fluid":
            return True
        if p[0] == "network" and len(p) == 3:
            return not any(p[2] in c.cross for c in COMPONENTS.values())
        return p[0] == "node" and p[-1] in ("p0", "beta_e", "pressure")

    def envelope_signals(self, resolved: Mapping[str, Any]) -> list[str]:
        return [_headline(resolved)]

    def headline_metrics(self, resolved: Mapping[str, Any]) -> list[str]:
        s = _headline(resolved)
        return [f"max_{s}", f"min_{s}"]

    def plot(self, r: Result, path: str | os.PathLike[str], title: str | None = None) -> None:
        from ..plots.network import plot_network_run  # matplotlib only when a figure is drawn
        plot_network_run(r, path, title=title)


def _has_compliant_port(resolved: Mapping[str, Any], node: str) -> bool:
    for d in resolved["network"].values():
        comp = COMPONENTS[d["type"]]
        if any(comp.ports[p].compliant and n == node for p, n in d["ports"].items()):
            return True
    return False


def _headline(resolved: Mapping[str, Any]) -> str:
    """The first mechanical position, else the first pressure that is not fixed."""
    mech = mech_nodes(resolved)
    for m, kind in mech.items():
        return f"x_{m}" if kind == TRANSLATION else f"theta_{m}"
    kinds = node_kinds(resolved)
    return next((f"p_{n}" for n in resolved["node"] if kinds[n] != "fixed"), f"p_{next(iter(resolved['node']))}")


NETWORK = NetworkModel()
