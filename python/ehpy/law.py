"""Controllers written in Python (docs/laws.md): the law is called once per control period with
``t, meas, ref, state`` and returns u, which the core holds while it integrates the plant to
the next sample.

The core's stepper (``_core.ServoStepper``) holds the runs and writes the measurements into
arrays (or, for one run, floats in a dict) that this loop hands to the law unchanged every
period, so a period costs one law call and one call into the core.
"""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from ._core import SERVO_METRICS, ServoStepper
from .errors import ScenarioError
from .status import LAW_ERROR  # status of a run whose law raised (docs/status.md)

if TYPE_CHECKING:
    from .scenario import Scenario

__all__ = ["LAW_ERROR", "LAW_MARKER", "LawError", "is_law_spec", "law_name", "load_law", "run_law", "tell_period"]

#: first line of a study run's scenario text that names its Python law
LAW_MARKER = "# ehpy-law: "


class LawError(RuntimeError):
    """A law written in Python raised, or returned something that is not a control input.

    The message names the law and the time of the sample, e.g.
    ``law 'SlidingMode' raised at t = 0.0123 s: ZeroDivisionError: float division by zero``.
    The law's own exception is the ``__cause__``.
    """


def law_name(law: Any) -> str:
    """A short name for messages: the function's or the class's qualified name."""
    name = getattr(law, "ehpy_name", None)
    if isinstance(name, str):
        return name
    q = getattr(law, "__qualname__", None)
    return q if isinstance(q, str) else type(law).__qualname__


def tell_period(law: Any, period: float) -> None:
    """Sets ``law.control_period`` [s] (docs/laws.md), where the object takes attributes (a
    function, an ordinary instance); a ``reset`` with a ``control_period`` parameter is also
    handed it (see :func:`run_law`), for objects that take none."""
    try:
        law.control_period = float(period)
    except (AttributeError, TypeError):
        pass


def _reset_takes_period(reset: Any) -> bool:
    try:
        return "control_period" in inspect.signature(reset).parameters
    except (TypeError, ValueError):
        return False


def is_law_spec(text: str) -> bool:
    """True for ``path/to/file.py:Name`` (a study's controller that names a Python law)."""
    path, sep, attr = text.rpartition(":")
    return bool(sep) and path.endswith(".py") and attr.isidentifier()


def load_law(spec: str, base: str | os.PathLike[str] | None = None, source: str = "",
             key: str = "controllers") -> Any:
    """Loads ``path/to/laws.py:Name`` (path relative to ``base``): a class is instantiated with
    no arguments, any other callable is returned as it is. ``source`` and ``key`` name where the
    spec was written, for the error.

    Raises
    ------
    ScenarioError
        When the file cannot be read or imported, or has no callable ``Name``.
    """
    path_s, _, attr = spec.rpartition(":")
    path = Path(path_s)
    if not path.is_absolute() and base is not None:
        path = Path(base) / path
    if not path.is_file():
        raise ScenarioError(source, key, spec, f"no such file {os.fspath(path)!r}")
    mod_name = "ehpy_law_" + hashlib.sha1(os.fspath(path.resolve()).encode()).hexdigest()[:12]
    try:
        ispec = importlib.util.spec_from_file_location(mod_name, path)
        assert ispec is not None and ispec.loader is not None
        mod = importlib.util.module_from_spec(ispec)
        ispec.loader.exec_module(mod)
    except KeyboardInterrupt:
        raise
    except BaseException as e:  # the user's file: any error is bad input, sys.exit() too
        raise ScenarioError(source, key, spec, f"importing it failed: {type(e).__name__}: {e}") from e
    obj = getattr(mod, attr, None)
    if obj is None or not callable(obj):
        raise ScenarioError(source, key, spec, f"{os.fspath(path)} has no callable {attr!r}")
    try:
        law = obj() if isinstance(obj, type) else obj
    except KeyboardInterrupt:
        raise
    except BaseException as e:  # the user's class: a constructor that needs arguments is bad input
        raise ScenarioError(source, key, spec, f"{attr}() with no arguments failed: {type(e).__name__}: {e}"
                            " (a class is instantiated with no arguments: give its parameters defaults)") from e
    if not callable(law):
        raise ScenarioError(source, key, spec, f"{attr}() is not callable (a law needs __call__)")
    try:
        law.ehpy_name = attr
    except (AttributeError, TypeError):
        pass
    return law


def _check_u(u: Any, n: int, name: str, t: float) -> Any:
    """The law's first u as the core takes it, or a LawError saying what is wrong."""
    if isinstance(u, (bool, np.bool_)) or u is None:
        raise LawError(f"law {name!r} returned {type(u).__name__} at t = {t:g} s: u must be a number"
                       + (f" or a float array of shape ({n},)" if n > 1 else ""))
    if isinstance(u, (int, float, np.integer, np.floating)):
        try:
            return float(u)
        except OverflowError as e:
            raise LawError(f"law {name!r} returned an int too large for a float at t = {t:g} s") from e
    try:
        a = np.asarray(u)
        if a.dtype.kind not in "iuf":  # a string "1.0" would convert: refuse it as a string
            raise TypeError(a.dtype)
        a = a.astype(np.float64)
    except (TypeError, ValueError) as e:
        raise LawError(f"law {name!r} returned {type(u).__name__} at t = {t:g} s: u must be a number"
                       f" or a float array of shape ({n},)") from e
    if a.shape == ():
        return float(a)
    if a.shape != (n,):
        raise LawError(f"law {name!r} returned u of shape {a.shape} at t = {t:g} s: expected a number"
                       f" or shape ({n},)")
    return np.ascontiguousarray(a)


