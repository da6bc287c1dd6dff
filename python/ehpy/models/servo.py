"""The servo models: the valve-controlled cylinder under a controller (``model = "servo"``) and the
same servo fed by a pump through a supply volume (``model = "pump-fed"``, the ``[pump]`` keys).

Both share one schema (every key optional, the defaults reproduce the paper) and one core entry
(``simulate_servo_batch``); the core reads ``model`` to add the supply pressure state. The
controller's plant model (``[controller.model]``) defaults to the scenario's own plant. Every
later change (``--set``, a study's ``[set]`` and ``[vary]``, ``replace``, batch overrides) of
``plant.m`` perturbs the true plant while the controller keeps its nominal model, as in a
robustness study; ``controller.model.m`` moves the controller's model only, and
``plant+model.m`` moves both (docs/keys.md).
"""

from __future__ import annotations

import copy
import math
import os
import re
from collections.abc import Mapping
from typing import Any, Callable

import numpy as np

from .._core import SERVO_METRICS as _CORE_METRICS
from .._core import SERVO_NUMERIC_KEYS, servo_guidance, servo_schema, simulate_servo_batch, validate_servo
from .._core import SERVO_SIGNALS as _CORE_SIGNALS
from ..errors import ScenarioError
from ..result import BatchResult, Result
from ..schema import Bool, Num, Tbl, Text, Vec, resolve_section
from ..status import SERVO as SERVO_STATUS
from .base import Model, Scenario, columns, set_dotted

__all__ = ["PLANT_MODEL", "SERVO_METRICS", "SERVO_SCHEMA", "SERVO_SIGNALS", "ServoModel", "to_core"]

SERVO_SIGNALS: tuple[str, ...] = tuple(_CORE_SIGNALS)
SERVO_METRICS: tuple[str, ...] = tuple(_CORE_METRICS)
_X0 = re.compile(r"plant\.x0_([123])")
# a change of "plant+model.m" sets plant.m and controller.model.m to the same value
BOTH = "plant+model."


def both_keys(key: str) -> tuple[str, str] | None:
    """The two keys a ``plant+model.X`` key moves, or None for any other key."""
    if key.startswith(BOTH) and key[len(BOTH):] in PLANT_MODEL:
        return f"plant.{key[len(BOTH):]}", f"controller.model.{key[len(BOTH):]}"
    return None

# A numeric key's default and bounds come from the core (``_core.servo_schema()``, the bounds its
# own checks enforce); CORE in a schema below marks such a key, and every core key the tables
# leave out is added at the end of its section, so a key added in the core needs no Python line.
CORE: Any = object()
CORE_SCHEMA: dict[str, tuple[Any, ...]] = {row[0]: row for row in servo_schema()}
# Where the front refuses more than the core (an earlier, clearer error on a value the model
# cannot mean): a tighter lower bound, never a looser one (tests/test_core_exports.py checks).
FRONT_BOUNDS: dict[str, dict[str, float]] = {
    "plant.w": {"gt": 0}, "plant.cd": {"gt": 0}, "plant.kv": {"gt": 0},
    "controller.model.k": {"ge": 0}, "controller.model.b": {"ge": 0}, "controller.model.ctl": {"ge": 0},
    "controller.kaw": {"ge": 0}, "reference.frequency": {"ge": 0}, "reference.t0": {"ge": 0},
    **{f"{s}.{k}": {"ge": 0} for s in ("disturbance", "flow_disturbance") for k in ("frequency", "step_time")},
    "pump.q_scale": {"ge": 0},
}


def core_num(key: str) -> Num:
    """The schema entry of a core numeric key: its default and bound from the core."""
    _, default, lower, inclusive, upper, kind = CORE_SCHEMA[key]
    integer = kind == "int"
    if integer and math.isfinite(upper):
        if upper - lower <= 2:  # a small closed range reads as its choices
            return Num(int(default), integer=True, choices=tuple(range(int(lower), int(upper) + 1)))
        return Num(int(default), integer=True, ge=lower, le=upper)
    bound = FRONT_BOUNDS.get(key) or ({} if lower == -math.inf else {"ge" if inclusive else "gt": lower})
    return Num(int(default) if integer else default, integer=integer, inf=default == math.inf,
               neg_inf=default == -math.inf, **bound)


def _with_core(schema: dict[str, Any]) -> dict[str, Any]:
    for key in CORE_SCHEMA:
        if _X0.fullmatch(key):  # the front's plant.x0 vector
            continue
        *path, leaf = key.split(".")
        d = schema
        for p in path:
            d = d.setdefault(p, {})
        if d.get(leaf, CORE) is CORE:
            d[leaf] = core_num(key)
    schema["plant"]["x0"] = Vec([CORE_SCHEMA[f"plant.x0_{i}"][1] for i in (1, 2, 3)])
    return schema


