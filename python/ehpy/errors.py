"""Errors that the command line turns into one line and exit code 2."""

from __future__ import annotations

from typing import Any


class ScenarioError(ValueError):
    """Bad input: one line naming the source, the key, the value and what is allowed.

    The command line prints it as ``ehpy: error: ...`` and exits with code 2. It is a
    :class:`ValueError`, raised before any run starts and before anything is written.

    Parameters
    ----------
    source : str
        The file, ``builtin:NAME``, ``--set`` or another origin of the input ("" for none).
    key : str
        The dotted key at fault ("" for none).
    value : object
        The value given.
    allowed : str
        What is allowed instead.

    Attributes
    ----------
    source, key, value, allowed
        As given.

    Examples
    --------
    >>> try:
    ...     ehpy.Scenario.builtin("paper").replace(**{"plant.m": -1.0})
    ... except ehpy.ScenarioError as e:
    ...     print(e)
    builtin:paper: plant.m = -1.0: must be a number > 0
    """

    def __init__(self, source: str, key: str, value: Any, allowed: str):
        self.source, self.key, self.value, self.allowed = source, key, value, allowed
        where = f"{source}: " if source else ""
        if key:
            super().__init__(f"{where}{key} = {value!r}: {allowed}")
        else:
            super().__init__(f"{where}{allowed}")


class UnusedKeyWarning(UserWarning):
    """A changed key that no run of the scenario reads (another key shadows it, e.g. plant.ap
    beside a two-chamber cylinder's plant.aa and plant.ab). Varying such a key in a batch or a
    study is refused with a :class:`ScenarioError`."""
