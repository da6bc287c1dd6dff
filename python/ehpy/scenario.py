"""Scenarios: TOML files (or built-in names) validated against the schema of SPEC §8.1.

Every key is optional and defaults reproduce the paper; unknown keys are errors. The
controller's plant model (``[controller.model]``) defaults to the scenario's own plant, so a
later ``replace(**{"plant.m": 12.0})`` or a batch override of ``plant.m`` perturbs the true plant
while the controller keeps its nominal model, as in a robustness study.
"""

from __future__ import annotations

import copy
import math
import re
import sys
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from .errors import ScenarioError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

MODELS = ("servo", "circuit", "pump-fed")


class Num:
    def __init__(self, default: float, *, gt: float | None = None, ge: float | None = None,
                 integer: bool = False, inf: bool = False, choices: tuple[int, ...] | None = None):
        self.default, self.gt, self.ge, self.integer, self.inf, self.choices = default, gt, ge, integer, inf, choices

    def check(self, source: str, key: str, v: Any) -> float:
        kind = "an integer" if self.integer else "a number"
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ScenarioError(source, key, v, f"must be {kind}{self._range()}")
        if self.integer and (isinstance(v, float) and not v.is_integer()):
            raise ScenarioError(source, key, v, f"must be an integer{self._range()}")
        if math.isnan(v) or (math.isinf(v) and not (self.inf and v > 0)):
            raise ScenarioError(source, key, v, f"must be a finite number{self._range()}"
                                + (" (inf = no limit)" if self.inf else ""))
        if self.gt is not None and not v > self.gt:
            raise ScenarioError(source, key, v, f"must be {kind}{self._range()}")
        if self.ge is not None and not v >= self.ge:
            raise ScenarioError(source, key, v, f"must be {kind}{self._range()}")
        if self.choices is not None and v not in self.choices:
            raise ScenarioError(source, key, v, f"must be one of {', '.join(map(str, self.choices))}")
        return int(v) if self.integer else float(v)

    def _range(self) -> str:
        if self.gt is not None:
            return f" > {self.gt:g}"
        if self.ge is not None:
            return f" >= {self.ge:g}"
        return ""


class Text:
    def __init__(self, default: str, choices: tuple[str, ...]):
        self.default, self.choices = default, choices

    def check(self, source: str, key: str, v: Any) -> str:
        if not isinstance(v, str) or v not in self.choices:
            raise ScenarioError(source, key, v, "must be one of " + ", ".join(f'"{c}"' for c in self.choices))
        return v


class Bool:
    def __init__(self, default: bool):
        self.default = default

    def check(self, source: str, key: str, v: Any) -> bool:
        if not isinstance(v, bool):
            raise ScenarioError(source, key, v, "must be true or false")
        return v


class Vec:
    def __init__(self, default: list[float]):
        self.default = default

    def check(self, source: str, key: str, v: Any) -> list[float]:
        n = len(self.default)
        if not isinstance(v, list) or len(v) != n:
            raise ScenarioError(source, key, v, f"must be a list of {n} numbers")
        return [Num(0.0).check(source, f"{key}[{i}]", x) for i, x in enumerate(v)]


class Tbl:
    """A piecewise-linear table {t = [...], <col> = [...]}; a repeated time is a step."""

    def __init__(self, col: str, default: dict[str, list[float]] | None = None):
        self.col, self.default = col, default

    def check(self, source: str, key: str, v: Any) -> dict[str, list[float]]:
        allowed = f"must be a table {{t = [...], {self.col} = [...]}} of equally long number lists, t not decreasing"
        if not isinstance(v, dict) or set(v) != {"t", self.col}:
            raise ScenarioError(source, key, v, allowed)
        t, y = v["t"], v[self.col]
        if not isinstance(t, list) or not isinstance(y, list) or len(t) != len(y) or not t:
            raise ScenarioError(source, key, v, allowed)
        t = [Num(0.0).check(source, f"{key}.t[{i}]", x) for i, x in enumerate(t)]
        y = [Num(0.0).check(source, f"{key}.{self.col}[{i}]", x) for i, x in enumerate(y)]
        if any(b < a for a, b in zip(t, t[1:])):
            raise ScenarioError(source, f"{key}.t", t, "times must not decrease")
        return {"t": t, self.col: y}


PLANT_MODEL = {
    "m": Num(10.0, gt=0), "k": Num(50.0, ge=0), "b": Num(1000.0, ge=0), "ap": Num(4.812e-4, gt=0),
    "beta_e": Num(1.8e9, gt=0), "vt": Num(6.2e-5, gt=0), "ctl": Num(2.48815e-14, ge=0),
    "w": Num(5.2e-3, gt=0), "rho": Num(840.0, gt=0), "cd": Num(0.6, gt=0), "kv": Num(1.33e-5, gt=0),
    "ps": Num(12e6, gt=0),
}

