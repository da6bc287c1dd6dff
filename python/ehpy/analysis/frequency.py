"""The nonlinear closed loop's measured frequency response, beside the linearised one.

One run per (frequency, amplitude) of a sine reference, all in one batch; the gain and phase of
y against yd come from a least-squares fit of a sine (and an offset) to the whole periods after
the transient. See ``docs/linear.md``.
"""

from __future__ import annotations

import csv
import math
import os
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ScenarioError
from ..scenario import Scenario

#: Default frequencies [Hz]: 40 from 1 Hz to 300 Hz (below half the sampling rate of a law).
DEFAULT_RANGE = (1.0, 300.0)
DEFAULT_N = 40
#: Frequencies the linear model is drawn at (log-spaced over the measured range).
DENSE_N = 400


_FAILED = "the run failed (its status is not 0), so it has no measured response"
# why a value of frequency_response.json can be null (strict JSON has no NaN or Infinity)
FREQUENCY_NULLS = {"rows[].gain_db": _FAILED + " (or its measured gain is 0)",
                   "rows[].phase_deg": _FAILED, "rows[].distortion": _FAILED,
                   "rows[].linear_gain_db": "the linear model's gain is 0 or not finite at this frequency",
                   "rows[].linear_phase_deg": "the linear model's phase is not finite at this frequency"}


