"""Robust gain tuning over a study's uncertainty sample (``ehpy tune STUDY.toml``, ``[tune]``; CMA-ES).

A study file gains one table::

    [tune]
    keys = { "controller.k1" = [50, 2000], "controller.k3" = [20, 1000], "controller.l0" = [100, 5000] }
    objective = { metric = "rmse_e", stat = "p95" }   # stat: "mean" | "p50" | "p95" | "max" | "cvar90"
    constraints = { max_abs_u = 10.0, failure_rate = 0.0 }
    optimizer = "cma"       # CMA-ES (the cma package)
    budget = 3000           # candidate evaluations
    validate = 1024         # fresh uncertainty samples for the final check (0: none)
    popsize = 12            # optional: CMA-ES's default 4 + 3 ln D
    sigma0 = 0.25           # optional: initial step, as a fraction of each key's (scaled) range
    start = { "controller.k1" = 100.0 }   # optional: the first mean; default the scenario's own gains
    seed = 1                # optional: CMA-ES's sampling; default the study's seed

The training set is the study's own sample: its ``n`` ``[vary]`` samples (its sampler and seed,
after ``[set]``) and their noise seeds. Every candidate is scored on exactly those runs (common
random numbers), so two candidates differ only by their gains, and the same candidate scores the
same twice. A generation's whole population runs as one batch (population × n runs). A scenario
with measurement noise runs one batch per candidate instead: the core draws run i's noise from
(noise seed, run index), so only batches that start at the same index share their noise.

Keys are searched in the unit cube, each mapped to its bounds linearly, or logarithmically when
``high / low >= 10`` (a bound range of a decade or more, both bounds > 0).

Statistics run over all n samples with a failed run (status ≠ 0 or a non-finite metric) counting
as +inf, so a failure is never better than a success: ``p50`` / ``p95`` interpolate linearly
between order statistics (inf when a neighbour is inf), ``cvar90`` is the mean of the worst
ceil(n/10) values. Constraints: ``failure_rate`` (default 0) bounds the fraction of failed runs;
any other key is a metric whose maximum over the successful runs must not exceed the value. An
infeasible candidate ranks after every feasible one, by its total relative violation (CMA-ES
uses ranks only). ``best`` is the best feasible candidate evaluated.

Output in DIR (default ``ehpy-results/tune-NAME``): ``tune.json`` — ``best`` ({key: value}),
``objective`` (its training value), ``history`` (one entry per generation: evaluations, sigma,
the best so far, the generation's best and median, feasible count, and its candidates and
scores), ``validation`` = {"tuned", "baseline", "n", …}: the statistic on ``validate`` fresh
samples (the study's sampler at seed + 1, their own noise seeds) for the tuned gains and for the
scenario's own gains — plus ``baseline`` (those gains), their training objective and the study's
hash; ``convergence.png``; ``ecdf.png`` (the metric on the fresh samples, before and after).

tune.json is rewritten after every generation, so an interrupted tuning keeps its history;
``--resume`` replays that history through a CMA-ES with the same seed (checking that it asks
the same candidates) without re-running them, and continues.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ScenarioError
from ..guidance import StepSizeWarning
from ..result import atomic_write, strict_json
from ..schema import did_you_mean
from .spec import CONTROLLERS

STATS = ("mean", "p50", "p95", "max", "cvar90")
OPTIMIZERS = ("cma",)
TUNE_KEYS = ("keys", "objective", "constraints", "optimizer", "budget", "validate", "popsize", "sigma0", "start",
             "seed")
FORMAT = "ehpy-tune/1"
LOG_DECADES = 10.0          # high / low at or above this: the key is searched in log scale
BIG = 1e12                  # infeasible scores start here (CMA-ES ranks only)
MAX_VALIDATE = 1_000_000    # fresh validation samples: beyond, the check alone runs for hours
MAX_SEED = 2 ** 32 - 1      # tune.seed < this (CMA-ES draws with seed + 1, a 32-bit seed)


@dataclass
class TuneKey:
    key: str
    low: float
    high: float
    log: bool

    def value(self, z: np.ndarray | float) -> Any:
        z = np.clip(z, 0.0, 1.0)
        if self.log:
            return np.exp(math.log(self.low) + z * (math.log(self.high) - math.log(self.low)))
        return self.low + z * (self.high - self.low)

    def unit(self, v: float) -> float:
        v = min(max(v, self.low), self.high)
        if self.log:
            return (math.log(v) - math.log(self.low)) / (math.log(self.high) - math.log(self.low))
        return (v - self.low) / (self.high - self.low)


@dataclass
class TuneSpec:
    study: Any                      # the StudySpec (training sample, scenario, seed)
    controller: str
    keys: list[TuneKey]
    metric: str
    stat: str
    constraints: dict[str, float]
    budget: int
    validate: int
    popsize: int
    sigma0: float
    start: dict[str, float]
    seed: int
    baseline: dict[str, float] = field(default_factory=dict)

    @property
    def scenario(self) -> Any:
        return self.study.scenarios[self.controller]

    def needed_metrics(self) -> list[str]:
        return list(dict.fromkeys([self.metric] + [k for k in self.constraints if k != "failure_rate"]))

    def identity(self) -> dict[str, Any]:
        return {"format": FORMAT, "study": self.study.hash(), "controller": self.controller,
                "keys": [[k.key, k.low, k.high, k.log] for k in self.keys], "metric": self.metric,
                "stat": self.stat, "constraints": self.constraints, "budget": self.budget,
                "validate": self.validate, "popsize": self.popsize, "sigma0": self.sigma0, "start": self.start,
                "seed": self.seed}

    def hash(self) -> str:
        text = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


def _num(source: str, key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ScenarioError(source, key, v, "must be a finite number")
    return float(v)


def _int(source: str, key: str, v: Any, lo: int, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo or (hi is not None and v > hi):
        raise ScenarioError(source, key, v, f"must be an integer >= {lo}" if hi is None else
                            f"must be an integer from {lo} to {hi}")
    return int(v)


def parse(spec: Any) -> TuneSpec:
    """Validates a study's ``[tune]`` table."""
    from .. import _core
    from ..simulate import SERVO_METRICS
    source = spec.source
    raw = spec.tune
    if raw is None:
        raise ScenarioError(source, "tune", "", "the study has no [tune] table (keys, objective, budget, ...)")
    if not isinstance(raw, Mapping):
        raise ScenarioError(source, "tune", raw, "must be a table")
    for k in raw:
        if k not in TUNE_KEYS:
            raise ScenarioError(source, f"tune.{k}", raw[k], "unknown key; allowed: " + ", ".join(TUNE_KEYS))
    if not spec.model.has_controller:
        raise ScenarioError(source, "scenario", spec.scenario_label, f"a {spec.model.noun} has no controller to tune")
    if spec.sensitivity is not None:
        raise ScenarioError(source, "sensitivity", "", "tune runs on the study's own sample; remove [sensitivity]")
    if len(spec.controllers) != 1:
        raise ScenarioError(source, "controllers", spec.controllers, "tune one controller: give a single one")
    controller = spec.controllers[0]
    if controller in spec.laws:  # its gains are its own, not scenario keys: tuning them would tune nothing
        raise ScenarioError(source, "controllers", controller, "a law written in Python reads no controller.* "
                            "keys, so there is nothing to tune; tune a built-in controller ("
                            + ", ".join(c for c in CONTROLLERS if c != "none") + ")")
    sc = spec.scenarios[controller]
    keys_raw = raw.get("keys")
    if not isinstance(keys_raw, Mapping) or not keys_raw:
        raise ScenarioError(source, "tune.keys", keys_raw, 'must be a table { "controller.k1" = [low, high], ... }')
    numeric = set(_core.SERVO_NUMERIC_KEYS)
    vary = set(spec.keys)
    keys: list[TuneKey] = []
    baseline: dict[str, float] = {}
    for k, b in keys_raw.items():
        where = f'tune.keys."{k}"'
        if not k.startswith("controller.") or k not in numeric or k == "controller.levant_order" \
                or k.startswith("controller.model."):
            allowed = sorted(x for x in numeric if x.startswith("controller.") and x != "controller.levant_order"
                             and not x.startswith("controller.model."))
            raise ScenarioError(source, where, b, "not a tunable controller gain; keys: " + ", ".join(allowed))
        if k in vary:
            raise ScenarioError(source, where, b, "is also in [vary]; a tuned key cannot be uncertain")
        if not isinstance(b, list) or len(b) != 2:
            raise ScenarioError(source, where, b, "must be [low, high]")
        lo, hi = _num(source, f"{where}[0]", b[0]), _num(source, f"{where}[1]", b[1])
        if not lo < hi:
            raise ScenarioError(source, where, b, "must have low < high")
        for v in (lo, hi):
            try:
                _ = sc.replace(**{k: v}).resolved
            except ScenarioError as e:
                raise ScenarioError(source, where, b, f"bound {v:g} is not a valid {k} ({e.allowed})") from None
        keys.append(TuneKey(k, lo, hi, lo > 0 and hi / lo >= LOG_DECADES))
        baseline[k] = float(sc.get(k))
    obj = raw.get("objective", {"metric": "rmse_e", "stat": "p95"})
    if not isinstance(obj, Mapping) or set(obj) - {"metric", "stat"}:
        raise ScenarioError(source, "tune.objective", obj, 'must be { metric = "rmse_e", stat = "p95" }')
    metric = obj.get("metric", "rmse_e")
    metrics = [m for m in SERVO_METRICS if m not in ("status", "t_stop")]
    if metric not in metrics:
        raise ScenarioError(source, "tune.objective.metric", metric, "no such metric" + (did_you_mean(str(metric), metrics) or ";")
                            + " metrics: " + ", ".join(metrics))
    stat = obj.get("stat", "p95")
    if stat not in STATS:
        raise ScenarioError(source, "tune.objective.stat", stat, "must be one of " + ", ".join(f'"{s}"' for s in STATS))
    cons_raw = raw.get("constraints", {})
    if not isinstance(cons_raw, Mapping):
        raise ScenarioError(source, "tune.constraints", cons_raw, "must be a table { metric = max, failure_rate = x }")
    cons: dict[str, float] = {"failure_rate": 0.0}
    for k, v in cons_raw.items():
        if k != "failure_rate" and k not in metrics:
            raise ScenarioError(source, f"tune.constraints.{k}", v, "not a metric or failure_rate; metrics: "
                                + ", ".join(metrics))
        cons[k] = _num(source, f"tune.constraints.{k}", v)
    if not 0 <= cons["failure_rate"] <= 1:
        raise ScenarioError(source, "tune.constraints.failure_rate", cons["failure_rate"], "must be in [0, 1]")
    opt = raw.get("optimizer", "cma")
    if opt not in OPTIMIZERS:
        raise ScenarioError(source, "tune.optimizer", opt, 'must be "cma"')
    d = len(keys)
    popsize = _int(source, "tune.popsize", raw.get("popsize", 4 + int(3 * math.log(d))), 2)
    budget = _int(source, "tune.budget", raw.get("budget", 50 * popsize), popsize)
    validate = _int(source, "tune.validate", raw.get("validate", 256), 0, MAX_VALIDATE)
    sigma0 = _num(source, "tune.sigma0", raw.get("sigma0", 0.25))
    if not 0 < sigma0 <= 1:
        raise ScenarioError(source, "tune.sigma0", sigma0, "must be in (0, 1] (a fraction of each key's range)")
    start_raw = raw.get("start", {})
    if not isinstance(start_raw, Mapping):
        raise ScenarioError(source, "tune.start", start_raw, "must be a table { key = value }")
    start = dict(baseline)
    for k, v in start_raw.items():
        if k not in baseline:
            raise ScenarioError(source, f"tune.start.{k}", v, "not one of tune.keys: " + ", ".join(baseline))
        tk = keys[list(baseline).index(k)]
        v = _num(source, f"tune.start.{k}", v)
        if not tk.low <= v <= tk.high:
            raise ScenarioError(source, f"tune.start.{k}", v, f"must be within [{tk.low:g}, {tk.high:g}]")
        start[k] = v
    # CMA-ES seeds NumPy's legacy generator with seed + 1, which takes 32 bits
    seed = _int(source, "tune.seed", raw.get("seed", spec.seed % MAX_SEED), 0, MAX_SEED - 1)
    return TuneSpec(study=spec, controller=controller, keys=keys, metric=metric, stat=stat, constraints=cons,
                    budget=budget, validate=validate, popsize=popsize, sigma0=sigma0, start=start, seed=seed,
                    baseline=baseline)


