"""Monte-Carlo robustness studies (SPEC §8.6): a study file, sampling, chunked runs, resume, Dask.

A study file (TOML)::

    scenario = "paper"          # built-in scenario name, or a file path relative to the study file
    n = 200                     # samples; every sample runs under every controller (paired)
    seed = 42                   # one seed for everything: the sampler and each sample's noise seed
    sampler = "lhs"             # "random" | "lhs" | "sobol" (scrambled, seeded)
    controllers = ["backstepping-dob", "backstepping"]   # default: the scenario's controller.kind
    chunk_size = 64             # samples per chunk (written to disk, resumable); default 128

    [set]                       # fixed changes to the scenario, as if its file were edited
    "sim.t_end" = 1.0           # (the controller's model follows [set] changes to the plant)

    [vary]                      # numeric scenario keys, each mapped from the unit cube by its inverse CDF
    "plant.beta_e" = { dist = "uniform", rel = 0.3 }              # nominal ± 30 % (nominal after [set])
    "plant.m"      = { dist = "uniform", low = 5.0, high = 30.0 }
    "plant.ctl"    = { dist = "loguniform", low = 1e-14, high = 3e-13 }
    "disturbance.amplitude" = { dist = "normal", mean = 100.0, std = 30.0 }
    "plant.kv"     = { dist = "lognormal", median = 1.33e-5, sigma = 0.1 }   # or mu = mean of ln x
    "controller.k1" = { dist = "choice", values = [250.0, 350.0, 450.0] }  # optional weights = [...]

    [output]
    keep = "metrics"            # or "trajectories" (decimated, DIR/trajectories.npz)
    stride = 20                 # trajectories: keep every stride-th saved sample (default: ≤ 1001 points)
    signals = ["e", "u"]        # trajectories: signals kept ("e" always)
    envelope = 64               # keep = "metrics": samples re-run with e(t) for the envelope plot; 0 = none
    plots = true

Distributions: ``uniform`` (low, high) or (rel: nominal·(1 ± rel)); ``normal`` (mean, std; mean
defaults to the nominal, ``rel`` gives std = rel·|mean|); ``lognormal`` (sigma of ln x and either
``mu`` = mean of ln x or ``median`` = exp(mu)); ``loguniform`` (0 < low < high); ``choice``
(values, optional weights). ``normal`` and ``lognormal`` take optional ``low``/``high`` to
truncate. Varied values are checked against the key's allowed range before anything runs; an
unbounded distribution must put less than 1e-6 of its mass outside it (truncate it otherwise).
The scenario's ``noise.seed`` is replaced per sample by a seed derived from (study seed, sample),
the same for every controller.

Keys that change the time grid (``sim.*``, ``controller.levant_order``) may vary only with
``keep = "metrics"``, and then there is no envelope plot. Integer keys vary by ``choice`` only.

A circuit scenario (``model = "circuit"``, e.g. ``hydcyl4``) runs the same way with the keys of
its batch (:func:`ehpy.circuit.batch_keys`: ``pump.c2``, ``pump.q_scale``, ``valve.cd``,
``cylinder[2].k``, ``cylinder[4].beta``, ``rod.m``, ``sim.t_skip``, …; nominals from the
resolved scenario, so ``cylinder[i].cd`` without its own value has the ``[valve]`` one);
``[set]`` takes the same keys as :meth:`ehpy.Scenario.replace`. There is no controller (no
``controllers`` key, and the ``controller`` column reads ``"circuit"``) and no noise. Signals
(``[output] signals``) are ``p1``, ``q_pump`` and per cylinder ``x_1``, ``p3_2``, …; the envelope
shows p1(t) and x_1(t) (with a rod z(t)), ``summary.md`` the circuit metrics without a paired
comparison, ``ecdf.png`` and ``scatter.png`` max_p1 and max_x_1 (max_z).

Output in DIR: ``metrics.parquet`` (one row per sample × controller, sample-major: ``sample``,
``controller``, each varied key, every metric of SPEC §8.3), ``summary.md`` (per controller
p5/p50/p95 of every metric over the successful runs, failure counts by status, and each other
controller paired against the first: median and p95 of metric(B)/metric(A) per sample and the
fraction of samples where A is better), ``envelope.png`` (percentile bands of e(t): from all runs
with ``keep = "trajectories"``, else from the first ``envelope`` samples re-run with trajectories,
cached in ``envelope.npz``), ``ecdf.png`` (rmse_e and max_abs_e), ``scatter.png`` (rmse_e against
each varied key), ``trajectories.npz`` (``keep = "trajectories"``: t, sample, controller and each
kept signal as rows × time), ``study.json`` (manifest with a hash of everything that decides the
numbers, so ``resume`` refuses a different study) and, while running, ``chunks/`` (one
``rows-FIRST-END.parquet`` per finished chunk of samples, written under a temporary name and
renamed; a resume runs the missing sample ranges, with any chunk size; removed when complete).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import functools
import hashlib
import json
import math
import os
import re
import shutil
import signal
import sys
import threading
import time
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable

import numpy as np

from . import _core
from .errors import ScenarioError
from .result import atomic_write
from .scenario import SERVO_SCHEMA, Num, Scenario, builtin_names
from .simulate import SERVO_METRICS, SERVO_SIGNALS, _available_bytes, simulate_batch

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SAMPLERS = ("random", "lhs", "sobol")
CONTROLLERS = ("backstepping-dob", "backstepping", "pid", "none")
KEEP = ("metrics", "trajectories")
DEFAULT_CHUNK = 128
DEFAULT_ENVELOPE = 64
DEFAULT_POINTS = 1000          # default trajectory stride keeps at most this many intervals
DEFAULT_SIGNALS = ("e", "u")
TOP_KEYS = ("scenario", "n", "seed", "sampler", "controllers", "chunk_size", "set", "vary", "output",
            "sensitivity", "tune")
OUTPUT_KEYS = ("keep", "stride", "signals", "envelope", "plots")
INTEGER_KEYS = ("sim.save_every", "controller.levant_order", "noise.seed")
GRID_KEYS_PREFIX = "sim."      # with controller.levant_order: per-run overrides change the time grid
MASS_OUTSIDE = 1e-6            # an unbounded distribution may put at most this mass outside a key's range
FORMAT = "ehpy-study/1"

DIST_KEYS = {
    "uniform": ("low", "high", "rel"),
    "normal": ("mean", "std", "rel", "low", "high"),
    "lognormal": ("mu", "median", "sigma", "low", "high"),
    "loguniform": ("low", "high"),
    "choice": ("values", "weights"),
}


# ----------------------------------------------------------------------------------------------
# study file


def builtin_study_names() -> list[str]:
    files = resources.files("ehpy").joinpath("studies")
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def _finite(source: str, key: str, v: Any, what: str = "a finite number") -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ScenarioError(source, key, v, f"must be {what}")
    return float(v)


def _int(source: str, key: str, v: Any, lo: int, hi: int | None = None) -> int:
    what = f"an integer >= {lo}" + (f" and < {hi}" if hi is not None else "")
    if isinstance(v, bool) or not isinstance(v, int) or v < lo or (hi is not None and v >= hi):
        raise ScenarioError(source, key, v, f"must be {what}")
    return int(v)


def _key_spec(key: str, sc: Scenario | None = None) -> Num | None:
    """The schema entry of a numeric scenario key (for its allowed range), if any."""
    if sc is not None and sc.model == "circuit":
        from . import circuit
        return circuit.key_spec(sc.resolved, key)
    m = re.fullmatch(r"plant\.x0_([123])", key)
    if m:
        return Num(0.0)
    d: Any = SERVO_SCHEMA
    for p in key.split("."):
        if not isinstance(d, dict) or p not in d:
            return None
        d = d[p]
    return d if isinstance(d, Num) else None


def _nominal(sc: Scenario, key: str) -> float:
    if sc.model == "circuit":
        from . import circuit
        return circuit.nominal(sc.resolved, key)
    m = re.fullmatch(r"plant\.x0_([123])", key)
    if m:
        return float(sc.get("plant.x0")[int(m.group(1)) - 1])
    return float(sc.get(key))


def _range_text(spec: Num) -> str:
    if spec.choices is not None:
        return "one of " + ", ".join(map(str, spec.choices))
    if spec.gt is not None:
        return f"> {spec.gt:g}"
    if spec.ge is not None:
        return f">= {spec.ge:g}"
    return "finite"


def _in_range(spec: Num | None, v: float) -> bool:
    if spec is None:
        return math.isfinite(v)
    if not math.isfinite(v) and not (spec.inf and v == math.inf):
        return False
    if spec.gt is not None and not v > spec.gt:
        return False
    if spec.choices is not None and v not in spec.choices:
        return False
    return not (spec.ge is not None and not v >= spec.ge)


@dataclass
class Dist:
    """One varied key: its distribution, resolved to explicit parameters."""

    key: str
    dist: str
    params: dict[str, Any]
    nominal: float

    def ppf(self, u: np.ndarray) -> np.ndarray:
        """Maps unit-interval samples to values by the inverse CDF."""
        from scipy import stats
        p = self.params
        if self.dist == "uniform":
            return p["low"] + u * (p["high"] - p["low"])
        if self.dist == "loguniform":
            lo, hi = math.log(p["low"]), math.log(p["high"])
            return np.exp(lo + u * (hi - lo))
        if self.dist == "choice":
            w = np.asarray(p["weights"], dtype=np.float64)
            cum = np.cumsum(w) / w.sum()
            idx = np.minimum(np.searchsorted(cum, u, side="right"), len(w) - 1)
            return np.asarray(p["values"], dtype=np.float64)[idx]
        if self.dist == "normal":
            mean, std = p["mean"], p["std"]
            lo, hi = p.get("low", -math.inf), p.get("high", math.inf)
            if lo == -math.inf and hi == math.inf:
                return stats.norm.ppf(u, loc=mean, scale=std)
            return stats.truncnorm.ppf(u, (lo - mean) / std, (hi - mean) / std, loc=mean, scale=std)
        if self.dist == "lognormal":
            mu, sigma = p["mu"], p["sigma"]
            lo, hi = p.get("low", 0.0), p.get("high", math.inf)
            if lo <= 0.0 and hi == math.inf:
                return np.exp(mu + sigma * stats.norm.ppf(u))
            a = (math.log(lo) - mu) / sigma if lo > 0 else -math.inf
            b = (math.log(hi) - mu) / sigma if hi < math.inf else math.inf
            return np.exp(mu + sigma * stats.truncnorm.ppf(u, a, b))
        raise AssertionError(self.dist)

    def mass_outside(self, spec: Num | None) -> float:
        """Probability mass below a key's lower bound (normal and lognormal, after truncation)."""
        from scipy import stats
        bound = None if spec is None else (spec.gt if spec.gt is not None else spec.ge)
        if bound is None or self.dist not in ("normal", "lognormal"):
            return 0.0
        p = self.params
        if self.dist == "normal":
            lo, hi = p.get("low", -math.inf), p.get("high", math.inf)
            z = lambda x: (x - p["mean"]) / p["std"]
        else:
            if bound <= 0:
                return 0.0
            lo, hi = p.get("low", 0.0), p.get("high", math.inf)
            z = lambda x: (math.log(x) - p["mu"]) / p["sigma"] if x > 0 else -math.inf
        if lo >= bound:
            return 0.0
        F = lambda x: float(stats.norm.cdf(z(x)))
        return (F(min(bound, hi)) - F(lo)) / (F(hi) - F(lo))

    def describe(self) -> str:
        p = self.params
        if self.dist == "uniform":
            s = f"uniform {p['low']:.6g} … {p['high']:.6g}"
            return s + (f" (nominal {self.nominal:.6g} ± {100 * p['rel']:g} %)" if "rel" in p else "")
        if self.dist == "loguniform":
            return f"loguniform {p['low']:.6g} … {p['high']:.6g}"
        if self.dist == "choice":
            vals = ", ".join(f"{v:.6g}" for v in p["values"])
            same = len(set(p["weights"])) == 1
            return f"choice of {{{vals}}}" + ("" if same else f", weights {p['weights']}")
        trunc = ""
        if "low" in p or "high" in p:
            trunc = f", truncated to [{p.get('low', -math.inf):.6g}, {p.get('high', math.inf):.6g}]"
        if self.dist == "normal":
            return f"normal mean {p['mean']:.6g}, std {p['std']:.6g}{trunc}"
        return f"lognormal median {math.exp(p['mu']):.6g} (mu {p['mu']:.6g}), sigma {p['sigma']:.6g}{trunc}"

    def to_json(self) -> dict[str, Any]:
        return {"key": self.key, "dist": self.dist, **self.params}


