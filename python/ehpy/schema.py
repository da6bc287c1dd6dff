"""The scenario schema's value types (number, text, flag, vector, table) and the check of a
nested table against a schema: the vocabulary every model's schema is written in."""

from __future__ import annotations

import copy
import difflib
import math
from collections.abc import Mapping
from typing import Any

from .errors import ScenarioError

__all__ = ["Bool", "Num", "Sig", "Tbl", "Text", "Vec", "did_you_mean", "in_range", "range_text", "resolve_section"]


def did_you_mean(key: str, known: Any) -> str:
    """"; did you mean X?" for the closest of known keys, or "" when none is close."""
    known = list(known)
    head, _, leaf = key.rpartition(".")
    # a misspelt last part within the same table first, judged on that part alone
    same = {k.rpartition(".")[2]: k for k in known if k.rpartition(".")[0] == head}
    close = difflib.get_close_matches(leaf, list(same), n=1, cutoff=0.6)
    if close:
        return f"; did you mean {same[close[0]]}?"
    close = difflib.get_close_matches(key, known, n=1, cutoff=0.8)
    return f"; did you mean {close[0]}?" if close else ""


# Magnitudes a physical value (SI units) can meaningfully take: beyond them the loop's matrices
# overflow or underflow (1e300 gains, 5e-324 areas) and a run says nothing. 0 stays allowed.
MAGNITUDE = (1e-20, 1e20)


class Num:
    def __init__(self, default: float, *, gt: float | None = None, ge: float | None = None,
                 integer: bool = False, inf: bool = False, choices: tuple[int, ...] | None = None,
                 magnitude: tuple[float, float] | None = MAGNITUDE, neg_inf: bool = False, le: float | None = None):
        self.default, self.gt, self.ge, self.integer, self.inf, self.choices = default, gt, ge, integer, inf, choices
        self.le = le  # an upper bound (inclusive), None: none
        self.magnitude = None if integer else magnitude
        # -inf allowed (a lower limit that is off)
        self.neg_inf = neg_inf

    def check(self, source: str, key: str, v: Any) -> float:
        kind = "an integer" if self.integer else "a number"
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ScenarioError(source, key, v, f"must be {kind}{self._range()}")
        if isinstance(v, int):
            try:
                float(v)
            except OverflowError:
                raise ScenarioError(source, key, v, f"must be {kind}{self._range()}{self._magnitude()}") from None
        if self.integer and (isinstance(v, float) and not v.is_integer()):
            raise ScenarioError(source, key, v, f"must be an integer{self._range()}")
        if math.isnan(v) or (math.isinf(v) and not (self.inf and v > 0) and not (self.neg_inf and v < 0)):
            raise ScenarioError(source, key, v, f"must be a finite number{self._range()}"
                                + (" (inf = no limit)" if self.inf else "")
                                + (" (-inf = no limit)" if self.neg_inf else ""))
        if self.gt is not None and not v > self.gt:
            raise ScenarioError(source, key, v, f"must be {kind}{self._range()}")
        if self.ge is not None and not v >= self.ge:
            raise ScenarioError(source, key, v, f"must be {kind}{self._range()}")
        if self.le is not None and not v <= self.le:
            raise ScenarioError(source, key, v, f"must be {kind}{self._range()}")
        if self.choices is not None and v not in self.choices:
            raise ScenarioError(source, key, v, f"must be one of {', '.join(map(str, self.choices))}")
        if self.magnitude is not None and v != 0 and not math.isinf(v):
            lo, hi = self.magnitude
            if not lo <= abs(v) <= hi:
                raise ScenarioError(source, key, v, f"must be {kind}{self._range()}{self._magnitude()}")
        return int(v) if self.integer else float(v)

    def passes(self, a: Any) -> Any:
        """Which values of a float array `check` accepts (a boolean array), without the messages:
        a batch checks its columns at once and asks `check` only of the values this refuses."""
        import numpy as np
        a = np.asarray(a, dtype=np.float64)
        finite = np.isfinite(a)
        ok = finite.copy()
        if self.inf:
            ok |= a == np.inf
        if self.neg_inf:
            ok |= a == -np.inf
        if self.integer:
            ok &= ~finite | (a == np.floor(a))
        with np.errstate(invalid="ignore"):
            if self.gt is not None:
                ok &= a > self.gt
            if self.ge is not None:
                ok &= a >= self.ge
            if self.le is not None:
                ok &= a <= self.le
            if self.choices is not None:
                ok &= np.isin(a, self.choices)
            if self.magnitude is not None:
                lo, hi = self.magnitude
                m = np.abs(a)
                ok &= (a == 0) | ~finite | ((m >= lo) & (m <= hi))
        return ok

    def _magnitude(self) -> str:
        if self.magnitude is None:
            return ""
        lo, hi = self.magnitude
        return f" of magnitude {lo:g} to {hi:g} (or 0)" if self.gt is None else f" from {lo:g} to {hi:g}"

    def _range(self) -> str:
        if self.le is not None and self.ge is not None:
            return f" from {self.ge:g} to {self.le:g}"
        if self.gt is not None:
            return f" > {self.gt:g}"
        if self.ge is not None:
            return f" >= {self.ge:g}"
        if self.le is not None:
            return f" <= {self.le:g}"
        return ""


