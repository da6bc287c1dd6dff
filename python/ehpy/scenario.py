"""Scenarios: TOML files (or built-in names) validated by their model's schema.

Every key is optional and defaults reproduce the paper; unknown keys are errors. ``model``
names the model (``servo``, ``pump-fed``, ``circuit``: :mod:`ehpy.models`), which validates the
rest, flattens it for the core and knows its keys.
"""

from __future__ import annotations

import copy
import os
import warnings
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from . import _toml
from ._toml import dumps as dumps_toml
from .errors import ScenarioError, UnusedKeyWarning
from .models import MODELS as _MODELS
from .models import Model, get
from .models.servo import PLANT_MODEL, SERVO_SCHEMA, to_core
from .schema import Bool, Num, Tbl, Text, Vec

# names kept for code that imported them from here
__all__ = ["MODELS", "PLANT_MODEL", "SERVO_SCHEMA", "Bool", "Num", "Scenario", "Tbl", "Text", "Vec",
           "builtin_names", "builtin_text", "dumps_toml", "load_scenario_arg", "to_core"]

MODELS = tuple(_MODELS)


def builtin_names() -> list[str]:
    files = resources.files("ehpy").joinpath("scenarios")
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def builtin_text(name: str) -> str:
    if name not in builtin_names():
        raise ScenarioError("", "scenario", name, "no such built-in scenario; built-in: " + ", ".join(builtin_names()))
    return resources.files("ehpy").joinpath("scenarios", f"{name}.toml").read_text()


