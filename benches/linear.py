"""Linear analysis timings against their targets: a 40-frequency measured response (target
5 s) and a 3-parameter fit on 1 s of data at 10 kHz (target 30 s). Prints each time, its ratio
to the target (< 1: within it) and what the work was.

    python benches/linear.py [--threads N] [--repeat R]
"""

from __future__ import annotations

import argparse
import time

import ehpy
import numpy as np
from ehpy.analysis.fit import replay


def best_of(fn, repeat):
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()

    sc = ehpy.Scenario.builtin("paper")
    t_fr, fr = best_of(lambda: ehpy.frequency_response(sc, threads=args.threads), args.repeat)
    steps = fr.gain.size * round(fr.t_end / sc.get("sim.dt"))
    print(f"frequency response: {fr.gain.size} runs of {fr.t_end:.3f} s ({steps / 1e6:.1f} M steps) in "
          f"{t_fr:.2f} s: {t_fr / 5.0:.2f} of the 5 s target")

    rig = sc.replace(**{"disturbance.offset": 0.0, "disturbance.amplitude": 0.0})
    t = np.arange(10001) * 1e-4
    u = 0.25 * np.sin(2 * np.pi * 31 * t) + 0.12 * np.sin(2 * np.pi * 233 * t + 1.0) + 0.1 * np.sin(2 * np.pi * 5 * t)
    truth = rig.replace(**{"plant.kv": 1.45e-5, "plant.beta_e": 1.5e9, "plant.b": 1300.0})
    r = replay(truth, t, u)
    data = {"t": t, "u": u, "y": r["x1"], "x3": r["x3"]}
    keys = ["plant.kv", "plant.beta_e", "plant.b"]
    t_fit, res = best_of(lambda: ehpy.fit(data, rig, keys, threads=args.threads), args.repeat)
    err = max(abs(res.estimates[k] / truth.get(k) - 1) for k in keys)
    print(f"fit: 3 parameters on 1 s at 10 kHz, {res.nfev} evaluations + {res.njev} one-batch Jacobians, "
          f"in {t_fit:.2f} s: {t_fit / 30.0:.2f} of the 30 s target (largest relative error {err:.1e})")


if __name__ == "__main__":
    main()
