"""Step-size guidance (docs/numerics.md): the fastest modes of a scenario and what they mean for its
method and dt, before a run.

The estimates come from the Rust core (``ehcore::solve::guidance`` for servo and pump-fed scenarios:
the eigenvalues of the loop the integrator advances, linearised at the mean load; ``ehcore::
circuit::worst_case_modes`` for circuits: every valve open at zero flow, chambers empty). For
each method the limit dt is ``0.8 · r / |λ|`` of the mode that sets it, r the method's stability
radius along λ (Euler 2ζ, RK4 2.79 on the real axis and 2.83 on the imaginary one, implicit
none); modes that the run advances by explicit Euler at the control period (observers and a
sampled control law) are checked against Euler at that period whatever the method.

Verdicts: ``ok``; ``inaccurate`` (stable, but a lightly damped oscillation gets fewer than
~13 steps per period, or a mode is unstable in continuous time): :func:`enforce` warns with a
:class:`StepSizeWarning`; ``unstable``: :func:`enforce` refuses the run with a
:class:`ehpy.ScenarioError` (exit code 2 on the command line) naming the key, the limit, the mode
that sets it and the ways out (``method = "implicit"``, a smaller dt, or ``sim.force = true`` /
``ehpy simulate --force`` to run anyway).

:func:`ehpy.simulate` calls :func:`enforce` for every single run. :func:`ehpy.simulate_batch`
does not refuse: a robustness study may cross the limit in some of its runs on purpose, and each
run reports its own status (a divergence is status 1 with ``t_stop``). Each run carries its own
verdict instead (``dt_over_limit``: 1 where it alone would be refused; ``dt_limit``), computed in
the core for all runs at once, and the batch warns once when any run is over its limit.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field
from typing import Any

from .errors import ScenarioError
from .scenario import Scenario

__all__ = ["Guidance", "Mode", "StepSizeWarning", "check", "enforce", "guidance_lines"]

METHODS = ("euler", "rk4", "implicit")


def _e(x: float) -> str:
    """1.4e-4 rather than 1.4e-04 (as the core writes them)."""
    m, _, ex = f"{x:.1e}".partition("e")
    return f"{m}e{int(ex)}"


class StepSizeWarning(UserWarning):
    """The step is stable but inaccurate for a mode of the scenario (or the base scenario of a
    batch is unstable)."""


@dataclass(frozen=True)
class Mode:
    name: str
    magnitude: float  # |λ| [1/s]
    kind: str  # "real" | "oscillatory" | "homogeneous"
    damping: float  # ζ = −Re λ / |λ|
    period: float | None = None  # sampling period when advanced by Euler at the control period

    def describe(self) -> str:
        if self.kind == "oscillatory":
            # a mode's ω is a rate of the model (rad/s, as plant.valve_wn); its Hz beside it
            return (f"{self.name} (ω ≈ {self.magnitude:.0f} rad/s = {self.magnitude / 6.283185307179586:.4g} Hz, "
                    f"ζ = {self.damping:.2f})")
        return f"{self.name} (|λ| ≈ {self.magnitude:.0f} 1/s)"


@dataclass
class Guidance:
    """What the core estimates for one scenario at its method and dt."""

    source: str
    method: str
    dt: float
    control_period: float
    verdict: str  # "ok" | "inaccurate" | "unstable"
    message: str
    warnings: list[str]
    modes: list[Mode]
    # method -> (limit dt [s], inf for none; index into modes of the mode that sets it)
    limits: dict[str, tuple[float, int | None]] = field(default_factory=dict)
    # a sampled law: (spectral radius of the sampled-data loop's one-period map, the largest
    # period up to control_period below which it is stable all the way down, or None)
    sampled_loop: tuple[float, float | None] | None = None

    @property
    def unstable(self) -> bool:
        return self.verdict == "unstable"

    def limit(self, method: str | None = None) -> float:
        return self.limits[method or self.method][0]

    def limit_mode(self, method: str | None = None) -> Mode | None:
        i = self.limits[method or self.method][1]
        return None if i is None else self.modes[i]

    def refusal(self) -> ScenarioError:
        """The one-line error for an unstable verdict: key, value, limit, mode and the ways out."""
        lim, mode = self.limit(), self.limit_mode()
        force = "or sim.force = true (ehpy simulate --force) to run anyway"
        if self.dt > lim and mode is not None:
            if lim > 0:
                return ScenarioError(self.source, "sim.dt", self.dt,
                                     f"exceeds the {self.method} stability limit {_e(lim)} s set by the "
                                     f"{mode.describe()}; use method = \"implicit\", dt <= {_e(lim)}, {force}")
            return ScenarioError(self.source, "sim.method", self.method,
                                 f"unstable at any dt for the undamped {mode.describe()}; use method = "
                                 f"\"rk4\" or \"implicit\", {force}")
        for w in self.warnings:
            # the sampled-data loop: "control_period = T: the sampled loop (...) diverges ...; use ..."
            if w.startswith("control_period") and ": the sampled loop" in w:
                rest = w.split(": ", 1)[1]
                return ScenarioError(self.source, "sim.control_period", self.control_period, f"{rest}, {force}")
            # the sampled observers / law: "control_period = T exceeds the Euler limit ...; use ..."
            if w.startswith("control_period") and " exceeds " in w:
                rest = w.split(" exceeds ", 1)[1]
                return ScenarioError(self.source, "sim.control_period", self.control_period,
                                     f"exceeds {rest} (the sampled blocks run by explicit Euler at the period), "
                                     f"{force}")
        return ScenarioError(self.source, "sim.dt", self.dt, f"{self.message}; {force}")

    def lines(self) -> list[str]:
        """A short report: verdict, limits per method, the modes (fastest first)."""
        head = f"step-size guidance for sim.method = {self.method}, sim.dt = {self.dt:g}"
        if self.control_period > 0:
            head += f", sim.control_period = {self.control_period:g}"
        estimated = self.modes or self.sampled_loop is not None or any(math.isfinite(v[0]) for v in self.limits.values())
        if not estimated:
            # nothing was estimated (a network): no verdict to give, and no limits to list
            tail = f"  {self.message}; ehpy convergence SCENARIO checks the step"
            return [f"{head}: NOT ESTIMATED", *(f"  {w}" for w in self.warnings), tail]
        out = [f"{head}: {self.verdict.upper()}"]
        out += [f"  {w}" for w in self.warnings] or [f"  {self.message}"]
        lims = []
        for m in METHODS:
            lim, _ = self.limits[m]
            lims.append(f"{m} {_e(lim)} s" if math.isfinite(lim) else f"{m} none")
        out.append("  limit dt per method: " + ", ".join(lims))
        if self.sampled_loop is not None:
            rho, safe = self.sampled_loop
            upto = (f"stable for every period up to {_e(safe)} s" if safe is not None
                    else "no shorter period scanned is stable")
            out.append(f"  sampled loop (plant held over control_period = {self.control_period:g} s, law and "
                       f"observers once a period): spectral radius {rho:.4f}; {upto}")
        out.append("  modes (fastest first):")
        for md in self.modes:
            note = ""
            if md.period is not None:
                note = f"  [sampled: Euler at {md.period:g} s]"
            elif md.kind == "homogeneous":
                note = "  [homogeneous: limits accuracy, not the step]"
            out.append(f"    {md.describe()}{note}")
        return out


def _as_scenario(scenario: Any) -> Scenario:
    if isinstance(scenario, Scenario):
        return scenario
    return Scenario.from_arg(os.fspath(scenario))


def check(scenario: Any) -> Guidance:
    """The guidance for a scenario (a :class:`ehpy.Scenario`, a file path or a built-in name)."""
    sc = _as_scenario(scenario)
    cached = sc.__dict__.get("_guidance")
    if cached is not None:
        return cached
    sim = sc.resolved["sim"]
    g = sc.model_impl.guidance(sc)
    modes = [Mode(str(n), float(mag), str(kind), float(z), None if p is None else float(p))
             for n, mag, kind, z, p in g["modes"]]
    limits = {str(k): (float(v[0]), None if v[1] is None else int(v[1])) for k, v in g["limits"].items()}
    sl = g.get("sampled_loop")
    sampled = None if sl is None else (float(sl[0]), None if sl[1] is None else float(sl[1]))
    out = Guidance(sc.source, str(g["method"]), float(g["dt"]), float(sim.get("control_period", 0.0)),
                   str(g["verdict"]), str(g["message"]), [str(w) for w in g["warnings"]], modes, limits, sampled)
    sc.__dict__["_guidance"] = out
    return out


def guidance_lines(scenario: Any) -> list[str]:
    """The guidance as report lines (``ehpy stability`` prints them)."""
    return check(scenario).lines()


def enforce(scenario: Any, force: bool | None = None, *, stacklevel: int = 2) -> Guidance:
    """Refuses an unstable scenario (raises :class:`ehpy.ScenarioError`) unless ``force`` (default:
    the scenario's ``sim.force``); warns (:class:`StepSizeWarning`) on the other problems."""
    sc = _as_scenario(scenario)
    g = check(sc)
    if force is None:
        force = bool(sc.resolved["sim"].get("force", False))
    if g.unstable and not force:
        raise g.refusal()
    if g.warnings:
        what = "run anyway (sim.force): " if g.unstable else ""
        warnings.warn(f"{g.source}: {what}{'; '.join(g.warnings)}", StepSizeWarning, stacklevel=stacklevel + 1)
    return g