class Text:
    def __init__(self, default: str, choices: tuple[str, ...]):
        self.default, self.choices = default, choices

    def check(self, source: str, key: str, v: Any) -> str:
        if not isinstance(v, str) or v not in self.choices:
            raise ScenarioError(source, key, v, "must be one of " + ", ".join(f'"{c}"' for c in self.choices))
        return v


class Bool:
    def __init__(self, default: bool):
        self.default = default

    def check(self, source: str, key: str, v: Any) -> bool:
        if not isinstance(v, bool):
            raise ScenarioError(source, key, v, "must be true or false")
        return v


class Vec:
    def __init__(self, default: list[float]):
        self.default = default

    def check(self, source: str, key: str, v: Any) -> list[float]:
        n = len(self.default)
        if not isinstance(v, list) or len(v) != n:
            raise ScenarioError(source, key, v, f"must be a list of {n} numbers")
        return [Num(0.0).check(source, f"{key}[{i}]", x) for i, x in enumerate(v)]


class Tbl:
    """A piecewise-linear table {t = [...], <col> = [...]}; a repeated time is a step."""

    def __init__(self, col: str, default: dict[str, list[float]] | None = None):
        self.col, self.default = col, default

    def check(self, source: str, key: str, v: Any) -> dict[str, list[float]]:
        allowed = f"must be a table {{t = [...], {self.col} = [...]}} of equally long number lists, t not decreasing"
        if not isinstance(v, dict) or set(v) != {"t", self.col}:
            raise ScenarioError(source, key, v, allowed)
        t, y = v["t"], v[self.col]
        if not isinstance(t, list) or not isinstance(y, list) or len(t) != len(y) or not t:
            raise ScenarioError(source, key, v, allowed)
        t = [Num(0.0).check(source, f"{key}.t[{i}]", x) for i, x in enumerate(t)]
        y = [Num(0.0).check(source, f"{key}.{self.col}[{i}]", x) for i, x in enumerate(y)]
        if any(b < a for a, b in zip(t, t[1:])):
            raise ScenarioError(source, f"{key}.t", t, "times must not decrease")
        return {"t": t, self.col: y}


