"""The `paper` servo closed loop written the three ways a user would write it instead of ehpy
(NumPy batch, numba, JAX jit+vmap), timed in one process against ehpy (docs/performance.md).

The loop (docs/model.md, docs/numerics.md): backstepping-dob controller, velocity from the first-order Levant
differentiator (L = 50, λ1 = 1.5, λ0 = 1.1, z0(0) = y(0), z1(0) = 0, v = z1), DOB 1 (l0 = 1490,
l3 = 0), sine reference 0.02 sin(2π·0.5 t), load d = 200 + 100 sin(2π t), fixed-step RK4 at
dt = 1e-5 on the grid t_i = i·dt, controller and observers evaluated at every RK stage (their
states x1, x2, x3, z0, z1, p are one ODE state). No valve lag, no u limit, no noise.

Every peer returns the final x1 and Σ e² over the steps (e = x1 − yd at the start of each step),
so the work cannot be optimised away.

A second part times the richer plant of the built-in `lab-servo` scenario (docs/model.md,
"Plants labs have"): ehpy's lab-servo batch against its paper batch per run-step, and one
lab-servo run against a numba transcription of the same closed loop (written from
docs/model.md: the sampled law with one period of delay on a quantised position, the
two-chamber cylinder behind the four-edge valve, Stribeck friction, the second-order spool,
end stops, RK4 at dt).

    python benches/peers.py --out benches/peers.md [--steps 20000] [--numpy-steps 2000]
        [--part all|paper|rich]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from functools import partial

# one XLA thread: must be set before jax is imported (jax is imported lazily below)
os.environ.setdefault(
    "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
)

import numpy as np

DT = 1e-5

# Paper parameters (docs/model.md, scenario `paper`)
PAPER = {
    "m": 10.0, "k": 50.0, "b": 1000.0, "ap": 4.812e-4, "beta_e": 1.8e9, "vt": 6.2e-5,
    "ctl": 2.48815e-14, "w": 5.2e-3, "rho": 840.0, "cd": 0.6, "kv": 1.33e-5, "ps": 12e6,
    "k1": 350.0, "k2": 1700.0, "k3": 130.0, "l0": 1490.0, "eps": 1e-3,
    "lev_l": 50.0, "lev_lambda1": 1.5, "lev_lambda0": 1.1,
    "ref_amplitude": 0.02, "ref_frequency": 0.5,
    "d_offset": 200.0, "d_amplitude": 100.0, "d_frequency": 1.0,
}
PARAM_NAMES = tuple(PAPER)


def paper_params_arrays(n: int, **overrides) -> dict:
    """Every parameter as an N-long float64 array (overrides may be scalars or arrays)."""
    out = {}
    for key, val in PAPER.items():
        out[key] = np.broadcast_to(np.asarray(overrides.get(key, val), float), (n,)).copy()
    return out


# --------------------------------------------------------------------------- shared formulas
# Written once against an array namespace `xp` (numpy or jax.numpy): this is how a user would
# write NumPy and JAX code. The numba peer has its own scalar transcription below, with the same
# operation order so that all three agree to rounding.


def _derived(P, xp):
    """Per-run constants, computed once before the time loop."""
    m, k, b, ap = P["m"], P["k"], P["b"], P["ap"]
    k1, k2 = P["k1"], P["k2"]
    cb = 4.0 * P["beta_e"] / P["vt"]
    om_r = 2.0 * math.pi * P["ref_frequency"]
    A = P["ref_amplitude"]
    return {
        "m": m, "k": k, "b": b, "ap": ap, "ctl": P["ctl"], "rho": P["rho"], "ps": P["ps"],
        "k1": k1, "k2": k2,
        "k3": P["k3"], "l0": P["l0"], "cb": cb, "cw": P["cd"] * P["w"], "kv": P["kv"],
        "g": cb * P["cd"] * P["w"] * P["kv"] / xp.sqrt(P["rho"]),
        "eps_ps": P["eps"] * P["ps"], "l0m": P["l0"] * m,
        "c1": k - m * (k1 * k2 + 1.0), "c2": b - m * (k1 + k2),
        "mk12": m * (k1 + k2), "mk1k2": m * (k1 * k2 + 1.0),
        "cbap": cb * ap, "cbctl": cb * P["ctl"], "apm": ap / m,
        "lam1sl": P["lev_lambda1"] * xp.sqrt(P["lev_l"]), "lam0l": P["lev_lambda0"] * P["lev_l"],
        "om_r": om_r, "ar0": A, "ar1": A * om_r, "ar2": A * om_r * om_r,
        "ar3": A * om_r * om_r * om_r,
        "om_d": 2.0 * math.pi * P["d_frequency"], "d_off": P["d_offset"], "d_amp": P["d_amplitude"],
    }


def _rhs_xp(t, s, C, xp):
    """Closed-loop right-hand side. Returns (derivatives, z1 = x1 − yd)."""
    x1, x2, x3, z0, zv, p = s
    sr = xp.sin(C["om_r"] * t)
    cr = xp.cos(C["om_r"] * t)
    yd = C["ar0"] * sr
    yd1 = C["ar1"] * cr
    yd2 = -C["ar2"] * sr
    yd3 = -C["ar3"] * cr
    d = C["d_off"] + C["d_amp"] * xp.sin(C["om_d"] * t)
    # Levant first-order differentiator, sgn(0) = 0
    e = z0 - x1
    sg = xp.sign(e)
    dz0 = -C["lam1sl"] * xp.sqrt(xp.abs(e)) * sg + zv
    dzv = -C["lam0l"] * sg
    v = zv
    # DOB 1
    m, k, b, ap = C["m"], C["k"], C["b"], C["ap"]
    dhat = p - C["l0m"] * v
    # backstepping
    ez1 = x1 - yd
    ez2 = v - yd1 + C["k1"] * ez1
    alpha2 = (k * x1 + b * v + dhat + m * (yd2 - C["k1"] * (v - yd1) - C["k2"] * ez2 - ez1)) / ap
    ez3 = x3 - alpha2
    x2dm = (ap * x3 - k * x1 - b * v - dhat) / m
    a2d = (C["c1"] * v + C["c2"] * x2dm + m * yd3 + C["mk12"] * yd2 + C["mk1k2"] * yd1) / ap
    phi = C["cbap"] * v + C["cbctl"] * x3 + a2d - C["k3"] * ez3 - C["apm"] * ez2
    sgp = xp.where(phi >= 0.0, 1.0, -1.0)
    u = phi / (C["g"] * xp.sqrt(xp.maximum(C["ps"] - sgp * x3, C["eps_ps"])))
    # plant
    xv = C["kv"] * u
    dpv = xp.where(xv >= 0.0, C["ps"] - x3, C["ps"] + x3)
    ql = C["cw"] * xv * (xp.sign(dpv) * xp.sqrt(xp.abs(dpv) / C["rho"]))
    dx1 = x2
    dx2 = (ap * x3 - k * x1 - b * x2 - d) / m
    dx3 = C["cb"] * (-ap * x2 - C["ctl"] * x3 + ql)
    dp = C["l0"] * (ap * x3 - k * x1 - b * v - p + C["l0m"] * v)
    return (dx1, dx2, dx3, dz0, dzv, dp), ez1


def _rk4_xp(i, s, C, dt, xp):
    t = i * dt
    h = 0.5 * dt
    f1, e = _rhs_xp(t, s, C, xp)
    f2, _ = _rhs_xp(t + h, tuple(a + h * b for a, b in zip(s, f1)), C, xp)
    f3, _ = _rhs_xp(t + h, tuple(a + h * b for a, b in zip(s, f2)), C, xp)
    f4, _ = _rhs_xp((i + 1) * dt, tuple(a + dt * b for a, b in zip(s, f3)), C, xp)
    s = tuple(
        a + dt / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        for a, b1, b2, b3, b4 in zip(s, f1, f2, f3, f4)
    )
    return s, e


def _init_xp(P, xp):
    """x = (0, 0, 0), z0 = y(0) = 0, z1 = 0, p = l0·m·v(0) = 0 (d̂(0) = 0)."""
    z = xp.zeros_like(P["m"])
    return (z, z, z, z, z, z)


# --------------------------------------------------------------------------- NumPy batch


def numpy_batch(params_arrays: dict, n_steps: int, dt: float = DT):
    """All runs as NumPy arrays, one Python loop over the time steps. Returns (x1, Σe²)."""
    P = {k: np.asarray(v, dtype=float) for k, v in params_arrays.items()}
    C = _derived(P, np)
    s = _init_xp(P, np)
    acc = np.zeros_like(P["m"])
    for i in range(n_steps):
        s, e = _rk4_xp(float(i), s, C, dt, np)
        acc += e * e
    return s[0], acc


# --------------------------------------------------------------------------- numba

_NUMBA = None


def _numba_impl():
    global _NUMBA
    if _NUMBA is not None:
        return _NUMBA
    import numba

    @numba.njit(inline="always")
    def sgn(a):
        return (a > 0.0) * 1.0 - (a < 0.0) * 1.0

    @numba.njit(inline="always")
    def rhs(t, x1, x2, x3, z0, zv, p, C):
        (m, k, b, ap, ctl, rho, ps, k1, k2, k3, l0, cb, cw, kv, g, eps_ps, l0m, c1, c2,
         mk12, mk1k2, cbap, cbctl, apm, lam1sl, lam0l, om_r, ar0, ar1, ar2, ar3, om_d,
         d_off, d_amp) = C
        sr = math.sin(om_r * t)
        cr = math.cos(om_r * t)
        yd = ar0 * sr
        yd1 = ar1 * cr
        yd2 = -ar2 * sr
        yd3 = -ar3 * cr
        d = d_off + d_amp * math.sin(om_d * t)
        e = z0 - x1
        sg = sgn(e)
        dz0 = -lam1sl * math.sqrt(abs(e)) * sg + zv
        dzv = -lam0l * sg
        v = zv
        dhat = p - l0m * v
        ez1 = x1 - yd
        ez2 = v - yd1 + k1 * ez1
        alpha2 = (k * x1 + b * v + dhat + m * (yd2 - k1 * (v - yd1) - k2 * ez2 - ez1)) / ap
        ez3 = x3 - alpha2
        x2dm = (ap * x3 - k * x1 - b * v - dhat) / m
        a2d = (c1 * v + c2 * x2dm + m * yd3 + mk12 * yd2 + mk1k2 * yd1) / ap
        phi = cbap * v + cbctl * x3 + a2d - k3 * ez3 - apm * ez2
        sgp = 1.0 if phi >= 0.0 else -1.0
        u = phi / (g * math.sqrt(max(ps - sgp * x3, eps_ps)))
        xv = kv * u
        dpv = ps - x3 if xv >= 0.0 else ps + x3
        ql = cw * xv * (sgn(dpv) * math.sqrt(abs(dpv) / rho))
        dx1 = x2
        dx2 = (ap * x3 - k * x1 - b * x2 - d) / m
        dx3 = cb * (-ap * x2 - ctl * x3 + ql)
        dp = l0 * (ap * x3 - k * x1 - b * v - p + l0m * v)
        return dx1, dx2, dx3, dz0, dzv, dp, ez1

    @numba.njit
    def run(C, n_steps, dt):
        x1 = x2 = x3 = z0 = zv = p = 0.0
        acc = 0.0
        h = 0.5 * dt
        for i in range(n_steps):
            t = i * dt
            a1, a2, a3, a4, a5, a6, e = rhs(t, x1, x2, x3, z0, zv, p, C)
            acc += e * e
            b1, b2, b3, b4, b5, b6, _ = rhs(
                t + h, x1 + h * a1, x2 + h * a2, x3 + h * a3, z0 + h * a4, zv + h * a5,
                p + h * a6, C)
            c1, c2, c3, c4, c5, c6, _ = rhs(
                t + h, x1 + h * b1, x2 + h * b2, x3 + h * b3, z0 + h * b4, zv + h * b5,
                p + h * b6, C)
            d1, d2, d3, d4, d5, d6, _ = rhs(
                (i + 1) * dt, x1 + dt * c1, x2 + dt * c2, x3 + dt * c3, z0 + dt * c4,
                zv + dt * c5, p + dt * c6, C)
            x1 = x1 + dt / 6.0 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
            x2 = x2 + dt / 6.0 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
            x3 = x3 + dt / 6.0 * (a3 + 2.0 * b3 + 2.0 * c3 + d3)
            z0 = z0 + dt / 6.0 * (a4 + 2.0 * b4 + 2.0 * c4 + d4)
            zv = zv + dt / 6.0 * (a5 + 2.0 * b5 + 2.0 * c5 + d5)
            p = p + dt / 6.0 * (a6 + 2.0 * b6 + 2.0 * c6 + d6)
        return x1, acc

    _NUMBA = run
    return run


# the order in which the numba kernel unpacks the derived constants
_C_ORDER = (
    "m", "k", "b", "ap", "ctl", "rho", "ps", "k1", "k2", "k3", "l0", "cb", "cw", "kv", "g",
    "eps_ps", "l0m", "c1", "c2", "mk12", "mk1k2", "cbap", "cbctl", "apm", "lam1sl", "lam0l",
    "om_r", "ar0", "ar1", "ar2", "ar3", "om_d", "d_off", "d_amp",
)


def numba_single(params: dict, n_steps: int, dt: float = DT):
    """One run (scalar parameters) in a @numba.njit loop. Returns (x1, Σe²)."""
    run = _numba_impl()
    C = _derived({k: float(v) for k, v in params.items()}, math)
    return run(tuple(float(C[k]) for k in _C_ORDER), n_steps, dt)


def numba_batch(params_arrays: dict, n_steps: int, dt: float = DT):
    """Python loop over runs calling :func:`numba_single`."""
    n = len(next(iter(params_arrays.values())))
    x1 = np.empty(n)
    acc = np.empty(n)
    for j in range(n):
        x1[j], acc[j] = numba_single({k: v[j] for k, v in params_arrays.items()}, n_steps, dt)
    return x1, acc


# --------------------------------------------------------------------------- JAX

_JAX = {}


def _jax_fn(n_steps: int, dt: float):
    key = (n_steps, dt)
    if key in _JAX:
        return _JAX[key]
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    def one_run(P):
        C = _derived(P, jnp)

        def body(i, carry):
            s, acc = carry
            s, e = _rk4_xp(i.astype(jnp.float64), s, C, dt, jnp)
            return s, acc + e * e

        s0 = _init_xp(P, jnp)
        s, acc = jax.lax.fori_loop(0, n_steps, body, (s0, jnp.zeros_like(P["m"])))
        return s[0], acc

    fn = jax.jit(jax.vmap(one_run))
    _JAX[key] = fn
    return fn


def jax_compile(params_arrays: dict, n_steps: int, dt: float = DT):
    """Ahead-of-time compile for these shapes; returns the compiled callable."""
    import jax.numpy as jnp

    fn = _jax_fn(n_steps, dt)
    P = {k: jnp.asarray(v, dtype=jnp.float64) for k, v in params_arrays.items()}
    return fn.lower(P).compile(), P


def jax_batch(params_arrays: dict, n_steps: int, dt: float = DT, compiled=None):
    """jax.jit(jax.vmap(fori_loop over RK4 steps)), float64. Returns (x1, Σe²) as numpy."""
    if compiled is None:
        compiled, P = jax_compile(params_arrays, n_steps, dt)
    else:
        import jax.numpy as jnp

        P = {k: jnp.asarray(v, dtype=jnp.float64) for k, v in params_arrays.items()}
    x1, acc = compiled(P)
    x1.block_until_ready()
    return np.asarray(x1), np.asarray(acc)


# --------------------------------------------------------------------------- lab-servo (numba)
# The built-in `lab-servo` scenario's closed loop, transcribed from docs/model.md ("Plants labs
# have", "Sampled controllers", the law and observers above it). Numbers: its scenario file.

LAB = {
    # plant: the paper's load and oil, a 25/16 mm single-rod cylinder, ±50 mm stroke
    "m": 10.0, "k": 50.0, "b": 1000.0, "beta_e": 1.8e9, "rho": 840.0, "ps": 12e6, "pt": 0.0,
    "aa": 4.9087e-4, "ab": 2.8981e-4, "va0": 3.4544e-5, "vb0": 2.4491e-5,
    "cil": 1.65815e-14, "cel": 1.66e-14, "w": 5.2e-3, "cd": 0.6, "kv": 1.33e-5,
    "valve_wn": 942.5, "valve_zeta": 0.7, "u_max": 10.0,
    "fc": 60.0, "fs": 90.0, "vs": 5e-3, "v_eps": 1e-4,
    "x_min": -0.05, "x_max": 0.05, "stop_k": 1e9, "stop_b": 1e5, "stop_delta": 1e-4,
    # the controller's load-pressure model, fitted to the cylinder (ap = aa, vt = va0 + vb0)
    "ap": 4.9087e-4, "vt": 5.9035e-5, "ctl": 2.48815e-14,
    "k1": 350.0, "k2": 1700.0, "k3": 130.0, "l0": 1490.0, "eps": 1e-3,
    "lev_l": 50.0, "lev_lambda1": 1.5, "lev_lambda0": 1.1,
    # sensor and DSP: 16 bits over 0.1 m, 10 kHz, one period of delay
    "q": 1.5259e-6, "control_period": 1e-4, "delay": 1,
    "ref_amplitude": 0.02, "ref_frequency": 0.5,
    "d_offset": 200.0, "d_amplitude": 100.0, "d_frequency": 1.0,
}

_NUMBA_LAB = None


def _numba_lab_impl():
    global _NUMBA_LAB
    if _NUMBA_LAB is not None:
        return _NUMBA_LAB
    import numba

    @numba.njit(inline="always")
    def sgn(a):
        return (a > 0.0) * 1.0 - (a < 0.0) * 1.0

    @numba.njit(inline="always")
    def ssqrt(a):
        return math.sqrt(a) if a >= 0.0 else -math.sqrt(-a)

    @numba.njit(inline="always")
    def law(t, y, x3, z0, z1, p, C):
        """u_k and the observers' derivatives from the samples the law sees."""
        (m, k, b, ap, ps, k1, k2, k3, l0, g, eps_ps, l0m, c1, c2, mk12, mk1k2, cbap,
         cbctl, apm, lam1sl, lam0l, om_r, ar0, ar1, ar2, ar3) = C
        sr = math.sin(om_r * t)
        cr = math.cos(om_r * t)
        yd = ar0 * sr
        yd1 = ar1 * cr
        yd2 = -ar2 * sr
        yd3 = -ar3 * cr
        # Levant, first order, on the measured position
        e = z0 - y
        sg = sgn(e)
        dz0 = -lam1sl * math.sqrt(abs(e)) * sg + z1
        dz1 = -lam0l * sg
        v = z1
        # DOB 1
        dhat = p - l0m * v
        dp = l0 * (ap * x3 - k * y - b * v - p + l0m * v)
        # backstepping
        ez1 = y - yd
        ez2 = v - yd1 + k1 * ez1
        alpha2 = (k * y + b * v + dhat + m * (yd2 - k1 * (v - yd1) - k2 * ez2 - ez1)) / ap
        ez3 = x3 - alpha2
        x2dm = (ap * x3 - k * y - b * v - dhat) / m
        a2d = (c1 * v + c2 * x2dm + m * yd3 + mk12 * yd2 + mk1k2 * yd1) / ap
        phi = cbap * v + cbctl * x3 + a2d - k3 * ez3 - apm * ez2
        sgp = 1.0 if phi >= 0.0 else -1.0
        u = phi / (g * math.sqrt(max(ps - sgp * x3, eps_ps)))
        return u, dz0, dz1, dp

    @numba.njit(inline="always")
    def plant(t, x1, x2, pa, pb, xv, xvd, xv_cmd, P):
        """The two-chamber plant's derivatives with the spool command held."""
        (m, k, b, beta, ps, pt, aa, ab, va0, vb0, cil, cel, cdw, two_rho, wn2, two_zwn,
         fc, fs, vs, v_eps, x_min, x_max, ks, bs, delta, om_d, d_off, d_amp) = P
        d = d_off + d_amp * math.sin(om_d * t)
        # smoothed Stribeck friction
        r = x2 / vs
        ff = b * x2 + (fc + (fs - fc) * math.exp(-r * r)) * math.tanh(x2 / v_eps)
        # end stops, the damping phased in over delta
        fst = 0.0
        if x1 > x_max:
            dl = x1 - x_max
            fst = -max(0.0, ks * dl + bs * min(1.0, dl / delta) * x2)
        elif x1 < x_min:
            dl = x_min - x1
            fst = max(0.0, ks * dl - bs * min(1.0, dl / delta) * x2)
        dx2 = (aa * pa - ab * pb - k * x1 - ff - d + fst) / m
        # four-edge critical-centre valve
        if xv >= 0.0:
            qa = cdw * xv * ssqrt(two_rho * (ps - pa))
            qb = cdw * xv * ssqrt(two_rho * (pb - pt))
        else:
            qa = cdw * xv * ssqrt(two_rho * (pa - pt))
            qb = cdw * xv * ssqrt(two_rho * (ps - pb))
        va = va0 + aa * x1
        vb = vb0 - ab * x1
        qi = cil * (pa - pb)
        dpa = beta / va * (qa - aa * x2 - qi - cel * pa)
        dpb = beta / vb * (-qb + ab * x2 + qi - cel * pb)
        dxvd = wn2 * (xv_cmd - xv) - two_zwn * xvd
        return x2, dx2, dpa, dpb, xvd, dxvd

    @numba.njit
    def run(C, P, S, n_steps, dt):
        q, ratio, kv, u_max, tc, nc, pa0, pb0, om_r, ar0 = S
        x1 = x2 = xv = xvd = 0.0
        pa, pb = pa0, pb0
        # z0(0) = y(0), z1(0) = 0, d̂(0) = 0
        z0 = q * math.copysign(math.floor(abs(x1 / q) + 0.5), x1)
        z1 = p = 0.0
        y_seen = x3_seen = 0.0
        xv_cmd = 0.0
        acc = 0.0
        h = 0.5 * dt
        for i in range(n_steps):
            t = i * dt
            if i % nc == 0:
                # sample: quantised position and load pressure; the law sees the previous
                # sample's (the first stands in for itself)
                y = q * math.copysign(math.floor(abs(x1 / q) + 0.5), x1)
                x3 = pa - ratio * pb
                if i == 0:
                    y_seen, x3_seen = y, x3
                u, dz0, dz1, dp = law(t, y_seen, x3_seen, z0, z1, p, C)
                y_seen, x3_seen = y, x3
                z0 = z0 + tc * dz0
                z1 = z1 + tc * dz1
                p = p + tc * dp
                xv_cmd = kv * min(max(u, -u_max), u_max)
            e = x1 - ar0 * math.sin(om_r * t)
            acc += e * e
            a1, a2, a3, a4, a5, a6 = plant(t, x1, x2, pa, pb, xv, xvd, xv_cmd, P)
            b1, b2, b3, b4, b5, b6 = plant(
                t + h, x1 + h * a1, x2 + h * a2, pa + h * a3, pb + h * a4, xv + h * a5,
                xvd + h * a6, xv_cmd, P)
            c1, c2, c3, c4, c5, c6 = plant(
                t + h, x1 + h * b1, x2 + h * b2, pa + h * b3, pb + h * b4, xv + h * b5,
                xvd + h * b6, xv_cmd, P)
            d1, d2, d3, d4, d5, d6 = plant(
                (i + 1) * dt, x1 + dt * c1, x2 + dt * c2, pa + dt * c3, pb + dt * c4,
                xv + dt * c5, xvd + dt * c6, xv_cmd, P)
            x1 = x1 + dt / 6.0 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
            x2 = x2 + dt / 6.0 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
            pa = pa + dt / 6.0 * (a3 + 2.0 * b3 + 2.0 * c3 + d3)
            pb = pb + dt / 6.0 * (a4 + 2.0 * b4 + 2.0 * c4 + d4)
            xv = xv + dt / 6.0 * (a5 + 2.0 * b5 + 2.0 * c5 + d5)
            xvd = xvd + dt / 6.0 * (a6 + 2.0 * b6 + 2.0 * c6 + d6)
        return x1, acc

    _NUMBA_LAB = run
    return run


