"""Plant parameters from logged data.

Replay the logged u open loop, least squares on y (and x3) with a finite-difference Jacobian that
is one batch of P + 1 runs per iteration. See ``docs/linear.md``.
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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


@dataclass
class FitResult:
    """Estimates and standard errors keyed by dotted key, the fit's trajectories and the
    optimiser's account."""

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

    def to_dict(self) -> dict[str, Any]:
        return {"estimates": self.estimates, "std_errors": self.std_errors, "initial": self.initial,
                "rms_residual": self.rms, "cost": self.cost, "nfev": self.nfev, "njev": self.njev,
                "success": self.success, "message": self.message, "data": self.source, "notes": self.notes}

    def save(self, out_dir: str | os.PathLike[str]) -> list[Path]:
        """Writes ``fit.json`` and ``fit.png`` to ``out_dir``."""
        from ..result import atomic_write
        d = Path(out_dir)
        d.mkdir(parents=True, exist_ok=True)
        pj, pp = d / "fit.json", d / "fit.png"
        atomic_write(pj, lambda tmp: Path(tmp).write_text(json.dumps(self.to_dict(), indent=1)), ".json")
        self.plot(pp)
        return [pj, pp]

    def plot(self, path: str | os.PathLike[str]) -> None:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from ..result import atomic_write
        names = list(self.measured)
        fig, axes = plt.subplots(2 * len(names), 1, sharex=True, figsize=(8, 2.6 * 2 * len(names)))
        for k, name in enumerate(names):
            ax, axr = axes[2 * k], axes[2 * k + 1]
            ax.plot(self.t, self.measured[name], ".", ms=2, color="0.5", label="data")
            ax.plot(self.t, self.fitted[name], "-", lw=1, label="fitted model")
            ax.set_ylabel(name + (" [m]" if name == "y" else " [Pa]"))
            ax.legend(fontsize=8)
            axr.plot(self.t, self.measured[name] - self.fitted[name], lw=0.8)
            axr.set_ylabel("residual")
        axes[-1].set_xlabel("t [s]")
        text = ", ".join(f"{k} = {v:.4g} ± {self.std_errors[k]:.2g}" for k, v in self.estimates.items())
        axes[0].set_title(text, fontsize=8)
        fig.tight_layout()
        atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110), ".png")
        plt.close(fig)


