"""The scenario-key reference, generated from the package's own schemas at build time.

The table itself lives in the package (:mod:`ehpy.units`, also behind ``ehpy scenarios show
NAME --all`` and the figures' axis units): ``load_schemas()`` is the one place that knows where
the schemas live, ``DOC`` holds each key's unit and meaning, and the default and the bounds come
from the schema itself. The build fails when a schema key has no ``DOC`` entry, or when ``DOC``
names a key the schema no longer has, so the page cannot drift from the code.

Use in a MyST page::

    ```{ehpy-keys} servo
    ```
"""

from __future__ import annotations

from typing import Any

from ehpy.keyref import describe, drift, flatten, load_schemas, rows
from ehpy.units import DOC

__all__ = ["DOC", "describe", "drift", "flatten", "load_schemas", "rows", "setup"]


def _table(family: str) -> Any:
    """A docutils table node (built directly: the page may be MyST or reST)."""
    from docutils import nodes

    def cell(text: str, literal: bool = False) -> Any:
        para = nodes.paragraph()
        para += nodes.literal(text, text) if literal else nodes.Text(text)
        return nodes.entry("", para)

    header = ("key", "unit", "default", "allowed", "meaning")
    widths = (20, 10, 14, 16, 40)
    table = nodes.table(classes=["ehpy-keys"])
    group = nodes.tgroup(cols=len(header))
    table += group
    group.extend(nodes.colspec(colwidth=w) for w in widths)
    head = nodes.thead()
    head += nodes.row("", *(cell(h) for h in header))
    group += head
    body = nodes.tbody()
    for key, unit, default, allowed, meaning in rows(family):
        body += nodes.row("", cell(key, True), cell(unit), cell(default, True), cell(allowed), cell(meaning))
    group += body
    return table


def setup(app: Any) -> dict[str, Any]:
    from docutils.parsers.rst import Directive
    from sphinx.errors import ExtensionError

    class KeysDirective(Directive):
        required_arguments = 1

        def run(self) -> list[Any]:
            family = self.arguments[0]
            if family not in DOC:
                raise self.error(f"ehpy-keys: unknown family {family!r}; one of {', '.join(DOC)}")
            return [_table(family)]

    def check(app: Any) -> None:
        problems = drift()
        if problems:
            raise ExtensionError("scenario-key reference out of date:\n  " + "\n  ".join(problems))

    app.add_directive("ehpy-keys", KeysDirective)
    app.connect("builder-inited", check)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
