"""ehpy: electro-hydraulic servo and pump-circuit simulation with a Rust core.

    import ehpy
    sc = ehpy.Scenario.builtin("paper")
    r = ehpy.simulate(sc)                # r.t, r["x1"], r.metrics, r.status
    b = ehpy.simulate_batch(sc, {"plant.beta_e": arr}, keep="metrics")
"""

from __future__ import annotations

import sys as _sys
from typing import Any

from ._core import __version__
from .analysis import fit as _fit_module
from .analysis import frequency, linear
from .analysis.convergence import convergence
from .analysis.fit import fit
from .analysis.frequency import frequency_response
from .analysis.linear import linearize, loop_gain, margins
from .build import build_info
from .errors import ScenarioError
from .network import Network
from .result import Result
from .scenario import Scenario
from .simulate import BatchResult, simulate, simulate_batch

__all__ = [
    "BatchResult",
    "Network",
    "Result",
    "Scenario",
    "ScenarioError",
    "__version__",
    "build_info",
    "convergence",
    "fit",
    "frequency_response",
    "linearize",
    "loop_gain",
    "margins",
    "montecarlo",
    "reliability",
    "sensitivity",
    "simulate",
    "simulate_batch",
    "tune",
    "worst_case",
]

# the modules' names before ehpy.analysis (ehpy.linear, ehpy.frequency, ehpy.fit) still import,
# as the same module objects; ``ehpy.fit`` itself stays the function
for _name, _module in (("linear", linear), ("frequency", frequency), ("fit", _fit_module)):
    _sys.modules.setdefault(f"{__name__}.{_name}", _module)



def montecarlo(study: Any, out: Any = None, client: Any = None, progress: bool = True, **kwargs: Any) -> Any:
    """Run a Monte-Carlo study.

    Parameters
    ----------
    study : str, path, dict or StudySpec
        A study file, the name of a built-in study, or the study as a dict (the keys of the
        study file, see docs/studies.md).
    out : str or path, optional
        The output directory: ``metrics.parquet``, ``summary.md``, the figures and the manifest
        that lets ``resume=True`` complete an interrupted study. None (the default) writes
        nothing: the study runs in a temporary directory, removed before returning, and the
        returned Study holds the table, the summary and the kept trajectories (no figures).
    client : distributed.Client or str, optional
        A Dask client or scheduler address; the chunks then run as tasks on the cluster, with
        the same numbers as a local run.
    progress : bool, default True
        Show a progress bar.
    **kwargs
        ``threads``, ``resume`` and ``chunk_size`` of :func:`ehpy.study.run_study`.

    Returns
    -------
    ehpy.study.Study
        ``metrics`` (a pandas DataFrame, one row per sample and controller), ``summary`` (the
        text of summary.md), ``out`` (the paths written, None when nothing was) and ``spec``.

    Raises
    ------
    ScenarioError
        For an invalid study, before any run starts.

    Examples
    --------
    >>> study = {"scenario": "paper", "n": 4, "set": {"sim.t_end": 0.2, "sim.t_skip": 0.1},
    ...          "vary": {"plant.m": {"dist": "uniform", "low": 8.0, "high": 12.0}}}
    >>> st = ehpy.montecarlo(study, progress=False)
    >>> len(st.metrics), st.out is None
    (4, True)
    """
    if out is None:
        from .study.runner import run_in_memory
        return run_in_memory(study, client=client, progress=progress, **kwargs)
    from .study import run_study
    return run_study(study, out=out, client=client, progress=progress, **kwargs)


