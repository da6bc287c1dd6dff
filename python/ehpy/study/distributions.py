"""How a varied key is drawn: the distributions of a study's ``[vary]`` table, checked against
the key's allowed range, and mapped from the unit interval by their inverse CDFs."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ScenarioError
from ..scenario import Scenario
from ..schema import Num, in_range, range_text

INTEGER_KEYS = ("sim.save_every", "controller.levant_order", "noise.seed")


MASS_OUTSIDE = 1e-6            # an unbounded distribution may put at most this mass outside a key's range


DIST_KEYS = {
    "uniform": ("low", "high", "rel"),
    "normal": ("mean", "std", "rel", "low", "high"),
    "lognormal": ("mu", "median", "sigma", "low", "high"),
    "loguniform": ("low", "high"),
    "choice": ("values", "weights"),
}


def _finite(source: str, key: str, v: Any, what: str = "a finite number") -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ScenarioError(source, key, v, f"must be {what}")
    return float(v)


def _int(source: str, key: str, v: Any, lo: int, hi: int | None = None) -> int:
    what = f"an integer >= {lo}" + (f" and < {hi}" if hi is not None else "")
    if isinstance(v, bool) or not isinstance(v, int) or v < lo or (hi is not None and v >= hi):
        raise ScenarioError(source, key, v, f"must be {what}")
    return int(v)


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
        if self.dist == "fit":
            # a column alone would lose the correlation: the keys of from_fit are drawn together
            raise ValueError(f"{self.key} comes from a fit and is drawn jointly with its other keys: "
                             "map the unit cube with StudySpec.values_from_unit")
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
        if self.dist == "fit":
            corr = ", ".join(f"{k} {r:+.2f}" for k, r in p["corr"].items())
            return (f"from {p['file']}: normal mean {p['mean']:.6g}, std {p['std']:.6g}"
                    + (f", correlation with {corr}" if corr else "")
                    + f" (drawn jointly, truncated to [{p['low']:.6g}, {p['high']:.6g}])")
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
    model = sc.model_impl
    why = model.unused(sc.resolved, key)
    if why:
        raise ScenarioError(source, where, spec, f"{key}: {why}")
    kspec = model.key_spec(sc.resolved, key)
    try:
        nominal = model.nominal(sc.resolved, key)
    except (KeyError, TypeError, ValueError):
        nominal = math.nan
    num = {k: _finite(source, f"{where}.{k}", v) for k, v in spec.items() if k not in ("dist", "values", "weights")}
    p: dict[str, Any] = {}

    def need(*names: str) -> None:
        for nm in names:
            if nm not in num:
                raise ScenarioError(source, where, spec, f"dist = \"{dist}\" needs {' and '.join(names)}")

    def check_bound(name: str, v: float) -> None:
        if kspec is not None and not in_range(kspec, v):
            raise ScenarioError(source, f"{where}.{name}", v, f"{key} must be {range_text(kspec)}; "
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
                                f"{key} ({range_text(kspec)}); truncate it with low/high")
        return d
    return Dist(key, dist, p, nominal)
