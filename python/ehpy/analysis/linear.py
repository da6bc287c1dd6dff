"""Linear models of the servo around its own trajectory (python-control ``StateSpace``).

``linearize(sc, loop="plant")`` is the plant from u to y and x3 (and the spool position xv with
spool lag); ``loop="closed"`` is the loop with the scenario's law and observers, from the
reference and the load force to y and u, continuous or, for a sampled law, discrete-time at the
control period. The matrices are those of the core's step-size guidance (the same analytic
linearisation), evaluated at the operating point the run reaches at time ``at``. See
``docs/linear.md``.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import _core
from ..errors import ScenarioError
from ..scenario import Scenario

INSTALL_HINT = "linear analysis needs python-control: pip install ehpy[control]"

#: Inputs of the closed loop: the reference, its first three derivatives (the law uses them all)
#: and the load force d [N].
CLOSED_INPUTS = ("yd", "yd_dot", "yd_ddot", "yd_dddot", "d")
CLOSED_OUTPUTS = ("y", "u")

#: Said (as a :class:`LinearizationWarning` and in ``sys.ehpy_notes``) when the law's velocity is
#: Levant's differentiator, which has no derivative at zero error.
LEVANT_NOTE = ("velocity = \"levant\": the differentiator has no derivative at zero error, so the loop is "
               "linearised with v_hat = x2 (an exact differentiator)")


def _not_linearised(sc: Scenario) -> str | None:
    """The lab-plant effects the scenario has that the linear model leaves out, said as a note."""
    p, sim = sc.resolved["plant"], sc.resolved["sim"]
    left = [name for name, on in (
        ('plant.cylinder = "two-chamber" (taken as the load-pressure cylinder)', p["cylinder"] == "two-chamber"),
        ("plant.valve_wn (the second-order servo valve)", p["valve_wn"] > 0),
        ("plant.fc, plant.fs (Stribeck friction)", p["fc"] > 0 or p["fs"] > 0),
        ("sim.delay (the DSP's delay)", sim["delay"] > 0),
        ("noise.position_quant (the sensor's quantisation)", sc.resolved["noise"]["position_quant"] > 0),
    ) if on]
    return "not in the linear model: " + "; ".join(left) if left else None


class LinearizationWarning(UserWarning):
    """An assumption the linear model makes that the nonlinear run does not."""


def require_control() -> Any:
    """The ``control`` module, or a :class:`ScenarioError` saying how to install it."""
    try:
        import control
    except ImportError:
        raise ScenarioError("", "", "", INSTALL_HINT) from None
    return control


def _as_scenario(sc: Scenario | str | os.PathLike[str]) -> Scenario:
    return sc if isinstance(sc, Scenario) else Scenario.from_arg(os.fspath(sc))


@dataclass(frozen=True)
class OperatingPoint:
    """Where the model is linearised: time, load pressure x3 [Pa], spool xv [m], u."""

    t: float
    x3: float
    xv: float
    u: float


def operating_point(sc: Scenario, at: float = 0.0) -> OperatingPoint:
    """Runs the scenario to ``at`` (rounded to the step grid) and reads x3, xv and u there;
    ``at = 0`` is the initial state with u at its value there."""
    sim = sc.resolved["sim"]
    dt, t_end = sim["dt"], sim["t_end"]
    if not (isinstance(at, (int, float)) and math.isfinite(at) and 0.0 <= at <= t_end):
        raise ScenarioError(sc.source, "at", at, f"must be a time in [0, sim.t_end = {t_end:g}] s")
    n = max(1, round(at / dt))
    run = sc.replace(**{"sim.t_end": n * dt, "sim.save_every": n, "sim.t_skip": 0.0})
    from ..simulate import simulate
    r = simulate(run, force=True)
    i = 0 if at == 0.0 else len(r.t) - 1
    if r.status == 1:
        raise ScenarioError(sc.source, "at", at, f"the run stopped (non-finite state) at t = {r.t[-1]:.4g} s, "
                            "before reaching this time")
    return OperatingPoint(float(r.t[i]), float(r["x3"][i]), float(r["xv"][i]), float(r["u"][i]))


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


def plant_matrices(sc: Scenario, x3: float, xv: float, u: float) -> Matrices:
    """The plant (u held) linearised at (x3, xv, u): states x1, x2, x3 (and xv with spool lag),
    input u, outputs y, x3 (and xv)."""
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


def loop_parts(sc: Scenario, x3: float, xv: float, u: float) -> LoopParts:
    """The law and observers linearised at (x3, xv, u), beside the plant (see :class:`LoopParts`)."""
    ctl = sc.resolved["controller"]
    if ctl["kind"] == "none":
        raise ScenarioError(sc.source, "controller.kind", "none", "no law to close the loop with; "
                            "use loop = \"plant\"")
    if _saturated(sc, u):
        raise ScenarioError(sc.source, "at", "", f"u = {u:.4g} is at its limit plant.u_max there: the loop is "
                            "open at this point; linearise at another time")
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


def _padded_parts(sc: Scenario, x3: float, xv: float, u: float) -> tuple[Any, ...]:
    """`loop_parts` with the law's gains on (x1, x2, x3) padded to all the plant's states:
    (parts, A, B, plant states, observer states, kx, aox)."""
    lp = loop_parts(sc, x3, xv, u)
    pa, pb = lp.plant.a, lp.plant.b
    npl, no = pa.shape[0], lp.aoo.shape[0]
    kx = np.zeros(npl)
    kx[:3] = lp.kx
    aox = np.zeros((no, npl))
    aox[:, :3] = lp.aox
    return lp, pa, pb, npl, no, kx, aox


def closed_matrices(sc: Scenario, x3: float, xv: float, u: float) -> Matrices:
    """The closed loop at (x3, xv, u): continuous when the law runs continuously, else the
    sampled-data loop over one control period (plant held by ZOH, law at the samples, observers
    by explicit Euler at the period, as the core runs them). Inputs :data:`CLOSED_INPUTS`,
    outputs :data:`CLOSED_OUTPUTS`."""
    lp, pa, pb, npl, no, kx, aox = _padded_parts(sc, x3, xv, u)
    k = np.concatenate([kx, lp.ko])
    # inputs: yd, ẏd, ÿd, yd‴, d
    kin = np.concatenate([lp.kr, [0.0]])
    period = sc.resolved["sim"]["control_period"]
    n = npl + no
    c = np.zeros((2, n))
    c[0, 0] = 1.0
    c[1, :] = k
    dmat = np.zeros((2, 5))
    dmat[1, :] = kin
    if period <= 0:
        a = np.zeros((n, n))
        a[:npl, :npl] = pa + pb @ kx[None, :]
        a[:npl, npl:] = pb @ lp.ko[None, :]
        a[npl:, :npl] = aox
        a[npl:, npl:] = lp.aoo
        b = np.zeros((n, 5))
        b[:npl, :4] = pb @ lp.kr[None, :]
        b[:npl, 4:] = lp.bd
        b[npl:, :4] = lp.bor
        dt = 0.0
    else:
        from scipy.linalg import expm
        aug = np.zeros((npl + 2, npl + 2))
        aug[:npl, :npl] = pa
        aug[:npl, npl] = pb[:, 0]
        aug[:npl, npl + 1] = lp.bd[:, 0]
        e = expm(aug * period)
        phi, gu, gd = e[:npl, :npl], e[:npl, npl:npl + 1], e[:npl, npl + 1:]
        a = np.zeros((n, n))
        a[:npl, :npl] = phi + gu @ kx[None, :]
        a[:npl, npl:] = gu @ lp.ko[None, :]
        a[npl:, :npl] = period * aox
        a[npl:, npl:] = np.eye(no) + period * lp.aoo
        b = np.zeros((n, 5))
        b[:npl, :4] = gu @ lp.kr[None, :]
        b[:npl, 4:] = gd
        b[npl:, :4] = period * lp.bor
        dt = period
    return Matrices(a, b, c, dmat, lp.plant.states + lp.obs, list(CLOSED_INPUTS), list(CLOSED_OUTPUTS), dt)


def loop_gain(sc: Scenario, x3: float, xv: float, u: float) -> Matrices:
    """The loop broken at the plant input: the SISO L from an injected u to the law's u, with
    the sign for negative feedback (closed loop = L / (1 + L) at the break), for margins."""
    lp, pa, pb, npl, no, kx, aox = _padded_parts(sc, x3, xv, u)
    period = sc.resolved["sim"]["control_period"]
    n = npl + no
    if period > 0:
        from scipy.linalg import expm
        aug = np.zeros((npl + 1, npl + 1))
        aug[:npl, :npl] = pa
        aug[:npl, npl] = pb[:, 0]
        e = expm(aug * period)
        pa, pb = e[:npl, :npl], e[:npl, npl:npl + 1]
        aox, aoo = period * aox, np.eye(no) + period * lp.aoo
    else:
        aoo = lp.aoo
    a = np.zeros((n, n))
    a[:npl, :npl] = pa
    a[npl:, :npl] = aox
    a[npl:, npl:] = aoo
    b = np.zeros((n, 1))
    b[:npl] = pb
    c = -np.concatenate([kx, lp.ko])[None, :]
    return Matrices(a, b, c, np.zeros((1, 1)), lp.plant.states + lp.obs, ["u_in"], ["u_law"],
                    max(period, 0.0))


def to_statespace(m: Matrices, name: str) -> Any:
    control = require_control()
    return control.ss(m.a, m.b, m.c, m.d, max(0, m.dt), inputs=m.inputs, outputs=m.outputs,
                      states=m.states, name=name)


def linearize(sc: Scenario | str | os.PathLike[str], loop: str = "plant", at: float = 0.0) -> Any:
    """Linearise the servo around its own trajectory at time ``at``.

    The result is a python-control ``StateSpace`` with named inputs, outputs and states.

    Parameters
    ----------
    sc : Scenario, str or path
        A servo scenario (``model = "servo"``), a file or a built-in name.
    loop : {"plant", "closed"}
        ``"plant"``: from ``u`` to ``y`` and ``x3`` (and ``xv`` with spool lag), u held.
        ``"closed"``: the scenario's law and observers around the plant, from ``yd``, its first
        three derivatives ``yd_dot``, ``yd_ddot``, ``yd_dddot`` (the law uses all four) and the
        load force ``d`` to ``y`` and ``u``; discrete-time at ``sim.control_period`` when the
        law is sampled (plant by ZOH, observers by Euler, as the core runs them).
    at : float
        Time [s] of the operating point: the run is simulated to ``at`` and linearised at the
        load pressure, spool opening and u it has there (0: the initial state).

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
        (``controller.kind = "none"``), u at its limit at ``at``, or python-control missing.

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
    op = operating_point(sc, at)
    notes: list[str] = []
    if loop == "plant":
        sys = to_statespace(plant_matrices(sc, op.x3, op.xv, op.u), "plant")
    else:
        ctl = sc.resolved["controller"]
        if ctl["kind"] in ("backstepping-dob", "backstepping") and ctl["velocity"] == "levant":
            notes.append(LEVANT_NOTE)
            warnings.warn(LEVANT_NOTE, LinearizationWarning, stacklevel=2)
        sys = to_statespace(closed_matrices(sc, op.x3, op.xv, op.u), "closed")
    lab = _not_linearised(sc)
    if lab:
        notes.append(lab)
        warnings.warn(lab, LinearizationWarning, stacklevel=2)
    if _saturated(sc, op.u) and loop == "plant":
        notes.append(f"u = {op.u:.4g} is at its limit there: the input has no effect (B = 0)")
    sys.ehpy_at = op
    sys.ehpy_notes = notes
    return sys