# ----------------------------------------------------------------------------------------------
# scoring


def statistic(values: np.ndarray, stat: str, axis: int = -1) -> np.ndarray:
    """The statistic of each row (``axis``), failed runs given as +inf (see the module doc)."""
    v = np.sort(np.moveaxis(np.asarray(values, dtype=float), axis, -1), axis=-1)
    n = v.shape[-1]
    if stat == "mean":
        return v.mean(axis=-1)
    if stat == "max":
        return v[..., -1]
    if stat == "cvar90":
        k = max(1, math.ceil(n / 10))
        return v[..., n - k:].mean(axis=-1)
    q = {"p50": 0.5, "p95": 0.95}[stat]
    h = (n - 1) * q
    lo, hi = math.floor(h), math.ceil(h)
    a, b = v[..., lo], v[..., hi]
    g = h - lo
    with np.errstate(invalid="ignore"):
        out = a + g * (b - a)
    return np.where(np.isinf(b) & (g > 0) | np.isinf(a), np.inf, out)


def _samples(study: Any, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, d) values of the study's [vary] keys from its sampler at `seed`, and their noise seeds."""
    from . import noise_seeds, sample_unit
    u = sample_unit(study.sampler, n, len(study.vary), seed)
    return study.values_from_unit(u, seed), noise_seeds(seed, np.arange(n))


