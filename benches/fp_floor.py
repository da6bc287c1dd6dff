"""The floor under one run's time per step: the floating-point instructions a step executes,
against the rate this machine's FP ports can issue them (docs/performance.md, "One run").

    python benches/fp_floor.py [--variants paper,lab]

Needs valgrind and objdump (x86-64). For each variant of `crates/ehcore/examples/one_run.rs`
(one run, RK4, dt = 1e-5, 1 s = 100 000 steps) it counts, with callgrind, how often every
machine instruction of the step loop ran, classifies them by opcode (FP arithmetic: add, sub,
mul, div, sqrt, fused multiply-add, min, max; FP logic and compares; moves and shuffles; the
rest) and prints them per step. `examples/fp_peak.rs` measures the machine's scalar FP rate
(twelve independent chains, so the ports' rate, not a latency). The floor is the FP arithmetic
instructions per step divided by the best (mixed) rate: no schedule of those instructions runs
a step faster. With the FP logic and compare instructions counted too (they issue to the same
ports) the floor is higher still. The one run's own time (`one_run`, best of 10) is printed
beside it.
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import shutil
import subprocess
import sys
import tempfile

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
STEPS = 100_000  # one_run with one run: t_end = 1 s at dt = 1e-5

ARITH = re.compile(r"^v?(add|sub|mul|div|sqrt|max|min)(s|p)[sd]$|^vf(n)?m(add|sub)\d+[sp][sd]$")
LOGIC = re.compile(r"^v?(and|andn|or|xor|blendv?|cmp\w*|ucomi|comi|round)(s|p)[sd]$|^vcmp\w+[sp][sd]$|^v?(u)?comis[sd]$")
MOVE = re.compile(r"^v?(mov|unpck|shuf|perm|broadcast|insert|extract)")


def build() -> str:
    subprocess.run(["cargo", "build", "--release", "-q", "-p", "ehcore", "--example", "one_run", "--example",
                    "fp_peak"], cwd=ROOT, check=True)
    meta = subprocess.run(["cargo", "metadata", "--format-version", "1", "--no-deps"], cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout
    target = re.search(r'"target_directory":"([^"]+)"', meta).group(1)
    return os.path.join(target, "release", "examples")


def opcodes(binary: str) -> dict[int, str]:
    out = subprocess.run(["objdump", "-d", "--no-show-raw-insn", binary], check=True, capture_output=True,
                         text=True).stdout
    ops = {}
    for line in out.splitlines():
        m = re.match(r"\s*([0-9a-f]+):\s+(\S+)", line)
        if m:
            ops[int(m.group(1), 16)] = m.group(2)
    return ops


def counts(binary: str, variant: str) -> collections.Counter:
    """Executions of each instruction of the binary itself (not libc) over one run."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "cg.out")
        subprocess.run(["valgrind", "--tool=callgrind", "--dump-instr=yes", "--dump-line=no", "--compress-pos=no",
                        "--compress-strings=no", f"--callgrind-out-file={out}", binary, "1", "1", variant],
                       check=True, capture_output=True)
        ops = opcodes(binary)
        c: collections.Counter = collections.Counter()
        ob, skip = "", False
        with open(out) as f:
            for line in f:
                if line.startswith("calls="):
                    skip = True  # the next line is the call's inclusive cost
                    continue
                if skip:
                    skip = False
                    continue
                if line.startswith("ob="):
                    ob = line
                    continue
                if os.path.basename(binary) not in ob:
                    continue
                m = re.match(r"(0x[0-9a-f]+) (\d+)", line)
                if m:
                    c[ops.get(int(m.group(1), 16), "?")] += int(m.group(2))
        return c


def classify(c: collections.Counter) -> dict[str, float]:
    k = {"FP arithmetic": 0, "FP logic, compare": 0, "moves, shuffles": 0, "integer, branches": 0}
    for op, n in c.items():
        key = ("FP arithmetic" if ARITH.match(op) else "FP logic, compare" if LOGIC.match(op)
               else "moves, shuffles" if MOVE.match(op) else "integer, branches")
        k[key] += n
    return {key: v / STEPS for key, v in k.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--variants", default="paper,lab")
    args = ap.parse_args()
    for tool in ("valgrind", "objdump", "cargo"):
        if shutil.which(tool) is None:
            sys.exit(f"{tool} not found: this bench needs valgrind, objdump and cargo")
    ex = build()
    peak = subprocess.run([os.path.join(ex, "fp_peak")], check=True, capture_output=True, text=True).stdout.strip()
    m = re.search(r"mix ([\d.]+)", peak)
    if m is None:
        sys.exit(f"fp_peak: {peak}")
    rate = float(m.group(1))
    print(f"machine: {peak}")
    print("| variant | FP arithmetic / step | FP logic, compare | moves, shuffles | integer, branches | "
          "floor (FP arithmetic at the mixed rate) | floor with FP logic | one run, measured |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for v in args.variants.split(","):
        k = classify(counts(os.path.join(ex, "one_run"), v))
        t = subprocess.run([os.path.join(ex, "one_run"), "10", "1", v], check=True, capture_output=True,
                           text=True).stdout
        ns = float(re.search(r"([\d.]+) ns/step", t).group(1))
        a, lg = k["FP arithmetic"], k["FP logic, compare"]
        print(f"| {v} | {a:.0f} | {lg:.0f} | {k['moves, shuffles']:.0f} | {k['integer, branches']:.0f} | "
              f"{a / rate:.1f} ns | {(a + lg) / rate:.1f} ns | {ns:.1f} ns |")


if __name__ == "__main__":
    main()
