"""The figures of ``ehpy reproduce``: the paper's tracking, observer, control-input and Lyapunov
figures, the pump-fed servo, and the circuit's Fig. 5 and Fig. 6."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Callable

import matplotlib.pyplot as plt
import numpy as np

from ..result import Result
from .base import save
from .circuit import fig5_hydcyl, fig6_hydcyl4

__all__ = ["paper_figures"]


def paper_figures(out: Path, R: Mapping[str, Result], bound: float, t_skip: float) -> dict[str, str]:
    """The report's figures from its runs (by name); returns figure key -> file name in out."""
    figs: dict[str, str] = {}

    def put(key: str, fname: str, draw: Callable[[], Any]) -> None:
        fig = draw()
        save(fig, out / fname)
        figs[key] = fname

    fig5_hydcyl(R["hydcyl"], out / "fig5_hydcyl.png")
    figs["fig5"] = "fig5_hydcyl.png"
    fig6_hydcyl4(R["hydcyl4"], out / "fig6_hydcyl4.png")
    figs["fig6"] = "fig6_hydcyl4.png"
    a, b, p = R["paper_dob"], R["paper_bs"], R["paper_pid"]

    def tracking() -> Any:
        fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
        ax[0].plot(a.t, a["yd"] * 1e3, "k--", lw=1, label="reference $y_d$")
        ax[0].plot(a.t, a["x1"] * 1e3, lw=1.2, label="with DOB")
        ax[0].plot(b.t, b["x1"] * 1e3, lw=1, alpha=0.8, label="without DOB")
        ax[0].plot(p.t, p["x1"] * 1e3, lw=0.8, alpha=0.6, label="PID")
        ax[0].set_ylabel("position [mm]")
        ax[0].legend(loc="upper right")
        ax[0].set_title("Position tracking: backstepping with and without disturbance observer, and PID")
        ax[1].plot(a.t, a["e"] * 1e6, lw=1, label="with DOB")
        ax[1].plot(b.t, b["e"] * 1e6, lw=1, label="without DOB")
        ax[1].plot(p.t, p["e"] * 1e6, lw=0.8, alpha=0.6, label="PID")
        ax[1].set_ylabel("error $x_1-y_d$ [µm]")
        ax[1].set_ylim(-1000, 1000)
        ax[1].legend(loc="upper right")
        for r, lab in ((a, "with DOB"), (b, "without DOB"), (p, "PID")):
            ax[2].semilogy(r.t, np.abs(r["e"]) + 1e-12, lw=0.8, label=lab)
        ax[2].set_ylabel("|error| [m] (log)")
        # head room above the data for the legend
        ax[2].set_ylim(1e-9, 1)
        ax[2].axvline(t_skip, color="grey", ls=":", lw=1, label=f"metrics from t = {t_skip:g} s")
        ax[2].legend(loc="upper right", ncol=4, fontsize=8)
        ax[2].set_xlabel("time [s]")
        for x in ax:
            x.grid(alpha=0.3)
        return fig

    def observers() -> Any:
        fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
        ax[0].plot(a.t, a["d"], "k--", lw=1, label="load force d")
        ax[0].plot(a.t, a["d_hat"], lw=1, label=r"DOB 1 estimate $\hat d$")
        ax[0].set_ylim(-50, 400)
        ax[0].set_ylabel("force [N]")
        ax[0].legend(loc="upper right")
        ax[0].set_title("Observers on the paper run (Levant velocity)")
        ax[1].plot(a.t, a["d"] - a["d_hat"], lw=0.8)
        ax[1].set_ylabel(r"$d-\hat d$ [N]")
        ax[1].set_ylim(-10, 10)
        ax[2].plot(a.t, a["x2"] * 1e3, "k--", lw=1, label="velocity $x_2$")
        ax[2].plot(a.t, a["v_hat"] * 1e3, lw=0.8, alpha=0.8, label=r"Levant $\hat v$")
        ax[2].set_ylabel("velocity [mm/s]")
        ax[2].set_xlabel("time [s]")
        ax[2].legend(loc="upper right")
        for x in ax:
            x.grid(alpha=0.3)
        return fig

    def control() -> Any:
        fig, ax = plt.subplots(figsize=(8, 4))
        ax.plot(a.t, a["u"], lw=1, label="with DOB")
        ax.plot(b.t, b["u"], lw=1, alpha=0.8, label="without DOB")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("control input u [V]")
        ax.set_title("Control input")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right")
        return fig

    def lyap() -> Any:
        fig, ax = plt.subplots(figsize=(8, 5.2))
        m = R["paper_dob_measured_v"]
        ax.semilogy(a.t, a["V3"], lw=1, label="$V_3$, paper run (Levant velocity)")
        ax.semilogy(m.t, m["V3"], lw=1, label="$V_3$, measured velocity")
        ax.semilogy(m.t, m["V2"], lw=1, label=r"$V_2=V_1+\frac{1}{2}z_2^2+\frac{1}{2}\tilde d^2$, measured velocity")
        ax.axhline(bound, color="r", ls="--", lw=1.2, label=f"ultimate bound {bound:.3g}")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("Lyapunov function (true states and d)")
        ax.set_title("Lyapunov function against the theorem's ultimate bound")
        ax.grid(alpha=0.3, which="both")
        # below the axes: inside, any place covers one of the curves
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, fontsize=8, frameon=False)
        return fig

    def pump() -> Any:
        fig, ax = plt.subplots(4, 1, figsize=(8, 10), sharex=True)
        names = [("pump_dob12", "DOB 1 + DOB 2"), ("pump_dob1", "DOB 1 only"), ("pump_bs", "no DOB"),
                 ("pump_dob12_measured_ps", "DOB 1 + 2, measured supply")]
        r0 = R["pump_dob12"]
        ax[0].plot(r0.t, r0["ps"] / 1e6, lw=1.2, label="supply p1")
        ax[0].plot(r0.t, r0["x3"] / 1e6, lw=1, label="load pressure x3")
        ax[0].set_ylabel("pressure [MPa]")
        # every panel says which controller it shows
        one = "backstepping, DOB 1 + DOB 2"
        ax[0].legend(loc="center right", title=one, title_fontsize=8)
        ax[0].set_title("Servo fed by the pump: 10 ms flow interruption at 1.00 s")
        for key, lab in names:
            r = R[key]
            ax[1].plot(r.t, r["e"] * 1e6, lw=1, label=lab)
        ax[1].set_ylabel("error [µm]")
        ax[1].set_ylim(-900, 1500)  # head room for the legend
        ax[1].legend(loc="upper right", ncol=2, fontsize=8, title="backstepping with", title_fontsize=8)
        ax[2].plot(r0.t, r0["d3_hat"] / 1e9, lw=1, label=one)
        ax[2].set_ylabel(r"DOB 2 $\hat D_3$ [GPa/s]")
        ax[2].legend(loc="upper right", fontsize=8)
        ax[3].plot(r0.t, r0["qs"] * 6e4, lw=1, label=one)
        ax[3].set_ylabel("servo draw Qs [L/min]")
        ax[3].legend(loc="lower left", fontsize=8)
        ax[3].set_xlabel("time [s]")
        for x in ax:
            x.grid(alpha=0.3)
            x.set_xlim(0.9, 1.3)
        return fig

    put("tracking", "tracking.png", tracking)
    put("observers", "observers.png", observers)
    put("control", "control.png", control)
    put("lyapunov", "lyapunov.png", lyap)
    put("pump", "pump_fed.png", pump)
    if "lab_all" in R:
        put("lab", "lab_servo.png", lambda: lab_servo_figure(R))
    return figs


