"""Scenarios: TOML files (or built-in names) validated by their model's schema.

Every key is optional and defaults reproduce the paper; unknown keys are errors. ``model``
names the model (``servo``, ``pump-fed``, ``circuit``: :mod:`ehpy.models`), which validates the
rest, flattens it for the core and knows its keys.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from . import _toml
from ._toml import dumps as dumps_toml
from .errors import ScenarioError
from .models import MODELS as _MODELS
from .models import Model, get
from .models.servo import PLANT_MODEL, SERVO_SCHEMA, to_core
from .schema import Bool, Num, Tbl, Text, Vec

# names kept for code that imported them from here
__all__ = ["MODELS", "PLANT_MODEL", "SERVO_SCHEMA", "Bool", "Num", "Scenario", "Tbl", "Text", "Vec",
           "builtin_names", "builtin_text", "dumps_toml", "to_core"]

MODELS = tuple(_MODELS)


def builtin_names() -> list[str]:
    files = resources.files("ehpy").joinpath("scenarios")
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def builtin_text(name: str) -> str:
    if name not in builtin_names():
        raise ScenarioError("", "scenario", name, "no such built-in scenario; built-in: " + ", ".join(builtin_names()))
    return resources.files("ehpy").joinpath("scenarios", f"{name}.toml").read_text()


class Scenario:
    """A validated scenario: ``Scenario.load(path)``, ``Scenario.builtin("paper")``,
    ``sc.replace(**{"plant.m": 12.0})``; ``sc.resolved`` holds every key with its value."""

    def __init__(self, raw: Mapping[str, Any], source: str = "<scenario>"):
        self.source = source
        self.raw: dict[str, Any] = copy.deepcopy(dict(raw))
        model = self.raw.get("model", "servo")
        self.model_impl: Model = get(model, source)
        self.model: str = model
        self.resolved: dict[str, Any] = self.model_impl.resolve(self.raw, source)

    @classmethod
    def loads(cls, text: str, source: str = "<string>") -> Scenario:
        try:
            raw = _toml.loads(text)
        except _toml.TOMLDecodeError as e:
            raise ScenarioError(source, "", "", f"TOML syntax error: {e}") from None
        return cls(raw, source)

    @classmethod
    def load(cls, path: str | Path) -> Scenario:
        p = Path(path)
        if not p.is_file():
            raise ScenarioError(str(path), "", "", "no such file" if not p.exists() else "not a file")
        try:
            text = p.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise ScenarioError(str(path), "", "", f"cannot read: {e}") from None
        return cls.loads(text, str(path))

    @classmethod
    def builtin(cls, name: str) -> Scenario:
        return cls.loads(builtin_text(name), f"builtin:{name}")

    @classmethod
    def from_arg(cls, arg: str) -> Scenario:
        """A file path, or a built-in name when no such file exists (an argument with a suffix
        or a directory part is always a path: a missing ``mine.tml`` is "no such file")."""
        p = Path(arg)
        if p.exists() or p.suffix or len(p.parts) > 1:
            return cls.load(arg)
        if arg not in builtin_names():
            raise ScenarioError(arg, "", "", "no such file, and not a built-in scenario; built-in: "
                                + ", ".join(builtin_names()))
        return cls.builtin(arg)

    def replace(self, **changes: Any) -> Scenario:
        """A copy with dotted keys changed, e.g. ``replace(**{"plant.m": 12.0})``.

        Takes the keys a batch takes: for a circuit also ``cylinder[i].k`` (i from 1) and
        ``pump.q_scale`` (a factor on the flow table), for the servo ``plant.x0_1`` … ``x0_3``."""
        raw = copy.deepcopy(self.raw)
        self.model_impl.pin(raw, self.resolved)
        return Scenario(self.edited(raw, changes), self.source)

    def edited(self, raw: dict[str, Any], changes: Mapping[str, Any], source: str | None = None) -> dict[str, Any]:
        """raw with dotted keys set as :meth:`replace` sets them (without pinning anything)."""
        for key, value in changes.items():
            if hasattr(value, "item") and callable(value.item):
                value = value.item()  # numpy scalars
            self.model_impl.set_key(raw, self.resolved, key, value, source or self.source)
        return raw

    def get(self, key: str) -> Any:
        d: Any = self.resolved
        for p in key.split("."):
            if not isinstance(d, dict) or p not in d:
                raise KeyError(key)
            d = d[p]
        return d

    def to_toml(self) -> str:
        cached = self.__dict__.get("_toml")
        if cached is None:
            cached = self.__dict__["_toml"] = dumps_toml(self.resolved)
        return cached

    def core_args(self) -> Any:
        """The flattened form the core takes (computed once: treat a Scenario as immutable)."""
        cached = self.__dict__.get("_core_args")
        if cached is None:
            cached = self.__dict__["_core_args"] = self.model_impl.core_args(self.resolved)
        return cached

    def __repr__(self) -> str:
        return f"Scenario({self.source!r}, model={self.model!r})"
