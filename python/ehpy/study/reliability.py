"""Rare failures: the probability of an event over a study's uncertainty (``[reliability]`` in a study).

A study file gains one table::

    [reliability]
    event = { metric = "max_abs_e", above = 2e-4 }   # or below = ...
    method = "subset"     # "mc" | "subset" (subset simulation) | "form-is" (FORM design point, then importance sampling)
    target_cov = 0.1      # stop when the estimate's coefficient of variation is below this
    budget = 50000        # runs at most, per controller
    p0 = 0.1              # subset: the conditional probability of each level
    n = 2000              # optional: samples per level (subset), per block (mc, form-is); default the study's n
    seed = 1              # optional: default the study's seed

The ``[vary]`` keys are independent, so the map to standard normal space is the Rosenblatt
transform of independent marginals: key j of a point u is ``F_j^-1(Phi(u_j))`` (exact for an
untruncated normal, ``mean + std·u``, and lognormal, ``exp(mu + sigma·u)``). Every method works
in u-space and calls the model one batch at a time (a level's samples, a step of all Markov
chains, a finite-difference stencil, a block of importance samples), so the runs are chunked,
written to disk, resumed and sent to Dask like any study's.

The event is ``metric > above`` (or ``metric < below``). A run that fails (status != 0 or a
non-finite metric) counts as an event, and is also counted apart (``failed_runs``).

Methods, each returning p_f, its coefficient of variation, a 95 % interval and the runs used:

- ``mc``: blocks of n plain samples until the CoV, sqrt((1 - p) / (N p)), is below
  ``target_cov`` or the budget is spent; the exact (Clopper-Pearson) interval.
- ``subset``: subset simulation (Au & Beck 2001) with p0 per level and adaptive conditional
  sampling (Papaioannou et al. 2015: all chains step at once, one batch per step, the proposal
  spread adapted towards 44 % acceptance). CoV by Au & Beck's estimate with the chains'
  correlation; the interval is lognormal with that CoV. Independent repetitions are averaged
  until ``target_cov`` or the budget (a repetition starts only if the budget can pay for one);
  from three on, the mean's CoV is the larger of the pooled estimate and the repetitions' spread.
- ``form-is``: FORM by the improved HL-RF iteration (Zhang & Der Kiureghian 1995; gradients by
  forward differences, one batch per step with the line search's trial points), started from the
  point of a plain sample nearest the event, then importance sampling around the design point
  until ``target_cov``. Reports the design point, beta and FORM's own Phi(-beta) beside the
  sampled estimate, and a note when the sample's points nearest the event lie on both sides of
  the design point (an event region in several parts, which sampling around one point misses).

The methods are written here rather than taken from OpenTURNS: its algorithms can take a whole
sample per call, but they own the loop, so the chunk files, a resume after a kill and Dask
scheduling would have to sit behind their callback; a few hundred lines of NumPy keep them in
the study's machinery, and they are checked against limit states with exact probabilities.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ScenarioError
from ..result import atomic_write
from ..schema import did_you_mean

METHODS = ("mc", "subset", "form-is")
REL_KEYS = ("event", "method", "target_cov", "budget", "p0", "n", "seed")
FORMAT = "ehpy-reliability/1"
Z95 = 1.959963984540054
ACCEPT = 0.44          # aCS's target acceptance rate
MAX_LEVELS = 60        # subset: p0^60 is far below any probability asked
FD_STEP = 0.05         # form: forward-difference step in u-space
FORM_ITER = 40


# ----------------------------------------------------------------------------------------------
# the estimate


@dataclass
class Estimate:
    """What a method found: p (None when it did not finish), its CoV, the 95 % interval, runs."""

    method: str
    p: float | None
    cov: float
    ci: tuple[float, float]
    runs: int
    events: int = 0
    complete: bool = True
    beta: float | None = None
    design_u: list[float] | None = None
    p_form: float | None = None
    levels: list[dict[str, Any]] = field(default_factory=list)
    repetitions: list[dict[str, Any]] = field(default_factory=list)
    trace: list[dict[str, Any]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {"method": self.method, "p_f": self.p, "cov": self.cov, "ci95": list(self.ci), "runs": self.runs,
                "events": self.events, "complete": self.complete, "beta": self.beta, "design_point_u": self.design_u,
                "p_form": self.p_form, "levels": self.levels, "repetitions": self.repetitions, "trace": self.trace,
                "notes": self.notes}


Limit = Callable[[np.ndarray, str], np.ndarray]
"""g(U, stage): U (n, d) in standard normal space -> y (n,), the event where y > 0 (+inf: a failed run)."""


def _lognormal_ci(p: float, cov: float) -> tuple[float, float]:
    if not p > 0 or not math.isfinite(cov):
        return 0.0, 1.0
    s = math.sqrt(math.log1p(cov * cov))
    return p * math.exp(-Z95 * s), min(1.0, p * math.exp(Z95 * s))


def clopper_pearson(k: int, n: int) -> tuple[float, float]:
    from scipy.stats import beta
    lo = 0.0 if k == 0 else float(beta.ppf(0.025, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(0.975, k + 1, n - k))
    return lo, hi


def mc(g: Limit, d: int, n: int, budget: int, target_cov: float, seed: int) -> Estimate:
    """Plain Monte Carlo in blocks of n until the CoV is below target_cov or the budget."""
    rng = np.random.default_rng([seed, 0])
    N = k = 0
    cov = math.inf
    trace = []
    while N < budget:
        m = min(n, budget - N)
        y = g(rng.standard_normal((m, d)), "mc")
        k += int(np.sum(y > 0))
        N += m
        p = k / N
        cov = math.sqrt((1 - p) / (N * p)) if k else math.inf
        trace.append({"runs": N, "p": p, "cov": cov if math.isfinite(cov) else None})
        if cov <= target_cov:
            break
    p = k / N
    est = Estimate("mc", p, cov, clopper_pearson(k, N), N, events=k, trace=trace)
    if k == 0:
        est.notes.append(f"no event in {N} runs: p_f is below {est.ci[1]:.3g} (95 %), not 0")
    return est


def _chain_gamma(ind: np.ndarray, p: float) -> float:
    """Au & Beck's gamma: 2 sum_k (1 - k/Ns) rho(k) of the indicator along the chains (Nc, Ns)."""
    ns = ind.shape[1]
    var = p * (1 - p)
    if ns < 2 or var <= 0:
        return 0.0
    g = 0.0
    for k in range(1, ns):
        r = float(np.mean(ind[:, : ns - k] * ind[:, k:])) - p * p
        g += 2 * (1 - k / ns) * r / var
    return max(g, 0.0)