def _split(out: Any, name: str, t: float) -> tuple[Any, dict[str, Any] | None]:
    if isinstance(out, Mapping):
        if "u" not in out:
            raise LawError(f"law {name!r} returned a mapping without 'u' at t = {t:g} s (keys: {', '.join(map(str, out))})")
        return out["u"], {k: v for k, v in out.items() if k != "u"}
    return out, None


def _signal(key: str, col: list[Any], n: int, name: str, times: list[float]) -> np.ndarray:
    """A recorded law signal as a (T, N) float array, or a LawError naming the first bad value."""
    rows = []
    for v, t in zip(col, times):
        a = None
        try:
            a = np.asarray(v)
            if a.dtype.kind not in "iufb":
                raise TypeError(a.dtype)
            rows.append(np.broadcast_to(a.astype(np.float64), (n,)))
        except (TypeError, ValueError) as e:
            what = f"shape {a.shape}" if a is not None and a.dtype.kind in "iufb" else type(v).__name__
            raise LawError(f"law {name!r} returned signal {key!r} as {what} at t = {t:g} s: a signal must be"
                           " a number" + (f" or a float array of shape ({n},)" if n > 1 else "")) from e
    return np.asarray(rows)


def run_law(sc: Scenario, law: Callable[..., Any], overrides: Mapping[str, np.ndarray], n: int, keep: bool,
            threads: int | None = None, first_index: int = 0, batch: bool = True,
            name: str | None = None) -> dict[str, Any]:
    """Steps ``law`` on a servo scenario in the core's stepper: one run (``batch`` False; the
    law reads floats) or N (the law reads (N,) arrays). Returns what the core returns (``t``,
    ``traj``, ``metrics``, ``invalid``) and the law's own signals (``law_signals``), from which
    the model builds the Result: call it through ``Model.run(sc, controller=law)`` or
    ``Model.batch(..., controller=law)``. ``overrides`` are by the core's keys (the model has
    split a ``plant+model.`` key).

    A law that raises ends the run: one run raises :class:`LawError`; in a batch every run
    still going gets status 5 and the message in ``invalid``.
    """
    if not callable(law):
        raise TypeError(f"controller must be callable (a function or an object with __call__), got {type(law).__name__}")
    cp = float(sc.get("sim.control_period"))
    if not cp > 0:
        raise ScenarioError(sc.source, "sim.control_period", cp,
                            "a law written in Python runs at the control period: set it > 0 (a multiple of sim.dt)")
    name = name or law_name(law)
    tell_period(law, cp)
    numbers, texts, tables = sc.core_args()
    core = dict(overrides)
    values = np.ascontiguousarray(np.column_stack(list(core.values()))) if core else np.zeros((n, 0))
    scalar = not batch
    md: dict[str, Any] | None = {} if scalar else None
    rd: dict[str, Any] | None = {} if scalar else None
    try:
        st = ServoStepper(numbers, texts, tables, list(core), values, keep, threads, int(first_index), md, rd)
    except ValueError as e:
        raise ScenarioError(sc.source, "", "", str(e)) from None
    if scalar:
        meas, ref = md, rd
    else:
        m, r = st.meas, st.refs
        meas = {k: m[i] for k, i in st.meas_rows}
        ref = {k: r[i] for i, k in enumerate(st.ref_names)}
    failure: str | None = None
    t: float | None = 0.0
    reset = getattr(law, "reset", None)
    if callable(reset):
        try:
            if _reset_takes_period(reset):
                reset(n, control_period=cp)
            else:
                reset(n)
        except KeyboardInterrupt:
            raise
        except BaseException as e:  # as a law that raised at its first sample (SystemExit too)
            failure = f"law {name!r} raised in reset({n}): {type(e).__name__}: {e}"
            if scalar:
                raise LawError(failure) from e
            t = None
    state: dict[str, Any] = {}
    extra_t: list[float] = []
    extras: dict[str, list[Any]] = {}
    record = keep or scalar
    first = True
    advance = st.advance
    while t is not None:
        tk: float = t
        try:
            out = law(tk, meas, ref, state)
        except KeyboardInterrupt:  # Ctrl-C (and SIGTERM) stop the command, not the law
            raise
        except BaseException as e:  # SystemExit, GeneratorExit: the law's failure as any error
            failure = f"law {name!r} raised at t = {tk:.9g} s: {type(e).__name__}: {e}"
            if scalar:
                raise LawError(failure) from e
            break
        tp = type(out)
        if tp is dict or (tp is not float and tp is not np.ndarray and isinstance(out, Mapping)):
            u, more = _split(out, name, tk)
            if record and more:
                for k, v in more.items():
                    extras.setdefault(k, [math.nan] * len(extra_t)).append(v)
            if record:
                extra_t.append(tk)
                for k, col in extras.items():
                    if len(col) < len(extra_t):
                        col.append(math.nan)
        else:
            u = out
        if first:
            u = _check_u(u, n, name, tk)
            first = False
        try:
            t = advance(u)
        except (TypeError, ValueError, OverflowError):  # an int beyond a float: _check_u says so
            t = advance(_check_u(u, n, name, tk))
    if failure is not None:
        st.stop(LAW_ERROR)
    res = dict(st.finish())
    law_signals: dict[str, np.ndarray] = {}
    if extra_t:
        law_signals["t"] = np.asarray(extra_t)
        for k, col in extras.items():
            a = _signal(k, col, n, name, extra_t)  # (T, N)
            law_signals[k] = a[:, 0] if scalar else a.T
    invalid = list(res["invalid"])
    if failure is not None:
        status = res["metrics"][:, SERVO_METRICS.index("status")]
        invalid += [(i, failure) for i in np.flatnonzero(status == LAW_ERROR)]
    res["invalid"] = invalid
    res["law_signals"] = law_signals
    return res
