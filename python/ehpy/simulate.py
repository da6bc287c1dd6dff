"""Single and batch simulation: a scenario goes to its model, which runs it in the core."""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from typing import Any, Callable

import numpy as np

from . import guidance
from .errors import ScenarioError
from .models import MODELS
from .models.servo import SERVO_METRICS, SERVO_SIGNALS
from .result import BatchResult, Result
from .scenario import Scenario
from .schema import did_you_mean
from .status import INVALID

__all__ = ["SERVO_METRICS", "SERVO_SIGNALS", "BatchResult", "simulate", "simulate_batch"]

KEEP = ("metrics", "trajectories")


def _takes_law(sc: Scenario) -> None:
    """Refuses ``controller=`` on a scenario whose model runs no law written in Python."""
    if not sc.model_impl.python_laws:
        names = " or ".join(f'"{n}"' for n, m in MODELS.items() if m.python_laws)
        raise ScenarioError(sc.source, "model", sc.model, f"a law written in Python drives a scenario of "
                            f"model = {names} only")


def _as_scenario(sc: Scenario | str | os.PathLike) -> Scenario:
    return sc if isinstance(sc, Scenario) else Scenario.from_arg(os.fspath(sc))


def simulate(scenario: Scenario | str | os.PathLike, *, force: bool | None = None,
             controller: Callable[..., Any] | None = None) -> Result:
    """Run one scenario.

    Before the run the step-size guidance (docs/numerics.md) estimates the scenario's fastest
    modes: a dt (or control period) beyond the chosen method's stability limit is refused, and
    a stable but inaccurate step warns.

    Parameters
    ----------
    scenario : Scenario, str or path
        A Scenario, a scenario file, or the name of a built-in scenario.
    force : bool, optional
        Run even when dt is beyond the method's stability limit (default: the scenario's
        ``sim.force``).
    controller : callable, optional
        A law written in Python (docs/laws.md), called once per ``sim.control_period`` as
        ``law(t, meas, ref, state)`` with floats; it returns u or a dict ``{"u": u, ...}`` of
        extra signals (kept in ``Result.law_signals``). Default: the scenario's own controller.

    Returns
    -------
    Result
        The saved signals, the metrics (docs/metrics.md) and the status (docs/status.md).

    Raises
    ------
    ScenarioError
        For an invalid scenario, or a step beyond the stability limit (the message names the
        limit and suggests ``method = "implicit"`` or a smaller dt) unless ``force``; with
        ``controller``, a control period of 0.
    ehpy.law.LawError
        When ``controller`` raises (the message names the law and the time) or returns no
        number.

    Warns
    -----
    ehpy.guidance.StepSizeWarning
        When the step is stable but inaccurate.

    See Also
    --------
    simulate_batch : Many variants of a scenario at once.

    Examples
    --------
    >>> sc = ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.2, "sim.t_skip": 0.1})
    >>> r = ehpy.simulate(sc)
    >>> r.status, r.status_text, len(r.t)
    (0, 'ok', 2001)
    >>> r.metrics["max_abs_e"] < 1e-5
    True
    """
    sc = _as_scenario(scenario)
    if controller is not None:
        # the guidance analyses the scenario's own law; a Python law is the user's to judge
        _takes_law(sc)
        return sc.model_impl.run(sc, controller=controller)  # type: ignore[call-arg]
    guidance.enforce(sc, force, stacklevel=2)
    return sc.model_impl.run(sc)


