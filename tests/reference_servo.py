"""Independent SciPy reference of the servo closed loop (docs/model.md, docs/numerics.md).

Written from the specification only, never from ehpy code, so that the Rust core can be checked
against it. Everything here is plain Python / NumPy / SciPy.

State layout of the closed loop:

* ``velocity="measured"`` (v = x2): ``s = [x1, x2, x3, p, r]``
* ``velocity="levant"`` (v = z1 of the first-order Levant differentiator):
  ``s = [x1, x2, x3, p, r, z0, z1]``

``p`` is the auxiliary state of DOB 1 (d_hat = p - l0*m*v), ``r`` the one of DOB 2
(D3_hat = r + l3*x3). Both observers start at a zero estimate.

The smooth ``measured`` loop is integrated with ``scipy.integrate.solve_ivp`` at tight
tolerances (:func:`simulate_reference`); the Levant loop has sign switches and is integrated with
the fixed-step RK4 of docs/numerics.md, controller evaluated at every stage (:func:`simulate_fixed_step`).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy.integrate import solve_ivp

__all__ = [
    "closed_loop_rhs",
    "controller",
    "disturbance",
    "dob1_error_closed_form",
    "dob2_error_closed_form",
    "error_coordinates",
    "flow_disturbance",
    "hydraulic_natural_frequency",
    "initial_state",
    "levant_differentiate",
    "levant_rhs",
    "paper_params",
    "reference_signal",
    "simulate_fixed_step",
    "simulate_reference",
]


def paper_params(**overrides) -> dict:
    """Plant, observer and gain defaults of docs/keys.md, as one flat dict.

    Keyword arguments override entries (unknown keys are refused).
    """
    P = {
        # plant (docs/model.md, Servo plant)
        "m": 10.0,
        "k": 50.0,
        "b": 1000.0,
        "ap": 4.812e-4,
        "beta_e": 1.8e9,
        "vt": 6.2e-5,
        "ctl": 2.48815e-14,
        "w": 5.2e-3,
        "rho": 840.0,
        "cd": 0.6,
        "kv": 1.33e-5,
        "ps": 12e6,
        "x0": (0.0, 0.0, 0.0),
        # the controller's and observers' model of the plant: overrides of the plant keys above
        # (empty: the model equals the plant, as in the paper)
        "model": {},
        # controller (docs/model.md, Controllers)
        "controller": "backstepping-dob",  # or "backstepping" (d_hat = D3_hat = 0)
        "k1": 350.0,
        "k2": 1700.0,
        "k3": 130.0,
        "l0": 1490.0,
        "l3": 0.0,
        "eps": 1e-3,
        "velocity": "measured",  # or "levant"
        "u_max": math.inf,  # input limit: the valve (and DOB 2's model valve) see clip(u)
        # Levant first-order differentiator (docs/model.md, Observers)
        "levant_l": 50.0,
        "levant_lambda1": 1.5,
        "levant_lambda0": 1.1,
        # reference: sine (docs/model.md, References and disturbances)
        "ref_offset": 0.0,
        "ref_amplitude": 0.02,
        "ref_frequency": 0.5,
        "ref_phase": 0.0,
        # force disturbance d(t) [N]
        "d_offset": 200.0,
        "d_amplitude": 100.0,
        "d_frequency": 1.0,
        "d_phase": 0.0,
        "d_step": 0.0,
        "d_step_time": math.inf,
        # flow disturbance qd(t) [m^3/s]
        "qd_offset": 0.0,
        "qd_amplitude": 0.0,
        "qd_frequency": 0.0,
        "qd_phase": 0.0,
        "qd_step": 0.0,
        "qd_step_time": math.inf,
    }
    unknown = set(overrides) - set(P)
    if unknown:
        raise KeyError(f"unknown parameter(s): {sorted(unknown)}")
    P.update(overrides)
    return P


def hydraulic_natural_frequency(P: dict) -> float:
    """sqrt(4 βe Ap² / (Vt m)) [rad/s] (≈ 1640 for the paper plant)."""
    return math.sqrt(4.0 * P["beta_e"] * P["ap"] ** 2 / (P["vt"] * P["m"]))


# --------------------------------------------------------------------------- signals


def reference_signal(t: float, P: dict) -> tuple[float, float, float, float]:
    """Sine reference yd = offset + A sin(2πf t + phase) and its exact derivatives 1..3."""
    A = P["ref_amplitude"]
    om = 2.0 * math.pi * P["ref_frequency"]
    th = om * t + P["ref_phase"]
    s, c = math.sin(th), math.cos(th)
    return (
        P["ref_offset"] + A * s,
        A * om * c,
        -A * om * om * s,
        -A * om * om * om * c,
    )


def _sine_plus_step(t: float, P: dict, pre: str) -> float:
    val = P[pre + "offset"] + P[pre + "amplitude"] * math.sin(
        2.0 * math.pi * P[pre + "frequency"] * t + P[pre + "phase"]
    )
    if t >= P[pre + "step_time"]:
        val += P[pre + "step"]
    return val


def disturbance(t: float, P: dict) -> float:
    """Load force d(t) = offset + amplitude sin(2πf t + phase) + step after step_time [N]."""
    return _sine_plus_step(t, P, "d_")


def disturbance_rate(t: float, P: dict) -> float:
    """ḋ(t) (the step contributes nothing away from step_time)."""
    om = 2.0 * math.pi * P["d_frequency"]
    return P["d_amplitude"] * om * math.cos(om * t + P["d_phase"])


def flow_disturbance(t: float, P: dict) -> float:
    """Flow disturbance qd(t), same form as d(t) [m^3/s]."""
    return _sine_plus_step(t, P, "qd_")


# --------------------------------------------------------------------------- plant pieces


def _sgn0(a: float) -> float:
    """sgn with sgn(0) = 0."""
    return (a > 0.0) - (a < 0.0)


def _ssqrt(a: float) -> float:
    """sgn(a)·sqrt(|a|)."""
    return math.copysign(math.sqrt(abs(a)), a) if a != 0.0 else 0.0


def valve_flow(u: float, x3: float, P: dict) -> float:
    """QL = Cd w xv ssqrt((Ps − sgn(xv) x3)/ρ), xv = kv u (no saturation)."""
    xv = P["kv"] * u
    if xv == 0.0:
        return 0.0
    dp = P["ps"] - x3 if xv > 0.0 else P["ps"] + x3
    return P["cd"] * P["w"] * xv * _ssqrt(dp / P["rho"])


def _limit(u: float, P: dict) -> float:
    return min(max(u, -P["u_max"]), P["u_max"])


def _g(P: dict) -> float:
    return 4.0 * P["beta_e"] * P["cd"] * P["w"] * P["kv"] / (P["vt"] * math.sqrt(P["rho"]))


def initial_state(P: dict) -> np.ndarray:
    """Initial closed-loop state: plant x0, d_hat(0) = 0, D3_hat(0) = 0,
    Levant z0 = y(0), z1 = 0."""
    x1, x2, x3 = (float(v) for v in P["x0"])
    lm = P["l0"] * _model(P)["m"]
    if P["velocity"] == "measured":
        v = x2
        return np.array([x1, x2, x3, lm * v, -P["l3"] * x3])
    if P["velocity"] == "levant":
        v = 0.0
        return np.array([x1, x2, x3, lm * v, -P["l3"] * x3, x1, 0.0])
    raise ValueError(f"velocity must be 'measured' or 'levant', not {P['velocity']!r}")


# --------------------------------------------------------------------------- controller


def _model(P: dict) -> dict:
    """Parameters as the controller and observers know them."""
    return {**P, **P["model"]} if P["model"] else P


def controller(t: float, s, P: dict) -> dict:
    """Backstepping(-DOB) law of docs/model.md at state s. Returns u and all intermediate terms."""
    P = _model(P)
    x1, x2, x3, p, r = s[0], s[1], s[2], s[3], s[4]
    m, k, b, ap = P["m"], P["k"], P["b"], P["ap"]
    be, vt, ctl, ps = P["beta_e"], P["vt"], P["ctl"], P["ps"]
    k1, k2, k3, l0, l3 = P["k1"], P["k2"], P["k3"], P["l0"], P["l3"]

    v = x2 if P["velocity"] == "measured" else s[6]
    yd, yd1, yd2, yd3 = reference_signal(t, P)

    if P["controller"] == "backstepping-dob":
        d_hat = p - l0 * m * v
        d3_hat = r + l3 * x3
    elif P["controller"] == "backstepping":
        d_hat = 0.0
        d3_hat = 0.0
    else:
        raise ValueError(f"controller {P['controller']!r} not in the reference")

    z1 = x1 - yd
    z2 = v - yd1 + k1 * z1
    alpha2 = (k * x1 + b * v + d_hat + m * (yd2 - k1 * (v - yd1) - k2 * z2 - z1)) / ap
    z3 = x3 - alpha2
    c1 = k - m * (k1 * k2 + 1.0)
    c2 = b - m * (k1 + k2)
    x2dot_model = (ap * x3 - k * x1 - b * v - d_hat) / m
    alpha2_dot = (
        c1 * v
        + c2 * x2dot_model
        + m * yd3
        + m * (k1 + k2) * yd2
        + m * (k1 * k2 + 1.0) * yd1
    ) / ap
    phi = (
        (4.0 * be * ap / vt) * v
        + (4.0 * be * ctl / vt) * x3
        + alpha2_dot
        - k3 * z3
        - (ap / m) * z2
        - d3_hat
    )
    sg = 1.0 if phi >= 0.0 else -1.0
    u = phi / (_g(P) * math.sqrt(max(ps - sg * x3, P["eps"] * ps)))
    return {
        "u": u, "v": v, "d_hat": d_hat, "d3_hat": d3_hat, "z1": z1, "z2": z2, "z3": z3,
        "alpha2": alpha2, "alpha2_dot": alpha2_dot, "phi": phi,
        "yd": yd, "yd1": yd1, "yd2": yd2, "yd3": yd3,
    }


# --------------------------------------------------------------------------- closed loop


def levant_rhs(z0: float, z1: float, y: float, L: float, lam1: float = 1.5, lam0: float = 1.1):
    """First-order Levant differentiator (docs/model.md, Observers): returns (z0', z1'), sgn(0) = 0."""
    e = z0 - y
    sg = _sgn0(e)
    return -lam1 * math.sqrt(L) * math.sqrt(abs(e)) * sg + z1, -lam0 * L * sg


def closed_loop_rhs(t: float, s, P: dict) -> list[float]:
    """Right-hand side of plant + observers + controller (no valve lag, no noise; the valve sees u
    clipped to ±u_max)."""
    x1, x2, x3, r = s[0], s[1], s[2], s[4]
    m, k, b, ap = P["m"], P["k"], P["b"], P["ap"]
    be, vt, ctl = P["beta_e"], P["vt"], P["ctl"]
    l0, l3 = P["l0"], P["l3"]

    c = controller(t, s, P)
    u, v = _limit(c["u"], P), c["v"]
    ql = valve_flow(u, x3, P)
    M = _model(P)
    d = disturbance(t, P)
    qd = flow_disturbance(t, P)

    dx1 = x2
    dx2 = (ap * x3 - k * x1 - b * x2 - d) / m
    dx3 = (4.0 * be / vt) * (-ap * x2 - ctl * x3 + ql - qd)
    # DOB 1, with the velocity the controller uses and the model parameters
    dp = l0 * (M["ap"] * x3 - M["k"] * x1 - M["b"] * v - s[3] + l0 * M["m"] * v)
    # DOB 2 (model valve flow)
    f3 = (4.0 * M["beta_e"] / M["vt"]) * (-M["ap"] * v - M["ctl"] * x3 + valve_flow(u, x3, M))
    dr = -l3 * (f3 + r + l3 * x3)
    out = [dx1, dx2, dx3, dp, dr]
    if P["velocity"] == "levant":
        dz0, dz1 = levant_rhs(
            s[5], s[6], x1, P["levant_l"], P["levant_lambda1"], P["levant_lambda0"]
        )
        out += [dz0, dz1]
    return out


def _outputs(t: np.ndarray, S: np.ndarray, P: dict) -> dict:
    """Derived signals at the stored points; S has shape (n_states, T)."""
    n = len(t)
    keys = ("u", "v", "d_hat", "d3_hat", "yd", "z1", "z2", "z3")
    res = {key: np.empty(n) for key in keys}
    for i in range(n):
        c = controller(float(t[i]), S[:, i], P)
        for key in keys:
            res[key][i] = c[key]
    d = np.array([disturbance(float(ti), P) for ti in t])
    out = {
        "t": np.asarray(t, dtype=float),
        "x1": S[0].copy(),
        "x2": S[1].copy(),
        "x3": S[2].copy(),
        "p": S[3].copy(),
        "r": S[4].copy(),
        "u": np.clip(res["u"], -P["u_max"], P["u_max"]),
        "v_hat": res["v"],
        "d_hat": res["d_hat"],
        "d3_hat": res["d3_hat"],
        "yd": res["yd"],
        "e": S[0] - res["yd"],
        "d": d,
        "z1": res["z1"],
        "z2": res["z2"],
        "z3": res["z3"],
    }
    if S.shape[0] > 5:
        out["z0"] = S[5].copy()
        out["z1_levant"] = S[6].copy()
    return out


DEFAULT_ATOL = (1e-14, 1e-12, 1e-3, 1e-6, 1e-3)


def simulate_reference(
    t_end: float,
    t_eval=None,
    P: dict | None = None,
    method: str = "DOP853",
    rtol: float = 1e-12,
    atol=DEFAULT_ATOL,
    max_step: float = 2e-4,
) -> dict:
    """Integrate the measured-velocity closed loop with ``solve_ivp``.

    Returns a dict of arrays at ``t_eval`` (default: 1e-4 grid incl. 0 and t_end): t, x1, x2,
    x3, u, d_hat, and also p, r, v_hat, d3_hat, yd, e, d, z1, z2, z3, plus ``nfev``.
    The integration is split at disturbance step times so no discontinuity is crossed.
    """
    P = paper_params() if P is None else P
    if P["velocity"] != "measured":
        raise ValueError("simulate_reference integrates the smooth measured-velocity loop; "
                         "use simulate_fixed_step for velocity='levant'")
    if t_eval is None:
        n = round(t_end / 1e-4)
        t_eval = np.linspace(0.0, t_end, n + 1)
    t_eval = np.asarray(t_eval, dtype=float)
    breaks = sorted(
        {0.0, float(t_end)}
        | {tb for tb in (P["d_step_time"], P["qd_step_time"]) if 0.0 < tb < t_end}
    )
    s = initial_state(P)
    S = np.empty((len(s), len(t_eval)))
    nfev = 0
    for a, bnd in itertools.pairwise(breaks):
        last = bnd == breaks[-1]
        mask = (t_eval >= a) & ((t_eval <= bnd) if last else (t_eval < bnd))
        te = np.append(t_eval[mask], bnd) if not last else t_eval[mask]
        sol = solve_ivp(
            closed_loop_rhs, (a, bnd), s, method=method, rtol=rtol, atol=np.asarray(atol),
            t_eval=te, args=(P,), max_step=max_step,
        )
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed: {sol.message}")
        S[:, mask] = sol.y[:, : mask.sum()]
        nfev += sol.nfev
        if not last:
            s = sol.y[:, -1]
    out = _outputs(t_eval, S, P)
    out["nfev"] = nfev
    return out


def simulate_fixed_step(
    P: dict | None = None,
    dt: float = 1e-5,
    n_steps: int = 20000,
    save_every: int = 10,
    method: str = "rk4",
) -> dict:
    """Fixed-step integration (``rk4`` or ``euler``) on the grid t_i = i·dt, controller and
    observers evaluated at every stage (docs/numerics.md). Works for both velocity sources.
    Stores steps 0, save_every, 2·save_every, ... (and returns the same dict as
    :func:`simulate_reference`)."""
    P = paper_params() if P is None else P
    s = initial_state(P)
    ns = len(s)
    idx = list(range(0, n_steps + 1, save_every))
    S = np.empty((ns, len(idx)))
    S[:, 0] = s
    j = 1
    s = [float(v) for v in s]
    f = closed_loop_rhs
    for i in range(n_steps):
        t = i * dt
        if method == "rk4":
            k1 = f(t, s, P)
            k2 = f(t + 0.5 * dt, [s[q] + 0.5 * dt * k1[q] for q in range(ns)], P)
            k3 = f(t + 0.5 * dt, [s[q] + 0.5 * dt * k2[q] for q in range(ns)], P)
            k4 = f((i + 1) * dt, [s[q] + dt * k3[q] for q in range(ns)], P)
            s = [
                s[q] + dt / 6.0 * (k1[q] + 2.0 * k2[q] + 2.0 * k3[q] + k4[q])
                for q in range(ns)
            ]
        elif method == "euler":
            k1 = f(t, s, P)
            s = [s[q] + dt * k1[q] for q in range(ns)]
        else:
            raise ValueError(method)
        if (i + 1) % save_every == 0:
            S[:, j] = s
            j += 1
    t_save = np.array(idx, dtype=float) * dt
    return _outputs(t_save, S, P)


# --------------------------------------------------------------------------- observers alone


def levant_differentiate(
    y,
    t_end: float,
    dt: float,
    L: float = 50.0,
    lam1: float = 1.5,
    lam0: float = 1.1,
    method: str = "rk4",
    z_init: tuple[float, float] | None = None,
):
    """Run the first-order Levant differentiator on a signal.

    ``y`` is a callable y(t) (evaluated at the RK stage times) or an array sampled on the grid
    i·dt (then held constant over each step, i.e. a sampled measurement).
    Returns (t, z0, z1) on the grid 0..t_end.
    """
    n = round(t_end / dt)
    t = np.arange(n + 1) * dt
    if callable(y):
        yf = y
        y0 = float(y(0.0))
    else:
        ys = np.asarray(y, dtype=float)

        def yf(tt, _ys=ys):
            return float(_ys[min(int(tt / dt + 1e-9), len(_ys) - 1)])

        y0 = float(ys[0])
    z0, z1 = (y0, 0.0) if z_init is None else z_init
    Z0 = np.empty(n + 1)
    Z1 = np.empty(n + 1)
    Z0[0], Z1[0] = z0, z1
    for i in range(n):
        ti = i * dt
        if method == "rk4":
            if callable(y):
                ya, yb, yc = yf(ti), yf(ti + 0.5 * dt), yf((i + 1) * dt)
            else:
                ya = yb = yc = yf(ti)
            a0, a1 = levant_rhs(z0, z1, ya, L, lam1, lam0)
            b0, b1 = levant_rhs(z0 + 0.5 * dt * a0, z1 + 0.5 * dt * a1, yb, L, lam1, lam0)
            c0, c1 = levant_rhs(z0 + 0.5 * dt * b0, z1 + 0.5 * dt * b1, yb, L, lam1, lam0)
            d0, d1 = levant_rhs(z0 + dt * c0, z1 + dt * c1, yc, L, lam1, lam0)
            z0 += dt / 6.0 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
            z1 += dt / 6.0 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
        elif method == "euler":
            a0, a1 = levant_rhs(z0, z1, yf(ti), L, lam1, lam0)
            z0 += dt * a0
            z1 += dt * a1
        else:
            raise ValueError(method)
        Z0[i + 1], Z1[i + 1] = z0, z1
    return t, Z0, Z1


def dob1_error_closed_form(t, P: dict, d_tilde0: float | None = None):
    """Closed form of the DOB 1 estimation error d̃ = d − d̂ with exact velocity (v = x2).

    d̃' = −l0 d̃ + ḋ. For d = c + A sin(ωt + φ) (no step):
    d̃(t) = (d̃0 − ss(0)) e^{−l0 t} + ss(t), with the forced part
    ss(t) = A ω (l0 cos(ωt+φ) + ω sin(ωt+φ)) / (l0² + ω²).
    d̃0 defaults to d(0) − 0 (the observer starts at d̂ = 0).
    """
    t = np.asarray(t, dtype=float)
    l0 = P["l0"]
    A = P["d_amplitude"]
    om = 2.0 * math.pi * P["d_frequency"]
    ph = P["d_phase"]

    def ss(tt):
        return A * om * (l0 * np.cos(om * tt + ph) + om * np.sin(om * tt + ph)) / (l0**2 + om**2)

    if d_tilde0 is None:
        d_tilde0 = disturbance(0.0, P)
    return (d_tilde0 - ss(0.0)) * np.exp(-l0 * t) + ss(t)


def dob2_error_closed_form(t, P: dict, D3_tilde0: float | None = None):
    """Closed form of D̃3 = D3 − D̂3 for a constant qd (offset only), v = x2: decays as e^{−l3 t}.

    D3 = −(4βe/Vt)·qd; D̂3(0) = 0, so D̃3(0) = D3(0).
    """
    t = np.asarray(t, dtype=float)
    D3 = -(4.0 * P["beta_e"] / P["vt"]) * flow_disturbance(0.0, P)
    if D3_tilde0 is None:
        D3_tilde0 = D3
    return D3_tilde0 * np.exp(-P["l3"] * t)


def error_coordinates(res: dict, P: dict) -> dict:
    """z1, z2, z3, d̃ and D̃3 along a result of :func:`simulate_reference`."""
    D3 = -(4.0 * P["beta_e"] / P["vt"]) * np.array(
        [flow_disturbance(float(ti), P) for ti in res["t"]]
    )
    return {
        "z1": res["z1"], "z2": res["z2"], "z3": res["z3"],
        "d_tilde": res["d"] - res["d_hat"], "D3_tilde": D3 - res["d3_hat"],
    }
