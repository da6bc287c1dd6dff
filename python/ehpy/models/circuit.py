"""The pump / valve / cylinder / spring circuit (docs/model.md): scenario schema, validation and runs.

A circuit scenario (every key optional; the defaults are the Simulink example data and the
``hydcyl`` inputs)::

    model = "circuit"
    [sim]                # t_end, dt, method ("euler" | "rk4" | "implicit"), save_every, t_skip
                         # (default 0), force (run even if the step-size guidance refuses dt)
    [pump]               # c2, flow = {t = [...], q = [...]}
    [valve]              # cd, rho, c1, area = {t = [...], a = [...]}: shared by every cylinder
    [[cylinder]]         # one table per cylinder: k, ac, v30, beta, p3_0, and optionally its
                         # own cd, rho, c1, area (else the [valve] ones)
    [rod]                # optional (hydrod): m, inertia, length, g; needs exactly two cylinders,
                         # whose pistons drive the rod ends directly (no spring: no k)

A table may also be a single number (a constant). A repeated time in a table is a step; every
breakpoint in (0, t_end] must fall on the time grid i·dt. Cylinders are numbered from 1 in keys
(``cylinder[2].k``), metric names (``final_x_2``) and legends; per-cylinder signals are
(samples × cylinders) arrays whose column ``i - 1`` holds cylinder ``i``.

Signals of a result (docs/metrics.md): ``t``, ``q_pump``, ``p1`` (T,), and ``p2``, ``p3``, ``x``, ``v``,
``q``, ``area`` (T × cylinders); with a rod also ``z``, ``z_dot``, ``theta``, ``theta_dot`` (T,).
Metrics: see :data:`METRIC_DOC`.
"""

from __future__ import annotations

import copy
import math
import os
import re
from collections.abc import Mapping
from typing import Any, Callable

import numpy as np

from .._core import (
    CIRCUIT_CYLINDER_SIGNALS,
    CIRCUIT_ROD_SIGNALS,
    CIRCUIT_SCALAR_SIGNALS,
    circuit_guidance,
    circuit_metric_names,
    simulate_circuit,
    simulate_circuit_batch,
)
from .._toml import dumps as dumps_toml
from ..errors import ScenarioError
from ..result import BatchResult, Result
from ..schema import Bool, Num, Tbl, Text
from ..status import CIRCUIT as CIRCUIT_STATUS
from .base import Model, Scenario, set_dotted

__all__ = [
    "CIRCUIT",
    "METRIC_DOC",
    "SCHEMA",
    "CircuitModel",
    "G",
    "as_network",
    "batch_columns",
    "batch_keys",
    "core_args",
    "off_grid",
    "resolve",
    "simulate",
]

G = 9.81

HYDCYL_FLOW = {"t": [0.0, 0.04, 0.04, 0.05, 0.05], "q": [0.005, 0.005, 0.0, 0.0, 0.005]}
HYDCYL_AREA = {"t": [0.0, 0.1], "a": [0.0, 1e-4]}

SCHEMA: dict[str, Any] = {
    "model": Text("circuit", ("circuit",)),
    "sim": {
        "t_end": Num(0.1, gt=0), "dt": Num(1e-5, gt=0), "method": Text("rk4", ("euler", "rk4", "implicit")),
        "save_every": Num(10, gt=0, integer=True), "t_skip": Num(0.0, ge=0), "force": Bool(False),
    },
    "pump": {"c2": Num(3e-9, gt=0), "flow": Tbl("q", HYDCYL_FLOW)},
    "valve": {"cd": Num(0.61, ge=0), "rho": Num(800.0, gt=0), "c1": Num(2e-8, gt=0), "area": Tbl("a", HYDCYL_AREA)},
    "cylinder": {"k": Num(5e4, gt=0), "ac": Num(1e-3, gt=0), "v30": Num(2.5e-5, gt=0), "beta": Num(7e8, gt=0),
                 "p3_0": Num(0.0, ge=0)},
    "rod": {"m": Num(2500.0, gt=0), "inertia": Num(100.0, gt=0), "length": Num(1.5, gt=0), "g": Num(G)},
}
# keys of [[cylinder]] that default to the [valve] ones
VALVE_KEYS = ("cd", "rho", "c1", "area")