class Scenario:
    """A validated scenario: a model, its parameters, the controller, references and the run.

    Every key is optional and the defaults reproduce the paper (docs/keys.md lists each key with
    its unit, default and bounds); an unknown key or a value out of range is refused at once.
    Treat a Scenario as immutable: :meth:`replace` returns a changed copy.

    Parameters
    ----------
    raw : mapping
        The parsed scenario: tables of keys, as a TOML file holds them.
    source : str, default "<scenario>"
        Where the scenario came from, for error messages.

    Attributes
    ----------
    source : str
        The file, ``builtin:NAME`` or the given source.
    model : str
        ``"servo"``, ``"pump-fed"`` or ``"circuit"``.
    raw : dict
        The keys as given.
    resolved : dict
        Every key with its value, defaults filled in.

    Raises
    ------
    ScenarioError
        For an unknown key (with the closest known key as a suggestion) or a value out of range.

    See Also
    --------
    simulate : Run a scenario.

    Examples
    --------
    >>> sc = ehpy.Scenario({"plant": {"m": 12.0}, "sim": {"t_end": 1.0}})
    >>> sc.model, sc.get("plant.m"), sc.get("controller.model.m")
    ('servo', 12.0, 12.0)
    """

    def __init__(self, raw: Mapping[str, Any], source: str = "<scenario>"):
        self.source = source
        self.raw: dict[str, Any] = copy.deepcopy(dict(raw))
        model = self.raw.get("model", "servo")
        self.model_impl: Model = get(model, source)
        self.model: str = model
        self.resolved: dict[str, Any] = self.model_impl.resolve(self.raw, source)

    @classmethod
    def loads(cls, text: str, source: str = "<string>") -> Scenario:
        """Parse a scenario from TOML text.

        Parameters
        ----------
        text : str
            The scenario in TOML.
        source : str, optional
            Where the text came from, for error messages (default ``<string>``).

        Returns
        -------
        Scenario
            The validated scenario.

        Raises
        ------
        ScenarioError
            For a TOML syntax error, an unknown key or a value out of range.

        Examples
        --------
        >>> sc = ehpy.Scenario.loads('[controller]\\nkind = "pid"\\n')
        >>> sc.get("controller.kind")
        'pid'
        """
        try:
            raw = _toml.loads(text)
        except _toml.TOMLDecodeError as e:
            raise ScenarioError(source, "", "", f"TOML syntax error: {e}") from None
        return cls(raw, source)

    @classmethod
    def load(cls, path: str | Path) -> Scenario:
        """Read a scenario file.

        Parameters
        ----------
        path : str or path
            A TOML scenario file (``ehpy scenarios show NAME --all`` writes one with every key).

        Returns
        -------
        Scenario
            The validated scenario; its ``source`` is the path.

        Raises
        ------
        ScenarioError
            When the file does not exist or cannot be read, or for any error :meth:`loads` refuses.

        Examples
        --------
        >>> import pathlib, tempfile
        >>> f = pathlib.Path(tempfile.mkdtemp()) / "mine.toml"
        >>> _ = f.write_text("[plant]\\nm = 20.0\\n")
        >>> ehpy.Scenario.load(f).get("plant.m")
        20.0
        """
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
        """A built-in scenario by name (``ehpy scenarios`` lists them).

        Parameters
        ----------
        name : str
            ``"paper"``, ``"pump-fed"``, ``"hydcyl"``, ``"hydcyl4"`` or ``"hydrod"``.

        Returns
        -------
        Scenario
            The scenario; its ``source`` is ``builtin:NAME``.

        Raises
        ------
        ScenarioError
            For a name that is not a built-in scenario.

        Examples
        --------
        >>> ehpy.Scenario.builtin("hydcyl4").model
        'circuit'
        """
        return cls.loads(builtin_text(name), f"builtin:{name}")

    @classmethod
    def from_arg(cls, arg: str) -> Scenario:
        """A scenario from a command-line argument: a file, or a built-in name.

        Parameters
        ----------
        arg : str
            A path, or the name of a built-in scenario when no such file exists. An argument
            with a suffix or a directory part is always a path: a missing ``mine.tml`` is "no
            such file", never "no such built-in".

        Returns
        -------
        Scenario
            The scenario.

        Raises
        ------
        ScenarioError
            When neither a file nor a built-in scenario has that name.

        Examples
        --------
        >>> ehpy.Scenario.from_arg("paper").source
        'builtin:paper'
        """
        p = Path(arg)
        if p.exists() or p.suffix or len(p.parts) > 1:
            return cls.load(arg)
        if arg not in builtin_names():
            raise ScenarioError(arg, "", "", "no such file, and not a built-in scenario; built-in: "
                                + ", ".join(builtin_names()))
        return cls.builtin(arg)

    def replace(self, **changes: Any) -> Scenario:
        """A copy with dotted keys changed.

        The rule of every change (the same for ``--set``, a study's ``[set]`` and ``[vary]`` and
        batch overrides): ``plant.X`` changes the true plant while the controller keeps its
        nominal model; ``controller.model.X`` changes the controller's model only;
        ``plant+model.X`` changes both (docs/keys.md).

        Parameters
        ----------
        **changes
            Dotted keys and their new values, e.g. ``**{"plant.m": 12.0}``. Besides the keys of
            docs/keys.md it takes the keys a batch takes: for the servo ``plant.x0_1`` …
            ``plant.x0_3`` and ``plant+model.X``; for a circuit ``cylinder[i].k`` (i from 1) and
            ``pump.q_scale`` (a factor on the flow table).

        Returns
        -------
        Scenario
            The changed copy; this scenario is left as it is.

        Raises
        ------
        ScenarioError
            For an unknown key (with a suggestion) or a value out of range.

        Examples
        --------
        >>> sc = ehpy.Scenario.builtin("paper")
        >>> heavy = sc.replace(**{"plant.m": 30.0})
        >>> heavy.get("plant.m"), heavy.get("controller.model.m")
        (30.0, 10.0)
        >>> both = sc.replace(**{"plant+model.m": 30.0})
        >>> both.get("plant.m"), both.get("controller.model.m")
        (30.0, 30.0)
        """
        raw = copy.deepcopy(self.raw)
        self.model_impl.pin(raw, self.resolved)
        new = Scenario(self.edited(raw, changes), self.source)
        for key, value in changes.items():
            why = new.model_impl.unused(new.resolved, key)
            if why:  # one value may be part of a consistent set; an override or [vary] is refused
                warnings.warn(f"{self.source}: {key} = {value!r}: {why}", UnusedKeyWarning, stacklevel=2)
        return new

    def edited(self, raw: dict[str, Any], changes: Mapping[str, Any], source: str | None = None) -> dict[str, Any]:
        """raw with dotted keys set as :meth:`replace` sets them (without pinning anything)."""
        for key, value in changes.items():
            if hasattr(value, "item") and callable(value.item):
                if getattr(value, "size", 1) != 1:
                    raise ScenarioError(source or self.source, key, value, "must be one value, not an array "
                                        "(simulate_batch takes an array per key)")
                value = value.item()  # numpy scalars
            self.model_impl.set_key(raw, self.resolved, key, value, source or self.source)
        return raw

    def get(self, key: str) -> Any:
        """The value of a dotted key, default filled in.

        Parameters
        ----------
        key : str
            A dotted key such as ``"plant.beta_e"`` or ``"controller.model.m"``.

        Returns
        -------
        object
            A number, text, list or table, as the scenario holds it.

        Raises
        ------
        KeyError
            For a key the scenario does not have.

        Examples
        --------
        >>> ehpy.Scenario.builtin("paper").get("controller.k1")
        350.0
        """
        d: Any = self.resolved
        for p in key.split("."):
            if not isinstance(d, dict) or p not in d:
                raise KeyError(key)
            d = d[p]
        return d

    def to_toml(self) -> str:
        """The scenario as TOML text, every key written out.

        Returns
        -------
        str
            TOML that :meth:`loads` reads back to the same scenario.

        Examples
        --------
        >>> sc = ehpy.Scenario.builtin("paper")
        >>> ehpy.Scenario.loads(sc.to_toml()).resolved == sc.resolved
        True
        """
        cached = self.__dict__.get("_toml")
        if cached is None:
            cached = self.__dict__["_toml"] = dumps_toml(self.model_impl.written(self.resolved))
        return cached

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the scenario to a TOML file, every key written out (:meth:`to_toml`).

        The file appears complete or not at all (written under a temporary name, then renamed),
        as :meth:`ehpy.Result.save` writes a run.

        Parameters
        ----------
        path : str or path
            The file to write; it must end in ``.toml``.

        Raises
        ------
        ValueError
            For another suffix.

        Examples
        --------
        >>> import pathlib, tempfile
        >>> f = pathlib.Path(tempfile.mkdtemp()) / "heavy.toml"
        >>> ehpy.Scenario.builtin("paper").replace(**{"plant.m": 30.0}).save(f)
        >>> ehpy.Scenario.load(f).get("plant.m"), ehpy.Scenario.load(f).get("controller.model.m")
        (30.0, 10.0)
        """
        from .result import atomic_write
        p = Path(path)
        if p.suffix != ".toml":
            raise ValueError(f"{path}: a scenario is written as TOML; give a file ending in .toml")
        text = self.to_toml()
        atomic_write(p, lambda tmp: Path(tmp).write_text(text))

    def core_args(self) -> Any:
        """The flattened form the core takes (computed once: treat a Scenario as immutable)."""
        cached = self.__dict__.get("_core_args")
        if cached is None:
            cached = self.__dict__["_core_args"] = self.model_impl.core_args(self.resolved)
        return cached

    def __repr__(self) -> str:
        return f"Scenario({self.source!r}, model={self.model!r})"


def load_scenario_arg(arg: str, sets: list[str] | None = None) -> Scenario:
    """A scenario from a command-line argument (a file or a built-in name, see
    :meth:`Scenario.from_arg`) with its ``--set KEY=VALUE`` changes applied."""
    sc = Scenario.from_arg(arg)
    if sets:
        changes = {}
        for s in sets:
            if "=" not in s:
                raise ScenarioError("--set", s, s, "must be KEY=VALUE, e.g. plant.m=12")
            k, v = s.split("=", 1)
            changes[k.strip()] = _toml.parse_value(v.strip())
        sc = sc.replace(**changes)
    return sc
