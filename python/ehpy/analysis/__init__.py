"""Analysis of runs and of the model: metrics over a window and the paper's bound
(:mod:`~ehpy.analysis.metrics`), the linearisation (:mod:`~ehpy.analysis.linear`), frequency
responses (:mod:`~ehpy.analysis.frequency`) and parameter identification
(:mod:`~ehpy.analysis.fit`). Every module here reads runs and scenarios; none is read by them."""

from __future__ import annotations

from .metrics import (
           TIME_EPS,
           StabilityReport,
           bound_check,
           check,
           lyapunov,
           window,
           window_metrics,
           yao_indices,
)

__all__ = ["TIME_EPS", "StabilityReport", "bound_check", "check", "lyapunov", "window", "window_metrics",
           "yao_indices"]
