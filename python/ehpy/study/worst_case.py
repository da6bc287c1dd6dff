"""The worst plant in a study's uncertainty set (``ehpy worst-case STUDY.toml``, ``[worst_case]``; CMA-ES).

A study file gains one table::

    [worst_case]
    metric = "max_abs_e"    # any metric of the study's model; maximised
    minimise = false        # true: search the smallest value instead (a margin metric)
    budget = 600            # runs of the search per controller (vertices included)
    tail = 0.001            # an unbounded side of a distribution is searched up to this quantile
    popsize = 16            # optional: the first CMA-ES population; default max(16, 4 + 3 ln D)
    sigma0 = 0.3            # optional: the first step, as a fraction of the quantile cube
    seed = 1                # optional: the search's and the plain sample's seed; default the study's

The search runs on the unit cube of quantiles: coordinate j of a point is mapped linearly to the
quantile range [a_j, b_j] of key j (a = 0 and b = 1 for a bounded side, ``tail`` and
``1 - tail`` for an unbounded one: a normal, a lognormal towards 0 or infinity, unless truncated)
and then by the key's inverse CDF, so a point is a plant the study's distributions can draw.
Every vertex of that box runs first, as one batch, when 2^D <= budget / 4; then CMA-ES (the
``cma`` package) with restarts, each with twice the population of the last (IPOP), from a random
point, until the budget is spent. Each population runs as one batch.

Noise: every run has the same noise seed (the study's seed for sample 0) and run i of the search
draws the stream of index i (``index`` in worst_case.json), so a run reproduces exactly with
``simulate_batch`` at its point, that noise seed and ``first_index = index``. With sensor noise
the worst value found is over the plant and one noise draw per run.

A failed run (status != 0, a non-finite metric, or a point whose own dt is beyond the method's
stability limit, by the step-size guidance) ranks above every finite value: the worst case is
then that failure. Failures are listed apart (``failures``, each with its point, index, status
and reason), never dropped.

The plain sample: as many runs as the search made, drawn at random from the study's
distributions themselves (stream indices after the search's). ``mc_max`` is its largest value;
the reported worst is the larger of the two (``source`` says which), so the search never
reports less than the sample it is compared with.

Output in DIR (default ``ehpy-results/worst-case-NAME``): ``worst_case.json`` (strict JSON: a
value that is not finite is written as null), ``worst-CONTROLLER.png`` (the worst run) and
``convergence.png`` (the worst so far against runs, with the plain sample's maximum).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ScenarioError
from ..result import atomic_write
from ..schema import did_you_mean

WC_KEYS = ("metric", "minimise", "budget", "tail", "popsize", "sigma0", "seed")
FORMAT = "ehpy-worst-case/1"
# the default first population: a batch this large runs on every core in SIMD lanes, a smaller
# one serially on one thread at nearly the same cost (CMA-ES's own default 4 + 3 ln D is 8 at D = 4)
MIN_POP = 16
BIG = 1e30  # a failure's CMA-ES score (CMA-ES ranks only; tolfun checks are off)


@dataclass
class WorstSpec:
    study: Any
    metric: str
    minimise: bool
    budget: int
    tail: float
    popsize: int
    sigma0: float
    seed: int
    lo: np.ndarray    # quantile box per key
    hi: np.ndarray

    @property
    def d(self) -> int:
        return len(self.study.vary)

    def values(self, z: np.ndarray) -> np.ndarray:
        """(P, D) points of the unit cube to (P, D) key values."""
        z = np.clip(np.atleast_2d(z), 0.0, 1.0)
        q = self.lo + z * (self.hi - self.lo)
        return np.column_stack([d.ppf(q[:, j]) for j, d in enumerate(self.study.vary)]).astype(np.float64)

    def noise_seed(self) -> float:
        from .sampling import noise_seeds
        return float(noise_seeds(self.study.seed, np.arange(1))[0])

    def identity(self) -> dict[str, Any]:
        return {"format": FORMAT, "study": self.study.hash(), "metric": self.metric, "minimise": self.minimise,
                "budget": self.budget, "tail": self.tail, "popsize": self.popsize, "sigma0": self.sigma0,
                "seed": self.seed}


def _bounded(dist: Any) -> tuple[bool, bool]:
    """Whether each side of a distribution has a finite end its inverse CDF reaches."""
    if dist.dist in ("uniform", "loguniform", "choice"):
        return True, True
    p = dist.params
    lo = "low" in p and (dist.dist == "normal" or p["low"] > 0)
    return lo, "high" in p


def parse(spec: Any) -> WorstSpec:
    """Validates a study's ``[worst_case]`` table (a missing table means every default)."""
    source = spec.source
    raw = getattr(spec, "worst_case", None)
    raw = {} if raw is None else raw
    if not isinstance(raw, Mapping):
        raise ScenarioError(source, "worst_case", raw, "must be a table { metric = ..., budget = ..., tail = ... }")
    for k in raw:
        if k not in WC_KEYS:
            raise ScenarioError(source, f"worst_case.{k}", raw[k], "unknown key; allowed: " + ", ".join(WC_KEYS))
    if not spec.vary:
        raise ScenarioError(source, "vary", {}, "the worst case needs at least one key in [vary]")
    if getattr(spec, "from_fit", None) is not None:
        # the search's box is a product of marginal quantile ranges; correlated keys have none
        raise ScenarioError(source, "vary.from_fit", spec.from_fit.file,
                            "the worst case searches independent keys; give the fitted keys as [vary] ranges "
                            "(e.g. estimate ± 3 standard errors) instead")
    names = [m for m in spec.metric_names if m not in ("status", "t_stop")]
    default = "max_abs_e" if "max_abs_e" in names else names[0]
    if default not in ("max_abs_e",) and not spec.circuit:
        # a network's first metric is a node's pressure (often a tank's, a constant): its headline instead
        default = next((m for m in spec.model.headline_metrics(spec.scenario.resolved) if m in names), default)
    metric = raw.get("metric", default)
    if metric not in names:
        raise ScenarioError(source, "worst_case.metric", metric, "no such metric" + (did_you_mean(str(metric), names) or ";")
                            + " metrics: " + ", ".join(names))
    minimise = raw.get("minimise", False)
    if not isinstance(minimise, bool):
        raise ScenarioError(source, "worst_case.minimise", minimise, "must be true or false")
    d = len(spec.vary)
    popsize = _int(source, "worst_case.popsize", raw.get("popsize", max(MIN_POP, 4 + int(3 * math.log(max(d, 2))))), 2)
    budget = _int(source, "worst_case.budget", raw.get("budget", 1000), 2 * popsize,
                  f" (two populations of {popsize})")
    tail = raw.get("tail", 1e-3)
    if isinstance(tail, bool) or not isinstance(tail, (int, float)) or not 0 < tail < 0.5:
        raise ScenarioError(source, "worst_case.tail", tail, "must be a number in (0, 0.5)")
    sigma0 = raw.get("sigma0", 0.3)
    if isinstance(sigma0, bool) or not isinstance(sigma0, (int, float)) or not 0 < sigma0 <= 1:
        raise ScenarioError(source, "worst_case.sigma0", sigma0, "must be in (0, 1] (a fraction of the cube)")
    seed = _int(source, "worst_case.seed", raw.get("seed", spec.seed), 0)
    lo = np.zeros(d)
    hi = np.ones(d)
    for j, dist in enumerate(spec.vary):
        a, b = _bounded(dist)
        lo[j] = 0.0 if a else float(tail)
        hi[j] = 1.0 if b else 1.0 - float(tail)
    return WorstSpec(study=spec, metric=metric, minimise=minimise, budget=budget, tail=float(tail), popsize=popsize,
                     sigma0=float(sigma0), seed=seed, lo=lo, hi=hi)


