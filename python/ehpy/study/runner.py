""":func:`run_study`: validate, run the missing chunks, combine, envelope, summary and plots."""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Union

import numpy as np

from ..errors import ScenarioError
from ..result import atomic_write
from .chunks import DEFAULT_CHUNK, _combine, _done_ranges, _pending, _write_chunk, _write_npz, chunk_builds
from .executors import DaskExecutor, LocalExecutor, _get_client, executor
from .lock import check_out_dir, study_lock
from .resume import StudyPaths, _manifest, _read_manifest, _write_manifest, default_out
from .sampling import noise_seeds
from .spec import StudySpec, load_study
from .summary import summarize

Executor = Union[LocalExecutor, DaskExecutor]


class Study:
    """A finished study: ``metrics`` (pandas DataFrame, one row per sample × controller),
    ``summary`` (the text of summary.md), ``out`` (paths written), ``spec`` (the validated study)."""

    def __init__(self, spec: StudySpec, metrics: Any, summary: str, out: StudyPaths, runs: int, elapsed: float):
        self.spec, self.metrics, self.summary = spec, metrics, summary
        self.out: StudyPaths | Any = out  # None when nothing was written (run_in_memory)
        self.runs_this_call, self.elapsed = runs, elapsed

    _traj: dict[str, np.ndarray] | None = None  # held in memory when nothing was written

    def trajectories(self) -> dict[str, np.ndarray]:
        """The kept trajectories (keep = "trajectories"): t, sample, controller and each signal."""
        if self._traj is not None:
            return dict(self._traj)
        if self.out is None or self.out.trajectories is None:
            raise ValueError('this study kept metrics only ([output] keep = "metrics")')
        with np.load(self.out.trajectories) as z:
            return {k: z[k] for k in z.files}

    def __repr__(self) -> str:
        where = str(self.out.dir) if self.out is not None else None
        return f"Study({self.spec.name!r}, rows={len(self.metrics)}, out={where!r})"


class _Bar:
    def __init__(self, enabled: bool, total: int, initial: int, desc: str = "montecarlo"):
        self.bar = None
        if enabled:
            from tqdm.auto import tqdm
            self.bar = tqdm(total=total, initial=initial, unit="run", disable=None, dynamic_ncols=True,
                            desc=desc)
        self.base = initial

    def set(self, done_in_current: int) -> None:
        if self.bar is not None:
            self.bar.update(self.base + done_in_current - self.bar.n)

    def commit(self, runs: int) -> None:
        self.base += runs
        self.set(0)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_study(study: Any, out: str | os.PathLike | None = None, client: Any = None, progress: bool = True,
              threads: int | None = None, resume: bool = False, chunk_size: int | None = None) -> Study:
    """Runs a Monte-Carlo study (a file, a built-in study name, a dict or a StudySpec) to DIR.

    ``client`` is a ``distributed.Client`` or a scheduler address: chunks then run as tasks on
    the cluster (each worker using its own thread count unless ``threads`` is given), with the
    same numbers as a local run. ``resume=True`` completes an interrupted study in ``out``
    without redoing finished chunks, and refuses a different study. Everything is validated
    before any run starts. Returns a :class:`Study`."""
    t0 = time.perf_counter()
    spec = load_study(study)
    from ..simulate import check_threads
    check_threads(threads)
    if chunk_size is not None and (isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1):
        raise ScenarioError("--chunk-size", "", chunk_size, "must be an integer >= 1")
    cl, own = _get_client(client)
    try:
        return _start(spec, out, executor(cl, threads), progress, resume, chunk_size, t0)
    finally:
        if own:
            cl.close()


def run_in_memory(study: Any, **kwargs: Any) -> Study:
    """:func:`run_study` without writing anything: it runs in a temporary directory, removed
    before returning, and the Study holds its table, summary and trajectories (``out`` is None;
    no figures are drawn)."""
    import dataclasses
    import tempfile
    spec = dataclasses.replace(load_study(study), plots=False)
    with tempfile.TemporaryDirectory(prefix="ehpy-study-") as tmp:
        st = run_study(spec, out=Path(tmp) / "study", **kwargs)
        traj = st.trajectories() if st.out.trajectories is not None else None
    st.out, st._traj = None, traj
    return st


def _start(spec: StudySpec, out: str | os.PathLike | None, ex: Executor, progress: bool, resume: bool, chunk_size: int | None, t0: float) -> Study:
    outdir = Path(out) if out is not None else default_out(spec)
    check_out_dir(outdir)
    with study_lock(outdir):
        return _start_locked(spec, outdir, ex, progress, resume, chunk_size, t0)


