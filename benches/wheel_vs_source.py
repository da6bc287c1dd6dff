"""The portable wheel against a source build: the same batches timed in both installs, rounds
interleaved so that a machine's drift hits both alike. The wheel passes within 5 % of the source
build's batch (a benchmark, not a test: timings depend on the machine and its load).

    scripts/build-wheel                                   # the wheel, in .wheel-venv
    python -m venv /tmp/src && /tmp/src/bin/pip install .  # a source build
    python benches/wheel_vs_source.py --wheel .wheel-venv/bin/python --source /tmp/src/bin/python

``--source python --source-path python`` times the development tree instead (python/ehpy with
the extension copied from ``cargo build --release -p ehpy-py``). Prints a markdown table; exit
code 1 when the wheel is more than ``--tolerance`` slower on any batch.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

# one batch of N runs on one thread, best of `reps` calls; run in each install's interpreter.
# CPU time, not wall time: on one thread it is the batch's own time, and steadier on a loaded machine
CHILD = r"""
import json, sys, time
import numpy as np
import ehpy
name, n, t_end, reps = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
sc = ehpy.Scenario.builtin(name).replace(**{"sim.t_end": t_end, "sim.t_skip": t_end / 2})
m = sc.get("plant.m")
over = {"plant.m": np.linspace(0.9 * m, 1.1 * m, n)}
ehpy.simulate_batch(sc, over, keep="metrics", threads=1)  # warm
best = float("inf")
for _ in range(reps):
    t0 = time.process_time()
    b = ehpy.simulate_batch(sc, over, keep="metrics", threads=1)
    best = min(best, time.process_time() - t0)
steps = round(t_end / sc.get("sim.dt"))
print(json.dumps({"ns_per_run_step": best / (n * steps) * 1e9, "build": ehpy.build_info(),
                  "file": ehpy.__file__, "rmse_e": float(np.sum(b.metrics["rmse_e"]))}))
"""

CASES = [("paper", 256, 0.4), ("lab-servo", 256, 0.2)]


def _time(python: str, path: str | None, case: tuple[str, int, float], reps: int) -> dict:
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    if path:
        env["PYTHONPATH"] = os.path.abspath(path)
    name, n, t_end = case
    if os.sep in python:
        python = os.path.abspath(python)
    p = subprocess.run([python, "-c", CHILD, name, str(n), str(t_end), str(reps)], capture_output=True,
                       text=True, env=env, cwd=os.path.dirname(os.path.abspath(__file__)), check=False)
    if p.returncode != 0:
        raise SystemExit(f"{python}: {p.stderr.strip().splitlines()[-1] if p.stderr else p.returncode}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--wheel", required=True, help="python of the venv the wheel is installed in")
    ap.add_argument("--source", required=True, help="python of the source build")
    ap.add_argument("--source-path", help="PYTHONPATH for --source (e.g. python, the development tree)")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds (default 5)")
    ap.add_argument("--reps", type=int, default=3, help="calls per round, best taken (default 3)")
    ap.add_argument("--tolerance", type=float, default=0.05, help="allowed slowdown (default 0.05)")
    a = ap.parse_args(argv)
    print("| batch | wheel ns/run-step | source ns/run-step | wheel / source |")
    print("|---|---:|---:|---:|")
    ok = True
    infos = {}
    for case in CASES:
        w, s = [], []
        for _ in range(a.rounds):
            rw = _time(a.wheel, None, case, a.reps)
            rs = _time(a.source, a.source_path, case, a.reps)
            if rw["rmse_e"] != rs["rmse_e"]:
                raise SystemExit(f"{case[0]}: the two installs give different numbers ({rw['rmse_e']} vs {rs['rmse_e']})")
            w.append(rw["ns_per_run_step"])
            s.append(rs["ns_per_run_step"])
            infos = {"wheel": rw, "source": rs}
        ratio = min(w) / min(s)
        ok &= ratio <= 1 + a.tolerance
        print(f"| {case[0]}, N = {case[1]}, 1 thread | {min(w):.2f} | {min(s):.2f} | {ratio:.3f} |")
    for k, r in infos.items():
        b = r["build"]
        print(f"\n{k}: {r['file']}: commit {b['commit']}, SIMD path {b['simd_path']}, "
              f"compiled for {' '.join(b['target_features'])}")
    print(f"\nwheel within {a.tolerance:.0%} of the source build: {'yes' if ok else 'NO'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