class Sig:
    """A number or a signal of time: a number (a constant), a piecewise-linear table
    ``{t = [...], NAME = [...]}`` with any one value column (a repeated time is a step), or a sine
    ``{sine = {amplitude, frequency, offset}}`` (frequency in Hz). ``value`` bounds every value the
    signal takes (each table value; offset ± amplitude)."""

    SINE = ("amplitude", "frequency", "offset")

    def __init__(self, default: float, value: Num):
        self.default, self.value = default, value

    def allowed(self) -> str:
        return ("must be a number, a table {t = [...], NAME = [...]} (t not decreasing) or "
                "{sine = {amplitude, frequency, offset}}")

    def check(self, source: str, key: str, v: Any) -> Any:
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return self.value.check(source, key, v)
        if not isinstance(v, dict):
            raise ScenarioError(source, key, v, self.allowed())
        if set(v) == {"sine"}:
            s = v["sine"]
            if not isinstance(s, dict):
                raise ScenarioError(source, f"{key}.sine", s, "must be a table {amplitude, frequency, offset}")
            for k in s:
                if k not in self.SINE:
                    raise ScenarioError(source, f"{key}.sine.{k}", s[k], "unknown key" + did_you_mean(k, self.SINE)
                                        + " allowed: " + ", ".join(self.SINE))
            for k in ("amplitude", "frequency"):
                if k not in s:
                    raise ScenarioError(source, f"{key}.sine", s, f"needs {k}")
            amp = Num(0.0).check(source, f"{key}.sine.amplitude", s["amplitude"])
            freq = Num(0.0, ge=0).check(source, f"{key}.sine.frequency", s["frequency"])
            off = Num(0.0).check(source, f"{key}.sine.offset", s.get("offset", 0.0))
            for x in (off - abs(amp), off + abs(amp)):
                if not in_range(self.value, x):
                    raise ScenarioError(source, f"{key}.sine", s, f"takes the value {x:g}; the signal must stay "
                                        f"{range_text(self.value)}")
            return {"sine": {"amplitude": amp, "frequency": freq, "offset": off}}
        cols = [k for k in v if k != "t"]
        if "t" not in v or len(cols) != 1:
            raise ScenarioError(source, key, v, self.allowed())
        col = cols[0]
        tb = Tbl(col).check(source, key, v)
        t = tb["t"]
        for a, b, c in zip(t, t[1:], t[2:]):
            if a == b == c:
                raise ScenarioError(source, f"{key}.t", t, f"a time may appear at most twice (a step); {a!r} "
                                    "appears more")
        for i, y in enumerate(tb[col]):
            self.value.check(source, f"{key}.{col}[{i}]", y)
        return tb


def resolve_section(schema: Mapping[str, Any], data: Any, source: str, prefix: str) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise ScenarioError(source, prefix, data, "must be a table")
    for k in data:
        if k not in schema:
            allowed = ", ".join(sorted(schema))
            full = f"{prefix}.{k}" if prefix else k
            hint = did_you_mean(full, [f"{prefix}.{c}" if prefix else c for c in schema])
            raise ScenarioError(source, full, data[k], f"unknown key{hint} allowed here: {allowed}"
                                if hint else f"unknown key; allowed here: {allowed}")
    out: dict[str, Any] = {}
    for k, spec in schema.items():
        key = f"{prefix}.{k}" if prefix else k
        if isinstance(spec, dict):
            out[k] = resolve_section(spec, data.get(k, {}), source, key)
        elif k in data:
            out[k] = spec.check(source, key, data[k])
        else:
            out[k] = copy.deepcopy(spec.default)
    return out


def range_text(spec: Num) -> str:
    """The allowed range of a number, as a phrase ("> 0", ">= 0", "one of 1, 2", "finite")."""
    if spec.choices is not None:
        return "one of " + ", ".join(map(str, spec.choices))
    if spec.le is not None and spec.ge is not None:
        return f"from {spec.ge:g} to {spec.le:g}"
    if spec.gt is not None:
        return f"> {spec.gt:g}"
    if spec.ge is not None:
        return f">= {spec.ge:g}"
    return "finite"


def in_range(spec: Num | None, v: float) -> bool:
    """Whether v is allowed by spec (None: any finite number)."""
    if spec is None:
        return math.isfinite(v)
    if not math.isfinite(v) and not (spec.inf and v == math.inf):
        return False
    if spec.gt is not None and not v > spec.gt:
        return False
    if spec.choices is not None and v not in spec.choices:
        return False
    if spec.le is not None and not v <= spec.le:
        return False
    return not (spec.ge is not None and not v >= spec.ge)
