"""The model protocol: what the front needs to know of a model, in one class per model.

A scenario names its model (``model = "servo"``); :data:`ehpy.models.MODELS` maps that name to a
:class:`Model`, and every step of a run asks it rather than testing the name: validation
(:meth:`Model.resolve`), the core's arguments (:meth:`Model.core_args`), one run
(:meth:`Model.run`) and a batch (:meth:`Model.batch`), the keys a batch may vary, the names of
signals and metrics, the step-size guidance, the status texts and the figure of a run.

Adding a model: a module with a subclass of :class:`Model` and one line in
``ehpy/models/__init__.py``.
"""

from __future__ import annotations

import abc
import os
import warnings
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, Callable, Protocol

import numpy as np

from ..errors import ScenarioError
from ..schema import Num
from ..status import StatusTable

if TYPE_CHECKING:
    from ..result import BatchResult, Result

__all__ = ["MEMORY_SHARE", "Model", "Scenario", "available_bytes"]

MEMORY_SHARE = 0.8  # a batch may fill at most this share of the free memory
_FALLBACK_MEMORY = 8e9  # bytes assumed free where the OS cannot tell
_BYTES = 8  # float64


class Scenario(Protocol):
    """What a model reads of an :class:`ehpy.Scenario` (which imports the models: they never
    import it)."""

    source: str
    model: str
    resolved: dict[str, Any]

    def core_args(self) -> Any: ...

    def to_toml(self) -> str: ...

    def get(self, key: str) -> Any: ...


def available_bytes() -> float:
    try:
        return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover - non-POSIX
        return _FALLBACK_MEMORY


