"""Accuracy of the rare-failure estimators on limit states with exact answers, and the cost of the
built-in worst-case and rare-failures studies (docs/robustness.md; results in rare_failures.md).

    python benches/rare_failures.py            # the analytic table (no simulation, about a minute)
    python benches/rare_failures.py --studies  # also the built-in studies (minutes)
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np
from ehpy.study import reliability as rel
from scipy import integrate, stats


def table() -> None:
    a4 = np.ones(4) / 2
    b, k = 4.0, 0.3
    p_par = integrate.quad(lambda x: stats.norm.pdf(x) * stats.norm.sf(b + k * (x * x - 1)), -np.inf, np.inf,
                           epsabs=1e-16, epsrel=1e-12)[0]
    cs = stats.norm.isf(0.5e-4)
    cases = [
        ("linear, D = 4", "subset", lambda U, s: U @ a4 - stats.norm.isf(1e-6), 4, 1e-6, 3600, 10.0, 200),
        ("sphere, D = 4", "subset", lambda U, s: (U ** 2).sum(1) - stats.chi2.isf(1e-6, 4), 4, 1e-6, 3600, 10.0, 100),
        ("sphere, D = 4", "subset", lambda U, s: (U ** 2).sum(1) - stats.chi2.isf(1e-4, 4), 4, 1e-4, 2000, 10.0, 100),
        ("parabola, D = 2", "subset", lambda U, s: U[:, 0] - (b + k * (U[:, 1] ** 2 - 1)), 2, p_par, 2000, 10.0, 100),
        ("parabola, D = 2", "form-is", lambda U, s: U[:, 0] - (b + k * (U[:, 1] ** 2 - 1)), 2, p_par, 500, 0.1, 100),
        ("linear, D = 4", "form-is", lambda U, s: U @ a4 - stats.norm.isf(1e-6), 4, 1e-6, 500, 0.1, 100),
        ("linear, D = 4", "mc", lambda U, s: U @ a4 - stats.norm.isf(1e-2), 4, 1e-2, 1000, 0.1, 100),
        ("two branches", "form-is", lambda U, s: np.maximum(U[:, 0], U[:, 1]) - cs, 2,
         1 - stats.norm.cdf(cs) ** 2, 500, 0.1, 50),
        ("two branches", "subset", lambda U, s: np.maximum(U[:, 0], U[:, 1]) - cs, 2,
         1 - stats.norm.cdf(cs) ** 2, 2000, 10.0, 50),
    ]
    print("| limit state | method | p | runs (mean) | CoV, spread | CoV, estimated | intervals containing p |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for name, method, g, d, p, n, tc, reps in cases:
        ests, covs, runs, hits = [], [], [], 0
        for seed in range(reps):
            e = rel.estimate(method, g, d, n, 100000, tc, seed)
            ests.append(e.p)
            covs.append(e.cov)
            runs.append(e.runs)
            hits += e.ci[0] <= p <= e.ci[1]
        print(f"| {name} | {method}, n = {n} | {p:.2g} | {np.mean(runs):.0f} | {np.std(ests) / p:.2f} | "
              f"{np.mean(covs):.2f} | {hits} of {reps} |")


def studies() -> None:
    import tempfile

    import ehpy
    print(f"load average before: {'/'.join(f'{x:.2f}' for x in os.getloadavg())}")
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        r = ehpy.worst_case("worst-case", out=os.path.join(tmp, "wc"), progress=False)
        e = r["backstepping-dob"]
        print(f"worst-case: {time.perf_counter() - t:.1f} s, {e['runs']} + {e['mc_runs']} runs, worst "
              f"{e['value']:.4g} at {e['worst']}, plain sample {e['mc_max']:.4g}")
        t = time.perf_counter()
        res = ehpy.reliability("rare-failures", out=os.path.join(tmp, "rf"), progress=False)
        e = res["controllers"]["backstepping-dob"]
        print(f"rare-failures: {time.perf_counter() - t:.1f} s, {e['runs']} runs, p_f {e['p_f']:.3g}, "
              f"CoV {e['cov']:.2f}, 95 % {e['ci95'][0]:.3g} … {e['ci95'][1]:.3g}")
    print(f"load average after: {'/'.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    t0 = time.perf_counter()
    table()
    if "--studies" in sys.argv:
        studies()
    print(f"({time.perf_counter() - t0:.0f} s)")