def tracking_response(sys: Any, omega: np.ndarray) -> np.ndarray:
    """The closed loop's response of y to a reference yd = e^{jωt} (its derivatives
    (jω)^k·yd enter the law too): the complex gain at each ω [rad/s]."""
    omega = np.asarray(omega, dtype=float)
    out = np.zeros(omega.shape, dtype=complex)
    iy = sys.output_labels.index("y")
    for k, name in enumerate(CLOSED_INPUTS[:4]):
        j = sys.input_labels.index(name)
        h = sys(np.exp(1j * omega * sys.dt) if sys.dt else 1j * omega)
        out += (1j * omega) ** k * np.asarray(h)[iy, j]
    return out


@dataclass
class LoopSummary:
    """Poles, margins (loop broken at the plant input) and the tracking bandwidth."""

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
        gm = "inf" if not np.isfinite(self.gain_margin) else f"{20 * math.log10(self.gain_margin):.2f} dB"
        pm = "inf" if not np.isfinite(self.phase_margin) else f"{self.phase_margin:.2f} deg"
        out = [f"discrete-time, period {self.dt:.3g} s" if self.dt else "continuous-time"]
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
            out.append(f"gain margin {gm} at {self.w_phase_crossover:.4g} rad/s, phase margin {pm} at "
                       f"{self.w_gain_crossover:.4g} rad/s (loop broken at the plant input)")
        else:
            out.append("gain margin inf, phase margin inf (loop broken at the plant input)")
        bw = "beyond the frequencies scanned (|y/yd| stays within 3 dB)" if not np.isfinite(self.bandwidth) \
            else f"{self.bandwidth:.4g} rad/s ({self.bandwidth / (2 * math.pi):.4g} Hz)"
        out.append(f"tracking bandwidth (y/yd, -3 dB): {bw}")
        return out


