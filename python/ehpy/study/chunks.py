"""One chunk of samples: its runs (module level, so Dask can pickle it), its files on disk, and
the ranges finished so far; the finished chunks combined into the study's tables."""

from __future__ import annotations

import contextlib
import functools
import json
import re
import signal
import threading
import warnings
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..build import build_info
from ..guidance import StepSizeWarning
from ..law import LAW_ERROR, LAW_MARKER, LawError, load_law
from ..result import atomic_write
from ..scenario import Scenario
from ..simulate import simulate_batch
from .resume import StudyPaths
from .spec import StudySpec

DEFAULT_CHUNK = 128
# each run's own step-size verdict, beside its metrics (docs/numerics.md)
STEP_COLUMNS = ("dt_over_limit", "dt_limit")


def run_chunk(scenarios: Sequence[str], keys: Sequence[str], values: np.ndarray, seeds: np.ndarray, first: int,
              trajectories: bool = False, signals: Sequence[str] = (), threads: int | None = None,
              progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Runs samples ``first .. first + len(seeds)`` under each scenario (one per controller).

    ``values`` is (m, d) for ``keys``; ``seeds`` the m per-sample noise seeds. Returns
    ``metrics`` (C, m, n_metrics), and with ``trajectories`` ``t`` and ``traj`` {signal: (C, m, T)}.
    On a Dask worker ``threads=None`` means that worker's thread count."""
    if threads is None:
        threads = _worker_threads()
    over: dict[str, np.ndarray] = {k: np.ascontiguousarray(values[:, j]) for j, k in enumerate(keys)}
    m = len(seeds)
    metrics: np.ndarray = np.empty((0, 0, 0))  # sized by the first scenario's metrics
    traj: dict[str, np.ndarray] = {}
    # why a run failed where the batch says (a refused value, a Python law that raised)
    reasons = np.full((len(scenarios), m), "", dtype=object)
    # each run's own step-size verdict (simulate_batch's dt_over_limit, dt_limit); the study warns once
    step = np.full((len(scenarios), m, len(STEP_COLUMNS)), np.nan)
    t = None
    for c, text in enumerate(scenarios):
        law = None
        if text.startswith(LAW_MARKER):
            line, _, text = text.partition("\n")
            law = load_law(line[len(LAW_MARKER):].rsplit(" ", 1)[0], None, "<study chunk>")
        sc = Scenario.loads(text, "<study chunk>")
        model = sc.model_impl
        if model.noisy:
            over["noise.seed"] = np.asarray(seeds, dtype=np.float64)
        names = model.metric_names(sc.resolved)
        if c == 0:
            metrics = np.empty((len(scenarios), m, len(names)))
        cb: Callable[[int], None] | bool = False
        if progress is not None:
            cb = functools.partial(_offset_progress, progress, c * m)
        keep = "trajectories" if trajectories else "metrics"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", StepSizeWarning)  # said once for the whole study
            try:
                b = simulate_batch(sc, over, keep=keep, threads=threads, progress=cb, first_index=int(first),
                                   controller=law)
            except LawError as e:
                # a law that returned no control input: its runs get status 5 as if it had raised
                # (the core fills the shapes), the other controllers of the study go on
                b = simulate_batch(sc, over, keep=keep, threads=threads, first_index=int(first),
                                   controller=functools.partial(_refuse, e))
                b.invalid.update((int(i), str(e)) for i in np.flatnonzero(b.status == LAW_ERROR))
        for i, name in enumerate(names):
            metrics[c, :, i] = b.metrics[name]
        for i, name in enumerate(STEP_COLUMNS):
            step[c, :, i] = b.metrics[name]
        for i, why in b.invalid.items():
            reasons[c, i] = why
        if trajectories:
            t = b.t
            for s in signals:
                v = model.signal(b.trajectories, s)
                traj.setdefault(s, np.empty((len(scenarios), m, len(t))))[c] = v
    # what ran this chunk (a Dask worker's CPU may differ from the client's); not in the hash
    return {"first": first, "metrics": metrics, "t": t, "traj": traj, "reasons": reasons, "step": step,
            "build": build_info()}


def _refuse(error: LawError, t: float, meas: Any, ref: Any, state: Any) -> Any:
    raise error


def _offset_progress(report: Callable[[int], None], base: int, done: int) -> None:
    report(base + done)


def _worker_threads() -> int | None:
    try:
        from distributed import get_worker
        w = get_worker()
    except (ImportError, ValueError):
        return None
    st = getattr(w, "state", None)
    return int(getattr(st, "nthreads", None) or getattr(w, "nthreads", 1) or 1)


_CHUNK_RE = re.compile(r"^rows-(\d{9})-(\d{9})\.parquet$")


def _chunk_name(a: int, b: int, ext: str) -> str:
    return f"{'rows' if ext == 'parquet' else 'traj'}-{a:09d}-{b:09d}.{ext}"


def _chunk_frame(spec: StudySpec, first: int, values: np.ndarray, metrics: np.ndarray,
                 reasons: np.ndarray | None = None, step: np.ndarray | None = None) -> Any:
    """Rows of one chunk, sample-major: (sample, controller) for each sample, each controller."""
    import pandas as pd
    C, m, _ = metrics.shape
    cols: dict[str, Any] = {"sample": np.repeat(np.arange(first, first + m, dtype=np.int64), C),
                            "controller": np.tile(np.array(spec.controllers, dtype=object), m)}
    for j, k in enumerate(spec.keys):
        cols[k] = np.repeat(values[:, j], C)
    flat = metrics.transpose(1, 0, 2).reshape(m * C, -1)
    for i, name in enumerate(spec.metric_names):
        cols[name] = flat[:, i].astype(np.int64) if name == "status" else flat[:, i]
    cols["reason"] = (np.full(m * C, "", dtype=object) if reasons is None
                      else reasons.transpose(1, 0).reshape(m * C))
    for i, name in enumerate(STEP_COLUMNS):
        cols[name] = np.full(m * C, np.nan) if step is None else step[:, :, i].transpose(1, 0).reshape(m * C)
    df = pd.DataFrame(cols)
    df["controller"] = df["controller"].astype(str)
    return df


BUILD_KEY = b"ehpy_build"  # a chunk's schema metadata: the build_info() of what ran it


def chunk_builds(chunks: Path, done: Sequence[tuple[int, int]]) -> list[dict[str, Any]]:
    """The builds that ran the chunks ``done``: each distinct ``build_info()`` with its chunks'
    sample ranges; a chunk written before builds were recorded counts under ``{}``."""
    import pyarrow.parquet as pq
    groups: dict[str, dict[str, Any]] = {}
    for a, b in done:
        meta = pq.read_schema(chunks / _chunk_name(a, b, "parquet")).metadata or {}
        try:
            info = json.loads(meta[BUILD_KEY])
        except (KeyError, ValueError):
            info = {}
        key = json.dumps(info, sort_keys=True)
        groups.setdefault(key, {"build": info, "chunks": []})["chunks"].append([a, b])
    return list(groups.values())


def _write_npz(path: Path, arrays: Mapping[str, Any]) -> None:
    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    atomic_write(path, write)


@contextlib.contextmanager
def _sigint_deferred() -> Iterator[None]:
    """Holds Ctrl-C while a finished chunk is written (milliseconds), then raises it, so what
    finished is on disk. Only in the main thread with Python's default handler."""
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield
        return
    hit: list[Any] = []
    old = signal.signal(signal.SIGINT, lambda *a: hit.append(a))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
    if hit:
        raise KeyboardInterrupt


def _write_chunk(spec: StudySpec, chunks: Path, res: Mapping[str, Any], values: np.ndarray) -> None:
    with _sigint_deferred():
        _write_chunk_files(spec, chunks, res, values)


def _write_chunk_files(spec: StudySpec, chunks: Path, res: Mapping[str, Any], values: np.ndarray) -> None:
    first = int(res["first"])
    m = res["metrics"].shape[1]
    if spec.keep == "trajectories":
        arrays = {"t": res["t"]}
        for s, a in res["traj"].items():
            arrays[s] = a.transpose(1, 0, 2).reshape(m * len(spec.controllers), -1)
        _write_npz(chunks / _chunk_name(first, first + m, "npz"), arrays)
    df = _chunk_frame(spec, first, values, res["metrics"], res.get("reasons"), res.get("step"))
    atomic_write(chunks / _chunk_name(first, first + m, "parquet"),
                 lambda tmp: _write_rows(tmp, df, res.get("build")))


def _write_rows(path: str, df: Any, build: Mapping[str, Any] | None) -> None:
    """A chunk's rows, with the build that ran them in the file's metadata (one file, so a
    chunk and its record land together)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    table = pa.Table.from_pandas(df, preserve_index=False)
    if build is not None:
        meta = {**(table.schema.metadata or {}), BUILD_KEY: json.dumps(dict(build), sort_keys=True).encode()}
        table = table.replace_schema_metadata(meta)
    pq.write_table(table, path)


def _done_ranges(chunks: Path, n: int, keep: str) -> list[tuple[int, int]]:
    done = []
    if chunks.is_dir():
        for p in chunks.iterdir():
            mt = _CHUNK_RE.match(p.name)
            if not mt:
                continue
            a, b = int(mt.group(1)), int(mt.group(2))
            if not (0 <= a < b <= n) or (keep == "trajectories" and not (chunks / _chunk_name(a, b, "npz")).is_file()):
                continue
            done.append((a, b))
    done.sort()
    out: list[tuple[int, int]] = []
    for a, b in done:  # overlapping leftovers (never written by one study) are ignored
        if not out or a >= out[-1][1]:
            out.append((a, b))
    return out


def _pending(done: Sequence[tuple[int, int]], n: int, chunk: int) -> list[tuple[int, int]]:
    """Chunks still to run: the gaps of [0, n), cut at multiples of `chunk`."""
    todo, pos = [], 0
    for a, b in list(done) + [(n, n)]:
        s = pos
        while s < a:
            e = min(a, (s // chunk + 1) * chunk)
            todo.append((s, e))
            s = e
        pos = max(pos, b)
    return todo


def _combine(spec: StudySpec, chunks: Path, paths: StudyPaths) -> Any:
    import pandas as pd
    done = _done_ranges(chunks, spec.n, spec.keep)
    pos = 0
    for a, b in done:
        if a != pos:
            break
        pos = b
    if pos != spec.n:
        raise RuntimeError(f"{chunks}: chunks do not cover samples 0..{spec.n}")
    frames = [pd.read_parquet(chunks / _chunk_name(a, b, "parquet")) for a, b in done]
    for f in frames:
        if "reason" not in f:  # a chunk written before runs carried their reason
            f["reason"] = ""
        for name in STEP_COLUMNS:  # or their step-size verdict: not assessed
            if name not in f:
                f[name] = np.nan
    df = pd.concat(frames, ignore_index=True)
    atomic_write(paths.metrics, lambda tmp: write_metrics(tmp, df))
    if spec.keep == "trajectories":
        _combine_traj(spec, chunks, done, paths.dir / "trajectories.npz", df)
    return df


def write_metrics(path: str, df: Any) -> None:
    """metrics.parquet with each column's unit and long name: in the field metadata (``unit``,
    ``long_name``) and, for the whole table, as JSON under the schema metadata key ``ehpy``."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    from ..result import _table_attrs
    attrs = _table_attrs([str(c) for c in df.columns])
    table = pa.Table.from_pandas(df, preserve_index=False)
    fields = []
    for f in table.schema:
        if f.name in attrs["units"]:
            f = f.with_metadata({b"unit": attrs["units"][f.name].encode(),
                                 b"long_name": attrs["long_names"][f.name].encode()})
        fields.append(f)
    meta = {**(table.schema.metadata or {}), b"ehpy": json.dumps(attrs).encode()}
    table = pa.Table.from_arrays(table.columns, schema=pa.schema(fields, metadata=meta))
    pq.write_table(table, path)


def _combine_traj(spec: StudySpec, chunks: Path, done: Sequence[tuple[int, int]], path: Path, df: Any) -> None:
    """trajectories.npz: t, sample, controller and each signal (rows × T), one signal in memory at a time."""
    import zipfile
    files = [chunks / _chunk_name(a, b, "npz") for a, b in done]
    with np.load(files[0]) as z:
        t = z["t"]

    def write(tmp: str) -> None:
        with zipfile.ZipFile(tmp, mode="w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            def put(name: str, arr: np.ndarray) -> None:
                with zf.open(name + ".npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.ascontiguousarray(arr), allow_pickle=False)
            put("t", t)
            put("sample", df["sample"].to_numpy())
            put("controller", df["controller"].to_numpy().astype(str))
            for s in spec.signals:
                parts = []
                for p in files:
                    with np.load(p) as z:
                        parts.append(z[s])
                put(s, np.concatenate(parts, axis=0))
    atomic_write(path, write)