METRIC_DOC = f"""\
status, t_stop      {CIRCUIT_STATUS.doc()} (2: rod model);
                    t_stop is t_end, or when the run stopped
max_p1, min_p1, mean_p1, final_p1   pump pressure over t >= t_skip [Pa]
max_loop_residual   largest relative residual of the algebraic loop at the grid points
max_newton_iterations   of the loop solver (0: one cylinder, closed form)
max_p3_i, final_p3_i, max_x_i, final_x_i, max_abs_v_i   per cylinder i = 1, 2, ...
max_z, min_z, final_z, max_abs_theta, final_theta       with a rod
"""


def _table(source: str, key: str, v: Any, col: str) -> dict[str, list[float]]:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        v = {"t": [0.0], col: [v]}
    tb = Tbl(col).check(source, key, v)
    t = tb["t"]
    for a, b, c in zip(t, t[1:], t[2:]):
        if a == b == c:
            raise ScenarioError(source, f"{key}.t", t, f"a time may appear at most twice (a step); {a} appears more")
    for i, y in enumerate(tb[col]):
        if not y >= 0:
            raise ScenarioError(source, f"{key}.{col}[{i}]", y, "must be >= 0")
    return tb


def _section(source: str, prefix: str, data: Any, schema: Mapping[str, Any], extra: tuple[str, ...] = (),
             fill: bool = True) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise ScenarioError(source, prefix, data, "must be a table")
    allowed = tuple(schema) + extra
    for k in data:
        if k not in allowed:
            raise ScenarioError(source, f"{prefix}.{k}", data[k], "unknown key; allowed here: " + ", ".join(allowed))
    out: dict[str, Any] = {}
    for k, spec in schema.items():
        key = f"{prefix}.{k}"
        if k in data:
            out[k] = (_table(source, key, data[k], spec.col) if isinstance(spec, Tbl)
                      else spec.check(source, key, data[k]))
        elif fill:
            out[k] = copy.deepcopy(spec.default)
    return out


# relative tolerances of "on the time grid" (as the Rust core checks a breakpoint) and of
# "t_end is a multiple of dt"; the most steps a run may take
OFF_GRID_TOL = 1e-7
MULTIPLE_TOL = 1e-6
MAX_STEPS = 1e10


def _e(x: float) -> str:
    """1e10 rather than 1e+10."""
    m, _, ex = f"{x:.0e}".partition("e")
    return f"{m}e{int(ex)}"


def off_grid(times: list[float], dt: float, t_end: float) -> float | None:
    """The first breakpoint in (0, t_end] that is not on the grid i·dt (as the Rust core checks)."""
    for t in times:
        if 0 < t <= t_end:
            k = t / dt
            if abs(k - round(k)) > OFF_GRID_TOL * max(abs(k), 1.0):
                return t
    return None


