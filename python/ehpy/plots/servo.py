"""Figures of single servo runs."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import matplotlib.pyplot as plt

from ..result import Result
from .base import save


def plot_servo(r: Result, path: str | os.PathLike[str], title: str | None = None) -> None:
    """Position and reference, tracking error, control input, load force and its estimate."""
    fig, ax = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    t = r.t
    ax[0].plot(t, r["yd"] * 1e3, "k--", lw=1, label="reference $y_d$")
    ax[0].plot(t, r["x1"] * 1e3, lw=1.2, label="position $x_1$")
    ax[0].set_ylabel("position [mm]")
    ax[1].plot(t, r["e"] * 1e6, lw=1)
    ax[1].set_ylabel("error $x_1-y_d$ [µm]")
    ax[2].plot(t, r["u"], lw=1)
    ax[2].set_ylabel("control input u [-]")
    ax[3].plot(t, r["d"], "k--", lw=1, label="load force d")
    ax[3].plot(t, r["d_hat"], lw=1, label=r"estimate $\hat d$")
    ax[3].set_ylabel("force [N]")
    ax[3].set_xlabel("time [s]")
    for a in ax:
        a.grid(alpha=0.3)
    ax[0].legend(loc="upper right")
    ax[3].legend(loc="upper right")
    fig.suptitle(title or "servo run")
    save(fig, path)


def overlay(ax: Any, t: Any, series: Sequence[tuple[Any, str]], ylabel: str) -> None:
    for y, label in series:
        ax.plot(t, y, lw=1, label=label)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right")
