"""The scenario-key reference, generated from the package's own schemas at build time.

``load_schemas()`` is the one place that knows where the schemas live. Each key's unit and
meaning come from ``DOC`` below, keyed by the dotted key; the default and the bounds come from
the schema itself. The build fails when a schema key has no ``DOC`` entry, or when ``DOC``
names a key the schema no longer has, so the page cannot drift from the code.

Use in a MyST page::

    ```{ehpy-keys} servo
    ```
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from typing import Any

SECTIONS_LISTED = {"circuit": {"cylinder": "cylinder[i]"}}


def load_schemas() -> dict[str, Mapping[str, Any]]:
    """{model family: schema}; the only import of the package's schema locations."""
    from ehpy.models.circuit import SCHEMA, VALVE_KEYS
    from ehpy.models.servo import SERVO_SCHEMA

    circuit = dict(SCHEMA)
    # a [[cylinder]] table may carry its own valve keys (else the [valve] ones)
    circuit["cylinder"] = {**SCHEMA["cylinder"], **{k: ("inherit", SCHEMA["valve"][k]) for k in VALVE_KEYS}}
    return {"servo": SERVO_SCHEMA, "circuit": circuit}


def flatten(family: str, schema: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted key, spec) in schema order; list sections get their ``[i]`` index."""
    rename = SECTIONS_LISTED.get(family, {})
    for k, v in schema.items():
        name = rename.get(k, k) if not prefix else k
        if isinstance(v, Mapping):
            yield from flatten(family, v, prefix + name + ".")
        else:
            yield prefix + name, v


# (unit, meaning). "-" for no unit.
_PLANT = {
    "m": ("kg", "moving mass (piston and load)"),
    "k": ("N/m", "load spring stiffness"),
    "b": ("N·s/m", "viscous damping"),
    "ap": ("m²", "piston area"),
    "beta_e": ("Pa", "effective bulk modulus of the oil"),
    "vt": ("m³", "total volume of both chambers"),
    "ctl": ("m³/(s·Pa)", "total leakage coefficient (internal plus half the external)"),
    "w": ("m", "area gradient of the valve (port width)"),
    "rho": ("kg/m³", "oil density"),
    "cd": ("-", "discharge coefficient of the valve"),
    "kv": ("m/V", "spool position per unit of control input"),
    "ps": ("Pa", "supply pressure"),
}
_SIGNAL = {
    "offset": ("{u}", "constant part"),
    "amplitude": ("{u}", "amplitude of the sine part"),
    "frequency": ("Hz", "frequency of the sine part"),
    "phase": ("rad", "phase of the sine part"),
    "step": ("{u}", "step added from step_time on"),
    "step_time": ("s", "time of the step"),
}

DOC: dict[str, dict[str, tuple[str, str]]] = {"servo": {}, "circuit": {}}
S = DOC["servo"]
S.update({
    "model": ("-", ('"servo" (constant supply) or "pump-fed" (supply from the [pump] section); '
                   '"circuit" selects the circuit keys below')),
    "sim.t_end": ("s", "end time of the run"),
    "sim.dt": ("s", "integration step; every table breakpoint must be a multiple of it"),
    "sim.method": ("-", "integrator: euler, rk4 or implicit (2-stage SDIRK)"),
    "sim.save_every": ("steps", "store every n-th step (t = 0 included)"),
    "sim.control_period": ("s", ("0: continuous controller; > 0 (a multiple of dt): sampled controller "
                                "and observers, input held between samples")),
    "sim.t_skip": ("s", "metrics are taken over t ≥ t_skip (skips the start-up transient)"),
    "sim.force": ("-", "run even when the step-size guidance finds dt unstable for the method"),
    "plant.u_max": ("V", "input limit: u is clipped to ±u_max (inf: no limit)"),
    "plant.valve_tau": ("s", "spool time constant; 0: the spool follows u at once"),
    "plant.x0": ("m, m/s, Pa", "initial state [x1, x2, x3]"),
    "controller.kind": ("-", ("backstepping-dob (the paper's), backstepping (no observers), pid, "
                             "or none (open loop, u from controller.u)")),
    "controller.k1": ("1/s", "backstepping gain of the position error z1"),
    "controller.k2": ("1/s", "backstepping gain of the velocity error z2"),
    "controller.k3": ("1/s", "backstepping gain of the pressure error z3"),
    "controller.l0": ("1/s", "gain of DOB 1 (force observer)"),
    "controller.l3": ("1/s", "gain of DOB 2 (pressure-equation observer); 0: off"),
    "controller.velocity": ("-", "levant (estimate v from the measured position) or measured (use x2)"),
    "controller.levant_order": ("-", "order of the Levant differentiator, 1 or 2"),
    "controller.levant_l": ("m/s² (order 1), m/s³ (order 2)",
                            "Lipschitz constant: bound on |ÿ| (order 1) or on the jerk (order 2)"),
    "controller.eps": ("-", "floor of the valve head in the law, as a fraction of Ps"),
    "controller.supply": ("-", ("supply pressure the law uses: nominal (controller.model.ps) or "
                               "measured (the pump pressure p1, pump-fed only)")),
    "controller.kp": ("V/m", "PID proportional gain"),
    "controller.ki": ("V/(m·s)", "PID integral gain"),
    "controller.kd": ("V·s/m", "PID derivative gain"),
    "controller.tf": ("s", "PID derivative filter time constant"),
    "controller.kaw": ("-", "PID anti-windup back-calculation gain (relative to ki)"),
    "controller.u": ("s, V", "open-loop input table {t = [...], u = [...]} (kind = none)"),
    "reference.kind": ("-", "sine, smooth-step, constant or filtered"),
    "reference.amplitude": ("m", "sine amplitude"),
    "reference.frequency": ("Hz", "sine frequency"),
    "reference.offset": ("m", "sine offset"),
    "reference.phase": ("rad", "sine phase"),
    "reference.from": ("m", "smooth-step start value"),
    "reference.to": ("m", "smooth-step end value"),
    "reference.t0": ("s", "smooth-step start time"),
    "reference.duration": ("s", "smooth-step duration"),
    "reference.value": ("m", "constant reference value"),
    "reference.omega": ("rad/s", "bandwidth of the 4th-order prefilter (filtered)"),
    "reference.table": ("s, m", ("piecewise-linear table {t = [...], y = [...]} fed through the "
                                "prefilter (filtered)")),
    "noise.position_std": ("m", "standard deviation of Gaussian noise on the measured position"),
    "noise.position_bound": ("m", "half-width of uniform noise on the measured position"),
    "noise.seed": ("-", "seed of the noise; run i of a batch draws from (seed, i)"),
    "pump.c2": ("m³/(s·Pa)", "laminar pump leakage (pump-fed)"),
    "pump.vs": ("m³", "supply volume; > 0 makes p1 a state, 0 an algebraic loop (pump-fed)"),
    "pump.beta": ("Pa", "bulk modulus of the supply volume (pump-fed)"),
    "pump.q_scale": ("-", "factor on the pump flow table (pump-fed)"),
    "pump.flow": ("s, m³/s", "pump flow table {t = [...], q = [...]} (pump-fed)"),
})
for k, (unit, meaning) in _PLANT.items():
    S[f"plant.{k}"] = (unit, f"{meaning} (true plant)")
    S[f"controller.model.{k}"] = (unit, (f"{meaning}, as the controller and observers assume it "
                                        f"(default: plant.{k})"))
for section, u, what in (("disturbance", "N", "load force d(t)"),
                         ("flow_disturbance", "m³/s", "lumped flow disturbance qd(t)")):
    for k, (unit, meaning) in _SIGNAL.items():
        S[f"{section}.{k}"] = (unit.format(u=u), f"{what}: {meaning}")

C = DOC["circuit"]
C.update({
    "model": ("-", '"circuit"'),
    "sim.t_end": ("s", "end time of the run"),
    "sim.dt": ("s", "integration step; every table breakpoint must be a multiple of it"),
    "sim.method": ("-", "integrator: euler, rk4 or implicit (2-stage SDIRK)"),
    "sim.save_every": ("steps", "store every n-th step (t = 0 included)"),
    "sim.t_skip": ("s", "metrics are taken over t ≥ t_skip"),
    "sim.force": ("-", "run even when the step-size guidance finds dt unstable for the method"),
    "pump.c2": ("m³/(s·Pa)", "laminar pump leakage C2"),
    "pump.flow": ("s, m³/s", "pump flow table {t = [...], q = [...]} (or one number)"),
    "valve.cd": ("-", "discharge coefficient of the control valves"),
    "valve.rho": ("kg/m³", "oil density"),
    "valve.c1": ("m³/(s·Pa)", "laminar conductance of the line valve → cylinder"),
    "valve.area": ("s, m²", "valve opening table {t = [...], a = [...]} (or one number)"),
    "cylinder[i].k": ("N/m", "spring stiffness (not with a [rod])"),
    "cylinder[i].ac": ("m²", "piston area"),
    "cylinder[i].v30": ("m³", "chamber volume at x = 0"),
    "cylinder[i].beta": ("Pa", "bulk modulus of the chamber oil"),
    "cylinder[i].p3_0": ("Pa", ("initial chamber pressure (with a [rod]: default the holding pressure "
                               "g·m/(2·ac))")),
    "cylinder[i].cd": ("-", "this cylinder's own valve discharge coefficient"),
    "cylinder[i].rho": ("kg/m³", "this cylinder's own oil density"),
    "cylinder[i].c1": ("m³/(s·Pa)", "this cylinder's own line conductance"),
    "cylinder[i].area": ("s, m²", "this cylinder's own valve opening table"),
    "rod.m": ("kg", "rod mass"),
    "rod.inertia": ("kg·m²", "rod moment of inertia about its centre"),
    "rod.length": ("m", "distance between the two cylinders"),
    "rod.g": ("m/s²", "gravity"),
})


def _g(x: float) -> str:
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    return f"{x:g}"


def describe(spec: Any) -> tuple[str, str]:
    """(default, allowed) of one schema entry, read from the entry itself."""
    inherit = isinstance(spec, tuple) and spec[0] == "inherit"
    if inherit:
        spec = spec[1]
    cls = type(spec).__name__
    if cls == "Num":
        default = _g(spec.default)
        kind = "integer" if spec.integer else "number"
        if spec.choices is not None:
            allowed = " or ".join(str(c) for c in spec.choices)
        elif spec.gt is not None:
            allowed = f"{kind} > {_g(spec.gt)}"
        elif spec.ge is not None:
            allowed = f"{kind} ≥ {_g(spec.ge)}"
        else:
            allowed = kind
        if spec.inf:
            allowed += ", or inf"
    elif cls == "Text":
        default = f'"{spec.default}"'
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
        default = "the [valve] value"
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
        problems += [f"{family} key {k!r} has no unit/meaning entry in docs/_ext/ehpy_keys.py"
                     for k in keys if k not in DOC[family]]
        problems += [f"{family} key {k!r} is documented in docs/_ext/ehpy_keys.py but not in the schema"
                     for k in DOC[family] if k not in keys]
    return problems


def _table(family: str) -> Any:
    """A docutils table node (built directly: the page may be MyST or reST)."""
    from docutils import nodes

    def cell(text: str, literal: bool = False) -> Any:
        para = nodes.paragraph()
        para += nodes.literal(text, text) if literal else nodes.Text(text)
        return nodes.entry("", para)

    header = ("key", "unit", "default", "allowed", "meaning")
    widths = (20, 10, 14, 16, 40)
    table = nodes.table(classes=["ehpy-keys"])
    group = nodes.tgroup(cols=len(header))
    table += group
    group.extend(nodes.colspec(colwidth=w) for w in widths)
    head = nodes.thead()
    head += nodes.row("", *(cell(h) for h in header))
    group += head
    body = nodes.tbody()
    for key, unit, default, allowed, meaning in rows(family):
        body += nodes.row("", cell(key, True), cell(unit), cell(default, True), cell(allowed), cell(meaning))
    group += body
    return table


def setup(app: Any) -> dict[str, Any]:
    from docutils.parsers.rst import Directive
    from sphinx.errors import ExtensionError

    class KeysDirective(Directive):
        required_arguments = 1

        def run(self) -> list[Any]:
            family = self.arguments[0]
            if family not in DOC:
                raise self.error(f"ehpy-keys: unknown family {family!r}; one of {', '.join(DOC)}")
            return [_table(family)]

    def check(app: Any) -> None:
        problems = drift()
        if problems:
            raise ExtensionError("scenario-key reference out of date:\n  " + "\n  ".join(problems))

    app.add_directive("ehpy-keys", KeysDirective)
    app.connect("builder-inited", check)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
