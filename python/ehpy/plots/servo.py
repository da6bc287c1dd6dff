"""Figures of single servo runs."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np

from .._toml import TOMLDecodeError, loads
from ..result import Result
from .base import save

CONTROLLERS = {"backstepping-dob": "backstepping with DOB 1", "backstepping": "backstepping without observers",
               "pid": "PID", "none": "open loop"}


def run_title(r: Result, source: str | None = None) -> str:
    """A readable title of a servo run: where it came from, the controller and the model."""
    try:
        sc = loads(r.scenario_text or "")
    except TOMLDecodeError:
        sc = {}
    ctl = sc.get("controller", {})
    kind = ctl.get("kind", "backstepping-dob")
    what = CONTROLLERS.get(kind, kind)
    if kind == "backstepping-dob" and ctl.get("l3", 0.0):
        what += " + DOB 2"
    if kind in ("backstepping-dob", "backstepping"):
        what += ", measured velocity" if ctl.get("velocity") == "measured" else ", Levant velocity"
    if hasattr(r, "law_signals"):  # a law written in Python ran, not the scenario's kind
        what = f"Python law {getattr(r, 'ehpy_law', '')}".rstrip()
    model = sc.get("model", r.kind)
    name = ""
    if source:
        name = (f"scenario {source[len('builtin:'):]}" if source.startswith("builtin:")
                else Path(source).name) + ": "
    return f"{name}{'pump-fed servo' if model == 'pump-fed' else 'servo'}, {what}"


def plot_servo(r: Result, path: str | os.PathLike[str], title: str | None = None) -> None:
    """Position and reference, tracking error, |error| on a log scale (the steady error next to the
    start-up transient), control input, load force and its estimate.

    ``title`` is the run's source (a file or ``builtin:NAME``); the figure's title names it with
    the controller and the model."""
    fig, ax = plt.subplots(5, 1, figsize=(8, 11), sharex=True)
    t = r.t
    try:
        t_skip = float(loads(r.scenario_text or "").get("sim", {}).get("t_skip", 0.0))
    except TOMLDecodeError:
        t_skip = 0.0
    ax[0].plot(t, r["yd"] * 1e3, "k--", lw=1, label="reference $y_d$")
    ax[0].plot(t, r["x1"] * 1e3, lw=1.2, label="position $x_1$")
    ax[0].set_ylabel("position [mm]")
    ax[1].plot(t, r["e"] * 1e6, lw=1)
    ax[1].set_ylabel("error $x_1-y_d$ [µm]")
    ax[2].semilogy(t, np.abs(r["e"]) + 1e-12, lw=0.8, label="|error|")
    ax[2].set_ylabel("|error| [m] (log)")
    steady = np.abs(r["e"][t >= t_skip])
    steady = steady[np.isfinite(steady) & (steady > 0)]
    if steady.size:  # the zero crossings' dips would set the scale otherwise
        ax[2].set_ylim(bottom=1e-2 * float(np.median(steady)))
    rmse = r.metrics.get("rmse_e", float("nan"))
    ax[2].axvline(t_skip, color="grey", ls=":", lw=1,
                  label=f"metrics from t = {t_skip:g} s: RMS error {rmse:.3g} m")
    ax[2].legend(loc="upper right", fontsize=8)
    ax[3].plot(t, r["u"], lw=1)
    ax[3].set_ylabel("control input u [V]")
    ax[4].plot(t, r["d"], "k--", lw=1, label="load force d")
    ax[4].plot(t, r["d_hat"], lw=1, label=r"estimate $\hat d$")
    ax[4].set_ylabel("force [N]")
    ax[4].set_xlabel("time [s]")
    for a in ax:
        a.grid(alpha=0.3)
    ax[0].legend(loc="upper right")
    ax[4].legend(loc="upper right")
    fig.suptitle(run_title(r, title) + f"\nstatus {r.status} ({r.status_text})", fontsize=11)
    fig.tight_layout()
    save(fig, path)


def overlay(ax: Any, t: Any, series: Sequence[tuple[Any, str]], ylabel: str) -> None:
    for y, label in series:
        ax.plot(t, y, lw=1, label=label)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right")
