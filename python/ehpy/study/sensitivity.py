"""Global sensitivity of a study's metrics to its varied keys (``[sensitivity]`` in a study; SALib).

A study file gains one table::

    [sensitivity]
    method = "sobol"                    # "sobol" (Saltelli design; S1 and ST with confidence intervals) | "morris"
    metrics = ["rmse_e", "max_abs_e"]   # default: rmse_e and max_abs_e (a circuit: its first two metrics; a network: its headline ones)
    second_order = true                 # sobol: n·(2D + 2) runs (S2 in sensitivity.md); false: n·(D + 2)
    levels = 4                          # morris: grid levels
    resamples = 200                     # bootstrap resamples of the confidence intervals
    conf_level = 0.95

The method's design replaces the study's sampler: ``n`` is the number of base samples (Sobol:
``n·(2D + 2)`` runs per controller with ``second_order``, ``n·(D + 2)`` without; Morris: ``n``
trajectories of ``D + 1`` runs). The design lives in the unit cube and each varied key is mapped
by its own inverse CDF, so any ``[vary]`` distribution works: the indices answer "which input's
uncertainty, as distributed, drives the metric's variance". Morris levels ``0, 1/(p-1), …, 1`` are
mapped to the medians of ``p`` equal-probability strata (``(2i + 1) / (2p)``), so unbounded
distributions get finite values; mu_star is in metric units per grid step of the unit cube.

The runs are an ordinary study (chunked, resumable, on Dask, servo or circuit) and write its
usual files; then ``sensitivity.parquet`` (one row per controller × metric × key: ``S1``,
``S1_conf``, ``ST``, ``ST_conf``; Morris ``mu_star``, ``mu_star_conf``, ``sigma``; and for both
``runs`` and ``failed``), ``sensitivity.md`` and ``sensitivity.png`` (bars with the confidence
intervals).

Failed runs: the estimators need every run of the design (each index combines specific rows), so
a run that failed (status ≠ 0 or a non-finite metric) is never dropped nor filled in. For a
controller with any failed run the indices of every metric are not computed (NaN in the table,
``failed`` counts them) and sensitivity.md says how many runs failed and with which status;
the other controllers are analysed as usual.

Noise: each run keeps the study's per-sample noise seed, so with ``noise.position_std > 0`` the
measurement noise is a random input that is not indexed; it shows as estimator scatter. The
paper's scenario has no noise.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import _toml
from ..errors import ScenarioError
from ..result import atomic_write
from ..schema import did_you_mean

METHODS = ("sobol", "morris")
# bootstrap resamples: the intervals settle by a few thousand, and SALib holds resamples × n
# values per index (1e11 would ask for terabytes)
MAX_RESAMPLES = 10_000
KEYS = ("method", "metrics", "second_order", "levels", "resamples", "conf_level")
SOBOL_COLUMNS = ("S1", "S1_conf", "ST", "ST_conf")
MORRIS_COLUMNS = ("mu_star", "mu_star_conf", "sigma")
EPS = 2.0 ** -53


@dataclass
class Design:
    """A validated ``[sensitivity]`` table and its design over the study's varied keys."""

    method: str
    metrics: list[str]
    base_n: int
    d: int
    seed: int
    second_order: bool = True
    levels: int = 4
    resamples: int = 200
    conf_level: float = 0.95
    _unit: np.ndarray | None = None

    @property
    def rows(self) -> int:
        """Runs per controller."""
        if self.method == "sobol":
            return self.base_n * (2 * self.d + 2 if self.second_order else self.d + 2)
        return self.base_n * (self.d + 1)

    def problem(self) -> dict[str, Any]:
        return {"num_vars": self.d, "names": [f"x{j}" for j in range(self.d)], "bounds": [[0.0, 1.0]] * self.d}

    def grid(self) -> np.ndarray:
        """SALib's design in the unit cube (Morris: on its level grid, as analysed)."""
        if self._unit is None:
            import warnings
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # SALib's note that n is not a power of two
                if self.method == "sobol":
                    from SALib.sample import sobol
                    u = sobol.sample(self.problem(), self.base_n, calc_second_order=self.second_order,
                                     seed=self.seed)
                else:
                    from SALib.sample import morris
                    u = morris.sample(self.problem(), self.base_n, num_levels=self.levels, seed=self.seed)
            self._unit = np.asarray(u, dtype=np.float64)
        return self._unit

    def unit_design(self) -> np.ndarray:
        """The design as points in the open unit cube, for the keys' inverse CDFs."""
        u = self.grid()
        if self.method == "morris":
            p = self.levels
            u = (np.rint(u * (p - 1)) * 2 + 1) / (2 * p)
        return np.clip(u, EPS, 1.0 - EPS)

    def identity(self) -> dict[str, Any]:
        return {"method": self.method, "base_n": self.base_n, "second_order": self.second_order,
                "levels": self.levels}