def run_candidates(ts: TuneSpec, gains: np.ndarray, values: np.ndarray, seeds: np.ndarray,
                   threads: int | None = None, progress: Any = None) -> dict[str, np.ndarray]:
    """Metrics (P, n) of P candidates (``gains`` (P, k)) on the same n samples: one batch of P × n
    runs (one batch per candidate with noise, so every candidate draws the same noise)."""
    from ..simulate import simulate_batch
    P, n = gains.shape[0], values.shape[0]
    keys = ts.study.keys
    want = ts.needed_metrics() + ["status"]

    def batch(rows: np.ndarray, base: int) -> Any:
        m = len(rows)
        over: dict[str, np.ndarray] = {k: np.tile(values[:, j], m) for j, k in enumerate(keys)}
        over["noise.seed"] = np.tile(seeds, m)
        for j, tk in enumerate(ts.keys):
            over[tk.key] = np.repeat(rows[:, j], n)
        cb = (lambda done: progress(base + done)) if progress is not None else False
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", StepSizeWarning)  # one fixed line below, not one per generation
            b = simulate_batch(ts.scenario, over, keep="metrics", threads=threads, progress=cb, first_index=0)
        if np.any(b["dt_over_limit"] == 1) and not ts.scenario.get("sim.force"):
            warnings.warn(f"{ts.study.source}: some candidates' runs are beyond their own step-size limit "
                          "(dt_over_limit = 1; run alone, each would be refused): their metrics may be wrong "
                          "even with status 0 (docs/numerics.md)", StepSizeWarning, stacklevel=2)
        return b

    if ts.study.noisy:
        parts = [batch(gains[p:p + 1], p * n) for p in range(P)]
        return {k: np.stack([b.metrics[k] for b in parts]).reshape(P, n) for k in want}
    b = batch(gains, 0)
    return {k: np.asarray(b.metrics[k]).reshape(P, n) for k in want}