def _int(source: str, key: str, v: Any, lo: int, why: str = "") -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ScenarioError(source, key, v, f"must be an integer >= {lo}{why}")
    return int(v)


# ----------------------------------------------------------------------------------------------
# evaluation


def past_step_limit(sc: Any, keys: Sequence[str], values: np.ndarray) -> np.ndarray:
    """Per row: whether the scenario at those key values is beyond its method's stability limit
    (the step-size guidance); False where the guidance cannot say (a key it does not read)."""
    from ..guidance import check
    out = np.zeros(len(values), dtype=bool)
    for i, row in enumerate(values):
        try:
            out[i] = check(sc.replace(**{k: float(v) for k, v in zip(keys, row)})).unstable
        except (ScenarioError, KeyError, ValueError, TypeError):
            out[i] = False
    return out


class Evaluator:
    """Runs points of one controller as batches, each run with the next stream index; keeps
    every run (values, metric, status, reason, source)."""

    def __init__(self, ws: WorstSpec, controller: str, threads: int | None):
        self.ws, self.controller, self.threads = ws, controller, threads
        st = ws.study
        self.text = st.run_texts(False)[st.controllers.index(controller)]
        self.scenario = st.scenarios[controller]
        self.seed = ws.noise_seed()
        self.values: list[np.ndarray] = []
        self.y: list[np.ndarray] = []
        self.status: list[np.ndarray] = []
        self.reason: list[str] = []
        self.source: list[str] = []
        self.runs = 0

    def __call__(self, values: np.ndarray, source: str) -> np.ndarray:
        """The metric of each row, and its failure flags folded in: returns the score (larger is
        worse; +inf for a failed run)."""
        from .chunks import run_chunk
        st = self.ws.study
        m = len(values)
        seeds = np.full(m, self.seed)
        res = run_chunk([self.text], st.keys, values, seeds, self.runs, False, (), self.threads)
        names = st.metric_names
        y = res["metrics"][0, :, names.index(self.ws.metric)].astype(float)
        status = res["metrics"][0, :, names.index("status")].astype(np.int64)
        reasons = [str(r) for r in res["reasons"][0]]
        past = past_step_limit(self.scenario, st.keys, values)
        for i in range(m):
            if status[i] != 0 and not reasons[i]:
                reasons[i] = _status_text(st, int(status[i]))
            elif status[i] == 0 and not np.isfinite(y[i]):
                reasons[i] = f"{self.ws.metric} is not finite"
            elif past[i]:
                reasons[i] = "beyond the method's stability limit at this point (step-size guidance)"
        failed = (status != 0) | ~np.isfinite(y) | past
        score = np.where(failed, np.inf, -y if self.ws.minimise else y)
        self.values.append(np.asarray(values, dtype=float))
        self.y.append(y)
        self.status.append(status)
        self.reason.extend(r if f else "" for r, f in zip(reasons, failed))
        self.source.extend([source] * m)
        self.runs += m
        return score

    def table(self) -> dict[str, np.ndarray]:
        d = self.ws.d
        return {"values": np.concatenate(self.values) if self.values else np.zeros((0, d)),
                "y": np.concatenate(self.y) if self.y else np.zeros(0),
                "status": np.concatenate(self.status) if self.status else np.zeros(0, dtype=np.int64),
                "reason": np.array(self.reason, dtype=object), "source": np.array(self.source, dtype=object)}