def _bool(source: str, key: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise ScenarioError(source, key, v, "must be true or false")
    return v


def _posint(source: str, key: str, v: Any, lo: int, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo or (hi is not None and v > hi):
        raise ScenarioError(source, key, v, f"must be an integer >= {lo}" if hi is None else
                            f"must be an integer from {lo} to {hi}")
    return int(v)


def parse(raw: Any, spec: Any) -> Design:
    """Validates a ``[sensitivity]`` table against a study spec (its varied keys and metrics)."""
    source = spec.source
    if not isinstance(raw, Mapping):
        raise ScenarioError(source, "sensitivity", raw, "must be a table { method = \"sobol\" | \"morris\", ... }")
    for k in raw:
        if k not in KEYS:
            raise ScenarioError(source, f"sensitivity.{k}", raw[k], "unknown key; allowed: " + ", ".join(KEYS))
    method = raw.get("method", "sobol")
    if method not in METHODS:
        raise ScenarioError(source, "sensitivity.method", method, 'must be "sobol" or "morris"')
    if not spec.vary:
        raise ScenarioError(source, "sensitivity", dict(raw), "needs at least one key in [vary]")
    names = [m for m in spec.metric_names if m not in ("status", "t_stop")]
    default = (["rmse_e", "max_abs_e"] if spec.model.has_controller else names[:2] if spec.circuit
               else spec.model.headline_metrics(spec.scenario.resolved))
    metrics = raw.get("metrics", default)
    if isinstance(metrics, str):
        metrics = [metrics]
    if not isinstance(metrics, list) or not metrics or not all(isinstance(m, str) for m in metrics):
        raise ScenarioError(source, "sensitivity.metrics", metrics, "must be a list of metrics: " + ", ".join(names))
    for m in metrics:
        if m not in names:
            raise ScenarioError(source, "sensitivity.metrics", m, "no such metric" + (did_you_mean(str(m), names) or ";")
                                + " metrics: " + ", ".join(names))
    second = _bool(source, "sensitivity.second_order", raw.get("second_order", True))
    levels = _posint(source, "sensitivity.levels", raw.get("levels", 4), 2)
    if levels % 2:
        raise ScenarioError(source, "sensitivity.levels", levels, "must be even (Morris' step of p/(2(p-1)) levels)")
    resamples = _posint(source, "sensitivity.resamples", raw.get("resamples", 200), 10, MAX_RESAMPLES)
    conf = raw.get("conf_level", 0.95)
    if isinstance(conf, bool) or not isinstance(conf, (int, float)) or not 0 < conf < 1:
        raise ScenarioError(source, "sensitivity.conf_level", conf, "must be a number in (0, 1)")
    if method == "morris" and spec.n < 2:
        raise ScenarioError(source, "n", spec.n, "Morris needs n >= 2 trajectories")
    return Design(method=method, metrics=list(dict.fromkeys(metrics)), base_n=spec.n, d=len(spec.vary),
                  seed=spec.seed % 2 ** 32, second_order=second, levels=levels, resamples=resamples,
                  conf_level=float(conf))


def attach(spec: Any, raw: Any) -> None:
    """Study hook: validates ``[sensitivity]`` and makes its design the study's sample
    (``spec.n`` becomes the design's rows per controller)."""
    des = parse(raw, spec)
    spec.sensitivity = des
    spec.n = des.rows
    spec.sampler = f"{des.method} design (Saltelli)" if des.method == "sobol" else "morris design"
    spec._hash = ""


# ----------------------------------------------------------------------------------------------
# analysis


def _failed(df: Any, metric: str) -> np.ndarray:
    y = df[metric].to_numpy(dtype=float)
    return (df["status"].to_numpy() != 0) | ~np.isfinite(y)


def analyze(df: Any, spec: Any) -> tuple[Any, dict[str, Any]]:
    """Indices per controller × metric × key from a study's metric table (rows in design order).

    Returns the table and extras (Sobol S2 per controller and metric; failures per controller)."""
    import pandas as pd
    des: Design = spec.sensitivity
    prob = {**des.problem(), "names": list(spec.keys)}
    rows: list[dict[str, Any]] = []
    extras: dict[str, Any] = {"S2": {}, "failures": {}}
    for c in spec.controllers:
        sub = df[df["controller"] == c].sort_values("sample")
        if len(sub) != des.rows:
            raise RuntimeError(f"controller {c}: {len(sub)} rows, the design has {des.rows}")
        st = sub["status"].to_numpy()
        bad = np.zeros(len(sub), dtype=bool)
        for m in des.metrics:
            bad |= _failed(sub, m)
        extras["failures"][c] = {"runs": len(sub), "failed": int(bad.sum()),
                                 "status": {int(k): int((st == k).sum()) for k in np.unique(st) if k != 0},
                                 "non_finite": int((bad & (st == 0)).sum())}
        for m in des.metrics:
            y = sub[m].to_numpy(dtype=float)
            res: Mapping[str, Any] | None = None
            if not bad.any():
                res = _salib(des, prob, sub, y)
                if des.method == "sobol" and des.second_order:
                    extras["S2"][(c, m)] = (np.asarray(res["S2"]), np.asarray(res["S2_conf"]))
            for j, k in enumerate(spec.keys):
                row: dict[str, Any] = {"controller": c, "metric": m, "key": k}
                cols = SOBOL_COLUMNS if des.method == "sobol" else MORRIS_COLUMNS
                for col in cols:
                    row[col] = float(res[col][j]) if res is not None else math.nan
                row["runs"] = len(sub)
                row["failed"] = int(bad.sum())
                rows.append(row)
    return pd.DataFrame(rows), extras


def _salib(des: Design, prob: Mapping[str, Any], sub: Any, y: np.ndarray) -> Mapping[str, Any]:
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a constant metric gives 0/0 (NaN indices)
        if des.method == "sobol":
            from SALib.analyze import sobol
            return sobol.analyze(dict(prob), y, calc_second_order=des.second_order, num_resamples=des.resamples,
                                 conf_level=des.conf_level, seed=des.seed)
        from SALib.analyze import morris
        return morris.analyze(dict(prob), des.grid(), y, num_resamples=des.resamples, conf_level=des.conf_level,
                              num_levels=des.levels, seed=des.seed)


def _g(x: float) -> str:
    return "—" if not np.isfinite(x) else f"{x:.3g}"


def report(table: Any, extras: Mapping[str, Any], spec: Any, elapsed: float | None = None) -> str:
    """The text of sensitivity.md."""
    des: Design = spec.sensitivity
    sobol = des.method == "sobol"
    L = [f"# Global sensitivity: {spec.name}", ""]
    L.append(f"- study: `{spec.source}`; scenario `{spec.scenario_label}`")
    if sobol:
        L.append(f"- Sobol indices (Saltelli design, {des.base_n} base samples × "
                 f"{2 * des.d + 2 if des.second_order else des.d + 2} = {des.rows} runs per controller), "
                 f"{100 * des.conf_level:g} % bootstrap intervals ({des.resamples} resamples)")
    else:
        L.append(f"- Morris elementary effects ({des.base_n} trajectories × {des.d + 1} = {des.rows} runs per "
                 f"controller, {des.levels} levels), {100 * des.conf_level:g} % bootstrap intervals of mu_star")
    L += [f"  - `{d.key}`: {d.describe()}" for d in spec.vary]
    L.append("- a controller with any failed run gets no indices (the estimators need every run of the design)")
    if elapsed is not None:
        L.append(f"- analysis took {elapsed:.2f} s")
    L += ["", "## Failed runs", "", "| controller | runs | failed | by status |", "|---|---:|---:|---|"]
    for c, f in extras["failures"].items():
        by = ", ".join(f"status {k}: {v}" for k, v in f["status"].items())
        if f["non_finite"]:
            by += (", " if by else "") + f"non-finite metric: {f['non_finite']}"
        L.append(f"| {c} | {f['runs']} | {f['failed']} | {by or '—'} |")
    for c in spec.controllers:
        for m in des.metrics:
            sub = table[(table["controller"] == c) & (table["metric"] == m)]
            L += ["", f"## {c}: {m}", ""]
            if int(sub["failed"].iloc[0]):
                L.append(f"Not computed: {int(sub['failed'].iloc[0])} of {int(sub['runs'].iloc[0])} runs failed.")
                continue
            if sobol:
                sub = sub.sort_values("ST", ascending=False)
                L += ["| key | S1 | ± | ST | ± |", "|---|---:|---:|---:|---:|"]
                for r in sub.itertuples():
                    L.append(f"| `{r.key}` | {_g(r.S1)} | {_g(r.S1_conf)} | {_g(r.ST)} | {_g(r.ST_conf)} |")
                s1 = float(np.nansum(sub["S1"]))
                L.append("")
                L.append(f"Sum of S1: {s1:.3g} (1 − ΣS1 is the share of variance from interactions).")
                s2 = extras["S2"].get((c, m))
                if s2 is not None and des.d > 1:
                    pairs = [(s2[0][i, j], s2[1][i, j], spec.keys[i], spec.keys[j])
                             for i in range(des.d) for j in range(i + 1, des.d)]
                    pairs.sort(key=lambda p: -abs(p[0]) if np.isfinite(p[0]) else 0)
                    L.append("Largest second-order indices: " + "; ".join(
                        f"`{a}` × `{b}` {_g(v)} ± {_g(e)}" for v, e, a, b in pairs[:3]) + ".")
            else:
                sub = sub.sort_values("mu_star", ascending=False)
                L += ["| key | mu_star | ± | sigma |", "|---|---:|---:|---:|"]
                for r in sub.itertuples():
                    L.append(f"| `{r.key}` | {_g(r.mu_star)} | {_g(r.mu_star_conf)} | {_g(r.sigma)} |")
    return "\n".join(L) + "\n"


def after_study(df: Any, spec: Any, paths: Any) -> Any:
    """Study hook, after the chunks are combined: writes sensitivity.parquet, sensitivity.md and
    (with plots) sensitivity.png next to the study's files; returns the table."""
    t0 = time.perf_counter()
    table, extras = analyze(df, spec)
    elapsed = time.perf_counter() - t0
    out = Path(paths.dir)
    atomic_write(out / "sensitivity.parquet", lambda tmp: table.to_parquet(tmp, index=False))
    text = report(table, extras, spec, elapsed)
    atomic_write(out / "sensitivity.md", lambda tmp: Path(tmp).write_text(text))
    if spec.plots:
        from ..plots.study import plot_sensitivity  # matplotlib only when drawing
        paths.plots.append(plot_sensitivity(table, spec, out / "sensitivity.png"))
    return table


# ----------------------------------------------------------------------------------------------
# Python API


def sensitivity(study: Any, out: Any = None, *, client: Any = None, progress: bool = True,
                threads: int | None = None, resume: bool = False, chunk_size: int | None = None,
                **table: Any) -> Any:
    """Global sensitivity indices of a study as a DataFrame (controller, metric, key, S1, S1_conf,
    ST, ST_conf or mu_star, mu_star_conf, sigma; runs, failed).

    ``study`` is a finished :class:`ehpy.study.Study` with ``[sensitivity]`` (its indices are
    computed from its metric table), or anything :func:`ehpy.montecarlo` takes (a file, a built-in
    study name, a dict): the study runs (to ``out``) and its indices are returned. Keyword
    arguments beyond the run's (``method=``, ``metrics=``, …) set ``[sensitivity]`` keys. Without
    ``out`` nothing is written."""
    from .. import study as study_mod
    if isinstance(study, study_mod.Study):
        if table:
            raise TypeError("a finished study's design is fixed; pass the study file to change [sensitivity]")
        if study.spec.sensitivity is None:
            raise ValueError("this study has no [sensitivity] table: its sample is not a sensitivity design")
        return analyze(study.metrics, study.spec)[0]
    if table or not isinstance(study, study_mod.StudySpec):
        raw, source = _raw(study)
        raw["sensitivity"] = {**raw.get("sensitivity", {}), **table}
        spec = study_mod.load_study(raw, source=source)
        if not isinstance(study, Mapping):
            spec.name = Path(os.fspath(study)).stem
    else:
        spec = study
    import pandas as pd
    if out is None:  # as montecarlo(out=None): nothing written, the table read before its folder goes
        if resume:
            raise ScenarioError(spec.source, "resume", True, "completes a study in out; give out=DIR")
        import dataclasses
        import tempfile
        with tempfile.TemporaryDirectory(prefix="ehpy-sensitivity-") as tmp:
            st = study_mod.run_study(dataclasses.replace(spec, plots=False), out=Path(tmp) / "study", client=client,
                                     progress=progress, threads=threads, chunk_size=chunk_size)
            return pd.read_parquet(Path(st.out.dir) / "sensitivity.parquet")
    st = study_mod.run_study(spec, out=out, client=client, progress=progress, threads=threads, resume=resume,
                             chunk_size=chunk_size)
    return pd.read_parquet(Path(st.out.dir) / "sensitivity.parquet")


def _raw(study: Any) -> tuple[dict[str, Any], str]:
    """The contents of a study given as a dict, a file or a built-in name, with a relative
    scenario path made absolute (the contents are then parsed away from the file)."""
    if isinstance(study, Mapping):
        return dict(study), "<study>"
    from importlib import resources

    from . import builtin_study_names
    arg = os.fspath(study)
    p = Path(arg)
    if p.is_file():
        text, source = p.read_text(), arg
    elif arg in builtin_study_names():
        text, source = resources.files("ehpy").joinpath("studies", f"{arg}.toml").read_text(), f"builtin:{arg}"
    else:
        raise ScenarioError(arg, "", "", "no such study file; built-in studies: " + ", ".join(builtin_study_names()))
    try:
        raw = _toml.loads(text)
    except _toml.TOMLDecodeError as e:
        raise ScenarioError(arg, "", "", f"TOML syntax error: {e}") from None
    sarg = raw.get("scenario")
    if p.is_file() and isinstance(sarg, str) and (sarg.endswith(".toml") or "/" in sarg) \
            and not Path(sarg).is_absolute():
        raw["scenario"] = str(p.resolve().parent / sarg)
    ctl = raw.get("controllers")
    if p.is_file() and isinstance(ctl, list):  # a Python law's path is relative to the study file too
        from ..law import is_law_spec
        raw["controllers"] = [str(p.resolve().parent / c) if isinstance(c, str) and is_law_spec(c)
                              and not Path(c).is_absolute() else c for c in ctl]
    return raw, source


def ranked(table: Any, controller: str, metric: str, by: str = "ST") -> list[str]:
    """The keys of one controller × metric, most influential first."""
    sub = table[(table["controller"] == controller) & (table["metric"] == metric)]
    return list(sub.sort_values(by, ascending=False)["key"])


__all__: Sequence[str] = (
    "Design",
    "after_study",
    "analyze",
    "attach",
    "parse",
    "ranked",
    "report",
    "sensitivity",
)