def _parse_dist(source: str, key: str, spec: Any, sc: Scenario) -> Dist:
    where = f'vary."{key}"'
    if not isinstance(spec, dict) or "dist" not in spec:
        raise ScenarioError(source, where, spec, "must be a table { dist = \"...\", ... }; dists: "
                            + ", ".join(DIST_KEYS))
    dist = spec["dist"]
    if dist not in DIST_KEYS:
        raise ScenarioError(source, f"{where}.dist", dist, "must be one of " + ", ".join(f'"{d}"' for d in DIST_KEYS))
    allowed = DIST_KEYS[dist]
    for k in spec:
        if k != "dist" and k not in allowed:
            raise ScenarioError(source, f"{where}.{k}", spec[k], f"unknown key for dist = \"{dist}\"; allowed: "
                                + ", ".join(allowed))
    kspec = _key_spec(key, sc)
    try:
        nominal = _nominal(sc, key)
    except (KeyError, TypeError, ValueError):
        nominal = math.nan
    num = {k: _finite(source, f"{where}.{k}", v) for k, v in spec.items() if k not in ("dist", "values", "weights")}
    p: dict[str, Any] = {}

    def need(*names: str) -> None:
        for nm in names:
            if nm not in num:
                raise ScenarioError(source, where, spec, f"dist = \"{dist}\" needs {' and '.join(names)}")

    def check_bound(name: str, v: float) -> None:
        if kspec is not None and not _in_range(kspec, v):
            raise ScenarioError(source, f"{where}.{name}", v, f"{key} must be {_range_text(kspec)}; "
                                "the distribution must stay in that range")

    if key in INTEGER_KEYS and dist != "choice":
        raise ScenarioError(source, f"{where}.dist", dist, f"{key} is an integer: use dist = \"choice\" "
                            "with integer values")
    if dist == "uniform":
        if "rel" in num:
            if "low" in num or "high" in num:
                raise ScenarioError(source, where, spec, "give either rel or low and high")
            rel = num["rel"]
            if not rel > 0:
                raise ScenarioError(source, f"{where}.rel", rel, "must be > 0")
            if not math.isfinite(nominal) or nominal == 0:
                raise ScenarioError(source, f"{where}.rel", rel, f"the nominal {key} is 0, so rel gives no "
                                    "range; use low and high")
            a, b = nominal * (1 - rel), nominal * (1 + rel)
            p = {"low": min(a, b), "high": max(a, b), "rel": rel}
        else:
            need("low", "high")
            p = {"low": num["low"], "high": num["high"]}
        if not p["low"] < p["high"]:
            raise ScenarioError(source, f"{where}.high", p["high"], f"must be > low = {p['low']:g}")
        check_bound("low", p["low"])
        check_bound("high", p["high"])
    elif dist == "loguniform":
        need("low", "high")
        p = {"low": num["low"], "high": num["high"]}
        if not p["low"] > 0:
            raise ScenarioError(source, f"{where}.low", p["low"], "must be > 0 for a loguniform")
        if not p["low"] < p["high"]:
            raise ScenarioError(source, f"{where}.high", p["high"], f"must be > low = {p['low']:g}")
        check_bound("low", p["low"])
        check_bound("high", p["high"])
    elif dist == "choice":
        vals = spec.get("values")
        if not isinstance(vals, list) or not vals:
            raise ScenarioError(source, f"{where}.values", vals, "must be a non-empty list of numbers")
        values = [_finite(source, f"{where}.values[{i}]", v) for i, v in enumerate(vals)]
        for i, v in enumerate(values):
            if key in INTEGER_KEYS and not float(v).is_integer():
                raise ScenarioError(source, f"{where}.values[{i}]", v, f"{key} is an integer")
            check_bound(f"values[{i}]", v)
        w = spec.get("weights", [1.0] * len(values))
        if not isinstance(w, list) or len(w) != len(values):
            raise ScenarioError(source, f"{where}.weights", w, f"must be a list of {len(values)} numbers >= 0")
        weights = [_finite(source, f"{where}.weights[{i}]", x) for i, x in enumerate(w)]
        if any(x < 0 for x in weights) or not sum(weights) > 0:
            raise ScenarioError(source, f"{where}.weights", w, "must be numbers >= 0 with a positive sum")
        p = {"values": values, "weights": weights}
    elif dist == "normal":
        mean = num.get("mean", nominal)
        if not math.isfinite(mean):
            raise ScenarioError(source, where, spec, "needs a mean (the scenario has no nominal value here)")
        if "rel" in num and "std" in num:
            raise ScenarioError(source, where, spec, "give either std or rel (std = rel·|mean|)")
        if "rel" in num:
            std = num["rel"] * abs(mean)
        else:
            need("std")
            std = num["std"]
        if not std > 0:
            raise ScenarioError(source, f"{where}.{'rel' if 'rel' in num else 'std'}", num.get("rel", std),
                                "must give a standard deviation > 0")
        p = {"mean": mean, "std": std}
    elif dist == "lognormal":
        need("sigma")
        if ("mu" in num) == ("median" in num):
            raise ScenarioError(source, where, spec, "dist = \"lognormal\" needs sigma and one of mu "
                                "(mean of ln x) or median (= exp(mu))")
        if "median" in num and not num["median"] > 0:
            raise ScenarioError(source, f"{where}.median", num["median"], "must be > 0")
        if not num["sigma"] > 0:
            raise ScenarioError(source, f"{where}.sigma", num["sigma"], "must be > 0")
        mu = num["mu"] if "mu" in num else math.log(num["median"])
        p = {"mu": mu, "sigma": num["sigma"]}
    if dist in ("normal", "lognormal"):
        for bk in ("low", "high"):
            if bk in num:
                p[bk] = num[bk]
        if dist == "lognormal" and "low" in p and not p["low"] >= 0:
            raise ScenarioError(source, f"{where}.low", p["low"], "must be >= 0 for a lognormal")
        if "low" in p and "high" in p and not p["low"] < p["high"]:
            raise ScenarioError(source, f"{where}.high", p["high"], f"must be > low = {p['low']:g}")
        d = Dist(key, dist, p, nominal)
        # the truncation interval must hold some mass, and the result must stay in the key's range
        probe = d.ppf(np.array([1e-12, 0.5, 1 - 1e-12]))
        if not np.all(np.isfinite(probe)):
            raise ScenarioError(source, where, spec, "the truncation interval holds no probability mass")
        out = d.mass_outside(kspec)
        if kspec is not None and out > MASS_OUTSIDE:
            raise ScenarioError(source, where, spec, f"puts {out:.3g} of its mass outside the allowed range of "
                                f"{key} ({_range_text(kspec)}); truncate it with low/high")
        return d
    return Dist(key, dist, p, nominal)


