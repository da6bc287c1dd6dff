"""Units and meanings of every scenario key, the one table behind the key reference of
docs/keys.md, ``ehpy scenarios show NAME --all`` and the axis labels of the figures.

``DOC[family][dotted key]`` is ``(unit, meaning)``; ``"-"`` means no unit. Defaults and bounds are
not repeated here: :func:`ehpy.keyref.rows` reads them from the schemas, and
:func:`ehpy.keyref.drift` lists schema keys without an entry here and entries the schema no
longer has (the docs build fails on either). This module reads no schema, so results and figures
can label their axes without importing the models.
"""

from __future__ import annotations

import re

__all__ = ["DOC", "METRICS", "SIGNALS", "doc_entry", "family_of", "label", "quantity", "unit"]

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
    "sim.delay": ("periods", ("measurement delay: the law sees the position (and pressures) of this many "
                             "control periods ago; needs control_period > 0; at most 20 (the linearised "
                             "loop carries each delayed sample as a state)")),
    "sim.force": ("-", "run even when the step-size guidance finds dt unstable for the method"),
    "plant.u_max": ("V", "input limit: u is clipped to ±u_max (inf: no limit)"),
    "plant.valve_tau": ("s", "spool time constant; 0: the spool follows u at once"),
    "plant.x0": ("m, m/s, Pa", "initial state [x1, x2, x3]"),
    "plant.cylinder": ("-", ('load-pressure (the paper\'s cylinder, one load pressure x3) or two-chamber '
                            '(chamber pressures pA, pB, a four-edge valve; the controller sees '
                            'x3 = pA − (ab/aa)·pB)')),
    "plant.volume": ("-", "two-chamber volumes: varying (VA = va0 + aa·x1, VB = vb0 − ab·x1) or constant"),
    "plant.aa": ("m²", "cap-side piston area (two-chamber); 0: plant.ap"),
    "plant.ab": ("m²", "rod-side piston area (two-chamber); 0: plant.ap"),
    "plant.va0": ("m³", "cap-side chamber volume at x1 = 0 (two-chamber); 0: vt/2"),
    "plant.vb0": ("m³", "rod-side chamber volume at x1 = 0 (two-chamber); 0: vt/2"),
    "plant.pt": ("Pa", "tank pressure (two-chamber)"),
    "plant.cil": ("m³/(s·Pa)", "internal (cross-piston) leakage coefficient (two-chamber)"),
    "plant.cel": ("m³/(s·Pa)", "external leakage coefficient of each chamber (two-chamber)"),
    "plant.pa0": ("Pa", "initial cap-side pressure (two-chamber); < 0: (ab/aa)·pb0, no net force"),
    "plant.pb0": ("Pa", "initial rod-side pressure (two-chamber); < 0: ps/2"),
    "plant.fc": ("N", "Coulomb friction force (smoothed Stribeck friction, on top of b·v)"),
    "plant.fs": ("N", "static (breakaway) friction force; fc = fs = 0: no friction beyond b·v"),
    "plant.vs": ("m/s", "Stribeck velocity: the static force decays to fc over about vs"),
    "plant.v_eps": ("m/s", "smoothing velocity of the friction's sign, tanh(v/v_eps)"),
    "plant.valve_wn": ("rad/s", "natural frequency of the second-order servo valve; 0: off (excludes valve_tau)"),
    "plant.valve_zeta": ("-", "damping ratio of the second-order servo valve"),
    "plant.xv_max": ("m", "spool stroke limit: the flows see xv clipped to ±xv_max (inf: none)"),
    "plant.x_min": ("m", "lower end stop of the piston (-inf: none)"),
    "plant.x_max": ("m", "upper end stop of the piston (inf: none)"),
    "plant.stop_k": ("N/m", "end-stop contact stiffness"),
    "plant.stop_b": ("N·s/m", "end-stop contact damping (reached at the depth stop_delta)"),
    "plant.stop_delta": ("m", "penetration over which the end-stop damping is phased in"),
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
    "noise.position_quant": ("m", "position sensor resolution q: y = q·round((x1 + noise)/q); 0: off"),
    "pump.c2": ("m³/(s·Pa)", "laminar pump leakage (pump-fed)"),
    "pump.vs": ("m³", "supply volume; > 0 makes p1 a state, 0 an algebraic loop (pump-fed)"),
    "pump.beta": ("Pa", "bulk modulus of the supply volume (pump-fed)"),
    "pump.q_scale": ("-", "factor on the pump flow table (pump-fed)"),
    "pump.flow": ("s, m³/s", "pump flow table {t = [...], q = [...]} (pump-fed)"),
})


