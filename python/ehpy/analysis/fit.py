"""Plant parameters from logged data.

Replay the logged u open loop, least squares on y (and x3) with a finite-difference Jacobian that
is one batch of P + 1 runs per iteration, weighted by each channel's noise, from several starts
within bounds; then check that the residual looks like the noise. See ``docs/linear.md``.
"""

from __future__ import annotations

import math
import os
import sys
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import ScenarioError
from ..scenario import Scenario

#: Relative step of the finite-difference Jacobian (the runs are smooth in the parameters:
#: fixed step, no adaptivity).
REL_STEP = 1e-6
#: Fewest samples accepted, and per fitted parameter.
MIN_SAMPLES, PER_PARAMETER = 20, 10
# the largest log a fit takes: every iteration replays it P + 1 times with trajectories kept
MAX_ROWS = 1_000_000
MAX_REPLAY_STEPS = 50_000_000  # integration steps of one replay (500 s of plant at dt = 1e-5 s)
#: Keys that cannot be fitted from an open-loop replay.
_NOT_FITTED = ("sim.", "controller.", "reference.", "noise.")
#: Default bounds: the start value times and divided by this.
BOUND_FACTOR = 10.0
#: Local fits run from this many of the best points of the global stage (the start among them).
STARTS = 2
#: Points of the global stage per fitted key (a scrambled Sobol' sample of the bounds, one batch).
GLOBAL_PER_KEY = 16
#: Scans of each key alone: points over its bounds and as many within ×/÷ SCAN_NEAR of the best,
#: repeated while they find a lower cost (at most SCAN_ROUNDS times).
SCAN_POINTS, SCAN_NEAR, SCAN_ROUNDS = 48, 1.5, 3
#: A residual whose rms exceeds this many times its channel's noise level is not noise.
RMS_LIMIT = 2.0
#: A residual whose runs test gives a p-value below this is not white.
RUNS_P = 0.01
#: Order of the differences that estimate a channel's noise (the signal's share falls as (ωh)^k).
NOISE_DIFF = 3
#: A noise estimate below this share of the channel's largest magnitude is taken as this.
NOISE_FLOOR = 1e-9


class FitWarning(UserWarning):
    """A fit that should not be trusted (its residual is not the noise, an estimate at a bound,
    parameters that the data cannot separate)."""


@dataclass
class RunsTest:
    """Wald–Wolfowitz runs test of a residual's signs (normal approximation, two-sided)."""

    n_pos: int
    n_neg: int
    runs: int
    expected: float
    std: float
    z: float
    p: float

    def to_dict(self) -> dict[str, Any]:
        return {"n_pos": self.n_pos, "n_neg": self.n_neg, "runs": self.runs, "expected": self.expected,
                "std": self.std, "z": self.z, "p": self.p}


def runs_test(x: np.ndarray) -> RunsTest:
    """Runs test of the signs of ``x`` (zeros dropped): too few runs means a residual that stays
    on one side (a misfit with structure), too many one that alternates. Normal approximation:
    mean 2·n₊·n₋/n + 1, variance 2·n₊·n₋·(2·n₊·n₋ − n)/(n²·(n − 1))."""
    from scipy.stats import norm
    s = np.sign(np.asarray(x, dtype=float))
    s = s[s != 0]
    n1, n2 = int(np.sum(s > 0)), int(np.sum(s < 0))
    n = n1 + n2
    runs = int(1 + np.count_nonzero(s[1:] != s[:-1])) if n else 0
    if n1 == 0 or n2 == 0:
        return RunsTest(n1, n2, runs, float(runs), 0.0, math.nan, math.nan)
    mu = 2.0 * n1 * n2 / n + 1.0
    var = 2.0 * n1 * n2 * (2.0 * n1 * n2 - n) / (n * n * (n - 1.0))
    sd = math.sqrt(var) if var > 0 else 0.0
    if sd == 0:
        return RunsTest(n1, n2, runs, mu, 0.0, math.nan, math.nan)
    z = (runs - mu) / sd
    return RunsTest(n1, n2, runs, mu, sd, z, float(2.0 * norm.sf(abs(z))))


def noise_level(x: np.ndarray) -> float:
    """A channel's white-noise level from its samples alone: the median absolute third difference
    (robust to the few samples where the signal itself jumps), scaled to a standard deviation
    (a k-th difference of white noise has variance C(2k, k)·σ²)."""
    d = np.diff(np.asarray(x, dtype=float), NOISE_DIFF)
    return float(1.482602218505602 * np.median(np.abs(d)) / math.sqrt(math.comb(2 * NOISE_DIFF, NOISE_DIFF)))