def _subset_once(g: Limit, d: int, n: int, p0: float, budget: int, rng: np.random.Generator,
                 tag: str) -> tuple[Estimate, int]:
    """One subset simulation; returns (estimate, runs). An unfinished one has p = None."""
    nc = round(p0 * n)
    ns = n // nc
    U = rng.standard_normal((n, d))
    y = g(U, f"{tag}level 0")
    runs = n
    chains = None          # (nc, ns) indicator layout of the current level's samples
    lam = 0.6
    logp = 0.0
    var = 0.0
    levels: list[dict[str, Any]] = []
    for lev in range(MAX_LEVELS):
        order = np.argsort(-y, kind="stable")
        events = int(np.sum(y > 0))
        if events >= nc:
            p_last = events / n
            ind = (y > 0).astype(float)
            gam = _chain_gamma(ind[chains], p_last) if chains is not None else 0.0
            dv = (1 - p_last) / (p_last * n) * (1 + gam)
            logp += math.log(p_last)
            var += dv
            levels.append({"level": lev, "threshold": 0.0, "p": p_last, "gamma": gam, "runs": runs})
            p = math.exp(logp)
            cov = math.sqrt(var)
            return Estimate("subset", p, cov, _lognormal_ci(p, cov), runs, events=events, levels=levels), runs
        b = float(y[order[nc - 1]])
        p_i = float(np.sum(y >= b)) / n
        ind = (y >= b).astype(float)
        gam = _chain_gamma(ind[chains], p_i) if chains is not None else 0.0
        logp += math.log(p_i)
        var += (1 - p_i) / (p_i * n) * (1 + gam)
        levels.append({"level": lev, "threshold": b, "p": p_i, "gamma": gam, "runs": runs})
        if runs + nc * (ns - 1) > budget:
            est = Estimate("subset", None, math.inf, (0.0, math.exp(logp)), runs, complete=False, levels=levels)
            est.notes.append(f"the budget ended at level {lev + 1} (threshold {b:.4g} of 0): p_f is at most about "
                             f"{math.exp(logp):.3g}; raise the budget")
            return est, runs
        seeds = order[:nc]
        su, sy = U[seeds].copy(), y[seeds].copy()
        # adaptive conditional sampling: every chain steps at once, one batch per step
        sd = np.maximum(np.std(su, axis=0), 1e-3) if nc > 1 else np.ones(d)
        outU = np.empty((nc, ns, d))
        outy = np.empty((nc, ns))
        outU[:, 0], outy[:, 0] = su, sy
        for t in range(1, ns):
            sig = np.minimum(1.0, lam * sd)
            rho = np.sqrt(1 - sig ** 2)
            cand = rho * su + sig * rng.standard_normal((nc, d))
            cy = g(cand, f"{tag}level {lev + 1}")
            runs += nc
            acc = cy >= b
            su = np.where(acc[:, None], cand, su)
            sy = np.where(acc, cy, sy)
            outU[:, t], outy[:, t] = su, sy
            lam = math.exp(math.log(lam) + (float(np.mean(acc)) - ACCEPT) / math.sqrt(t))
        U = outU.reshape(nc * ns, d)
        y = outy.reshape(nc * ns)
        chains = np.arange(nc * ns).reshape(nc, ns)
        n = nc * ns
    est = Estimate("subset", None, math.inf, (0.0, math.exp(logp)), runs, complete=False, levels=levels)
    est.notes.append(f"no progress to the event after {MAX_LEVELS} levels")
    return est, runs


