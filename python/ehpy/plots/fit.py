"""The figure of a fit (``ehpy fit``, :meth:`ehpy.analysis.fit.FitResult.plot`): per measured
signal the data with the fitted model's run, and the residual against its noise level."""

from __future__ import annotations

import math
import os
from typing import Any

import matplotlib.pyplot as plt

from ..result import atomic_write
from . import base  # noqa: F401  (the Agg backend)

__all__ = ["plot_fit"]


def plot_fit(fr: Any, path: str | os.PathLike[str], rms_limit: float) -> None:
    """Writes the figure of an :class:`ehpy.analysis.fit.FitResult` as a .png; the residual
    panels mark ±``rms_limit`` times each signal's noise level (the fit's residual check)."""
    names = list(fr.measured)
    fig, axes = plt.subplots(2 * len(names), 1, sharex=True, figsize=(8, 2.6 * 2 * len(names)))
    for k, name in enumerate(names):
        ax, axr = axes[2 * k], axes[2 * k + 1]
        ax.plot(fr.t, fr.measured[name], ".", ms=2, color="0.5", label="data")
        ax.plot(fr.t, fr.fitted[name], "-", lw=1, label="fitted model")
        ax.set_ylabel(name + (" [m]" if name == "y" else " [Pa]"))
        ax.legend(fontsize=8)
        axr.plot(fr.t, fr.measured[name] - fr.fitted[name], lw=0.8)
        sig = fr.noise.get(name)
        if sig and math.isfinite(sig):
            for sgn in (-rms_limit, rms_limit):
                axr.axhline(sgn * sig, color="r", lw=0.6, ls="--")
        axr.set_ylabel("residual")
    axes[-1].set_xlabel("t [s]")
    text = ", ".join(f"{k} = {v:.4g} ± {fr.std_errors[k]:.2g}" for k, v in fr.estimates.items())
    if fr.warnings:
        text += f"  — NOT CREDIBLE ({len(fr.warnings)} warning(s), see fit.json)"
    axes[0].set_title(text, fontsize=8, color="r" if fr.warnings else "k")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110), ".png")
    plt.close(fig)