def _status_text(spec: Any, status: int) -> str:
    return f"status {status} ({spec.model.statuses.text(status)})"


# ----------------------------------------------------------------------------------------------
# the search


def vertices(d: int) -> np.ndarray:
    """Every vertex of the unit cube, (2^d, d)."""
    return np.array([[(i >> j) & 1 for j in range(d)] for i in range(2 ** d)], dtype=float)


def search(ws: WorstSpec, evaluate: Any, progress: Any = None) -> dict[str, Any]:
    """Vertices (when 2^D <= budget / 4), then IPOP-CMA-ES over the quantile cube until the
    budget; ``evaluate(values, source)`` returns scores (larger is worse, +inf a failure).

    Returns the history (one entry per batch) and the restarts made."""
    import cma
    d = ws.d
    dim = max(2, d)  # CMA-ES needs two dimensions: one key gets an idle second one
    runs, best = 0, -math.inf
    history: list[dict[str, Any]] = []

    def record(scores: np.ndarray, source: str, restart: int, sigma: float | None) -> None:
        nonlocal runs, best
        runs += len(scores)
        best = max(best, float(np.max(scores)))
        history.append({"runs": runs, "source": source, "restart": restart, "sigma": sigma,
                        "batch_best": _num(float(np.max(scores)), ws), "best": _num(best, ws),
                        "failed": int(np.sum(np.isinf(scores)))})
        if progress is not None:
            progress(len(scores))

    if 2 ** d <= ws.budget / 4:
        record(evaluate(ws.values(vertices(d)), "vertex"), "vertex", -1, None)
    rng = np.random.default_rng(ws.seed)
    restart, popsize = 0, ws.popsize
    while ws.budget - runs >= popsize:
        x0 = [0.5] * dim if restart == 0 else list(rng.uniform(0.0, 1.0, dim))
        opts = {"bounds": [[0.0] * dim, [1.0] * dim], "popsize": popsize, "seed": ws.seed + 1 + restart,
                "verbose": -9, "tolfun": 0.0, "tolfunhist": 0.0, "tolflatfitness": 10 ** 9, "tolx": 1e-6,
                "maxfevals": ws.budget - runs}
        es = cma.CMAEvolutionStrategy(x0, ws.sigma0, opts)
        while not es.stop() and ws.budget - runs >= popsize:
            Z = np.clip(np.asarray(es.ask()), 0.0, 1.0)
            s = evaluate(ws.values(Z[:, :d]), "search")
            es.tell(list(Z), [(-BIG if np.isinf(v) else -float(v)) for v in s])
            record(s, "search", restart, float(es.sigma))
        restart += 1
        popsize *= 2
    return {"history": history, "restarts": restart}


