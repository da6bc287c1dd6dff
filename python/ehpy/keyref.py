"""The key reference: every scenario key of every model with its unit, default, allowed values
and meaning, for docs/keys.md and ``ehpy scenarios show NAME --all``. Units and meanings come
from :mod:`ehpy.units`, defaults and bounds from the models' schemas (for the servo, the core's)."""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from typing import Any

from .schema import Text
from .units import DOC

__all__ = ["describe", "drift", "flatten", "load_schemas", "rows"]

SECTIONS_LISTED = {"circuit": {"cylinder": "cylinder[i]"}}


def load_schemas() -> dict[str, Mapping[str, Any]]:
    """{model family: schema}; the only import of the package's schema locations."""
    from .components import COMPONENTS
    from .models.circuit import SCHEMA, VALVE_KEYS
    from .models.network import FLUID, NODE, SIM
    from .models.servo import SERVO_SCHEMA

    circuit = dict(SCHEMA)
    # a [[cylinder]] table may carry its own valve keys (else the [valve] ones)
    circuit["cylinder"] = {**SCHEMA["cylinder"], **{k: ("inherit", SCHEMA["valve"][k]) for k in VALVE_KEYS}}
    node = {**NODE, "beta_e": ("inherit", NODE["beta_e"], "fluid.beta_e")}
    out: dict[str, Mapping[str, Any]] = {"servo": SERVO_SCHEMA, "circuit": circuit, "network": {
        "model": Text("network", ("network",)), "sim": SIM, "fluid": FLUID, "node": {"NAME": node},
        "network": {"NAME": {"type": Text("", tuple(COMPONENTS)), "ports": ("ports", "")}}}}
    for typ, comp in COMPONENTS.items():
        ports = ", ".join(f'{p} = "NODE"' for p in comp.ports)
        params: dict[str, Any] = {"ports": ("ports", "{ " + ports + " }")}
        params.update({k: par.schema() for k, par in comp.params.items()})
        out[f"network/{typ}"] = {"network": {"NAME": params}}
    return out


def flatten(family: str, schema: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted key, spec) in schema order; list sections get their ``[i]`` index."""
    rename = SECTIONS_LISTED.get(family, {})
    for k, v in schema.items():
        name = rename.get(k, k) if not prefix else k
        if isinstance(v, Mapping):
            yield from flatten(family, v, prefix + name + ".")
        else:
            yield prefix + name, v


def _g(x: float) -> str:
    if isinstance(x, float) and math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return f"{x:g}"


def describe(spec: Any) -> tuple[str, str]:
    """(default, allowed) of one schema entry, read from the entry itself."""
    if isinstance(spec, tuple) and spec[0] == "ports":
        return "-", "required" + (f": {spec[1]}" if spec[1] else "")
    inherit = isinstance(spec, tuple) and spec[0] == "inherit"
    inherit_from = spec[2] if inherit and len(spec) > 2 else "the [valve] value"
    if inherit:
        spec = spec[1]
    cls = type(spec).__name__
    if cls == "Num":
        default = _g(spec.default)
        kind = "integer" if spec.integer else "number"
        if spec.choices is not None:
            allowed = " or ".join(str(c) for c in spec.choices)
        elif spec.le is not None and spec.ge is not None:
            allowed = f"{kind} from {_g(spec.ge)} to {_g(spec.le)}"
        elif spec.gt is not None:
            allowed = f"{kind} > {_g(spec.gt)}"
        elif spec.ge is not None:
            allowed = f"{kind} ≥ {_g(spec.ge)}"
        else:
            allowed = kind
        if spec.inf:
            allowed += ", or inf"
    elif cls == "Sig":
        default = _g(spec.default)
        bound = spec.value
        allowed = ("number" if bound.gt is None and bound.ge is None else
                   f"number {'>' if bound.gt is not None else '≥'} {_g(bound.gt if bound.gt is not None else bound.ge)}")
        allowed += ", table {t, NAME} or {sine}"
    elif cls == "Text":
        default = f'"{spec.default}"' if spec.default else "required"
        allowed = " | ".join(f'"{c}"' for c in spec.choices)
    elif cls == "Bool":
        default = "true" if spec.default else "false"
        allowed = "true | false"
    elif cls == "Vec":
        default = "[" + ", ".join(_g(x) for x in spec.default) + "]"
        allowed = f"{len(spec.default)} numbers"
    elif cls == "Tbl":
        d = spec.default or {}
        default = "{" + ", ".join(f"{k} = [{', '.join(_g(x) for x in v)}]" for k, v in d.items()) + "}"
        allowed = f"table {{t, {spec.col}}}, t not decreasing"
    else:
        raise TypeError(f"unknown schema entry {spec!r}")
    if inherit:
        default = inherit_from
    return default, allowed


def rows(family: str) -> list[tuple[str, str, str, str, str]]:
    """(key, unit, default, allowed, meaning) for every key of one schema."""
    schema = load_schemas()[family]
    doc = DOC[family]
    out = []
    for key, spec in flatten(family, schema):
        unit, meaning = doc[key]
        default, allowed = describe(spec)
        if key.startswith("controller.model."):
            default = f"plant.{key.rsplit('.', 1)[1]}"
        out.append((key, unit, default, allowed, meaning))
    return out


def drift() -> list[str]:
    """Schema keys without a DOC entry, and DOC entries the schema no longer has."""
    problems = []
    for family, schema in load_schemas().items():
        keys = [k for k, _ in flatten(family, schema)]
        problems += [f"{family} key {k!r} has no unit/meaning entry in ehpy/units.py"
                     for k in keys if k not in DOC[family]]
        problems += [f"{family} key {k!r} is documented in ehpy/units.py but not in the schema"
                     for k in DOC[family] if k not in keys]
    return problems
