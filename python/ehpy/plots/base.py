"""What every figure shares: the Agg backend (no display needed) and an atomic PNG write."""

from __future__ import annotations

import os
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from ..result import atomic_write

__all__ = ["DPI", "save"]

DPI = 130  # figures of runs and of the report


def save(fig: Any, path: str | os.PathLike[str]) -> None:
    """Writes a pyplot figure as PNG (under a temporary name, then renamed) and closes it."""
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=DPI, bbox_inches="tight", format="png"))
    plt.close(fig)