def _pooled(reps: Sequence[Estimate]) -> tuple[float, float]:
    """The mean of independent repetitions and its CoV: from each one's own CoV, or from their
    spread when that is larger (three repetitions or more; each one's CoV is optimistic)."""
    ps = np.array([e.p for e in reps], dtype=float)
    p = float(ps.mean())
    var = float(np.sum((np.array([e.cov for e in reps]) * ps) ** 2)) / len(reps) ** 2
    if len(reps) >= 3:
        var = max(var, float(ps.var(ddof=1)) / len(reps))
    return p, (math.sqrt(var) / p if p > 0 else math.inf)


def subset(g: Limit, d: int, n: int, p0: float, budget: int, target_cov: float, seed: int) -> Estimate:
    """Subset simulation, repeated independently (the mean of the repetitions) until target_cov."""
    rng = np.random.default_rng([seed, 1])
    reps: list[Estimate] = []
    runs = 0
    cost = None
    while True:
        est, r = _subset_once(g, d, n, p0, budget - runs, rng, f"rep {len(reps)} ")
        runs += r
        reps.append(est)
        if not est.complete:
            break
        cost = cost or r
        p, cov = _pooled(reps)
        if cov <= target_cov or runs + cost > budget:
            break
    done = [e for e in reps if e.complete]
    if not done:
        out = reps[0]
        out.runs = runs
        return out
    p, cov = _pooled(done)
    out = Estimate("subset", p, cov, _lognormal_ci(p, cov), runs, events=sum(e.events for e in done),
                   levels=done[0].levels,
                   repetitions=[{"p": e.p, "cov": e.cov, "runs": e.runs, "levels": e.levels} for e in reps])
    if len(done) < len(reps):
        out.notes.append("the last repetition did not finish within the budget and is left out")
    return out


def _form(g: Limit, d: int, budget: int, start: np.ndarray | None = None) \
        -> tuple[np.ndarray, float, int, list[dict[str, Any]], list[str]]:
    """Design point by iHL-RF on G = -y (failure G < 0); each step one batch: the point, its
    forward-difference stencil and the line-search trials. Returns (u*, y(u*), runs, trace, notes)."""
    u = np.zeros(d) if start is None else np.asarray(start, dtype=float).copy()
    runs = 0
    trace: list[dict[str, Any]] = []
    notes: list[str] = []
    ts = np.array([1.0, 0.5, 0.25, 0.125, 0.0625])
    yu = None
    grad = None
    for it in range(FORM_ITER):
        if runs + d + 1 > budget:
            notes.append("FORM stopped by the budget")
            break
        h = FD_STEP
        pts = np.vstack([u, u + h * np.eye(d)])
        yy = g(pts, "form")
        runs += d + 1
        if not np.all(np.isfinite(yy)):
            notes.append(f"FORM step {it}: a failed run in the gradient stencil; the search stops there")
            if yu is None:
                yu = float(yy[0])
            break
        yu = float(yy[0])
        G = -yu
        grad = -(yy[1:] - yy[0]) / h
        gn = float(np.linalg.norm(grad))
        trace.append({"iteration": it, "u": u.tolist(), "y": yu, "beta": float(np.linalg.norm(u)), "runs": runs})
        if gn == 0:
            notes.append("FORM: the metric does not change around the point (zero gradient)")
            break
        new = (grad @ u - G) / gn ** 2 * grad
        step = new - u
        if np.linalg.norm(step) < 1e-3 * max(1.0, float(np.linalg.norm(u))):
            u = new
            break
        # merit ½|u|² + c|G| (c > |u|/|grad|), Armijo on the trial points, all in one batch
        c = 2.0 * max(np.linalg.norm(u) / gn, 1.0 / gn) + 1e-12
        if runs + len(ts) > budget:
            u = new
            notes.append("FORM stopped by the budget")
            break
        trials = u + ts[:, None] * step
        ty = g(trials, "form")
        runs += len(ts)
        m0 = 0.5 * u @ u + c * abs(G)
        slope = u @ step - c * abs(G)
        ok = np.isfinite(ty) & (0.5 * np.sum(trials ** 2, axis=1) + c * np.abs(ty) <= m0 + 0.5 * ts * slope)
        j = int(np.argmax(ok)) if ok.any() else len(ts) - 1
        u = trials[j]
    else:
        notes.append(f"FORM did not converge in {FORM_ITER} iterations")
    return u, (math.nan if yu is None else yu), runs, trace, notes