def numba_lab_single(params: dict, n_steps: int, dt: float = DT):
    """One lab-servo run in a @numba.njit loop. Returns (x1, Σe²)."""
    if params["delay"] != 1:
        raise ValueError("the numba lab-servo peer is written for one period of delay")
    P = {k: float(v) for k, v in params.items()}
    m, ap = P["m"], P["ap"]
    k1, k2 = P["k1"], P["k2"]
    cb = 4.0 * P["beta_e"] / P["vt"]
    om_r = 2.0 * math.pi * P["ref_frequency"]
    A = P["ref_amplitude"]
    law_c = (
        m, P["k"], P["b"], ap, P["ps"], k1, k2, P["k3"], P["l0"],
        cb * P["cd"] * P["w"] * P["kv"] / math.sqrt(P["rho"]), P["eps"] * P["ps"], P["l0"] * m,
        P["k"] - m * (k1 * k2 + 1.0), P["b"] - m * (k1 + k2), m * (k1 + k2), m * (k1 * k2 + 1.0),
        cb * ap, cb * P["ctl"], ap / m,
        P["lev_lambda1"] * math.sqrt(P["lev_l"]), P["lev_lambda0"] * P["lev_l"],
        om_r, A, A * om_r, A * om_r ** 2, A * om_r ** 3,
    )
    wn = P["valve_wn"]
    plant_c = (
        m, P["k"], P["b"], P["beta_e"], P["ps"], P["pt"], P["aa"], P["ab"], P["va0"], P["vb0"],
        P["cil"], P["cel"], P["cd"] * P["w"], 2.0 / P["rho"], wn * wn, 2.0 * P["valve_zeta"] * wn,
        P["fc"], P["fs"], P["vs"], P["v_eps"], P["x_min"], P["x_max"], P["stop_k"], P["stop_b"],
        P["stop_delta"], 2.0 * math.pi * P["d_frequency"], P["d_offset"], P["d_amplitude"],
    )
    ratio = P["ab"] / P["aa"]
    pb0 = 0.5 * P["ps"]
    nc = round(P["control_period"] / dt)
    sampled = (P["q"], ratio, P["kv"], P["u_max"], P["control_period"], nc, ratio * pb0, pb0,
               om_r, A)
    return _numba_lab_impl()(law_c, plant_c, sampled, n_steps, dt)