def sensitivity(study: Any, out: Any = None, *, client: Any = None, progress: bool = True,
                threads: int | None = None, resume: bool = False, chunk_size: int | None = None,
                **table: Any) -> Any:
    """Global sensitivity indices of a study's metrics to its varied keys (docs/robustness.md).

    Parameters
    ----------
    study : ehpy.study.Study, str, path or dict
        A finished study with a ``[sensitivity]`` table (its indices come from its metric
        table), or anything :func:`montecarlo` takes: the study then runs first.
    out : str or path, optional
        Where the study runs and its files are written (``sensitivity.parquet`` beside the
        study's). None (the default) writes nothing, as :func:`montecarlo` with ``out=None``: the
        study runs in a temporary directory, removed before returning.
    client : distributed.Client or str, optional
        A Dask client or scheduler address for the runs.
    progress : bool, default True
        Show a progress bar.
    threads : int, optional
        Threads per process (default: all cores).
    resume : bool, default False
        Complete an interrupted study in ``out`` (needs ``out``).
    chunk_size : int, optional
        Samples per chunk.
    **table
        ``[sensitivity]`` keys to set or change (``method=``, ``metrics=``, …).

    Returns
    -------
    pandas.DataFrame
        One row per controller, metric and key: ``S1``, ``S1_conf``, ``ST``, ``ST_conf`` (Sobol)
        or ``mu_star``, ``mu_star_conf``, ``sigma`` (Morris); ``runs`` and ``failed``.

    Raises
    ------
    ScenarioError
        For an invalid study or ``[sensitivity]`` table, or ``resume`` without ``out``.

    See Also
    --------
    montecarlo : The study it runs.

    Examples
    --------
    >>> table = ehpy.sensitivity("sensitivity", out="gsa")  # doctest: +SKIP
    >>> table.sort_values("ST", ascending=False).head()  # doctest: +SKIP
    """
    from .study.sensitivity import sensitivity as run
    return run(study, out, client=client, progress=progress, threads=threads, resume=resume,
               chunk_size=chunk_size, **table)


def tune(study: Any, out: Any = None, *, resume: bool = False, threads: int | None = None,
         progress: bool = True, plots: bool = True) -> Any:
    """Tune a study's ``[tune]`` gains by CMA-ES over its uncertainty sample (docs/robustness.md).

    Parameters
    ----------
    study : str, path or dict
        A study file with a ``[tune]`` table, a built-in study name (``"tune"``) or the study
        as a dict.
    out : str or path, optional
        The output directory: ``tune.json`` (every evaluation, so a tuning can resume),
        ``convergence.png`` and ``ecdf.png``. None (the default) writes nothing, as
        :func:`montecarlo` with ``out=None``: the result holds tune.json's contents in ``data``
        (``out`` is None; no figures are drawn). ``ehpy tune`` writes to
        ``ehpy-results/tune-NAME`` unless given ``--out``.
    resume : bool, default False
        Continue a tuning saved in ``out`` (needs ``out``).
    threads : int, optional
        Threads (default: all cores).
    progress : bool, default True
        Show a progress bar.
    plots : bool, default True
        Draw the figures.

    Returns
    -------
    ehpy.study.tuning.TuneResult
        ``best`` (key to value), ``objective``, ``history``, ``validation`` (the tuned and the
        scenario's gains on fresh samples), ``baseline``, ``out`` and ``plots``.

    Raises
    ------
    ScenarioError
        For an invalid study or ``[tune]`` table, an ``out`` holding another tuning, or
        ``resume`` without ``out``.

    See Also
    --------
    montecarlo : Compare the tuned gains on a study.

    Examples
    --------
    >>> res = ehpy.tune("tune", out="tuned")  # doctest: +SKIP
    >>> res.best  # doctest: +SKIP
    """
    from .study.tuning import tune as run
    if out is None:
        if resume:
            raise ScenarioError("tune", "resume", True, "continues a tuning saved in out; give out=DIR")
        import tempfile
        from pathlib import Path
        with tempfile.TemporaryDirectory(prefix="ehpy-tune-") as tmp:
            res = run(study, Path(tmp) / "tune", threads=threads, progress=progress, plots=False)
        res.out, res.plots = None, []
        return res
    return run(study, out, resume=resume, threads=threads, progress=progress, plots=plots)