class Model(abc.ABC):
    """One model of the front. Subclasses fill in the methods; the shared ones are here."""

    name: str = ""
    statuses: StatusTable
    has_controller: bool = True  # a controller to choose (study ``controllers``, stability check)
    noisy: bool = True  # takes a per-run ``noise.seed``
    noun: str = "scenario"  # in messages: "not a numeric scenario key"

    # --- scenario ---------------------------------------------------------------------------
    @abc.abstractmethod
    def resolve(self, raw: Mapping[str, Any], source: str) -> dict[str, Any]:
        """Validates the parsed TOML and returns it with every default filled (raises
        :class:`ehpy.ScenarioError`)."""
        ...

    def pin(self, raw: dict[str, Any], resolved: Mapping[str, Any]) -> None:
        """Before :meth:`ehpy.Scenario.replace` perturbs raw: fix what must stay nominal."""

    def set_key(self, raw: dict[str, Any], resolved: Mapping[str, Any], key: str, value: Any,
                source: str) -> None:
        """Sets a dotted key in raw data, as a batch override of it would."""
        set_dotted(raw, key, value, source)

    def unused(self, resolved: Mapping[str, Any], key: str) -> str | None:
        """Why a change of ``key`` would not change any run of this scenario (a key another one
        shadows), or None; a change of such a key is refused."""
        return None

    def describe(self, resolved: Mapping[str, Any]) -> str:
        """A few words on the scenario's structure, for study summaries ("circuit, 2 cylinders")."""
        return self.name

    @abc.abstractmethod
    def core_args(self, resolved: Mapping[str, Any]) -> Any:
        """What the core's functions for this model take."""
        ...

    # --- runs -------------------------------------------------------------------------------
    #: Whether :meth:`run` and :meth:`batch` take ``controller=``: a law written in Python
    #: (docs/laws.md) in place of the scenario's own, whose runs the model builds as its own.
    python_laws = False

    @abc.abstractmethod
    def run(self, sc: Scenario) -> Result:
        """One run (a model with :attr:`python_laws` takes ``controller=`` too)."""
        ...

    @abc.abstractmethod
    def batch(self, sc: Scenario, overrides: dict[str, np.ndarray], n: int, keep: bool, threads: int | None,
              progress: Callable[[int], None] | None, first_index: int) -> BatchResult:
        """N runs, ``overrides`` already checked against :meth:`batch_keys` (a model with
        :attr:`python_laws` takes ``controller=`` too)."""
        ...

    @abc.abstractmethod
    def batch_keys(self, resolved: Mapping[str, Any]) -> list[str]:
        """The numeric keys a batch may override."""
        ...

    @abc.abstractmethod
    def metric_names(self, resolved: Mapping[str, Any]) -> list[str]:
        ...

    @abc.abstractmethod
    def signal_names(self, resolved: Mapping[str, Any]) -> list[str]:
        """Every signal of a run by one name each."""
        ...

    def signal(self, trajectories: Mapping[str, np.ndarray], name: str) -> np.ndarray:
        """One signal of :meth:`signal_names` from a batch's trajectories: (N, T)."""
        return trajectories[name]

    def check_fits(self, sc: Scenario, n: int, keep: bool) -> None:
        """Refuses a batch whose results would not fit in the free memory."""
        sim = sc.resolved["sim"]
        n_saved = round(sim["t_end"] / sim["dt"]) // sim["save_every"] + 1
        per_run = len(self.metric_names(sc.resolved)) + (len(self.signal_names(sc.resolved)) * n_saved if keep else 0)
        need = float(_BYTES) * n * per_run
        avail = MEMORY_SHARE * available_bytes()
        if need > avail:
            raise ScenarioError(sc.source, "sim.save_every" if keep else "n", sc.get("sim.save_every") if keep else n,
                                f"the results would need {need / 1e9:.2f} GB, more than the {avail / 1e9:.2f} GB "
                                "of memory free; raise sim.save_every, shorten sim.t_end or keep metrics only")

    # --- analysis ---------------------------------------------------------------------------
    @abc.abstractmethod
    def guidance(self, sc: Scenario) -> Mapping[str, Any]:
        """The core's step-size guidance for a scenario (see :mod:`ehpy.guidance`)."""
        ...

    def guidance_batch(self, sc: Scenario, overrides: Mapping[str, np.ndarray], n: int,
                       threads: int | None) -> tuple[np.ndarray, np.ndarray]:
        """The step-size verdict each run of a batch would get alone, ``(verdict, limit)``: per
        run 0 ok, 1 inaccurate, 2 unstable, -1 values refused, and the limit dt [s] of the
        run's method. Here once per distinct row of overrides, through :meth:`Scenario.replace`
        (a model whose guidance is cheap beside its runs); a model may do it in the core."""
        verdict = np.full(n, -1, dtype=np.int8)
        limit = np.full(n, np.nan)
        keys = [k for k in overrides if k != "noise.seed"]  # the noise never moves a mode
        rows = np.column_stack([overrides[k] for k in keys]) if keys else np.zeros((n, 0))
        uniq, inverse = np.unique(rows, axis=0, return_inverse=True)
        codes = {"ok": 0, "inaccurate": 1, "unstable": 2}
        for j, row in enumerate(uniq):
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    one = sc.replace(**dict(zip(keys, map(float, row)))) if keys else sc
                g = self.guidance(one)
            except (ScenarioError, ValueError):
                continue
            sel = inverse.reshape(-1) == j
            verdict[sel] = codes[str(g["verdict"])]
            limit[sel] = float(g["limits"][str(g["method"])][0])
        return verdict, limit

    @abc.abstractmethod
    def key_spec(self, resolved: Mapping[str, Any], key: str) -> Num | None:
        """The schema entry (allowed range) of a batch key."""
        ...

    @abc.abstractmethod
    def nominal(self, resolved: Mapping[str, Any], key: str) -> float:
        """The value of a batch key in a resolved scenario."""
        ...

    def default_controllers(self, resolved: Mapping[str, Any]) -> list[str]:
        """The study's controllers when the study names none."""
        return [self.name]

    @abc.abstractmethod
    def envelope_signals(self, resolved: Mapping[str, Any]) -> list[str]:
        """Signals of a study's envelope plot, always kept."""
        ...

    def study_signals(self, resolved: Mapping[str, Any]) -> list[str]:
        """Signals a study keeps when its ``[output] signals`` names none."""
        return self.envelope_signals(resolved)

    @abc.abstractmethod
    def headline_metrics(self, resolved: Mapping[str, Any]) -> list[str]:
        """The metrics a study's ECDF and scatter figures show."""
        ...

    # which of the study figure sets of ehpy.plots.study: "controllers" (one panel per controller,
    # paired) or "signals" (one panel per envelope signal)
    study_figures: str = "controllers"

    def changes_grid(self, key: str) -> bool:
        """Whether a batch override of key changes the time grid (then a study keeps metrics only)."""
        return False

    def checked_alone(self, key: str) -> bool:
        """Whether the front's checks of key's value need no other key (its schema range is all
        of it): a batch then checks such columns at once. No unless a model says so."""
        return False

    def written(self, resolved: Mapping[str, Any]) -> Mapping[str, Any]:
        """The resolved scenario as a file writes it (:meth:`Scenario.to_toml`): every key, unless
        a model leaves out defaults it derives from others (so that an edit of those reaches them)."""
        return resolved

    @abc.abstractmethod
    def plot(self, r: Result, path: str | os.PathLike[str], title: str | None = None) -> None:
        """The figure of one run."""
        ...

    def __repr__(self) -> str:
        return f"<model {self.name}>"


def set_dotted(raw: dict[str, Any], key: str, value: Any, source: str) -> None:
    """raw[a][b][c] = value for key "a.b.c", making the tables on the way."""
    parts = key.split(".")
    d = raw
    for p in parts[:-1]:
        nxt = d.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise ScenarioError(source, key, value, f"{p} is not a table")
        d = nxt
    d[parts[-1]] = value


def columns(overrides: Mapping[str, np.ndarray], n: int) -> np.ndarray:
    """The (n, k) contiguous matrix of override columns."""
    cols: Sequence[np.ndarray] = list(overrides.values())
    return np.ascontiguousarray(np.column_stack(cols)) if cols else np.zeros((n, 0))
