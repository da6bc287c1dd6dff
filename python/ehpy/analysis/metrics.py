"""Analysis of runs: metrics over a window, Yao-style indices, Lyapunov functions, the §4 bound."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ..result import Result
from ..stability import StabilityReport, check

TIME_EPS = 1e-12  # a saved time within this of a window's end is inside it (grid round-off)


def window(r: Result, t0: float = 0.0, t1: float | None = None) -> np.ndarray:
    t = r.t
    m = t >= t0 - TIME_EPS
    if t1 is not None:
        m &= t <= t1 + TIME_EPS
    return m


def yao_indices(e: np.ndarray) -> dict[str, float]:
    """max, mean and standard deviation of |e| (the indices of Yao et al.)."""
    a = np.abs(np.asarray(e, dtype=float))
    return {"max_abs_e": float(a.max()), "mean_abs_e": float(a.mean()), "std_abs_e": float(a.std())}


def window_metrics(r: Result, t0: float = 0.0, t1: float | None = None) -> dict[str, float]:
    """Tracking and effort metrics of a servo run over t0 <= t <= t1 (on the saved samples)."""
    m = window(r, t0, t1)
    e = r["e"][m]
    u = r["u"][m]
    dt = float(r.t[1] - r.t[0]) if len(r.t) > 1 else 0.0
    out = {"rmse_e": float(np.sqrt(np.mean(e ** 2))), **yao_indices(e), "iae": float(np.abs(e).sum() * dt),
           "rms_u": float(np.sqrt(np.mean(u ** 2))), "max_abs_u": float(np.abs(u).max())}
    out["rms_vhat_err"] = float(np.sqrt(np.mean((r["v_hat"][m] - r["x2"][m]) ** 2)))
    out["rms_dhat_err"] = float(np.sqrt(np.mean((r["d_hat"][m] - r["d"][m]) ** 2)))
    return out


def lyapunov(r: Result) -> dict[str, np.ndarray]:
    """V1, V2, V3 along a servo run, from the true states and the true d (computed in the core)."""
    return {"V1": r["V1"], "V2": r["V2"], "V3": r["V3"]}


def bound_check(r: Result, resolved: Mapping[str, Any], t0: float = 0.5, ddmax: float | None = None,
                theta: float = 0.5) -> dict[str, Any]:
    """The §4 ultimate bound against the measured sup of V3 after t0."""
    rep: StabilityReport = check(resolved, ddmax=ddmax, theta=theta)
    sup = float(r["V3"][window(r, t0)].max())
    return {"report": rep, "sup_V3": sup, "within": bool(rep.holds and sup <= rep.v3_bound)}