def _omega_grid(dt: float) -> np.ndarray:
    top = math.pi / dt * 0.999 if dt else 1e6
    return np.logspace(-1, math.log10(top), 2000)


def summarize(sc: Scenario | str | os.PathLike[str], at: float = 0.0) -> LoopSummary:
    """Poles, gain and phase margins and tracking bandwidth of the closed loop at ``at``."""
    control = require_control()
    sc = _as_scenario(sc)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LinearizationWarning)
        cl = linearize(sc, "closed", at)
    op = cl.ehpy_at
    lg = to_statespace(loop_gain(sc, op.x3, op.xv, op.u), "loop")
    gm, pm, _, wpc, wgc, _ = control.stability_margins(lg, returnall=False)
    poles = np.asarray(cl.poles())
    stable = bool(np.all(np.abs(poles) < 1)) if cl.dt else bool(np.all(poles.real < 0))
    w = _omega_grid(cl.dt)
    mag = np.abs(tracking_response(cl, w))
    ref = mag[0]
    below = np.nonzero(mag < ref / math.sqrt(2))[0]
    bw = float(w[below[0]]) if len(below) else math.inf
    return LoopSummary(poles, float(gm), float(pm), float(wgc), float(wpc), bw, stable, float(cl.dt or 0.0),
                       list(cl.ehpy_notes))


