"""Writes the golden set: the numbers today's code gives for a fixed list of runs.

Run by hand only when a change of numbers is intended (and say so in the commit):

    python tests/golden/make_golden.py

test_golden.py holds every later build to these files: signals to 1e-12 of their scale, metrics to
1e-10 (relative, or absolute below 1e-300).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE.parent))

from golden_cases import CASES, run_case


def main() -> None:
    for name in CASES:
        arrays = run_case(name)
        np.savez_compressed(HERE / f"{name}.npz", **arrays)
        print(name, {k: v.shape for k, v in arrays.items()})


if __name__ == "__main__":
    main()