def _lab_scenario(ehpy, n_steps: int):
    return ehpy.Scenario.builtin("lab-servo").replace(
        **{"sim.t_end": n_steps * DT, "sim.t_skip": 0.0})


def check_lab_agreement(ehpy, n_steps: int = 20000, tol: float = 1e-9) -> float:
    """ehpy.simulate(lab-servo) and the numba transcription give the same final x1 (to `tol`
    of the stroke); returns that difference."""
    sc = _lab_scenario(ehpy, n_steps)
    if float(sc.get("sim.dt")) != DT:
        raise SystemExit("lab-servo's dt is not the peers' dt")
    r = ehpy.simulate(sc)
    t_last = float(np.asarray(r.t)[-1])
    x1_e = float(np.asarray(r["x1"])[-1])
    x1_n = numba_lab_single(LAB, n_steps)[0]
    stroke = LAB["x_max"] - LAB["x_min"]
    rel = abs(x1_e - x1_n) / stroke
    print(f"  lab-servo, {n_steps} steps (t = {t_last}): ehpy.simulate x1 = {x1_e!r}, numba "
          f"{x1_n!r}; |diff| = {abs(x1_e - x1_n):.2e} m = {rel:.2e} of the stroke")
    if not abs(t_last - n_steps * DT) < 1e-12 or not rel <= tol:
        raise SystemExit(f"the numba lab-servo peer disagrees with ehpy: {rel:.3e} > {tol}")
    return rel