def _num(score: float, ws: WorstSpec) -> float | None:
    """A score back in metric units (None for a failure)."""
    if not math.isfinite(score):
        return None
    return -score if ws.minimise else score


def _point(ws: WorstSpec, row: np.ndarray) -> dict[str, float]:
    return {k: float(v) for k, v in zip(ws.study.keys, row)}


def worst_of(ws: WorstSpec, tab: Mapping[str, np.ndarray], sel: np.ndarray) -> dict[str, Any] | None:
    """The worst run among the rows ``sel``: a failure if any (the first found), else the
    largest metric (the smallest with ``minimise``)."""
    idx = np.flatnonzero(sel)
    if not len(idx):
        return None
    failed = tab["reason"][idx] != ""
    if failed.any():
        i = int(idx[np.flatnonzero(failed)[0]])
    else:
        ys = tab["y"][idx]
        i = int(idx[np.argmin(ys) if ws.minimise else np.argmax(ys)])
    y = float(tab["y"][i])
    return {"worst": _point(ws, tab["values"][i]), "value": y if math.isfinite(y) else None,
            "failed": bool(tab["reason"][i] != ""), "status": int(tab["status"][i]), "index": i,
            "source": str(tab["source"][i])}


def _finite_worst(ws: WorstSpec, tab: Mapping[str, np.ndarray], sel: np.ndarray) -> dict[str, Any] | None:
    ok = sel & (tab["reason"] == "")
    return worst_of(ws, tab, ok)


def _better(ws: WorstSpec, a: dict[str, Any] | None, b: dict[str, Any] | None) -> dict[str, Any] | None:
    """The worse of two worst runs (a failure first, then the larger metric)."""
    if a is None or b is None:
        return a or b
    if a["failed"] or b["failed"]:
        return a if a["failed"] else b
    if ws.minimise:
        return a if a["value"] <= b["value"] else b
    return a if a["value"] >= b["value"] else b