def _clean(v: Any) -> Any:
    """JSON without bare NaN or Infinity: a non-finite number becomes null."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


# why a value of fit.json can be null (strict JSON has no NaN or Infinity)
FIT_NULLS = {"std_errors": "unbounded: the key is not identifiable from these data (J^T J is singular, e.g. "
                           "under a constant u); see notes",
             "covariance": "unbounded: a key is not identifiable from these data (J^T J is singular); see notes",
             "residual_checks": "not defined for this residual (no samples of either sign to count runs of)",
             "rms_residual": "the replay at the estimates failed",
             "cost": "the replay at the estimates failed"}


@dataclass
class FitResult:
    """Estimates, standard errors and covariance keyed by dotted key, the fit's trajectories, the
    residual checks and their warnings, and the optimiser's account."""

    estimates: dict[str, float]
    std_errors: dict[str, float]
    initial: dict[str, float]
    t: np.ndarray
    measured: dict[str, np.ndarray]
    fitted: dict[str, np.ndarray]
    rms: dict[str, float]
    cost: float
    nfev: int
    njev: int
    success: bool
    message: str
    source: str = ""
    notes: list[str] = field(default_factory=list)
    covariance: dict[str, dict[str, float]] = field(default_factory=dict)
    bounds: dict[str, tuple[float, float]] = field(default_factory=dict)
    noise: dict[str, float] = field(default_factory=dict)
    noise_given: dict[str, bool] = field(default_factory=dict)
    checks: dict[str, dict[str, Any]] = field(default_factory=dict)
    starts: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def credible(self) -> bool:
        """No warning: every residual is at its noise level and white, no estimate at a bound."""
        return not self.warnings

    def to_dict(self) -> dict[str, Any]:
        return _clean({
            "estimates": self.estimates, "std_errors": self.std_errors, "covariance": self.covariance,
            "bounds": {k: list(v) for k, v in self.bounds.items()}, "initial": self.initial,
            "noise": self.noise, "noise_source": {k: "given" if g else "estimated" for k, g in self.noise_given.items()},
            "rms_residual": self.rms, "residual_checks": self.checks, "warnings": self.warnings,
            "cost": self.cost, "nfev": self.nfev, "njev": self.njev, "success": self.success,
            "message": self.message, "starts": self.starts, "data": self.source, "notes": self.notes})

    def save(self, out_dir: str | os.PathLike[str]) -> list[Path]:
        """Writes ``fit.json`` and ``fit.png`` to ``out_dir``."""
        from ..result import atomic_write, strict_json
        d = Path(out_dir)
        d.mkdir(parents=True, exist_ok=True)
        pj, pp = d / "fit.json", d / "fit.png"
        text = strict_json(self.to_dict(), FIT_NULLS)
        atomic_write(pj, lambda tmp: Path(tmp).write_text(text), ".json")
        self.plot(pp)
        return [pj, pp]

    def plot(self, path: str | os.PathLike[str]) -> None:
        """Writes ``fit.png``: the data, the fitted model and the residuals (:mod:`ehpy.plots.fit`)."""
        from ..plots.fit import plot_fit
        plot_fit(self, path, RMS_LIMIT)


def load_data(data: str | os.PathLike[str] | Mapping[str, Any], every: bool = False) -> tuple[dict[str, np.ndarray], str]:
    """Columns t, u, y (and x3, or pa and pb) from a CSV with a header, an npz or a mapping
    (``every``: every 1-D numeric array of an npz, for a network's signal names)."""
    if isinstance(data, Mapping):
        cols = {k: np.asarray(v, dtype=float) for k, v in data.items()}
        return cols, "<data>"
    path = Path(os.fspath(data))
    src = str(path)
    if not path.is_file():
        raise ScenarioError(src, "", "", "no such file" if not path.exists() else "not a file")
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                cols = {k: np.asarray(z[k], dtype=float).ravel() for k in z.files
                        if (k in ("t", "u", "y", "x1", "x3", "pa", "pb") if not every
                            else z[k].ndim == 1 and z[k].dtype.kind in "iuf")}
        elif path.suffix == ".csv":
            import pandas as pd
            df = pd.read_csv(path)
            cols = {str(k).strip(): pd.to_numeric(df[k], errors="coerce").to_numpy(dtype=float) for k in df.columns}
        else:
            raise ScenarioError(src, "", "", "data must be a .csv (with a header) or an .npz")
    except ScenarioError:
        raise
    except Exception as e:  # noqa: BLE001 - any reader failure is bad input
        raise ScenarioError(src, "", "", f"cannot read the data: {e}") from None
    return cols, src


def _check_data(cols: dict[str, np.ndarray], src: str, n_keys: int,
                two_chamber: bool = False) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    given = ", ".join(cols) or "none"
    if "y" not in cols and "x1" in cols:
        cols["y"] = cols["x1"]
    for k in ("t", "u", "y"):
        if k not in cols:
            raise ScenarioError(src, "", "", f"no column {k!r}: the data needs t, u, y (or x1) and optionally x3, "
                                f"or pa and pb; of these it has {given}")
    if ("pa" in cols) != ("pb" in cols):
        raise ScenarioError(src, "", "", f"no column {'pa' if 'pa' not in cols else 'pb'!r}: give both pa and pb, "
                            "or neither")
    channels = {"y": cols["y"]}
    if "x3" in cols:
        channels["x3"] = cols["x3"]
    elif "pa" in cols and two_chamber:
        # the two-chamber plant has both pressures: fit each (its x3 weighs pb by ab/aa)
        channels["pa"], channels["pb"] = cols["pa"], cols["pb"]
    elif "pa" in cols:
        # the load-pressure cylinder's x3 is the chamber difference (equal areas)
        channels["x3"] = cols["pa"] - cols["pb"]
    t, u = cols["t"], cols["u"]
    n = len(t)
    for k, v in [("u", u)] + list(channels.items()):
        if len(v) != n:
            raise ScenarioError(src, k, f"{len(v)} samples", f"must have as many samples as t ({n})")
    for k, v in [("t", t), ("u", u)] + list(channels.items()):
        bad = ~np.isfinite(v)
        if bad.any():
            i = int(np.argmax(bad))
            raise ScenarioError(src, f"{k}[{i}]", float(v[i]), "NaN or infinite value: every sample must be finite")
    if n > MAX_ROWS:
        raise ScenarioError(src, "t", f"{n} rows", f"too many rows: a fit takes at most {MAX_ROWS} (each "
                            "iteration replays the whole log); decimate it or fit a window")
    need = max(MIN_SAMPLES, PER_PARAMETER * n_keys)
    if n < need:
        raise ScenarioError(src, "t", f"{n} samples", f"too few samples: at least {need} needed for {n_keys} parameter(s)")
    dt = np.diff(t)
    h = (t[-1] - t[0]) / (n - 1)
    if h <= 0 or np.max(np.abs(dt - h)) > 1e-6 * h:
        i = int(np.argmax(np.abs(dt - h)))
        raise ScenarioError(src, "t", f"step {dt[i]:.6g} at sample {i}",
                            f"the time base must be uniform (step {h:.6g} s everywhere, to 1e-6 of it)")
    return t, u, channels