def resolve(data: Mapping[str, Any], source: str) -> dict[str, Any]:
    """Validates a circuit scenario (the parsed TOML) and returns it with the defaults filled.

    Per-cylinder ``cd``, ``rho``, ``c1``, ``area`` stay absent unless given (absent means the
    ``[valve]`` value), and so does ``p3_0`` with a rod (absent means the rod's holding pressure
    g·m/(2·ac)), so that a later change of ``[valve]`` or ``[rod]`` reaches every cylinder.
    Raises :class:`ehpy.ScenarioError` naming the source, the key, the value and what is allowed.
    """
    if not isinstance(data, Mapping):
        raise ScenarioError(source, "", data, "a scenario must be a table")
    top = ("model", "sim", "pump", "valve", "cylinder", "rod")
    for k in data:
        if k not in top:
            raise ScenarioError(source, k, data[k], "unknown key for a circuit scenario; allowed: " + ", ".join(top))
    out: dict[str, Any] = {"model": SCHEMA["model"].check(source, "model", data.get("model", "circuit"))}
    out["sim"] = _section(source, "sim", data.get("sim", {}), SCHEMA["sim"])
    out["pump"] = _section(source, "pump", data.get("pump", {}), SCHEMA["pump"])
    out["valve"] = _section(source, "valve", data.get("valve", {}), SCHEMA["valve"])
    rod = "rod" in data
    if rod:
        out["rod"] = _section(source, "rod", data["rod"], SCHEMA["rod"])
    cyls = data.get("cylinder", [{}, {}] if rod else [{}])
    if not isinstance(cyls, list) or not cyls or not all(isinstance(c, dict) for c in cyls):
        raise ScenarioError(source, "cylinder", cyls, "must be one or more [[cylinder]] tables")
    cylinders = []
    cyl_schema = dict(SCHEMA["cylinder"])
    valve_schema = {k: SCHEMA["valve"][k] for k in VALVE_KEYS}
    if rod:
        if len(cyls) != 2:
            raise ScenarioError(source, "cylinder", f"{len(cyls)} tables",
                                "a [rod] needs exactly two [[cylinder]] tables (A at -length/2, B at +length/2)")
        del cyl_schema["k"]
    for i, c in enumerate(cyls):
        prefix = f"cylinder[{i + 1}]"
        if rod and "k" in c:
            raise ScenarioError(source, f"{prefix}.k", c["k"],
                                "not used with a [rod]: the pistons drive the rod directly (no spring); remove it")
        own = {k: v for k, v in c.items() if k not in cyl_schema}
        base = _section(source, prefix, {k: v for k, v in c.items() if k in cyl_schema}, cyl_schema)
        if rod and "p3_0" not in c:
            del base["p3_0"]
        base.update(_section(source, prefix, own, valve_schema, extra=tuple(cyl_schema), fill=False))
        cylinders.append(base)
    out["cylinder"] = cylinders
    _check_numerics(out, source)
    return out


def _check_numerics(r: dict[str, Any], source: str) -> None:
    sim = r["sim"]
    dt, t_end = sim["dt"], sim["t_end"]
    n = t_end / dt
    if abs(n - round(n)) > MULTIPLE_TOL * max(n, 1.0) or round(n) < 1:
        raise ScenarioError(source, "sim.t_end", t_end, f"must be a multiple of sim.dt = {dt!r}")
    if round(n) > MAX_STEPS:
        raise ScenarioError(source, "sim.dt", dt, f"gives {n:.3g} steps to t_end = {t_end!r}: at most {_e(MAX_STEPS)}")
    if sim["t_skip"] >= t_end:
        raise ScenarioError(source, "sim.t_skip", sim["t_skip"],
                            f"must be below sim.t_end = {t_end!r} (the metrics are over t >= t_skip)")
    tables = [("pump.flow", r["pump"]["flow"]), ("valve.area", r["valve"]["area"])]
    tables += [(f"cylinder[{i + 1}].area", c["area"]) for i, c in enumerate(r["cylinder"]) if "area" in c]
    for key, tb in tables:
        bad = off_grid(tb["t"], dt, t_end)
        if bad is not None:
            raise ScenarioError(source, f"{key}.t", bad,
                                f"breakpoint not on the time grid i·dt (dt = {dt!r}); move it or change sim.dt")


def core_args(resolved: Mapping[str, Any]) -> tuple[dict[str, float], dict[str, str],
                                                      dict[str, tuple[list[float], list[float]]]]:
    """The core's configuration of a resolved scenario in the servo's convention: flat dotted
    numbers, texts and tables (``sim.dt``, ``sim.method``, ``pump.flow``, ``cylinder[2].k``,
    ``cylinder[1].area``, ``rod.m``, …), every cylinder's valve keys resolved."""
    sim, pump, valve = resolved["sim"], resolved["pump"], resolved["valve"]
    rod = resolved.get("rod")
    numbers: dict[str, float] = {f"sim.{k}": sim[k] for k in ("t_end", "dt", "save_every", "t_skip")}
    numbers["pump.c2"] = pump["c2"]
    tables = {"pump.flow": (list(pump["flow"]["t"]), list(pump["flow"]["q"]))}
    for i, c in enumerate(resolved["cylinder"], 1):
        if "p3_0" in c:
            p3_0 = c["p3_0"]
        else:  # the rod at rest: each piston carries half the weight
            p3_0 = rod["g"] * rod["m"] / (2.0 * c["ac"]) if rod else 0.0
        fields = {"ac": c["ac"], "v30": c["v30"], "beta": c["beta"], "p3_0": float(p3_0),
                  **{k: c.get(k, valve[k]) for k in ("cd", "rho", "c1")}}
        if not rod:  # the rod's pistons have no spring
            fields["k"] = c["k"]
        numbers.update({f"cylinder[{i}].{k}": v for k, v in fields.items()})
        area = c.get("area", valve["area"])
        tables[f"cylinder[{i}].area"] = (list(area["t"]), list(area["a"]))
    if rod:
        numbers.update({f"rod.{k}": v for k, v in rod.items()})
    return numbers, {"sim.method": sim["method"]}, tables


