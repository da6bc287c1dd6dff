"""A study's output directory: its paths and its manifest (a hash of everything that decides
the numbers, so a resume refuses a different study)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..result import atomic_write
from .spec import FORMAT, StudySpec


def default_out(spec: StudySpec) -> Path:
    return Path("ehpy-results") / f"montecarlo-{spec.name}"


def _read_manifest(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}


def _write_manifest(path: Path, data: Mapping[str, Any]) -> None:
    text = json.dumps(data, indent=1, sort_keys=True)
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def _manifest(spec: StudySpec, digest: str, chunk: int, complete: bool,
              builds: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    m = {"format": FORMAT, "hash": digest, "source": spec.source, "name": spec.name, "n": spec.n,
         "controllers": spec.controllers, "runs": spec.n_runs, "chunk_size": chunk, "complete": complete,
         "study": spec.identity()}
    if builds is not None:  # what ran each chunk: a record, outside the hash and the identity
        m["builds"] = builds
    return m


@dataclass
class StudyPaths:
    dir: Path
    manifest: Path
    metrics: Path
    summary: Path
    trajectories: Path | None = None
    envelope: Path | None = None
    plots: list[Path] = field(default_factory=list)

    def __str__(self) -> str:
        return str(self.dir)
