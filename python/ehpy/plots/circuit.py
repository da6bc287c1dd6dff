"""Figures of circuit runs: the paper's Fig. 5 (hydcyl) and Fig. 6 (hydcyl4), and a generic plot.

Every function takes a circuit :class:`ehpy.Result` (signals ``t``, ``q_pump``, ``p1`` and the
per-cylinder ``p2``, ``p3``, ``x``, ``v``, ``q``, ``area``; with a rod ``z``, ``theta``) and a
``.png`` path, draws on a pyplot-free Figure with the Agg canvas (no global state, safe in
threads) and writes the file atomically.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .._toml import TOMLDecodeError, loads
from .base import save

__all__ = ["fig5_hydcyl", "fig6_hydcyl4", "plot_circuit"]

MPA = 1e-6
MM = 1e3
LPM = 6e4  # m³/s -> l/min


def _cols(a: Any) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return a.reshape(len(a), -1)


def _cylinder_labels(r: Any, n: int) -> list[str]:
    """'cylinder i: K, Ac, β' from the scenario text when it is there."""
    labels = [f"cylinder {i + 1}" for i in range(n)]
    try:
        cyls = loads(getattr(r, "scenario_text", "") or "").get("cylinder", [])
    except TOMLDecodeError:
        return labels
    if len(cyls) != n:
        return labels
    for i, c in enumerate(cyls):
        parts = [f"{sym}={c[k]:.3g}" for k, sym in (("k", "K"), ("ac", "$A_c$"), ("beta", r"$\beta$")) if k in c]
        if parts:
            labels[i] += ": " + ", ".join(parts)
    return labels


def _figure(**kw: Any) -> Figure:
    fig = Figure(**kw)
    FigureCanvasAgg(fig)
    return fig


def _flow_axis(ax: Any, t: np.ndarray, q: np.ndarray) -> Any:
    tw = ax.twinx()
    tw.plot(t, q, color="0.45", lw=1.0, ls=":", label="pump flow $Q$")
    tw.set_ylabel("pump flow $Q$ [m³/s]", color="0.35")
    tw.tick_params(axis="y", colors="0.35")
    top = max(float(np.nanmax(q)), 1e-12)
    tw.set_ylim(0.0, 1.15 * top)
    return tw


def _legend(ax: Any, *more: Any, loc: str = "best", above: bool = False) -> None:
    h, lab = ax.get_legend_handles_labels()
    for a in more:
        h2, l2 = a.get_legend_handles_labels()
        h, lab = h + h2, lab + l2
    if above:  # a row above the axes, clear of the curves
        ax.legend(h, lab, loc="lower left", bbox_to_anchor=(0.0, 1.01), ncol=min(len(h), 4), fontsize=8,
                  frameon=False, borderaxespad=0.0)
    else:
        ax.legend(h, lab, loc=loc, fontsize=8, framealpha=0.85)


def fig5_hydcyl(r: Any, path: str | os.PathLike[str]) -> None:
    """The paper's Fig. 5: pump pressure p1, valve outlet p2 and cylinder p3 of `hydcyl`, with
    the pump flow on a second axis."""
    t = np.asarray(r.t)
    fig = _figure(figsize=(8, 4.8))
    ax = fig.subplots()
    ax.plot(t, np.asarray(r["p1"]) * MPA, lw=1.6, label="$p_1$ pump")
    ax.plot(t, _cols(r["p2"])[:, 0] * MPA, lw=1.3, ls="--", label="$p_2$ valve outlet")
    ax.plot(t, _cols(r["p3"])[:, 0] * MPA, lw=1.3, label="$p_3$ cylinder")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("pressure [MPa]")
    ax.set_xlim(t[0], t[-1])
    ax.set_ylim(bottom=0.0)
    ax.grid(alpha=0.3)
    tw = _flow_axis(ax, t, np.asarray(r["q_pump"]))
    _legend(ax, tw, loc="lower right")
    ax.set_title("hydcyl: pressures; pump flow stops on [0.04, 0.05) s (Fig. 5)")
    save(fig, path)


def fig6_hydcyl4(r: Any, path: str | os.PathLike[str]) -> None:
    """The paper's Fig. 6: piston positions of the four `hydcyl4` cylinders and the pump
    pressure p1 (pump flow on a second axis)."""
    t = np.asarray(r.t)
    x = _cols(r["x"])
    labels = _cylinder_labels(r, x.shape[1])
    fig = _figure(figsize=(8, 7))
    ax = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    for i in range(x.shape[1]):
        ax[0].plot(t, x[:, i] * MM, lw=1.4, label=labels[i])
    ax[0].set_ylabel("piston position $x$ [mm]")
    ax[0].set_ylim(bottom=0.0)
    ax[0].grid(alpha=0.3)
    ax[0].legend(loc="lower right", fontsize=8)
    ax[0].set_title("hydcyl4: four cylinders on one pump; flow halves at 0.05 s (Fig. 6)")
    ax[1].plot(t, np.asarray(r["p1"]) * MPA, lw=1.5, color="k", label="$p_1$ pump")
    ax[1].set_ylabel("pump pressure $p_1$ [MPa]")
    ax[1].set_xlabel("time [s]")
    ax[1].set_ylim(bottom=0.0)
    ax[1].grid(alpha=0.3)
    tw = _flow_axis(ax[1], t, np.asarray(r["q_pump"]))
    _legend(ax[1], tw, loc="upper right")
    ax[1].set_xlim(t[0], t[-1])
    save(fig, path)


def plot_circuit(r: Any, path: str | os.PathLike[str], title: str | None = None) -> None:
    """Any circuit run: pressures (p1 and each p3, pump flow on a second axis), positions,
    velocities, and with a rod the rod's height and tilt."""
    t = np.asarray(r.t)
    p3, x, v = _cols(r["p3"]), _cols(r["x"]), _cols(r["v"])
    n = p3.shape[1]
    rod = "z" in r
    labels = [f"cylinder {i + 1}" for i in range(n)] if n > 1 else ["cylinder"]
    if rod and n == 2:
        labels = ["cylinder 1 (A)", "cylinder 2 (B)"]
    rows = 4 if rod else 3
    fig = _figure(figsize=(8, 2.6 * rows + 0.6))
    ax = fig.subplots(rows, 1, sharex=True)
    ax[0].plot(t, np.asarray(r["p1"]) * MPA, lw=1.6, color="k", label="$p_1$ pump")
    for i in range(n):
        ax[0].plot(t, p3[:, i] * MPA, lw=1.1, label=f"$p_3$ {labels[i]}")
    ax[0].set_ylabel("pressure [MPa]")
    tw = _flow_axis(ax[0], t, np.asarray(r["q_pump"]))
    _legend(ax[0], tw, above=True)
    for i in range(n):
        ax[1].plot(t, x[:, i] * MM, lw=1.1, label=labels[i])
        ax[2].plot(t, v[:, i], lw=1.0, label=labels[i])
    ax[1].set_ylabel("piston position $x$ [mm]")
    ax[2].set_ylabel("piston velocity $v$ [m/s]")
    _legend(ax[1], above=True)
    if rod:
        ax[3].plot(t, np.asarray(r["z"]) * MM, lw=1.3, label="rod centre $z$ [mm]")
        ax[3].set_ylabel("rod centre $z$ [mm]")
        tw3 = ax[3].twinx()
        tw3.plot(t, np.asarray(r["theta"]) * 1e3, lw=1.0, color="C3", label=r"tilt $\theta$ [mrad]")
        tw3.set_ylabel(r"tilt $\theta$ [mrad]", color="C3")
        tw3.tick_params(axis="y", colors="C3")
        _legend(ax[3], tw3, above=True)
    for a in ax:
        a.grid(alpha=0.3)
    ax[-1].set_xlabel("time [s]")
    ax[-1].set_xlim(t[0], t[-1])
    fig.suptitle(title or f"circuit run: {n} cylinder{'s' if n > 1 else ''}{' and a rod' if rod else ''}")
    fig.tight_layout()
    save(fig, path)
