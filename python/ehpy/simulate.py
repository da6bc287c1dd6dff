"""Single and batch simulation: a scenario goes to its model, which runs it in the core."""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from typing import Any, Callable

import numpy as np

from . import guidance
from .errors import ScenarioError
from .models.servo import SERVO_METRICS, SERVO_SIGNALS
from .result import BatchResult, Result
from .scenario import Scenario
from .schema import did_you_mean

__all__ = ["SERVO_METRICS", "SERVO_SIGNALS", "BatchResult", "simulate", "simulate_batch"]

KEEP = ("metrics", "trajectories")


def _as_scenario(sc: Scenario | str | os.PathLike) -> Scenario:
    return sc if isinstance(sc, Scenario) else Scenario.from_arg(os.fspath(sc))


def simulate(scenario: Scenario | str | os.PathLike, *, force: bool | None = None) -> Result:
    """Runs one scenario (a Scenario, a file path or a built-in name) and returns its Result.

    Before the run the step-size guidance (:mod:`ehpy.guidance`) estimates the scenario's fastest
    modes: a dt (or control period) beyond the chosen method's stability limit is refused with a
    :class:`ScenarioError` that names the limit and suggests ``method = "implicit"`` or a dt,
    unless ``force`` (default: the scenario's ``sim.force``); a stable but inaccurate step warns
    (:class:`ehpy.guidance.StepSizeWarning`).
    """
    sc = _as_scenario(scenario)
    guidance.enforce(sc, force, stacklevel=2)
    return sc.model_impl.run(sc)


def simulate_batch(scenario: Scenario | str | os.PathLike, overrides: Mapping[str, Any], keep: str = "metrics",
                   threads: int | None = None, progress: bool | Callable[[int], None] = False,
                   first_index: int = 0) -> BatchResult:
    """Runs N variants of a scenario in Rust on `threads` threads (default: all cores), GIL released.

    ``overrides`` maps numeric scenario keys (``"plant.beta_e"``, ``"controller.k1"``, …) to
    N-long arrays; run i is the scenario with those keys set to their i-th values (the controller
    keeps its nominal model unless ``controller.model.*`` keys are overridden). ``keep`` is
    ``"metrics"`` (memory O(N)) or ``"trajectories"``.

    Circuit scenarios (``model = "circuit"``) take the keys of :func:`ehpy.models.circuit.batch_keys`:
    ``pump.c2``, ``pump.q_scale`` (a factor on the pump flow table, batch-only), ``valve.cd`` /
    ``rho`` / ``c1`` (for the cylinders that inherit them), ``cylinder[i].k`` / ``ac`` / ``v30`` /
    ``beta`` / ``p3_0`` / ``cd`` / ``rho`` / ``c1`` (i from 1), ``rod.m`` / ``inertia`` / ``length`` /
    ``g`` and ``sim.t_skip``; the metrics are the circuit's (:data:`ehpy.models.circuit.METRIC_DOC`) and the
    kept trajectories ``q_pump`` and ``p1`` (N, T), ``p2``, ``p3``, ``x``, ``v``, ``q``, ``area``
    (N, T, cylinders) and with a rod ``z``, ``z_dot``, ``theta``, ``theta_dot`` (N, T). A run whose values are invalid (e.g. a negative
    ``cylinder[1].k``) has status 3 and its reason in ``invalid``; circuits have no noise, so
    ``first_index`` does not matter there. Results are bit-identical for any thread
    count; run i's noise comes from (noise.seed, first_index + i), so a batch split into chunks
    (each with its own ``first_index``) gives the numbers of one batch. A failing run has its own
    status.

    No run is refused for its step size (a study may cross a stability limit on purpose: such a
    run reports status 1 and ``t_stop``); when the base scenario itself is beyond its method's
    limit (see :mod:`ehpy.guidance`) a :class:`ehpy.guidance.StepSizeWarning` says so, unless
    ``sim.force`` is set.
    """
    sc = _as_scenario(scenario)
    if not sc.get("sim.force"):
        g = guidance.check(sc)
        if g.unstable:
            warnings.warn(f"{g.refusal()} (a batch runs anyway: each run reports its own status)",
                          guidance.StepSizeWarning, stacklevel=2)
    if keep not in KEEP:
        raise ValueError(f"keep = {keep!r}: must be 'metrics' or 'trajectories'")
    model = sc.model_impl
    allowed = set(model.batch_keys(sc.resolved))
    cols: dict[str, np.ndarray] = {}
    n = None
    for k in overrides:
        if k not in allowed:
            raise ScenarioError(sc.source, k, "override", "not a numeric scenario key"
                                + (did_you_mean(k, allowed) or ";") + " numeric keys: " + ", ".join(sorted(allowed)))
        a = np.asarray(overrides[k], dtype=np.float64)
        if a.ndim != 1:
            raise ValueError(f"overrides[{k!r}] must be a 1-D array, got shape {a.shape}")
        if n is not None and len(a) != n:
            raise ValueError(f"overrides[{k!r}] has {len(a)} values, others have {n}")
        n = len(a)
        cols[k] = a
    if n is None:
        n = 1
    want = keep == "trajectories"
    model.check_fits(sc, n, want)
    bar = None
    cb: Callable[[int], None] | None = None
    if callable(progress):
        cb = progress
    elif progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=n, unit="run", disable=None)

        def cb(d: int) -> None:
            bar.update(d - bar.n)
    try:
        return model.batch(sc, cols, n, want, threads, cb, int(first_index))
    finally:
        if bar is not None:
            bar.close()