SIGNAL = {"offset": Num(0.0), "amplitude": Num(0.0), "frequency": Num(1.0, ge=0), "phase": Num(0.0),
          "step": Num(0.0), "step_time": Num(0.0, ge=0)}

SERVO_SCHEMA: dict[str, Any] = {
    "model": Text("servo", MODELS),
    "sim": {
        "t_end": Num(2.0, gt=0), "dt": Num(1e-5, gt=0),
        "method": Text("rk4", ("euler", "rk4", "implicit")),
        "save_every": Num(10, gt=0, integer=True), "control_period": Num(0.0, ge=0),
        "t_skip": Num(0.5, ge=0),
        # run even when the step-size guidance (ehpy.guidance) finds dt unstable
        "force": Bool(False),
    },
    "plant": {**PLANT_MODEL, "u_max": Num(math.inf, gt=0, inf=True), "valve_tau": Num(0.0, ge=0),
              "x0": Vec([0.0, 0.0, 0.0])},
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
    "noise": {"position_std": Num(0.0, ge=0), "position_bound": Num(0.0, ge=0),
              "seed": Num(0, ge=0, integer=True)},
    "pump": {"c2": Num(1e-3 / 12e6, gt=0), "vs": Num(1e-3, ge=0), "beta": Num(1.8e9, gt=0),
             "q_scale": Num(1.0, ge=0), "flow": Tbl("q", {"t": [0.0], "q": [1e-3]})},
}

# keys that only Python reads (never sent to the Rust core)
PYTHON_KEYS = ("sim.force",)
TEXT_KEYS = ("model", "sim.method", "controller.kind", "controller.velocity", "controller.supply", "reference.kind")
TABLE_KEYS = {"reference.table": "y", "controller.u": "u", "pump.flow": "q"}