def lab_servo_figure(R: Mapping[str, Result]) -> Any:
    """The paper's controller on the lab servo: tracking and error, DOB 1 only and DOB 1 + 2,
    against the same servo without its unmodelled effects."""
    fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    a, b, i = R["lab_all"], R["lab_all_dob2"], R["lab_ideal"]
    ax[0].plot(a.t, a["yd"] * 1e3, "k--", lw=1, label="reference $y_d$")
    ax[0].plot(a.t, a["x1"] * 1e3, lw=1.2, label="lab servo, DOB 1")
    ax[0].set_ylabel("position [mm]")
    ax[0].legend(loc="upper right", fontsize=8)
    for r, lab in ((i, "without the unmodelled effects, DOB 1"), (a, "lab servo, DOB 1"),
                   (b, "lab servo, DOB 1 + DOB 2")):
        ax[1].plot(r.t, r["e"] * 1e6, lw=0.9, label=lab)
    ax[1].set_ylabel(r"error $x_1 - y_d$ [µm]")
    ax[1].legend(loc="upper right", fontsize=8)
    ax[2].plot(a.t, a["pa"] / 1e6, lw=1, label="$p_A$ (cap side)")
    ax[2].plot(a.t, a["pb"] / 1e6, lw=1, label="$p_B$ (rod side)")
    ax[2].set_ylabel("chamber pressure [MPa]\n(lab servo, DOB 1)")
    ax[2].set_xlabel("time [s]")
    ax[2].legend(loc="upper right", fontsize=8)
    for x in ax:
        x.grid(alpha=0.3)
    return fig
