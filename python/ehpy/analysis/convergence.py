"""The accuracy check of a step (docs/numerics.md): a scenario at dt, dt/2 and dt/4, each metric's
change and its observed order p = log2(|m(dt) - m(dt/2)| / |m(dt/2) - m(dt/4)|).

A servo runs the three steps as one batch (``sim.dt`` and ``sim.save_every`` overridden, so the
saved samples fall at the same times); a circuit, whose batch cannot change the grid, as three
runs. The averaged metrics (rms, mean, integrals) are sums over the steps, a rectangle rule: their
change with dt has a first-order part whatever the method, so their observed order is about 1;
the maxima follow the integrator (about 4 for RK4, 2 for ``implicit``, 1 for Euler) where the
largest value is reached smoothly.
"""

from __future__ import annotations

import argparse
import math
import os
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..scenario import Scenario
from ..status import OK

__all__ = ["Convergence", "convergence"]

LEVELS = (1, 2, 4)  # dt, dt/2, dt/4
SKIP = ("status", "t_stop")  # the outcome of a run, not a number that converges
# a change below this share of the value is round-off: no order can be read from it
ROUND_OFF = 1e-13


@dataclass
class Convergence:
    """The scenario at dt, dt/2 and dt/4: ``dts``, the runs' ``status`` and ``dt_over_limit``
    (their own step-size verdict), and per metric its three ``values``, ``change`` (the relative
    change from dt to dt/2 and from dt/2 to dt/4) and observed ``order`` (NaN where none can be
    read: a change at round-off, a failed run)."""

    source: str
    method: str
    dts: np.ndarray
    status: np.ndarray
    dt_over_limit: np.ndarray
    values: dict[str, np.ndarray]
    change: dict[str, tuple[float, float]]
    order: dict[str, float]
    notes: dict[str, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Every run finished with status 0."""
        return bool(np.all(self.status == OK))

    def worst(self) -> tuple[str, float] | None:
        """The metric that moves most from dt to dt/2, with that relative change."""
        moves = {k: abs(c[0]) for k, c in self.change.items() if math.isfinite(c[0])}
        if not moves:
            return None
        k = max(moves, key=lambda m: moves[m])
        return k, moves[k]

    def lines(self) -> list[str]:
        """The report ``ehpy convergence`` prints."""
        from ..units import quantity
        out = [(f"{self.source}: sim.method = {self.method}, sim.dt = {self.dts[0]:g} s, checked against "
               f"dt/2 and dt/4 (one batch)")]
        for dt, st, over in zip(self.dts, self.status, self.dt_over_limit):
            flag = "  beyond its step-size limit (dt_over_limit = 1)" if over == 1 else ""
            out.append(f"  dt = {dt:<10.4g} status {int(st)}{flag}")
        out.append(f"  {'metric':20s} {'unit':>6s} {'m(dt)':>13s} {'m(dt/4)':>13s} {'dt->dt/2':>10s} "
                   f"{'dt/2->dt/4':>10s} {'order p':>8s}")
        for k, v in self.values.items():
            q = quantity(k)
            unit = q[0] if q and q[0] != "-" else ""
            c1, c2 = self.change[k]
            p = self.order[k]
            note = f"  ({self.notes[k]})" if k in self.notes else ""
            out.append(f"  {k:20s} {unit:>6s} {_num(v[0]):>13s} {_num(v[-1]):>13s} {_pct(c1):>10s} {_pct(c2):>10s} "
                       f"{'—' if not math.isfinite(p) else f'{p:.2f}':>8s}{note}")
        w = self.worst()
        if not self.ok:
            out.append("a run failed (status not 0): its metrics are empty, and the check says nothing of them")
        if w is not None:
            out.append(f"halving dt moves the metrics by up to {100 * w[1]:.3g} % ({w[0]}); the averaged metrics are "
                       "sums over the steps, so their order is about 1 for every method (docs/numerics.md)")
        return out


def _num(x: float) -> str:
    return "—" if not math.isfinite(x) else f"{x:.6g}"


def _pct(x: float) -> str:
    return "—" if not math.isfinite(x) else f"{100 * x:.3g} %"


def convergence(scenario: Scenario | str | os.PathLike[str], *, threads: int | None = None) -> Convergence:
    """Check a scenario's step: the metrics at dt, dt/2 and dt/4 and their observed order.

    A servo scenario runs the three steps as one batch (``sim.dt`` and ``sim.save_every`` set
    per run, the saved samples at the same times); a circuit as three runs. No run is refused for
    its step size; each carries its own verdict (``dt_over_limit``).

    Parameters
    ----------
    scenario : Scenario, str or path
        A scenario, a scenario file or the name of a built-in scenario, at the dt to check.
    threads : int, optional
        Threads for the batch (default: all cores).

    Returns
    -------
    Convergence
        ``dts``, ``status``, ``dt_over_limit`` and per metric ``values`` (three), ``change`` (the
        relative changes dt → dt/2 and dt/2 → dt/4) and ``order`` (the observed order p; NaN
        where the change is at round-off or a run failed); ``lines()`` is the printed report.

    Raises
    ------
    ScenarioError
        For an invalid scenario, or a dt whose halves the scenario refuses.

    See Also
    --------
    simulate : One run.

    Examples
    --------
    >>> sc = ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.2, "sim.t_skip": 0.1})
    >>> c = ehpy.convergence(sc)
    >>> c.dts.tolist(), c.status.tolist()
    ([1e-05, 5e-06, 2.5e-06], [0, 0, 0])
    >>> abs(c.change["rmse_e"][0]) < 0.05
    True
    """
    from ..simulate import _as_scenario, simulate, simulate_batch
    sc = _as_scenario(scenario)
    dt, every = float(sc.get("sim.dt")), int(sc.get("sim.save_every"))
    dts = np.array([dt / k for k in LEVELS])
    saves = np.array([float(every * k) for k in LEVELS])
    # the halved steps must be steps the scenario takes (a grid, a control period): checked here
    finer = [sc.replace(**{"sim.dt": d, "sim.save_every": int(s)}) for d, s in zip(dts, saves)]
    names = [m for m in sc.model_impl.metric_names(sc.resolved) if m not in SKIP]
    if "sim.dt" in sc.model_impl.batch_keys(sc.resolved):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # each run's own verdict is in dt_over_limit
            b = simulate_batch(sc, {"sim.dt": dts, "sim.save_every": saves}, threads=threads)
        status, over = np.asarray(b.status), np.asarray(b["dt_over_limit"])
        values = {m: np.asarray(b[m], dtype=float) for m in names}
    else:
        from .. import guidance
        runs, over_l = [], []
        for one in finer:
            g = guidance.check(one)
            over_l.append(1.0 if g.unstable else 0.0)
            runs.append(_quiet(lambda x: simulate(x, force=True), one))  # refused alone: marked instead
        status, over = np.array([r.status for r in runs]), np.array(over_l)
        values = {m: np.array([r.metrics[m] for r in runs], dtype=float) for m in names}
    change: dict[str, tuple[float, float]] = {}
    order: dict[str, float] = {}
    notes: dict[str, str] = {}
    kept: dict[str, np.ndarray] = {}
    for m, v in values.items():
        if np.all(np.isnan(v)) and np.all(status == OK):
            continue  # a metric this scenario does not have (no observer, say)
        kept[m] = v
        d1, d2 = v[0] - v[1], v[1] - v[2]
        ref = max(abs(v[2]), 1e-300)
        change[m] = (float(d1 / ref), float(d2 / ref))
        p = math.nan
        if np.all(np.isfinite(v)):
            if max(abs(d1), abs(d2)) <= ROUND_OFF * ref:
                notes[m] = "unchanged to round-off"
            elif d2 == 0 or abs(d2) <= ROUND_OFF * ref:
                notes[m] = "converged at dt/2"
            else:
                p = math.log2(abs(d1) / abs(d2))
                if d1 * d2 < 0:
                    notes[m] = "not monotone: not yet in the asymptotic range"
        order[m] = p
    return Convergence(sc.source, str(sc.get("sim.method")), dts, status, over, kept, change, order, notes)


def _quiet(fn: Any, *args: Any) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn(*args)


def cmd_convergence(args: argparse.Namespace) -> int:
    import sys

    from ..scenario import load_scenario_arg
    sc = load_scenario_arg(args.scenario, args.set)
    c = convergence(sc, threads=args.threads)
    for line in c.lines():
        print(line)
    if not c.ok:
        i = int(np.flatnonzero(c.status != OK)[0])
        print(f"ehpy: status {int(c.status[i])} ({sc.model_impl.statuses.text(int(c.status[i]))})", file=sys.stderr)
        return 3  # a valid input whose outcome is not ok
    return 0


def add_parsers(sub: Any) -> None:
    """Registers ``ehpy convergence``."""
    s = sub.add_parser("convergence", help="the accuracy check of a step: the scenario at dt, dt/2 and dt/4, each "
                       "metric's change and observed order (docs/numerics.md)")
    s.add_argument("scenario", help="a scenario file or a built-in name")
    s.add_argument("--threads", type=int, help="threads for the batch (default: all cores)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="change a key, e.g. --set sim.dt=2e-5")
    s.set_defaults(func=cmd_convergence)
