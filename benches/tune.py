"""Robustness analysis cost: CMA-ES tuning and Sobol sensitivity against the raw runs they need.

1. Tuning: the built-in `tune` study (3 gains, 48 samples of 1-second runs) with a budget of 400
   candidate evaluations (19 200 runs), timed end to end (``ehpy.tune``, no validation, no plots),
   against the same 19 200 runs as one ``simulate_batch`` call (the floor).
2. Sensitivity: the built-in `sensitivity` study (Saltelli design, 6 keys), timed end to end as a
   study (``envelope = 0``, no plots) and split into the raw runs (one ``simulate_batch`` over the
   design), the analysis (SALib bootstrap, sensitivity.md) and the bar chart.

The machine may be shared: the load average is printed before and after each part, and the
ratios, not the seconds, are the result.

    python benches/tune.py --out benches/tune.md [--budget 400] [--sens-n 128]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def load() -> str:
    try:
        return "/".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:  # pragma: no cover
        return "?"


def bench_tune(budget: int, lines: list[str]) -> None:
    import ehpy
    from ehpy import study as st
    from ehpy.study import tuning
    from ehpy.study.sensitivity import _raw
    d, _ = _raw("tune")
    d["tune"] = {**d["tune"], "budget": budget, "validate": 0}
    d["output"] = {"plots": False, "envelope": 0}
    ts = tuning.parse(st.load_study(d))
    n = ts.study.n
    l0 = load()
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        res = ehpy.tune(d, Path(tmp) / "t", progress=False, plots=False)
        t_tune = time.perf_counter() - t
    evals = res.data["evaluations"]
    # the floor: the same number of runs (candidates × samples) as one batch
    values, seeds = tuning._samples(ts.study, n, ts.study.seed)
    G = np.array([h["gains"] for h in res.history]).reshape(-1, len(ts.keys))
    t = time.perf_counter()
    tuning.run_candidates(ts, G, values, seeds)
    t_raw = time.perf_counter() - t
    l1 = load()
    runs = evals * n + n
    lines += ["## Tuning (built-in `tune` study: 3 gains, 48 samples, 1 s runs at dt = 1e-5)", "",
              f"- load average before / after: {l0} → {l1}",
              (f"- {evals} candidate evaluations ({len(res.history)} generations of {ts.popsize}) × {n} samples "
              f"+ the baseline = {runs} runs"),
              "", "| what | s | runs/s | ratio |", "|---|---:|---:|---:|",
              f"| `ehpy.tune` end to end | {t_tune:.1f} | {runs / t_tune:.0f} | {t_tune / t_raw:.3f} |",
              f"| the same candidates' runs as one batch | {t_raw:.1f} | {evals * n / t_raw:.0f} | 1 |", "",
              (f"Target: ≤ 120 s for 19 200 runs; measured {t_tune:.1f} s "
              f"({'met' if t_tune <= 120 else 'NOT met'} on this load)."), ""]


def bench_sensitivity(sens_n: int, lines: list[str]) -> None:
    from ehpy import study as st
    from ehpy.plots.study import plot_sensitivity
    from ehpy.simulate import simulate_batch
    from ehpy.study import sensitivity as gsa
    d, _ = gsa._raw("sensitivity")
    d["n"] = sens_n
    d["output"] = {"plots": False, "envelope": 0}
    spec = st.load_study(d)
    l0 = load()
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        res = st.run_study(spec, out=Path(tmp) / "s", progress=False)
        t_study = time.perf_counter() - t
        values = spec.samples()
        over = {k: np.ascontiguousarray(values[:, j]) for j, k in enumerate(spec.keys)}
        over["noise.seed"] = st.noise_seeds(spec.seed, np.arange(spec.n))
        sc = spec.scenarios[spec.controllers[0]]
        t = time.perf_counter()
        simulate_batch(sc, over)
        t_raw = time.perf_counter() - t
        t = time.perf_counter()
        spec.sensitivity._unit = None
        spec.unit_samples()
        t_design = time.perf_counter() - t
        t = time.perf_counter()
        table, extras = gsa.analyze(res.metrics, spec)
        text = gsa.report(table, extras, spec)
        (Path(tmp) / "sensitivity.md").write_text(text)
        table.to_parquet(Path(tmp) / "x.parquet")
        t_an = time.perf_counter() - t
        t = time.perf_counter()
        plot_sensitivity(table, spec, Path(tmp) / "sensitivity.png")
        t_plot = time.perf_counter() - t
    l1 = load()
    des = spec.sensitivity
    added = t_design + t_an
    lines += [(f"## Sensitivity (built-in `sensitivity` study, n = {sens_n}: {des.rows} runs of 1.5 s, "
              f"{len(des.metrics)} metrics, {des.resamples} bootstrap resamples)"), "",
              f"- load average before / after: {l0} → {l1}", "",
              "| what | s | share of the raw runs |", "|---|---:|---:|",
              f"| raw runs (one `simulate_batch` of the design) | {t_raw:.2f} | 1 |",
              f"| design (SALib sample, inverse CDFs) | {t_design:.3f} | {t_design / t_raw:.4f} |",
              f"| analysis (SALib analyze with bootstrap, table, sensitivity.md) | {t_an:.3f} | {t_an / t_raw:.4f} |",
              f"| bar chart (sensitivity.png) | {t_plot:.3f} | {t_plot / t_raw:.4f} |",
              (f"| whole study (chunks, parquet, summary.md, the above but plots) | {t_study:.2f} | "
              f"{t_study / t_raw:.3f} |"), "",
              (f"Sensitivity adds {100 * added / t_raw:.1f} % (design + analysis) over the raw runs "
              f"({100 * (added + t_plot) / t_raw:.1f} % with its chart); target ≤ 10 %."), ""]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="write the tables to this markdown file")
    ap.add_argument("--budget", type=int, default=400)
    ap.add_argument("--sens-n", type=int, default=128, dest="sens_n")
    ap.add_argument("--skip-tune", action="store_true")
    ap.add_argument("--skip-sensitivity", action="store_true")
    a = ap.parse_args(argv)
    lines = ["# Robustness analysis cost: tuning and sensitivity against their raw runs", "",
             (f"Machine: {platform.machine()}, {os.cpu_count()} logical CPUs; Python {platform.python_version()}; "
             "all threads; seconds depend on the load, ratios less so."), ""]
    if not a.skip_tune:
        bench_tune(a.budget, lines)
    if not a.skip_sensitivity:
        bench_sensitivity(a.sens_n, lines)
    text = "\n".join(lines)
    print(text)
    if a.out:
        Path(a.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
