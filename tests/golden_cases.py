"""The golden runs: one definition shared by the generator and the test."""

from __future__ import annotations

from typing import Callable

import ehpy
import numpy as np

KEEP_EVERY = 20  # saved samples kept in the files (every 20th keeps them small)
# each run's step-size verdict beside the metrics, added after the golden files were written
STEP_COLUMNS = ("dt_over_limit", "dt_limit")


def _servo(**over: object) -> Callable[[], dict[str, np.ndarray]]:
    def run() -> dict[str, np.ndarray]:
        sc = ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 1.0, **over})
        return _pack(ehpy.simulate(sc))
    return run


def _builtin(name: str, **over: object) -> Callable[[], dict[str, np.ndarray]]:
    def run() -> dict[str, np.ndarray]:
        sc = ehpy.Scenario.builtin(name)
        if over:
            sc = sc.replace(**over)
        return _pack(ehpy.simulate(sc))
    return run


def _pack(r: ehpy.Result) -> dict[str, np.ndarray]:
    out = {"t": np.asarray(r.t)[::KEEP_EVERY]}
    for k in r:
        a = np.asarray(r[k])
        out["sig_" + k] = a[::KEEP_EVERY]
    for k, v in r.metrics.items():
        out["met_" + k] = np.asarray(v, dtype=np.float64)
    out["status"] = np.asarray(r.status)
    return out


def _noisy_batch() -> dict[str, np.ndarray]:
    sc = ehpy.Scenario.builtin("paper").replace(**{
        "sim.t_end": 0.6, "noise.position_std": 2e-6, "noise.seed": 7, "controller.l3": 200.0})
    n = 20
    ov = {"plant.beta_e": np.linspace(1.2e9, 2.4e9, n), "plant.m": np.linspace(5.0, 30.0, n)}
    b = ehpy.simulate_batch(sc, ov, keep="trajectories", threads=2, first_index=3)
    out = {"metrics_" + name: np.asarray(b.metrics[name], dtype=np.float64) for name in b.metrics.dtype.names
           if name not in STEP_COLUMNS}
    for k in ("x1", "u", "d_hat"):
        out["traj_" + k] = np.asarray(b[k])[:, ::KEEP_EVERY]
    return out


def _circuit_batch() -> dict[str, np.ndarray]:
    sc = ehpy.Scenario.builtin("hydcyl4")
    n = 6
    ov = {"pump.c2": np.linspace(2e-9, 4e-9, n), "cylinder[2].k": np.linspace(1e4, 2e4, n)}
    b = ehpy.simulate_batch(sc, ov, keep="metrics", threads=2)
    return {"metrics_" + name: np.asarray(b.metrics[name], dtype=np.float64) for name in b.metrics.dtype.names
            if name not in STEP_COLUMNS}


CASES: dict[str, Callable[[], dict[str, np.ndarray]]] = {
    "paper": _builtin("paper"),
    "sampled": _servo(**{"sim.control_period": 1e-4}),
    "pid": _servo(**{"controller.kind": "pid"}),
    "implicit": _servo(**{"sim.method": "implicit", "sim.dt": 5e-5, "sim.save_every": 2}),
    "dob2_noise": _servo(**{"controller.l3": 300.0, "noise.position_std": 1e-6, "noise.seed": 3}),
    "limit_lag": _servo(**{"plant.u_max": 0.8, "plant.valve_tau": 2e-3}),
    "backstepping_measured": _servo(**{"controller.kind": "backstepping", "controller.velocity": "measured"}),
    "pump_fed": _builtin("pump-fed"),
    "hydcyl": _builtin("hydcyl"),
    "hydcyl4": _builtin("hydcyl4"),
    "hydrod": _builtin("hydrod"),
    "noisy_batch": _noisy_batch,
    "circuit_batch": _circuit_batch,
}


def run_case(name: str) -> dict[str, np.ndarray]:
    return CASES[name]()