def _fill_servo() -> None:
    for k, (u, meaning) in _PLANT.items():
        S[f"plant.{k}"] = (u, f"{meaning} (true plant)")
        S[f"controller.model.{k}"] = (u, (f"{meaning}, as the controller and observers assume it "
                                         f"(default: plant.{k})"))
    for section, su, what in (("disturbance", "N", "load force d(t)"),
                              ("flow_disturbance", "m³/s", "lumped flow disturbance qd(t)")):
        for k, (u, meaning) in _SIGNAL.items():
            S[f"{section}.{k}"] = (u.format(u=su), f"{what}: {meaning}")


_fill_servo()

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


N = DOC["network"] = {
    "model": ("-", '"network": components joined at nodes (docs/networks.md)'),
    "sim.t_end": ("s", "end time of the run"),
    "sim.dt": ("s", "integration step; every table breakpoint must be a multiple of it"),
    "sim.method": ("-", "integrator: euler or rk4"),
    "sim.save_every": ("steps", "store every n-th step (t = 0 included)"),
    "sim.t_skip": ("s", "metrics are taken over t ≥ t_skip"),
    "sim.p_min": ("Pa", ("status 2 when a node pressure falls below (default: −0.05 × the highest fixed, "
                         "initial or set pressure, a relief's p_full or a compensated pump's p_set; none when no "
                         "pressure is above 0)")),
    "sim.p_max": ("Pa", "status 2 when a node pressure rises above (default: 1.05 × that highest pressure)"),
    "sim.force": ("-", "run even when the step-size guidance finds dt unstable for the method"),
    "fluid.beta_e": ("Pa", "effective bulk modulus of the oil (every node without its own)"),
    "fluid.rho": ("kg/m³", "oil density (every orifice and valve edge)"),
    "fluid.p_ref": ("Pa", "absolute pressure of 0 as written (0: pressures are absolute; 1e5 for gauge)"),
    "node.NAME.volume": ("m³", "the node's own volume (lines, blocks); 0 with no component volume: algebraic"),
    "node.NAME.p0": ("Pa", "initial pressure"),
    "node.NAME.beta_e": ("Pa", "bulk modulus of this node's oil"),
    "node.NAME.pressure": ("Pa", "fixed pressure p(t) (a tank, a supply): a number, a table or a sine"),
    "network.NAME.type": ("-", "the component type (the tables below)"),
    "network.NAME.ports": ("-", "each port of the type joined to a node: { PORT = \"NODE\", ... }"),
}


def _fill_network() -> None:
    from .components import COMPONENTS  # pure data: no model is imported
    for typ, comp in COMPONENTS.items():
        d = DOC[f"network/{typ}"] = {"network.NAME.ports": ("-", "ports " + ", ".join(
            f"{p} ({port.kind})" for p, port in comp.ports.items()) + ": " + comp.meaning)}
        for k, par in comp.params.items():
            d[f"network.NAME.{k}"] = (par.unit, par.meaning + (" (a number, a table or a sine)" if par.signal else ""))


_fill_network()


def family_of(model: str) -> str:
    """The DOC family of a scenario's ``model``."""
    return model if model in ("circuit", "network") else "servo"


