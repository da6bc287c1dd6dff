"""Monte-Carlo study plots (docs/studies.md): error envelope, ECDFs, metric vs each sampled parameter.

Circuit studies get the same three files for circuit quantities: bands of p1(t) and x_1(t) (the
rod's z(t)), ECDFs and scatter plots of max_p1 and max_x_1 (max_z). The study's analyses draw
here too: the sensitivity indices (sensitivity.png) and the tuning's convergence and ECDF.

Drawn on bare ``matplotlib.figure.Figure`` objects (Agg, no pyplot state), saved as PNG under
a temporary name and renamed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..result import atomic_write
from ..units import family_of, label

DPI = 120


def _figure(w: float, h: float) -> Any:
    from matplotlib.figure import Figure
    return Figure(figsize=(w, h), layout="constrained")


def _save(fig: Any, path: Path) -> Path:
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=DPI))
    return path


def _colors(names: list[str]) -> dict[str, Any]:
    from matplotlib import colormaps
    cmap = colormaps["tab10"]
    return {c: cmap(i % 10) for i, c in enumerate(names)}


def plot_all(df: Any, spec: Any, envelope: Mapping[str, Any], outdir: Path) -> list[Path]:
    """Writes envelope.png (when bands exist), ecdf.png and scatter.png (when keys vary)."""
    envelope_plot, ecdf_plot, scatter_plot, bands = FIGURE_SETS[spec.model.study_figures]
    out = []
    if envelope.get(bands):
        out.append(envelope_plot(spec, envelope, outdir / "envelope.png"))
    out.append(ecdf_plot(df, spec, outdir / "ecdf.png"))
    if spec.vary:
        out.append(scatter_plot(df, spec, outdir / "scatter.png"))
    return out


def plot_envelope(spec: Any, envelope: Mapping[str, Any], path: Path) -> Path:
    """Percentile bands (p5–p95, p25–p75, median) of e(t) over time, one panel per controller."""
    bands: Mapping[str, np.ndarray] = envelope["bands"]
    t = np.asarray(envelope["t"])
    names = [c for c in spec.controllers if c in bands]
    col = _colors(spec.controllers)
    fig = _figure(8.0, 2.2 + 1.9 * len(names))
    axes = np.atleast_1d(fig.subplots(len(names), 1, sharex=True, squeeze=False)[:, 0])
    for ax, c in zip(axes, names):
        p5, p25, p50, p75, p95 = (b * 1e3 for b in bands[c])
        ax.fill_between(t, p5, p95, color=col[c], alpha=0.22, lw=0, label="p5–p95")
        ax.fill_between(t, p25, p75, color=col[c], alpha=0.45, lw=0, label="p25–p75")
        ax.plot(t, p50, color=col[c], lw=1.0, label="median")
        ax.axhline(0.0, color="0.5", lw=0.5)
        t_skip = spec.scenario.get("sim.t_skip")
        if 0 < t_skip < t[-1]:
            ax.axvline(t_skip, color="0.5", lw=0.6, ls=":")
        ax.set_ylabel("e [mm]")
        ax.set_title(c, fontsize=10)
        ax.legend(loc="upper right", fontsize=8, ncol=3)
        # the transient at t = 0 dwarfs the steady band: scale to what follows t_skip
        sel = t >= min(t_skip, t[-1])
        if sel.any():
            lo, hi = float(np.nanmin(p5[sel])), float(np.nanmax(p95[sel]))
            if np.isfinite(lo) and np.isfinite(hi) and hi > lo:
                pad = 0.15 * (hi - lo)
                ax.set_ylim(lo - pad, hi + pad)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"{spec.name}: tracking error e(t), percentile bands over {envelope.get('what', 'the runs')}",
                 fontsize=10)
    return _save(fig, path)


def plot_ecdf(df: Any, spec: Any, path: Path) -> Path:
    """Empirical CDFs of the headline metrics (servo: rmse_e and max_abs_e) per controller (successful runs)."""
    col = _colors(spec.controllers)
    fig = _figure(10.0, 4.0)
    axes = fig.subplots(1, 2)
    for ax, m in zip(axes, spec.model.headline_metrics(spec.scenario.resolved)):
        for c in spec.controllers:
            rows = df[df["controller"] == c]
            v = rows.loc[rows["status"] == 0, m].to_numpy(dtype=float)
            v = np.sort(v[np.isfinite(v) & (v > 0)])
            failed = int((rows["status"] != 0).sum())
            if len(v):
                y = np.arange(1, len(v) + 1) / len(rows)
                ax.step(v * 1e3, y, where="post", color=col[c],
                        label=f"{c} ({len(v)} ok" + (f", {failed} failed)" if failed else ")"))
        ax.set_xscale("log")
        ax.set_ylim(0, 1.02)
        ax.set_xlabel(f"{m} [mm]")
        ax.set_ylabel("fraction of runs")
        ax.grid(True, which="both", alpha=0.3)
        _legend_or_note(ax, loc="lower right", fontsize=8)
    fig.suptitle(f"{spec.name}: ECDF over {spec.n} samples (failed runs never reach 1)", fontsize=10)
    return _save(fig, path)


def _legend_or_note(ax: Any, **kw: Any) -> None:
    """A legend, or a note on an empty panel (no run with a finite metric), never a warning."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)
    else:
        ax.text(0.5, 0.5, "no successful run with a finite value", transform=ax.transAxes, ha="center",
                va="center", fontsize=9, color="0.4")