def simulate(resolved: Mapping[str, Any], source: str) -> Any:
    """Runs a resolved circuit scenario in Rust (GIL released) and returns an :class:`ehpy.Result`
    of kind ``"circuit"``."""
    try:
        out = simulate_circuit(*core_args(resolved))
    except ValueError as e:
        raise ScenarioError(source, "", "", str(e)) from None
    t = out.pop("t")
    metrics = {k: float(v) for k, v in out.pop("metrics").items()}
    status = int(out.pop("status"))
    out.pop("t_stop")
    signals = {k: np.asarray(v) for k, v in out.items()}
    return Result(t, signals, metrics, status, dumps_toml(resolved), "circuit", CIRCUIT_STATUS)


def as_network(resolved: Mapping[str, Any]) -> dict[str, Any]:
    """The circuit as a network scenario (``model = "network"``, docs/networks.md): the pump a
    flow source into the algebraic node P1 with its leakage a laminar line to the tank T; per
    cylinder i an orifice P1 → P2_i (algebraic), the line c1 P2_i → P3_i and, without a rod, a
    spring-piston on P3_i (its oil's beta the node's); with a rod, a cylinder whose chamber A is
    P3_i and whose chamber B is open to the tank, at the rod's ends a (cylinder 1) and b.

    Raises :class:`ehpy.ScenarioError` for what a network does not take: per-cylinder densities
    that differ, or ``sim.method = "implicit"``."""
    sim, pump, valve = resolved["sim"], resolved["pump"], resolved["valve"]
    rod = resolved.get("rod")
    if sim["method"] not in ("euler", "rk4"):
        raise ScenarioError("", "sim.method", sim["method"], 'a network runs "euler" or "rk4"')
    rhos = {c.get("rho", valve["rho"]) for c in resolved["cylinder"]}
    if len(rhos) > 1:
        raise ScenarioError("", "cylinder[i].rho", sorted(rhos), "a network has one fluid density")
    numbers, _, _ = core_args(resolved)
    nodes: dict[str, Any] = {"T": {"pressure": 0.0}, "P1": {}}
    net: dict[str, Any] = {
        "pump": {"type": "flow-source", "ports": {"a": "T", "b": "P1"}, "q": dict(pump["flow"])},
        "leak": {"type": "laminar", "ports": {"a": "P1", "b": "T"}, "g": pump["c2"]},
    }
    for i, c in enumerate(resolved["cylinder"], 1):
        nodes[f"P2_{i}"] = {}
        nodes[f"P3_{i}"] = {"p0": numbers[f"cylinder[{i}].p3_0"], "beta_e": c["beta"]}
        net[f"valve_{i}"] = {"type": "orifice", "ports": {"a": "P1", "b": f"P2_{i}"},
                             "cd": c.get("cd", valve["cd"]), "area": dict(c.get("area", valve["area"]))}
        net[f"line_{i}"] = {"type": "laminar", "ports": {"a": f"P2_{i}", "b": f"P3_{i}"},
                            "g": c.get("c1", valve["c1"])}
        if rod:
            net[f"cyl_{i}"] = {"type": "cylinder", "ports": {"A": f"P3_{i}", "B": "T", "rod": "ab"[i - 1]},
                               "aa": c["ac"], "ab": c["ac"], "va0": c["v30"], "vb0": 1.0, "cil": 0.0, "cel": 0.0}
        else:
            net[f"piston_{i}"] = {"type": "spring-piston", "ports": {"p": f"P3_{i}"}, "ac": c["ac"], "k": c["k"],
                                  "v0": c["v30"]}
    if rod:
        net["rod"] = {"type": "rod", "ports": {"a": "a", "b": "b"}, "m": rod["m"], "i": rod["inertia"],
                      "l": rod["length"], "g": rod["g"]}
    return {"model": "network", "fluid": {"rho": rhos.pop()}, "node": nodes, "network": net,
            # a circuit has no pressure range (its status 2 is a chamber emptied)
            "sim": {**{k: sim[k] for k in ("t_end", "dt", "method", "save_every", "t_skip")},
                    "p_min": -math.inf, "p_max": math.inf}}


