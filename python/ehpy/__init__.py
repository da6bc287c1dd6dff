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


def montecarlo(study: Any, client: Any = None, progress: bool = True, **kwargs: Any) -> Any:
    """Runs a Monte-Carlo study file (docs/studies.md); see ``ehpy.study.run_study``."""
    from .study import run_study
    return run_study(study, client=client, progress=progress, **kwargs)


def sensitivity(study: Any, *args: Any, **kwargs: Any) -> Any:
    """Global sensitivity indices of a study (``[sensitivity]``) as a DataFrame; see ``ehpy.study.sensitivity.sensitivity``."""
    from .study.sensitivity import sensitivity as run
    return run(study, *args, **kwargs)


def tune(study: Any, *args: Any, **kwargs: Any) -> Any:
    """Robust gain tuning of a study's ``[tune]`` keys (CMA-ES); see ``ehpy.study.tuning.tune``."""
    from .study.tuning import tune as run
    return run(study, *args, **kwargs)
