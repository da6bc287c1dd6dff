"""Kept for code that imports ``ehpy.circuit``: the circuit model lives in :mod:`ehpy.models.circuit`."""

from __future__ import annotations

from .models.circuit import (  # noqa: F401
    CIRCUIT,
    METRIC_DOC,
    SCHEMA,
    CircuitModel,
    G,
    batch_columns,
    batch_keys,
    core_args,
    key_spec,
    metric_names,
    nominal,
    off_grid,
    resolve,
    set_key,
    signal,
    signal_names,
    simulate,
)