def _start_locked(spec: StudySpec, outdir: Path, ex: Executor, progress: bool, resume: bool, chunk_size: int | None,
                  t0: float) -> Study:
    paths = StudyPaths(dir=outdir, manifest=outdir / "study.json", metrics=outdir / "metrics.parquet",
                       summary=outdir / "summary.md")
    chunks = outdir / "chunks"
    digest = spec.hash()
    manifest = _read_manifest(paths.manifest)
    if manifest is not None:
        if not resume and manifest.get("hash") == digest and manifest.get("complete") and paths.metrics.is_file():
            raise ScenarioError(str(outdir), "", "", f"already holds this study, complete ({manifest.get('runs', '?')} "
                                "runs in metrics.parquet): nothing to run; pass --resume to redraw its summary "
                                "and plots, or choose another --out")
        if not resume:
            raise ScenarioError(str(outdir), "", "", "already holds a study; pass --resume to complete it, "
                                "or choose another --out")
        if manifest.get("hash") != digest:
            raise ScenarioError(spec.source, "--out", str(outdir), f"holds a different study "
                                f"({manifest.get('source', '?')}); choose another --out")
    # any chunk size gives the same numbers: run i's noise comes from (seed, global index i)
    chunk = chunk_size or spec.chunk_size or DEFAULT_CHUNK
    complete = bool(manifest and manifest.get("complete")) and paths.metrics.is_file()
    if manifest is None:
        if chunks.is_dir():
            shutil.rmtree(chunks)  # leftovers without a manifest cannot be trusted
        _write_manifest(paths.manifest, _manifest(spec, digest, chunk, complete=False))
    if spec.reliability is not None:  # an adaptive estimate: its own runs, cached chunk by chunk
        from . import reliability
        return reliability.run(spec, paths, ex, progress, chunk, complete, t0)
    values = spec.samples()
    import pyarrow.parquet  # noqa: F401  (imported now, so a chunk's write takes milliseconds)
    return _run(spec, paths, chunks, values, digest, chunk, complete, ex, progress, t0)


def _run(spec: StudySpec, paths: StudyPaths, chunks: Path, values: np.ndarray, digest: str, chunk: int,
         complete: bool, ex: Executor, progress: bool, t0: float) -> Study:
    runs = 0
    if not complete:
        chunks.mkdir(parents=True, exist_ok=True)
        done = _done_ranges(chunks, spec.n, spec.keep)
        todo = _pending(done, spec.n, chunk)
        n_done = sum(b - a for a, b in done) * len(spec.controllers)
        bar = _Bar(progress, spec.n_runs, n_done)
        try:
            runs = _run_chunks(spec, todo, values, chunks, ex, bar)
        finally:
            bar.close()
        df = _combine(spec, chunks, paths)
        builds = chunk_builds(chunks, _done_ranges(chunks, spec.n, spec.keep))
        _write_manifest(paths.manifest, _manifest(spec, digest, chunk, complete=True, builds=builds))
        shutil.rmtree(chunks, ignore_errors=True)
    else:
        import pandas as pd
        df = pd.read_parquet(paths.metrics)
    if spec.keep == "trajectories":
        paths.trajectories = paths.dir / "trajectories.npz"
    _warn_step_size(spec, df)
    envelope = _envelope(spec, values, paths, ex, progress)
    summary = summarize(df, spec, envelope_note=envelope.get("note"))
    atomic_write(paths.summary, lambda tmp: Path(tmp).write_text(summary))
    if spec.plots:
        from ..plots import study as study_plots  # matplotlib only when drawing
        paths.plots = study_plots.plot_all(df, spec, envelope, paths.dir)
    if spec.sensitivity is not None:  # indices from the finished metric table
        from . import sensitivity
        sensitivity.after_study(df, spec, paths)
    return Study(spec, df, summary, paths, runs, time.perf_counter() - t0)


def _warn_step_size(spec: StudySpec, df: Any) -> None:
    """One warning for the whole study when runs went beyond their own step-size limit (each
    chunk's batch keeps its own quiet)."""
    if "dt_over_limit" not in df or spec.scenario.get("sim.force"):
        return
    over = df["dt_over_limit"].to_numpy(dtype=float) == 1
    if over.any():
        import warnings

        from ..guidance import StepSizeWarning
        first = df[over].iloc[0]
        lim = float(first["dt_limit"])
        why = f"limit dt {lim:.2g} s" if np.isfinite(lim) else "its sampled loop diverges"
        warnings.warn(f"{spec.source}: {int(over.sum())} of {len(df)} runs are beyond their own step-size limit "
                      f"and would be refused alone (the first: sample {int(first['sample'])}, {first['controller']}, "
                      f"{why}); they ran anyway, marked dt_over_limit = 1 in metrics.parquet and counted in "
                      "summary.md (docs/numerics.md)", StepSizeWarning, stacklevel=2)