def _resolve_section(schema: Mapping[str, Any], data: Any, source: str, prefix: str) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise ScenarioError(source, prefix, data, "must be a table")
    for k in data:
        if k not in schema:
            allowed = ", ".join(sorted(schema))
            raise ScenarioError(source, f"{prefix}.{k}" if prefix else k, data[k],
                                f"unknown key; allowed here: {allowed}")
    out: dict[str, Any] = {}
    for k, spec in schema.items():
        key = f"{prefix}.{k}" if prefix else k
        if isinstance(spec, dict):
            out[k] = _resolve_section(spec, data.get(k, {}), source, key)
        elif k in data:
            out[k] = spec.check(source, key, data[k])
        else:
            out[k] = copy.deepcopy(spec.default)
    return out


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
    return _resolve_section(SERVO_SCHEMA, data, source, "")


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


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        return "inf" if v == math.inf else ("-inf" if v == -math.inf else repr(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else _toml_value(k)


def dumps_toml(data: Mapping[str, Any], inline: tuple[str, ...] = ()) -> str:
    """A small TOML writer for scenario data (tables, arrays of tables, inline tables)."""
    lines: list[str] = []

    def emit(d: Mapping[str, Any], path: list[str]) -> None:
        scalars = [(k, v) for k, v in d.items()
                   if not isinstance(v, dict) or ".".join(path + [k]) in inline or _is_table_value(v)]
        scalars = [(k, v) for k, v in scalars if not (isinstance(v, list) and v and isinstance(v[0], dict))]
        subs = [(k, v) for k, v in d.items() if (k, v) not in scalars and isinstance(v, dict)]
        arrays = [(k, v) for k, v in d.items() if isinstance(v, list) and v and isinstance(v[0], dict)]
        if path and (scalars or not subs):
            lines.append(f"[{'.'.join(map(_toml_key, path))}]")
        for k, v in scalars:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        if scalars or path:
            lines.append("")
        for k, v in subs:
            emit(v, path + [k])
        for k, items in arrays:
            for item in items:
                lines.append(f"[[{'.'.join(map(_toml_key, path + [k]))}]]")
                for kk, vv in item.items():
                    lines.append(f"{_toml_key(kk)} = {_toml_value(vv)}")
                lines.append("")

    emit(data, [])
    return "\n".join(lines).rstrip() + "\n"


def _is_table_value(v: Any) -> bool:
    return isinstance(v, dict) and "t" in v and len(v) == 2 and all(isinstance(x, list) for x in v.values())


def builtin_names() -> list[str]:
    files = resources.files("ehpy").joinpath("scenarios")
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def builtin_text(name: str) -> str:
    if name not in builtin_names():
        raise ScenarioError("", "scenario", name, "no such built-in scenario; built-in: " + ", ".join(builtin_names()))
    return resources.files("ehpy").joinpath("scenarios", f"{name}.toml").read_text()


class Scenario:
    """A validated scenario: ``Scenario.load(path)``, ``Scenario.builtin("paper")``,
    ``sc.replace(**{"plant.m": 12.0})``; ``sc.resolved`` holds every key with its value."""

    def __init__(self, raw: Mapping[str, Any], source: str = "<scenario>"):
        self.source = source
        self.raw: dict[str, Any] = copy.deepcopy(dict(raw))
        model = self.raw.get("model", "servo")
        Text("servo", MODELS).check(source, "model", model)
        self.model: str = model
        if model == "circuit":
            from . import circuit
            self.resolved: dict[str, Any] = circuit.resolve(self.raw, source)
        else:
            self.resolved = _resolve_servo(self.raw, source)
            self._check_core()

    def _check_core(self) -> None:
        from . import _core
        msg = _core.validate_servo(*to_core(self.resolved))
        if msg:
            raise ScenarioError(self.source, "", "", msg)

    @classmethod
    def loads(cls, text: str, source: str = "<string>") -> Scenario:
        try:
            raw = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ScenarioError(source, "", "", f"TOML syntax error: {e}") from None
        return cls(raw, source)

    @classmethod
    def load(cls, path: str | Path) -> Scenario:
        p = Path(path)
        if not p.is_file():
            raise ScenarioError(str(path), "", "", "no such file" if not p.exists() else "not a file")
        try:
            text = p.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise ScenarioError(str(path), "", "", f"cannot read: {e}") from None
        return cls.loads(text, str(path))

    @classmethod
    def builtin(cls, name: str) -> Scenario:
        return cls.loads(builtin_text(name), f"builtin:{name}")

    @classmethod
    def from_arg(cls, arg: str) -> Scenario:
        """A file path, or a built-in name when no such file exists."""
        if Path(arg).exists() or arg.endswith(".toml"):
            return cls.load(arg)
        return cls.builtin(arg)

    def replace(self, **changes: Any) -> Scenario:
        """A copy with dotted keys changed, e.g. ``replace(**{"plant.m": 12.0})``.

        Takes the keys a batch takes: for a circuit also ``cylinder[i].k`` (i from 1) and
        ``pump.q_scale`` (a factor on the flow table), for the servo ``plant.x0_1`` … ``x0_3``."""
        raw = copy.deepcopy(self.raw)
        if self.model != "circuit":
            # pin the controller's model to this scenario's nominal plant before perturbing it
            ctl = raw.setdefault("controller", {})
            ctl["model"] = dict(self.resolved["controller"]["model"])
        for key, value in changes.items():
            if hasattr(value, "item") and callable(value.item):
                value = value.item()  # numpy scalars
            if self.model == "circuit":
                from . import circuit
                circuit.set_key(raw, self.resolved, key, value, self.source)
                continue
            x0 = re.fullmatch(r"plant\.x0_([123])", key)
            if x0:
                plant = raw.setdefault("plant", {})
                plant["x0"] = list(plant.get("x0", self.resolved["plant"]["x0"]))
                plant["x0"][int(x0.group(1)) - 1] = value
                continue
            parts = key.split(".")
            d = raw
            for p in parts[:-1]:
                nxt = d.setdefault(p, {})
                if not isinstance(nxt, dict):
                    raise ScenarioError(self.source, key, value, f"{p} is not a table")
                d = nxt
            d[parts[-1]] = value
        return Scenario(raw, self.source)

    def get(self, key: str) -> Any:
        d: Any = self.resolved
        for p in key.split("."):
            if not isinstance(d, dict) or p not in d:
                raise KeyError(key)
            d = d[p]
        return d

    def to_toml(self) -> str:
        cached = self.__dict__.get("_toml")
        if cached is None:
            cached = self.__dict__["_toml"] = dumps_toml(self.resolved)
        return cached

    def core_args(self) -> tuple[dict[str, float], dict[str, str], dict[str, tuple[list[float], list[float]]]]:
        """The flattened form the core takes (computed once: treat a Scenario as immutable)."""
        cached = self.__dict__.get("_core_args")
        if cached is None:
            cached = self.__dict__["_core_args"] = to_core(self.resolved)
        return cached

    def __repr__(self) -> str:
        return f"Scenario({self.source!r}, model={self.model!r})"