@dataclass
class FrequencyResponse:
    """Measured (``gain``, ``phase``: shape (amplitudes, frequencies)) and linear (``gain_linear``,
    ``phase_linear``: (frequencies,)) response of y to yd; gains as ratios, phases in degrees.
    ``distortion`` is the rms of what the sine fit leaves, over the fitted amplitude; ``status``
    the runs' status (a failed run has NaN gain). ``freqs_dense``, ``gain_dense``,
    ``phase_dense``: the linear model on :data:`DENSE_N` log-spaced frequencies over the
    measured range, for the figure."""

    freqs: np.ndarray
    amplitudes: np.ndarray
    gain: np.ndarray
    phase: np.ndarray
    distortion: np.ndarray
    status: np.ndarray
    gain_linear: np.ndarray
    phase_linear: np.ndarray
    t_settle: float
    t_end: float
    at: float
    notes: list[str] = field(default_factory=list)
    freqs_dense: np.ndarray = field(default_factory=lambda: np.zeros(0))
    gain_dense: np.ndarray = field(default_factory=lambda: np.zeros(0))
    phase_dense: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def rows(self) -> list[dict[str, float]]:
        out = []
        for i, a in enumerate(self.amplitudes):
            for j, f in enumerate(self.freqs):
                out.append({
                    "frequency": float(f), "amplitude": float(a),
                    "gain_db": float(20 * np.log10(self.gain[i, j])) if self.gain[i, j] > 0 else float("nan"),
                    "phase_deg": float(self.phase[i, j]),
                    "linear_gain_db": float(20 * np.log10(self.gain_linear[j])),
                    "linear_phase_deg": float(self.phase_linear[j]),
                    "distortion": float(self.distortion[i, j]), "status": int(self.status[i, j]),
                })
        return out

    def save(self, out_dir: str | os.PathLike[str]) -> list[Path]:
        """Writes ``frequency_response.csv`` (one row per run) and ``frequency_response.json``."""
        from ..result import atomic_write, strict_json
        d = Path(out_dir)
        d.mkdir(parents=True, exist_ok=True)
        rows = self.rows()

        def write_csv(tmp: str) -> None:
            with open(tmp, "w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=list(rows[0]))
                w.writeheader()
                w.writerows(rows)

        meta = {"t_settle": self.t_settle, "t_end": self.t_end, "linearised_at": self.at, "notes": self.notes,
                "rows": rows}
        p1, p2 = d / "frequency_response.csv", d / "frequency_response.json"
        atomic_write(p1, write_csv, ".csv")
        text = strict_json(meta, FREQUENCY_NULLS)
        atomic_write(p2, lambda tmp: Path(tmp).write_text(text), ".json")
        return [p1, p2]

    def figure(self, title: str = "") -> Any:
        """The Bode figure (a matplotlib Figure): the linear model as a dense line, each
        amplitude's measured points as markers, runs with a status not 0 marked in red."""
        from ..plots.bode import frequency_response_figure
        return frequency_response_figure(self, title)

    def plot(self, path: str | os.PathLike[str], title: str = "") -> None:
        """Writes :meth:`figure` as a .png."""
        from ..plots.bode import save_png
        save_png(self.figure(title), path)


def _fit_sine(t: np.ndarray, y: np.ndarray, w: float) -> tuple[complex, float]:
    """Phasor Y of y ≈ Re(Y·e^{jωt}) + c by least squares, and the rms of the remainder."""
    m = np.column_stack([np.cos(w * t), -np.sin(w * t), np.ones_like(t)])
    coef, *_ = np.linalg.lstsq(m, y, rcond=None)
    rest = y - m @ coef
    return complex(coef[0], coef[1]), float(np.sqrt(np.mean(rest ** 2)))


def _positive(name: str, values: Sequence[float]) -> np.ndarray:
    a = np.asarray(values, dtype=float).ravel()
    if a.size == 0 or not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ScenarioError(f"--{name}", name, list(values), "must be one or more positive numbers")
    return a


def frequency_response(sc: Scenario | str | os.PathLike[str], freqs: Sequence[float] | None = None,
                       amplitudes: Sequence[float] | None = None, *, periods: int = 3,
                       t_settle: float | None = None, threads: int | None = None,
                       controller: Any = None) -> FrequencyResponse:
    """Measure the nonlinear closed loop's response of y to a sine reference.

    One run per frequency and amplitude, all in one batch, beside the linearised loop's response.

    The reference becomes ``sine`` (offset kept, phase 0) and the time-varying parts of the
    disturbances are switched off (their offsets stay: they set the operating point). Each run
    lasts ``t_settle`` plus ``periods`` periods of the lowest frequency; gain and phase come from
    a least-squares sine fit over the whole periods after ``t_settle``.

    Parameters
    ----------
    sc : Scenario, str or path
        A servo scenario with a law (not ``controller.kind = "none"``).
    freqs : sequence of float, optional
        Frequencies [Hz]; default 40 log-spaced from 1 Hz to 300 Hz (for a sampled law, at
        most 0.4 / control_period).
    amplitudes : sequence of float, optional
        Reference amplitudes [m]; default the scenario's reference amplitude / 100 (1e-4 m for
        the paper), small enough for the linear model.
    periods : int
        Periods of the lowest frequency fitted (at least 2).
    t_settle : float, optional
        Transient discarded [s]; default 8 time constants of the slowest closed-loop pole
        (between 0.02 s and 1 s).
    threads : int, optional
        Threads for the batch (default: all cores).
    controller : callable, optional
        A law written in Python (docs/laws.md) in place of the scenario's: the batch runs it
        (it reads (N,) arrays) and the linear model is :func:`ehpy.linearize`'s with it.

    Returns
    -------
    FrequencyResponse
        The measured gain and phase per frequency and amplitude, with the linearised loop's
        at the same frequencies.

    Examples
    --------
    >>> import ehpy
    >>> sc = ehpy.Scenario.builtin("paper").replace(**{"controller.kind": "pid"})
    >>> fr = ehpy.frequency_response(sc, freqs=[2.0, 20.0], amplitudes=[1e-4])
    >>> fr.gain.shape
    (1, 2)
    """
    from ..simulate import simulate_batch
    from .linear import (
        LinearizationWarning,
        _as_scenario,
        _check_servo,
        linearize,
        require_control,
        tracking_response,
    )
    require_control()
    sc = _as_scenario(sc)
    _check_servo(sc)
    if sc.resolved["controller"]["kind"] == "none" and controller is None:
        raise ScenarioError(sc.source, "controller.kind", "none", "a frequency response needs a law to close the loop")
    if not (isinstance(periods, int) and periods >= 2):
        raise ScenarioError("--periods", "periods", periods, "must be an integer >= 2")
    if t_settle is not None and (isinstance(t_settle, bool) or not isinstance(t_settle, (int, float))
                                 or not math.isfinite(t_settle) or t_settle < 0):
        raise ScenarioError(sc.source, "t_settle", t_settle, "must be a finite number >= 0 [s] (the transient "
                            "discarded), or None for the loop's own settling time")
    period = sc.resolved["sim"]["control_period"]
    if freqs is None:
        top = DEFAULT_RANGE[1] if period <= 0 else min(DEFAULT_RANGE[1], 0.4 / period)
        f = np.logspace(math.log10(DEFAULT_RANGE[0]), math.log10(top), DEFAULT_N)
    else:
        f = _positive("freqs", freqs)
    if period > 0 and np.any(f >= 0.5 / period):
        raise ScenarioError("--freqs", "freqs", float(f.max()), f"must stay below the Nyquist frequency "
                            f"0.5 / control_period = {0.5 / period:g} Hz")
    if amplitudes is None:
        a0 = abs(sc.resolved["reference"]["amplitude"]) if sc.resolved["reference"]["kind"] == "sine" else 0.0
        amps = np.array([a0 / 100 if a0 > 0 else 1e-4])
    else:
        amps = _positive("amplitudes", amplitudes)
    base = sc.replace(**{
        "reference.kind": "sine", "reference.phase": 0.0, "reference.frequency": float(f[0]),
        "reference.amplitude": float(amps.min()),
        "disturbance.amplitude": 0.0, "disturbance.step": 0.0,
        "flow_disturbance.amplitude": 0.0, "flow_disturbance.step": 0.0, "sim.t_skip": 0.0,
    })
    notes: list[str] = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", LinearizationWarning)
        cl0 = linearize(base, "closed", 0.0, controller=controller)
        if t_settle is None:
            poles = np.asarray(cl0.poles())
            rates = -np.log(np.abs(poles)) / cl0.dt if cl0.dt else -poles.real
            slow = float(np.min(rates)) if np.all(rates > 0) else 0.0
            t_settle = min(max(8.0 / slow if slow > 0 else 1.0, 0.02), 1.0)
        dt = base.resolved["sim"]["dt"]
        t_settle = max(float(t_settle), 0.0)
        t_end = t_settle + periods / float(f.min())
        t_end = math.ceil(t_end / dt) * dt
        # the model at the settled operating point of the smallest amplitude
        at = min(t_settle, t_end)
        cl = linearize(base.replace(**{"sim.t_end": t_end}), "closed", at, controller=controller)
    notes.extend({str(c.message) for c in caught})
    save_every = max(1, int(1.0 / (25.0 * float(f.max()) * dt)))
    run = base.replace(**{"sim.t_end": t_end, "sim.save_every": save_every, "sim.force": True})
    ff, aa = np.meshgrid(f, amps)
    b = simulate_batch(run, {"reference.frequency": ff.ravel(), "reference.amplitude": aa.ravel()},
                       keep="trajectories", threads=threads, controller=controller)
    t = np.asarray(b.t)
    y, yd = b["x1"], b["yd"]
    n = ff.size
    gain = np.full(n, np.nan)
    phase = np.full(n, np.nan)
    dist = np.full(n, np.nan)
    status = np.asarray(b.status).copy()
    for i in range(n):
        if status[i] not in (0, 2):
            continue
        fi = ff.ravel()[i]
        w = 2 * math.pi * fi
        k = math.floor((t_end - t_settle) * fi + 1e-9)
        sel = t >= t_end - k / fi - 1e-12
        yy, rest = _fit_sine(t[sel], y[i, sel], w)
        rr, _ = _fit_sine(t[sel], yd[i, sel], w)
        h = yy / rr
        gain[i], phase[i] = abs(h), math.degrees(math.atan2(h.imag, h.real))
        dist[i] = rest / max(abs(yy), 1e-300)
    gain, phase, dist = gain.reshape(ff.shape), phase.reshape(ff.shape), dist.reshape(ff.shape)
    status = status.reshape(ff.shape)
    # measured phases follow the linear one's branch
    hl = tracking_response(cl, 2 * math.pi * f)
    ph_lin = np.degrees(np.unwrap(np.angle(hl)))
    phase = phase + 360.0 * np.round((ph_lin[None, :] - phase) / 360.0)
    if np.any((status != 0) & (status != 2)):
        notes.append(f"{int(np.sum((status != 0) & (status != 2)))} run(s) failed (status 1, 3 or 5): their gain is NaN")
    fd = _dense(f, period)
    hd = tracking_response(cl, 2 * math.pi * fd)
    ph_d = np.degrees(np.unwrap(np.angle(hd)))
    # on the branch of the phases at the measured frequencies
    ph_d += 360.0 * np.round((np.interp(f[0], fd, ph_d) - ph_lin[0]) / -360.0)
    return FrequencyResponse(f, amps, gain, phase, dist, status, np.abs(hl), ph_lin, float(t_settle), float(t_end),
                             float(at), notes, fd, np.abs(hd), ph_d)


def _dense(f: np.ndarray, period: float) -> np.ndarray:
    """:data:`DENSE_N` log-spaced frequencies over the measured range (a little beyond, below Nyquist)."""
    lo, hi = float(f.min()) / 1.2, float(f.max()) * 1.2
    if period > 0:
        hi = min(hi, 0.499 / period)
    if hi <= lo:
        hi = lo * 1.01
    return np.logspace(math.log10(lo), math.log10(hi), DENSE_N)


def _floats(text: str, name: str) -> list[float]:
    try:
        return [float(x) for x in text.replace(",", " ").split()]
    except ValueError:
        raise ScenarioError(f"--{name}", name, text, "must be numbers separated by commas") from None


def cmd_frequency_response(args: Any) -> int:
    from .linear import run_with_law
    return run_with_law(_frequency_response_cmd, args)


def _frequency_response_cmd(args: Any, law: Any) -> int:
    from ..scenario import load_scenario_arg as _scenario
    if args.plot is not None and not str(args.plot).endswith(".png"):
        raise ScenarioError("--plot", "--plot", args.plot, "the file must end in .png")
    sc = _scenario(args.scenario, args.set)
    freqs = _floats(args.freqs, "freqs") if args.freqs else None
    amps = _floats(args.amplitudes, "amplitudes") if args.amplitudes else None
    fr = frequency_response(sc, freqs, amps, periods=args.periods, threads=args.threads, controller=law)
    print(f"{sc.source}: {fr.gain.size} runs (t_end {fr.t_end:.4g} s, transient {fr.t_settle:.4g} s discarded), "
          f"linearised at t = {fr.at:.4g} s")
    print(f"  {'f [Hz]':>9s} {'amp [m]':>9s} {'gain [dB]':>9s} {'ph [deg]':>8s} {'lin [dB]':>9s} {'lin [deg]':>9s} "
          f"{'distort':>8s} {'status':>6s}")
    for r in fr.rows():
        print(f"  {r['frequency']:9.4g} {r['amplitude']:9.4g} {r['gain_db']:9.4g} {r['phase_deg']:8.4g} "
              f"{r['linear_gain_db']:9.4g} {r['linear_phase_deg']:9.4g} {r['distortion']:8.2e} {r['status']:6d}")
    for note in fr.notes:
        print("  note: " + note)
    if args.out:
        for p in fr.save(args.out):
            print(f"wrote {p}")
    if args.plot:
        fr.plot(args.plot, title=f"{sc.source}: y / yd, measured and linearised")
        print(f"wrote {args.plot}")
    bad = int(np.count_nonzero(fr.status))
    if bad:
        print(f"ehpy: {bad} of {fr.status.size} runs with a status not 0 (the status column)", file=sys.stderr)
        return 3
    return 0


def add_parsers(sub: Any) -> None:
    """Registers ``ehpy frequency-response``."""
    s = sub.add_parser("frequency-response", help="the nonlinear closed loop's measured response to sine "
                       "references (one batch) beside the linearised Bode plot")
    s.add_argument("scenario", help="a scenario file or a built-in name")
    s.add_argument("--freqs", help="frequencies [Hz], comma separated (default 40 from 1 to 300 Hz)")
    s.add_argument("--amplitudes", help="reference amplitudes [m], comma separated (default the scenario's / 100)")
    s.add_argument("--periods", type=int, default=3, help="periods of the lowest frequency fitted, at least 2 (default 3)")
    s.add_argument("--threads", type=int, help="threads for the batch (default: all cores)")
    s.add_argument("--out", help="directory for frequency_response.csv and .json")
    s.add_argument("--plot", help="write the Bode plot (.png)")
    s.add_argument("--controller", metavar="LAWS.py:NAME", help="a law written in Python in place of the scenario's "
                   "(docs/laws.md)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="change a key, e.g. --set plant.m=12")
    s.set_defaults(func=cmd_frequency_response)
