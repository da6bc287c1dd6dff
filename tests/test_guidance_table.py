"""The guidance's sampled-loop verdicts against forced runs (issue 17 item 4): for PID with and
without I and D, and backstepping with and without the DOBs, at periods around the largest stable
period the guidance finds, the verdict "stable" (spectral radius of the one-period map < 1) holds
exactly when the run, forced past the guidance, stays bounded."""

from __future__ import annotations

import warnings

import ehpy
import numpy as np
import pytest
from ehpy import guidance

DT = 1e-5
BASE = ehpy.Scenario.builtin("paper").replace(**{
    "sim.t_end": 0.6, "sim.t_skip": 0.1, "sim.dt": DT, "controller.velocity": "measured", "sim.force": True})
CONTROLLERS = {
    "pid": {"controller.kind": "pid"},
    "pi": {"controller.kind": "pid", "controller.kd": 0.0},
    "pd": {"controller.kind": "pid", "controller.ki": 0.0, "controller.kd": 1.0},
    "p": {"controller.kind": "pid", "controller.kp": 4000.0, "controller.ki": 0.0, "controller.kd": 0.0},
    "backstepping": {"controller.kind": "backstepping"},
    "backstepping-dob": {"controller.kind": "backstepping-dob"},
}
SCAN_UP_TO = 2e-2  # periods scanned for the limit [s]
FACTORS = (0.5, 0.8, 1.25, 2.0)  # periods around the limit
NO_LIMIT = (1e-4, 1e-3, 5e-3, 2e-2)  # periods to check when no limit is found up to SCAN_UP_TO


def _on_grid(t: float) -> float:
    return max(1, round(t / DT)) * DT


def _periods(sc) -> list[float]:
    g = guidance.check(sc.replace(**{"sim.control_period": SCAN_UP_TO}))
    safe = g.sampled_loop[1]
    if safe is not None and safe >= SCAN_UP_TO:
        return list(NO_LIMIT)
    assert safe is not None
    return [_on_grid(f * safe) for f in FACTORS]


CASES = [(name, f) for name in CONTROLLERS for f in range(len(FACTORS))]


@pytest.fixture(scope="module")
def continuous():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return {n: ehpy.simulate(BASE.replace(**c)).metrics for n, c in CONTROLLERS.items()}


@pytest.mark.parametrize("name,which", CASES, ids=[f"{n}-{w}" for n, w in CASES])
def test_sampled_verdict_matches_a_forced_run(name, which, continuous):
    sc = BASE.replace(**CONTROLLERS[name])
    t = _periods(sc)[which]
    at = sc.replace(**{"sim.control_period": t})
    rho = guidance.check(at).sampled_loop[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = ehpy.simulate(at)
    # bounded: finite and in range, with the law's effort that of the continuous loop; a diverging
    # sampled loop either blows up (status 1 / 2) or is held only by the valve and the pressure
    # range, at 3 to 80 times the continuous rms u (a coarse but stable period stays within 1 %)
    u = r.metrics["rms_u"]
    bounded = r.status == 0 and bool(np.isfinite(u)) and u < 2.0 * continuous[name]["rms_u"]
    assert (rho < 1) == bounded, (name, t, rho, r.status, u, continuous[name]["rms_u"])


def test_the_table_crosses_the_limit():
    # the table is only worth something when both verdicts occur for each loop with a limit
    for name, c in CONTROLLERS.items():
        sc = BASE.replace(**c)
        periods = _periods(sc)
        rhos = [guidance.check(sc.replace(**{"sim.control_period": t})).sampled_loop[0] for t in periods]
        if periods != list(NO_LIMIT):
            assert min(rhos) < 1 < max(rhos), (name, periods, rhos)