def run_controller(ws: WorstSpec, controller: str, threads: int | None = None, progress: Any = None) -> dict[str, Any]:
    """The search and the plain sample for one controller: its entry of worst_case.json."""
    from .sampling import sample_unit
    ev = Evaluator(ws, controller, threads)
    out = search(ws, ev, progress)
    n_search = ev.runs
    # the plain sample: as many runs, drawn from the distributions themselves
    u = sample_unit("random", n_search, ws.d, ws.seed + 2)
    ev(np.column_stack([dist.ppf(u[:, j]) for j, dist in enumerate(ws.study.vary)]), "sample")
    if progress is not None:
        progress(n_search)
    tab = ev.table()
    is_search = tab["source"] != "sample"
    found = worst_of(ws, tab, is_search)
    plain = worst_of(ws, tab, ~is_search)
    best = _better(ws, found, plain)
    assert best is not None
    fin = _finite_worst(ws, tab, np.ones(len(tab["y"]), dtype=bool))
    plain_fin = _finite_worst(ws, tab, ~is_search)
    failures = [{"point": _point(ws, tab["values"][i]), "index": int(i), "status": int(tab["status"][i]),
                 "reason": str(tab["reason"][i]), "source": str(tab["source"][i]),
                 "value": float(tab["y"][i]) if np.isfinite(tab["y"][i]) else None}
                for i in np.flatnonzero(tab["reason"] != "")]
    entry: dict[str, Any] = {
        **best,
        "runs": n_search,
        "vertices": bool(2 ** ws.d <= ws.budget / 4),
        "restarts": out["restarts"],
        "mc_max": None if plain_fin is None else plain_fin["value"],
        "mc_runs": int((~is_search).sum()),
        "mc_worst": plain,
        "search_worst": found,
        "worst_finite": fin,
        "failures": failures,
        "n_failures": len(failures),
        "history": out["history"],
    }
    return entry


# ----------------------------------------------------------------------------------------------
# the command


@dataclass
class WorstCaseResult:
    """``data`` (all of worst_case.json), ``out`` (DIR; None when nothing was written), ``plots``."""

    data: dict[str, Any]
    out: Path | None
    plots: list[Path]
    elapsed: float

    def __getitem__(self, controller: str) -> dict[str, Any]:
        return self.data["controllers"][controller]

    def __repr__(self) -> str:
        return f"WorstCaseResult(controllers={list(self.data['controllers'])}, out={str(self.out)!r})"


def default_out(ws: WorstSpec) -> Path:
    return Path("ehpy-results") / f"worst-case-{ws.study.name}"


def worst_case(study: Any, out: str | os.PathLike | None = None, *, threads: int | None = None,
               progress: bool = True, plots: bool = True) -> WorstCaseResult:
    """Searches each controller's worst plant over a study's ``[vary]`` set (see the module doc);
    writes DIR/worst_case.json and the figures, returns a :class:`WorstCaseResult`."""
    from . import load_study
    from .lock import check_out_dir, study_lock
    t0 = time.perf_counter()
    spec = load_study(study)
    ws = parse(spec)
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ScenarioError("--threads", "", threads, "must be an integer >= 1")
    if out is None:  # nothing written: a temporary directory, removed before returning
        import tempfile
        with tempfile.TemporaryDirectory(prefix="ehpy-worst-") as tmp:
            r = worst_case(spec, Path(tmp) / "wc", threads=threads, progress=progress, plots=False)
        return WorstCaseResult(r.data, None, [], r.elapsed)
    outdir = Path(out)
    check_out_dir(outdir)
    with study_lock(outdir):
        bar = None
        if progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=2 * ws.budget * len(spec.controllers), unit="run", disable=None, dynamic_ncols=True,
                       desc="worst-case")
        per: dict[str, Any] = {}
        try:
            for c in spec.controllers:
                per[c] = run_controller(ws, c, threads, bar.update if bar is not None else None)
        finally:
            if bar is not None:
                bar.close()
        data = {"format": FORMAT, "study": spec.source, "name": spec.name, "scenario": spec.scenario_label,
                "metric": ws.metric, "direction": "min" if ws.minimise else "max", "budget": ws.budget,
                "tail": ws.tail, "popsize": ws.popsize, "sigma0": ws.sigma0, "seed": ws.seed,
                "noise_seed": ws.noise_seed(),
                "keys": {dist.key: {"dist": dist.describe(), "quantiles": [float(a), float(b)],
                                    "range": [float(v) for v in ws.values(np.array([[0.0] * ws.d, [1.0] * ws.d]))
                                              [:, j]]}
                         for j, (dist, a, b) in enumerate(zip(spec.vary, ws.lo, ws.hi))},
                "controllers": per, "hash": spec.hash(), "elapsed": time.perf_counter() - t0}
        text = json.dumps(_strict(data), indent=1, allow_nan=False)
        path = outdir / "worst_case.json"
        atomic_write(path, lambda tmp: Path(tmp).write_text(text))
        figs: list[Path] = []
        if plots and spec.plots:
            figs.append(plot_convergence(ws, data, outdir / "convergence.png"))
            for c in spec.controllers:
                figs.append(plot_worst_run(ws, c, per[c], outdir / f"worst-{_safe(c)}.png", threads))
    return WorstCaseResult(data, outdir, figs, time.perf_counter() - t0)


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in Path(name).name)


