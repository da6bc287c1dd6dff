"""The text of summary.md: percentiles and failures per controller, paired comparisons."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..models.servo import SERVO_METRICS
from ..status import CIRCUIT as CIRCUIT_STATUS
from ..status import SERVO as SERVO_STATUS
from .spec import StudySpec

NOT_SUMMARIZED = ("status", "t_stop")  # the outcome of a run, counted under Failures instead
PERCENTILES = (5, 50, 95)
RATIO_PERCENTILES = (50, 95)
PAIRED_METRICS = ("rmse_e", "max_abs_e", "rms_u")  # compared sample by sample between controllers
SUMMARY_METRICS = [m for m in SERVO_METRICS if m not in NOT_SUMMARIZED]
# short names of the failure codes, from the one status table of each model
STATUS_NAMES = SERVO_STATUS.failures()


def _g(x: float) -> str:
    return "—" if not np.isfinite(x) else f"{x:.4g}"


def _name(m: str) -> str:
    """A metric with its unit, e.g. ``rmse_e [m]``."""
    from ..units import label
    return label(m)


def _cells(v: np.ndarray, sep: str) -> str:
    """p5/p50/p95 of a metric's values over the successful runs: "—" with none, blank where
    every value is NaN (an estimate the controller does not make, e.g. rms_dhat_err of a PID)."""
    if len(v) and np.all(np.isnan(v)):
        return ""
    v = v[np.isfinite(v)]
    return sep.join(_g(x) for x in np.percentile(v, PERCENTILES)) if len(v) else "—"


CIRCUIT_STATUS_NAMES = CIRCUIT_STATUS.failures()


def _varied_lines(spec: StudySpec, nothing: str) -> list[str]:
    if not spec.vary:
        return [f"- varied: {nothing}"]
    return ["- varied:", *(f"  - `{d.key}`: {d.describe()}" for d in spec.vary)]


def _uncontrolled_summary(df: Any, spec: StudySpec, envelope_note: str | None) -> str:
    """summary.md of a study without controllers (a circuit, a network): failures and p5/p50/p95 of every metric."""
    names = spec.model.statuses.failures()
    L: list[str] = [f"# Monte-Carlo study: {spec.name}", ""]
    L.append(f"- study: `{spec.source}`")
    L.append(f"- scenario: `{spec.scenario_label}` ({spec.model.describe(spec.scenario.resolved)})")
    L.append(f"- {spec.n} samples ({spec.sampler}, seed {spec.seed}) = {spec.n_runs} runs")
    L += _varied_lines(spec, "nothing")
    L.append(f"- metrics over t ≥ {spec.scenario.get('sim.t_skip'):g} s of {spec.scenario.get('sim.t_end'):g} s; "
             "percentiles over the runs with status 0")
    L += _step_lines(df)
    if envelope_note:
        L.append(f"- {envelope_note}")
    st = df["status"].to_numpy()
    bad = int((st != 0).sum())
    L += ["", "## Failures", "", "| runs | failed | rate | "
          + " | ".join(f"status {k} ({v})" for k, v in names.items()) + " |",
          "|---:|---:|---:|" + "---:|" * len(names),
          f"| {len(st)} | {bad} | {100 * bad / max(1, len(st)):.1f} % | "
          + " | ".join(str(int((st == k).sum())) for k in names) + " |"]
    L += _reason_lines(df)
    L += ["", "## Metrics", "", "| metric | p5 | p50 | p95 |", "|---|---:|---:|---:|"]
    ok = df[df["status"] == 0]
    for m in spec.metric_names:
        if m in NOT_SUMMARIZED:
            continue
        c = _cells(ok[m].to_numpy(dtype=float), " | ")
        L.append(f"| {_name(m)} | " + (c if c.count("|") == 2 else " | ".join([c] * 3)) + " |")
    return "\n".join(L) + "\n"


def _step_lines(df: Any) -> list[str]:
    """How many runs ran beyond their own step-size limit (``dt_over_limit`` = 1), per controller."""
    if "dt_over_limit" not in df:
        return ["- step size: not assessed (a table written before runs carried their verdict)"]
    over = df["dt_over_limit"].to_numpy(dtype=float) == 1
    if not over.any():
        unassessed = int(np.isnan(df["dt_over_limit"].to_numpy(dtype=float)).sum())
        if unassessed == len(df):
            return [("- step size: not assessed (no step-size estimate for this model or law: a run that diverges "
                     "ends with status 1; `ehpy convergence` checks the step)")]
        return ["- step size: every run within its own stability limit (`dt_over_limit` = 0)"
                + (f"; {unassessed} runs not assessed (a Python law, or values refused)" if unassessed else "")]
    parts = []
    for c, g in df[over].groupby("controller", sort=False):
        ok = int((g["status"] == 0).sum())
        parts.append(f"{c}: {len(g)} of {int((df['controller'] == c).sum())} ({ok} with status 0)")
    return [(f"- **step size: {int(over.sum())} of {len(df)} runs beyond their own stability limit** "
            f"(`dt_over_limit` = 1: run alone, each would be refused): {'; '.join(parts)}. They ran anyway; "
            "their metrics may be wrong even with status 0, and the percentiles below include those "
            "(docs/numerics.md)")]


def _reason_lines(df: Any, most: int = 5) -> list[str]:
    """The most frequent reasons runs failed for (a refused value, a Python law that raised),
    with one sample each; none when no run has a reason."""
    if "reason" not in df:
        return []
    bad = df[df["reason"].astype(str) != ""]
    if bad.empty:
        return []
    L = ["", "Why runs failed, where known (the `reason` column of metrics.parquet):", ""]
    groups = bad.groupby("reason", sort=False)
    for why, g in sorted(groups, key=lambda kv: -len(kv[1]))[:most]:
        first = g.iloc[0]
        who = f"{first['controller']}, " if "controller" in g else ""
        L.append(f"- {len(g)} run{'s' if len(g) != 1 else ''} ({who}first sample {int(first['sample'])}): {why}")
    if groups.ngroups > most:
        L.append(f"- and {groups.ngroups - most} other reasons")
    return L


def summarize(df: Any, spec: StudySpec, envelope_note: str | None = None) -> str:
    """The text of summary.md: per controller percentiles and failure rate, paired comparisons
    (a circuit study: percentiles of the circuit metrics and the failure rate)."""
    if not spec.model.has_controller:
        return _uncontrolled_summary(df, spec, envelope_note)
    names = spec.model.statuses.failures()
    L: list[str] = [f"# Monte-Carlo study: {spec.name}", ""]
    L.append(f"- study: `{spec.source}`")
    L.append(f"- scenario: `{spec.scenario_label}`")
    L.append(f"- {spec.n} samples ({spec.sampler}, seed {spec.seed}) × {len(spec.controllers)} controller"
             f"{'s' if len(spec.controllers) != 1 else ''} ({', '.join(spec.controllers)}) = {spec.n_runs} runs, paired (same parameters, same noise seed)")
    L += _varied_lines(spec, "nothing (noise seeds only)")
    t_skip = spec.scenario.get("sim.t_skip")
    L.append(f"- metrics over t ≥ {t_skip:g} s of {spec.scenario.get('sim.t_end'):g} s; percentiles over the "
             "runs with status 0")
    L += _step_lines(df)
    if envelope_note:
        L.append(f"- {envelope_note}")
    L += ["", "## Failures", "", "| controller | runs | failed | rate | "
          + " | ".join(f"status {k} ({v})" for k, v in names.items()) + " |",
          "|---|---:|---:|---:|" + "---:|" * len(names)]
    for c in spec.controllers:
        st = df.loc[df["controller"] == c, "status"].to_numpy()
        bad = int((st != 0).sum())
        L.append(f"| {c} | {len(st)} | {bad} | {100 * bad / max(1, len(st)):.1f} % | "
                 + " | ".join(str(int((st == k).sum())) for k in names) + " |")
    L += _reason_lines(df)
    L += ["", "## Metrics (p5 / p50 / p95)", "", "| metric | " + " | ".join(spec.controllers) + " |",
          "|---|" + "---|" * len(spec.controllers)]
    ok = {c: df[(df["controller"] == c) & (df["status"] == 0)] for c in spec.controllers}
    for m in SUMMARY_METRICS:
        cells = [_cells(ok[c][m].to_numpy(dtype=float), " / ") for c in spec.controllers]
        L.append(f"| {_name(m)} | " + " | ".join(cells) + " |")
    if len(spec.controllers) > 1:
        a = spec.controllers[0]
        L += ["", f"## Paired comparison against {a} (A)", "",
              ("Per sample, the ratio metric(B)/metric(A) over the samples where both runs succeeded; "
              "ratio > 1 means A is better."), ""]
        L += ["| B | metric | samples | median B/A | p95 B/A | A better | only A failed | only B failed |",
              "|---|---|---:|---:|---:|---:|---:|---:|"]
        piv = df.pivot(index="sample", columns="controller")
        for b in spec.controllers[1:]:
            sa, sb = piv["status"][a].to_numpy(), piv["status"][b].to_numpy()
            both = (sa == 0) & (sb == 0)
            for m in PAIRED_METRICS:
                va, vb = piv[m][a].to_numpy(dtype=float)[both], piv[m][b].to_numpy(dtype=float)[both]
                with np.errstate(divide="ignore", invalid="ignore"):
                    r = vb / va
                r = r[np.isfinite(r)]
                med, p95 = (np.percentile(r, RATIO_PERCENTILES) if len(r) else (np.nan, np.nan))
                better = float(np.mean(va < vb)) if both.any() else np.nan
                L.append(f"| {b} | {m} | {int(both.sum())} | {_g(med)} | {_g(p95)} | "
                         f"{'—' if not np.isfinite(better) else f'{100 * better:.1f} %'} | "
                         f"{int(((sa != 0) & (sb == 0)).sum())} | {int(((sa == 0) & (sb != 0)).sum())} |")
    return "\n".join(L) + "\n"