def evaluate(ts: TuneSpec, res: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per candidate: the objective's statistic, failure rate, constraint values, violation and
    the score CMA-ES ranks (feasible: the statistic; else BIG·(1 + violation))."""
    y = np.asarray(res[ts.metric], dtype=float)
    failed = (np.asarray(res["status"]) != 0) | ~np.isfinite(y)
    for k in ts.needed_metrics():
        failed |= ~np.isfinite(np.asarray(res[k], dtype=float))
    n = y.shape[1]
    rate = failed.mean(axis=1)
    obj = statistic(np.where(failed, np.inf, y), ts.stat)
    viol = np.maximum(0.0, rate - ts.constraints["failure_rate"])
    cvals: dict[str, np.ndarray] = {}
    for k, lim in ts.constraints.items():
        if k == "failure_rate":
            continue
        v = np.where(failed, -np.inf, np.asarray(res[k], dtype=float)).max(axis=1)
        cvals[k] = v
        scale = abs(lim) if lim != 0 else 1.0  # a limit of 0: the violation in the metric's own unit
        viol = viol + np.where(np.isfinite(v), np.maximum(0.0, (v - lim) / scale), 1.0)
    viol = viol + np.where(np.isfinite(obj), 0.0, 1.0) * (rate >= 1)
    feasible = (viol <= 0) & np.isfinite(obj)
    with np.errstate(over="ignore"):  # a huge violation ranks last as +inf
        score = np.where(feasible, obj, BIG * (1.0 + viol + np.where(np.isfinite(obj), 0.0, 1.0)))
    return {"objective": obj, "failure_rate": rate, "violation": viol, "feasible": feasible, "score": score,
            "n": np.full(len(obj), n), **{f"max_{k}" if not k.startswith("max") else k: v for k, v in cvals.items()}}


def score(ts: TuneSpec, gains: Mapping[str, float] | Sequence[float], threads: int | None = None,
          validation: bool = False) -> dict[str, Any]:
    """One candidate's evaluation on the training sample (or the validation sample)."""
    g = np.array([[float(gains[k.key]) for k in ts.keys]] if isinstance(gains, Mapping) else [list(gains)])
    n, seed = (ts.validate, ts.study.seed + 1) if validation else (ts.study.n, ts.study.seed)
    values, seeds = _samples(ts.study, n, seed)
    ev = evaluate(ts, run_candidates(ts, g, values, seeds, threads))
    return {k: (v[0].item() if hasattr(v[0], "item") else v[0]) for k, v in ev.items()}


# ----------------------------------------------------------------------------------------------
# the optimisation


@dataclass
class TuneResult:
    """A tuning run: ``best`` ({key: value}), ``objective`` (training value), ``history``,
    ``validation``, ``baseline`` (the scenario's gains), ``data`` (all of tune.json), ``out`` (DIR),
    ``plots`` (paths)."""

    data: dict[str, Any]
    out: Path
    plots: list[Path] = field(default_factory=list)
    evaluated_now: int = 0
    elapsed: float = 0.0

    @property
    def best(self) -> dict[str, float]:
        return dict(self.data["best"])

    @property
    def objective(self) -> float:
        return float(self.data["objective"])

    @property
    def history(self) -> list[dict[str, Any]]:
        return list(self.data["history"])

    @property
    def validation(self) -> dict[str, Any] | None:
        return self.data.get("validation")

    @property
    def baseline(self) -> dict[str, float]:
        return dict(self.data["baseline"])

    def __getitem__(self, k: str) -> Any:
        return self.data[k]

    def __repr__(self) -> str:
        return f"TuneResult(best={self.best}, objective={self.objective:.6g}, out={str(self.out)!r})"


def default_out(ts: TuneSpec) -> Path:
    return Path("ehpy-results") / f"tune-{ts.study.name}"


_INFINITE = ("infinite: too many of the candidate's runs failed (a failed run counts as infinite in the "
             "statistic) for the statistic to be finite")
# why a value of tune.json can be null (strict JSON has no NaN or Infinity)
NULLS = {"baseline_objective": "the scenario's own gains' statistic is " + _INFINITE,
         "objective": "no candidate was feasible, and the least infeasible one's statistic is " + _INFINITE,
         "history[].gen_best": "every candidate of the generation has a statistic that is " + _INFINITE,
         "history[].gen_median": "the generation's median statistic is " + _INFINITE,
         "history[].best": "no feasible candidate so far",
         "history[].objective": "the candidate's statistic is " + _INFINITE,
         "validation.tuned": "the tuned gains' statistic on the fresh samples is " + _INFINITE,
         "validation.baseline": "the scenario's own gains' statistic on the fresh samples is " + _INFINITE,
         "validation.stats": "the statistic is " + _INFINITE,
         "validation.constraints": "every run failed, so the constraint's metric has no value"}


def _write_json(path: Path, data: Mapping[str, Any]) -> None:
    text = strict_json(data, NULLS)
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def _new_es(ts: TuneSpec) -> Any:
    import cma
    d = max(2, len(ts.keys))  # CMA-ES needs two dimensions: one key gets an idle second one
    x0 = [tk.unit(ts.start[tk.key]) for tk in ts.keys] + [0.5] * (d - len(ts.keys))
    opts = {"bounds": [[0.0] * d, [1.0] * d], "popsize": ts.popsize, "seed": ts.seed + 1, "verbose": -9,
            "maxfevals": ts.budget, "tolfun": 0.0, "tolfunhist": 0.0, "tolflatfitness": 10 ** 9}
    return cma.CMAEvolutionStrategy(x0, ts.sigma0, opts)


def _gains(ts: TuneSpec, Z: np.ndarray) -> np.ndarray:
    return np.column_stack([tk.value(Z[:, j]) for j, tk in enumerate(ts.keys)])


def _as_dict(ts: TuneSpec, g: Sequence[float]) -> dict[str, float]:
    return {tk.key: float(v) for tk, v in zip(ts.keys, g)}


def tune(study: Any, out: str | os.PathLike | None = None, *, resume: bool = False, threads: int | None = None,
         progress: bool = True, plots: bool = True) -> TuneResult:
    """Tunes a study's ``[tune]`` keys by CMA-ES over its uncertainty sample (see the module doc);
    writes DIR/tune.json, convergence.png and ecdf.png, returns a :class:`TuneResult`."""
    from . import load_study
    t0 = time.perf_counter()
    spec = load_study(study)
    ts = parse(spec)
    from ..simulate import check_threads
    check_threads(threads)
    outdir = Path(out) if out is not None else default_out(ts)
    path = outdir / "tune.json"
    digest = ts.hash()
    state: dict[str, Any] | None = None
    if path.is_file():
        if not resume:
            raise ScenarioError(str(outdir), "", "", "already holds a tuning; pass --resume to continue it, "
                                "or choose another --out")
        try:
            state = json.loads(path.read_text())
        except (OSError, ValueError):
            raise ScenarioError(str(path), "", "", "cannot read the saved tuning; choose another --out") from None
        if state.get("hash") != digest:
            raise ScenarioError(spec.source, "--out", str(outdir), "holds a different tuning; choose another --out")
    outdir.mkdir(parents=True, exist_ok=True)
    values, seeds = _samples(spec, spec.n, spec.seed)
    n = spec.n
    data: dict[str, Any]
    if state is not None:
        data = state
    else:
        base = np.array([[ts.baseline[tk.key] for tk in ts.keys]])  # exact, even outside the bounds
        ev = evaluate(ts, run_candidates(ts, base, values, seeds, threads))
        data = {"format": FORMAT, "hash": digest, "study": spec.source, "controller": ts.controller,
                "keys": {tk.key: {"low": tk.low, "high": tk.high, "scale": "log" if tk.log else "linear"}
                         for tk in ts.keys},
                "target": {"metric": ts.metric, "stat": ts.stat}, "constraints": ts.constraints,
                "samples": n, "budget": ts.budget, "popsize": ts.popsize, "seed": ts.seed,
                "baseline": dict(ts.baseline), "baseline_objective": float(ev["objective"][0]),
                "baseline_feasible": bool(ev["feasible"][0]),
                "best": dict(ts.start), "objective": None, "feasible": False, "evaluations": 0,
                "history": [], "validation": None, "complete": False, "stop": None}
    es = _new_es(ts)
    best_score = math.inf
    best_g: list[float] | None = None
    for h in data["history"]:  # replay: the same seed asks the same candidates
        Z = np.asarray(es.ask())
        saved = np.asarray(h["z"])
        if Z.shape != saved.shape or not np.allclose(Z, saved, rtol=0, atol=1e-12):
            raise ScenarioError(str(path), "history", h["generation"], "cannot be replayed by this cma version "
                                "(it asks other candidates); choose another --out")
        es.tell(list(saved), list(h["score"]))
        i = int(np.argmin(h["score"]))
        if h["score"][i] < best_score or best_g is None:
            best_score, best_g = h["score"][i], h["gains"][i]
    done_before = int(data["evaluations"])
    runs_now = 0
    bar = None
    if progress and not data["complete"]:
        from tqdm.auto import tqdm
        bar = tqdm(total=ts.budget, initial=done_before, unit="cand", disable=None, dynamic_ncols=True, desc="tune")
    try:
        while not data["complete"]:
            if data["evaluations"] + ts.popsize > ts.budget or es.stop():
                data["stop"] = "budget" if data["evaluations"] + ts.popsize > ts.budget else \
                    ", ".join(map(str, es.stop()))
                break
            Z = np.clip(np.asarray(es.ask()), 0.0, 1.0)
            G = _gains(ts, Z)
            ev = evaluate(ts, run_candidates(ts, G, values, seeds, threads))
            runs_now += len(G) * n
            sc = ev["score"]
            es.tell(list(Z), list(map(float, sc)))
            i = int(np.argmin(sc))
            if sc[i] < best_score or best_g is None:  # an all-infinite generation still has a best
                best_score, best_g = float(sc[i]), list(map(float, G[i]))
            data["evaluations"] += len(G)
            feas = ev["feasible"]
            data["history"].append({
                "generation": len(data["history"]) + 1, "evaluations": data["evaluations"],
                "sigma": float(es.sigma), "best": best_score if best_score < BIG else None,
                "gen_best": float(ev["objective"][i]), "gen_median": float(np.median(ev["objective"])),
                "feasible": int(feas.sum()), "z": Z.tolist(), "gains": G.tolist(), "score": list(map(float, sc)),
                "objective": [float(x) if np.isfinite(x) else None for x in ev["objective"]],
                "failure_rate": list(map(float, ev["failure_rate"]))})
            assert best_g is not None
            data["best"] = _as_dict(ts, best_g)
            data["objective"] = best_score if best_score < BIG else None
            data["feasible"] = bool(best_score < BIG)
            _write_json(path, data)
            if bar is not None:
                bar.update(len(G))
    finally:
        if bar is not None:
            bar.close()
    if best_g is None:
        raise ScenarioError(spec.source, "tune.budget", ts.budget, "left no generation to run")
    if data["objective"] is None and data["feasible"] is False:
        # no feasible candidate: report the least infeasible one's statistic honestly
        h = min(data["history"], key=lambda h: min(h["score"]))
        data["objective"] = h["objective"][int(np.argmin(h["score"]))]
    if data["validation"] is None and ts.validate > 0:
        data["validation"] = _validate(ts, data, threads, outdir)
    data["complete"] = True
    data["elapsed"] = float(data.get("elapsed", 0.0)) + (time.perf_counter() - t0)
    _write_json(path, data)
    res = TuneResult(data, outdir, evaluated_now=runs_now, elapsed=time.perf_counter() - t0)
    if plots and spec.plots:
        from ..plots.study import plot_tune  # matplotlib only when drawing
        res.plots = plot_tune(ts, data, outdir)
    return res


def _validate(ts: TuneSpec, data: Mapping[str, Any], threads: int | None, outdir: Path) -> dict[str, Any]:
    """The objective's statistic on `validate` fresh samples, tuned against the scenario's gains
    (both on the same fresh samples and noise); the per-sample metric kept in validation.npz."""
    seed = ts.study.seed + 1
    values, seeds = _samples(ts.study, ts.validate, seed)
    G = np.array([[data["best"][k.key] for k in ts.keys], [ts.baseline[k.key] for k in ts.keys]])
    res = run_candidates(ts, G, values, seeds, threads)
    ev = evaluate(ts, res)
    y = np.where((res["status"] != 0) | ~np.isfinite(res[ts.metric]), np.nan, res[ts.metric])

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, tuned=y[0], baseline=y[1], status_tuned=res["status"][0], status_baseline=res["status"][1])
    atomic_write(outdir / "validation.npz", write)

    def num(x: Any) -> float | None:
        return float(x) if np.isfinite(x) else None
    out: dict[str, Any] = {"tuned": num(ev["objective"][0]), "baseline": num(ev["objective"][1]), "n": ts.validate,
                           "seed": seed, "metric": ts.metric, "stat": ts.stat,
                           "failure_rate": {"tuned": float(ev["failure_rate"][0]),
                                            "baseline": float(ev["failure_rate"][1])},
                           "feasible": {"tuned": bool(ev["feasible"][0]), "baseline": bool(ev["feasible"][1])}}
    for s in STATS:
        out.setdefault("stats", {})[s] = {"tuned": num(statistic(np.where(np.isnan(y[0]), np.inf, y[0]), s)),
                                          "baseline": num(statistic(np.where(np.isnan(y[1]), np.inf, y[1]), s))}
    for k in ts.constraints:
        if k != "failure_rate":
            kk = f"max_{k}" if not k.startswith("max") else k
            out.setdefault("constraints", {})[k] = {"tuned": num(ev[kk][0]), "baseline": num(ev[kk][1]),
                                                    "limit": ts.constraints[k]}
    return out