def load_data(data: str | os.PathLike[str] | Mapping[str, Any]) -> tuple[dict[str, np.ndarray], str]:
    """Columns t, u, y (and x3, or pa and pb) from a CSV with a header, an npz or a mapping."""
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
                        if k in ("t", "u", "y", "x1", "x3", "pa", "pb")}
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
            raise ScenarioError("--keys", k, "unknown", "not a key that an open-loop replay can fit; allowed: "
                                + ", ".join(fit))
        try:
            v = float(sc.get(k))
        except KeyError:
            x0 = {"plant.x0_1": 0, "plant.x0_2": 1, "plant.x0_3": 2}
            if k not in x0:
                raise ScenarioError("--keys", k, "unknown", "no such scenario key") from None
            v = float(sc.get("plant.x0")[x0[k]])
        if v == 0 or not math.isfinite(v):
            raise ScenarioError(sc.source, k, v, "the starting value must be finite and non-zero (the fit is "
                                "relative to it): set one with --set")
        out[k] = v
    return out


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
        progress: bool = False) -> FitResult:
    """Estimate plant parameters from logged data.

    The data are t, u, y (and x3, or pa and pb); the logged u is replayed open loop and the
    parameters found by least squares.

    The scenario's controller becomes ``kind = "none"`` with the logged u as its table, the run
    starts at the first sample from the scenario's ``plant.x0`` (set it to the rig's initial
    state, or fit ``plant.x0_1`` / ``plant.x0_3`` as keys when it is not zero) and is saved at the data's samples (``sim.dt`` is refined to divide the data's step).
    Residuals are each channel minus the run, over the channel's standard deviation; the
    parameters are scaled by their starting values (the scenario's). Each iteration's
    finite-difference Jacobian is one :func:`ehpy.simulate_batch` of P + 1 runs. Standard errors
    come from s²·(JᵀJ)⁻¹ with s² the residual variance (one noise level per channel, relative
    to its spread).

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
        Iteration budget of ``scipy.optimize.least_squares`` (at least 1).
    progress : bool
        Print one line per iteration (its cost and estimates) on stderr.

    Returns
    -------
    FitResult
        ``estimates`` and ``std_errors`` keyed by dotted key; ``save(dir)`` writes ``fit.json``
        and ``fit.png``.

    Raises
    ------
    ScenarioError
        Missing column, NaN, a non-uniform time base, too few or too many samples (more than
        1e6 rows, or a replay of more than 5e7 steps), an unknown key, a bad ``max_nfev``.

    Examples
    --------
    >>> import numpy as np, ehpy
    >>> from ehpy.analysis.fit import replay
    >>> sc = ehpy.Scenario.builtin("paper").replace(**{"disturbance.offset": 0.0, "disturbance.amplitude": 0.0})
    >>> t = np.arange(2001) * 1e-4
    >>> u = 0.2 * np.sin(2 * np.pi * 40 * t)
    >>> truth = sc.replace(**{"plant.kv": 1.4e-5})
    >>> r = replay(truth, t, u)
    >>> res = ehpy.fit(dict(t=t, u=u, y=r["x1"], x3=r["x3"]), sc, ["plant.kv"])
    >>> round(res.estimates["plant.kv"] / 1.4e-5, 3)
    1.0
    """
    from scipy.optimize import least_squares

    from ..simulate import simulate_batch
    from .linear import _as_scenario
    sc = _as_scenario(scenario)
    if sc.model != "servo":
        raise ScenarioError(sc.source, "model", sc.model, "fitting replays the servo plant: model = \"servo\"")
    if isinstance(max_nfev, bool) or not isinstance(max_nfev, int) or max_nfev < 1:
        raise ScenarioError("fit", "max_nfev", max_nfev, "must be an integer >= 1 (the least-squares evaluations)")
    cols, src = load_data(data)
    p0 = _check_keys(sc, list(keys))
    t, u, channels = _check_data(cols, src, len(p0), sc.get("plant.cylinder") == "two-chamber")
    _check_replay(sc, t, src)
    # the start is the scenario's x0: a noisy first sample would bias the whole fit
    run = replay_scenario(sc, t, u)
    names = list(p0)
    base = np.array([p0[k] for k in names])
    scale = {k: float(np.std(v)) or 1.0 for k, v in channels.items()}
    n = len(t)
    fails = {"n": 0}

    def residuals_of(b: Any, i: int) -> np.ndarray:
        parts = []
        for k, v in channels.items():
            sim = b["x1" if k == "y" else k][i, :n]
            parts.append((sim - v) / scale[k])
        return np.concatenate(parts)

    def runs(thetas: np.ndarray) -> list[np.ndarray | None]:
        vals = thetas * base[None, :]
        b = simulate_batch(run, {k: vals[:, j] for j, k in enumerate(names)}, keep="trajectories", threads=threads)
        out: list[np.ndarray | None] = []
        for i in range(len(thetas)):
            r = residuals_of(b, i) if b.status[i] in (0, 2) else None
            out.append(r if r is not None and np.all(np.isfinite(r)) else None)
        return out

    penalty = 1e3 * math.sqrt(n * len(channels))

    def fun(theta: np.ndarray) -> np.ndarray:
        (r,) = runs(theta[None, :])
        if r is None:
            fails["n"] += 1
            return np.full(n * len(channels), penalty / math.sqrt(n * len(channels)))
        return r

    def jac(theta: np.ndarray) -> np.ndarray:
        steps = REL_STEP * np.maximum(np.abs(theta), 1e-3)
        th = np.repeat(theta[None, :], len(theta) + 1, axis=0)
        th[1:] += np.diag(steps)
        rs = runs(th)
        if rs[0] is None:
            raise ScenarioError(src, "", "", "the replay failed at the current estimate (a non-finite state)")
        if progress:
            fails["it"] = fails.get("it", 0) + 1
            est = ", ".join(f"{k} = {theta[j] * base[j]:.6g}" for j, k in enumerate(names))
            print(f"fit: iteration {fails['it']}, cost {0.5 * float(rs[0] @ rs[0]):.6g}, {est}", file=sys.stderr,
                  flush=True)
        cols_j = []
        for j in range(len(theta)):
            rj = rs[j + 1]
            if rj is None:
                raise ScenarioError(src, names[j], float(th[j + 1, j] * base[j]), "the replay failed there")
            cols_j.append((rj - rs[0]) / steps[j])
        return np.column_stack(cols_j)

    sol = least_squares(fun, np.ones(len(names)), jac=jac, bounds=(1e-6, np.inf), method="trf",
                        x_scale=1.0, max_nfev=max_nfev, xtol=1e-12, ftol=1e-12, gtol=1e-12)
    m_res = len(sol.fun)
    dof = max(m_res - len(names), 1)
    s2 = float(2.0 * sol.cost / dof)
    jj = sol.jac.T @ sol.jac
    try:
        cov = s2 * np.linalg.inv(jj)
        se = np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        se = np.full(len(names), np.inf)
    notes = []
    if not np.all(np.isfinite(se)) or np.linalg.cond(jj) > 1e14:
        notes.append("the parameters are not all identifiable from these data (J^T J is singular)")
    if fails["n"]:
        notes.append(f"{fails['n']} trial point(s) made the replay fail and were rejected")
    est = {k: float(sol.x[j] * base[j]) for j, k in enumerate(names)}
    std = {k: float(se[j] * base[j]) for j, k in enumerate(names)}
    (rbest,) = runs(sol.x[None, :])
    fitted = {}
    rms = {}
    off = 0
    for k, v in channels.items():
        rr = rbest[off:off + n] * scale[k] if rbest is not None else np.full(n, np.nan)
        fitted[k] = v + rr
        rms[k] = float(np.sqrt(np.mean(rr ** 2)))
        off += n
    return FitResult(est, std, dict(p0), t, dict(channels), fitted, rms, float(sol.cost), int(sol.nfev),
                     int(sol.njev or 0), bool(sol.success), str(sol.message), src, notes)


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


def cmd_fit(args: Any) -> int:
    from ..cli import _scenario
    sc = _scenario(args.scenario, args.set)
    keys = [k.strip() for k in args.keys.split(",") if k.strip()]
    res = fit(args.data, sc, keys, threads=args.threads, progress=True)
    print(f"{res.source}: {len(res.t)} samples, {res.nfev} evaluations, {res.njev} Jacobians (one batch each)"
          f"{'' if res.success else ' (not converged: ' + res.message + ')'}")
    for k, v in res.estimates.items():
        print(f"  {k:20s} {v:.6g} ± {res.std_errors[k]:.3g}   (start {res.initial[k]:.6g})")
    for k, v in res.rms.items():
        print(f"  rms residual {k}: {v:.4g}")
    for note in res.notes:
        print("  note: " + note)
    if args.out:
        for p in res.save(args.out):
            print(f"wrote {p}")
    if not res.success:
        import sys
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
    s.add_argument("--threads", type=int, help="threads for the batches (default: all cores)")
    s.add_argument("--out", help="directory for fit.json and fit.png")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="change a key of the scenario")
    s.set_defaults(func=cmd_fit)
