"""A law written in Python against the built-in sampled law, side by side (docs/laws.md).

1. One run of the paper at control_period = 1e-4 (dt = 1e-5): a trivial Python law returning a
   constant against the built-in sampled law. The difference divided by the number of control
   periods is the loop's overhead per period beyond the law's own time (target <= 3 us).
2. A 256-run batch: the paper's law in Python, vectorised with NumPy, against the built-in law's
   batch (target: <= 2x its time).

    python benches/python_law.py [--t-end T] [--repeat R] [--threads N]

On a shared machine wall-clock times swing with the load; `--threads 1` compares one core with
one core. A load-independent check counts instructions: run a batch under
`valgrind --tool=callgrind` for two t_end values and compare the differences (the work per
simulated second) of the built-in law and the Python law.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import ehpy
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests", "laws"))
from paper_laws import Backstepping  # the paper's law from its equations


def best_of(fn, repeat):
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--t-end", type=float, default=2.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--runs", type=int, default=256)
    args = ap.parse_args()
    tc = 1e-4
    sc = ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": args.t_end, "sim.control_period": tc,
                                                   "sim.force": True})
    periods = round(args.t_end / tc) + 1

    def const(t, meas, ref, state):
        return 0.0

    t_builtin = best_of(lambda: ehpy.simulate(sc), args.repeat)
    t_const = best_of(lambda: ehpy.simulate(sc, controller=const), args.repeat)
    law = Backstepping()
    t_paper = best_of(lambda: ehpy.simulate(sc, controller=law), args.repeat)
    over = (t_const - t_builtin) / periods * 1e6
    print(f"one run, {periods} periods: built-in sampled law {t_builtin * 1e3:.1f} ms, constant Python law "
          f"{t_const * 1e3:.1f} ms: overhead {over:.2f} us per period ({over / 3.0:.2f} of the 3 us target); "
          f"the paper's law in Python (scalar NumPy) {t_paper * 1e3:.1f} ms")

    n = args.runs
    rng = np.random.default_rng(0)
    ov = {"plant.m": rng.uniform(8, 12, n), "plant.beta_e": rng.uniform(1.4e9, 2.2e9, n)}
    tb = best_of(lambda: ehpy.simulate_batch(sc, ov, threads=args.threads), args.repeat)
    tp = best_of(lambda: ehpy.simulate_batch(sc, ov, threads=args.threads, controller=law), args.repeat)
    tcst = best_of(lambda: ehpy.simulate_batch(sc, ov, threads=args.threads,
                                               controller=lambda t, m, r, s: 0.0), args.repeat)
    print(f"{n}-run batch: built-in law {tb:.3f} s, the paper's law in Python (vectorised) {tp:.3f} s: "
          f"{tp / tb:.2f}x (target <= 2x); a constant Python law {tcst:.3f} s ({tcst / tb:.2f}x)")


if __name__ == "__main__":
    main()