def simulate_batch(scenario: Scenario | str | os.PathLike, overrides: Mapping[str, Any], keep: str = "metrics",
                   threads: int | None = None, progress: bool | Callable[[int], None] = False,
                   first_index: int = 0, controller: Callable[..., Any] | None = None) -> BatchResult:
    """Run N variants of a scenario in the Rust core, in parallel, with the GIL released.

    Run i is the scenario with each overridden key set to its i-th value. The overrides follow
    the rule of every change (docs/keys.md): ``plant.X`` moves the true plant while the
    controller keeps its nominal model, ``controller.model.X`` the controller's model only,
    ``plant+model.X`` both. Results are bit-identical for any thread count; run i's noise comes
    from (``noise.seed``, ``first_index + i``), so a batch split into chunks, each with its own
    ``first_index``, gives the numbers of one batch. No run is refused for its step size (a
    study may cross a stability limit on purpose: such a run reports status 1 and ``t_stop``),
    but each carries its own step-size verdict: the table's ``dt_over_limit`` is 1 where the run
    alone would be refused (it may be wrong even with status 0), 0 where not, NaN where not
    assessed, and ``dt_limit`` its limit dt [s] (docs/numerics.md). A failing run never fails
    the batch: it has its own status, and a run whose values are invalid (e.g. a negative
    ``cylinder[1].k``) status 3 with its reason in ``invalid``.

    Parameters
    ----------
    scenario : Scenario, str or path
        The base scenario, a scenario file or the name of a built-in scenario.
    overrides : mapping of str to array_like
        Numeric scenario keys (``"plant.beta_e"``, ``"controller.k1"``, …) to N-long arrays.
        The servo takes every numeric key of docs/keys.md, ``plant.x0_1`` … ``plant.x0_3`` and
        ``plant+model.X``; a circuit takes ``pump.c2``, ``pump.q_scale`` (a factor on the pump
        flow table), ``valve.cd`` / ``rho`` / ``c1``, ``cylinder[i].k`` / ``ac`` / ``v30`` /
        ``beta`` / ``p3_0`` / ``cd`` / ``rho`` / ``c1`` (i from 1), ``rod.m`` / ``inertia`` /
        ``length`` / ``g`` and ``sim.t_skip``.
    keep : {"metrics", "trajectories"}, default "metrics"
        Keep the metrics only (memory O(N)) or the saved signals of every run too.
    threads : int, optional
        Threads to run on (default: all cores).
    progress : bool or callable, default False
        Show a progress bar, or call ``progress(runs_done)`` as runs finish.
    first_index : int, default 0
        The global index of run 0, for the noise of a chunk of a larger batch.
    controller : callable, optional
        A law written in Python (docs/laws.md), called once per control period for all N runs
        at once: ``meas`` and ``ref`` hold (N,) arrays, u is a number or an (N,) array. A law
        that raises ends the batch's runs with status 5 and its message in ``invalid``.

    Returns
    -------
    BatchResult
        The metric table (the overridden keys, every metric, then ``dt_over_limit`` and
        ``dt_limit``, one row per run), the kept trajectories and the reasons of invalid runs.

    Raises
    ------
    ScenarioError
        For an invalid base scenario, or a key that cannot be overridden (with a suggestion).
    ValueError
        For arrays that are not 1-D or not all of one length, or an unknown ``keep``.

    Warns
    -----
    ehpy.guidance.StepSizeWarning
        Once, when runs are beyond their own stability limit (how many, and the first), unless
        ``sim.force`` is set.

    See Also
    --------
    simulate : One run.
    montecarlo : A whole study from a file: sampling, chunks, resume, summary and plots.

    Examples
    --------
    >>> import numpy as np
    >>> sc = ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.2, "sim.t_skip": 0.1})
    >>> b = ehpy.simulate_batch(sc, {"plant.beta_e": np.array([1.2e9, 1.8e9, 2.4e9])})
    >>> len(b), b.status.tolist()
    (3, [0, 0, 0])
    >>> df = b.to_pandas()
    >>> df.attrs["units"]["plant.beta_e"], df.attrs["units"]["rmse_e"]
    ('Pa', 'm')
    """
    sc = _as_scenario(scenario)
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
        why = model.unused(sc.resolved, k)
        if why:
            raise ScenarioError(sc.source, k, "override", why)
        raw = np.asarray(overrides[k])
        if raw.dtype.kind not in "iuf":
            # complex, text, booleans and mixed objects are no numbers (np.float64 would cast them)
            raise ScenarioError(sc.source, k, overrides[k], "overrides must be real numbers (int or float arrays)")
        try:
            a = raw.astype(np.float64)
        except OverflowError:
            raise ScenarioError(sc.source, k, "override", "an integer beyond the range of a float") from None
        if a.ndim != 1:
            raise ValueError(f"overrides[{k!r}] must be a 1-D array, got shape {a.shape}")
        if n is not None and len(a) != n:
            raise ValueError(f"overrides[{k!r}] has {len(a)} values, others have {n}")
        n = len(a)
        cols[k] = a
    if n is None:
        n = 1
    threads = _count_arg("threads", threads, 1, _MAX_THREADS, none_ok=True)
    first_index = _count_arg("first_index", first_index, 0, 2 ** 62)
    refused = _refused_runs(sc, model, cols, n)
    # a refused run's values go to the core as NaN, which it refuses at once (status 3)
    core_cols = {k: v.copy() for k, v in cols.items()}
    for i in refused:
        for v in core_cols.values():
            v[i] = np.nan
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
    if controller is not None:
        _takes_law(sc)
        out = model.batch(sc, cols, n, want, threads, None, int(first_index),
                          controller=controller)  # type: ignore[call-arg]
        # the guidance analyses the scenario's own law: a Python law's runs are not assessed
        out.add_columns({"dt_over_limit": np.full(n, np.nan), "dt_limit": np.full(n, np.nan)})
        if cb is not None:
            cb(n)
        if bar is not None:
            bar.close()
        return out
    try:
        b = model.batch(sc, core_cols, n, want, threads, cb, int(first_index))
    finally:
        if bar is not None:
            bar.close()
    for k, v in cols.items():
        b.metrics[k] = v  # the table keeps the values asked for
    if refused:
        rows = np.fromiter(refused, dtype=np.int64)
        for m in b.metric_names:
            b.metrics[m][rows] = INVALID if m == "status" else np.nan
        for tr in b.trajectories.values():
            tr[rows] = np.nan
        b.invalid.update(refused)
    _mark_step_size(b, sc, model, cols, n, threads, stacklevel=3)
    return b