# the plant keys the controller's model shares (defaulting to the plant's values)
PLANT_MODEL = dict.fromkeys(("m", "k", "b", "ap", "beta_e", "vt", "ctl", "w", "rho", "cd", "kv", "ps"), CORE)

SIGNAL = dict.fromkeys(("offset", "amplitude", "frequency", "phase", "step", "step_time"), CORE)

SERVO_SCHEMA: dict[str, Any] = _with_core({
    "model": Text("servo", ("servo", "pump-fed")),
    "sim": {
        "t_end": CORE, "dt": CORE,
        "method": Text("rk4", ("euler", "rk4", "implicit")),
        "save_every": CORE, "control_period": CORE,
        "t_skip": CORE,
        "delay": CORE,
        # run even when the step-size guidance (ehpy.guidance) finds dt unstable
        "force": Bool(False),
    },
    "plant": {**PLANT_MODEL, "u_max": CORE, "valve_tau": CORE, "x0": CORE,
              # the richer plant labs have (docs/model.md "Plants labs have"); each off by default
              "cylinder": Text("load-pressure", ("load-pressure", "two-chamber")),
              "volume": Text("varying", ("varying", "constant")),
              **dict.fromkeys(("aa", "ab", "va0", "vb0", "pt", "cil", "cel", "pa0", "pb0", "fc", "fs", "vs",
                               "v_eps", "valve_wn", "valve_zeta", "xv_max", "x_min", "x_max", "stop_k",
                               "stop_b", "stop_delta"), CORE)},
    "controller": {
        "kind": Text("backstepping-dob", ("backstepping-dob", "backstepping", "pid", "none")),
        "k1": CORE, "k2": CORE, "k3": CORE, "l0": CORE,
        "l3": CORE, "velocity": Text("levant", ("levant", "measured")),
        "levant_order": CORE, "levant_l": CORE,
        "eps": CORE, "supply": Text("nominal", ("nominal", "measured")),
        "kp": CORE, "ki": CORE, "kd": CORE, "tf": CORE, "kaw": CORE,
        "u": Tbl("u", {"t": [0.0], "u": [0.0]}),
        "model": dict(PLANT_MODEL),
    },
    "reference": {
        "kind": Text("sine", ("sine", "smooth-step", "constant", "filtered")),
        "amplitude": CORE, "frequency": CORE, "offset": CORE, "phase": CORE,
        "from": CORE, "to": CORE, "t0": CORE, "duration": CORE,
        "value": CORE, "omega": CORE, "table": Tbl("y", {"t": [0.0], "y": [0.0]}),
    },
    "disturbance": dict(SIGNAL),
    "flow_disturbance": dict(SIGNAL),
    "noise": {"position_std": CORE, "position_bound": CORE, "position_quant": CORE, "seed": CORE},
    "pump": {"c2": CORE, "vs": CORE, "beta": CORE, "q_scale": CORE, "flow": Tbl("q", {"t": [0.0], "q": [1e-3]})},
})
PLANT_MODEL = {k: SERVO_SCHEMA["plant"][k] for k in PLANT_MODEL}

# keys that only Python reads (never sent to the Rust core)
PYTHON_KEYS = ("sim.force",)
TEXT_KEYS = ("model", "sim.method", "controller.kind", "controller.velocity", "controller.supply", "reference.kind",
             "plant.cylinder", "plant.volume")
# the two-chamber cylinder's chamber pressures: signals of that cylinder only
CHAMBER_SIGNALS = ("pa", "pb")
TABLE_KEYS = {"reference.table": "y", "controller.u": "u", "pump.flow": "q"}


def _resolve_servo(raw: dict[str, Any], source: str) -> dict[str, Any]:
    data = copy.deepcopy(raw)
    # the controller's model defaults to the scenario's own plant
    plant = data.get("plant", {})
    ctl = data.setdefault("controller", {})
    if not isinstance(ctl, dict):
        raise ScenarioError(source, "controller", ctl, "must be a table")
    model = ctl.setdefault("model", {})
    if isinstance(model, dict) and isinstance(plant, dict):
        for k in PLANT_MODEL:
            if k in plant and k not in model:
                model[k] = plant[k]
    return resolve_section(SERVO_SCHEMA, data, source, "")


