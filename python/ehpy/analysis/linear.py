"""Linear models of the servo around its own trajectory (python-control ``StateSpace``).

``linearize(sc, loop="plant")`` is the plant from u to y and x3 (and the spool position xv with
spool lag); ``loop="closed"`` is the loop with the scenario's law and observers, from the
reference and the load force to y and u, continuous or, for a sampled law, discrete-time at the
control period (with the DSP's delay of ``sim.delay`` periods). For the load-pressure plant the
matrices are those of the core's step-size guidance (the same analytic linearisation); a lab
plant (two chambers, second-order valve, friction) is the core's own plant and law
differentiated. Both are evaluated at the operating point the run reaches at time ``at``. See
``docs/linear.md``.
"""

from __future__ import annotations

import copy
import math
import os
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import _core
from ..errors import ScenarioError
from ..scenario import Scenario

INSTALL_HINT = ("linear analysis needs python-control, a dependency of ehpy: reinstall ehpy "
                "(pip install ehpy) or pip install \"control>=0.10\"")

#: Inputs of the closed loop: the reference, its first three derivatives (the law uses them all)
#: and the load force d [N].
CLOSED_INPUTS = ("yd", "yd_dot", "yd_ddot", "yd_dddot", "d")
CLOSED_OUTPUTS = ("y", "u")

#: Said (as a :class:`LinearizationWarning` and in ``sys.ehpy_notes``) when the law's velocity is
#: Levant's differentiator, which has no derivative at zero error.
LEVANT_NOTE = ("velocity = \"levant\": the differentiator has no derivative at zero error, so the loop is "
               "linearised with v_hat = x2 (an exact differentiator)")


def _friction_at_rest(sc: Scenario, x2: float) -> bool:
    """Stribeck friction's stick: |x2| within 3·v_eps, where its tanh is a switch, not a slope."""
    p = sc.resolved["plant"]
    return (p["fc"] > 0 or p["fs"] > 0) and abs(x2) < 3.0 * p["v_eps"]


def _not_linearised(sc: Scenario, op: OperatingPoint | None = None) -> str | None:
    """The lab-plant effects the scenario has that the linear model leaves out, said as a note."""
    p = sc.resolved["plant"]
    at_rest = op is None or _friction_at_rest(sc, op.x2)
    left = [name for name, on in (
        (("plant.fc, plant.fs (Stribeck friction at rest, |x2| < 3·v_eps: its stick is a switch; "
          "linearised with the viscous plant.b only)"), (p["fc"] > 0 or p["fs"] > 0) and at_rest),
        ("plant.x_min, plant.x_max (the end stops; their contact only where the operating point is in it)",
         math.isfinite(p["x_min"]) or math.isfinite(p["x_max"])),
        ("noise.position_quant (the sensor's quantisation)", sc.resolved["noise"]["position_quant"] > 0),
    ) if on]
    return "not in the linear model: " + "; ".join(left) if left else None


class LinearizationWarning(UserWarning):
    """An assumption the linear model makes that the nonlinear run does not."""


def require_control() -> Any:
    """The ``control`` module (a dependency), or a :class:`ScenarioError` saying how to install
    it where an environment lacks it."""
    try:
        import control
    except ImportError:
        raise ScenarioError("", "", "", INSTALL_HINT) from None
    return control


def _as_scenario(sc: Scenario | str | os.PathLike[str]) -> Scenario:
    return sc if isinstance(sc, Scenario) else Scenario.from_arg(os.fspath(sc))


@dataclass(frozen=True)
class OperatingPoint:
    """Where the model is linearised: time, load pressure x3 [Pa], spool xv [m], u; and the
    position x1 [m], velocity x2 [m/s], load force d [N] and the core's whole state there
    (``state``, in the order of ``ehpy._core.SERVO_STATES``: what the run's signals give, the
    spool velocity and the PID's states taken as 0)."""

    t: float
    x3: float
    xv: float
    u: float
    x1: float = 0.0
    x2: float = 0.0
    d: float = 0.0
    state: tuple[float, ...] = field(default=(), repr=False)


def _core_state(sc: Scenario, sig: dict[str, float]) -> tuple[float, ...]:
    """The core's state from a run's signals at one time (see :class:`OperatingPoint`)."""
    names = list(_core.SERVO_STATES)
    x = np.zeros(len(names))
    ix = names.index
    p, ctl = sc.resolved["plant"], sc.resolved["controller"]
    x[ix("x1")], x[ix("x2")], x[ix("xv")] = sig["x1"], sig["x2"], sig["xv"]
    if p["cylinder"] == "two-chamber":
        x[ix("x3")], x[ix("pb")] = sig["pa"], sig["pb"]
    else:
        x[ix("x3")] = sig["x3"]
    x[ix("z0")], x[ix("z1")] = sig["x1"], sig["v_hat"]
    v = sig["x2"] if ctl["velocity"] == "measured" else sig["v_hat"]
    # d_hat = p − l0·m·v (DOB 1), D̂3 = r + l3·x3 (DOB 2)
    x[ix("p")] = sig["d_hat"] + ctl["l0"] * ctl["model"]["m"] * v
    x[ix("r")] = sig["d3_hat"] - ctl["l3"] * sig["x3"]
    x[ix("f0")] = sig["yd"]
    return tuple(float(v) for v in x)


def operating_point(sc: Scenario, at: float = 0.0, controller: Any = None) -> OperatingPoint:
    """Runs the scenario (with ``controller``, a Python law, in place of its own) to ``at``
    (rounded to the step grid) and reads x3, xv and u there; ``at = 0`` is the initial state
    with u at its value there."""
    sim = sc.resolved["sim"]
    dt, t_end = sim["dt"], sim["t_end"]
    if not (isinstance(at, (int, float)) and math.isfinite(at) and 0.0 <= at <= t_end):
        raise ScenarioError(sc.source, "at", at, f"must be a time in [0, sim.t_end = {t_end:g}] s")
    n = max(1, round(at / dt))
    run = sc.replace(**{"sim.t_end": n * dt, "sim.save_every": n, "sim.t_skip": 0.0})
    from ..simulate import simulate
    r = simulate(run, force=True, controller=controller)
    i = 0 if at == 0.0 else len(r.t) - 1
    if r.status == 1:
        raise ScenarioError(sc.source, "at", at, f"the run stopped (non-finite state) at t = {r.t[-1]:.4g} s, "
                            "before reaching this time")
    names = ("x1", "x2", "x3", "xv", "u", "d", "v_hat", "d_hat", "d3_hat", "yd", "pa", "pb")
    sig = {k: float(r[k][i]) for k in names if k in r.signals}
    sig.setdefault("pa", sig["x3"])
    sig.setdefault("pb", 0.0)
    return OperatingPoint(float(r.t[i]), sig["x3"], sig["xv"], sig["u"], sig["x1"], sig["x2"], sig["d"],
                          _core_state(sc, sig))


def _check_servo(sc: Scenario) -> None:
    if sc.model != "servo":
        raise ScenarioError(sc.source, "model", sc.model, "linear analysis is for model = \"servo\" "
                            "(a constant supply); the pump-fed servo and circuits are not linearised")


