"""Run status codes, their short names (table columns) and texts: the one Python list of them.

Every run reports a status: 0 ok, 1 a non-finite state, 2 the model's physical range left (the
servo's pressures; a circuit's chamber volume), 3 invalid parameters, 4 cancelled. Code 2 means
a different thing per model, so each model carries its own table (``Model.statuses``); the other
modules (results, batch tables, study summaries, metric docs) read names and texts from here.
When the core exports its status table, :data:`SERVO` and :data:`CIRCUIT` are the place to
build from it.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["CANCELLED", "CIRCUIT", "INVALID", "LAW_ERROR", "NON_FINITE", "OK", "OUT_OF_RANGE", "SERVO", "Status",
           "StatusTable"]

OK, NON_FINITE, OUT_OF_RANGE, INVALID, CANCELLED = 0, 1, 2, 3, 4
LAW_ERROR = 5  # a controller written in Python raised (servo only)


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


_COMMON = (Status(OK, "ok", "ok"), Status(NON_FINITE, "non-finite", "non-finite state"),
           Status(INVALID, "invalid", "invalid parameters"), Status(CANCELLED, "cancelled", "cancelled"))

SERVO = StatusTable(*_COMMON, Status(OUT_OF_RANGE, "pressure range", "pressure left the physical range"),
                    Status(LAW_ERROR, "law error", "the controller raised an error"))
CIRCUIT = StatusTable(*_COMMON, Status(OUT_OF_RANGE, "chamber volume 0", "a chamber volume reached 0"))
