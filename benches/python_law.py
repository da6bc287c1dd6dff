"""A law written in Python against the built-in sampled law, side by side (docs/laws.md).

1. One run of the paper at control_period = 1e-4 (dt = 1e-5): a trivial Python law returning a
   constant against the built-in sampled law. The difference divided by the number of control
   periods is the loop's overhead per period beyond the law's own time (target <= 3 us).
2. A 256-run batch: the paper's law in Python, vectorised with NumPy (about 50 array operations a
   period), and the sliding-mode law of docs/examples/python-law.md (about 8), against the built-in law's batch
   (target: <= 2x its time), on one thread and on two; the laws' own time per period (the part
   no second core can share) is timed apart.

    python benches/python_law.py [--t-end T] [--repeat R] [--runs N] [--threads 1,2]

Every case runs `repeat` times interleaved with the others, and the median is reported (on a
shared machine wall-clock times swing with the load). A load-independent check counts
instructions: run the one-thread batch under `valgrind --tool=callgrind` for two t_end values
and compare the differences (the work per simulated second) of the built-in and the Python law.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import ehpy
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests", "laws"))
# the paper's law from its equations, and the sliding mode of docs/examples/python-law.md
from paper_laws import Backstepping, SlidingMode


def timed(fn):
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def medians(cases, repeat):
    """Runs every case `repeat` times, interleaved; the median time of each."""
    times = {k: [] for k in cases}
    for _ in range(repeat):
        for k, fn in cases.items():
            times[k].append(timed(fn))
    return {k: statistics.median(v) for k, v in times.items()}


def law_time(law, sc, n, periods):
    """The law's own time per call on (n,) measurements, outside any simulation."""
    rng = np.random.default_rng(1)
    meas = {k: rng.normal(size=n) * s for k, s in (("y", 1e-2), ("v_hat", 1e-2), ("x3", 1e6), ("d_hat", 1e2))}
    meas["x3"] = meas["x3"] + 1e6
    ref = {k: rng.normal(size=n) * 1e-2 for k in ("yd", "yd_dot", "yd_ddot", "yd_dddot")}
    state: dict = {}
    k = min(periods, 2000)
    t0 = time.perf_counter()
    for i in range(k):
        law(i * 1e-4, meas, ref, state)
    return (time.perf_counter() - t0) / k


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--t-end", type=float, default=0.5)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--runs", type=int, default=256)
    ap.add_argument("--threads", default="1,2")
    args = ap.parse_args()
    tc = 1e-4
    sc = ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": args.t_end, "sim.t_skip": args.t_end / 4,
                                                   "sim.control_period": tc, "sim.force": True})
    periods = round(args.t_end / tc) + 1

    def const(t, meas, ref, state):
        return 0.0

    law = Backstepping()
    smc = SlidingMode()
    m = medians({"builtin": lambda: ehpy.simulate(sc), "const": lambda: ehpy.simulate(sc, controller=const),
                 "paper": lambda: ehpy.simulate(sc, controller=law)}, args.repeat)
    over = (m["const"] - m["builtin"]) / periods * 1e6
    print(f"one run, {periods} periods (medians of {args.repeat}): built-in sampled law {m['builtin'] * 1e3:.1f} ms, "
          f"constant Python law {m['const'] * 1e3:.1f} ms: overhead {over:.2f} us per period (target <= 3 us); "
          f"the paper's law in Python (scalar NumPy) {m['paper'] * 1e3:.1f} ms")

    n = args.runs
    rng = np.random.default_rng(0)
    ov = {"plant.m": rng.uniform(8, 12, n), "plant.beta_e": rng.uniform(1.4e9, 2.2e9, n)}
    threads = [int(t) for t in args.threads.split(",")]
    cases = {}
    for th in threads:
        cases[("builtin", th)] = lambda th=th: ehpy.simulate_batch(sc, ov, threads=th)
        cases[("paper", th)] = lambda th=th: ehpy.simulate_batch(sc, ov, threads=th, controller=law)
        cases[("smc", th)] = lambda th=th: ehpy.simulate_batch(sc, ov, threads=th, controller=smc)
        cases[("const", th)] = lambda th=th: ehpy.simulate_batch(sc, ov, threads=th,
                                                                 controller=lambda t, m, r, s: 0.0)
    cases[("paper", None)] = lambda: ehpy.simulate_batch(sc, ov, controller=law)
    b = medians(cases, args.repeat)
    tl = law_time(law, sc, n, periods)
    ts = law_time(smc, sc, n, periods)
    print(f"{n}-run batch, {periods} periods (medians of {args.repeat}); the laws alone: the paper's "
          f"{tl * 1e6:.1f} us per period ({tl * periods:.3f} s in all), sliding mode {ts * 1e6:.1f} us")
    print("| threads | built-in law | paper's law in Python | ratio (target <= 2) | sliding mode in Python | ratio "
          "| constant Python law | ratio |")
    print("|---|---|---|---|---|---|---|---|")
    for th in threads:
        tb, tp, tsm, tcst = b[("builtin", th)], b[("paper", th)], b[("smc", th)], b[("const", th)]
        print(f"| {th} | {tb:.3f} s | {tp:.3f} s | {tp / tb:.2f}x | {tsm:.3f} s | {tsm / tb:.2f}x | {tcst:.3f} s "
              f"| {tcst / tb:.2f}x |")
    best_builtin = min(b[("builtin", th)] for th in threads)
    print(f"default threads (the Python-law batch's own choice): paper's law {b[('paper', None)]:.3f} s, "
          f"{b[('paper', None)] / best_builtin:.2f}x the fastest built-in batch")
    for th in threads:
        plant = (b[("const", th)]) / periods * 1e6
        print(f"per period, {th} thread(s): plant + hand-off {plant:.1f} us, law {tl * 1e6:.1f} us")


if __name__ == "__main__":
    main()
