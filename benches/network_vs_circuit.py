"""The network core against the circuit core on `hydcyl` (the built-in circuit and the same
circuit written as a network by `ehpy.models.circuit.as_network`), measured in one process as
ratios, with interleaved repeats so that both see the same machine load (docs/performance.md).

- one run: the network run's time over the circuit run's;
- a batch of N runs (the leakage varied): ns per run-step of the network core, of the circuit
  core and of the servo's `paper` batch (the same number of steps), and their ratios.

    python benches/network_vs_circuit.py [--repeat R] [--runs N] [--threads T]
"""

from __future__ import annotations

import argparse
import time

import ehpy
import numpy as np
from ehpy import Scenario
from ehpy.models.circuit import as_network


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--runs", type=int, default=256)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()

    circ = Scenario.builtin("hydcyl")
    net = Scenario(as_network(circ.resolved), "builtin:hydcyl")
    steps = round(circ.get("sim.t_end") / circ.get("sim.dt"))
    paper = Scenario.builtin("paper").replace(**{"sim.t_end": steps * 1e-5, "sim.dt": 1e-5, "sim.t_skip": 0.0})

    # the results agree (the network core is held to the circuit core by the tests)
    a, b = ehpy.simulate(circ), ehpy.simulate(net)
    err = float(np.max(np.abs(b["p_P1"] - a["p1"]))) / float(np.max(np.abs(a["p1"])))

    n = args.runs
    scale = np.linspace(0.5, 1.5, n)
    c2 = circ.get("pump.c2")
    batches = {
        "circuit": lambda: ehpy.simulate_batch(circ, {"pump.c2": c2 * scale}, threads=args.threads),
        "network": lambda: ehpy.simulate_batch(net, {"network.leak.g": c2 * scale}, threads=args.threads),
        "paper": lambda: ehpy.simulate_batch(paper, {"plant.beta_e": 1.8e9 * scale}, threads=args.threads),
    }
    ones = {"circuit": lambda: ehpy.simulate(circ), "network": lambda: ehpy.simulate(net)}
    for f in (*ones.values(), *batches.values()):
        f()  # warm up
    one = {k: [] for k in ones}
    bat = {k: [] for k in batches}
    for _ in range(args.repeat):
        for k, f in ones.items():
            one[k].append(min(timed(f) for _ in range(5)))
        for k, f in batches.items():
            bat[k].append(timed(f))
    # per round ratios (the two sides of a ratio ran back to back), then their median
    r_one = np.median(np.array(one["network"]) / np.array(one["circuit"]))
    r_nc = np.median(np.array(bat["network"]) / np.array(bat["circuit"]))
    r_np = np.median(np.array(bat["network"]) / np.array(bat["paper"]))
    ns = {k: 1e9 * float(np.median(v)) / (n * steps) for k, v in bat.items()}
    print(f"hydcyl, {steps} rk4 steps; network vs circuit p1 differs by {err:.1e} of scale")
    print(f"one run: network {1e3 * np.median(one['network']):.2f} ms, circuit "
          f"{1e3 * np.median(one['circuit']):.2f} ms: ratio {r_one:.2f}")
    print(f"batch of {n}, {args.threads} thread(s), ns per run-step: network {ns['network']:.1f}, "
          f"circuit {ns['circuit']:.1f}, paper {ns['paper']:.1f}")
    print(f"batch ratios: network / circuit {r_nc:.2f}, network / paper {r_np:.2f}")


if __name__ == "__main__":
    main()