def _check_keys(sc: Scenario, keys: Sequence[str]) -> dict[str, float]:
    from .. import _core
    allowed = set(_core.SERVO_NUMERIC_KEYS)
    if not keys:
        raise ScenarioError("--keys", "keys", "", "give at least one key, e.g. plant.kv,plant.beta_e")
    if len(set(keys)) != len(keys):
        raise ScenarioError("--keys", "keys", ",".join(keys), "a key is repeated")
    out = {}
    for k in keys:
        if k not in allowed or k.startswith(_NOT_FITTED):
            fit = sorted(a for a in allowed if not a.startswith(_NOT_FITTED))
            raise ScenarioError("--keys", "keys", k, "not a key that an open-loop replay can fit; allowed: "
                                + ", ".join(fit))
        try:
            v = float(sc.get(k))
        except KeyError:
            x0 = {"plant.x0_1": 0, "plant.x0_2": 1, "plant.x0_3": 2}
            if k not in x0:
                raise ScenarioError("--keys", "keys", k, "no such scenario key") from None
            v = float(sc.get("plant.x0")[x0[k]])
        if v == 0 or not math.isfinite(v):
            raise ScenarioError(sc.source, k, v, "the starting value must be finite and non-zero (the fit is "
                                "relative to it): set one with --set")
        out[k] = v
    return out


def _bounds_of(p0: dict[str, float], bounds: Mapping[str, Sequence[float]] | None) -> dict[str, tuple[float, float]]:
    given = dict(bounds or {})
    for k, v in given.items():
        if k not in p0:
            raise ScenarioError("--bounds", k, v, "not a fitted key; fitted: " + ", ".join(p0))
        try:
            lo, hi = (float(x) for x in v)
        except (TypeError, ValueError):
            raise ScenarioError("--bounds", k, v, "must be a pair LO:HI of numbers") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ScenarioError("--bounds", k, f"{lo:g}:{hi:g}", "must be finite with LO < HI")
        if lo <= 0 <= hi:
            raise ScenarioError("--bounds", k, f"{lo:g}:{hi:g}", "must not contain 0 (the fit is relative "
                                "to the start value, and a key's sign is part of the model)")
        if (lo > 0) != (p0[k] > 0):
            raise ScenarioError("--bounds", k, f"{lo:g}:{hi:g}", f"must have the sign of the start value "
                                f"{p0[k]:g}")
    out = {}
    for k, start in p0.items():
        if k in given:
            lo, hi = (float(x) for x in given[k])
        else:
            a, b = start / BOUND_FACTOR, start * BOUND_FACTOR
            lo, hi = min(a, b), max(a, b)
        out[k] = (lo, hi)
    return out


def _noise_of(channels: dict[str, np.ndarray], cols: dict[str, np.ndarray],
              noise: Mapping[str, float] | None) -> tuple[dict[str, float], dict[str, bool], list[str]]:
    """Each channel's noise level: given, or estimated from its samples."""
    given: dict[str, float] = {}
    derived_x3 = "x3" in channels and "x3" not in cols and "pa" in cols
    for k, v in dict(noise or {}).items():
        try:
            s = float(v)
        except (TypeError, ValueError):
            s = math.nan
        if not (math.isfinite(s) and s > 0):
            raise ScenarioError("--noise", k, v, "must be a standard deviation > 0 in the channel's unit")
        name = "y" if k == "x1" else k
        if name in channels or derived_x3 and name in ("pa", "pb"):
            given[name] = s
        else:
            raise ScenarioError("--noise", k, v, "no such channel in the data; channels: " + ", ".join(channels)
                                + (" (or pa and pb, whose difference is x3)" if derived_x3 else ""))
    if derived_x3 and ("pa" in given or "pb" in given):
        sa = given.pop("pa", None)
        sb = given.pop("pb", None)
        sa, sb = sa or sb, sb or sa
        assert sa is not None and sb is not None
        given.setdefault("x3", math.hypot(sa, sb))
    out, is_given, notes = {}, {}, []
    for k, x in channels.items():
        if k in given:
            out[k], is_given[k] = given[k], True
            continue
        est = noise_level(x)
        floor = NOISE_FLOOR * float(np.max(np.abs(x)) or 1.0)
        if not est > floor:
            notes.append(f"channel {k} shows no noise (estimate {est:.3g}): weighted by {floor:.3g}; give --noise")
            est = floor
        out[k], is_given[k] = est, False
    return out, is_given, notes


def _sobol(n: int, d: int) -> np.ndarray:
    import warnings as _w

    from scipy.stats import qmc
    with _w.catch_warnings():
        _w.simplefilter("ignore", UserWarning)
        try:
            eng = qmc.Sobol(d, scramble=True, rng=np.random.default_rng(0))
        except TypeError:  # SciPy < 1.15
            eng = qmc.Sobol(d, scramble=True, seed=np.random.default_rng(0))
        return np.asarray(eng.random(n))