# ----------------------------------------------------------------------------------------------
# command line


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Adds ``tune STUDY.toml [--out DIR] [--resume] [--threads N]``."""
    p = subparsers.add_parser("tune", help="tune controller gains over a study's uncertainty sample (CMA-ES)",
                              description="Tunes the [tune] keys of a study by CMA-ES on its [vary] sample "
                              "(common random numbers), validates on fresh samples against the scenario's own "
                              "gains, and writes tune.json, convergence.png and ecdf.png to DIR.")
    p.add_argument("study", metavar="STUDY.toml", help="study file (with [tune]) or built-in study name")
    p.add_argument("--out", metavar="DIR", help="output directory (default ehpy-results/tune-NAME)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted tuning in DIR")
    p.add_argument("--threads", type=int, metavar="N", help="threads (default: all cores)")
    p.set_defaults(func=cmd_tune)
    return p


def cmd_tune(args: argparse.Namespace) -> int:
    r = tune(args.study, out=args.out, resume=args.resume, threads=args.threads, progress=True)
    d = r.data
    print(f"{d['study']}: {d['evaluations']} candidates × {d['samples']} samples "
          f"({len(d['history'])} generations) in {r.elapsed:.1f} s")
    t = d["target"]

    def f(x: Any) -> str:
        return "inf (failures)" if x is None or not math.isfinite(x) else f"{x:.6g}"
    print(f"best ({'feasible' if d['feasible'] else 'NOT feasible'}): "
          + ", ".join(f"{k} = {v:.6g}" for k, v in d["best"].items()))
    print(f"training {t['stat']} of {t['metric']}: {f(d['objective'])} (scenario's own gains "
          f"{f(d['baseline_objective'])})")
    v = d.get("validation")
    if v:
        print(f"validation on {v['n']} fresh samples: tuned {f(v['tuned'])}, own gains {f(v['baseline'])}")
    print(f"tune:     {r.out / 'tune.json'}")
    for p in r.plots:
        print(f"plot:     {p}")
    if not d["feasible"]:
        import sys
        print(f"ehpy: no candidate was feasible: the constraints held for none of the {d['evaluations']} "
              f"evaluated (see {r.out / 'tune.json'})", file=sys.stderr)
        return 3
    return 0