def _flatten(d: Mapping[str, Any], prefix: str, is_leaf: Callable[[Any], bool]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict) and not is_leaf(v):
            out.update(_flatten(v, key, is_leaf))
        else:
            out[key] = v
    return out


def _deep_set(raw: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    d = raw
    for p in parts[:-1]:
        nxt = d.setdefault(p, {})
        if not isinstance(nxt, dict):
            d[p] = nxt = {}
        d = nxt
    d[parts[-1]] = value


def envelope_signals(sc: Scenario) -> list[str]:
    """Signals of the envelope plot, always kept: e for the servo; p1 and the first cylinder's
    x (the rod's z) for a circuit."""
    if sc.model == "circuit":
        return ["p1", "z" if "rod" in sc.resolved else "x_1"]
    return ["e"]


@dataclass
class StudySpec:
    """A validated study: everything needed to run it, resolved."""

    source: str
    name: str
    scenario: Scenario
    scenario_label: str
    n: int
    seed: int
    sampler: str
    controllers: list[str]
    vary: list[Dist]
    fixed: dict[str, Any]
    keep: str
    stride: int
    signals: list[str]
    envelope: int
    plots: bool
    chunk_size: int | None
    scenarios: dict[str, Scenario] = field(default_factory=dict)
    sensitivity: Any = None     # ehpy.gsa.Design: its design replaces the sampler
    tune: Any = None            # the raw [tune] table, read by ehpy.tuning
    _hash: str = ""

    @property
    def circuit(self) -> bool:
        return self.scenario.model == "circuit"

    @property
    def metric_names(self) -> list[str]:
        """The metric columns, in the core's order."""
        if self.circuit:
            from . import circuit
            return circuit.metric_names(self.scenario.resolved)
        return list(SERVO_METRICS)

    @property
    def envelope_signals(self) -> list[str]:
        return envelope_signals(self.scenario)

    @property
    def keys(self) -> list[str]:
        return [d.key for d in self.vary]

    @property
    def n_runs(self) -> int:
        return self.n * len(self.controllers)

    @property
    def grid_varied(self) -> bool:
        if self.circuit:  # a circuit batch varies no grid key (sim.t_skip only selects samples)
            return False
        return any(k.startswith(GRID_KEYS_PREFIX) or k == "controller.levant_order" for k in self.keys)

    @property
    def noisy(self) -> bool:
        if self.circuit:
            return False
        return self.scenario.get("noise.position_std") > 0 or "noise.position_std" in self.keys

    def run_texts(self, trajectories: bool) -> list[str]:
        """Scenario TOML per controller, as run (with trajectories: save_every × stride)."""
        out = []
        for c in self.controllers:
            sc = self.scenarios[c]
            if trajectories and self.stride > 1:
                sc = sc.replace(**{"sim.save_every": int(sc.get("sim.save_every")) * self.stride})
            out.append(sc.to_toml())
        return out

    def unit_samples(self) -> np.ndarray:
        if self.sensitivity is not None:
            return self.sensitivity.unit_design()
        return sample_unit(self.sampler, self.n, len(self.vary), self.seed)

    def samples(self) -> np.ndarray:
        """The (n, d) parameter values, sample by sample."""
        u = self.unit_samples()
        cols = [d.ppf(u[:, j]) for j, d in enumerate(self.vary)]
        return np.column_stack(cols).astype(np.float64) if cols else np.zeros((self.n, 0))

    def identity(self) -> dict[str, Any]:
        """Everything that decides the numbers (hashed into the manifest)."""
        from . import __version__
        return {"format": FORMAT, "ehpy": __version__, "n": self.n, "seed": self.seed, "sampler": self.sampler,
                "controllers": self.controllers, "vary": [d.to_json() for d in self.vary], "keep": self.keep,
                "stride": self.stride if self.keep == "trajectories" else None,
                "signals": self.signals if self.keep == "trajectories" else None,
                "scenarios": self.run_texts(self.keep == "trajectories"),
                **({"sensitivity": self.sensitivity.identity()} if self.sensitivity is not None else {})}

    def hash(self) -> str:
        if not self._hash:
            text = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"))
            self._hash = hashlib.sha256(text.encode()).hexdigest()
        return self._hash


def load_study(study: str | os.PathLike | Mapping[str, Any] | StudySpec, source: str | None = None) -> StudySpec:
    """Reads and validates a study: a file path, a built-in study name, or a dict of its contents."""
    if isinstance(study, StudySpec):
        return study
    base_dir = Path.cwd()
    name = "study"
    if isinstance(study, Mapping):
        raw = dict(study)
        source = source or "<study>"
    else:
        arg = os.fspath(study)
        p = Path(arg)
        if p.is_file():
            source, base_dir, name = source or arg, p.resolve().parent, p.stem
            try:
                text = p.read_text()
            except (OSError, UnicodeDecodeError) as e:
                raise ScenarioError(arg, "", "", f"cannot read: {e}") from None
        elif not arg.endswith(".toml") and arg in builtin_study_names():
            source, name = source or f"builtin:{arg}", arg
            text = resources.files("ehpy").joinpath("studies", f"{arg}.toml").read_text()
        else:
            raise ScenarioError(arg, "", "", "no such study file" + ("" if arg.endswith(".toml") else
                                "; built-in studies: " + ", ".join(builtin_study_names())))
        try:
            raw = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ScenarioError(source, "", "", f"TOML syntax error: {e}") from None
    return _parse_study(raw, source, base_dir, name)


def _parse_study(raw: Mapping[str, Any], source: str, base_dir: Path, name: str) -> StudySpec:
    for k in raw:
        if k not in TOP_KEYS:
            raise ScenarioError(source, k, raw[k], "unknown key; allowed: " + ", ".join(TOP_KEYS))
    # scenario
    sarg = raw.get("scenario", "paper")
    if not isinstance(sarg, str) or not sarg:
        raise ScenarioError(source, "scenario", sarg, "must be a built-in scenario name or a file path")
    cand = Path(sarg) if Path(sarg).is_absolute() else base_dir / sarg
    if cand.is_file() or sarg.endswith(".toml") or "/" in sarg:
        if not cand.is_file():
            raise ScenarioError(source, "scenario", sarg, f"no such scenario file ({cand})")
        sc = Scenario.load(cand)
        label = str(cand)
    else:
        if sarg not in builtin_names():
            raise ScenarioError(source, "scenario", sarg, "no such file or built-in scenario; built-in: "
                                + ", ".join(builtin_names()))
        sc = Scenario.builtin(sarg)
        label = f"builtin:{sarg}"
    circ = sc.model == "circuit"
    # fixed changes
    setv = raw.get("set", {})
    if not isinstance(setv, dict):
        raise ScenarioError(source, "set", setv, "must be a table of dotted scenario keys")
    fixed = _flatten(setv, "", lambda v: "t" in v)
    if fixed:
        if circ:  # replace() knows the indexed keys, cylinder[i].k
            sc = Scenario(sc.raw, f"{source} [set]").replace(**fixed)
        else:
            sraw = copy.deepcopy(sc.raw)
            for k, v in fixed.items():
                _deep_set(sraw, k, v)
            sc = Scenario(sraw, f"{source} [set]")
        label += " + [set] " + ", ".join(f"{k} = {v!r}" for k, v in fixed.items())
    n = _int(source, "n", raw.get("n", 100), 1)
    seed = _int(source, "seed", raw.get("seed", 0), 0, 2 ** 63)
    sampler = raw.get("sampler", "random")
    if sampler not in SAMPLERS:
        raise ScenarioError(source, "sampler", sampler, "must be one of " + ", ".join(f'"{s}"' for s in SAMPLERS))
    if circ and "controllers" in raw:
        raise ScenarioError(source, "controllers", raw["controllers"], "a circuit scenario has no controller; "
                            "remove controllers")
    # a circuit study runs one "controller" named after the model, so that its table has the
    # servo study's columns and every per-controller step (chunks, bands, plots) applies as is
    ctl = raw.get("controllers", [sc.model if circ else sc.get("controller.kind")])
    if isinstance(ctl, str):
        ctl = [ctl]
    if not isinstance(ctl, list) or not ctl or not all(isinstance(c, str) for c in ctl):
        raise ScenarioError(source, "controllers", ctl, "must be a non-empty list of: " + ", ".join(CONTROLLERS))
    for c in ([] if circ else ctl):
        if c not in CONTROLLERS:
            raise ScenarioError(source, "controllers", c, "must be one of " + ", ".join(f'"{x}"' for x in CONTROLLERS))
    if len(set(ctl)) != len(ctl):
        raise ScenarioError(source, "controllers", ctl, "must not repeat a controller")
    chunk = raw.get("chunk_size")
    chunk = None if chunk is None else _int(source, "chunk_size", chunk, 1)
    # output
    out = raw.get("output", {})
    if not isinstance(out, dict):
        raise ScenarioError(source, "output", out, "must be a table")
    for k in out:
        if k not in OUTPUT_KEYS:
            raise ScenarioError(source, f"output.{k}", out[k], "unknown key; allowed: " + ", ".join(OUTPUT_KEYS))
    keep = out.get("keep", "metrics")
    if keep not in KEEP:
        raise ScenarioError(source, "output.keep", keep, 'must be "metrics" or "trajectories"')
    saved = round(sc.get("sim.t_end") / sc.get("sim.dt")) // int(sc.get("sim.save_every"))
    stride = _int(source, "output.stride", out.get("stride", max(1, math.ceil(saved / DEFAULT_POINTS))), 1)
    if circ:
        from . import circuit
        all_signals = circuit.signal_names(sc.resolved)
    else:
        all_signals = list(SERVO_SIGNALS)
    first = envelope_signals(sc)
    sig = out.get("signals", first if circ else list(DEFAULT_SIGNALS))
    if not isinstance(sig, list) or not all(isinstance(s, str) for s in sig):
        raise ScenarioError(source, "output.signals", sig, "must be a list of: " + ", ".join(all_signals))
    for s in sig:
        if s not in all_signals:
            raise ScenarioError(source, "output.signals", s, "no such signal; signals: " + ", ".join(all_signals))
    signals = first + [s for s in dict.fromkeys(sig) if s not in first]
    envelope = _int(source, "output.envelope", out.get("envelope", DEFAULT_ENVELOPE), 0)
    plots = out.get("plots", True)
    if not isinstance(plots, bool):
        raise ScenarioError(source, "output.plots", plots, "must be true or false")
    # varied keys
    vary_raw = raw.get("vary", {})
    if not isinstance(vary_raw, dict):
        raise ScenarioError(source, "vary", vary_raw, "must be a table of dotted scenario keys")
    flat = _flatten(vary_raw, "", lambda v: "dist" in v)
    if circ:
        from . import circuit
        keys = circuit.batch_keys(sc.resolved)
        numeric, listed = set(keys), keys
    else:
        numeric = set(_core.SERVO_NUMERIC_KEYS)
        listed = sorted(numeric - {"noise.seed"})
    vary = []
    for key, spec in flat.items():
        if key not in numeric:
            raise ScenarioError(source, f'vary."{key}"', spec, f"not a numeric {'circuit' if circ else 'scenario'} "
                                "key; numeric keys: " + ", ".join(listed))
        if key == "noise.seed":
            raise ScenarioError(source, f'vary."{key}"', spec, "the study sets noise.seed per sample "
                                "(from the study seed); vary another key")
        if key in fixed:
            raise ScenarioError(source, f'vary."{key}"', spec, "is also fixed in [set]; keep one")
        if keep == "trajectories" and not circ and (key.startswith(GRID_KEYS_PREFIX)
                                                    or key == "controller.levant_order"):
            raise ScenarioError(source, f'vary."{key}"', spec, 'changes the time grid, so it can only vary '
                                'with [output] keep = "metrics"')
        vary.append(_parse_dist(source, key, spec, sc))
    spec_ = StudySpec(source=source, name=name, scenario=sc, scenario_label=label, n=n, seed=seed, sampler=sampler,
                      controllers=list(ctl), vary=vary, fixed=fixed, keep=keep, stride=stride, signals=signals,
                      envelope=envelope, plots=plots, chunk_size=chunk)
    for c in ctl:
        spec_.scenarios[c] = sc if circ else sc.replace(**{"controller.kind": c})
    spec_.tune = raw.get("tune")
    if "sensitivity" in raw:  # hook: the method's design replaces the sampler (spec_.n becomes its rows)
        from . import gsa
        gsa.attach(spec_, raw["sensitivity"])
    if n * max(1, len(vary)) * 8 * 4 > _available_bytes():
        raise ScenarioError(source, "n", n, "the samples alone would not fit in memory")
    if keep == "trajectories":
        t_pts = saved // stride + 1
        need = spec_.n_runs * t_pts * 8
        if need > 0.5 * _available_bytes():
            raise ScenarioError(source, "output.stride", stride, f"one kept signal of all runs would need "
                                f"{need / 1e9:.2f} GB; raise output.stride or keep metrics")
    return spec_


# ----------------------------------------------------------------------------------------------
# sampling


def _qmc(cls: Any, d: int, seed: int) -> Any:
    rng = np.random.default_rng(seed)
    try:
        return cls(d, scramble=True, rng=rng)
    except TypeError:  # SciPy < 1.15
        return cls(d, scramble=True, seed=rng)


def sample_unit(sampler: str, n: int, d: int, seed: int) -> np.ndarray:
    """n points in the open unit cube (0, 1)^d: "random" (PCG64), "lhs" (Latin hypercube,
    one point per 1/n stratum in every dimension) or "sobol" (scrambled Sobol'), seeded."""
    if d == 0:
        return np.zeros((n, 0))
    if sampler == "random":
        u = np.random.default_rng(seed).random((n, d))
    elif sampler == "lhs":
        from scipy.stats import qmc
        u = _qmc(qmc.LatinHypercube, d, seed).random(n)
    elif sampler == "sobol":
        from scipy.stats import qmc
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # balance needs n = 2^k; any n is still valid
            u = _qmc(qmc.Sobol, d, seed).random(n)
    else:
        raise ValueError(f"sampler = {sampler!r}: must be one of {SAMPLERS}")
    return np.clip(u, 2.0 ** -53, 1.0 - 2.0 ** -53)


def noise_seeds(seed: int, samples: np.ndarray) -> np.ndarray:
    """Per-sample noise seeds (splitmix64 of the study seed and the sample index, 52 bits so
    they are exact as floats); the same sample gets the same seed under every controller."""
    with np.errstate(over="ignore"):
        x = np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15) ^ np.asarray(samples, dtype=np.uint64)
        z = x + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(12)).astype(np.float64)