def _check_network_keys(sc: Scenario, keys: Sequence[str]) -> dict[str, float]:
    allowed = sc.model_impl.batch_keys(sc.resolved)
    if not keys:
        raise ScenarioError("--keys", "keys", "", "give at least one key, e.g. network.NAME.PARAM")
    if len(set(keys)) != len(keys):
        raise ScenarioError("--keys", "keys", ",".join(keys), "a key is repeated")
    out = {}
    for k in keys:
        if k not in allowed:
            from ..schema import did_you_mean
            raise ScenarioError("--keys", "keys", k, "not a numeric key of this network"
                                + (did_you_mean(k, allowed) or ";") + " keys: " + ", ".join(allowed))
        v = sc.model_impl.nominal(sc.resolved, k)
        if v == 0 or not math.isfinite(v):
            raise ScenarioError(sc.source, k, v, "the starting value must be finite and non-zero (the fit is "
                                "relative to it): set one with --set")
        out[k] = v
    return out


def _network_replay(sc: Scenario, cols: dict[str, np.ndarray], src: str,
                    n_keys: int) -> tuple[np.ndarray, dict[str, np.ndarray], Scenario]:
    """A network's data: t, the logged commands (``u`` for the one valve, or ``u_<valve>``
    each) and any of the network's signals (``x_rod``, ``p_A``, …) as channels. The replay
    scenario gives each logged command to its valve as a table, saved at the samples."""
    from ..components import COMPONENTS
    res = sc.resolved
    valves = [c for c, d in res["network"].items() if "command" in COMPONENTS[d["type"]].params]
    if "u" in cols and len(valves) != 1:
        raise ScenarioError(src, "u", "column", f"the network has {len(valves)} valves ({', '.join(valves)}): "
                            "name each command column u_<valve>")
    commands = {valves[0]: cols["u"]} if "u" in cols else {}
    commands.update({v: cols[f"u_{v}"] for v in valves if f"u_{v}" in cols})
    names = set(sc.model_impl.signal_names(res)) - {f"u_{v}" for v in valves}
    channels = {k: v for k, v in cols.items() if k in names}
    if "t" not in cols or not channels:
        raise ScenarioError(src, "", "", "the data need t and at least one signal of the network ("
                            + ", ".join(sorted(names)) + f"); of these it has {', '.join(cols) or 'none'}")
    t = cols["t"]
    n = len(t)
    if n > MAX_ROWS:
        raise ScenarioError(src, "t", f"{n} rows", f"too many rows: a fit takes at most {MAX_ROWS}")
    for k, v in [("t", t), *((f"u_{c}", u) for c, u in commands.items()), *channels.items()]:
        if len(v) != n:
            raise ScenarioError(src, k, f"{len(v)} samples", f"must have as many samples as t ({n})")
        bad = ~np.isfinite(v)
        if bad.any():
            i = int(np.argmax(bad))
            raise ScenarioError(src, f"{k}[{i}]", float(v[i]), "NaN or infinite value: every sample must be finite")
    need = max(MIN_SAMPLES, PER_PARAMETER * n_keys)
    if n < need:
        raise ScenarioError(src, "t", f"{n} samples", f"too few samples: at least {need} needed for {n_keys} parameter(s)")
    h = (t[-1] - t[0]) / (n - 1)
    dt = np.diff(t)
    if h <= 0 or np.max(np.abs(dt - h)) > 1e-6 * h:
        i = int(np.argmax(np.abs(dt - h)))
        raise ScenarioError(src, "t", f"step {dt[i]:.6g} at sample {i}",
                            f"the time base must be uniform (step {h:.6g} s everywhere, to 1e-6 of it)")
    sub = max(1, math.ceil(h / res["sim"]["dt"] - 1e-9))
    tt = (np.arange(n) * h).tolist()
    changes: dict[str, Any] = {"sim.dt": h / sub, "sim.save_every": sub, "sim.t_end": (n - 1) * h, "sim.t_skip": 0.0}
    changes.update({f"network.{c}.command": {"t": tt, "u": [float(x) for x in u]} for c, u in commands.items()})
    return t, channels, sc.replace(**changes)
def _check_replay(sc: Scenario, t: np.ndarray, src: str) -> None:
    """Refuses a replay that would take absurdly many steps (a time base in ms read as s)."""
    n = len(t)
    h = (t[-1] - t[0]) / (n - 1)
    dt0 = sc.resolved["sim"]["dt"]
    steps = (n - 1) * max(1, math.ceil(h / dt0 - 1e-9))
    if steps > MAX_REPLAY_STEPS:
        raise ScenarioError(src, "t", f"step {h:.6g} s over {t[-1] - t[0]:.6g} s",
                            f"the replay would take {steps:.3g} steps of sim.dt = {dt0:g} s (at most "
                            f"{MAX_REPLAY_STEPS:.0e}): is t in seconds? (a log in ms must be divided by 1000)")