# numeric keys of a batch (ehcore::circuit_batch); ``pump.q_scale`` is a factor on the pump flow
# table, batch-only (1 = the scenario's flow)
BATCH_CYLINDER_KEYS = ("k", "ac", "v30", "beta", "p3_0", "cd", "rho", "c1")
ROD_KEYS = ("m", "inertia", "length", "g")


def batch_keys(resolved: Mapping[str, Any]) -> list[str]:
    """The override keys a batch over this resolved circuit scenario accepts."""
    rod = "rod" in resolved
    keys = ["pump.c2", "pump.q_scale", "valve.cd", "valve.rho", "valve.c1"]
    for i in range(len(resolved["cylinder"])):
        keys += [f"cylinder[{i + 1}].{f}" for f in BATCH_CYLINDER_KEYS if not (rod and f == "k")]
    if rod:
        keys += [f"rod.{f}" for f in ROD_KEYS]
    keys.append("sim.t_skip")
    return keys


def batch_columns(resolved: Mapping[str, Any], overrides: Mapping[str, np.ndarray]
                  ) -> tuple[list[str], list[np.ndarray]]:
    """The core's keys and columns for scenario-level overrides (keys already checked against
    :func:`batch_keys`), so that run i equals the scenario with those keys set:

    - ``valve.cd`` / ``rho`` / ``c1`` reach only the cylinders that inherit them (no own value in
      the scenario and no ``cylinder[i].*`` override in the batch);
    - with a rod, a cylinder without its own ``p3_0`` gets the holding pressure g·m/(2·ac) of the
      overridden ``rod.g``, ``rod.m``, ``cylinder[i].ac``, as :func:`core_args` computes it.
    """
    cyls = resolved["cylinder"]
    keys: list[str] = []
    cols: list[np.ndarray] = []
    for k, a in overrides.items():
        if k.startswith("valve."):
            f = k.split(".", 1)[1]
            for i, c in enumerate(cyls):
                ck = f"cylinder[{i + 1}].{f}"
                if f not in c and ck not in overrides:
                    keys.append(ck)
                    cols.append(a)
        else:
            keys.append(k)
            cols.append(a)
    rod = resolved.get("rod")
    if rod:
        def val(key: str, nominal: float) -> Any:
            return overrides.get(key, nominal)
        for i, c in enumerate(cyls):
            pk, ak = f"cylinder[{i + 1}].p3_0", f"cylinder[{i + 1}].ac"
            if "p3_0" in c or pk in overrides or not any(k in overrides for k in ("rod.g", "rod.m", ak)):
                continue
            p3 = val("rod.g", rod["g"]) * val("rod.m", rod["m"]) / (2.0 * val(ak, c["ac"]))
            n = len(next(iter(overrides.values())))
            keys.append(pk)
            cols.append(np.broadcast_to(np.asarray(p3, dtype=np.float64), (n,)))
    return keys, cols


# ----------------------------------------------------------------------------------------------
# keys for Scenario.replace and studies (the batch's keys, addressed in a resolved scenario)

_INDEXED = re.compile(r"cylinder\[(\d+)\]\.(\w+)")
Q_SCALE = Num(1.0, ge=0)