def doc_entry(key: str, model: str, resolved: dict | None = None) -> tuple[str, str] | None:
    """(unit, meaning) of a key of a scenario as written (``network.V.cd``, ``node.P.p0``), or None."""
    family = family_of(model)
    if family == "network" and resolved is not None:
        p = key.split(".")
        if len(p) == 3 and p[0] == "node":
            return DOC["network"].get(f"node.NAME.{p[2]}")
        if len(p) >= 3 and p[0] == "network" and p[1] in resolved.get("network", {}):
            if p[2] == "type":
                return DOC["network"]["network.NAME.type"]
            typ = resolved["network"][p[1]]["type"]
            return DOC.get(f"network/{typ}", {}).get(f"network.NAME.{p[2]}")
    return DOC[family].get(key)


def _doc_key(family: str, key: str) -> str:
    """The DOC key of a dotted key as the front spells it: ``cylinder[2].k`` -> ``cylinder[i].k``,
    ``plant.x0_1`` -> ``plant.x0``, ``plant+model.m`` -> ``plant.m``."""
    if family.startswith("network"):
        return re.sub(r"^(network|node)\.[A-Za-z]\w*\.", r"\1.NAME.", key)
    key = re.sub(r"^cylinder\[\d+\]\.", "cylinder[i].", key)
    key = re.sub(r"^plant\.x0_[123]$", "plant.x0", key)
    return "plant." + key[len("plant+model."):] if key.startswith("plant+model.") else key


def unit(key: str, family: str = "servo") -> str | None:
    """The unit of a key ("-" for none), or None for a key the table does not know."""
    entry = DOC[family].get(_doc_key(family, key))
    if entry is None:
        return None
    u = entry[0]
    if key.startswith("plant.x0_"):
        u = [p.strip() for p in u.split(",")][int(key[-1]) - 1]
    return u


def label(key: str, family: str = "servo") -> str:
    """An axis label: the key (or signal, or metric) with its unit in brackets when it has one."""
    q = quantity(key, family)
    u = q[0] if q else None
    return f"{key} [{u}]" if u and u != "-" else key


# signals and metrics of a result (docs/metrics.md): name -> (unit, long name)
SIGNALS: dict[str, tuple[str, str]] = {
    "t": ("s", "time"),
    "x1": ("m", "piston position"), "x2": ("m/s", "piston velocity"), "x3": ("Pa", "load pressure"),
    "xv": ("m", "spool position"), "yd": ("m", "reference position"),
    "e": ("m", "tracking error x1 - yd"), "u": ("V", "controller output (before the input limit)"),
    "v_hat": ("m/s", "velocity estimate"), "d": ("N", "load force"), "d_hat": ("N", "load force estimate (DOB 1)"),
    "d3_hat": ("Pa/s", "pressure-equation disturbance estimate (DOB 2)"),
    "V1": ("-", "Lyapunov function V1"), "V2": ("-", "Lyapunov function V2"), "V3": ("-", "Lyapunov function V3"),
    "ps": ("Pa", "supply pressure"), "qs": ("m³/s", "supply flow drawn by the valve"),
    "pa": ("Pa", "cap-side chamber pressure (two-chamber)"), "pb": ("Pa", "rod-side chamber pressure (two-chamber)"),
    "q_pump": ("m³/s", "pump flow"), "p1": ("Pa", "pump pressure"),
    "p2": ("Pa", "line pressure"), "p3": ("Pa", "chamber pressure"), "x": ("m", "piston position"),
    "v": ("m/s", "piston velocity"), "q": ("m³/s", "valve flow"), "area": ("m²", "valve opening"),
    "z": ("m", "rod centre position"), "z_dot": ("m/s", "rod centre velocity"),
    "theta": ("rad", "rod tilt"), "theta_dot": ("rad/s", "rod tilt rate"),
}
METRICS: dict[str, tuple[str, str]] = {
    "rmse_e": ("m", "RMS tracking error"), "max_abs_e": ("m", "largest |tracking error|"),
    "mean_abs_e": ("m", "mean |tracking error|"), "std_abs_e": ("m", "standard deviation of |tracking error|"),
    "iae": ("m·s", "integral of |e|"), "ise": ("m²·s", "integral of e²"),
    "rms_u": ("V", "RMS controller output"), "max_abs_u": ("V", "largest |controller output|"),
    "tv_u": ("V", "total variation of the controller output"),
    "max_abs_x3_over_ps": ("-", "largest |load pressure| / supply pressure"),
    "rms_vhat_err": ("m/s", "RMS velocity estimate error"), "rms_dhat_err": ("N", "RMS load force estimate error"),
    "status": ("-", "run status (docs/status.md)"), "t_stop": ("s", "end time, or when the run stopped"),
    "max_p1": ("Pa", "largest pump pressure"), "min_p1": ("Pa", "smallest pump pressure"),
    "mean_p1": ("Pa", "mean pump pressure"), "final_p1": ("Pa", "pump pressure at t_end"),
    "max_loop_residual": ("-", "largest relative residual of the algebraic loop"),
    "max_newton_iterations": ("-", "most iterations of the loop solver"),
    "max_p3": ("Pa", "largest chamber pressure"), "final_p3": ("Pa", "chamber pressure at t_end"),
    "max_x": ("m", "largest piston position"), "final_x": ("m", "piston position at t_end"),
    "max_abs_v": ("m/s", "largest piston speed"),
    "max_z": ("m", "largest rod centre position"), "min_z": ("m", "smallest rod centre position"),
    "final_z": ("m", "rod centre position at t_end"), "max_abs_theta": ("rad", "largest |rod tilt|"),
    "final_theta": ("rad", "rod tilt at t_end"),
    # beside the metrics of a batch or a study: the run's own step-size verdict (docs/numerics.md)
    "dt_over_limit": ("-", ("1: beyond the run's own step-size limit (run alone it would be refused); 0: within; "
                            "empty: not assessed (a network, a Python law, or values refused)")),
    "dt_limit": ("s", "the run's own stability limit dt for its method (inf: none)"),
}
_PER_CYLINDER = re.compile(r"(.+)_([0-9]+)$")
# a network's signals and metrics: prefix, then the node or component name
_NETWORK_SIGNAL = re.compile(r"(max_abs_|max_|min_|final_)?(p|x3|xv|x|v|theta_dot|theta|omega|q|u|z_dot|z)_"
                             r"([A-Za-z]\w*)$")