def _mark_step_size(b: BatchResult, sc: Scenario, model: Any, cols: Mapping[str, np.ndarray], n: int,
                    threads: int | None, stacklevel: int) -> None:
    """Adds each run's own step-size verdict to the table (docs/numerics.md): ``dt_over_limit`` 1
    where that run alone would be refused (verdict unstable), 0 where not, NaN where not
    assessed (values refused); ``dt_limit`` the limit dt [s] of its method. Warns once (unless
    ``sim.force``) when any run is over its limit: the batch ran it anyway."""
    verdict, limit = model.guidance_batch(sc, cols, n, threads)
    ok = (verdict >= 0) & (b.status != INVALID)
    over = np.where(ok, (verdict == 2).astype(np.float64), np.nan)
    b.add_columns({"dt_over_limit": over, "dt_limit": np.where(ok, limit, np.nan)})
    k = int(np.sum(over == 1))
    if not k or sc.get("sim.force"):
        return
    g = guidance.check(sc)
    i = int(np.flatnonzero(over == 1)[0])
    dt = float(cols["sim.dt"][i]) if "sim.dt" in cols else float(sc.get("sim.dt"))
    why = (f"sim.dt = {dt:g} s > its {g.method} limit {guidance._e(float(limit[i]))} s" if dt > limit[i] else
           "its sampled loop at sim.control_period diverges")
    head = f"{g.refusal()} (a batch runs anyway: each run reports its own status); " if g.unstable else \
        f"{sc.source}: "
    warnings.warn(f"{head}{k} of {n} runs are beyond their own step-size limit and would be refused alone "
                  f"(the first, run {i}: {why}); they ran anyway, marked dt_over_limit = 1: their results may "
                  "be wrong even with status 0 (docs/numerics.md)", guidance.StepSizeWarning,
                  stacklevel=stacklevel)


_MAX_THREADS = max(256, 4 * (os.cpu_count() or 1))


def check_threads(threads: Any, opt: str = "--threads") -> int | None:
    """A thread count as every command takes it (None: all cores), else a ScenarioError."""
    if threads is None:
        return None
    if isinstance(threads, (bool, np.bool_)) or not isinstance(threads, (int, np.integer)) \
            or not 1 <= threads <= _MAX_THREADS:
        raise ScenarioError(opt, "", threads, f"must be an integer from 1 to {_MAX_THREADS}")
    return int(threads)


def _count_arg(name: str, v: Any, lo: int, hi: int, none_ok: bool = False) -> Any:
    if v is None and none_ok:
        return None
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise TypeError(f"{name} = {v!r}: must be an integer from {lo} to {hi}")
    if not lo <= v <= hi:
        raise ValueError(f"{name} = {v!r}: must be an integer from {lo} to {hi}")
    return int(v)


def _refused_runs(sc: Scenario, model: Any, cols: Mapping[str, np.ndarray], n: int) -> dict[int, str]:
    """Run index to the reason ``replace()`` refuses its values: a batch run passes the checks
    of a single scenario (ranges, types, t_skip < t_end, times on the grid).

    Columns whose checks are their schema range alone are checked at once; ``replace()`` (a
    scenario made, about 0.2 ms) is asked only of the rows that fail, or of every row when a
    column's check needs other keys. The core checks each row's configuration again.
    """
    refused: dict[int, str] = {}
    seen: dict[tuple[float, ...], str | None] = {}
    keys = list(cols)
    suspect = np.zeros(n, dtype=bool)
    for k in keys:
        spec = model.key_spec(sc.resolved, k) if model.checked_alone(k) else None
        if spec is None:
            suspect[:] = True
            break
        suspect |= ~spec.passes(cols[k])
    for i in map(int, np.flatnonzero(suspect)):
        vals = tuple(float(cols[k][i]) for k in keys)
        if vals not in seen:
            try:
                sc.replace(**dict(zip(keys, vals)))
                seen[vals] = None
            except ScenarioError as e:
                seen[vals] = str(e).removeprefix(f"{sc.source}: ") if sc.source else str(e)
        reason = seen[vals]
        if reason is not None:
            refused[i] = reason
    return refused

