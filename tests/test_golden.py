"""Today's numbers, pinned: every build must give the golden set's runs (tests/golden/*.npz).

Signals to 1e-12 of their scale (the largest |value| of the signal), metrics to 1e-10 relative.
The files were written by tests/golden/make_golden.py before the core was reorganised.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from golden_cases import CASES, run_case

HERE = Path(__file__).parent / "golden"
# cases whose controller has no force observer: rms_dhat_err is empty (NaN) since it stopped
# reporting the error of an estimate that is never made (docs/metrics.md); the files predate that
NO_OBSERVER = ("pid", "backstepping_measured")


@pytest.mark.parametrize("name", sorted(CASES))
def test_golden(name: str) -> None:
    want = dict(np.load(HERE / f"{name}.npz"))
    if name in NO_OBSERVER:
        want["met_rms_dhat_err"] = np.asarray(np.nan)
    got = run_case(name)
    assert sorted(got) == sorted(want), f"{name}: arrays differ: {sorted(set(got) ^ set(want))}"
    for k, w in want.items():
        g = got[k]
        assert g.shape == w.shape, f"{name}.{k}: shape {g.shape} != {w.shape}"
        fin = np.isfinite(w)
        assert np.array_equal(fin, np.isfinite(g)), f"{name}.{k}: finiteness differs"
        if not fin.any():
            continue
        if k.startswith(("met", "metrics")):
            tol = 1e-10 * np.maximum(np.abs(w[fin]), 1e-300)
        else:
            tol = 1e-12 * max(np.max(np.abs(w[fin])), 1e-300)
        err = np.abs(g[fin] - w[fin])
        assert np.all(err <= tol), f"{name}.{k}: off by {err.max():.3g} (allowed {np.max(tol):.3g})"