_NETWORK_QUANTITY = {"p": ("Pa", "pressure at node {}"), "x": ("m", "position of {}"),
                     "x3": ("Pa", "load pressure of {}"), "z": ("m", "centre position of {}"),
                     "z_dot": ("m/s", "centre velocity of {}"), "theta_dot": ("rad/s", "tilt rate of {}"),
                     "v": ("m/s", "velocity of {}"), "theta": ("rad", "angle of {}"),
                     "omega": ("rad/s", "angular velocity of {}"), "q": ("m³/s", "flow of {}"),
                     "xv": ("m", "spool position of {}"), "u": ("V", "command of {}")}
_NETWORK_STAT = {"max_abs_": "largest |{}|", "max_": "largest {}", "min_": "smallest {}", "final_": "{} at t_end"}


def quantity(name: str, family: str = "servo") -> tuple[str, str] | None:
    """(unit, long name) of a signal, a metric or a scenario key; per-cylinder names (``x_2``,
    ``max_p3_1``) name their cylinder. None for a name none of the tables knows."""
    for table in (SIGNALS, METRICS):
        if name in table:
            return table[name]
    m = _PER_CYLINDER.fullmatch(name)
    if m and not name.startswith("plant.x0_"):
        for table in (SIGNALS, METRICS):
            if m.group(1) in table:
                u, long = table[m.group(1)]
                return u, f"{long}, cylinder {m.group(2)}"
    m = _NETWORK_SIGNAL.fullmatch(name)
    if m:
        u, long = _NETWORK_QUANTITY[m.group(2)]
        long = long.format(m.group(3))
        if m.group(2) == "q" and m.group(3).endswith(("_A", "_B")):
            long = f"flow of {m.group(3)[:-2]} at port {m.group(3)[-1]}"
        return u, _NETWORK_STAT[m.group(1)].format(long) if m.group(1) else long
    for fam in (family, *(f for f in DOC if f != family)):
        found = unit(name, fam)
        if found is not None:
            return found, DOC[fam][_doc_key(fam, name)][1]
    return None
