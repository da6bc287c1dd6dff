"""Bode figures: the linearised loop (``ehpy linearize --plot``) and the measured frequency
response beside it (``ehpy frequency-response --plot``)."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from ..result import atomic_write
from . import base  # noqa: F401  (the Agg backend)

__all__ = ["GAIN_SPAN_DB", "PHASE_SPAN_DEG", "bode_axes", "clamp_flat", "frequency_response_figure", "save_png"]

#: Smallest y-range drawn: a response flatter than this (round-off, ±1e-7 dB) is drawn flat in it.
GAIN_SPAN_DB = 2.0
PHASE_SPAN_DEG = 10.0


def clamp_flat(ax: Any, values: Any, min_span: float) -> None:
    """Keeps the y-range of ``ax`` at least ``min_span`` wide about the finite ``values``, so
    that matplotlib does not autoscale onto round-off (and shows no offset)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    ax.ticklabel_format(axis="y", useOffset=False, style="plain")
    if v.size == 0:
        return
    lo, hi = float(v.min()), float(v.max())
    if hi - lo < min_span:
        mid = 0.5 * (lo + hi)
        if abs(mid) < 0.5 * min_span:
            mid = 0.0
        ax.set_ylim(mid - 0.5 * min_span, mid + 0.5 * min_span)


def bode_axes(f_hz: np.ndarray, h: np.ndarray, label: str, title: str) -> Any:
    """The Bode figure of the complex response ``h`` at ``f_hz`` [Hz]."""
    import matplotlib.pyplot as plt
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    db = 20 * np.log10(np.abs(h))
    ph = np.degrees(np.unwrap(np.angle(h)))
    ax1.semilogx(f_hz, db)
    ax1.set_ylabel(f"|{label}| [dB]")
    ax2.semilogx(f_hz, ph)
    ax2.set_ylabel("phase [deg]")
    ax2.set_xlabel("frequency [Hz]")
    for ax in (ax1, ax2):
        ax.grid(True, which="both", alpha=0.3)
    clamp_flat(ax1, db, GAIN_SPAN_DB)
    clamp_flat(ax2, ph, PHASE_SPAN_DEG)
    ax1.set_title(title)
    fig.tight_layout()
    return fig


def frequency_response_figure(fr: Any, title: str = "") -> Any:
    """The measured points of an :class:`ehpy.analysis.frequency.FrequencyResponse` over its
    linear model drawn densely; a run whose status is not 0 is marked (red), not drawn as a
    measured point."""
    import matplotlib.pyplot as plt
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    lin_db = 20 * np.log10(fr.gain_dense)
    ax1.semilogx(fr.freqs_dense, lin_db, "k-", label="linearised")
    ax2.semilogx(fr.freqs_dense, fr.phase_dense, "k-")
    db_all: list[np.ndarray] = [lin_db]
    ph_all: list[np.ndarray] = [np.asarray(fr.phase_dense)]
    lin_at = 20 * np.log10(fr.gain_linear)
    failed = False
    for i, a in enumerate(fr.amplitudes):
        ok = np.asarray(fr.status[i]) == 0
        with np.errstate(divide="ignore", invalid="ignore"):
            db = 20 * np.log10(fr.gain[i])
        ax1.semilogx(fr.freqs[ok], db[ok], "o", ms=4, label=f"measured, amplitude {a:g} m")
        ax2.semilogx(fr.freqs[ok], fr.phase[i][ok], "o", ms=4)
        db_all.append(db[ok])
        ph_all.append(np.asarray(fr.phase[i])[ok])
        bad = ~ok
        if bad.any():
            # at its measured value where it has one (status 2), else on the linear curve
            y = np.where(np.isfinite(db), db, lin_at)[bad]
            ax1.semilogx(fr.freqs[bad], y, "x", color="red", ms=8, mew=2,
                         label=None if failed else "run with status ≠ 0 (see the status column)")
            yp = np.where(np.isfinite(fr.phase[i]), fr.phase[i], fr.phase_linear)[bad]
            ax2.semilogx(fr.freqs[bad], yp, "x", color="red", ms=8, mew=2)
            for fx in fr.freqs[bad]:
                for ax in (ax1, ax2):
                    ax.axvline(fx, color="red", alpha=0.25, lw=1)
            failed = True
    ax1.set_ylabel("|y / yd| [dB]")
    ax2.set_ylabel("phase [deg]")
    ax2.set_xlabel("frequency [Hz]")
    for ax in (ax1, ax2):
        ax.grid(True, which="both", alpha=0.3)
    clamp_flat(ax1, np.concatenate(db_all), GAIN_SPAN_DB)
    clamp_flat(ax2, np.concatenate(ph_all), PHASE_SPAN_DEG)
    ax1.legend(fontsize=8)
    if title:
        ax1.set_title(title)
    fig.tight_layout()
    return fig


def save_png(fig: Any, path: str | os.PathLike[str]) -> None:
    """Writes a Bode figure as a .png (under a temporary name, then renamed) and closes it."""
    import matplotlib.pyplot as plt
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110), ".png")
    plt.close(fig)
