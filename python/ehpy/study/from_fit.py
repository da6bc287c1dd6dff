"""``[vary] from_fit = "fit.json"``: the fitted keys drawn jointly from the fit's multivariate
normal (estimates, covariance), truncated to the fit's bounds and each key's allowed range."""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ScenarioError
from ..scenario import Scenario
from .distributions import Dist

#: The truncation must keep at least this share of the normal's mass.
MIN_KEPT = 0.01
#: Draws that estimate the kept share.
KEPT_DRAWS = 20000
#: Rejected draws are replaced from this stream (with the study's seed), so the samples are fixed.
_STREAM = 0x66_69_74


@dataclass
class FitDraw:
    """The fitted keys as one joint distribution."""

    file: str
    sha256: str
    keys: list[str]
    mean: np.ndarray
    cov: np.ndarray
    chol: np.ndarray
    low: np.ndarray
    high: np.ndarray
    kept: float

    def inside(self, x: np.ndarray) -> np.ndarray:
        return np.all((x >= self.low) & (x <= self.high), axis=-1)

    def draw(self, u: np.ndarray, seed: int) -> np.ndarray:
        """(n, d) values from (n, d) points of the open unit cube: x = mean + L·Φ⁻¹(u); a row
        outside the bounds is replaced by the next accepted draw of a stream fixed by ``seed``."""
        from scipy.stats import norm
        x = self.mean + norm.ppf(u) @ self.chol.T
        bad = np.flatnonzero(~self.inside(x))
        if len(bad):
            rng = np.random.default_rng([seed, _STREAM])
            filled = 0
            while filled < len(bad):
                need = len(bad) - filled
                z = rng.standard_normal((max(64, math.ceil(2 * need / self.kept)), len(self.keys)))
                xs = self.mean + z @ self.chol.T
                xs = xs[self.inside(xs)][:need]
                x[bad[filled:filled + len(xs)]] = xs
                filled += len(xs)
        return x

    def dists(self) -> list[Dist]:
        """One :class:`Dist` per key: its marginal (for the tables and plots) and the file's hash
        (for the study's identity)."""
        out = []
        sd = np.sqrt(np.diag(self.cov))
        corr = self.cov / np.outer(sd, sd)
        for j, k in enumerate(self.keys):
            others = {o: float(corr[j, i]) for i, o in enumerate(self.keys) if i != j}
            p = {"mean": float(self.mean[j]), "std": float(sd[j]), "low": float(self.low[j]),
                 "high": float(self.high[j]), "file": self.file, "sha256": self.sha256, "corr": others}
            out.append(Dist(k, "fit", p, float(self.mean[j])))
        return out


def load_from_fit(source: str, base_dir: Path, value: Any, sc: Scenario, taken: set[str]) -> FitDraw:
    """Reads and checks ``from_fit``: the file exists, is a fit.json with a covariance, its keys
    are numeric keys of the scenario not varied or fixed otherwise, the covariance is positive
    definite and the bounds keep enough of its mass."""
    from ..schema import in_range, range_text
    where = "vary.from_fit"
    if not isinstance(value, str) or not value:
        raise ScenarioError(source, where, value, 'must be the path of a fit.json written by ehpy fit --out')
    path = Path(value) if Path(value).is_absolute() else base_dir / value
    if not path.is_file():
        raise ScenarioError(source, where, value, f"no such file ({path})")
    try:
        raw = path.read_bytes()
        data = json.loads(raw)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ScenarioError(source, where, value, f"not a fit.json: {e}") from None
    if not isinstance(data, dict) or not isinstance(data.get("estimates"), dict):
        raise ScenarioError(source, where, value, "not a fit.json (no estimates)")
    cov_raw = data.get("covariance")
    if not isinstance(cov_raw, dict) or not cov_raw:
        raise ScenarioError(source, where, value, "has no covariance: write it again with ehpy fit --out")
    keys = list(data["estimates"])
    model = sc.model_impl
    numeric = set(model.batch_keys(sc.resolved))
    for k in keys:
        if k not in numeric:
            raise ScenarioError(source, where, value, f"fitted key {k} is not a numeric key of the study's "
                                f"scenario ({sc.source})")
        if k in taken:
            raise ScenarioError(source, where, value, f"fitted key {k} is also in [vary] or [set]; keep one")
    try:
        mean = np.array([float(data["estimates"][k]) for k in keys])
        cov = np.array([[float(cov_raw[a][b]) for b in keys] for a in keys])
    except (KeyError, TypeError, ValueError):
        raise ScenarioError(source, where, value, "its covariance must be a table of numbers keyed by the "
                            "estimates' keys, rows and columns") from None
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise ScenarioError(source, where, value, "its estimates and covariance must be finite (the fit "
                            "could not separate its keys)")
    cov = 0.5 * (cov + cov.T)
    try:
        chol = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise ScenarioError(source, where, value, "its covariance is not positive definite (the fit could "
                            "not separate its keys)") from None
    low, high = np.full(len(keys), -np.inf), np.full(len(keys), np.inf)
    bounds = data.get("bounds") or {}
    for j, k in enumerate(keys):
        b = bounds.get(k) if isinstance(bounds, dict) else None
        if isinstance(b, list) and len(b) == 2 and all(isinstance(x, (int, float)) for x in b):
            low[j], high[j] = float(b[0]), float(b[1])
        spec = model.key_spec(sc.resolved, k)
        if spec is not None and spec.gt is not None:
            low[j] = max(low[j], math.nextafter(spec.gt, math.inf))
        elif spec is not None and spec.ge is not None:
            low[j] = max(low[j], spec.ge)
        if not in_range(spec, float(np.clip(mean[j], low[j], high[j]))) or not low[j] < high[j]:
            raise ScenarioError(source, where, value, f"{k}: the bounds {low[j]:g}:{high[j]:g} leave no allowed "
                                f"value ({k} must be {range_text(spec) if spec else 'finite'})")
    rng = np.random.default_rng(0)
    z = rng.standard_normal((KEPT_DRAWS, len(keys)))
    fd = FitDraw(path.name, hashlib.sha256(raw).hexdigest(), keys, mean, cov, chol, low, high, 1.0)
    fd.kept = float(np.mean(fd.inside(mean + z @ chol.T)))
    if fd.kept < MIN_KEPT:
        raise ScenarioError(source, where, value, f"the bounds of its keys keep only {fd.kept:.2g} of the fit's "
                            f"normal distribution (at least {MIN_KEPT:g} needed): the fit is not near them")
    fw = data.get("warnings") or []
    if fw:
        warnings.warn(f"{source}: vary.from_fit: {value} carries {len(fw)} warning(s) of the fit, which may not be "
                      f"credible: {fw[0]}", UserWarning, stacklevel=4)
    return fd
