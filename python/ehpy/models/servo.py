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
from .._core import SERVO_NUMERIC_KEYS, servo_guidance, simulate_servo_batch, validate_servo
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

PLANT_MODEL = {
    "m": Num(10.0, gt=0), "k": Num(50.0, ge=0), "b": Num(1000.0, ge=0), "ap": Num(4.812e-4, gt=0),
    "beta_e": Num(1.8e9, gt=0), "vt": Num(6.2e-5, gt=0), "ctl": Num(2.48815e-14, ge=0),
    "w": Num(5.2e-3, gt=0), "rho": Num(840.0, gt=0), "cd": Num(0.6, gt=0), "kv": Num(1.33e-5, gt=0),
    "ps": Num(12e6, gt=0),
}

SIGNAL = {"offset": Num(0.0), "amplitude": Num(0.0), "frequency": Num(1.0, ge=0), "phase": Num(0.0),
          "step": Num(0.0), "step_time": Num(0.0, ge=0)}

SERVO_SCHEMA: dict[str, Any] = {
    "model": Text("servo", ("servo", "pump-fed")),
    "sim": {
        "t_end": Num(2.0, gt=0), "dt": Num(1e-5, gt=0),
        "method": Text("rk4", ("euler", "rk4", "implicit")),
        "save_every": Num(10, gt=0, integer=True), "control_period": Num(0.0, ge=0),
        "t_skip": Num(0.5, ge=0),
        "delay": Num(0, ge=0, integer=True),
        # run even when the step-size guidance (ehpy.guidance) finds dt unstable
        "force": Bool(False),
    },
    "plant": {**PLANT_MODEL, "u_max": Num(math.inf, gt=0, inf=True), "valve_tau": Num(0.0, ge=0),
              "x0": Vec([0.0, 0.0, 0.0]),
              # the richer plant labs have (docs/model.md "Plants labs have"); each off by default
              "cylinder": Text("load-pressure", ("load-pressure", "two-chamber")),
              "volume": Text("varying", ("varying", "constant")),
              "aa": Num(0.0, ge=0), "ab": Num(0.0, ge=0), "va0": Num(0.0, ge=0), "vb0": Num(0.0, ge=0),
              "pt": Num(0.0, ge=0), "cil": Num(1.65815e-14, ge=0), "cel": Num(1.66e-14, ge=0),
              "pa0": Num(-1.0), "pb0": Num(-1.0),
              "fc": Num(0.0, ge=0), "fs": Num(0.0, ge=0), "vs": Num(1e-3, gt=0), "v_eps": Num(1e-4, gt=0),
              "valve_wn": Num(0.0, ge=0), "valve_zeta": Num(0.7, gt=0), "xv_max": Num(math.inf, gt=0, inf=True),
              "x_min": Num(-math.inf, inf=True, neg_inf=True), "x_max": Num(math.inf, inf=True, neg_inf=True),
              "stop_k": Num(1e9, ge=0), "stop_b": Num(1e5, ge=0), "stop_delta": Num(1e-4, gt=0)},
    "controller": {
        "kind": Text("backstepping-dob", ("backstepping-dob", "backstepping", "pid", "none")),
        "k1": Num(350.0, ge=0), "k2": Num(1700.0, ge=0), "k3": Num(130.0, ge=0), "l0": Num(1490.0, ge=0),
        "l3": Num(0.0, ge=0), "velocity": Text("levant", ("levant", "measured")),
        "levant_order": Num(1, integer=True, choices=(1, 2)), "levant_l": Num(50.0, gt=0),
        "eps": Num(1e-3, gt=0), "supply": Text("nominal", ("nominal", "measured")),
        "kp": Num(5000.0), "ki": Num(2e5), "kd": Num(0.0), "tf": Num(1e-3, gt=0), "kaw": Num(1.0, ge=0),
        "u": Tbl("u", {"t": [0.0], "u": [0.0]}),
        "model": dict(PLANT_MODEL),
    },
    "reference": {
        "kind": Text("sine", ("sine", "smooth-step", "constant", "filtered")),
        "amplitude": Num(0.02), "frequency": Num(0.5, ge=0), "offset": Num(0.0), "phase": Num(0.0),
        "from": Num(0.0), "to": Num(0.01), "t0": Num(0.0, ge=0), "duration": Num(0.5, gt=0),
        "value": Num(0.0), "omega": Num(50.0, gt=0), "table": Tbl("y", {"t": [0.0], "y": [0.0]}),
    },
    "disturbance": {**SIGNAL, "offset": Num(200.0), "amplitude": Num(100.0)},
    "flow_disturbance": dict(SIGNAL),
    "noise": {"position_std": Num(0.0, ge=0), "position_bound": Num(0.0, ge=0), "position_quant": Num(0.0, ge=0),
              "seed": Num(0, ge=0, integer=True)},
    "pump": {"c2": Num(1e-3 / 12e6, gt=0), "vs": Num(1e-3, ge=0), "beta": Num(1.8e9, gt=0),
             "q_scale": Num(1.0, ge=0), "flow": Tbl("q", {"t": [0.0], "q": [1e-3]})},
}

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
        msg = validate_servo(*to_core(resolved))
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
            return Num(0.0)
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

    def plot(self, r: Result, path: str | os.PathLike[str], title: str | None = None) -> None:
        from ..plots.servo import plot_servo  # matplotlib only when a figure is drawn
        plot_servo(r, path, title=title)
