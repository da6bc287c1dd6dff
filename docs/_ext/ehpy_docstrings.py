"""Rewrites the references to the team's design note that some docstrings still carry (its name
and a section sign, "§8.3") into links to the documentation page that covers that section, so the
API reference reads on its own.

Remove once no docstring of the package names the design note.
"""

from __future__ import annotations

import re
from typing import Any

# section of the design note -> page of these docs
SECTION_PAGE = {
    "1": "model", "2": "model", "3": "model", "3.3": "model", "4": "model", "5": "model",
    "6": "model", "7": "numerics", "7.3": "keys", "8.1": "keys", "8.2": "metrics",
    "8.3": "metrics", "8.4": "cli", "8.5": "api", "8.6": "studies", "9": "cli", "10": "performance",
    "11": "architecture",
}
PATTERN = re.compile(r"\(?\bS[P]EC\s*§\s*([0-9]+(?:\.[0-9]+)?)\)?")
TITLE = {"model": "the model", "numerics": "numerics", "keys": "scenario keys", "metrics": "metrics",
         "cli": "the command line", "api": "the Python API", "studies": "studies",
         "performance": "performance", "architecture": "architecture"}


def _sub(m: re.Match[str]) -> str:
    sec = m.group(1)
    page = SECTION_PAGE.get(sec, SECTION_PAGE.get(sec.split(".")[0], "model"))
    text = f":doc:`{TITLE[page]} <{page}>`"
    return f"({text})" if m.group(0).startswith("(") else text


def rewrite(lines: list[str]) -> None:
    for i, line in enumerate(lines):
        lines[i] = PATTERN.sub(_sub, line)


def _process(app: Any, what: str, name: str, obj: Any, options: Any, lines: list[str]) -> None:
    rewrite(lines)


def setup(app: Any) -> dict[str, Any]:
    # before numpydoc (priority 500) reads the lines
    app.connect("autodoc-process-docstring", _process, priority=400)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