def fit(data: str | os.PathLike[str] | Mapping[str, Any], scenario: Scenario | str | os.PathLike[str],
        keys: Sequence[str], *, threads: int | None = None, max_nfev: int = 100,
        bounds: Mapping[str, Sequence[float]] | None = None, noise: Mapping[str, float] | None = None,
        starts: int = STARTS, global_points: int | None = None,
        progress: bool | Callable[[str], None] = False) -> FitResult:
    """Estimate plant parameters from logged data.

    The data are t, u, y (and x3, or pa and pb); the logged u is replayed open loop and the
    parameters found by least squares, from several starts within bounds, and the residual is
    checked against each channel's noise. For a network (``model = "network"``) the data are t,
    the logged commands (``u`` for its one valve, or ``u_<valve>`` each, else the scenario's
    commands) and any of its signals as channels (``x_rod``, ``p_A``, …); the keys are its
    numeric keys (``network.NAME.PARAM``, ``node.NAME.PARAM``, ``fluid.*``).

    The scenario's controller becomes ``kind = "none"`` with the logged u as its table, the run
    starts at the first sample from the scenario's ``plant.x0`` (set it to the rig's initial
    state, or fit ``plant.x0_1`` / ``plant.x0_3`` as keys when it is not zero) and is saved at the
    data's samples (``sim.dt`` is refined to divide the data's step).

    First a global stage: a scrambled Sobol' sample of the bounds (log-uniform; 16 points per key)
    and the start, one batch; then a local least-squares fit (``scipy.optimize.least_squares``,
    within the bounds) from each of the ``starts`` best of these points; the lowest cost wins.
    Residuals are each channel minus the run, over the channel's noise level (given, or
    estimated from the data's third differences); each iteration's finite-difference Jacobian is
    one :func:`ehpy.simulate_batch` of P + 1 runs. The covariance is s²·(JᵀJ)⁻¹ with s² the
    weighted residual variance (about 1 when the residual is the noise).

    The fit is then checked: a channel whose residual rms exceeds 2× its noise level, a residual
    that is not white (Wald–Wolfowitz runs test, p < 0.01), an estimate at its bound, or
    parameters that the data cannot separate each give a warning (:class:`FitWarning`, and
    ``FitResult.warnings``).

    Parameters
    ----------
    data : str, path or mapping
        A ``.csv`` with a header or an ``.npz`` with columns ``t``, ``u``, ``y`` and optionally
        ``x3`` (or ``pa`` and ``pb``: two channels on a two-chamber plant, their difference
        as x3 otherwise), or a mapping of arrays. The time base must be uniform, every sample
        finite.
    scenario : Scenario, str or path
        The model to fit (its values of ``keys`` are the starting point).
    keys : sequence of str
        Dotted numeric keys, e.g. ``["plant.kv", "plant.beta_e", "plant.b"]``.
    threads : int, optional
        Threads for the batches.
    max_nfev : int
        Iteration budget of each local fit (an integer >= 1).
    bounds : mapping of str to (low, high), optional
        Per key; default the start value ×/÷ 10. A bound must not contain 0.
    noise : mapping of str to float, optional
        Noise standard deviation per channel (``y`` [m], ``x3``, ``pa``, ``pb`` [Pa]); the
        channels not given are estimated.
    starts : int
        Local fits to run (from the best points of the global stage).
    global_points : int, optional
        Points of the global stage (default 16 per key; 0: only the start).
    progress : bool or callable
        A line per iteration: True prints it on stderr, a callable receives it.

    Returns
    -------
    FitResult
        ``estimates``, ``std_errors`` and ``covariance`` keyed by dotted key, ``warnings``;
        ``save(dir)`` writes ``fit.json`` and ``fit.png``.

    Raises
    ------
    ScenarioError
        Missing column, NaN, a non-uniform time base, too few or too many samples (more than
        1e6 rows, or a replay of more than 5e7 steps), an unknown key, a bad ``max_nfev``, bad
        bounds or noise.

    Examples
    --------
    >>> import numpy as np, ehpy
    >>> from ehpy.analysis.fit import replay
    >>> sc = ehpy.Scenario.builtin("paper").replace(**{"disturbance.offset": 0.0, "disturbance.amplitude": 0.0})
    >>> t = np.arange(2001) * 1e-4
    >>> u = 0.2 * np.sin(2 * np.pi * 40 * t)
    >>> truth = sc.replace(**{"plant.kv": 1.4e-5})
    >>> r = replay(truth, t, u)
    >>> noisy = dict(t=t, u=u, y=r["x1"] + 1e-6 * np.random.default_rng(1).standard_normal(len(t)))
    >>> res = ehpy.fit(noisy, sc, ["plant.kv"])
    >>> round(res.estimates["plant.kv"] / 1.4e-5, 2), res.warnings
    (1.0, [])
    """
    from scipy.optimize import least_squares

    from ..simulate import simulate_batch
    from .linear import _as_scenario
    sc = _as_scenario(scenario)
    if sc.model not in ("servo", "network"):
        raise ScenarioError(sc.source, "model", sc.model, "fitting replays a servo plant (model = \"servo\") "
                            "or a network (model = \"network\")")
    if isinstance(max_nfev, bool) or not isinstance(max_nfev, int) or max_nfev < 1:
        raise ScenarioError("fit", "max_nfev", max_nfev, "must be an integer >= 1 (the least-squares evaluations)")
    if not (isinstance(starts, int) and starts >= 1):
        raise ScenarioError("--starts", "starts", starts, "must be an integer >= 1")
    if global_points is not None and not (isinstance(global_points, int) and global_points >= 0):
        raise ScenarioError("--global-points", "global_points", global_points, "must be an integer >= 0")
    if sc.model == "network":
        cols, src = load_data(data, every=True)
        p0 = _check_network_keys(sc, list(keys))
        t, channels, run = _network_replay(sc, cols, src, len(p0))
        _check_replay(sc, t, src)
    else:
        cols, src = load_data(data)
        p0 = _check_keys(sc, list(keys))
        t, u, channels = _check_data(cols, src, len(p0), sc.get("plant.cylinder") == "two-chamber")
        _check_replay(sc, t, src)
        # the start is the scenario's x0: a noisy first sample would bias the whole fit
        run = replay_scenario(sc, t, u)
    box = _bounds_of(p0, bounds)
    sigma, sigma_given, notes = _noise_of(channels, cols, noise)
    say: Callable[[str], None] | None
    if progress is True:
        def say(m: str) -> None:
            print("fit: " + m, file=sys.stderr, flush=True)
    else:
        say = progress or None
    names = list(p0)
    P = len(names)
    base = np.array([p0[k] for k in names])
    lo_t = np.array([min(box[k][0] / p0[k], box[k][1] / p0[k]) for k in names])
    hi_t = np.array([max(box[k][0] / p0[k], box[k][1] / p0[k]) for k in names])
    n = len(t)
    m_res = n * len(channels)
    fails = {"n": 0}

    def residuals_of(b: Any, i: int) -> np.ndarray:
        parts = []
        for k, v in channels.items():
            sim = b["x1" if k == "y" else k][i, :n]
            parts.append((sim - v) / sigma[k])
        return np.concatenate(parts)

    def runs(thetas: np.ndarray) -> list[np.ndarray | None]:
        vals = thetas * base[None, :]
        b = simulate_batch(run, {k: vals[:, j] for j, k in enumerate(names)}, keep="trajectories", threads=threads)
        out: list[np.ndarray | None] = []
        for i in range(len(thetas)):
            r = residuals_of(b, i) if b.status[i] in (0, 2) else None
            out.append(r if r is not None and np.all(np.isfinite(r)) else None)
        return out

    def fmt(theta: np.ndarray) -> str:
        return ", ".join(f"{k} = {theta[j] * base[j]:.6g}" for j, k in enumerate(names))

    # global stage: the start and a Sobol' sample of the bounds (log-uniform), one batch
    npts = GLOBAL_PER_KEY * P if global_points is None else global_points
    cand_start = bool(np.all((lo_t <= 1) & (1 <= hi_t)))
    cand = [np.ones(P)] if cand_start else []
    if npts:
        q = _sobol(npts, P)
        cand += list(np.exp(np.log(lo_t) + q * (np.log(hi_t) - np.log(lo_t))))
    thetas = np.array(cand)
    rs = runs(thetas)
    costs = np.array([0.5 * float(r @ r) if r is not None else math.inf for r in rs])
    order = [i for i in np.argsort(costs, kind="stable") if math.isfinite(costs[i])][:starts]
    if not order:
        raise ScenarioError(src, "", "", "the replay failed at the start and at every point of the global stage "
                            "(a non-finite state): check the scenario, the data's u and --bounds")
    if say:
        say(f"global stage: {len(thetas)} runs, best cost {costs[order[0]]:.6g} at {fmt(thetas[order[0]])}")
    big = 1e3 * max(1.0, math.sqrt(2 * costs[order[0]] / m_res))

    def fun(theta: np.ndarray) -> np.ndarray:
        (r,) = runs(theta[None, :])
        if r is None:
            fails["n"] += 1
            return np.full(m_res, big)
        return r

    state: dict[str, Any] = {"start": 0, "it": 0, "label": ""}

    def jac(theta: np.ndarray) -> np.ndarray:
        steps = REL_STEP * np.maximum(np.abs(theta), 1e-3)
        # step inward at an upper bound, so the trial stays inside
        steps = np.where(theta + steps > hi_t, -steps, steps)
        th = np.repeat(theta[None, :], P + 1, axis=0)
        th[1:] += np.diag(steps)
        rs_ = runs(th)
        if rs_[0] is None:
            raise ScenarioError(src, "", "", "the replay failed at the current estimate (a non-finite state)")
        cols_j = []
        for j in range(P):
            rj = rs_[j + 1]
            if rj is None:
                raise ScenarioError(src, names[j], float(th[j + 1, j] * base[j]), "the replay failed there")
            cols_j.append((rj - rs_[0]) / steps[j])
        state["it"] += 1
        if say:
            say(f"local fit {state['start']} (from {state['label']}), iteration {state['it']}: "
                f"cost {0.5 * float(rs_[0] @ rs_[0]):.6g}, " + fmt(theta))
        return np.column_stack(cols_j)

    tried: list[dict[str, Any]] = []
    acc = {"nfev": 0, "njev": 0}

    def local(s_i: int, x0: np.ndarray, label: str) -> Any:
        state["start"], state["it"], state["label"] = s_i, 0, label
        x0 = np.clip(x0, lo_t, hi_t)
        try:
            sol = least_squares(fun, x0, jac=jac, bounds=(lo_t, hi_t), method="trf", x_scale=1.0,
                                max_nfev=max_nfev, xtol=1e-10, ftol=1e-10, gtol=1e-12)
        except ScenarioError as e:
            notes.append(f"{label} ({fmt(x0)}) abandoned: {e.allowed}")
            return None
        acc["nfev"] += int(sol.nfev)
        acc["njev"] += int(sol.njev or 0)
        tried.append({"from": label, "start": {k: float(x0[j] * base[j]) for j, k in enumerate(names)},
                      "estimate": {k: float(sol.x[j] * base[j]) for j, k in enumerate(names)},
                      "cost": float(sol.cost), "success": bool(sol.success), "message": str(sol.message)})
        return sol

    best: Any = None
    for s_i, idx in enumerate(order, 1):
        sol = local(s_i, thetas[idx], "global stage" if idx or not cand_start else "start")
        if sol is not None and (best is None or sol.cost < best.cost):
            best = sol
    if best is None:
        raise ScenarioError(src, "", "", "the replay failed in every local fit: " + "; ".join(notes[-len(order):]))
    # scans: each key alone over its bounds (coarse, log) and near the best (fine), the others at
    # the best; a discrete event (a stick-slip that comes or goes) leaves basins that a local fit
    # cannot leave and a joint sample of the box is too sparse to find
    for rnd in range(1, SCAN_ROUNDS + 1):
        pts = []
        for j in range(P):
            g = np.exp(np.concatenate([np.linspace(math.log(lo_t[j]), math.log(hi_t[j]), SCAN_POINTS),
                                       math.log(best.x[j]) + np.linspace(-1, 1, SCAN_POINTS) * math.log(SCAN_NEAR)]))
            g = g[(g >= lo_t[j]) & (g <= hi_t[j])]
            th = np.repeat(best.x[None, :], len(g), axis=0)
            th[:, j] = g
            pts.append(th)
        scan = np.concatenate(pts)
        rs = runs(scan)
        sc_cost = np.array([0.5 * float(r @ r) if r is not None else math.inf for r in rs])
        i = int(np.argmin(sc_cost))
        if say:
            say(f"scan {rnd}: {len(scan)} runs, best cost {sc_cost[i]:.6g} against {best.cost:.6g}")
        if not sc_cost[i] < best.cost * (1 - 1e-9):
            break
        sol = local(len(order) + rnd, scan[i], f"scan {rnd}")
        if sol is None or not sol.cost < best.cost:
            break
        best = sol
    nfev, njev = acc["nfev"], acc["njev"]
    sol = best
    dof = max(m_res - P, 1)
    s2 = float(2.0 * sol.cost / dof)
    jj = sol.jac.T @ sol.jac
    try:
        cov_t = s2 * np.linalg.inv(jj)
        if not np.all(np.isfinite(cov_t)):
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        cov_t = np.full((P, P), np.inf)
    cov = cov_t * np.outer(base, base)
    se = np.sqrt(np.clip(np.diag(cov), 0, None))
    warn: list[str] = []
    if not np.all(np.isfinite(se)) or np.linalg.cond(jj) > 1e14:
        warn.append("the parameters are not all identifiable from these data (J^T J is singular): their "
                    "standard errors and covariance mean nothing")
    if fails["n"]:
        notes.append(f"{fails['n']} trial point(s) made the replay fail and were rejected")
    est = {k: float(sol.x[j] * base[j]) for j, k in enumerate(names)}
    std = {k: float(se[j]) for j, k in enumerate(names)}
    covariance = {a: {b: float(cov[i, j]) for j, b in enumerate(names)} for i, a in enumerate(names)}
    for j, k in enumerate(names):
        at = "lower" if sol.x[j] <= lo_t[j] * (1 + 1e-9) else "upper" if sol.x[j] >= hi_t[j] * (1 - 1e-9) else ""
        if at or sol.active_mask[j]:
            side = at or ("lower" if sol.active_mask[j] < 0 else "upper")
            warn.append(f"{k} = {est[k]:.6g} is at its {side} bound ({box[k][0]:.6g}:{box[k][1]:.6g}): the best "
                        "fit lies outside; widen --bounds or question the model")
    (rbest,) = runs(sol.x[None, :])
    fitted, rms, checks = {}, {}, {}
    off = 0
    for k, v in channels.items():
        rr = rbest[off:off + n] * sigma[k] if rbest is not None else np.full(n, np.nan)
        fitted[k] = v + rr
        rms[k] = float(np.sqrt(np.mean(rr ** 2)))
        rt = runs_test(rr)
        checks[k] = {"rms": rms[k], "noise": sigma[k], "rms_over_noise": rms[k] / sigma[k],
                     "runs_test": rt.to_dict()}
        src_k = "given" if sigma_given[k] else "estimated"
        if not rms[k] <= RMS_LIMIT * sigma[k]:
            warn.append(f"residual of {k}: rms {rms[k]:.3g} is {rms[k] / sigma[k]:.3g}× its noise level "
                        f"{sigma[k]:.3g} ({src_k}), above {RMS_LIMIT:g}×: the model does not reproduce the data "
                        "(a local minimum, a wrong model, or a parameter left out)")
        if not rt.p >= RUNS_P:
            warn.append(f"residual of {k} is not white: {rt.runs} runs of one sign against "
                        f"{rt.expected:.0f} ± {rt.std:.0f} for noise (runs test p = {rt.p:.2g} < {RUNS_P:g}): "
                        "the misfit has structure, see fit.png")
        off += n
    try:
        from ..guidance import check
        g = check(run.replace(**est))
        if g.unstable:
            notes.append("the replay at the estimate runs past its step-size limit ("
                         + "; ".join(g.warnings) + "): refine the scenario's sim.dt to be sure")
    except (ScenarioError, KeyError, TypeError):
        pass
    for w in warn:
        warnings.warn(f"ehpy.fit: {w}", FitWarning, stacklevel=2)
    return FitResult(est, std, dict(p0), t, dict(channels), fitted, rms, float(sol.cost), nfev, njev,
                     bool(sol.success), str(sol.message), src, notes, covariance, box, sigma, sigma_given, checks,
                     tried, warn)


