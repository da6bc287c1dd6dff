"""Points in the unit cube (random, Latin hypercube, scrambled Sobol') and per-sample noise seeds."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

SAMPLERS = ("random", "lhs", "sobol")
OPEN_EPS = 2.0 ** -53  # samples stay this far inside (0, 1), where every inverse CDF is finite
SEED_BITS = 52  # noise seeds are exact as float64
# splitmix64 (Steele, Lea, Flood 2014): the golden-ratio increment and the two mixing multipliers
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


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
    return np.clip(u, OPEN_EPS, 1.0 - OPEN_EPS)


def noise_seeds(seed: int, samples: np.ndarray) -> np.ndarray:
    """Per-sample noise seeds (splitmix64 of the study seed and the sample index, 52 bits so
    they are exact as floats); the same sample gets the same seed under every controller."""
    with np.errstate(over="ignore"):
        x = np.uint64(seed) * _GOLDEN ^ np.asarray(samples, dtype=np.uint64)
        z = x + _GOLDEN
        z = (z ^ (z >> np.uint64(30))) * _MIX1
        z = (z ^ (z >> np.uint64(27))) * _MIX2
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(64 - SEED_BITS)).astype(np.float64)