def bench_rich(ehpy, sizes=(64, 256), n_steps=20000, threads=(1, 2), repeats=3):
    """(a) ehpy's lab-servo batch against its paper batch; (b) one lab-servo run, ehpy against
    numba. Each pair is timed `repeats` times interleaved and the best kept, so a burst of load
    on a shared machine falls on both. Returns (batch rows, single rows)."""
    paper = ehpy.Scenario.builtin("paper").replace(
        **{"sim.t_end": n_steps * DT, "sim.t_skip": 0.0})
    lab = _lab_scenario(ehpy, n_steps)
    batch = []  # (N, threads, paper ns, lab ns)
    for n in sizes:
        over = {"plant.m": np.full(n, 10.0)}
        for th in threads:
            ns = {"paper": math.inf, "lab": math.inf}
            for _ in range(repeats):
                for name, sc in (("paper", paper), ("lab", lab)):
                    ehpy.simulate_batch(sc.replace(**{"sim.t_end": 100 * DT}), over,
                                        keep="metrics", threads=th)
                    el = _time(partial(ehpy.simulate_batch, sc, over, keep="metrics",
                                       threads=th))
                    ns[name] = min(ns[name], el / (n * n_steps) * 1e9)
            batch.append((n, th, ns["paper"], ns["lab"]))
            print(batch[-1])
    one = {"plant.m": np.full(1, 10.0)}
    numba_lab_single(LAB, 10)
    best = {"ehpy": math.inf, "numba": math.inf}
    for _ in range(repeats):
        el = _time(partial(ehpy.simulate_batch, lab, one, keep="metrics", threads=1))
        best["ehpy"] = min(best["ehpy"], el)
        best["numba"] = min(best["numba"], _time(partial(numba_lab_single, LAB, n_steps)))
    single = [  # (peer, ns per step)
        ("ehpy (simulate_batch, N = 1, 1 thread)", best["ehpy"] / n_steps * 1e9),
        ("numba (@njit loop, one run)", best["numba"] / n_steps * 1e9),
    ]
    for row in single:
        print(row)
    return batch, single


