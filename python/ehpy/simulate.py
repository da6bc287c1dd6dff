"""Single and batch simulation over the Rust core."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any, Callable

import numpy as np

from . import _core
from .errors import ScenarioError
from .result import Result
from .scenario import Scenario

SERVO_SIGNALS: Sequence[str] = tuple(_core.SERVO_SIGNALS)
SERVO_METRICS: Sequence[str] = tuple(_core.SERVO_METRICS)
_SERVO_KEYS = frozenset(_core.SERVO_NUMERIC_KEYS)


def _available_bytes() -> float:
    try:
        return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover - non-POSIX
        return 8e9


def _as_scenario(sc: Scenario | str | os.PathLike) -> Scenario:
    return sc if isinstance(sc, Scenario) else Scenario.from_arg(os.fspath(sc))


def _check_fits(sc: Scenario, n: int, keep: bool) -> None:
    sim = sc.resolved["sim"]
    n_saved = round(sim["t_end"] / sim["dt"]) // sim["save_every"] + 1
    need = 8.0 * n * (len(SERVO_METRICS) + (len(SERVO_SIGNALS) * n_saved if keep else 0))
    avail = 0.8 * _available_bytes()
    if need > avail:
        raise ScenarioError(sc.source, "sim.save_every" if keep else "n", sc.get("sim.save_every") if keep else n,
                            f"the results would need {need / 1e9:.2f} GB, more than the {avail / 1e9:.2f} GB "
                            "of memory free; raise sim.save_every, shorten sim.t_end or keep metrics only")


def simulate(scenario: Scenario | str | os.PathLike, *, force: bool | None = None) -> Result:
    """Runs one scenario (a Scenario, a file path or a built-in name) and returns its Result.

    Before the run the step-size guidance (:mod:`ehpy.guidance`) estimates the scenario's fastest
    modes: a dt (or control period) beyond the chosen method's stability limit is refused with a
    :class:`ScenarioError` that names the limit and suggests ``method = "implicit"`` or a dt,
    unless ``force`` (default: the scenario's ``sim.force``); a stable but inaccurate step warns
    (:class:`ehpy.guidance.StepSizeWarning`).
    """
    from .guidance import enforce
    sc = _as_scenario(scenario)
    enforce(sc, force, stacklevel=2)
    if sc.model == "circuit":
        from . import circuit
        return circuit.simulate(sc.resolved, sc.source)
    _check_fits(sc, 1, True)
    out = _core.simulate_servo_batch(*sc.core_args(), [], np.zeros((1, 0)), True, 1)
    traj = out["traj"][0]
    signals = {name: traj[i] for i, name in enumerate(SERVO_SIGNALS)}
    row = out["metrics"][0]
    metrics = {name: float(row[i]) for i, name in enumerate(SERVO_METRICS)}
    return Result(out["t"], signals, metrics, int(metrics["status"]), sc.to_toml(), sc.model)


def _check_fits_circuit(sc: Scenario, n: int, keep: bool) -> None:
    sim = sc.resolved["sim"]
    n_saved = round(sim["t_end"] / sim["dt"]) // sim["save_every"] + 1
    ncyl, rod = len(sc.resolved["cylinder"]), "rod" in sc.resolved
    m = 8 + 5 * ncyl + (5 if rod else 0)
    signals = (len(_core.CIRCUIT_SCALAR_SIGNALS) + len(_core.CIRCUIT_CYLINDER_SIGNALS) * ncyl
               + (len(_core.CIRCUIT_ROD_SIGNALS) if rod else 0))
    need = 8.0 * n * (m + (signals * n_saved if keep else 0))
    avail = 0.8 * _available_bytes()
    if need > avail:
        raise ScenarioError(sc.source, "sim.save_every" if keep else "n", sc.get("sim.save_every") if keep else n,
                            f"the results would need {need / 1e9:.2f} GB, more than the {avail / 1e9:.2f} GB "
                            "of memory free; raise sim.save_every, shorten sim.t_end or keep metrics only")


def _circuit_batch(sc: Scenario, overrides: dict[str, np.ndarray], n: int, keep: bool, threads: int | None,
                   cb: Callable[[int], None] | None) -> BatchResult:
    from . import circuit
    keys, cols = circuit.batch_columns(sc.resolved, overrides)
    values = np.ascontiguousarray(np.column_stack(cols)) if cols else np.zeros((n, 0))
    try:
        out = _core.simulate_circuit_batch(circuit.core_args(sc.resolved), keys, values, keep=keep,
                                           threads=threads, progress=cb)
    except ValueError as e:
        raise ScenarioError(sc.source, "", "", str(e)) from None
    b = BatchResult(overrides, out["metrics"], out["t"], out["traj"], out["invalid"], list(out["names"]),
                    tuple(_core.CIRCUIT_SCALAR_SIGNALS))
    if keep:
        # per-cylinder signals (N, T, cylinders), like a single Result's (T, cylinders)
        tc = out["traj_cylinder"]
        for i, name in enumerate(_core.CIRCUIT_CYLINDER_SIGNALS):
            b.trajectories[name] = tc[:, i]
        if out["traj_rod"] is not None:
            for i, name in enumerate(_core.CIRCUIT_ROD_SIGNALS):
                b.trajectories[name] = out["traj_rod"][:, i, :]
    return b


class BatchResult:
    """Results of a batch: ``metrics`` (a numpy structured array, one row per run, with the
    overridden keys and every metric), ``trajectories`` (signal name → (N, T) array) when kept."""

    def __init__(self, overrides: Mapping[str, np.ndarray], metrics: np.ndarray, t: np.ndarray | None,
                 traj: np.ndarray | None, invalid: Sequence[Any], metric_names: Sequence[str] = SERVO_METRICS,
                 signal_names: Sequence[str] = SERVO_SIGNALS):
        n = metrics.shape[0]
        fields = [(k, "f8") for k in overrides] + [(m, "i8" if m == "status" else "f8") for m in metric_names]
        table = np.empty(n, dtype=fields)
        for k, v in overrides.items():
            table[k] = v
        for i, m in enumerate(metric_names):
            table[m] = metrics[:, i]
        self.metrics = table
        self.metric_names: tuple[str, ...] = tuple(metric_names)
        self.t = t
        self.invalid: dict[int, str] = {int(i): str(msg) for i, msg in invalid}
        self.trajectories: dict[str, np.ndarray] = (
            {name: traj[:, i, :] for i, name in enumerate(signal_names)} if traj is not None else {})

    def __len__(self) -> int:
        return len(self.metrics)

    @property
    def status(self) -> np.ndarray:
        return self.metrics["status"]

    def to_pandas(self) -> Any:
        import pandas as pd
        return pd.DataFrame(self.metrics)

    def __getitem__(self, name: str) -> np.ndarray:
        if name in self.metrics.dtype.names:
            return self.metrics[name]
        return self.trajectories[name]


def simulate_batch(scenario: Scenario | str | os.PathLike, overrides: Mapping[str, Any], keep: str = "metrics",
                   threads: int | None = None, progress: bool | Callable[[int], None] = False,
                   first_index: int = 0) -> BatchResult:
    """Runs N variants of a scenario in Rust on `threads` threads (default: all cores), GIL released.

    ``overrides`` maps numeric scenario keys (``"plant.beta_e"``, ``"controller.k1"``, …) to
    N-long arrays; run i is the scenario with those keys set to their i-th values (the controller
    keeps its nominal model unless ``controller.model.*`` keys are overridden). ``keep`` is
    ``"metrics"`` (memory O(N)) or ``"trajectories"``.

    Circuit scenarios (``model = "circuit"``) take the keys of :func:`ehpy.circuit.batch_keys`:
    ``pump.c2``, ``pump.q_scale`` (a factor on the pump flow table, batch-only), ``valve.cd`` /
    ``rho`` / ``c1`` (for the cylinders that inherit them), ``cylinder[i].k`` / ``ac`` / ``v30`` /
    ``beta`` / ``p3_0`` / ``cd`` / ``rho`` / ``c1`` (i from 1), ``rod.m`` / ``inertia`` / ``length`` /
    ``g`` and ``sim.t_skip``; the metrics are the circuit's (:data:`ehpy.circuit.METRIC_DOC`) and the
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
        from .guidance import StepSizeWarning, check
        g = check(sc)
        if g.unstable:
            import warnings
            warnings.warn(f"{g.refusal()} (a batch runs anyway: each run reports its own status)",
                          StepSizeWarning, stacklevel=2)
    if keep not in ("metrics", "trajectories"):
        raise ValueError(f"keep = {keep!r}: must be 'metrics' or 'trajectories'")
    keys = list(overrides)
    circ = sc.model == "circuit"
    if circ:
        from . import circuit
        allowed = set(circuit.batch_keys(sc.resolved))
    else:
        allowed = _SERVO_KEYS
    cols = []
    n = None
    for k in keys:
        if k not in allowed:
            raise ScenarioError(sc.source, k, "override", "not a numeric scenario key; numeric keys: "
                                + ", ".join(sorted(allowed)))
        a = np.asarray(overrides[k], dtype=np.float64)
        if a.ndim != 1:
            raise ValueError(f"overrides[{k!r}] must be a 1-D array, got shape {a.shape}")
        if n is not None and len(a) != n:
            raise ValueError(f"overrides[{k!r}] has {len(a)} values, others have {n}")
        n = len(a)
        cols.append(a)
    if n is None:
        n = 1
    values = np.column_stack(cols) if cols else np.zeros((n, 0))
    values = np.ascontiguousarray(values)
    want = keep == "trajectories"
    if circ:
        _check_fits_circuit(sc, n, want)
    else:
        _check_fits(sc, n, want)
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
        if circ:
            return _circuit_batch(sc, dict(zip(keys, cols)), n, want, threads, cb)
        out = _core.simulate_servo_batch(*sc.core_args(), keys, values, want, threads, cb, None, int(first_index))
    finally:
        if bar is not None:
            bar.close()
    return BatchResult({k: c for k, c in zip(keys, cols)}, out["metrics"], out["t"], out["traj"], out["invalid"])
