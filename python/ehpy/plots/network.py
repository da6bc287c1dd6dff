"""Figures of networks: the network's picture (nodes, components, ports) and a run's signals.

Both draw on a pyplot-free Figure with the Agg canvas and write the file atomically.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..components import COMPONENTS, HYDRAULIC, mech_nodes, node_kinds
from .base import save

__all__ = ["draw_network", "layout", "plot_network_run"]

MPA = 1e-6
KIND_STYLE = {  # node kind -> (face colour, edge colour, marker)
    "volume": ("#4c78a8", "#1f3b57", "o"),
    "algebraic": ("white", "#4c78a8", "o"),
    "fixed": ("#9d755d", "#4a3528", "s"),
    "translation": ("#54a24b", "#25481f", "D"),
    "rotation": ("#54a24b", "#25481f", "h"),
}


def _figure(**kw: Any) -> Figure:
    fig = Figure(**kw)
    FigureCanvasAgg(fig)
    return fig


def layout(names: list[str], edges: list[tuple[int, int]], iterations: int = 400) -> np.ndarray:
    """Positions (n, 2) in [0, 1]² of a small graph: a deterministic force-directed layout
    (Fruchterman–Reingold, started on a circle), so the same network gives the same picture."""
    n = len(names)
    if n == 1:
        return np.array([[0.5, 0.5]])
    ang = 2 * np.pi * np.arange(n) / n
    pos = 0.5 + 0.4 * np.column_stack([np.cos(ang), np.sin(ang)])
    k = 1.0 / np.sqrt(n)
    e = np.array(edges, dtype=int).reshape(-1, 2)
    temp = 0.1
    for _ in range(iterations):
        d = pos[:, None, :] - pos[None, :, :]
        dist = np.maximum(np.linalg.norm(d, axis=2), 1e-3)
        disp = (d / dist[..., None] * (k * k / dist)[..., None]).sum(axis=1)
        if len(e):
            de = pos[e[:, 0]] - pos[e[:, 1]]
            le = np.maximum(np.linalg.norm(de, axis=1), 1e-3)
            f = de / le[:, None] * (le * le / k)[:, None]
            np.add.at(disp, e[:, 0], -f)
            np.add.at(disp, e[:, 1], f)
        ln = np.maximum(np.linalg.norm(disp, axis=1), 1e-9)
        pos += disp / ln[:, None] * np.minimum(ln, temp)[:, None]
        temp = max(temp * 0.99, 0.002)
    pos -= pos.min(axis=0)
    span = np.maximum(pos.max(axis=0), 1e-9)
    return 0.05 + 0.9 * pos / span


def draw_network(resolved: Mapping[str, Any], path: str | os.PathLike[str], title: str | None = None) -> None:
    """The picture of a resolved network: hydraulic nodes (filled: a volume, hollow: algebraic,
    square: a fixed pressure), mechanical nodes (diamonds), components (boxes with their type),
    and one line per port, labelled with the port's name at the component's end."""
    kinds = dict(node_kinds(resolved))
    kinds.update(mech_nodes(resolved))
    comps = list(resolved["network"])
    names = list(kinds) + comps
    index = {n: i for i, n in enumerate(list(kinds))}
    index.update({f"#{c}": len(kinds) + j for j, c in enumerate(comps)})
    edges, labels = [], []
    for c, d in resolved["network"].items():
        for p, node in d["ports"].items():
            edges.append((index[f"#{c}"], index[node]))
            labels.append((p, COMPONENTS[d["type"]].ports[p].kind != HYDRAULIC))
    pos = layout(names, edges)
    n = len(names)
    size = float(np.clip(2.2 * np.sqrt(n), 5.0, 14.0))
    fig = _figure(figsize=(size, size * 0.8))
    ax = fig.add_subplot(1, 1, 1)
    for (a, b), (port, mech) in zip(edges, labels):
        (x0, y0), (x1, y1) = pos[a], pos[b]
        ax.plot([x0, x1], [y0, y1], color="#25481f" if mech else "#1f3b57", lw=1.4, ls="--" if mech else "-",
                zorder=1)
        ax.text(x0 + 0.5 * (x1 - x0), y0 + 0.5 * (y1 - y0), port, fontsize=8, color="0.25", ha="center",
                va="center", zorder=4, bbox={"boxstyle": "round,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.8})
    for name, i in ((nm, index[nm]) for nm in kinds):
        face, edge, marker = KIND_STYLE[kinds[name]]
        ax.scatter([pos[i, 0]], [pos[i, 1]], s=260, c=face, edgecolors=edge, marker=marker, linewidths=1.6, zorder=3)
        ax.annotate(name, pos[i], xytext=(0, -17), textcoords="offset points", ha="center", va="top", fontsize=9,
                    zorder=5)
    for c in comps:
        i = index[f"#{c}"]
        ax.text(pos[i, 0], pos[i, 1], f"{c}\n{resolved['network'][c]['type']}", ha="center", va="center",
                fontsize=8.5, zorder=6, bbox={"boxstyle": "round,pad=0.35", "fc": "#f2f2f2", "ec": "0.3"})
    handles = [ax.scatter([], [], s=80, c=f, edgecolors=e, marker=m, label=k)
               for k, (f, e, m) in KIND_STYLE.items() if k in kinds.values()]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, title="nodes",
              frameon=False)
    ax.set_xlim(-0.08, 1.08)
    ax.set_ylim(-0.1, 1.08)
    ax.set_axis_off()
    ax.set_title(title or "network")
    save(fig, path)


def plot_network_run(r: Any, path: str | os.PathLike[str], title: str | None = None) -> None:
    """A network run: node pressures, mechanical positions, shaft speeds and flows over time (one panel each
    where the run has such signals)."""
    groups = [("pressure [MPa]", [s for s in r.signals if s.startswith("p_")], MPA),
              ("position [mm]", [s for s in r.signals if s.startswith("x_")], 1e3),
              ("speed [rad/s]", [s for s in r.signals if s.startswith("omega_")], 1.0),
              ("flow [l/min]", [s for s in r.signals if s.startswith("q_")], 6e4)]
    groups = [g for g in groups if g[1]]
    fig = _figure(figsize=(8, 2.6 * len(groups) + 0.6))
    axes = fig.subplots(len(groups), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (ylabel, names, scale) in zip(axes, groups):
        for s in names:
            ax.plot(r.t, np.asarray(r[s]) * scale, lw=1.2, label=s)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=min(4, len(names)), loc="best")
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title(title or "network run" + (f" (status {r.status}: {r.status_text})" if r.status else ""))
    save(fig, path)