def _strict(x: Any) -> Any:
    """JSON without NaN or infinity: such a number becomes null."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, (np.floating, np.integer)):
        return _strict(x.item())
    if isinstance(x, Mapping):
        return {str(k): _strict(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_strict(v) for v in x]
    return x


def reproduce(ws: WorstSpec, controller: str, point: Mapping[str, float], index: int, keep: str = "metrics",
              threads: int | None = None) -> Any:
    """The run at ``point`` and stream ``index`` again: a one-run batch (a Python law included)."""
    from ..law import LAW_MARKER, load_law
    from ..simulate import simulate_batch
    st = ws.study
    text = st.run_texts(False)[st.controllers.index(controller)]
    law = None
    if text.startswith(LAW_MARKER):
        line = text.partition("\n")[0]
        law = load_law(line[len(LAW_MARKER):].rsplit(" ", 1)[0], None, "<worst case>")
    over: dict[str, np.ndarray] = {k: np.array([float(point[k])]) for k in st.keys}
    if st.model.noisy:
        over["noise.seed"] = np.array([ws.noise_seed()])
    return simulate_batch(st.scenarios[controller], over, keep=keep, threads=threads, first_index=int(index),
                          controller=law)


# ----------------------------------------------------------------------------------------------
# figures


def plot_convergence(ws: WorstSpec, data: Mapping[str, Any], path: Path) -> Path:
    """The worst value so far against runs, per controller (restarts marked), with the plain
    sample's maximum as a dashed line."""
    from ..plots.study import _colors, _figure, _save
    names = list(data["controllers"])
    col = _colors(names)
    fig = _figure(6.8, 4.0)
    ax = fig.subplots()
    logy = True
    for c in names:
        e = data["controllers"][c]
        h = e["history"]
        x = [r["runs"] for r in h]
        y = [np.nan if r["best"] is None else r["best"] for r in h]
        ax.step(x, y, where="post", color=col[c], lw=2, label=f"{c}: search")
        pts = [(r["runs"], r["batch_best"]) for r in h if r["batch_best"] is not None]
        if pts:
            ax.plot(*zip(*pts), ".", color=col[c], ms=3, alpha=0.5)
        for r0, r1 in zip(h, h[1:]):
            if r1["restart"] != r0["restart"] and r0["restart"] >= 0:
                ax.axvline(r0["runs"], color=col[c], ls=":", lw=0.8)
        if e["mc_max"] is not None:
            ax.axhline(e["mc_max"], color=col[c], ls="--", lw=1, label=f"{c}: plain sample of {e['mc_runs']}")
        fails = [r["runs"] for r in h if r["failed"]]
        if fails:
            ax.plot(fails, [np.nanmax(y) if np.isfinite(np.nanmax(y)) else 1.0] * len(fails), "x", color="C3",
                    label=f"{c}: failed runs (rank worst)")
        vals = [v for v in y if np.isfinite(v)] + ([e["mc_max"]] if e["mc_max"] is not None else [])
        logy = logy and bool(vals) and min(vals) > 0
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel("runs of the search (dotted: a CMA-ES restart)")
    ax.set_ylabel(f"{'smallest' if ws.minimise else 'largest'} {ws.metric} so far")
    ax.set_title("worst-case search", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    return _save(fig, path)


def plot_worst_run(ws: WorstSpec, controller: str, entry: Mapping[str, Any], path: Path,
                   threads: int | None = None) -> Path:
    """The worst run's trajectories (a servo: the run figure of ``ehpy simulate --plot``)."""
    from ..result import Result
    st = ws.study
    b = reproduce(ws, controller, entry["worst"], entry["index"], keep="trajectories", threads=threads)
    sc = st.scenarios[controller].replace(**{k: float(v) for k, v in entry["worst"].items()}) \
        if st.model.has_controller else st.scenarios[controller]
    metrics = {m: float(b.metrics[m][0]) for m in b.metric_names}
    status = int(b.metrics["status"][0])
    if st.model.has_controller:
        from ..plots.servo import plot_servo
        signals = {k: v[0] for k, v in b.trajectories.items()}
        r = Result(b.t, signals, metrics, status, sc.to_toml(), "servo")
        plot_servo(r, path, title=f"worst case of {ws.metric}, {controller}")
        return path
    from ..plots.study import _figure, _save
    sigs = st.envelope_signals
    fig = _figure(7.0, 1.2 + 2.0 * len(sigs))
    axes = np.atleast_1d(fig.subplots(len(sigs), 1, sharex=True, squeeze=False)[:, 0])
    for ax, s in zip(axes, sigs):
        ax.plot(b.t, st.model.signal(b.trajectories, s)[0], lw=1)
        ax.set_ylabel(s)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"worst case of {ws.metric}: {ws.metric} = {metrics.get(ws.metric, float('nan')):.4g}, "
                 f"status {status}", fontsize=10)
    return _save(fig, path)