def bode_plot(sc: Scenario | str | os.PathLike[str], path: str | os.PathLike[str], loop: str = "closed",
              at: float = 0.0) -> None:
    """Writes a Bode plot (.png): y/yd of the closed loop, or u → y of the plant."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..result import atomic_write
    sc = _as_scenario(sc)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LinearizationWarning)
        sys = linearize(sc, loop, at)
    w = _omega_grid(sys.dt)
    if loop == "closed":
        h = tracking_response(sys, w)
        label = "y / yd"
    else:
        h = np.asarray(sys(1j * w))[0, 0]
        label = "y / u [m]"
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    ax1.semilogx(w / (2 * math.pi), 20 * np.log10(np.abs(h)))
    ax1.set_ylabel(f"|{label}| [dB]")
    ax1.grid(True, which="both", alpha=0.3)
    ax2.semilogx(w / (2 * math.pi), np.degrees(np.unwrap(np.angle(h))))
    ax2.set_ylabel("phase [deg]")
    ax2.set_xlabel("frequency [Hz]")
    ax2.grid(True, which="both", alpha=0.3)
    ax1.set_title(f"{sc.source}: {loop} loop linearised at t = {at:g} s")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110), ".png")
    plt.close(fig)


def cmd_linearize(args: Any) -> int:
    from ..cli import _scenario
    if args.plot is not None and not str(args.plot).endswith(".png"):
        raise ScenarioError("--plot", "--plot", args.plot, "the file must end in .png")
    sc = _scenario(args.scenario, args.set)
    require_control()
    head = f"{sc.source}: {args.loop} loop linearised at t = {args.at:g} s"  # printed once it worked
    if args.loop == "plant":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", LinearizationWarning)  # printed as notes below
            sys = linearize(sc, "plant", args.at)
        print(head)
        op = sys.ehpy_at
        print(f"  operating point: x3 = {op.x3:.6g} Pa, xv = {op.xv:.6g} m, u = {op.u:.6g}")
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
            s = summarize(sc, args.at)
        print(head)
        for line in s.lines():
            print("  " + line)
        for note in s.notes:
            print("  note: " + note)
        if s.stable and (s.phase_margin < 0 or s.gain_margin < 1):
            print("  note: a negative margin beside stable poles: the loop gain at u crosses 0 dB or -180 deg more "
                  "than once and the smallest margin is reported; the poles are the stability verdict (docs/linear.md)")
    if args.plot:
        bode_plot(sc, args.plot, args.loop, args.at)
        print(f"wrote {args.plot}")
    return 0


def add_parsers(sub: Any) -> None:
    """Registers ``ehpy linearize``."""
    s = sub.add_parser("linearize", help="linear model around the run's trajectory: poles, margins, bandwidth "
                       "(needs python-control: pip install ehpy[control])")
    s.add_argument("scenario", help="a scenario file or a built-in name")
    s.add_argument("--loop", choices=["plant", "closed"], default="closed",
                   help="the plant u -> y, x3, or the closed loop yd, d -> y, u (default: closed; ehpy.linearize's default is plant)")
    s.add_argument("--at", type=float, default=0.0, help="time of the operating point [s] (default 0)")
    s.add_argument("--plot", help="write a Bode plot (.png)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="change a key, e.g. --set plant.m=12")
    s.set_defaults(func=cmd_linearize)