def _run_chunks(spec: StudySpec, todo: Sequence[tuple[int, int]], values: np.ndarray, chunks: Path, ex: Executor,
                bar: _Bar) -> int:
    if not todo:
        return 0
    traj = spec.keep == "trajectories"
    texts = spec.run_texts(traj)
    seeds = noise_seeds(spec.seed, np.arange(spec.n))
    C = len(spec.controllers)
    runs = 0
    jobs = [(texts, spec.keys, values[a:b], seeds[a:b], a, traj, spec.signals) for a, b in todo]
    with contextlib.closing(ex.results(jobs, bar.set)) as results:
        for res in results:
            a = int(res["first"])
            b = a + res["metrics"].shape[1]
            _write_chunk(spec, chunks, res, values[a:b])
            runs += (b - a) * C
            bar.commit((b - a) * C)
    return runs


def _envelope(spec: StudySpec, values: np.ndarray, paths: StudyPaths, ex: Executor, progress: bool) -> dict[str, Any]:
    """Percentile bands over time per controller of e(t) (servo) or of p1(t) and x_1(t) (circuit,
    :func:`envelope_signals`): from the kept trajectories, or (keep = "metrics") from an extra
    trajectory batch of the first `envelope` samples (cached in envelope.npz)."""
    qs = (5, 25, 50, 75, 95)
    sigs = spec.envelope_signals
    if spec.keep == "trajectories":
        with np.load(paths.dir / "trajectories.npz") as z:
            t, ctl, ys = z["t"], z["controller"], {s: z[s] for s in sigs}
        import pandas as pd
        ok = pd.read_parquet(paths.metrics, columns=["status"])["status"].to_numpy() == 0
        return _bands(spec, t, ctl, ys, ok, qs, f"all {spec.n} samples")
    what = "error envelope" if spec.model.has_controller else "envelope"
    if not spec.envelope:
        return {"note": f"no {what} ([output] envelope = 0)"}
    if spec.grid_varied:
        return {"note": f"no {what}: the study varies a key that changes the time grid"}
    m = min(spec.envelope, spec.n)
    path = paths.dir / "envelope.npz"
    ident = hashlib.sha256((spec.hash() + f"/{m}/{spec.stride}").encode()).hexdigest()
    if path.is_file():
        with np.load(path) as z:
            if str(z["id"]) == ident and all(s in z.files for s in sigs):
                paths.envelope = path
                return _bands(spec, z["t"], z["controller"], {s: z[s] for s in sigs}, z["status"] == 0, qs,
                              f"the first {m} samples")
    texts = spec.run_texts(True)
    seeds = noise_seeds(spec.seed, np.arange(m))
    bar = _Bar(progress, m * len(spec.controllers), 0, "envelope")
    try:
        res = ex.one((texts, spec.keys, values[:m], seeds, 0, True, sigs), bar.set)
    finally:
        bar.close()
    C = len(spec.controllers)
    ys = {s: res["traj"][s].transpose(1, 0, 2).reshape(m * C, -1) for s in sigs}
    ctl = np.tile(np.array(spec.controllers), m)
    status = res["metrics"].transpose(1, 0, 2).reshape(m * C, -1)[:, spec.metric_names.index("status")]
    _write_npz(path, {"id": np.str_(ident), "t": res["t"], "controller": ctl, "status": status, **ys})
    paths.envelope = path
    return _bands(spec, res["t"], ctl, ys, status == 0, qs, f"the first {m} samples (re-run with trajectories)")


def _bands(spec: StudySpec, t: np.ndarray, ctl: np.ndarray, ys: Mapping[str, np.ndarray], ok: np.ndarray,
           qs: Sequence[int], what: str) -> dict[str, Any]:
    """``signals``: {signal: {controller: percentiles (len(qs), T)}}; ``bands``: those of the first
    signal (e for the servo)."""
    per: dict[str, dict[str, np.ndarray]] = {}
    for s, y in ys.items():
        per[s] = {}
        for c in spec.controllers:
            sel = (ctl == c) & ok
            if sel.any():
                per[s][c] = np.percentile(y[sel], qs, axis=0)
    first = spec.envelope_signals[0]
    note = (f"error envelope (envelope.png) from {what}" if spec.model.has_controller else
            f"envelope of {', '.join(ys)} (envelope.png) from {what}")
    return {"t": t, "q": tuple(qs), "bands": per[first], "signals": per, "what": what, "note": note}