def replay_scenario(sc: Scenario, t: np.ndarray, u: np.ndarray, *, x3_0: float | None = None,
                    y_0: float | None = None) -> Scenario:
    """The scenario that replays ``u`` (sampled at ``t``, uniform) open loop from t[0], saved at
    the samples: ``controller.kind = "none"``, dt refined to divide the data's step."""
    t = np.asarray(t, dtype=float)
    n = len(t)
    h = (t[-1] - t[0]) / (n - 1)
    dt0 = sc.resolved["sim"]["dt"]
    sub = max(1, math.ceil(h / dt0 - 1e-9))
    x0 = list(sc.resolved["plant"]["x0"])
    if y_0 is not None:
        x0[0] = y_0
    if x3_0 is not None:
        x0[2] = x3_0
    tt = (np.arange(n) * h).tolist()
    return sc.replace(**{
        "controller.kind": "none", "controller.u": {"t": tt, "u": [float(x) for x in u]},
        "sim.dt": h / sub, "sim.save_every": sub, "sim.t_end": (n - 1) * h, "sim.t_skip": 0.0,
        # a DSP's delay (sim.delay, in control periods) stays between the logged u and the valve
        "sim.control_period": sc.resolved["sim"]["control_period"] if sc.resolved["sim"]["delay"] else 0.0,
        "sim.force": True, "noise.position_std": 0.0, "noise.position_bound": 0.0,
        "plant.x0": x0,
    })