# ----------------------------------------------------------------------------------------------
# one chunk (module level, so Dask can pickle it)


def run_chunk(scenarios: Sequence[str], keys: Sequence[str], values: np.ndarray, seeds: np.ndarray, first: int,
              trajectories: bool = False, signals: Sequence[str] = (), threads: int | None = None,
              progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Runs samples ``first .. first + len(seeds)`` under each scenario (one per controller).

    ``values`` is (m, d) for ``keys``; ``seeds`` the m per-sample noise seeds. Returns
    ``metrics`` (C, m, n_metrics), and with ``trajectories`` ``t`` and ``traj`` {signal: (C, m, T)}.
    On a Dask worker ``threads=None`` means that worker's thread count."""
    if threads is None:
        threads = _worker_threads()
    from . import circuit
    over: dict[str, np.ndarray] = {k: np.ascontiguousarray(values[:, j]) for j, k in enumerate(keys)}
    m = len(seeds)
    metrics: np.ndarray = np.empty((0, 0, 0))  # sized by the first scenario's metrics
    traj: dict[str, np.ndarray] = {}
    t = None
    for c, text in enumerate(scenarios):
        sc = Scenario.loads(text, "<study chunk>")
        circ = sc.model == "circuit"
        if not circ:  # a circuit has no noise
            over["noise.seed"] = np.asarray(seeds, dtype=np.float64)
        names = circuit.metric_names(sc.resolved) if circ else SERVO_METRICS
        if c == 0:
            metrics = np.empty((len(scenarios), m, len(names)))
        cb: Callable[[int], None] | bool = False
        if progress is not None:
            cb = functools.partial(_offset_progress, progress, c * m)
        b = simulate_batch(sc, over, keep="trajectories" if trajectories else "metrics", threads=threads,
                           progress=cb, first_index=int(first))
        for i, name in enumerate(names):
            metrics[c, :, i] = b.metrics[name]
        if trajectories:
            t = b.t
            for s in signals:
                v = circuit.signal(b.trajectories, s) if circ else b.trajectories[s]
                traj.setdefault(s, np.empty((len(scenarios), m, len(t))))[c] = v
    return {"first": first, "metrics": metrics, "t": t, "traj": traj}


def _offset_progress(report: Callable[[int], None], base: int, done: int) -> None:
    report(base + done)


def _worker_threads() -> int | None:
    try:
        from distributed import get_worker
        w = get_worker()
    except (ImportError, ValueError):
        return None
    st = getattr(w, "state", None)
    return int(getattr(st, "nthreads", None) or getattr(w, "nthreads", 1) or 1)


# ----------------------------------------------------------------------------------------------
# running a study


@dataclass
class StudyPaths:
    dir: Path
    manifest: Path
    metrics: Path
    summary: Path
    trajectories: Path | None = None
    envelope: Path | None = None
    plots: list[Path] = field(default_factory=list)

    def __str__(self) -> str:
        return str(self.dir)


class Study:
    """A finished study: ``metrics`` (pandas DataFrame, one row per sample × controller),
    ``summary`` (the text of summary.md), ``out`` (paths written), ``spec`` (the validated study)."""

    def __init__(self, spec: StudySpec, metrics: Any, summary: str, out: StudyPaths, runs: int, elapsed: float):
        self.spec, self.metrics, self.summary, self.out = spec, metrics, summary, out
        self.runs_this_call, self.elapsed = runs, elapsed

    def trajectories(self) -> dict[str, np.ndarray]:
        """The kept trajectories (keep = "trajectories"): t, sample, controller and each signal."""
        if self.out.trajectories is None:
            raise ValueError('this study kept metrics only ([output] keep = "metrics")')
        with np.load(self.out.trajectories) as z:
            return {k: z[k] for k in z.files}

    def __repr__(self) -> str:
        return f"Study({self.spec.name!r}, rows={len(self.metrics)}, out={str(self.out.dir)!r})"


_CHUNK_RE = re.compile(r"^rows-(\d{9})-(\d{9})\.parquet$")


def _chunk_name(a: int, b: int, ext: str) -> str:
    return f"{'rows' if ext == 'parquet' else 'traj'}-{a:09d}-{b:09d}.{ext}"


def _chunk_frame(spec: StudySpec, first: int, values: np.ndarray, metrics: np.ndarray) -> Any:
    """Rows of one chunk, sample-major: (sample, controller) for each sample, each controller."""
    import pandas as pd
    C, m, _ = metrics.shape
    cols: dict[str, Any] = {"sample": np.repeat(np.arange(first, first + m, dtype=np.int64), C),
                            "controller": np.tile(np.array(spec.controllers, dtype=object), m)}
    for j, k in enumerate(spec.keys):
        cols[k] = np.repeat(values[:, j], C)
    flat = metrics.transpose(1, 0, 2).reshape(m * C, -1)
    for i, name in enumerate(spec.metric_names):
        cols[name] = flat[:, i].astype(np.int64) if name == "status" else flat[:, i]
    df = pd.DataFrame(cols)
    df["controller"] = df["controller"].astype(str)
    return df


def _write_npz(path: Path, arrays: Mapping[str, Any]) -> None:
    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    atomic_write(path, write)


@contextlib.contextmanager
def _sigint_deferred() -> Iterator[None]:
    """Holds Ctrl-C while a finished chunk is written (milliseconds), then raises it, so what
    finished is on disk. Only in the main thread with Python's default handler."""
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield
        return
    hit: list[Any] = []
    old = signal.signal(signal.SIGINT, lambda *a: hit.append(a))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
    if hit:
        raise KeyboardInterrupt


def _write_chunk(spec: StudySpec, chunks: Path, res: Mapping[str, Any], values: np.ndarray) -> None:
    with _sigint_deferred():
        _write_chunk_files(spec, chunks, res, values)


def _write_chunk_files(spec: StudySpec, chunks: Path, res: Mapping[str, Any], values: np.ndarray) -> None:
    first = int(res["first"])
    m = res["metrics"].shape[1]
    if spec.keep == "trajectories":
        arrays = {"t": res["t"]}
        for s, a in res["traj"].items():
            arrays[s] = a.transpose(1, 0, 2).reshape(m * len(spec.controllers), -1)
        _write_npz(chunks / _chunk_name(first, first + m, "npz"), arrays)
    df = _chunk_frame(spec, first, values, res["metrics"])
    atomic_write(chunks / _chunk_name(first, first + m, "parquet"), lambda tmp: df.to_parquet(tmp, index=False))


def _done_ranges(chunks: Path, n: int, keep: str) -> list[tuple[int, int]]:
    done = []
    if chunks.is_dir():
        for p in chunks.iterdir():
            mt = _CHUNK_RE.match(p.name)
            if not mt:
                continue
            a, b = int(mt.group(1)), int(mt.group(2))
            if not (0 <= a < b <= n) or (keep == "trajectories" and not (chunks / _chunk_name(a, b, "npz")).is_file()):
                continue
            done.append((a, b))
    done.sort()
    out: list[tuple[int, int]] = []
    for a, b in done:  # overlapping leftovers (never written by one study) are ignored
        if not out or a >= out[-1][1]:
            out.append((a, b))
    return out


def _pending(done: Sequence[tuple[int, int]], n: int, chunk: int) -> list[tuple[int, int]]:
    """Chunks still to run: the gaps of [0, n), cut at multiples of `chunk`."""
    todo, pos = [], 0
    for a, b in list(done) + [(n, n)]:
        s = pos
        while s < a:
            e = min(a, (s // chunk + 1) * chunk)
            todo.append((s, e))
            s = e
        pos = max(pos, b)
    return todo


def default_out(spec: StudySpec) -> Path:
    return Path("ehpy-results") / f"montecarlo-{spec.name}"


def _read_manifest(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}


def _write_manifest(path: Path, data: Mapping[str, Any]) -> None:
    text = json.dumps(data, indent=1, sort_keys=True)
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


class _Bar:
    def __init__(self, enabled: bool, total: int, initial: int, desc: str = "montecarlo"):
        self.bar = None
        if enabled:
            from tqdm.auto import tqdm
            self.bar = tqdm(total=total, initial=initial, unit="run", disable=None, dynamic_ncols=True,
                            desc=desc)
        self.base = initial

    def set(self, done_in_current: int) -> None:
        if self.bar is not None:
            self.bar.update(self.base + done_in_current - self.bar.n)

    def commit(self, runs: int) -> None:
        self.base += runs
        self.set(0)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _get_client(client: Any) -> tuple[Any, bool]:
    if client is None:
        return None, False
    if isinstance(client, str):
        try:
            from distributed import Client
        except ImportError:
            raise ScenarioError("--scheduler", "", client, "needs dask[distributed]: pip install 'ehpy[dask]'") \
                from None
        try:
            return Client(client, timeout="10s"), True
        except (OSError, TimeoutError) as e:
            raise ScenarioError("--scheduler", "", client, f"cannot connect: {e}") from None
    return client, False


def run_study(study: Any, out: str | os.PathLike | None = None, client: Any = None, progress: bool = True,
              threads: int | None = None, resume: bool = False, chunk_size: int | None = None) -> Study:
    """Runs a Monte-Carlo study (a file, a built-in study name, a dict or a StudySpec) to DIR.

    ``client`` is a ``distributed.Client`` or a scheduler address: chunks then run as tasks on
    the cluster (each worker using its own thread count unless ``threads`` is given), with the
    same numbers as a local run. ``resume=True`` completes an interrupted study in ``out``
    without redoing finished chunks, and refuses a different study. Everything is validated
    before any run starts. Returns a :class:`Study`."""
    t0 = time.perf_counter()
    spec = load_study(study)
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ScenarioError("--threads", "", threads, "must be an integer >= 1")
    if chunk_size is not None and (isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1):
        raise ScenarioError("--chunk-size", "", chunk_size, "must be an integer >= 1")
    cl, own = _get_client(client)
    try:
        return _start(spec, out, cl, progress, threads, resume, chunk_size, t0)
    finally:
        if own:
            cl.close()


def _start(spec: StudySpec, out: str | os.PathLike | None, cl: Any, progress: bool, threads: int | None,
           resume: bool, chunk_size: int | None, t0: float) -> Study:
    outdir = Path(out) if out is not None else default_out(spec)
    paths = StudyPaths(dir=outdir, manifest=outdir / "study.json", metrics=outdir / "metrics.parquet",
                       summary=outdir / "summary.md")
    chunks = outdir / "chunks"
    digest = spec.hash()
    manifest = _read_manifest(paths.manifest)
    if manifest is not None:
        if not resume:
            raise ScenarioError(str(outdir), "", "", "already holds a study; pass --resume to complete it, "
                                "or choose another --out")
        if manifest.get("hash") != digest:
            raise ScenarioError(spec.source, "--out", str(outdir), f"holds a different study "
                                f"({manifest.get('source', '?')}); choose another --out")
    # any chunk size gives the same numbers: run i's noise comes from (seed, global index i)
    chunk = chunk_size or spec.chunk_size or DEFAULT_CHUNK
    complete = bool(manifest and manifest.get("complete")) and paths.metrics.is_file()
    if manifest is None:
        if chunks.is_dir():
            shutil.rmtree(chunks)  # leftovers without a manifest cannot be trusted
        _write_manifest(paths.manifest, _manifest(spec, digest, chunk, complete=False))
    values = spec.samples()
    import pyarrow.parquet  # noqa: F401  (imported now, so a chunk's write takes milliseconds)
    return _run(spec, paths, chunks, values, digest, chunk, complete, cl, threads, progress, t0)


def _run(spec: StudySpec, paths: StudyPaths, chunks: Path, values: np.ndarray, digest: str, chunk: int,
         complete: bool, cl: Any, threads: int | None, progress: bool, t0: float) -> Study:
    runs = 0
    if not complete:
        chunks.mkdir(parents=True, exist_ok=True)
        done = _done_ranges(chunks, spec.n, spec.keep)
        todo = _pending(done, spec.n, chunk)
        n_done = sum(b - a for a, b in done) * len(spec.controllers)
        bar = _Bar(progress, spec.n_runs, n_done)
        try:
            runs = _run_chunks(spec, todo, values, chunks, cl, threads, bar)
        finally:
            bar.close()
        df = _combine(spec, chunks, paths)
        _write_manifest(paths.manifest, _manifest(spec, digest, chunk, complete=True))
        shutil.rmtree(chunks, ignore_errors=True)
    else:
        import pandas as pd
        df = pd.read_parquet(paths.metrics)
    if spec.keep == "trajectories":
        paths.trajectories = paths.dir / "trajectories.npz"
    envelope = _envelope(spec, values, paths, cl, threads, progress)
    summary = summarize(df, spec, envelope_note=envelope.get("note"))
    atomic_write(paths.summary, lambda tmp: Path(tmp).write_text(summary))
    if spec.plots:
        from . import study_plots
        paths.plots = study_plots.plot_all(df, spec, envelope, paths.dir)
    if spec.sensitivity is not None:  # hook: indices from the finished metric table
        from . import gsa
        gsa.after_study(df, spec, paths)
    return Study(spec, df, summary, paths, runs, time.perf_counter() - t0)


def _manifest(spec: StudySpec, digest: str, chunk: int, complete: bool) -> dict[str, Any]:
    return {"format": FORMAT, "hash": digest, "source": spec.source, "name": spec.name, "n": spec.n,
            "controllers": spec.controllers, "runs": spec.n_runs, "chunk_size": chunk, "complete": complete,
            "study": spec.identity()}


def _run_chunks(spec: StudySpec, todo: Sequence[tuple[int, int]], values: np.ndarray, chunks: Path, cl: Any,
                threads: int | None, bar: _Bar) -> int:
    if not todo:
        return 0
    traj = spec.keep == "trajectories"
    texts = spec.run_texts(traj)
    seeds = noise_seeds(spec.seed, np.arange(spec.n))
    C = len(spec.controllers)
    runs = 0
    if cl is None:
        for a, b in todo:
            res = run_chunk(texts, spec.keys, values[a:b], seeds[a:b], a, traj, spec.signals, threads, bar.set)
            _write_chunk(spec, chunks, res, values[a:b])
            runs += (b - a) * C
            bar.commit((b - a) * C)
        return runs
    from distributed import as_completed
    futures = []
    try:
        for a, b in todo:
            futures.append(cl.submit(run_chunk, texts, spec.keys, values[a:b], seeds[a:b], a, traj,
                                     spec.signals, threads, pure=False))
        for fut in as_completed(futures):
            res = fut.result()
            a = int(res["first"])
            b = a + res["metrics"].shape[1]
            _write_chunk(spec, chunks, res, values[a:b])
            runs += (b - a) * C
            bar.commit((b - a) * C)
            fut.release()
    except BaseException:
        for f in futures:
            f.cancel()
        raise
    return runs


def _combine(spec: StudySpec, chunks: Path, paths: StudyPaths) -> Any:
    import pandas as pd
    done = _done_ranges(chunks, spec.n, spec.keep)
    pos = 0
    for a, b in done:
        if a != pos:
            break
        pos = b
    if pos != spec.n:
        raise RuntimeError(f"{chunks}: chunks do not cover samples 0..{spec.n}")
    frames = [pd.read_parquet(chunks / _chunk_name(a, b, "parquet")) for a, b in done]
    df = pd.concat(frames, ignore_index=True)
    atomic_write(paths.metrics, lambda tmp: df.to_parquet(tmp, index=False))
    if spec.keep == "trajectories":
        _combine_traj(spec, chunks, done, paths.dir / "trajectories.npz", df)
    return df


def _combine_traj(spec: StudySpec, chunks: Path, done: Sequence[tuple[int, int]], path: Path, df: Any) -> None:
    """trajectories.npz: t, sample, controller and each signal (rows × T), one signal in memory at a time."""
    import zipfile
    files = [chunks / _chunk_name(a, b, "npz") for a, b in done]
    with np.load(files[0]) as z:
        t = z["t"]

    def write(tmp: str) -> None:
        with zipfile.ZipFile(tmp, mode="w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            def put(name: str, arr: np.ndarray) -> None:
                with zf.open(name + ".npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.ascontiguousarray(arr), allow_pickle=False)
            put("t", t)
            put("sample", df["sample"].to_numpy())
            put("controller", df["controller"].to_numpy().astype(str))
            for s in spec.signals:
                parts = []
                for p in files:
                    with np.load(p) as z:
                        parts.append(z[s])
                put(s, np.concatenate(parts, axis=0))
    atomic_write(path, write)


def _envelope(spec: StudySpec, values: np.ndarray, paths: StudyPaths, cl: Any, threads: int | None,
              progress: bool) -> dict[str, Any]:
    """Percentile bands over time per controller of e(t) (servo) or of p1(t) and x_1(t) (circuit,
    :func:`envelope_signals`): from the kept trajectories, or (keep = "metrics") from an extra
    trajectory batch of the first `envelope` samples (cached in envelope.npz)."""
    qs = (5, 25, 50, 75, 95)
    sigs = spec.envelope_signals
    if spec.keep == "trajectories":
        with np.load(paths.dir / "trajectories.npz") as z:
            t, ctl, ys = z["t"], z["controller"], {s: z[s] for s in sigs}
        import pandas as pd
        ok = pd.read_parquet(paths.metrics, columns=["status"])["status"].to_numpy() == 0
        return _bands(spec, t, ctl, ys, ok, qs, f"all {spec.n} samples")
    what = "error envelope" if not spec.circuit else "envelope"
    if not spec.envelope:
        return {"note": f"no {what} ([output] envelope = 0)"}
    if spec.grid_varied:
        return {"note": f"no {what}: the study varies a key that changes the time grid"}
    m = min(spec.envelope, spec.n)
    path = paths.dir / "envelope.npz"
    ident = hashlib.sha256((spec.hash() + f"/{m}/{spec.stride}").encode()).hexdigest()
    if path.is_file():
        with np.load(path) as z:
            if str(z["id"]) == ident and all(s in z.files for s in sigs):
                paths.envelope = path
                return _bands(spec, z["t"], z["controller"], {s: z[s] for s in sigs}, z["status"] == 0, qs,
                              f"the first {m} samples")
    texts = spec.run_texts(True)
    seeds = noise_seeds(spec.seed, np.arange(m))
    bar = _Bar(progress, m * len(spec.controllers), 0, "envelope")
    try:
        if cl is None:
            res = run_chunk(texts, spec.keys, values[:m], seeds, 0, True, sigs, threads, bar.set)
        else:
            res = cl.submit(run_chunk, texts, spec.keys, values[:m], seeds, 0, True, sigs, threads,
                            pure=False).result()
    finally:
        bar.close()
    C = len(spec.controllers)
    ys = {s: res["traj"][s].transpose(1, 0, 2).reshape(m * C, -1) for s in sigs}
    ctl = np.tile(np.array(spec.controllers), m)
    status = res["metrics"].transpose(1, 0, 2).reshape(m * C, -1)[:, spec.metric_names.index("status")]
    _write_npz(path, {"id": np.str_(ident), "t": res["t"], "controller": ctl, "status": status, **ys})
    paths.envelope = path
    return _bands(spec, res["t"], ctl, ys, status == 0, qs, f"the first {m} samples (re-run with trajectories)")


def _bands(spec: StudySpec, t: np.ndarray, ctl: np.ndarray, ys: Mapping[str, np.ndarray], ok: np.ndarray,
           qs: Sequence[int], what: str) -> dict[str, Any]:
    """``signals``: {signal: {controller: percentiles (len(qs), T)}}; ``bands``: those of the first
    signal (e for the servo)."""
    per: dict[str, dict[str, np.ndarray]] = {}
    for s, y in ys.items():
        per[s] = {}
        for c in spec.controllers:
            sel = (ctl == c) & ok
            if sel.any():
                per[s][c] = np.percentile(y[sel], qs, axis=0)
    first = spec.envelope_signals[0]
    note = (f"error envelope (envelope.png) from {what}" if not spec.circuit else
            f"envelope of {', '.join(ys)} (envelope.png) from {what}")
    return {"t": t, "q": tuple(qs), "bands": per[first], "signals": per, "what": what, "note": note}


# ----------------------------------------------------------------------------------------------
# summary


SUMMARY_METRICS = [m for m in SERVO_METRICS if m not in ("status", "t_stop")]
STATUS_NAMES = {1: "non-finite", 2: "pressure range", 3: "invalid", 4: "cancelled"}


def _g(x: float) -> str:
    return "—" if not np.isfinite(x) else f"{x:.4g}"


CIRCUIT_STATUS_NAMES = {1: "non-finite", 2: "chamber volume 0", 3: "invalid", 4: "cancelled"}


def _varied_lines(spec: StudySpec, nothing: str) -> list[str]:
    if not spec.vary:
        return [f"- varied: {nothing}"]
    return ["- varied:", *(f"  - `{d.key}`: {d.describe()}" for d in spec.vary)]


def _circuit_summary(df: Any, spec: StudySpec, envelope_note: str | None) -> str:
    """summary.md of a circuit study: failures and p5/p50/p95 of every circuit metric."""
    L: list[str] = [f"# Monte-Carlo study: {spec.name}", ""]
    L.append(f"- study: `{spec.source}`")
    L.append(f"- scenario: `{spec.scenario_label}` (circuit, {len(spec.scenario.resolved['cylinder'])} cylinders"
             + (", rod" if "rod" in spec.scenario.resolved else "") + ")")
    L.append(f"- {spec.n} samples ({spec.sampler}, seed {spec.seed}) = {spec.n_runs} runs")
    L += _varied_lines(spec, "nothing")
    L.append(f"- metrics over t ≥ {spec.scenario.get('sim.t_skip'):g} s of {spec.scenario.get('sim.t_end'):g} s; "
             "percentiles over the runs with status 0")
    if envelope_note:
        L.append(f"- {envelope_note}")
    st = df["status"].to_numpy()
    bad = int((st != 0).sum())
    L += ["", "## Failures", "", "| runs | failed | rate | "
          + " | ".join(f"status {k} ({v})" for k, v in CIRCUIT_STATUS_NAMES.items()) + " |",
          "|---:|---:|---:|" + "---:|" * len(CIRCUIT_STATUS_NAMES),
          f"| {len(st)} | {bad} | {100 * bad / max(1, len(st)):.1f} % | "
          + " | ".join(str(int((st == k).sum())) for k in CIRCUIT_STATUS_NAMES) + " |"]
    L += ["", "## Metrics", "", "| metric | p5 | p50 | p95 |", "|---|---:|---:|---:|"]
    ok = df[df["status"] == 0]
    for m in spec.metric_names:
        if m in ("status", "t_stop"):
            continue
        v = ok[m].to_numpy(dtype=float)
        v = v[np.isfinite(v)]
        cells = [_g(x) for x in np.percentile(v, (5, 50, 95))] if len(v) else ["—"] * 3
        L.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(L) + "\n"


def summarize(df: Any, spec: StudySpec, envelope_note: str | None = None) -> str:
    """The text of summary.md: per controller percentiles and failure rate, paired comparisons
    (a circuit study: percentiles of the circuit metrics and the failure rate)."""
    if spec.circuit:
        return _circuit_summary(df, spec, envelope_note)
    L: list[str] = [f"# Monte-Carlo study: {spec.name}", ""]
    L.append(f"- study: `{spec.source}`")
    L.append(f"- scenario: `{spec.scenario_label}`")
    L.append(f"- {spec.n} samples ({spec.sampler}, seed {spec.seed}) × {len(spec.controllers)} controllers "
             f"({', '.join(spec.controllers)}) = {spec.n_runs} runs, paired (same parameters, same noise seed)")
    L += _varied_lines(spec, "nothing (noise seeds only)")
    t_skip = spec.scenario.get("sim.t_skip")
    L.append(f"- metrics over t ≥ {t_skip:g} s of {spec.scenario.get('sim.t_end'):g} s; percentiles over the "
             "runs with status 0")
    if envelope_note:
        L.append(f"- {envelope_note}")
    L += ["", "## Failures", "", "| controller | runs | failed | rate | "
          + " | ".join(f"status {k} ({v})" for k, v in STATUS_NAMES.items()) + " |",
          "|---|---:|---:|---:|" + "---:|" * len(STATUS_NAMES)]
    for c in spec.controllers:
        st = df.loc[df["controller"] == c, "status"].to_numpy()
        bad = int((st != 0).sum())
        L.append(f"| {c} | {len(st)} | {bad} | {100 * bad / max(1, len(st)):.1f} % | "
                 + " | ".join(str(int((st == k).sum())) for k in STATUS_NAMES) + " |")
    L += ["", "## Metrics (p5 / p50 / p95)", "", "| metric | " + " | ".join(spec.controllers) + " |",
          "|---|" + "---|" * len(spec.controllers)]
    ok = {c: df[(df["controller"] == c) & (df["status"] == 0)] for c in spec.controllers}
    for m in SUMMARY_METRICS:
        cells = []
        for c in spec.controllers:
            v = ok[c][m].to_numpy(dtype=float)
            v = v[np.isfinite(v)]
            cells.append(" / ".join(_g(x) for x in np.percentile(v, (5, 50, 95))) if len(v) else "—")
        L.append(f"| {m} | " + " | ".join(cells) + " |")
    if len(spec.controllers) > 1:
        a = spec.controllers[0]
        L += ["", f"## Paired comparison against {a} (A)", "",
              ("Per sample, the ratio metric(B)/metric(A) over the samples where both runs succeeded; "
              "ratio > 1 means A is better."), ""]
        L += ["| B | metric | samples | median B/A | p95 B/A | A better | only A failed | only B failed |",
              "|---|---|---:|---:|---:|---:|---:|---:|"]
        piv = df.pivot(index="sample", columns="controller")
        for b in spec.controllers[1:]:
            sa, sb = piv["status"][a].to_numpy(), piv["status"][b].to_numpy()
            both = (sa == 0) & (sb == 0)
            for m in ("rmse_e", "max_abs_e", "rms_u"):
                va, vb = piv[m][a].to_numpy(dtype=float)[both], piv[m][b].to_numpy(dtype=float)[both]
                with np.errstate(divide="ignore", invalid="ignore"):
                    r = vb / va
                r = r[np.isfinite(r)]
                med, p95 = (np.percentile(r, (50, 95)) if len(r) else (np.nan, np.nan))
                better = float(np.mean(va < vb)) if both.any() else np.nan
                L.append(f"| {b} | {m} | {int(both.sum())} | {_g(med)} | {_g(p95)} | "
                         f"{'—' if not np.isfinite(better) else f'{100 * better:.1f} %'} | "
                         f"{int(((sa != 0) & (sb == 0)).sum())} | {int(((sa == 0) & (sb != 0)).sum())} |")
    return "\n".join(L) + "\n"


# ----------------------------------------------------------------------------------------------
# command line


def add_montecarlo_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Adds ``montecarlo STUDY.toml [--out DIR] [--threads N] [--scheduler ADDRESS] [--resume]
    [--chunk-size N]`` to an argparse subparsers object."""
    p = subparsers.add_parser(
        "montecarlo", help="run a Monte-Carlo study (SPEC §8.6)",
        description="Runs a Monte-Carlo study file (or a built-in study: " + ", ".join(builtin_study_names())
        + ") and writes metrics.parquet, summary.md and plots to DIR.")
    p.add_argument("study", metavar="STUDY.toml", help="study file or built-in study name")
    p.add_argument("--out", metavar="DIR", help="output directory (default ehpy-results/montecarlo-NAME)")
    p.add_argument("--threads", type=int, metavar="N", help="threads (default: all cores; with --scheduler: "
                   "each worker's own)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run the chunks on a Dask distributed scheduler")
    p.add_argument("--resume", action="store_true", help="complete an interrupted study in DIR")
    p.add_argument("--chunk-size", type=int, metavar="N", dest="chunk_size", help="samples per chunk")
    p.set_defaults(func=cmd_montecarlo)
    return p


def cmd_montecarlo(args: argparse.Namespace) -> int:
    """Runs ``ehpy montecarlo``; ScenarioError and KeyboardInterrupt propagate to main()."""
    st = run_study(args.study, out=args.out, client=args.scheduler, progress=True, threads=args.threads,
                   resume=args.resume, chunk_size=args.chunk_size)
    rate = st.runs_this_call / st.elapsed if st.elapsed > 0 else float("nan")
    print(f"{st.spec.name}: {st.spec.n_runs} runs ({st.runs_this_call} run now) in {st.elapsed:.1f} s"
          + (f", {rate:.0f} runs/s" if st.runs_this_call else ""))
    failed = int((st.metrics["status"] != 0).sum())
    print(f"failed runs: {failed} of {len(st.metrics)}")
    print(f"metrics:  {st.out.metrics}")
    print(f"summary:  {st.out.summary}")
    if st.out.trajectories:
        print(f"trajectories: {st.out.trajectories}")
    for p in st.out.plots:
        print(f"plot:     {p}")
    return 0
