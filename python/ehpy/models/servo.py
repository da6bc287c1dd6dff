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
from .._core import (
    SERVO_NUMERIC_KEYS,
    servo_guidance,
    servo_guidance_batch,
    servo_schema,
    simulate_servo_batch,
    validate_servo,
)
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


class Core:
    """A core numeric key in a schema below: its default and bound come from the core
    (``_core.servo_schema()``, the bounds its own checks enforce). ``ge`` / ``gt`` declare, beside
    the key, where the front refuses more: a tighter lower bound, never a looser one (an earlier,
    clearer error on a value the model cannot mean; tests/test_front_schema.py checks)."""

    def __init__(self, **bound: float):
        self.bound = bound


# Every core key the tables leave out is added at the end of its section, so a key added in the
# core needs no Python line.
CORE: Any = Core()
CORE_SCHEMA: dict[str, tuple[Any, ...]] = {row[0]: row for row in servo_schema()}


def _core_lower(key: str) -> tuple[float, bool]:
    _, _, lower, inclusive, _, _ = CORE_SCHEMA[key]
    return lower, inclusive


def _pair(key: str) -> str | None:
    """The same key of the other of the plant and the controller's model (``plant.w`` and
    ``controller.model.w``), or None."""
    for a, b in (("plant.", "controller.model."), ("controller.model.", "plant.")):
        if key.startswith(a) and key[len(a):] in PLANT_MODEL and b + key[len(a):] in CORE_SCHEMA:
            return b + key[len(a):]
    return None


def core_num(key: str, front: Mapping[str, float] | None = None) -> Num:
    """The schema entry of a core numeric key: its default and bound from the core, or the
    front's tighter bound ``front``. The plant and the controller's model share one bound per
    key, the tighter of the core's two (the core checks the plant's and the model's apart)."""
    _, default, lower, inclusive, upper, kind = CORE_SCHEMA[key]
    integer = kind == "int"
    if integer and math.isfinite(upper):
        if upper - lower <= 2:  # a small closed range reads as its choices
            return Num(int(default), integer=True, choices=tuple(range(int(lower), int(upper) + 1)))
        return Num(int(default), integer=True, ge=lower, le=upper)
    other = _pair(key)
    if other is not None:
        lo2, inc2 = _core_lower(other)
        if lo2 > lower or (lo2 == lower and inclusive and not inc2):
            lower, inclusive = lo2, inc2
    bound = dict(front) if front else ({} if lower == -math.inf else {"ge" if inclusive else "gt": lower})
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
        entry = d.get(leaf, CORE)
        if isinstance(entry, Core):
            d[leaf] = core_num(key, entry.bound)
    schema["plant"]["x0"] = Vec([CORE_SCHEMA[f"plant.x0_{i}"][1] for i in (1, 2, 3)])
    return schema


# the plant keys the controller's model shares (defaulting to the plant's values)
PLANT_MODEL = dict.fromkeys(("m", "k", "b", "ap", "beta_e", "vt", "ctl", "w", "rho", "cd", "kv", "ps"), CORE)

# What the two-chamber plant reads in place of a load-pressure plant key (docs/model.md): its own
# pair of keys, where a 0 takes the load-pressure key's value times the factor (the core's
# ``chambers()``); a factor None: the key is not read at all. A change of the load-pressure key
# alone then moves nothing (ServoModel.unused), and the linearisation reads the same values.
TWO_CHAMBER_READS: dict[str, tuple[str, tuple[str, str], float | None]] = {
    "ap": ("areas", ("aa", "ab"), 1.0), "vt": ("volumes", ("va0", "vb0"), 0.5), "ctl": ("leakage", ("cil", "cel"), None)}


def two_chamber_value(plant: Mapping[str, Any], key: str) -> float:
    """The value the two-chamber plant uses for ``plant.KEY`` (``aa``: ``plant.aa``, or
    ``plant.ap`` when 0), from a resolved scenario's ``plant`` table."""
    for src, (_, pair, factor) in TWO_CHAMBER_READS.items():
        if key in pair and factor is not None:
            v = float(plant[key])
            return v if v > 0 else factor * float(plant[src])
    return float(plant[key])


SIGNAL = {"offset": CORE, "amplitude": CORE, "frequency": Core(ge=0), "phase": CORE, "step": CORE,
          "step_time": Core(ge=0)}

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
        "kp": CORE, "ki": CORE, "kd": CORE, "tf": CORE, "kaw": Core(ge=0),
        "u": Tbl("u", {"t": [0.0], "u": [0.0]}),
        "model": dict(PLANT_MODEL),
    },
    "reference": {
        "kind": Text("sine", ("sine", "smooth-step", "constant", "filtered")),
        "amplitude": CORE, "frequency": Core(ge=0), "offset": CORE, "phase": CORE,
        "from": CORE, "to": CORE, "t0": Core(ge=0), "duration": CORE,
        "value": CORE, "omega": CORE, "table": Tbl("y", {"t": [0.0], "y": [0.0]}),
    },
    "disturbance": dict(SIGNAL),
    "flow_disturbance": dict(SIGNAL),
    "noise": {"position_std": CORE, "position_bound": CORE, "position_quant": CORE, "seed": CORE},
    "pump": {"c2": CORE, "vs": CORE, "beta": CORE, "q_scale": Core(ge=0), "flow": Tbl("q", {"t": [0.0], "q": [1e-3]})},
})
PLANT_MODEL = {k: SERVO_SCHEMA["plant"][k] for k in PLANT_MODEL}


