"""Run status codes, their short names (table columns) and texts, read from the Rust core.

Every run reports a status: 0 ok, 1 a non-finite state, 2 the model's physical range left (the
servo's pressures; a circuit's chamber volume), 3 invalid parameters, 4 cancelled. Code 2 means
a different thing per model, so each model carries its own table (``Model.statuses``); the other
modules (results, batch tables, study summaries, metric docs) read names and texts from here.
The core's ``Status`` enum is the one list (``_core.STATUS``: model, code, name, text); nothing
here re-lists a code's name or text (docs/status.md).
"""

from __future__ import annotations

from dataclasses import dataclass

from ._core import STATUS as _CORE_STATUS

__all__ = ["CANCELLED", "CIRCUIT", "INVALID", "LAW_ERROR", "NETWORK", "NON_FINITE", "OK", "OUT_OF_RANGE", "SERVO", "Status",
           "StatusTable"]


@dataclass(frozen=True)
class Status:
    code: int
    name: str  # short, for table headers
    text: str  # a phrase, for a run's report


class StatusTable:
    """The statuses of one model, by code."""

    def __init__(self, *statuses: Status):
        self.by_code = {s.code: s for s in statuses}

    def text(self, code: int) -> str:
        s = self.by_code.get(int(code))
        return s.text if s is not None else str(code)

    def failures(self) -> dict[int, str]:
        """Short names of the failure codes (all but ok), in code order."""
        return {c: s.name for c, s in sorted(self.by_code.items()) if c != OK}

    def doc(self) -> str:
        """``0 ok, 1 non-finite state, ...`` for metric docs."""
        return ", ".join(f"{c} {s.text}" for c, s in sorted(self.by_code.items()))


def _table(model: str) -> StatusTable:
    return StatusTable(*(Status(code, name, text) for m, code, name, text in _CORE_STATUS if m == model))


SERVO = _table("servo")
CIRCUIT = _table("circuit")
# a network's codes are the servo's (2: a node pressure left [sim.p_min, sim.p_max]) until the
# core lists its own
NETWORK = _table("network") if any(m == "network" for m, *_ in _CORE_STATUS) else SERVO


def _code(name: str) -> int:
    # the codes every model shares, by the core's name
    (code,) = {c for _, c, n, _ in _CORE_STATUS if n == name}
    return code


OK, NON_FINITE, INVALID, CANCELLED = (_code(n) for n in ("ok", "non_finite", "invalid", "cancelled"))
# the model's physical range left: one code, a meaning per model
OUT_OF_RANGE = _code("pressure_range")
LAW_ERROR = _code("law_error")  # a controller written in Python raised (servo only)