# ----------------------------------------------------------------------------------------------
# command line


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Adds ``worst-case STUDY.toml [--out DIR] [--threads N]``."""
    p = subparsers.add_parser("worst-case", help="search the worst plant of a study's uncertainty set (CMA-ES)",
                              description="Searches, per controller, the point of the study's [vary] set with the "
                              "largest (or smallest) [worst_case] metric: the box's vertices and CMA-ES with "
                              "restarts over the quantile cube, against a plain random sample of as many runs. "
                              "Writes worst_case.json, the worst run's figure and convergence.png to DIR.")
    p.add_argument("study", metavar="STUDY.toml", help="study file or built-in study name")
    p.add_argument("--out", metavar="DIR", help="output directory (default ehpy-results/worst-case-NAME)")
    p.add_argument("--threads", type=int, metavar="N", help="threads (default: all cores)")
    p.set_defaults(func=cmd_worst_case)
    return p


def cmd_worst_case(args: argparse.Namespace) -> int:
    from . import load_study
    ws = parse(load_study(args.study))
    r = worst_case(ws.study, out=args.out or default_out(ws), threads=args.threads, progress=True)
    d = r.data
    word = "smallest" if d["direction"] == "min" else "largest"
    print(f"{d['study']}: worst case of {d['metric']} ({word}) over {', '.join(d['keys'])} in {r.elapsed:.1f} s")
    failed = 0
    for c, e in d["controllers"].items():
        pt = ", ".join(f"{k} = {v:.6g}" for k, v in e["worst"].items())
        if e["failed"]:
            print(f"{c}: FAILS at {pt} (index {e['index']}, {e['failures'][0]['reason'] if e['failures'] else ''})")
        else:
            print(f"{c}: {d['metric']} = {e['value']:.6g} at {pt} (index {e['index']}, from the {e['source']})")
        mc = "no successful run" if e["mc_max"] is None else f"{e['mc_max']:.6g}"
        fin = e["worst_finite"]
        if e["failed"] and fin is not None:
            print(f"  worst successful run: {d['metric']} = {fin['value']:.6g}")
        print(f"  {e['runs']} search runs ({'vertices, ' if e['vertices'] else ''}{e['restarts']} CMA-ES starts); "
              f"plain sample of {e['mc_runs']}: {word} {mc}; failed runs: {e['n_failures']}")
        failed += e["n_failures"]
    assert r.out is not None
    print(f"worst case: {r.out / 'worst_case.json'}")
    for p in r.plots:
        print(f"plot:     {p}")
    if failed:
        import sys
        print(f"ehpy: {failed} runs failed (listed under failures in {r.out / 'worst_case.json'})",
              file=sys.stderr)
        return 3
    return 0