def _positive(values: Any) -> bool:
    v = np.asarray(values, dtype=float)
    return bool(np.any(np.isfinite(v) & (v > 0)))


def plot_scatter(df: Any, spec: Any, path: Path, metric: str = "rmse_e") -> Path:
    """The metric against each sampled parameter, per controller (failed runs left out)."""
    col = _colors(spec.controllers)
    d = len(spec.vary)
    ncol = min(3, d)
    nrow = -(-d // ncol)
    fig = _figure(4.0 * ncol, 3.3 * nrow)
    axes = np.atleast_1d(fig.subplots(nrow, ncol, squeeze=False).ravel())
    ok = df[df["status"] == 0]
    size = max(2.0, min(16.0, 4000.0 / max(1, spec.n)))
    for ax, dist in zip(axes, spec.vary):
        for c in spec.controllers:
            rows = ok[ok["controller"] == c]
            ax.scatter(rows[dist.key], rows[metric] * 1e3, s=size, color=col[c], alpha=0.6, lw=0, label=c)
        # a log axis needs a positive value to scale (a study whose runs all failed has none)
        if dist.dist in ("loguniform", "lognormal") and _positive(ok[dist.key]):
            ax.set_xscale("log")
        if _positive(ok[metric]):
            ax.set_yscale("log")
        else:
            _legend_or_note(ax)
        ax.set_xlabel(label(dist.key, family_of(spec.scenario.model)))
        ax.set_ylabel(f"{metric} [mm]")
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes[d:]:
        ax.set_visible(False)
    _legend_or_note(axes[0], loc="best", fontsize=8, markerscale=2)
    fig.suptitle(f"{spec.name}: {metric} against the sampled parameters", fontsize=10)
    return _save(fig, path)


# ----------------------------------------------------------------------------------------------
# circuit studies

# display scale and unit by a signal's or metric's quantity (the name before "_i")
_UNITS = {"p": (1e-6, "MPa"), "x": (1e3, "mm"), "z": (1e3, "mm"), "v": (1e3, "mm/s"), "q": (6e4, "L/min"),
          "theta": (1e3, "mrad"), "area": (1e6, "mm²")}


def _unit(name: str) -> tuple[float, str]:
    """Scale and unit of a signal (p1, x_1, q_pump) or metric (max_p1, final_x_2, max_abs_v_1)."""
    q = next((w for w in name.split("_") if w not in ("max", "min", "mean", "final", "abs") and not w.isdigit()),
             name)
    if q[0] == "p" and q[1:].isdigit():  # p1, p2, p3
        q = "p"
    return _UNITS.get(q, (1.0, ""))


def circuit_metrics(spec: Any) -> list[str]:
    """The two metrics the ECDF and scatter plots show (the model's headline metrics)."""
    return spec.model.headline_metrics(spec.scenario.resolved)


def plot_envelope_circuit(spec: Any, envelope: Mapping[str, Any], path: Path) -> Path:
    """Percentile bands (p5–p95, p25–p75, median) over time, one panel per envelope signal."""
    t = np.asarray(envelope["t"])
    sigs = [s for s, b in envelope["signals"].items() if b]
    fig = _figure(8.0, 1.0 + 2.2 * len(sigs))
    axes = np.atleast_1d(fig.subplots(len(sigs), 1, sharex=True, squeeze=False)[:, 0])
    color = _colors(spec.controllers)[spec.controllers[0]]
    for ax, s in zip(axes, sigs):
        scale, unit = _unit(s)
        p5, p25, p50, p75, p95 = (b * scale for b in envelope["signals"][s][spec.controllers[0]])
        ax.fill_between(t, p5, p95, color=color, alpha=0.22, lw=0, label="p5–p95")
        ax.fill_between(t, p25, p75, color=color, alpha=0.45, lw=0, label="p25–p75")
        ax.plot(t, p50, color=color, lw=1.0, label="median")
        ax.set_ylabel(f"{s} [{unit}]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8, ncol=3)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"{spec.name}: {', '.join(sigs)}, percentile bands over {envelope.get('what', 'the runs')}",
                 fontsize=10)
    return _save(fig, path)


def plot_ecdf_circuit(df: Any, spec: Any, path: Path) -> Path:
    """Empirical CDFs of the peak pump pressure and the peak travel (successful runs)."""
    metrics = circuit_metrics(spec)
    fig = _figure(10.0, 4.0)
    axes = fig.subplots(1, len(metrics))
    failed = int((df["status"] != 0).sum())
    for ax, m in zip(axes, metrics):
        scale, unit = _unit(m)
        v = df.loc[df["status"] == 0, m].to_numpy(dtype=float)
        v = np.sort(v[np.isfinite(v)])
        if len(v):
            y = np.arange(1, len(v) + 1) / len(df)
            ax.step(v * scale, y, where="post", label=f"{len(v)} ok" + (f", {failed} failed" if failed else ""))
        ax.set_ylim(0, 1.02)
        ax.set_xlabel(f"{m} [{unit}]")
        ax.set_ylabel("fraction of runs")
        ax.grid(True, alpha=0.3)
        _legend_or_note(ax, loc="lower right", fontsize=8)
    fig.suptitle(f"{spec.name}: ECDF over {spec.n} samples (failed runs never reach 1)", fontsize=10)
    return _save(fig, path)


def plot_scatter_circuit(df: Any, spec: Any, path: Path) -> Path:
    """Each of :func:`circuit_metrics` against each sampled parameter (a block of rows per metric)."""
    from matplotlib.ticker import NullFormatter
    metrics = circuit_metrics(spec)
    d = len(spec.vary)
    ncol = min(3, d)
    per = -(-d // ncol)  # rows per metric
    fig = _figure(3.8 * ncol, 3.0 * per * len(metrics))
    axes = fig.subplots(per * len(metrics), ncol, squeeze=False)
    ok = df[df["status"] == 0]
    size = max(2.0, min(16.0, 4000.0 / max(1, spec.n)))
    for r, m in enumerate(metrics):
        scale, unit = _unit(m)
        block = axes[r * per:(r + 1) * per].ravel()
        for ax, dist in zip(block, spec.vary):
            ax.scatter(ok[dist.key], ok[m] * scale, s=size, alpha=0.6, lw=0)
            if dist.dist in ("loguniform", "lognormal") and _positive(ok[dist.key]):
                ax.set_xscale("log")
                ax.xaxis.set_minor_formatter(NullFormatter())  # minor labels collide within a decade
            ax.set_xlabel(label(dist.key, family_of(spec.scenario.model)))
            ax.set_ylabel(f"{m} [{unit}]")
            ax.grid(True, alpha=0.3)
        for ax in block[d:]:
            ax.set_visible(False)
    fig.suptitle(f"{spec.name}: {', '.join(metrics)} against the sampled parameters", fontsize=10)
    return _save(fig, path)


# the figure sets a model picks by name (``Model.study_figures``): envelope, ECDF and scatter
# figures, and the envelope entry that holds their bands
FIGURE_SETS: dict[str, tuple[Any, Any, Any, str]] = {
    "controllers": (plot_envelope, plot_ecdf, plot_scatter, "bands"),
    "signals": (plot_envelope_circuit, plot_ecdf_circuit, plot_scatter_circuit, "signals"),
}


# sensitivity indices (ehpy.study.sensitivity)


def plot_sensitivity(table: Any, spec: Any, path: Path) -> Path:
    """Bars of S1 and ST (Morris: mu_star) per key with the confidence intervals, one panel per
    controller × metric."""
    des = spec.sensitivity
    panels = [(c, m) for c in spec.controllers for m in des.metrics]
    cols = min(len(panels), 2)
    rows = math.ceil(len(panels) / cols)
    keys = list(spec.keys)
    fig = _figure(5.2 * cols, 0.9 + 0.45 * len(keys) * rows + 0.6 * rows)
    axes = fig.subplots(rows, cols, squeeze=False)
    y = np.arange(len(keys))
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax, (c, m) in zip(axes.flat, panels):
        sub = table[(table["controller"] == c) & (table["metric"] == m)].set_index("key").reindex(keys)
        if int(sub["failed"].iloc[0]):
            ax.text(0.5, 0.5, f"not computed:\n{int(sub['failed'].iloc[0])} failed runs", ha="center",
                    va="center", transform=ax.transAxes)
        elif des.method == "sobol":
            h = 0.38
            ax.barh(y - h / 2, sub["S1"], h, xerr=sub["S1_conf"], capsize=3, label="S1 (first order)")
            ax.barh(y + h / 2, sub["ST"], h, xerr=sub["ST_conf"], capsize=3, label="ST (total)")
            ax.axvline(0, color="k", lw=0.6)
            ax.set_xlabel("Sobol index (share of variance)")
            ax.legend(loc="lower right", fontsize=8)
        else:
            ax.barh(y, sub["mu_star"], 0.6, xerr=sub["mu_star_conf"], capsize=3, label="mu*")
            ax.plot(sub["sigma"], y, "k|", ms=12, label="sigma")
            ax.set_xlabel(f"Morris mu* of {m} (per unit-cube step)")
            ax.legend(loc="lower right", fontsize=8)
        ax.set_yticks(y)
        ax.set_yticklabels(keys, fontsize=8)
        ax.invert_yaxis()
        ax.set_title(f"{m}" + (f" — {c}" if len(spec.controllers) > 1 or spec.circuit is False else ""),
                     fontsize=10)
        ax.grid(axis="x", alpha=0.3)
    return _save(fig, path)


# tuning (ehpy.study.tuning)


def plot_tune(ts: Any, data: Mapping[str, Any], outdir: Path) -> list[Path]:
    """The figures of ``ehpy tune``: convergence.png, and ecdf.png once validated."""
    out = [plot_tune_convergence(ts, data, outdir / "convergence.png")]
    if data.get("validation") and (outdir / "validation.npz").is_file():
        out.append(plot_tune_ecdf(ts, data, outdir / "ecdf.png", outdir / "validation.npz"))
    return out


def plot_tune_convergence(ts: Any, data: Mapping[str, Any], path: Path) -> Path:
    """Best feasible objective so far and each generation's candidates against evaluations, with
    the scenario's own gains' training value."""
    fig = _figure(6.4, 3.8)
    ax = fig.subplots()
    ev, best, pts_x, pts_y = [], [], [], []
    for h in data["history"]:
        ev.append(h["evaluations"])
        best.append(np.nan if h["best"] is None else h["best"])
        for o in h["objective"]:
            if o is not None:
                pts_x.append(h["evaluations"])
                pts_y.append(o)
    ax.plot(pts_x, pts_y, ".", color="0.7", ms=3, label="candidates (training)")
    ax.step(ev, best, where="post", color="C0", lw=2, label="best feasible so far")
    b = data.get("baseline_objective")
    if b is not None and np.isfinite(b):
        ax.axhline(b, color="C3", ls="--", label="scenario's own gains")
    ax.set_yscale("log")
    ax.set_xlabel("candidate evaluations")
    ax.set_ylabel(f"{ts.stat} of {ts.metric} over {data['samples']} samples")
    ax.set_title("CMA-ES convergence", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_tune_ecdf(ts: Any, data: Mapping[str, Any], path: Path, npz: Path) -> Path:
    """ECDF of the objective's metric on the fresh validation samples: tuned against the
    scenario's own gains (failed runs off the curve, counted in the legend)."""
    with np.load(npz) as z:
        ys = {"tuned": z["tuned"], "scenario's own gains": z["baseline"]}
    fig = _figure(6.4, 3.8)
    ax = fig.subplots()
    for (name, y), col in zip(ys.items(), ("C0", "C3")):
        ok = np.sort(y[np.isfinite(y)])
        lab = f"{name} ({len(y) - len(ok)} failed)" if len(ok) < len(y) else name
        if len(ok):
            ax.step(ok, np.arange(1, len(ok) + 1) / len(y), where="post", color=col, label=lab)
    ax.set_xscale("log")
    ax.set_xlabel(f"{ts.metric} on {len(next(iter(ys.values())))} fresh samples")
    ax.set_ylabel("fraction of samples")
    ax.set_title("before / after tuning", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="lower right")
    return _save(fig, path)