def replay(sc: Scenario, t: np.ndarray, u: np.ndarray) -> Any:
    """Runs ``u`` open loop on the scenario's plant (see :func:`replay_scenario`); a Result."""
    from ..simulate import simulate
    return simulate(replay_scenario(sc, t, u), force=True)


def _pairs(opt: str, text: str | None) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in (text or "").split(","):
        if not item.strip():
            continue
        k, eq, v = item.partition("=")
        if not eq or not k.strip() or not v.strip():
            raise ScenarioError(opt, item.strip(), "", "must be KEY=VALUE pairs, comma separated")
        out[k.strip()] = v.strip()
    return out


def parse_bounds(text: str | None) -> dict[str, tuple[float, float]]:
    """``--bounds plant.fc=10:1000,plant.fs=20:2000`` as {key: (low, high)}."""
    out = {}
    for k, v in _pairs("--bounds", text).items():
        lo, colon, hi = v.partition(":")
        try:
            if not colon:
                raise ValueError
            out[k] = (float(lo), float(hi))
        except ValueError:
            raise ScenarioError("--bounds", k, v, "must be LO:HI, e.g. plant.fc=10:1000") from None
    return out


def parse_noise(text: str | None) -> dict[str, float]:
    """``--noise y=1e-6,pa=5e4`` as {channel: standard deviation}."""
    out = {}
    for k, v in _pairs("--noise", text).items():
        try:
            out[k] = float(v)
        except ValueError:
            raise ScenarioError("--noise", k, v, "must be a number (the channel's noise standard deviation, "
                                "m for y, Pa for a pressure)") from None
    return out