def _check_times(r: Mapping[str, Any], source: str) -> None:
    """What the schema's ranges cannot see: t_skip against t_end, step times on the grid, a
    table time given at most twice (a step)."""
    from .circuit import off_grid  # one definition of "on the grid" (the core's)
    sim = r["sim"]
    if sim["t_skip"] >= sim["t_end"]:
        raise ScenarioError(source, "sim.t_skip", sim["t_skip"],
                            f"must be below sim.t_end = {sim['t_end']!r} (the metrics are over t >= t_skip)")
    for sec in ("disturbance", "flow_disturbance"):
        d = r[sec]
        if d["step"] != 0 and off_grid([d["step_time"]], sim["dt"], sim["t_end"]) is not None:
            raise ScenarioError(source, f"{sec}.step_time", d["step_time"],
                                f"not on the time grid i·dt (dt = {sim['dt']!r}); move it or change sim.dt")
    for key in TABLE_KEYS:
        sec, _, name = key.partition(".")
        t = r[sec][name]["t"]
        for a, b, c in zip(t, t[1:], t[2:]):
            if a == b == c:
                raise ScenarioError(source, f"{key}.t", t, f"time {a!r} given three times: a step repeats a "
                                    "time once, at most")


def to_core(resolved: Mapping[str, Any]) -> tuple[dict[str, float], dict[str, str], dict[str, tuple[list[float], list[float]]]]:
    """Flattens a resolved servo scenario into numbers, texts and tables for the Rust core."""
    numbers: dict[str, float] = {}
    texts: dict[str, str] = {}
    tables: dict[str, tuple[list[float], list[float]]] = {}

    def walk(d: Mapping[str, Any], prefix: str) -> None:
        for k, v in d.items():
            key = f"{prefix}.{k}" if prefix else k
            if key in PYTHON_KEYS:
                continue
            if key in TABLE_KEYS:
                tables[key] = (list(v["t"]), list(v[TABLE_KEYS[key]]))
            elif key in TEXT_KEYS:
                texts[key] = v
            elif isinstance(v, dict):
                walk(v, key)
            elif key == "plant.x0":
                for i, x in enumerate(v):
                    numbers[f"plant.x0_{i + 1}"] = float(x)
            else:
                numbers[key] = float(v)

    walk(resolved, "")
    return numbers, texts, tables