def _cylinder(resolved: Mapping[str, Any], key: str, value: Any, source: str) -> tuple[int, str] | None:
    """(zero-based index, field) of an indexed key ``cylinder[i].field``; None for other keys."""
    n = len(resolved["cylinder"])
    m = _INDEXED.fullmatch(key)
    if m is None:
        if key != "cylinder" and key.split(".", 1)[0].startswith("cylinder"):  # "cylinder" = the whole list
            raise ScenarioError(source, key, value, f"address one cylinder as cylinder[i].FIELD with i = 1..{n}")
        return None
    i = int(m.group(1))
    if not 1 <= i <= n:
        raise ScenarioError(source, key, value, f"no such cylinder: the scenario has {n} (cylinder[1] … cylinder[{n}])")
    return i - 1, m.group(2)


def set_key(raw: dict[str, Any], resolved: Mapping[str, Any], key: str, value: Any, source: str) -> None:
    """Sets a dotted key in a circuit scenario's raw data, as a batch override of it would:
    ``cylinder[i].f`` in the i-th [[cylinder]], ``pump.q_scale`` as a factor on the scenario's
    flow table, anything else by its dotted path (checked when the scenario is rebuilt)."""
    at = _cylinder(resolved, key, value, source)
    if at is not None:
        i, f = at
        cyls = raw.setdefault("cylinder", [{} for _ in resolved["cylinder"]])
        cyls[i][f] = value
        return
    if key == "pump.q_scale":
        v = Q_SCALE.check(source, key, value)
        flow = resolved["pump"]["flow"]
        raw.setdefault("pump", {})["flow"] = {"t": list(flow["t"]), "q": [q * v for q in flow["q"]]}
        return
    set_dotted(raw, key, value, source)


def key_spec(resolved: Mapping[str, Any], key: str) -> Num | None:
    """The schema entry (allowed range) of a batch key."""
    if key == "pump.q_scale":
        return Q_SCALE
    at = _cylinder(resolved, key, None, "")
    if at is not None:
        f = at[1]
        spec = SCHEMA["cylinder"].get(f, SCHEMA["valve"].get(f))
    else:
        head, _, f = key.partition(".")
        spec = SCHEMA.get(head, {}).get(f)
    return spec if isinstance(spec, Num) else None


def nominal(resolved: Mapping[str, Any], key: str) -> float:
    """The value of a batch key in a resolved scenario (what a run without that override uses)."""
    if key == "pump.q_scale":
        return 1.0
    at = _cylinder(resolved, key, None, "")
    if at is None:
        head, _, f = key.partition(".")
        return float(resolved[head][f])
    i, f = at
    c = resolved["cylinder"][i]
    if f in c:
        return float(c[f])
    if f == "p3_0":  # a rod's cylinder without its own: the holding pressure (see core_args)
        rod = resolved["rod"]
        return rod["g"] * rod["m"] / (2.0 * c["ac"])
    return float(resolved["valve"][f])


def metric_names(resolved: Mapping[str, Any]) -> list[str]:
    """The metric names of a run, in the core's order (the core's own list)."""
    return list(circuit_metric_names(len(resolved["cylinder"]), "rod" in resolved))


def signal_names(resolved: Mapping[str, Any]) -> list[str]:
    """Signals of a run by one name each: ``q_pump``, ``p1``, per cylinder ``x_1``, ``p3_2``, …
    (``SIGNAL_i`` is column i - 1 of the result's ``SIGNAL``), with a rod ``z`` etc."""
    names = list(CIRCUIT_SCALAR_SIGNALS)
    for s in CIRCUIT_CYLINDER_SIGNALS:
        names += [f"{s}_{i}" for i in range(1, len(resolved["cylinder"]) + 1)]
    if "rod" in resolved:
        names += list(CIRCUIT_ROD_SIGNALS)
    return names


