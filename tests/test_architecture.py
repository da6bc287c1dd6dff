"""docs/architecture.md stays true: every path it names exists, and it names every source file
of the core (crates/ehcore/src), the binding (src/) and the package (python/ehpy).

How a name on the page is read: a section whose heading names one of those three folders reads
its names from there; a table row whose first cell is one folder (`model/`) reads the rest of
the row from that folder; a path beginning with a top-level folder of the repository
(`python/ehpy/units.py`, `tests/`) reads from the repository. A folder's `mod.rs` or
`__init__.py` is named by its folder (the page says so)."""
from __future__ import annotations

import itertools
import re
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PAGE = REPO / "docs" / "architecture.md"
ROOTS = ("crates/ehcore/src", "src", "python/ehpy")
TOP = ("crates/", "src/", "python/", "tests/", "benches/", "docs/", ".ci/")
PATH = re.compile(r"^[\w.{},/-]+$")
SUFFIXES = (".rs", ".py", ".pyi", ".toml", ".md")


def _expand(p: str) -> list[str]:
    """`models/{servo,circuit}.py` -> both paths."""
    m = re.search(r"\{([^}]*)\}", p)
    if not m:
        return [p]
    return list(itertools.chain.from_iterable(_expand(p[:m.start()] + alt + p[m.end():])
                                              for alt in m.group(1).split(",")))


def _is_path(span: str) -> bool:
    return bool(PATH.match(span)) and (span.endswith("/") or span.endswith(SUFFIXES))


def _named() -> tuple[set[Path], list[str]]:
    """(every path the page names, resolved; the names that resolve to nothing)."""
    named: set[Path] = set()
    missing: list[str] = []
    root: str | None = None
    fence = False

    def resolve(name: str, base: str | None) -> None:
        for p in _expand(name):
            if p.startswith(TOP) and (REPO / p).exists():
                named.add((REPO / p).resolve())
                continue
            bases = [base] if base is not None else list(ROOTS)
            hits = [REPO / b / p for b in bases if (REPO / b / p).exists()]
            if hits:
                named.update(h.resolve() for h in hits)
            else:
                missing.append(f"{name} (from {base or 'any of ' + ', '.join(ROOTS)})")

    for line in PAGE.read_text().splitlines():
        if line.startswith("```"):
            fence = not fence
            continue
        if fence:  # the diagrams: paths from the repository's top
            for tok in re.findall(r"[\w.{},/-]+", line):
                if tok.startswith(TOP) and _is_path(tok):
                    resolve(tok, "")
            continue
        spans = re.findall(r"`([^`]+)`", line)
        if line.startswith("## "):
            root = next((r for r in ROOTS for s in spans if s.rstrip("/") == r), None)
            continue
        folder = root
        if root is not None and line.startswith("|"):
            first = re.findall(r"`([^`]+)`", line.split("|")[1])
            if len(first) == 1 and first[0].endswith("/"):
                folder = f"{root}/{first[0].rstrip('/')}"
                resolve(first[0], root)
                spans = re.findall(r"`([^`]+)`", "|".join(line.split("|")[2:]))
        for s in spans:
            if "<" in s or not _is_path(s):
                continue
            resolve(s, folder)
    return named, missing


def _sources() -> list[Path]:
    out = sorted((REPO / "crates/ehcore/src").rglob("*.rs")) + sorted((REPO / "src").glob("*.rs"))
    out += sorted((REPO / "python/ehpy").rglob("*.py"))
    return [p.resolve() for p in out]


def test_every_path_the_page_names_exists():
    _, missing = _named()
    assert not missing, f"docs/architecture.md names paths that do not exist: {missing}"


def test_the_page_names_every_source_file():
    named, _ = _named()
    unnamed = []
    for f in _sources():
        if f in named:
            continue
        if f.name in ("mod.rs", "__init__.py") and f.parent in named:
            continue
        unnamed.append(str(f.relative_to(REPO)))
    assert not unnamed, f"docs/architecture.md does not name: {unnamed}"


def test_the_reader_resolves_rows_and_sections():
    # the reading rules above, on names the page has today
    named, _ = _named()
    for rel in ("crates/ehcore/src/closed_loop/lab.rs", "crates/ehcore/src/model/circuit/keys.rs",
                "src/law.rs", "python/ehpy/law.py", "python/ehpy/models/servo.py", "python/ehpy/plots/bode.py",
                "tests/test_layering.py"):
        assert (REPO / rel).resolve() in named, rel
    assert _expand("a/{b,c}.py") == ["a/b.py", "a/c.py"]
    assert not _is_path("_core.servo_schema()") and not _is_path("cylinder[2].k") and _is_path("study/")
