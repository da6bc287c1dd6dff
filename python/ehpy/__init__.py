"""ehpy: electro-hydraulic servo and pump-circuit simulation with a Rust core.

    import ehpy
    sc = ehpy.Scenario.builtin("paper")
    r = ehpy.simulate(sc)                # r.t, r["x1"], r.metrics, r.status
    b = ehpy.simulate_batch(sc, {"plant.beta_e": arr}, keep="metrics")
"""

from __future__ import annotations

from typing import Any

from ._core import __version__
from .errors import ScenarioError
from .result import Result
from .scenario import Scenario
from .simulate import BatchResult, simulate, simulate_batch

__all__ = [
    "BatchResult",
    "Result",
    "Scenario",
    "ScenarioError",
    "__version__",
    "montecarlo",
    "sensitivity",
    "simulate",
    "simulate_batch",
    "tune",
]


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


def sensitivity(study: Any, *args: Any, **kwargs: Any) -> Any:
    """Global sensitivity indices of a study (``[sensitivity]``) as a DataFrame; see ``ehpy.study.sensitivity.sensitivity``."""
    from .study.sensitivity import sensitivity as run
    return run(study, *args, **kwargs)


def tune(study: Any, *args: Any, **kwargs: Any) -> Any:
    """Robust gain tuning of a study's ``[tune]`` keys (CMA-ES); see ``ehpy.study.tuning.tune``."""
    from .study.tuning import tune as run
    return run(study, *args, **kwargs)