def worst_case(study: Any, out: Any = None, *, threads: int | None = None, progress: bool = True,
               plots: bool = True) -> Any:
    """Search the worst plant of a study's uncertainty set, per controller (docs/robustness.md).

    Parameters
    ----------
    study : str, path or dict
        A study file (its ``[worst_case]`` table: ``metric``, ``budget``, ``tail``, ``minimise``;
        every key has a default), a built-in study name or the study as a dict.
    out : str or path, optional
        The output directory: ``worst_case.json``, ``convergence.png`` and one
        ``worst-CONTROLLER.png`` per controller. None (the default) writes nothing: the search
        runs in a temporary directory, removed before returning.
    threads : int, optional
        Threads (default: all cores).
    progress : bool, default True
        Show a progress bar.
    plots : bool, default True
        Draw the figures.

    Returns
    -------
    ehpy.study.worst_case.WorstCaseResult
        ``result[controller]`` is that controller's entry of worst_case.json: ``worst`` (key to
        value), ``value``, ``index`` (the run's noise stream), ``runs``, ``mc_max`` (the largest
        value of a plain random sample of as many runs), ``failures``, ``history``; ``data`` is
        the whole file, ``out`` the directory (None when nothing was written).

    Raises
    ------
    ScenarioError
        For an invalid study or ``[worst_case]`` table, before any run.

    See Also
    --------
    reliability : How likely a failure is, rather than the worst point.

    Examples
    --------
    >>> study = {"scenario": "paper", "n": 8, "controllers": ["backstepping-dob"],
    ...          "set": {"sim.t_end": 0.2, "sim.t_skip": 0.1},
    ...          "vary": {"plant.kv": {"dist": "uniform", "rel": 0.2}},
    ...          "worst_case": {"metric": "max_abs_e", "budget": 40}}
    >>> res = ehpy.worst_case(study, progress=False)
    >>> e = res["backstepping-dob"]
    >>> e["runs"] <= 40, e["value"] >= e["mc_max"], sorted(e["worst"])
    (True, True, ['plant.kv'])
    """
    from .study.worst_case import worst_case as run
    return run(study, out, threads=threads, progress=progress, plots=plots)


def reliability(study: Any, out: Any = None, *, client: Any = None, progress: bool = True,
                threads: int | None = None, resume: bool = False, chunk_size: int | None = None,
                **table: Any) -> Any:
    """Estimate the probability of a rare event over a study's uncertainty (docs/robustness.md).

    Parameters
    ----------
    study : str, path or dict
        A study with a ``[reliability]`` table (``event``, ``method``, ``target_cov``,
        ``budget``), a built-in study name or the study as a dict.
    out : str or path, optional
        The output directory: ``reliability.json``, ``reliability.md``, ``reliability.png``
        and ``metrics.parquet`` (every run). None writes nothing: the estimate runs in a
        temporary directory, removed before returning.
    client : distributed.Client or str, optional
        A Dask client or scheduler address for the runs.
    progress : bool, default True
        Show a progress bar.
    threads : int, optional
        Threads per process (default: all cores).
    resume : bool, default False
        Complete an interrupted estimate in ``out``.
    chunk_size : int, optional
        Runs per chunk (the unit written to disk and resumed).
    **table
        ``[reliability]`` keys to set or change (``method=``, ``budget=``, …).

    Returns
    -------
    dict
        The contents of reliability.json: per controller (``["controllers"][name]``) ``p_f``,
        ``cov``, ``ci95``, ``runs``, ``events``, ``failed_runs``, and with ``form-is`` the
        ``design_point`` and ``beta``.

    Raises
    ------
    ScenarioError
        For an invalid study or ``[reliability]`` table, before any run.

    See Also
    --------
    worst_case : The worst point of the set, rather than a probability.

    Examples
    --------
    >>> study = {"scenario": "paper", "n": 50, "controllers": ["backstepping-dob"],
    ...          "set": {"sim.t_end": 0.2, "sim.t_skip": 0.1},
    ...          "vary": {"plant.kv": {"dist": "normal", "rel": 0.1}},
    ...          "reliability": {"event": {"metric": "max_abs_e", "above": 2e-4}, "method": "mc",
    ...                          "budget": 200, "target_cov": 0.5}}
    >>> res = ehpy.reliability(study, progress=False)
    >>> e = res["controllers"]["backstepping-dob"]
    >>> e["runs"] <= 200, e["ci95"][0] <= e["p_f"] <= e["ci95"][1]
    (True, True)
    """
    from .study.reliability import reliability as run
    return run(study, out, client=client, progress=progress, threads=threads, resume=resume,
               chunk_size=chunk_size, **table)