RICH_HEADING = "## The rich plant"


def rich_markdown(batch, single, rel, n_steps) -> str:
    lines = [
        (f"{RICH_HEADING}: `lab-servo` (two-chamber cylinder, Stribeck friction, 150 Hz "
         "valve, end stops, 16-bit sensor, 10 kHz law with one period of delay)"),
        "",
        (f"RK4, dt = {DT}, {n_steps} steps, keep = \"metrics\"; both scenarios as built in "
         "(`sim.t_skip` = 0). Each pair timed three times interleaved, best kept; two threads "
         "share the machine's two cores with whatever else runs."),
        "",
        "### (a) a batch: lab-servo against the paper plant, per run-step",
        "",
        "| N | threads | paper ns / run-step | lab-servo ns / run-step | lab / paper |",
        "|---:|---:|---:|---:|---:|",
    ]
    for n, th, p, q in batch:
        lines.append(f"| {n} | {th} | {p:.1f} | {q:.1f} | {q / p:.2f} |")
    ref = single[0][1]
    lines += [
        "",
        "### (b) one run: ehpy against numba running the same loop",
        "",
        (f"Agreement: final x1 of `ehpy.simulate` and the numba loop differ by {rel:.1e} of the "
         "stroke."),
        "",
        "| peer | ns / step | ratio vs ehpy |",
        "|---|---:|---:|",
    ]
    for name, ns in single:
        lines.append(f"| {name} | {ns:.1f} | {ns / ref:.2f} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- checks and timing


def check_agreement(n_steps: int = 5000, tol: float = 1e-9) -> dict:
    """All peers (and the pure-Python reference of tests/, if found) give the same final x1."""
    m = np.array([8.0, 10.0, 14.0])
    P = paper_params_arrays(len(m), m=m)
    res = {
        "numpy": numpy_batch(P, n_steps),
        "numba": numba_batch(P, n_steps),
        "jax": jax_batch(P, n_steps),
    }
    base = res["numba"][0]
    rel = {}
    for name, (x1, acc) in res.items():
        rel[name] = float(np.max(np.abs(x1 - base) / np.abs(base)))
        rel_acc = float(np.max(np.abs(acc - res["numba"][1]) / res["numba"][1]))
        print(f"  {name:6s} x1 = {x1}  rel. diff vs numba {rel[name]:.2e}"
              f"  (Σe² rel. diff {rel_acc:.2e})")
        if not rel[name] <= tol:
            raise SystemExit(f"peer {name} disagrees with numba: {rel[name]:.3e} > {tol}")
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path.insert(0, os.path.join(here, "..", "tests"))
    try:
        import reference_servo as rs
    except ImportError:
        print("  (tests/reference_servo.py not found; skipped the reference check)")
    else:
        Pr = rs.paper_params(velocity="levant")
        r = rs.simulate_fixed_step(Pr, dt=DT, n_steps=n_steps, save_every=n_steps)
        rel["reference"] = float(abs(r["x1"][-1] - base[1]) / abs(base[1]))
        print(f"  tests/reference_servo.simulate_fixed_step (m=10): x1 = {r['x1'][-1]!r}"
              f"  rel. diff vs numba {rel['reference']:.2e}")
        if not rel["reference"] <= tol:
            raise SystemExit("peers disagree with tests/reference_servo.py")
    return rel


def _time(fn, max_repeat=1000, budget=1.5):
    """Best wall time of up to max_repeat calls (stops once `budget` seconds are spent): short
    calls get many tries spread over the whole budget, so neither one slow call nor a burst of
    load on a noisy machine decides the number."""
    best = math.inf
    spent = 0.0
    for _ in range(max_repeat):
        t0 = time.perf_counter()
        fn()
        el = time.perf_counter() - t0
        best = min(best, el)
        spent += el
        if spent > budget:
            break
    return best


def _try_ehpy():
    try:
        import ehpy
    except ImportError as exc:
        print(f"ehpy not importable ({exc}); skipping the ehpy rows")
        return None
    return ehpy


def bench(sizes=(1, 64, 1024), n_steps=20000, numpy_steps=2000, ehpy_threads=(1, 2)):
    rows = []  # (peer, N, steps, ns per run-step)
    ehpy = _try_ehpy()
    sc = None
    if ehpy is not None:
        try:
            # short runs: the metrics window must start before t_end
            sc = ehpy.Scenario.builtin("paper").replace(
                **{"sim.t_end": n_steps * DT, "sim.t_skip": 0.0})
            ehpy.simulate_batch(sc.replace(**{"sim.t_end": 100 * DT, "sim.t_skip": 0.0}),
                                {"plant.m": np.full(2, 10.0)}, keep="metrics", threads=1)
            r = ehpy.simulate(sc)
            x1_e = float(np.asarray(r["x1"])[-1])
            x1_n = numba_single(PAPER, n_steps)[0]
            print(f"ehpy.simulate final x1 {x1_e!r} vs numba {x1_n!r}: rel. diff "
                  f"{abs(x1_e - x1_n) / abs(x1_n):.2e} (t = {float(np.asarray(r.t)[-1])})")
        # report and carry on with the peers
        except (RuntimeError, ValueError, KeyError, TypeError, AttributeError, OSError) as exc:
            print(f"ehpy present but the run failed: {type(exc).__name__}: {exc}")
            sc = None
    for n in sizes:
        P = paper_params_arrays(n)
        if sc is not None:
            for th in ehpy_threads:
                el = _time(partial(ehpy.simulate_batch, sc, {"plant.m": np.full(n, 10.0)},
                                   keep="metrics", threads=th))
                rows.append((f"ehpy threads={th}", n, n_steps, el / (n * n_steps) * 1e9))
                print(rows[-1])
        # numba (compiled in check/warm-up)
        numba_single(PAPER, 10)
        el = _time(partial(numba_batch, P, n_steps))
        rows.append(("numba (loop of single runs)", n, n_steps, el / (n * n_steps) * 1e9))
        print(rows[-1])
        # jax: compile excluded
        compiled, _ = jax_compile(P, n_steps)
        jax_batch(P, n_steps, compiled=compiled)  # warm
        el = _time(partial(jax_batch, P, n_steps, compiled=compiled))
        rows.append(("jax jit+vmap", n, n_steps, el / (n * n_steps) * 1e9))
        print(rows[-1])
        # numpy
        numpy_batch(P, 10)
        el = _time(partial(numpy_batch, P, numpy_steps))
        rows.append(("numpy batch", n, numpy_steps, el / (n * numpy_steps) * 1e9))
        print(rows[-1])
    return rows


def to_markdown(rows) -> str:
    ref = {n: ns for peer, n, _, ns in rows if peer == "ehpy threads=1"}
    lines = [
        "| peer | N | steps | ns / run-step | ratio vs ehpy (1 thread) |",
        "|---|---:|---:|---:|---:|",
    ]
    for peer, n, steps, ns in rows:
        ratio = f"{ns / ref[n]:.3g}" if n in ref else "n/a"
        lines.append(f"| {peer} | {n} | {steps} | {ns:.1f} | {ratio} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", help="write the tables as Markdown here")
    ap.add_argument("--steps", type=int, default=20000, help="RK4 steps for numba/jax/ehpy")
    ap.add_argument("--numpy-steps", type=int, default=2000, help="RK4 steps for numpy")
    ap.add_argument("--sizes", default="1,64,1024", help="comma-separated batch sizes N")
    ap.add_argument("--rich-sizes", default="64,256", help="batch sizes N of the rich part")
    ap.add_argument("--part", choices=("all", "paper", "rich"), default="all",
                    help="which tables to time (the other part of --out is kept)")
    args = ap.parse_args(argv)
    import platform

    old = ""
    if args.out and os.path.exists(args.out):
        with open(args.out) as fh:
            old = fh.read()
    cut = old.find(RICH_HEADING)
    old_paper, old_rich = (old, "") if cut < 0 else (old[:cut], old[cut:])
    paper_md = old_paper
    if args.part in ("all", "paper"):
        print("checking that the peers agree (final x1, 5000 steps, 3 runs) ...")
        check_agreement()
        rows = bench(tuple(int(s) for s in args.sizes.split(",")), args.steps, args.numpy_steps)
        md = to_markdown(rows)
        print()
        print(md)
        paper_md = (
            "# Peers vs ehpy: `paper` closed loop (backstepping-dob + Levant + DOB), RK4, "
            f"dt = {DT}\n\n"
            f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} logical "
            f"CPUs; Python {platform.python_version()}; one process, one thread per peer "
            "(XLA single-threaded); compile time excluded.\n\n" + md + "\n"
        )
    rich_md = old_rich
    if args.part in ("all", "rich"):
        ehpy = _try_ehpy()
        if ehpy is None:
            raise SystemExit("the rich part needs ehpy")
        print("checking the numba lab-servo loop against ehpy.simulate ...")
        rel = check_lab_agreement(ehpy, args.steps)
        batch, single = bench_rich(
            ehpy, tuple(int(s) for s in args.rich_sizes.split(",")), args.steps)
        rich_md = rich_markdown(batch, single, rel, args.steps)
        print()
        print(rich_md)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(paper_md.rstrip("\n") + "\n\n" + rich_md if rich_md else paper_md)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