class ServoModel(Model):
    """``servo`` and ``pump-fed``: one class, two names (the core tells them apart)."""

    statuses = SERVO_STATUS

    def __init__(self, name: str):
        self.name = name

    def resolve(self, raw: Mapping[str, Any], source: str) -> dict[str, Any]:
        resolved = _resolve_servo(dict(raw), source)
        _check_times(resolved, source)
        try:
            msg = validate_servo(*to_core(resolved))
        except ValueError as e:  # a value the core refuses that the schema let through
            raise ScenarioError(source, "", "", str(e)) from None
        if msg:
            raise ScenarioError(source, "", "", msg)
        return resolved

    def pin(self, raw: dict[str, Any], resolved: Mapping[str, Any]) -> None:
        # the controller keeps this scenario's nominal plant while the plant is perturbed
        ctl = raw.setdefault("controller", {})
        ctl["model"] = dict(resolved["controller"]["model"])

    def set_key(self, raw: dict[str, Any], resolved: Mapping[str, Any], key: str, value: Any,
                source: str) -> None:
        both = both_keys(key)
        if both:
            for k in both:
                set_dotted(raw, k, value, source)
            return
        if key.startswith(BOTH):
            raise ScenarioError(source, key, value, "plant+model. takes a key of the controller's model: "
                                + ", ".join(BOTH + k for k in PLANT_MODEL))
        x0 = _X0.fullmatch(key)
        if x0:
            plant = raw.setdefault("plant", {})
            plant["x0"] = list(plant.get("x0", resolved["plant"]["x0"]))
            plant["x0"][int(x0.group(1)) - 1] = value
            return
        set_dotted(raw, key, value, source)

    def unused(self, resolved: Mapping[str, Any], key: str) -> str | None:
        # the two-chamber plant reads its own keys; these of the load-pressure plant it reads
        # at most as defaults (docs/model.md), so a change of them alone moves nothing
        p = resolved["plant"]
        if p["cylinder"] != "two-chamber":
            return None
        head, tail = "changes nothing: the two-chamber plant's ", "; the controller's is controller.model.{k}"
        if key == "plant.ctl":
            return head + "leakage is plant.cil and plant.cel" + tail.format(k="ctl")
        if key == "plant.ap" and p["aa"] > 0 and p["ab"] > 0:
            return head + "areas are plant.aa and plant.ab (ap only stands in for a 0)" + tail.format(k="ap")
        if key == "plant.vt" and p["va0"] > 0 and p["vb0"] > 0:
            return head + "volumes are plant.va0 and plant.vb0 (vt/2 only stands in for a 0)" + tail.format(k="vt")
        return None

    def core_args(self, resolved: Mapping[str, Any]) -> Any:
        return to_core(resolved)

    def run(self, sc: Scenario) -> Result:
        self.check_fits(sc, 1, True)
        numbers, texts, tables = sc.core_args()
        out = simulate_servo_batch(numbers, texts, tables, [], np.zeros((1, 0)), True, 1)
        traj = out["traj"][0]
        names = self.signal_names(sc.resolved)
        signals = {name: traj[i] for i, name in enumerate(SERVO_SIGNALS) if name in names}
        row = out["metrics"][0]
        metrics = {name: float(row[i]) for i, name in enumerate(SERVO_METRICS)}
        return Result(out["t"], signals, metrics, int(metrics["status"]), sc.to_toml(), sc.model, self.statuses)

    def batch(self, sc: Scenario, overrides: dict[str, np.ndarray], n: int, keep: bool, threads: int | None,
              progress: Callable[[int], None] | None, first_index: int) -> BatchResult:
        numbers, texts, tables = sc.core_args()
        core: dict[str, np.ndarray] = {}
        for k, v in overrides.items():
            for ck in both_keys(k) or (k,):
                if ck in core:
                    raise ScenarioError(sc.source, k, "override", f"moves {ck}, which is overridden too; keep one")
                core[ck] = v
        out = simulate_servo_batch(numbers, texts, tables, list(core), columns(core, n), keep, threads,
                                   progress, None, int(first_index))
        names = self.signal_names(sc.resolved)
        traj = out["traj"]
        if traj is not None and len(names) < len(SERVO_SIGNALS):
            traj = traj[:, [i for i, s in enumerate(SERVO_SIGNALS) if s in names]]
        return BatchResult(overrides, out["metrics"], out["t"], traj, out["invalid"], SERVO_METRICS, tuple(names))

    def batch_keys(self, resolved: Mapping[str, Any]) -> list[str]:
        return sorted([*SERVO_NUMERIC_KEYS, *(BOTH + k for k in PLANT_MODEL)])

    def metric_names(self, resolved: Mapping[str, Any]) -> list[str]:
        return list(SERVO_METRICS)

    def signal_names(self, resolved: Mapping[str, Any]) -> list[str]:
        two = resolved.get("plant", {}).get("cylinder") == "two-chamber"
        return [s for s in SERVO_SIGNALS if two or s not in CHAMBER_SIGNALS]

    def guidance(self, sc: Scenario) -> Mapping[str, Any]:
        numbers, texts, tables = sc.core_args()
        return servo_guidance(numbers, texts, tables)

    def key_spec(self, resolved: Mapping[str, Any], key: str) -> Num | None:
        key = (both_keys(key) or (key,))[0]
        if _X0.fullmatch(key):
            return core_num(key)
        d: Any = SERVO_SCHEMA
        for p in key.split("."):
            if not isinstance(d, dict) or p not in d:
                return None
            d = d[p]
        return d if isinstance(d, Num) else None

    def nominal(self, resolved: Mapping[str, Any], key: str) -> float:
        key = (both_keys(key) or (key,))[0]
        m = _X0.fullmatch(key)
        if m:
            return float(resolved["plant"]["x0"][int(m.group(1)) - 1])
        d: Any = resolved
        for p in key.split("."):
            if not isinstance(d, dict) or p not in d:
                raise KeyError(key)
            d = d[p]
        return float(d)

    def default_controllers(self, resolved: Mapping[str, Any]) -> list[str]:
        return [resolved["controller"]["kind"]]

    def envelope_signals(self, resolved: Mapping[str, Any]) -> list[str]:
        return ["e"]

    def study_signals(self, resolved: Mapping[str, Any]) -> list[str]:
        return ["e", "u"]

    def headline_metrics(self, resolved: Mapping[str, Any]) -> list[str]:
        return ["rmse_e", "max_abs_e"]

    def changes_grid(self, key: str) -> bool:
        return key.startswith("sim.") or key == "controller.levant_order"

    def checked_alone(self, key: str) -> bool:
        # the times are checked against each other and the grid (_check_times); the core's
        # own cross-key checks run again on every batch row
        head, _, leaf = key.rpartition(".")
        return not (head == "sim" or leaf.startswith("step"))

    def plot(self, r: Result, path: str | os.PathLike[str], title: str | None = None) -> None:
        from ..plots.servo import plot_servo  # matplotlib only when a figure is drawn
        plot_servo(r, path, title=title)
