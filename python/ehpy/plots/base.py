"""What every figure shares: the Agg backend (no display needed) and an atomic write (PNG, SVG or PDF)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from ..result import atomic_write

__all__ = ["DPI", "FORMATS", "save"]

DPI = 130  # figures of runs and of the report


FORMATS = (".png", ".svg", ".pdf")


def save(fig: Any, path: str | os.PathLike[str]) -> None:
    """Writes a pyplot figure as PNG, SVG or PDF, by the path's suffix (under a temporary name,
    then renamed) and closes it."""
    suffix = Path(path).suffix.lower()
    fmt = suffix[1:] if suffix in FORMATS else "png"
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=DPI, bbox_inches="tight", format=fmt))
    plt.close(fig)