def cmd_fit(args: Any) -> int:
    from ..scenario import load_scenario_arg as _scenario
    sc = _scenario(args.scenario, args.set)
    keys = [k.strip() for k in args.keys.split(",") if k.strip()]
    bounds, noise = parse_bounds(args.bounds), parse_noise(args.noise)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)  # printed below, once, as ehpy's own lines
        res = fit(args.data, sc, keys, threads=args.threads, bounds=bounds, noise=noise, starts=args.starts,
                  global_points=args.global_points, progress=not args.quiet)
    print(f"{res.source}: {len(res.t)} samples, {res.nfev} evaluations, {res.njev} Jacobians (one batch each), "
          f"{len(res.starts)} local fit(s)"
          f"{'' if res.success else ' (not converged: ' + res.message + ')'}")
    for k, v in res.estimates.items():
        lo, hi = res.bounds[k]
        print(f"  {k:20s} {v:.6g} ± {res.std_errors[k]:.3g}   (start {res.initial[k]:.6g}, bounds {lo:.6g}:{hi:.6g})")
    for k, c in res.checks.items():
        rt = c["runs_test"]
        print(f"  residual {k}: rms {c['rms']:.4g} = {c['rms_over_noise']:.3g}× noise {c['noise']:.4g} "
              f"({'given' if res.noise_given[k] else 'estimated'}), runs test p = {rt['p']:.3g}")
    for note in res.notes:
        print("  note: " + note)
    if res.warnings:
        print(f"  NOT CREDIBLE: {len(res.warnings)} warning(s), on stderr" + (" and in fit.json" if args.out else ""))
    if args.out:
        for p in res.save(args.out):
            print(f"wrote {p}")
    for w in res.warnings:
        print(f"ehpy: warning: {w}", file=sys.stderr)
    if not res.success:
        print(f"ehpy: the fit did not converge: {res.message}", file=sys.stderr)
        return 3
    return 0


def add_parsers(sub: Any) -> None:
    """Registers ``ehpy fit``."""
    s = sub.add_parser("fit", help="estimate plant parameters from logged t, u, y (x3) by open-loop replay "
                       "and least squares")
    s.add_argument("data", help="a .csv (with a header) or .npz with t, u, y and optionally x3 (or pa, pb)")
    s.add_argument("--scenario", required=True, help="the model: a scenario file or a built-in name")
    s.add_argument("--keys", required=True, help="dotted keys to fit, comma separated, e.g. plant.kv,plant.beta_e")
    s.add_argument("--bounds", metavar="KEY=LO:HI,...", help="search bounds per key, e.g. plant.fc=10:1000 "
                   f"(default: the start value ×/÷ {BOUND_FACTOR:g})")
    s.add_argument("--noise", metavar="CHANNEL=STD,...", help="noise standard deviation per channel (y [m], x3, "
                   "pa, pb [Pa]), e.g. y=1e-6,pa=5e4,pb=5e4 (default: estimated from the data)")
    s.add_argument("--starts", type=int, default=STARTS, help=f"local fits from the best points of the global "
                   f"stage (default {STARTS})")
    s.add_argument("--global-points", type=int, help=f"points of the global stage (default {GLOBAL_PER_KEY} per "
                   "key; 0: the start only)")
    s.add_argument("--threads", type=int, help="threads for the batches (default: all cores)")
    s.add_argument("--out", help="directory for fit.json and fit.png")
    s.add_argument("--quiet", action="store_true", help="no progress line per iteration on stderr")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="change a key of the scenario")
    s.set_defaults(func=cmd_fit)