def form_is(g: Limit, d: int, n: int, budget: int, target_cov: float, seed: int) -> Estimate:
    """FORM's design point, then importance sampling from N(u*, I) in blocks of n."""
    from scipy.stats import norm
    rng = np.random.default_rng([seed, 2])
    # a plain sample first: HL-RF starts from its point nearest the event (not the nominal point,
    # where a metric with its minimum there gives no direction), and it shows whether the points
    # nearest the event lie on one side of the design point
    m0 = max(d + 1, min(n, budget // 4))
    U0 = rng.standard_normal((m0, d))
    y0 = g(U0, "form start")
    fin = np.isfinite(y0)
    start = U0[int(np.argmax(np.where(fin, y0, -np.inf)))] if fin.any() else None
    u_star, y_star, runs, ftrace, notes = _form(g, d, budget - m0, start)
    runs += m0
    beta = float(np.linalg.norm(u_star))
    if beta > 0:
        top = U0[y0 >= np.quantile(y0, 0.9)]
        away = float(np.mean(top @ (u_star / beta) < 0))
        if away > 0.1:
            notes.append(f"{100 * away:.0f} % of the plain sample's points nearest the event lie on the far side "
                         "of the design point: the event region may have several parts, which importance "
                         "sampling around one point misses; use subset")
    N = 0
    s1 = s2 = 0.0
    k = 0
    trace = []
    cov = math.inf
    p = 0.0
    while runs + N < budget:
        m = min(n, budget - runs - N)
        U = u_star + rng.standard_normal((m, d))
        y = g(U, "importance sampling")
        w = np.exp(-U @ u_star + 0.5 * u_star @ u_star)
        v = np.where(y > 0, w, 0.0)
        s1 += float(v.sum())
        s2 += float((v * v).sum())
        k += int(np.sum(y > 0))
        N += m
        p = s1 / N
        var = max(s2 / N - p * p, 0.0) / N
        cov = math.sqrt(var) / p if p > 0 else math.inf
        trace.append({"runs": runs + N, "p": p, "cov": cov if math.isfinite(cov) else None})
        if cov <= target_cov and k >= 10:
            break
    sd = cov * p if math.isfinite(cov) else math.inf
    ci = (max(0.0, p - Z95 * sd), min(1.0, p + Z95 * sd)) if math.isfinite(sd) else (0.0, 1.0)
    est = Estimate("form-is", p, cov, ci, runs + N, events=k, beta=beta, design_u=u_star.tolist(),
                   p_form=float(norm.sf(beta)) if y_star <= 0 or beta > 0 else None, trace=ftrace + trace,
                   notes=notes)
    if k == 0:
        est.notes.append(f"no event among {N} importance samples: the design point missed the event region")
    return est


def estimate(method: str, g: Limit, d: int, n: int, budget: int, target_cov: float, seed: int,
             p0: float = 0.1) -> Estimate:
    """p_f of the event y > 0 of a vectorised limit state ``g(U, stage)`` over d standard normals."""
    if method == "mc":
        return mc(g, d, n, budget, target_cov, seed)
    if method == "subset":
        return subset(g, d, n, p0, budget, target_cov, seed)
    if method == "form-is":
        return form_is(g, d, n, budget, target_cov, seed)
    raise ValueError(f"method = {method!r}: must be one of {METHODS}")


# ----------------------------------------------------------------------------------------------
# the [reliability] table


@dataclass
class Method:
    """A validated ``[reliability]`` table."""

    method: str
    metric: str
    direction: str      # "above" | "below"
    limit: float
    target_cov: float
    budget: int
    p0: float
    n: int
    seed: int

    def identity(self) -> dict[str, Any]:
        return {"format": FORMAT, "method": self.method, "metric": self.metric, "direction": self.direction,
                "limit": self.limit, "target_cov": self.target_cov, "budget": self.budget, "p0": self.p0,
                "n": self.n, "seed": self.seed}

    def y(self, metric: np.ndarray, status: np.ndarray) -> np.ndarray:
        """The limit state: > 0 in the event (+inf for a failed run); log-scaled when the limit
        is positive, so FORM's linearisation sees ratios (the event is the same)."""
        m = np.asarray(metric, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            if self.limit > 0:
                lm = np.log(np.maximum(m, 1e-300)) - math.log(self.limit)
                y = lm if self.direction == "above" else -lm
            else:
                y = m - self.limit if self.direction == "above" else self.limit - m
        failed = (np.asarray(status) != 0) | ~np.isfinite(m)
        return np.where(failed, np.inf, y)

    def metric_at(self, y: float) -> float:
        """The metric value at limit-state value y (a level's threshold in metric units)."""
        s = 1.0 if self.direction == "above" else -1.0
        if self.limit > 0:
            return self.limit * math.exp(s * y)
        return self.limit + s * y


def _pos(source: str, key: str, v: Any, what: str = "> 0") -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not v > 0:
        raise ScenarioError(source, key, v, f"must be a number {what}")
    return float(v)


def _posint(source: str, key: str, v: Any, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ScenarioError(source, key, v, f"must be an integer >= {lo}")
    return int(v)


def parse(raw: Any, spec: Any) -> Method:
    source = spec.source
    if not isinstance(raw, Mapping):
        raise ScenarioError(source, "reliability", raw, 'must be a table { event = { metric = "...", above = ... }, '
                            'method = "subset", ... }')
    for k in raw:
        if k not in REL_KEYS:
            raise ScenarioError(source, f"reliability.{k}", raw[k], "unknown key; allowed: " + ", ".join(REL_KEYS))
    if not spec.vary:
        raise ScenarioError(source, "vary", {}, "[reliability] needs at least one key in [vary]")
    names = [m for m in spec.metric_names if m not in ("status", "t_stop")]
    ev = raw.get("event")
    if not isinstance(ev, Mapping) or "metric" not in ev or len(set(ev) & {"above", "below"}) != 1 \
            or set(ev) - {"metric", "above", "below"}:
        raise ScenarioError(source, "reliability.event", ev, 'must be { metric = "max_abs_e", above = 2e-4 } '
                            "(or below = ...)")
    metric = ev["metric"]
    if metric not in names:
        raise ScenarioError(source, "reliability.event.metric", metric, "no such metric" + (did_you_mean(str(metric), names) or ";")
                            + " metrics: " + ", ".join(names))
    direction = "above" if "above" in ev else "below"
    lim = ev[direction]
    if isinstance(lim, bool) or not isinstance(lim, (int, float)) or not math.isfinite(lim):
        raise ScenarioError(source, f"reliability.event.{direction}", lim, "must be a finite number")
    method = raw.get("method", "subset")
    if method not in METHODS:
        raise ScenarioError(source, "reliability.method", method, "must be one of " + ", ".join(f'"{m}"' for m in METHODS))
    target = _pos(source, "reliability.target_cov", raw.get("target_cov", 0.1))
    n = _posint(source, "reliability.n", raw.get("n", spec.n), 2)
    p0 = raw.get("p0", 0.1)
    if isinstance(p0, bool) or not isinstance(p0, (int, float)) or not 0 < p0 <= 0.5:
        raise ScenarioError(source, "reliability.p0", p0, "must be a number in (0, 0.5]")
    if method == "subset":
        nc = p0 * n
        if abs(nc - round(nc)) > 1e-9 or round(nc) < 1 or n % round(nc):
            raise ScenarioError(source, "reliability.n" if "n" in raw else "n", n, f"subset simulation needs n·p0 "
                                f"chains (p0 = {p0:g}) that divide n, e.g. n = {max(10, 10 * round(n / 10))}")
    budget = _posint(source, "reliability.budget", raw.get("budget", 50000), n)
    seed = _posint(source, "reliability.seed", raw.get("seed", spec.seed), 0)
    return Method(method, metric, direction, float(lim), target, budget, float(p0), n, seed)


def attach(spec: Any, raw: Any) -> None:
    """Study hook: validates ``[reliability]``; its runs replace the study's sampler."""
    spec.reliability = parse(raw, spec)
    spec.sampler = f"{spec.reliability.method} (reliability)"
    spec._hash = ""


def to_values(vary: Sequence[Any], U: np.ndarray) -> np.ndarray:
    """Standard normal points (n, d) to key values by each marginal's inverse CDF."""
    from scipy.stats import norm

    from .sampling import OPEN_EPS
    cols = []
    for j, dist in enumerate(vary):
        u = U[:, j]
        p = dist.params
        if dist.dist == "normal" and "low" not in p and "high" not in p:
            cols.append(p["mean"] + p["std"] * u)
        elif dist.dist == "lognormal" and "low" not in p and "high" not in p:
            cols.append(np.exp(p["mu"] + p["sigma"] * u))
        else:
            cols.append(dist.ppf(np.clip(norm.cdf(u), OPEN_EPS, 1 - OPEN_EPS)))
    return np.column_stack(cols).astype(np.float64)


# ----------------------------------------------------------------------------------------------
# the study's limit state: batches through the chunk machinery, cached on disk


class StudyLimit:
    """g(U, stage) for one controller: runs U as chunks (here or on Dask), each chunk written to
    DIR/chunks under a hash of its points, so a resumed estimate replays finished chunks."""

    def __init__(self, spec: Any, meth: Method, c: int, chunks_dir: Path, ex: Any, chunk: int, bar: Any):
        self.spec, self.meth, self.c = spec, meth, c
        self.dir, self.ex, self.chunk, self.bar = chunks_dir, ex, chunk, bar
        self.text = spec.run_texts(False)[c]
        self.calls = 0
        self.runs = 0
        self.ran_now = 0
        self.rows: list[dict[str, Any]] = []
        self.metric_i = spec.metric_names.index(meth.metric)
        self.status_i = spec.metric_names.index("status")

    def __call__(self, U: np.ndarray, stage: str) -> np.ndarray:
        from .chunks import _sigint_deferred, _write_npz
        from .sampling import noise_seeds
        spec = self.spec
        U = np.ascontiguousarray(U, dtype=np.float64)
        m = len(U)
        values = to_values(spec.vary, U)
        first = self.runs
        seeds = noise_seeds(self.meth.seed, np.arange(first, first + m))
        metrics = np.empty((m, len(spec.metric_names)))
        reasons = np.full(m, "", dtype=object)
        jobs, where = [], []
        for a in range(0, m, self.chunk):
            b = min(m, a + self.chunk)
            path = self.dir / f"c{self.c}-{self.calls:06d}-{a:07d}-{b:07d}.npz"
            digest = hashlib.sha256(U[a:b].tobytes() + f"{first + a}".encode()).hexdigest()
            hit = False
            if path.is_file():
                try:
                    with np.load(path, allow_pickle=False) as z:
                        if str(z["hash"]) == digest:
                            metrics[a:b] = z["metrics"]
                            reasons[a:b] = z["reasons"].astype(object)
                            hit = True
                except (OSError, ValueError, KeyError):
                    hit = False
            if hit:
                if self.bar is not None:
                    self.bar.commit(b - a)
                continue
            jobs.append(([self.text], spec.keys, values[a:b], seeds[a:b], first + a, False, ()))
            where.append((a, b, path, digest))
        if jobs:
            import contextlib
            by_first = {first + a: (a, b, path, digest) for a, b, path, digest in where}
            with contextlib.closing(self.ex.results(jobs, self.bar.set if self.bar is not None else None)) as res:
                for r in res:
                    a, b, path, digest = by_first[int(r["first"])]
                    metrics[a:b] = r["metrics"][0]
                    reasons[a:b] = r["reasons"][0]
                    with _sigint_deferred():
                        _write_npz(path, {"hash": np.str_(digest), "metrics": r["metrics"][0],
                                          "reasons": np.asarray(r["reasons"][0], dtype=str)})
                    self.ran_now += b - a
                    if self.bar is not None:
                        self.bar.commit(b - a)
        self.calls += 1
        self.runs += m
        y = self.meth.y(metrics[:, self.metric_i], metrics[:, self.status_i])
        self.rows.append({"first": first, "stage": stage, "values": values, "metrics": metrics, "reasons": reasons,
                          "event": y > 0})
        return y

    def frame(self) -> Any:
        """Every run of this controller: run, stage, keys, metrics, reason, event."""
        import pandas as pd
        spec = self.spec
        parts = []
        for r in self.rows:
            m = len(r["values"])
            cols: dict[str, Any] = {"sample": np.arange(r["first"], r["first"] + m, dtype=np.int64),
                                    "controller": [spec.controllers[self.c]] * m, "stage": [r["stage"]] * m}
            for j, k in enumerate(spec.keys):
                cols[k] = r["values"][:, j]
            for i, name in enumerate(spec.metric_names):
                cols[name] = r["metrics"][:, i].astype(np.int64) if name == "status" else r["metrics"][:, i]
            cols["reason"] = [str(x) for x in r["reasons"]]
            cols["event"] = r["event"]
            parts.append(pd.DataFrame(cols))
        return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


def run(spec: Any, paths: Any, ex: Any, progress: bool, chunk: int, complete: bool, t0: float) -> Any:
    """Runs (or, complete, re-reads) the estimate of every controller; writes reliability.json,
    reliability.md, reliability.png and metrics.parquet (every run). Returns a Study."""
    from .chunks import write_metrics
    from .resume import _manifest, _write_manifest
    from .runner import Study, _Bar
    meth: Method = spec.reliability
    out = Path(paths.dir)
    jpath = out / "reliability.json"
    import pandas as pd
    if complete and jpath.is_file():
        data = json.loads(jpath.read_text())
        df = pd.read_parquet(paths.metrics)
        ran = 0
    else:
        chunks = out / "chunks"
        chunks.mkdir(parents=True, exist_ok=True)
        bar = _Bar(progress, meth.budget * len(spec.controllers), 0, "reliability")
        per: dict[str, Any] = {}
        frames = []
        ran = 0
        try:
            for c, name in enumerate(spec.controllers):
                g = StudyLimit(spec, meth, c, chunks, ex, chunk, bar)
                est = estimate(meth.method, g, len(spec.vary), meth.n, meth.budget, meth.target_cov, meth.seed,
                               meth.p0)
                per[name] = _entry(spec, meth, est, g)
                frames.append(g.frame())
                ran += g.ran_now
        finally:
            bar.close()
        df = pd.concat(frames, ignore_index=True)
        atomic_write(paths.metrics, lambda tmp: write_metrics(tmp, df))
        data = {"format": FORMAT, "study": spec.source, "name": spec.name, "scenario": spec.scenario_label,
                "event": {"metric": meth.metric, meth.direction: meth.limit}, "method": meth.method,
                "target_cov": meth.target_cov, "budget": meth.budget, "p0": meth.p0 if meth.method == "subset" else None,
                "n": meth.n, "seed": meth.seed, "keys": {d.key: d.describe() for d in spec.vary},
                "controllers": per, "hash": spec.hash(), "elapsed": time.perf_counter() - t0}
        text = json.dumps(_strict(data), indent=1, allow_nan=False)
        atomic_write(jpath, lambda tmp: Path(tmp).write_text(text))
        _write_manifest(paths.manifest, {**_manifest(spec, spec.hash(), chunk, complete=True), "runs": len(df)})
        import shutil
        shutil.rmtree(chunks, ignore_errors=True)
    md = report(data)
    atomic_write(out / "reliability.md", lambda tmp: Path(tmp).write_text(md))
    if spec.plots:
        paths.plots.append(plot(data, out / "reliability.png"))
    st = Study(spec, df, md, paths, ran, time.perf_counter() - t0)
    st.reliability = data  # type: ignore[attr-defined]
    return st


def _entry(spec: Any, meth: Method, est: Estimate, g: StudyLimit) -> dict[str, Any]:
    from scipy.stats import norm
    e = est.to_json()
    rows = g.rows
    status = np.concatenate([r["metrics"][:, g.status_i] for r in rows]) if rows else np.zeros(0)
    metric = np.concatenate([r["metrics"][:, g.metric_i] for r in rows]) if rows else np.zeros(0)
    failed = (status != 0) | ~np.isfinite(metric)
    e["failed_runs"] = int(failed.sum())
    e["failed_by_status"] = {str(int(k)): int((status == k).sum()) for k in np.unique(status) if k != 0}
    e["beta_generalised"] = float(-norm.ppf(est.p)) if est.p is not None and 0 < est.p < 1 else None
    for lv in e["levels"]:
        lv["metric_threshold"] = meth.metric_at(lv["threshold"]) if math.isfinite(lv["threshold"]) else None
    for rep in e["repetitions"]:
        for lv in rep["levels"]:
            lv["metric_threshold"] = meth.metric_at(lv["threshold"]) if math.isfinite(lv["threshold"]) else None
    if est.design_u is not None:
        x = to_values(spec.vary, np.array([est.design_u]))[0]
        e["design_point"] = {k: float(v) for k, v in zip(spec.keys, x)}
        e["importance"] = ({k: float(u) ** 2 / est.beta ** 2 for k, u in zip(spec.keys, est.design_u)}
                           if est.beta else None)
    if e["failed_runs"]:
        e["notes"].append(f"{e['failed_runs']} runs failed (status != 0 or a non-finite metric): counted as events")
    return e


def _strict(x: Any) -> Any:
    from .worst_case import _strict as strict
    return strict(x)


def _g(x: Any) -> str:
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.3g}"


def report(data: Mapping[str, Any]) -> str:
    """The text of reliability.md."""
    ev = data["event"]
    (dirn, lim), = [(k, v) for k, v in ev.items() if k != "metric"]
    L = [f"# Rare failures: {data['name']}", "",
         f"- study: `{data['study']}`; scenario `{data['scenario']}`",
         f"- event: `{ev['metric']}` {'>' if dirn == 'above' else '<'} {lim:g}; a failed run counts as an event",
         f"- method: {data['method']}" + (f" (p0 = {data['p0']:g}, {data['n']} samples per level)"
                                          if data["method"] == "subset" else f" ({data['n']} samples per block)")
         + f"; target CoV {data['target_cov']:g}, budget {data['budget']} runs per controller",
         "- the [vary] keys, independent, mapped from standard normal space by their inverse CDFs:"]
    L += [f"  - `{k}`: {v}" for k, v in data["keys"].items()]
    L += ["", "| controller | p_f | CoV | 95 % interval | runs | events | failed runs | beta |",
          "|---|---:|---:|---|---:|---:|---:|---:|"]
    for c, e in data["controllers"].items():
        beta = e["beta"] if e["beta"] is not None else e["beta_generalised"]
        p = "not reached" if e["p_f"] is None else _g(e["p_f"])
        L.append(f"| {c} | {p} | {_g(e['cov'])} | {_g(e['ci95'][0])} … {_g(e['ci95'][1])} | {e['runs']} | "
                 f"{e['events']} | {e['failed_runs']} | {_g(beta)} |")
    for c, e in data["controllers"].items():
        L += ["", f"## {c}", ""]
        for note in e["notes"]:
            L.append(f"- **{note}**")
        if e.get("design_point"):
            L.append(f"- FORM design point (beta = {_g(e['beta'])}, Phi(-beta) = {_g(e['p_form'])}): "
                     + ", ".join(f"`{k}` = {v:.6g}" for k, v in e["design_point"].items()))
        if e["levels"]:
            L += ["", "| level | threshold of the metric | conditional p | gamma | runs so far |",
                  "|---:|---:|---:|---:|---:|"]
            for lv in e["levels"]:
                L.append(f"| {lv['level']} | {_g(lv['metric_threshold'])} | {_g(lv['p'])} | {_g(lv['gamma'])} | "
                         f"{lv['runs']} |")
            if len(e["repetitions"]) > 1:
                L.append("")
                L.append(f"{len(e['repetitions'])} independent repetitions averaged: "
                         + ", ".join(_g(r["p"]) for r in e["repetitions"]) + " (the table shows the first).")
    return "\n".join(L) + "\n"


def plot(data: Mapping[str, Any], path: Path) -> Path:
    """Subset: the exceedance probability against the levels' thresholds (log-log), with the
    event's limit. FORM-IS: the design point's coordinates in u-space. MC: the estimate against
    runs with its interval."""
    from ..plots.study import _colors, _figure, _save
    names = list(data["controllers"])
    col = _colors(names)
    ev = data["event"]
    (dirn, lim), = [(k, v) for k, v in ev.items() if k != "metric"]
    method = data["method"]
    fig = _figure(6.8, 4.2 if method != "form-is" else 2.0 + 0.5 * len(data["keys"]) * len(names))
    if method == "form-is":
        axes = np.atleast_1d(fig.subplots(len(names), 1, squeeze=False)[:, 0])
        keys = list(data["keys"])
        for ax, c in zip(axes, names):
            e = data["controllers"][c]
            u = e["design_point_u"] or [0.0] * len(keys)
            ax.barh(np.arange(len(keys)), u, color=col[c])
            ax.set_yticks(np.arange(len(keys)))
            ax.set_yticklabels(keys, fontsize=8)
            ax.axvline(0, color="k", lw=0.6)
            ax.set_xlabel("design point u* (standard normal coordinates)")
            ax.set_title(f"{c}: beta = {_g(e['beta'])}, p_f = {_g(e['p_f'])} (IS), Phi(-beta) = {_g(e['p_form'])}",
                         fontsize=9)
            ax.grid(alpha=0.3, axis="x")
        return _save(fig, path)
    ax = fig.subplots()
    if method == "subset":
        for c in names:
            e = data["controllers"][c]
            reps = e["repetitions"] or [{"levels": e["levels"]}]
            for i, rep in enumerate(reps):
                xs, ps, acc = [], [], 1.0
                for lv in rep["levels"]:
                    acc *= lv["p"]
                    if lv["metric_threshold"] is not None:
                        xs.append(lv["metric_threshold"])
                        ps.append(acc)
                ax.plot(xs, ps, "o-", color=col[c], ms=4, alpha=1.0 if i == 0 else 0.3,
                        label=f"{c}: p_f = {_g(e['p_f'])}" if i == 0 else None)
        ax.axvline(lim, color="C3", ls="--", lw=1, label=f"event: {ev['metric']} {'>' if dirn == 'above' else '<'} "
                   f"{lim:g}")
        ax.set_xlabel(f"threshold of {ev['metric']} (each subset level)")
        ax.set_ylabel(f"P({ev['metric']} {'>' if dirn == 'above' else '<'} threshold)")
        if lim > 0:
            ax.set_xscale("log")
    else:
        for c in names:
            e = data["controllers"][c]
            tr = [t for t in e["trace"] if "p" in t]
            ax.plot([t["runs"] for t in tr], [t["p"] for t in tr], "o-", color=col[c], ms=3,
                    label=f"{c}: p_f = {_g(e['p_f'])}")
            ax.axhspan(e["ci95"][0], e["ci95"][1], color=col[c], alpha=0.15)
        ax.set_xlabel("runs")
        ax.set_ylabel("estimate of p_f (band: the final 95 % interval)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(f"rare failures: {method}", fontsize=10)
    return _save(fig, path)


# ----------------------------------------------------------------------------------------------
# Python API


def reliability(study: Any, out: Any = None, *, client: Any = None, progress: bool = True,
                threads: int | None = None, resume: bool = False, chunk_size: int | None = None,
                **table: Any) -> dict[str, Any]:
    """Runs a study with ``[reliability]`` (keyword arguments set its keys) and returns the
    contents of reliability.json."""
    from .. import study as study_mod
    from .sensitivity import _raw
    if table or not isinstance(study, study_mod.StudySpec):
        raw, source = _raw(study)
        raw["reliability"] = {**raw.get("reliability", {}), **table}
        spec = study_mod.load_study(raw, source=source)
        if not isinstance(study, Mapping):
            spec.name = Path(str(study)).stem
    else:
        spec = study
    if spec.reliability is None:
        raise ScenarioError(spec.source, "reliability", "", "the study has no [reliability] table (event, method, "
                            "target_cov, budget)")
    if out is None:
        from .runner import run_in_memory
        st = run_in_memory(spec, client=client, progress=progress, threads=threads, chunk_size=chunk_size)
    else:
        st = study_mod.run_study(spec, out=out, client=client, progress=progress, threads=threads, resume=resume,
                                 chunk_size=chunk_size)
    return dict(st.reliability)  # type: ignore[attr-defined]


def print_summary(st: Any, resumed: bool = False) -> int:
    """``ehpy montecarlo``'s lines for a study with [reliability]; the exit code (3 when an
    estimate did not finish, saw no event, or runs failed)."""
    import sys
    d = st.reliability
    if resumed and not st.runs_this_call:
        print(f"{st.spec.name}: already complete in {st.out.dir}; nothing to run (report and plot redrawn)")
    ev = d["event"]
    (dirn, lim), = [(k, v) for k, v in ev.items() if k != "metric"]
    print(f"{st.spec.name}: P({ev['metric']} {'>' if dirn == 'above' else '<'} {lim:g}) by {d['method']}, "
          f"{st.runs_this_call} runs now, in {st.elapsed:.1f} s")
    bad = []
    for c, e in d["controllers"].items():
        if e["p_f"] is None:
            print(f"{c}: not reached in {e['runs']} runs (p_f at most about {_g(e['ci95'][1])})")
            bad.append(f"{c}: the estimate did not reach the event within the budget")
        else:
            beta = f", beta {e['beta']:.3g} (FORM Phi(-beta) = {_g(e['p_form'])})" if e["beta"] is not None else ""
            print(f"{c}: p_f = {_g(e['p_f'])}, CoV {_g(e['cov'])}, 95 % [{_g(e['ci95'][0])}, {_g(e['ci95'][1])}], "
                  f"{e['runs']} runs, {e['events']} events, {e['failed_runs']} failed runs{beta}")
            if e["events"] == 0:
                bad.append(f"{c}: no event seen, p_f is only bounded")
            elif e["failed_runs"]:
                bad.append(f"{c}: {e['failed_runs']} runs failed (counted as events)")
        for note in e["notes"]:
            print(f"ehpy: warning: {c}: {note}", file=sys.stderr)
    print(f"reliability: {st.out.dir / 'reliability.json'}")
    print(f"report:   {st.out.dir / 'reliability.md'}")
    for p in st.out.plots:
        print(f"plot:     {p}")
    if bad:
        print("ehpy: " + "; ".join(bad), file=sys.stderr)
        return 3
    return 0