def _front_bounds() -> dict[str, dict[str, float]]:
    """Where the front's bound is tighter than the core's own (read from the schema above)."""
    out = {}
    for key, (_, _, lower, inclusive, _, _) in CORE_SCHEMA.items():
        spec: Any = SERVO_SCHEMA
        for p in key.split("."):
            spec = spec.get(p) if isinstance(spec, dict) else None
        if not isinstance(spec, Num) or spec.choices is not None:
            continue
        bound = {"gt": spec.gt} if spec.gt is not None else {"ge": spec.ge} if spec.ge is not None else {}
        core = {} if lower == -math.inf else {"ge" if inclusive else "gt": lower}
        if bound != core:
            out[key] = bound
    return out


#: The keys whose front bound is tighter than the core's: declared beside the key (``Core(ge=0)``),
#: or the bound the plant shares with the controller's model.
FRONT_BOUNDS: dict[str, dict[str, float]] = _front_bounds()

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


#: The metrics of an estimate a law without that estimator does not have (docs/metrics.md): left
#: empty (NaN) rather than reported as the error of an estimate that is never made.
OBSERVER_METRICS = {"rms_dhat_err": ("backstepping-dob",)}


def blank_unobserved(resolved: Mapping[str, Any], metrics: np.ndarray) -> np.ndarray:
    """``metrics`` (runs × SERVO_METRICS) with the estimate metrics of a controller that has
    no such estimator set to NaN (``rms_dhat_err`` of a PID, plain backstepping or open loop)."""
    kind = resolved["controller"]["kind"]
    cols = [SERVO_METRICS.index(m) for m, kinds in OBSERVER_METRICS.items() if kind not in kinds]
    if not cols:
        return metrics
    out = np.array(metrics, dtype=np.float64, copy=True)
    out[:, cols] = np.nan
    return out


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
        leaf = key[len("plant."):]
        if not key.startswith("plant.") or leaf not in TWO_CHAMBER_READS:
            return None
        what, (a, b), factor = TWO_CHAMBER_READS[leaf]
        head, tail = "changes nothing: the two-chamber plant's ", f"; the controller's is controller.model.{leaf}"
        if factor is None:
            return head + f"{what} is plant.{a} and plant.{b}" + tail
        if p[a] > 0 and p[b] > 0:
            stand = leaf if factor == 1 else f"{leaf}/{1 / factor:g}"
            return head + f"{what} are plant.{a} and plant.{b} ({stand} only stands in for a 0)" + tail
        return None

    def core_args(self, resolved: Mapping[str, Any]) -> Any:
        return to_core(resolved)

    # a law written in Python (docs/laws.md) runs in the core's stepper (ehpy.law); the Result
    # is built here either way, so both runs have the same signals and metrics
    python_laws = True

    def run(self, sc: Scenario, controller: Any = None) -> Result:
        self.check_fits(sc, 1, True)
        if controller is not None:
            from ..law import run_law
            out = run_law(sc, controller, {}, 1, True, 1, batch=False)
        else:
            numbers, texts, tables = sc.core_args()
            out = simulate_servo_batch(numbers, texts, tables, [], np.zeros((1, 0)), True, 1)
        traj = out["traj"][0]
        names = self.signal_names(sc.resolved)
        signals = {name: traj[i] for i, name in enumerate(SERVO_SIGNALS) if name in names}
        row = blank_unobserved(sc.resolved, out["metrics"])[0]
        metrics = {name: float(row[i]) for i, name in enumerate(SERVO_METRICS)}
        r = Result(out["t"], signals, metrics, int(metrics["status"]), sc.to_toml(), sc.model, self.statuses)
        if controller is not None:
            r.law_signals = out["law_signals"]  # type: ignore[attr-defined]
        return r

    def batch(self, sc: Scenario, overrides: dict[str, np.ndarray], n: int, keep: bool, threads: int | None,
              progress: Callable[[int], None] | None, first_index: int, controller: Any = None) -> BatchResult:
        core: dict[str, np.ndarray] = {}
        for k, v in overrides.items():
            for ck in both_keys(k) or (k,):
                if ck in core:
                    raise ScenarioError(sc.source, k, "override", f"moves {ck}, which is overridden too; keep one")
                core[ck] = v
        if controller is not None:
            from ..law import run_law
            out = run_law(sc, controller, core, n, keep, threads, first_index)
        else:
            numbers, texts, tables = sc.core_args()
            out = simulate_servo_batch(numbers, texts, tables, list(core), columns(core, n), keep, threads,
                                       progress, None, int(first_index))
        names = self.signal_names(sc.resolved)
        traj = out["traj"]
        if traj is not None and len(names) < len(SERVO_SIGNALS):
            traj = traj[:, [i for i, s in enumerate(SERVO_SIGNALS) if s in names]]
        b = BatchResult(overrides, blank_unobserved(sc.resolved, out["metrics"]), out["t"], traj, out["invalid"],
                        SERVO_METRICS, tuple(names))
        if controller is not None:
            b.law_signals = out["law_signals"]  # type: ignore[attr-defined]
        return b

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

    def guidance_batch(self, sc: Scenario, overrides: Mapping[str, np.ndarray], n: int,
                       threads: int | None) -> tuple[np.ndarray, np.ndarray]:
        # in the core, in parallel: a sampled loop's guidance takes milliseconds, as long as a run
        numbers, texts, tables = sc.core_args()
        core: dict[str, np.ndarray] = {}
        for k, v in overrides.items():
            if k != "noise.seed":  # the noise never moves a mode
                for ck in both_keys(k) or (k,):
                    core[ck] = v
        # once per distinct row (a choice, or every sample under one set of gains)
        uniq, inverse = np.unique(columns(core, n), axis=0, return_inverse=True)
        verdict, limit = servo_guidance_batch(numbers, texts, tables, list(core), np.ascontiguousarray(uniq),
                                              threads)
        inverse = inverse.reshape(-1)
        return np.asarray(verdict)[inverse], np.asarray(limit)[inverse]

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
