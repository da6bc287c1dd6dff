"""TOML in and out, in one place: the reader is ``tomllib`` on Python 3.11+ and ``tomli`` before
(the package supports 3.9); the writer is a small one for scenario data. Every module reads TOML
through :func:`loads` here, never ``tomllib`` itself."""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping
from typing import Any, Callable

if sys.version_info >= (3, 11):
    import tomllib as _reader
else:  # pragma: no cover - depends on the interpreter
    import tomli as _reader

__all__ = ["TOMLDecodeError", "dumps", "loads", "parse_value"]

TOMLDecodeError = _reader.TOMLDecodeError


def loads(text: str) -> dict[str, Any]:
    """Parses a TOML document (raises :class:`TOMLDecodeError`)."""
    return _reader.loads(text)


def parse_value(text: str) -> object:
    """One TOML value as written on a command line (``12``, ``"rk4"``, ``[1, 2]``); text that is
    no TOML value stays the string it is."""
    try:
        return loads(f"v = {text}")["v"]
    except TOMLDecodeError:
        return text


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        return "inf" if v == math.inf else ("-inf" if v == -math.inf else repr(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else _value(k)


def _is_table_value(v: Any) -> bool:
    return isinstance(v, dict) and "t" in v and len(v) == 2 and all(isinstance(x, list) for x in v.values())


def dumps(data: Mapping[str, Any], inline: tuple[str, ...] = (),
          comment: Callable[[str], str | None] | None = None) -> str:
    """A small TOML writer for scenario data (tables, arrays of tables, inline tables).

    ``comment(dotted key)`` (an array's items spelt ``name[i].key``) may return a comment for the
    end of that key's line."""
    lines: list[str] = []

    def line(key: str, k: str, v: Any) -> str:
        text = f"{_key(k)} = {_value(v)}"
        note = comment(key) if comment is not None else None
        return f"{text}  # {note}" if note else text

    def emit(d: Mapping[str, Any], path: list[str]) -> None:
        scalars = [(k, v) for k, v in d.items()
                   if not isinstance(v, dict) or ".".join(path + [k]) in inline or _is_table_value(v)]
        scalars = [(k, v) for k, v in scalars if not (isinstance(v, list) and v and isinstance(v[0], dict))]
        subs = [(k, v) for k, v in d.items() if (k, v) not in scalars and isinstance(v, dict)]
        arrays = [(k, v) for k, v in d.items() if isinstance(v, list) and v and isinstance(v[0], dict)]
        if path and (scalars or not subs):
            lines.append(f"[{'.'.join(map(_key, path))}]")
        for k, v in scalars:
            lines.append(line(".".join(path + [k]), k, v))
        if scalars or path:
            lines.append("")
        for k, v in subs:
            emit(v, path + [k])
        for k, items in arrays:
            for item in items:
                lines.append(f"[[{'.'.join(map(_key, path + [k]))}]]")
                for kk, vv in item.items():
                    lines.append(line(".".join(path + [f"{k}[i]", kk]), kk, vv))
                lines.append("")

    emit(data, [])
    return "\n".join(lines).rstrip() + "\n"