def _valve(p: dict[str, Any], x3: float, xv: float) -> tuple[float, float, float]:
    """4βe/Vt, the flow gain Kq = ∂QL/∂xv and Kc = −∂QL/∂x3 of the plant at (x3, xv)."""
    sig = -1.0 if xv < 0 else 1.0
    head = max(p["ps"] - sig * x3, 1e-6 * p["ps"])
    kq = p["cd"] * p["w"] * math.sqrt(head / p["rho"])
    kc = p["cd"] * p["w"] * abs(xv) / (2.0 * math.sqrt(p["rho"] * head))
    return 4.0 * p["beta_e"] / p["vt"], kq, kc


def _saturated(sc: Scenario, u: float) -> bool:
    return abs(u) >= sc.resolved["plant"]["u_max"]


@dataclass
class Matrices:
    """A linear model's matrices, names and sample period (0: continuous)."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    states: list[str]
    inputs: list[str]
    outputs: list[str]
    dt: float = 0.0


def plant_matrices(sc: Scenario, x3: float, xv: float, u: float, op: OperatingPoint | None = None) -> Matrices:
    """The plant (u held) linearised at (x3, xv, u): states x1, x2, x3 (and xv with spool lag),
    input u, outputs y, x3 (and xv). A lab plant (:func:`lab_plant`) is linearised at the
    whole operating point ``op`` instead (see :func:`plant_fd`)."""
    if lab_plant(sc):
        return plant_fd(sc, op if op is not None else _bare_point(sc, x3, xv, u))[0]
    p = sc.resolved["plant"]
    _, _, held = _core.servo_loop_matrices(*sc.core_args(), x3, xv)
    c4, kq, _ = _valve(p, x3, xv)
    gain = 0.0 if _saturated(sc, u) else p["kv"]
    lag = p["valve_tau"] > 0
    n = 4 if lag else 3
    a = np.zeros((n, n))
    a[:3, :3] = held
    b = np.zeros((n, 1))
    if lag:
        a[2, 3] = c4 * kq
        a[3, 3] = -1.0 / p["valve_tau"]
        b[3, 0] = gain / p["valve_tau"]
    else:
        b[2, 0] = c4 * kq * gain
    states = ["x1", "x2", "x3"] + (["xv"] if lag else [])
    outputs = ["y", "x3"] + (["xv"] if lag else [])
    c = np.zeros((len(outputs), n))
    c[0, 0] = 1.0
    c[1, 2] = 1.0
    if lag:
        c[2, 3] = 1.0
    return Matrices(a, b, c, np.zeros((len(outputs), 1)), states, ["u"], outputs)


def _law_reference_gains(sc: Scenario, x3: float, u: float) -> np.ndarray:
    """∂u/∂(yd, ẏd, ÿd, yd‴) of the backstepping law: ∂φ/∂(...) over g·√head (controller's model)."""
    m = sc.resolved["controller"]["model"]
    g = sc.resolved["controller"]
    sig = -1.0 if u < 0 else 1.0
    head = max(m["ps"] - sig * x3, g["eps"] * m["ps"])
    gm = 4.0 * m["beta_e"] * m["cd"] * m["w"] * m["kv"] / (m["vt"] * math.sqrt(m["rho"]))
    return _phi_reference_gains(sc) / (gm * math.sqrt(head))


@dataclass
class LoopParts:
    """The pieces of the closed loop: the plant (u held; also the load force d), and the law
    u = kx·x + ko·o + kr·r with observer (controller) states o' = aox·x + aoo·o + bor·r."""

    plant: Matrices
    bd: np.ndarray
    kx: np.ndarray
    ko: np.ndarray
    kr: np.ndarray
    aox: np.ndarray
    aoo: np.ndarray
    bor: np.ndarray
    obs: list[str]
    kind: str


def loop_parts_checks(sc: Scenario, u: float) -> None:
    """A law to close the loop with, and u inside its limit at the operating point."""
    if sc.resolved["controller"]["kind"] == "none":
        raise ScenarioError(sc.source, "controller.kind", "none", "no law to close the loop with; "
                            "use loop = \"plant\"")
    if _saturated(sc, u):
        raise ScenarioError(sc.source, "at", "", f"u = {u:.4g} is at its limit plant.u_max there: the loop is "
                            "open at this point; linearise at another time")


def loop_parts(sc: Scenario, x3: float, xv: float, u: float) -> LoopParts:
    """The law and observers linearised at (x3, xv, u), beside the plant (see :class:`LoopParts`)."""
    loop_parts_checks(sc, u)
    ctl = sc.resolved["controller"]
    p = sc.resolved["plant"]
    plant = plant_matrices(sc, x3, xv, u)
    # the law's share of ẋ3 is (4βe/Vt)·Kq·kv·u at the spool the law commands (no lag)
    xv_cmd = p["kv"] * u
    kind, closed, held = _core.servo_loop_matrices(*sc.core_args(), x3, xv_cmd)
    c4, kq, _ = _valve(p, x3, xv_cmd)
    bu = c4 * kq * p["kv"]
    n = closed.shape[0]
    kfull = (closed[2, :] - np.concatenate([held[2, :], np.zeros(n - 3)])) / bu
    kx, ko = kfull[:3], kfull[3:]
    aox, aoo = closed[3:, :3], closed[3:, 3:]
    if kind == "backstepping":
        kr = _law_reference_gains(sc, x3, u)
        obs = ["p"] if ctl["kind"] == "backstepping-dob" else []
        bor = np.zeros((n - 3, 4))
        if ctl["kind"] == "backstepping-dob" and ctl["l3"] > 0:
            obs.append("r")
            # r' = −l3·(f3 + r + l3·x3), f3 holds the law's φ = (g·√head)·u
            bor[1, :] = -ctl["l3"] * _phi_reference_gains(sc)
    elif kind == "pid":
        tf = ctl["tf"]
        kr = np.array([ctl["kp"] + ctl["kd"] / tf, 0.0, 0.0, 0.0])
        obs = ["pd", "pi"]
        bor = np.zeros((2, 4))
        bor[0, 0] = 1.0 / tf
        bor[1, 0] = 1.0
    else:  # pragma: no cover - the core closes every law it has
        raise ScenarioError(sc.source, "controller.kind", ctl["kind"], "not linearised")
    bd = np.zeros((plant.a.shape[0], 1))
    bd[1, 0] = -1.0 / p["m"]
    return LoopParts(plant, bd, kx, ko, kr, aox, aoo, bor, obs, kind)


def _phi_reference_gains(sc: Scenario) -> np.ndarray:
    """∂φ/∂(yd, ẏd, ÿd, yd‴) of the backstepping law's φ (controller's model)."""
    m = sc.resolved["controller"]["model"]
    g = sc.resolved["controller"]
    k1, k2, k3 = g["k1"], g["k2"], g["k3"]
    mm, ap = m["m"], m["ap"]
    return np.array([
        k3 * mm * (k1 * k2 + 1.0) / ap + ap / mm * k1,
        mm * (k1 * k2 + 1.0) / ap + k3 * mm * (k1 + k2) / ap + ap / mm,
        mm * (k1 + k2) / ap + k3 * mm / ap,
        mm / ap,
    ])


#: What the law measures, in the order of ``ehpy._core.servo_law``'s ``meas``: the position,
#: the load pressure it sees and the velocity (with ``velocity = "measured"``).
MEAS = ("y", "x3", "x2")

_IX = {name: i for i, name in enumerate(_core.SERVO_STATES)}


def lab_plant(sc: Scenario) -> bool:
    """Whether the plant has the lab effects linearised from the core's own right-hand side
    (two chambers, the second-order valve, Stribeck friction) rather than the load-pressure
    model's closed-form Jacobian."""
    p = sc.resolved["plant"]
    return p["cylinder"] == "two-chamber" or p["valve_wn"] > 0 or p["fc"] > 0 or p["fs"] > 0


def _bare_point(sc: Scenario, x3: float, xv: float, u: float) -> OperatingPoint:
    """An operating point from (x3, xv, u) alone, the state the core's step-size guidance
    linearises at (``_core.servo_operating_point``): at rest at x1 = 0, the chambers about Ps/2."""
    _, _, _, x = _core.servo_operating_point(*sc.core_args(), x3, xv)
    return OperatingPoint(0.0, x3, xv, u, state=tuple(float(v) for v in x))


def _areas(p: dict[str, Any]) -> tuple[float, float]:
    """The two-chamber cylinder's (aA, aB) (0 = plant.ap)."""
    from ..models.servo import two_chamber_value
    return two_chamber_value(p, "aa"), two_chamber_value(p, "ab")


def _fd_scenario(sc: Scenario, op: OperatingPoint) -> Scenario:
    """The scenario the core's right-hand side is differentiated on: v̂ = x2 for Levant's
    differentiator (as the closed-form model), and Stribeck friction off at rest (its stick)."""
    ch: dict[str, Any] = {}
    ctl = sc.resolved["controller"]
    if ctl["kind"] in ("backstepping", "backstepping-dob") and ctl["velocity"] == "levant":
        ch["controller.velocity"] = "measured"
    if _friction_at_rest(sc, op.x2):
        ch["plant.fc"], ch["plant.fs"] = 0.0, 0.0
    return sc.replace(**ch) if ch else sc


def _jacobian(f: Any, x0: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Central finite differences of f at x0, column j with step steps[j]."""
    cols = []
    for j, h in enumerate(steps):
        xp, xm = x0.copy(), x0.copy()
        xp[j] += h
        xm[j] -= h
        cols.append((np.asarray(f(xp)) - np.asarray(f(xm))) / (2.0 * h))
    return np.array(cols).T


def _plant_layout(sc: Scenario) -> tuple[list[str], list[int], np.ndarray]:
    """The lab plant's state names, their indices in the core's state and their scales."""
    p = sc.resolved["plant"]
    names = ["x1", "x2"] + (["pa", "pb"] if p["cylinder"] == "two-chamber" else ["x3"])
    core = ["x1", "x2"] + (["x3", "pb"] if p["cylinder"] == "two-chamber" else ["x3"])
    scale = [1e-2, 1e-2] + [p["ps"]] * (len(names) - 2)
    if p["valve_tau"] > 0:
        names, core, scale = names + ["xv"], core + ["xv"], scale + [p["kv"]]
    elif p["valve_wn"] > 0:
        names, core = names + ["xv", "xvd"], core + ["xv", "xvd"]
        scale += [p["kv"], p["kv"] * p["valve_wn"]]
    return names, [_IX[c] for c in core], np.array(scale)


def _linearization(sc: Scenario, op: OperatingPoint) -> dict[str, Any]:
    """The loop in measurement form at ``op``, differentiated in the core (the one Jacobian the
    step-size guidance uses too): central differences of its own plant and law, v̂ = x2 for
    Levant's differentiator and the friction's stick left out at rest."""
    return _core.servo_linearization(*sc.core_args(), op.t, list(op.state), op.u, op.d)


def plant_fd(sc: Scenario, op: OperatingPoint) -> tuple[Matrices, np.ndarray, np.ndarray]:
    """A lab plant (u held) linearised at ``op`` by central differences of the core's own
    right-hand side (``_core.servo_linearization``): (the plant's matrices, ∂f/∂d, and the map from
    its states to what the law measures, :data:`MEAS`). States x1, x2, then pa, pb (two
    chambers) or x3, then xv (spool lag) or xv, xvd (second-order valve); outputs y, x3 (the
    load pressure the law sees) and xv where the spool is a state."""
    p = sc.resolved["plant"]
    names, idx, _ = _plant_layout(sc)
    lin = _linearization(sc, op)
    assert [_IX[c] for c in lin["plant"]] == idx
    a, bu, bd = lin["a"], lin["bu"][:, 0], lin["bd"][:, 0]
    n = len(names)
    cm = np.zeros((3, n))
    cm[0, 0], cm[2, 1] = 1.0, 1.0
    if p["cylinder"] == "two-chamber":
        aa, ab = _areas(p)
        cm[1, 2], cm[1, 3] = 1.0, -ab / aa
    else:
        cm[1, 2] = 1.0
    spool = "xv" in names
    outputs = ["y", "x3"] + (["xv"] if spool else [])
    c = np.zeros((len(outputs), n))
    c[0], c[1] = cm[0], cm[1]
    if spool:
        c[2, names.index("xv")] = 1.0
    m = Matrices(a, bu[:, None], c, np.zeros((len(outputs), 1)), names, ["u"], outputs)
    return m, bd[:, None], cm


@dataclass
class LawModel:
    """The loop in measurement form: the plant x' = a·x + bu·u + bd·d, what the law measures
    m = cm·x (:data:`MEAS`), the law u = km·m + ko·o + kr·r and its observer (controller)
    states o' = gm·m + go·o + gr·r, r the reference (yd, ẏd, ÿd, yd‴)."""

    plant: Matrices
    bd: np.ndarray
    cm: np.ndarray
    km: np.ndarray
    ko: np.ndarray
    kr: np.ndarray
    gm: np.ndarray
    go: np.ndarray
    gr: np.ndarray
    obs: list[str]
    meas: tuple[str, ...] = MEAS  # the rows of cm: what the law reads (a Python law may read more)


def _observer_names(sc: Scenario) -> list[str]:
    ctl = sc.resolved["controller"]
    if ctl["kind"] == "backstepping-dob":
        return ["p"] + (["r"] if ctl["l3"] > 0 else [])
    if ctl["kind"] == "pid":
        return ["pd", "pi"]
    return []


def law_fd(sc: Scenario, op: OperatingPoint) -> tuple[np.ndarray, ...]:
    """The scenario's law at ``op`` by central differences of the core's own law
    (``_core.servo_linearization``): (km, ko, kr, gm, go, gr) of :class:`LawModel`."""
    lin = _linearization(sc, op)
    assert list(lin["obs"]) == _observer_names(sc)
    km, ko, kr = lin["km"][0], lin["ko"][0], lin["kr"][0]
    gm, go, gr = lin["gm"], lin["go"], lin["gr"]
    return km, ko, kr, gm, go, gr


def law_model(sc: Scenario, x3: float, xv: float, u: float, op: OperatingPoint | None = None) -> LawModel:
    """The loop at the operating point in measurement form (:class:`LawModel`): the closed-form
    load-pressure model (:func:`loop_parts`), or for a lab plant (:func:`lab_plant`) the core's
    own plant and law differentiated at the whole operating point ``op``."""
    if not lab_plant(sc):
        lp = loop_parts(sc, x3, xv, u)
        npl = lp.plant.a.shape[0]
        cm = np.zeros((3, npl))
        cm[0, 0], cm[1, 2], cm[2, 1] = 1.0, 1.0, 1.0
        order = [0, 2, 1]  # (x1, x2, x3) -> (y, x3, x2)
        no = lp.aoo.shape[0]
        return LawModel(lp.plant, lp.bd, cm, lp.kx[order], lp.ko, lp.kr, lp.aox[:, order].reshape(no, 3),
                        lp.aoo, lp.bor, lp.obs)
    loop_parts_checks(sc, u)
    op = op if op is not None else _bare_point(sc, x3, xv, u)
    plant, bd, cm = plant_fd(sc, op)
    km, ko, kr, gm, go, gr = law_fd(sc, op)
    return LawModel(plant, bd, cm, km, ko, kr, gm, go, gr, _observer_names(sc))


@dataclass
class _Augmented:
    """The loop opened at the plant input, in its state z: z' (or z⁺) = a·z + bu·u + br·r + bd·d,
    the law's u = k·z + kr·r."""

    a: np.ndarray
    bu: np.ndarray
    br: np.ndarray
    bd: np.ndarray
    k: np.ndarray
    kr: np.ndarray
    states: list[str]
    dt: float


def _augmented(sc: Scenario, lm: LawModel) -> _Augmented:
    """Continuous when the law is; else over one control period: the plant by ZOH, the law at
    the samples, its observers by Euler, and with ``sim.delay`` = j the j past samples of what
    the law measures as states, so the law reads those of j periods ago (exact in discrete
    time)."""
    pa, pb = lm.plant.a, lm.plant.b[:, 0]
    npl, no = pa.shape[0], lm.go.shape[0]
    period = sc.resolved["sim"]["control_period"]
    if period <= 0:
        n = npl + no
        a = np.zeros((n, n))
        a[:npl, :npl] = pa
        a[npl:, :npl] = lm.gm @ lm.cm
        a[npl:, npl:] = lm.go
        bu, br, bd = np.zeros(n), np.zeros((n, 4)), np.zeros(n)
        bu[:npl], bd[:npl] = pb, lm.bd[:, 0]
        br[npl:] = lm.gr
        k = np.concatenate([lm.km @ lm.cm, lm.ko])
        return _Augmented(a, bu, br, bd, k, lm.kr, lm.plant.states + lm.obs, 0.0)
    from scipy.linalg import expm
    aug = np.zeros((npl + 2, npl + 2))
    aug[:npl, :npl] = pa
    aug[:npl, npl] = pb
    aug[:npl, npl + 1] = lm.bd[:, 0]
    e = expm(aug * period)
    phi, gu, gd = e[:npl, :npl], e[:npl, npl], e[:npl, npl + 1]
    j = int(sc.resolved["sim"]["delay"])
    nch = lm.cm.shape[0]
    # only the channels the law reads are delayed
    used = [i for i in range(nch) if np.any(lm.km[i] != 0) or np.any(lm.gm[:, i] != 0)] if j else []
    nw = len(used)
    n = npl + no + j * nw
    # what the law reads at a sample: S·z
    sel = np.zeros((nch, n))
    if j == 0:
        sel[:, :npl] = lm.cm
    else:
        last = npl + no + (j - 1) * nw
        for q, i in enumerate(used):
            sel[i, last + q] = 1.0
    a = np.zeros((n, n))
    a[:npl, :npl] = phi
    a[npl:npl + no] = period * lm.gm @ sel
    a[npl:npl + no, npl:npl + no] += np.eye(no) + period * lm.go
    if j:
        a[npl + no:npl + no + nw, :npl] = lm.cm[used]
        for d in range(1, j):
            r0, c0 = npl + no + d * nw, npl + no + (d - 1) * nw
            a[r0:r0 + nw, c0:c0 + nw] = np.eye(nw)
    bu, br, bd = np.zeros(n), np.zeros((n, 4)), np.zeros(n)
    bu[:npl], bd[:npl] = gu, gd
    br[npl:npl + no] = period * lm.gr
    k = lm.km @ sel
    k[npl:npl + no] += lm.ko
    delayed = [f"{lm.meas[i]}_d{d}" for d in range(1, j + 1) for i in used]
    return _Augmented(a, bu, br, bd, k, lm.kr, lm.plant.states + lm.obs + delayed, period)


def closed_matrices(sc: Scenario, x3: float, xv: float, u: float, op: OperatingPoint | None = None) -> Matrices:
    """The closed loop at (x3, xv, u) (a lab plant: at ``op``, see :func:`law_model`):
    continuous when the law runs continuously, else the sampled-data loop over one control
    period (plant held by ZOH, law at the samples, observers by explicit Euler at the period,
    as the core runs them, and the DSP's delay of ``sim.delay`` periods). Inputs
    :data:`CLOSED_INPUTS`, outputs :data:`CLOSED_OUTPUTS`."""
    return closed_from(sc, law_model(sc, x3, xv, u, op))


def closed_from(sc: Scenario, lm: LawModel) -> Matrices:
    """The closed loop of :func:`closed_matrices` from the loop in measurement form ``lm``."""
    z = _augmented(sc, lm)
    n = len(z.states)
    a = z.a + np.outer(z.bu, z.k)
    b = np.zeros((n, 5))
    b[:, :4] = np.outer(z.bu, z.kr) + z.br
    b[:, 4] = z.bd
    c = np.zeros((2, n))
    c[0, 0] = 1.0
    c[1] = z.k
    dmat = np.zeros((2, 5))
    dmat[1, :4] = z.kr
    return Matrices(a, b, c, dmat, z.states, list(CLOSED_INPUTS), list(CLOSED_OUTPUTS), z.dt)


def loop_gain_matrices(sc: Scenario, x3: float, xv: float, u: float, op: OperatingPoint | None = None) -> Matrices:
    """The loop broken at the plant input: the SISO L from an injected u to the law's u, with
    the sign for negative feedback (closed loop = L / (1 + L) at the break), for margins."""
    return loop_gain_from(sc, law_model(sc, x3, xv, u, op))


def loop_gain_from(sc: Scenario, lm: LawModel) -> Matrices:
    """:func:`loop_gain_matrices` from the loop in measurement form ``lm``."""
    z = _augmented(sc, lm)
    return Matrices(z.a, z.bu[:, None], -z.k[None, :], np.zeros((1, 1)), z.states, ["u_in"], ["u_law"], z.dt)


def to_statespace(m: Matrices, name: str) -> Any:
    control = require_control()
    return control.ss(m.a, m.b, m.c, m.d, max(0, m.dt), inputs=m.inputs, outputs=m.outputs,
                      states=m.states, name=name)


class HeldLaw:
    """A Python law run to the operating point: it keeps the law's ``state`` as it was before
    the last call at or before ``t_hold``, the state the law is then held at."""

    def __init__(self, law: Any, t_hold: float = math.inf):
        from ..law import law_name
        if not callable(law):
            raise TypeError(f"controller must be callable (a function or an object with __call__), "
                            f"got {type(law).__name__}")
        self.law = law
        self.ehpy_name = law_name(law)
        self.t_hold = t_hold
        self.t: float | None = None
        self.state: dict[str, Any] = {}
        self.reads: set[str] = set()  # what u depends on at the operating point
        self._period = math.nan

    @property
    def control_period(self) -> float:
        return float(getattr(self.law, "control_period", math.nan))

    @control_period.setter
    def control_period(self, period: float) -> None:
        from ..law import tell_period
        tell_period(self.law, period)
        self._period = period

    def reset(self, n_runs: int) -> None:
        from ..law import _reset_takes_period
        reset = getattr(self.law, "reset", None)
        if callable(reset):
            if _reset_takes_period(reset):
                reset(n_runs, control_period=self._period)
            else:
                reset(n_runs)

    def __call__(self, t: float, meas: Any, ref: Any, state: dict[str, Any]) -> Any:
        if t <= self.t_hold + 1e-12:
            self.t, self.state = t, copy.deepcopy(state)
        return self.law(t, meas, ref, state)

    def u(self, meas: dict[str, float], ref: dict[str, float]) -> float:
        """The law's u at the held time and state."""
        from ..law import LawError, _split
        t = float(self.t or 0.0)
        try:
            out = self.law(self.t, dict(meas), dict(ref), copy.deepcopy(self.state))
            u, _ = _split(out, self.ehpy_name, t)
            v = float(np.asarray(u, dtype=float))
        except KeyboardInterrupt:
            raise
        except LawError:
            raise
        except Exception as e:  # the user's law: its failure, said with its name
            raise LawError(f"law {self.ehpy_name!r} raised at t = {t:.9g} s while being linearised: "
                           f"{type(e).__name__}: {e}") from e
        if not math.isfinite(v):
            raise LawError(f"law {self.ehpy_name!r} returned u = {v} at t = {t:.9g} s while being linearised "
                           "(a step of 1e-6 of what it reads)")
        return v


def _plant_parts(sc: Scenario, op: OperatingPoint) -> tuple[Matrices, np.ndarray, np.ndarray]:
    """The plant (u held), ∂f/∂d and the map to :data:`MEAS` at ``op`` (see :func:`plant_fd`)."""
    if lab_plant(sc):
        return plant_fd(sc, op)
    plant = plant_matrices(sc, op.x3, op.xv, op.u, op)
    npl = plant.a.shape[0]
    bd = np.zeros((npl, 1))
    bd[1, 0] = -1.0 / sc.resolved["plant"]["m"]
    cm = np.zeros((3, npl))
    cm[0, 0], cm[1, 2], cm[2, 1] = 1.0, 1.0, 1.0
    return plant, bd, cm


def python_law_model(sc: Scenario, op: OperatingPoint, held: HeldLaw) -> LawModel:
    """The loop with a Python law in measurement form (:class:`LawModel`): the law's u is
    differentiated by central differences (relative step 1e-6) in what it reads (``meas``, see
    docs/laws.md) and in the reference, at the held time and state; the core's estimators stay
    as they are (DOB 1's ``d_hat`` = p − l0·m·v with its state p)."""
    ctl, p = sc.resolved["controller"], sc.resolved["plant"]
    if ctl["kind"] == "backstepping-dob" and ctl["l3"] > 0:
        raise ScenarioError(sc.source, "controller.l3", ctl["l3"], "DOB 2 is driven by the law's own u: a loop "
                            "with a Python law is linearised with controller.l3 = 0 only")
    if _saturated(sc, op.u):
        raise ScenarioError(sc.source, "at", "", f"u = {op.u:.4g} is at its limit plant.u_max there: the loop is "
                            "open at this point; linearise at another time")
    plant, bd, cm = _plant_parts(sc, op)
    states = plant.states
    n = len(states)
    x = np.array(op.state)
    dob = ctl["kind"] == "backstepping-dob"
    obs = ["p"] if dob else []
    lmv = ctl["l0"] * ctl["model"]["m"]  # d_hat = p − l0·m·v
    vel = "v" if ctl["velocity"] == "measured" else "v_hat"
    chan = {"y": 0, "x3": 1, vel: 2}  # what the law reads, as rows of cm
    rows = [cm[0], cm[1], cm[2]]
    names = list(MEAS)
    meas0 = {"y": op.x1, "x3": op.x3, "ps": p["ps"], vel: op.x2}
    extra = (["xv"] if "xv" in states else []) + (["pa", "pb"] if p["cylinder"] == "two-chamber" else [])
    for name in extra:
        e = np.zeros(n)
        e[states.index(name)] = 1.0
        chan[name] = len(rows)
        rows.append(e)
        names.append(name)
        meas0[name] = float(x[_IX["x3" if name == "pa" else name]])
    if dob:
        meas0["d_hat"] = float(x[_IX["p"]] - lmv * op.x2)
    fsc = _fd_scenario(sc, op)
    _, _, r0 = _core.servo_law(*fsc.core_args(), op.t, list(x), (op.x1, op.x3, op.x2))
    keys = list(meas0)
    scale = {"y": 1e-2, "x3": p["ps"], "ps": p["ps"], vel: 1e-2, "xv": p["kv"], "pa": p["ps"], "pb": p["ps"],
             "d_hat": 1e3}
    z0 = np.array([meas0[k] for k in keys] + list(r0))
    steps = 1e-6 * np.maximum(np.abs(z0), [scale[k] for k in keys] + [1e-2, 1e-1, 1.0, 10.0])
    refs = ("yd", "yd_dot", "yd_ddot", "yd_dddot")

    def g(z: np.ndarray) -> np.ndarray:
        return np.array([held.u(dict(zip(keys, z[:len(keys)])), dict(zip(refs, z[len(keys):])))])

    grad = _jacobian(g, z0, steps)[0]
    held.reads = {k for k, gk in zip(keys, grad) if gk != 0}
    km, ko = np.zeros(len(rows)), np.zeros(len(obs))
    for k, gk in zip(keys, grad[:len(keys)]):
        if k in chan:
            km[chan[k]] += gk
        elif k == "d_hat":  # through DOB 1's state and the velocity it reads
            ko[0] += gk
            km[2] -= lmv * gk
    kr = grad[len(keys):]
    gm, go, gr = np.zeros((len(obs), len(rows))), np.zeros((len(obs), len(obs))), np.zeros((len(obs), 4))
    if dob:
        bgm, bgo, bgr = law_fd(sc, op)[3:]
        gm[:, :3], go[:], gr[:] = bgm[:1], bgo[:1, :1], bgr[:1]
    return LawModel(plant, bd, np.array(rows), km, ko, kr, gm, go, gr, obs, tuple(names))


def _held_notes(held: HeldLaw) -> list[str]:
    if not held.state:
        return []
    return [(f"the Python law's state ({', '.join(map(str, held.state))}) is held at its value at "
             f"t = {held.t:.6g} s: the law is linearised as a memoryless map, its own dynamics are not in the model")]


def _law_point(sc: Scenario, at: float, controller: Any) -> tuple[OperatingPoint, HeldLaw | None]:
    if controller is None:
        return operating_point(sc, at), None
    dt = sc.resolved["sim"]["dt"]
    held = HeldLaw(controller, max(1, round(at / dt)) * dt if at > 0 else 0.0)
    return operating_point(sc, at, controller=held), held


def _closed(sc: Scenario, op: OperatingPoint, held: HeldLaw | None, loop_gain: bool = False) -> Matrices:
    lm = python_law_model(sc, op, held) if held is not None else law_model(sc, op.x3, op.xv, op.u, op)
    return loop_gain_from(sc, lm) if loop_gain else closed_from(sc, lm)


def linearize(sc: Scenario | str | os.PathLike[str], loop: str = "plant", at: float = 0.0, *,
              controller: Any = None) -> Any:
    """Linearise the servo around its own trajectory at time ``at``.

    The result is a python-control ``StateSpace`` with named inputs, outputs and states.

    Parameters
    ----------
    sc : Scenario, str or path
        A servo scenario (``model = "servo"``), a file or a built-in name.
    loop : {"plant", "closed"}
        ``"plant"``: from ``u`` to ``y`` and ``x3`` (and ``xv`` with spool lag or the
        second-order valve), u held; a two-chamber cylinder's states are ``pa``, ``pb`` and its
        ``x3`` output is the load pressure the law sees.
        ``"closed"``: the scenario's law and observers around the plant, from ``yd``, its first
        three derivatives ``yd_dot``, ``yd_ddot``, ``yd_dddot`` (the law uses all four) and the
        load force ``d`` to ``y`` and ``u``; discrete-time at ``sim.control_period`` when the
        law is sampled (plant by ZOH, observers by Euler, as the core runs them; with
        ``sim.delay`` = j the j past samples of what the law measures are states).
    at : float
        Time [s] of the operating point: the run is simulated to ``at`` and linearised at the
        load pressure, spool opening and u it has there (0: the initial state).
    controller : callable, optional
        A law written in Python (docs/laws.md) in place of the scenario's: the run to ``at``
        is the law's, and for ``loop="closed"`` its u is differentiated (central differences)
        in what it reads and the reference there. A law that keeps ``state`` is held at its
        state there (its own dynamics are not in the model; said in ``ehpy_notes``).

    Returns
    -------
    control.StateSpace
        With ``sys.ehpy_at`` (the :class:`OperatingPoint`) and ``sys.ehpy_notes`` (assumptions,
        e.g. v_hat = x2 for Levant's differentiator, which is also warned as a
        :class:`LinearizationWarning`).

    Raises
    ------
    ScenarioError
        Not a servo scenario, an unknown ``loop``, ``at`` outside the run, no law to close
        (``controller.kind = "none"`` and no ``controller``), u at its limit at ``at``; with
        ``controller``, a control period of 0 or ``controller.l3 > 0``.
    ehpy.law.LawError
        When the Python law raises or returns a non-finite u, in its run or while linearised.

    Examples
    --------
    >>> import ehpy, control
    >>> sc = ehpy.Scenario.builtin("paper").replace(**{"controller.velocity": "measured"})
    >>> g = ehpy.linearize(sc, loop="plant")
    >>> g.input_labels, g.output_labels
    (['u'], ['y', 'x3'])
    >>> cl = ehpy.linearize(sc, loop="closed", at=0.5)
    >>> bool(all(cl.poles().real < 0))
    True
    """
    require_control()
    sc = _as_scenario(sc)
    _check_servo(sc)
    if loop not in ("plant", "closed"):
        raise ScenarioError(sc.source, "loop", loop, "must be \"plant\" or \"closed\"")
    op, held = _law_point(sc, at, controller)
    if loop == "plant":
        sys = to_statespace(plant_matrices(sc, op.x3, op.xv, op.u, op), "plant")
        notes = [n for n in [_not_linearised(sc, op)] if n]
        if _saturated(sc, op.u):
            notes.append(f"u = {op.u:.4g} is at its limit there: the input has no effect (B = 0)")
    else:
        sys, notes = _closed_system(sc, op, held)
    for note in notes:
        if not note.startswith("u = "):
            warnings.warn(note, LinearizationWarning, stacklevel=2)
    sys.ehpy_at = op
    sys.ehpy_notes = notes
    return sys


def _closed_system(sc: Scenario, op: OperatingPoint, held: HeldLaw | None,
                   loop_gain: bool = False) -> tuple[Any, list[str]]:
    """The closed loop (or its loop gain) as a StateSpace, with the notes on what it assumes."""
    ctl = sc.resolved["controller"]
    notes: list[str] = []
    if held is None:
        loop_parts_checks(sc, op.u)
    sys = to_statespace(_closed(sc, op, held, loop_gain), "loop" if loop_gain else "closed")
    # Levant's v_hat as x2 where the law reads it (a Python law: v_hat, or d_hat, which DOB 1 forms with it)
    reads = held.reads if held is not None else ({"v_hat"} if ctl["kind"] != "pid" else set())
    if ctl["velocity"] == "levant" and reads & {"v_hat", "d_hat"}:
        notes.insert(0, LEVANT_NOTE)
    if held is not None:
        notes += _held_notes(held)
    lab = _not_linearised(sc, op)
    if lab:
        notes.append(lab)
    return sys, notes


def loop_gain(sc: Scenario | str | os.PathLike[str], at: float = 0.0, *, controller: Any = None) -> Any:
    """The loop broken at the plant input, linearised at time ``at``.

    L goes from an injected u to the law's u, with the sign of negative feedback: the closed loop is L / (1 + L) at the break, so
    python-control's ``stability_margins(L)`` are the loop's gain and phase margins.

    Parameters
    ----------
    sc : Scenario, str or path
        A servo scenario with a law (see :func:`linearize`).
    at : float
        Time [s] of the operating point (see :func:`linearize`).
    controller : callable, optional
        A law written in Python in place of the scenario's (see :func:`linearize`).

    Returns
    -------
    control.StateSpace
        SISO, input ``u_in``, output ``u_law``; discrete-time at ``sim.control_period`` for a
        sampled law; with ``ehpy_at`` and ``ehpy_notes`` as :func:`linearize`'s.

    Raises
    ------
    ScenarioError
        As :func:`linearize` with ``loop="closed"``.

    See Also
    --------
    margins : Its gain and phase margins and crossover frequencies.

    Examples
    --------
    >>> import ehpy, control
    >>> sc = ehpy.Scenario.builtin("paper").replace(**{"controller.velocity": "measured"})
    >>> lg = ehpy.loop_gain(sc, at=0.5)
    >>> lg.input_labels, lg.output_labels
    (['u_in'], ['u_law'])
    """
    require_control()
    sc = _as_scenario(sc)
    _check_servo(sc)
    op, held = _law_point(sc, at, controller)
    lg, notes = _closed_system(sc, op, held, loop_gain=True)
    for note in notes:
        warnings.warn(note, LinearizationWarning, stacklevel=2)
    lg.ehpy_at = op
    lg.ehpy_notes = notes
    return lg


@dataclass
class Margins:
    """The loop gain and python-control's ``stability_margins`` of it: gain margin (a ratio;
    ``gain_margin_db`` in dB), phase margin [deg], stability margin (the least distance of L
    to −1) and their crossover frequencies in rad/s (python-control's unit), also in Hz
    (``f_phase_crossover``, ``f_gain_crossover``)."""

    loop: Any
    gain_margin: float
    phase_margin: float
    stability_margin: float
    w_phase_crossover: float
    w_gain_crossover: float
    w_stability: float
    notes: list[str] = field(default_factory=list)

    @property
    def gain_margin_db(self) -> float:
        return 20 * math.log10(self.gain_margin) if self.gain_margin > 0 and math.isfinite(self.gain_margin) \
            else (math.inf if not math.isfinite(self.gain_margin) else -math.inf)

    @property
    def f_phase_crossover(self) -> float:
        """Where the phase is −180°, [Hz] (the gain margin's frequency)."""
        return self.w_phase_crossover / (2 * math.pi)

    @property
    def f_gain_crossover(self) -> float:
        """Where |L| = 1, [Hz] (the phase margin's frequency)."""
        return self.w_gain_crossover / (2 * math.pi)


def margins(sc: Scenario | str | os.PathLike[str], at: float = 0.0, *, controller: Any = None) -> Margins:
    """Gain and phase margins of the loop broken at the plant input, linearised at ``at``.

    python-control's ``stability_margins`` of :func:`loop_gain`, with the loop gain itself.

    Parameters
    ----------
    sc : Scenario, str or path
        A servo scenario with a law (see :func:`linearize`).
    at : float
        Time [s] of the operating point.
    controller : callable, optional
        A law written in Python in place of the scenario's (see :func:`linearize`).

    Returns
    -------
    Margins
        ``loop`` (the ``control.StateSpace`` L), ``gain_margin`` (ratio), ``phase_margin``
        [deg], ``stability_margin``, the crossover frequencies ``w_phase_crossover``,
        ``w_gain_crossover``, ``w_stability`` [rad/s] and ``f_phase_crossover``,
        ``f_gain_crossover`` [Hz]. A margin that does not exist is ``inf``. The backstepping
        law's loop gain can cross 0 dB more than once; python-control reports the smallest
        margin, and the poles (:func:`linearize`) are the stability verdict.

    Raises
    ------
    ScenarioError
        As :func:`linearize` with ``loop="closed"``.

    See Also
    --------
    loop_gain : The loop gain L.

    Examples
    --------
    >>> import ehpy
    >>> sc = ehpy.Scenario.builtin("paper").replace(**{"controller.kind": "pid", "sim.control_period": 1e-4})
    >>> m = ehpy.margins(sc, at=0.5)
    >>> bool(m.phase_margin > 0), m.loop.dt
    (True, 0.0001)
    """
    control = require_control()
    lg = loop_gain(sc, at, controller=controller)
    return _margins_of(control, lg)


def _margins_of(control: Any, lg: Any) -> Margins:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # python-control's remarks on its method
        gm, pm, sm, wpc, wgc, wms = control.stability_margins(lg, returnall=False)
    gm, pm, wpc, wgc = _refined(lg, float(gm), float(pm), float(wpc), float(wgc))
    return Margins(lg, gm, pm, float(sm), wpc, wgc, float(wms), list(getattr(lg, "ehpy_notes", [])))


def _refined(lg: Any, gm: float, pm: float, wpc: float, wgc: float) -> tuple[float, float, float, float]:
    """python-control's crossovers solved exactly on L's own response: for a sampled loop it
    falls back to a frequency grid, a few % off. Each is refined only where it brackets a root."""
    from scipy.optimize import brentq

    def h(w: float) -> complex:
        return complex(np.asarray(lg(np.exp(1j * w * lg.dt) if lg.dt else 1j * w)).ravel()[0])

    top = math.pi / lg.dt if lg.dt else math.inf

    def root(f: Any, w0: float) -> float | None:
        if not (math.isfinite(w0) and w0 > 0):
            return None
        for r in (1.02, 1.1, 1.3):
            lo, hi = w0 / r, min(w0 * r, top * (1 - 1e-9))
            try:
                if f(lo) * f(hi) < 0:
                    return float(brentq(f, lo, hi, xtol=1e-12 * w0, rtol=1e-13))
            except ValueError:
                return None
        return None

    w = root(lambda x: abs(h(x)) - 1.0, wgc)
    if w is not None:
        wgc, pm = w, float((math.degrees(np.angle(h(w))) % 360.0) - 180.0)
    w = root(lambda x: h(x).imag, wpc)
    if w is not None and h(w).real < 0:
        wpc, gm = w, float(-1.0 / h(w).real)
    return gm, pm, wpc, wgc


def tracking_response(sys: Any, omega: np.ndarray) -> np.ndarray:
    """The closed loop's response of y to a reference yd = e^{jωt} (its derivatives
    (jω)^k·yd enter the law too): the complex gain at each ω [rad/s]."""
    omega = np.asarray(omega, dtype=float)
    out = np.zeros(omega.shape, dtype=complex)
    iy = sys.output_labels.index("y")
    h = np.asarray(sys(np.exp(1j * omega * sys.dt) if sys.dt else 1j * omega))  # once for every input
    for k, name in enumerate(CLOSED_INPUTS[:4]):
        j = sys.input_labels.index(name)
        out += (1j * omega) ** k * h[iy, j]
    return out


def _hz(w: float) -> str:
    return f"{w / (2 * math.pi):.4g} Hz"


@dataclass
class LoopSummary:
    """Poles, margins (loop broken at the plant input) and the tracking bandwidth; the
    frequencies in rad/s (python-control's unit), printed in Hz."""

    poles: np.ndarray
    gain_margin: float
    phase_margin: float
    w_gain_crossover: float
    w_phase_crossover: float
    bandwidth: float
    stable: bool
    dt: float
    notes: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        gm = "inf" if not np.isfinite(self.gain_margin) else f"{20 * math.log10(self.gain_margin):.4g} dB"
        pm = "inf" if not np.isfinite(self.phase_margin) else f"{self.phase_margin:.4g} deg"
        out = [f"discrete-time, period {self.dt:.4g} s" if self.dt else "continuous-time"]
        out.append("poles (%s):" % ("z" if self.dt else "1/s"))
        for p in sorted(self.poles, key=lambda z: -abs(z)):
            if p.imag < 0:
                continue
            s = f"  {p.real:.6g}" + (f" ± {p.imag:.6g}j" if p.imag > 0 else "")
            if self.dt:
                s += f"   |z| = {abs(p):.6f}"
            out.append(s)
        out.append("stable" if self.stable else "UNSTABLE")
        if np.isfinite(self.gain_margin) or np.isfinite(self.phase_margin):
            out.append(f"gain margin {gm} at {_hz(self.w_phase_crossover)}, phase margin {pm} at "
                       f"{_hz(self.w_gain_crossover)} (loop broken at the plant input)")
        else:
            out.append("gain margin inf, phase margin inf (loop broken at the plant input)")
        bw = "beyond the frequencies scanned (|y/yd| stays within 3 dB)" if not np.isfinite(self.bandwidth) \
            else _hz(self.bandwidth)
        out.append(f"tracking bandwidth (y/yd, -3 dB): {bw}")
        return out


def _omega_grid(dt: float) -> np.ndarray:
    top = math.pi / dt * 0.999 if dt else 1e6
    return np.logspace(-1, math.log10(top), 2000)


def summarize(sc: Scenario | str | os.PathLike[str], at: float = 0.0, *, controller: Any = None) -> LoopSummary:
    """Poles, gain and phase margins and tracking bandwidth of the closed loop at ``at``."""
    control = require_control()
    sc = _as_scenario(sc)
    _check_servo(sc)
    op, held = _law_point(sc, at, controller)
    cl, notes = _closed_system(sc, op, held)
    m = _margins_of(control, _closed_system(sc, op, held, loop_gain=True)[0])
    poles = np.asarray(cl.poles())
    stable = bool(np.all(np.abs(poles) < 1)) if cl.dt else bool(np.all(poles.real < 0))
    w = _omega_grid(cl.dt)
    mag = np.abs(tracking_response(cl, w))
    ref = mag[0]
    below = np.nonzero(mag < ref / math.sqrt(2))[0]
    bw = float(w[below[0]]) if len(below) else math.inf
    return LoopSummary(poles, m.gain_margin, m.phase_margin, m.w_gain_crossover, m.w_phase_crossover, bw, stable,
                       float(cl.dt or 0.0), notes)


def bode_figure(sc: Scenario | str | os.PathLike[str], loop: str = "closed", at: float = 0.0, *,
                controller: Any = None) -> Any:
    """The Bode figure of y/yd of the closed loop, or of u → y of the plant (a matplotlib Figure)."""
    from ..plots.bode import bode_axes
    sc = _as_scenario(sc)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LinearizationWarning)
        sys = linearize(sc, loop, at, controller=controller)
    w = _omega_grid(sys.dt)
    if loop == "closed":
        h = tracking_response(sys, w)
        label = "y / yd"
    else:
        h = np.asarray(sys(np.exp(1j * w * sys.dt) if sys.dt else 1j * w))[0, 0]
        label = "y / u [m/V]"
    return bode_axes(w / (2 * math.pi), h, label, f"{sc.source}: {loop} loop linearised at t = {at:g} s")


def bode_plot(sc: Scenario | str | os.PathLike[str], path: str | os.PathLike[str], loop: str = "closed",
              at: float = 0.0, *, controller: Any = None) -> None:
    """Writes a Bode plot (.png): y/yd of the closed loop, or u → y of the plant."""
    from ..plots.bode import save_png
    save_png(bode_figure(sc, loop, at, controller=controller), path)


def cli_law(spec: str | None) -> Any:
    """The law of ``--controller path/to/laws.py:Name`` (None without it)."""
    if spec is None:
        return None
    from ..law import is_law_spec, load_law
    if not is_law_spec(spec):
        raise ScenarioError("--controller", "--controller", spec, 'must be "path/to/laws.py:Name" '
                            "(a law written in Python; a built-in one is --set controller.kind=...)")
    return load_law(spec, None, "--controller", "--controller")


def run_with_law(cmd: Any, args: Any) -> int:
    """``cmd(args, law)`` with the law of ``--controller``; a law that raises is its run's
    status 5, said in one line (exit 3), as for ``ehpy simulate``."""
    import sys as _sys

    from ..law import LawError
    law = cli_law(getattr(args, "controller", None))
    try:
        return int(cmd(args, law))
    except LawError as e:
        print(f"ehpy: status 5 (law_error): {e}", file=_sys.stderr)
        return 3


def cmd_linearize(args: Any) -> int:
    return run_with_law(_linearize_cmd, args)


def _linearize_cmd(args: Any, law: Any) -> int:
    from ..scenario import load_scenario_arg as _scenario
    if args.plot is not None and not str(args.plot).endswith(".png"):
        raise ScenarioError("--plot", "--plot", args.plot, "the file must end in .png")
    sc = _scenario(args.scenario, args.set)
    require_control()
    head = f"{sc.source}: {args.loop} loop linearised at t = {args.at:g} s"  # printed once it worked
    if args.loop == "plant":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", LinearizationWarning)  # printed as notes below
            sys = linearize(sc, "plant", args.at, controller=law)
        print(head)
        op = sys.ehpy_at
        print(f"  operating point: x3 = {op.x3:.6g} Pa, xv = {op.xv:.6g} m, u = {op.u:.6g} V")
        print("  poles (1/s):")
        for p in sorted(np.asarray(sys.poles()), key=lambda z: -abs(z)):
            if p.imag >= 0:
                print(f"    {p.real:.6g}" + (f" ± {p.imag:.6g}j" if p.imag > 0 else ""))
        for note in sys.ehpy_notes:
            print("  note: " + note)
    else:
        with warnings.catch_warnings():
            # python-control's own remarks (e.g. its margin method) are not the user's concern
            warnings.simplefilter("ignore", UserWarning)
            s = summarize(sc, args.at, controller=law)
        print(head)
        for line in s.lines():
            print("  " + line)
        for note in s.notes:
            print("  note: " + note)
        if s.stable and (s.phase_margin < 0 or s.gain_margin < 1):
            print("  note: a negative margin beside stable poles: the loop gain at u crosses 0 dB or -180 deg more "
                  "than once and the smallest margin is reported; the poles are the stability verdict (docs/linear.md)")
    if args.plot:
        bode_plot(sc, args.plot, args.loop, args.at, controller=law)
        print(f"wrote {args.plot}")
    return 0


def add_parsers(sub: Any) -> None:
    """Registers ``ehpy linearize``."""
    s = sub.add_parser("linearize", help="linear model around the run's trajectory: poles, margins, bandwidth")
    s.add_argument("scenario", help="a scenario file or a built-in name")
    s.add_argument("--loop", choices=["plant", "closed"], default="closed",
                   help="the plant u -> y, x3, or the closed loop yd, d -> y, u (default: closed; ehpy.linearize's default is plant)")
    s.add_argument("--at", type=float, default=0.0, help="time of the operating point [s] (default 0)")
    s.add_argument("--plot", help="write a Bode plot (.png)")
    s.add_argument("--controller", metavar="LAWS.py:NAME", help="a law written in Python in place of the scenario's "
                   "(docs/laws.md; a law with state is held at its state there)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="change a key, e.g. --set plant.m=12")
    s.set_defaults(func=cmd_linearize)