def signal(trajectories: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    """One signal of :func:`signal_names` from a batch's trajectories: (N, T)."""
    m = re.fullmatch(r"(\w+?)_(\d+)", name)
    if m and m.group(1) in trajectories and trajectories[m.group(1)].ndim == 3:
        return trajectories[m.group(1)][:, :, int(m.group(2)) - 1]
    return trajectories[name]


class CircuitModel(Model):
    """``circuit``: pump, valves, cylinders (and a rod); no controller, no noise."""

    name = "circuit"
    statuses = CIRCUIT_STATUS
    has_controller = False
    noisy = False
    noun = "circuit"
    study_figures = "signals"
    # changes_grid: a circuit batch varies no grid key (sim.t_skip only selects samples)

    def resolve(self, raw: Mapping[str, Any], source: str) -> dict[str, Any]:
        return resolve(raw, source)

    def set_key(self, raw: dict[str, Any], resolved: Mapping[str, Any], key: str, value: Any,
                source: str) -> None:
        set_key(raw, resolved, key, value, source)

    def describe(self, resolved: Mapping[str, Any]) -> str:
        return f"circuit, {len(resolved['cylinder'])} cylinders" + (", rod" if "rod" in resolved else "")

    def core_args(self, resolved: Mapping[str, Any]) -> Any:
        return core_args(resolved)

    def run(self, sc: Scenario) -> Result:
        return simulate(sc.resolved, sc.source)

    def batch(self, sc: Scenario, overrides: dict[str, np.ndarray], n: int, keep: bool, threads: int | None,
              progress: Callable[[int], None] | None, first_index: int) -> BatchResult:
        # circuits have no noise: first_index does not matter
        keys, cols = batch_columns(sc.resolved, overrides)
        values = np.ascontiguousarray(np.column_stack(cols)) if cols else np.zeros((n, 0))
        try:
            out = simulate_circuit_batch(*core_args(sc.resolved), keys, values, keep=keep,
                                               threads=threads, progress=progress)
        except ValueError as e:
            raise ScenarioError(sc.source, "", "", str(e)) from None
        b = BatchResult(overrides, out["metrics"], out["t"], out["traj"], out["invalid"], list(out["names"]),
                        tuple(CIRCUIT_SCALAR_SIGNALS))
        if keep:
            # per-cylinder signals (N, T, cylinders), like a single Result's (T, cylinders)
            tc = out["traj_cylinder"]
            for i, name in enumerate(CIRCUIT_CYLINDER_SIGNALS):
                b.trajectories[name] = tc[:, i]
            if out["traj_rod"] is not None:
                for i, name in enumerate(CIRCUIT_ROD_SIGNALS):
                    b.trajectories[name] = out["traj_rod"][:, i, :]
        return b

    def batch_keys(self, resolved: Mapping[str, Any]) -> list[str]:
        return batch_keys(resolved)

    def metric_names(self, resolved: Mapping[str, Any]) -> list[str]:
        return metric_names(resolved)

    def signal_names(self, resolved: Mapping[str, Any]) -> list[str]:
        return signal_names(resolved)

    def signal(self, trajectories: Mapping[str, np.ndarray], name: str) -> np.ndarray:
        return signal(trajectories, name)

    def guidance(self, sc: Scenario) -> Mapping[str, Any]:
        try:
            return circuit_guidance(*sc.core_args())
        except ValueError as e:
            raise ScenarioError(sc.source, "", "", str(e)) from None

    def key_spec(self, resolved: Mapping[str, Any], key: str) -> Num | None:
        return key_spec(resolved, key)

    def nominal(self, resolved: Mapping[str, Any], key: str) -> float:
        return nominal(resolved, key)

    def envelope_signals(self, resolved: Mapping[str, Any]) -> list[str]:
        # p1 and the first cylinder's x (the rod's z)
        return ["p1", "z" if "rod" in resolved else "x_1"]

    def headline_metrics(self, resolved: Mapping[str, Any]) -> list[str]:
        # peak pump pressure and peak travel
        return ["max_p1", "max_z" if "rod" in resolved else "max_x_1"]

    def plot(self, r: Result, path: str | os.PathLike[str], title: str | None = None) -> None:
        from ..plots.circuit import plot_circuit  # matplotlib only when a figure is drawn
        plot_circuit(r, path)


CIRCUIT = CircuitModel()
