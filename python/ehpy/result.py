"""Results: one run's arrays by signal name, metrics, status and writers; a batch's table."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import status as _status

# the servo's texts, kept under the old name (a Result reads its own model's table)
STATUS_TEXT = {c: s.text for c, s in _status.SERVO.by_code.items()}


def _file_mode() -> int:
    """The mode a plain open() would give a new file (mkstemp's is owner-only)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


_FILE_MODE = _file_mode()


def atomic_write(path: str | os.PathLike[str], write: Any, suffix: str = "") -> None:
    """Writes through `write(tmp_path)` to a temporary name and renames it when complete."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or path.suffix, dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


class Result:
    """One simulated run.

    ``r.t`` is the saved time grid, ``r["x1"]`` a signal (for circuits, per-cylinder signals
    are 2-D, samples × cylinders), ``r.metrics`` the metrics of docs/metrics.md, ``r.status`` 0 when ok.
    """

    def __init__(self, t: np.ndarray, signals: Mapping[str, np.ndarray], metrics: Mapping[str, float],
                 status: int, scenario_text: str, kind: str, statuses: _status.StatusTable = _status.SERVO):
        self.t = t
        self.signals: dict[str, np.ndarray] = dict(signals)
        self.metrics: dict[str, float] = dict(metrics)
        self.status = int(status)
        self.scenario_text = scenario_text
        self.kind = kind
        self.statuses = statuses

    def __getitem__(self, name: str) -> np.ndarray:
        if name == "t":
            return self.t
        try:
            return self.signals[name]
        except KeyError:
            raise KeyError(f"no signal {name!r}; signals: {', '.join(self.signals)}") from None

    def __contains__(self, name: object) -> bool:
        return name == "t" or name in self.signals

    def __iter__(self) -> Iterator[str]:
        return iter(["t", *self.signals])

    @property
    def status_text(self) -> str:
        return self.statuses.text(self.status)

    def __repr__(self) -> str:
        return (f"Result(kind={self.kind!r}, samples={len(self.t)}, status={self.status} "
                f"({self.status_text}), signals={list(self.signals)})")

    def save(self, path: str | os.PathLike[str]) -> None:
        """Writes .npz or .mat (all signals, metrics, status, scenario) or .csv (signals as columns)."""
        p = Path(path)
        if p.suffix == ".npz":
            def write(tmp: str) -> None:
                arrays: dict[str, Any] = {"t": self.t, **self.signals}
                arrays.update({f"metric_{k}": np.float64(v) for k, v in self.metrics.items()})
                with open(tmp, "wb") as f:
                    np.savez(f, status=np.int64(self.status), scenario=np.str_(self.scenario_text), **arrays)
            atomic_write(p, write)
        elif p.suffix == ".csv":
            cols, names = [self.t], ["t"]
            for k, v in self.signals.items():
                if v.ndim == 1:
                    cols.append(v)
                    names.append(k)
                else:
                    for j in range(v.shape[1]):
                        cols.append(v[:, j])
                        names.append(f"{k}_{j + 1}")
            data = np.column_stack(cols)

            def write(tmp: str) -> None:
                np.savetxt(tmp, data, delimiter=",", header=",".join(names), comments="", fmt="%.17g")
            atomic_write(p, write)
        elif p.suffix == ".mat":
            from scipy.io import savemat
            mat: dict[str, Any] = {"t": self.t, **self.signals, "metrics": dict(self.metrics),
                                   "status": np.int64(self.status), "scenario": self.scenario_text}
            # column vectors, as MATLAB users index them (r.t(k), r.x1(k))
            atomic_write(p, lambda tmp: savemat(tmp, mat, oned_as="column", do_compression=True))
        else:
            raise ValueError(f"{path}: unknown result format {p.suffix!r}; use .npz, .csv or .mat")

    def to_xarray(self) -> Any:
        """An xarray.Dataset over time (and cylinder for circuits); needs xarray installed.

        Each variable carries ``units`` and ``long_name`` attributes; the Dataset carries the
        metrics (``metric_<name>``), ``status`` and the scenario text."""
        xr = _need("xarray", "Result.to_xarray")
        data = {}
        for k, v in self.signals.items():
            data[k] = ("t", v) if v.ndim == 1 else (("t", "cylinder"), v)
        coords: dict[str, Any] = {"t": self.t}
        if any(v.ndim == 2 for v in self.signals.values()):
            n_cyl = next(v.shape[1] for v in self.signals.values() if v.ndim == 2)
            coords["cylinder"] = np.arange(1, n_cyl + 1)
        ds = xr.Dataset(data, coords=coords)
        for name in ds.variables:
            ds[name].attrs.update(_attrs(str(name)))
        ds.attrs.update({f"metric_{k}": v for k, v in self.metrics.items()})
        ds.attrs["status"] = self.status
        ds.attrs["scenario"] = self.scenario_text
        return ds

    def to_pandas(self) -> Any:
        """The signals as a pandas DataFrame indexed by time (a per-cylinder signal ``x`` as the
        columns ``x_1``, ``x_2``, …).

        ``df.attrs`` holds ``units`` and ``long_names`` (column -> text), ``metrics``, ``status``
        and ``scenario``."""
        pd = _need("pandas", "Result.to_pandas")
        cols: dict[str, np.ndarray] = {}
        for k, v in self.signals.items():
            if v.ndim == 1:
                cols[k] = v
            else:
                cols.update({f"{k}_{j + 1}": v[:, j] for j in range(v.shape[1])})
        df = pd.DataFrame(cols, index=pd.Index(self.t, name="t"))
        df.attrs.update(_table_attrs(["t", *cols]))
        df.attrs.update({"metrics": dict(self.metrics), "status": self.status, "scenario": self.scenario_text})
        return df


class BatchResult:
    """Results of a batch: ``metrics`` (a numpy structured array, one row per run, with the
    overridden keys and every metric), ``trajectories`` (signal name → (N, T) array) when kept."""

    def __init__(self, overrides: Mapping[str, np.ndarray], metrics: np.ndarray, t: np.ndarray | None,
                 traj: np.ndarray | None, invalid: Sequence[Any], metric_names: Sequence[str], signal_names: Sequence[str]):
        n = metrics.shape[0]
        fields = [(k, "f8") for k in overrides] + [(m, "i8" if m == "status" else "f8") for m in metric_names]
        table = np.empty(n, dtype=fields)
        for k, v in overrides.items():
            table[k] = v
        for i, m in enumerate(metric_names):
            table[m] = metrics[:, i]
        self.metrics = table
        self.metric_names: tuple[str, ...] = tuple(metric_names)
        self.t = t
        self.invalid: dict[int, str] = {int(i): str(msg) for i, msg in invalid}
        self.trajectories: dict[str, np.ndarray] = (
            {name: traj[:, i, :] for i, name in enumerate(signal_names)} if traj is not None else {})

    def __len__(self) -> int:
        return len(self.metrics)

    @property
    def status(self) -> np.ndarray:
        return self.metrics["status"]

    def to_pandas(self) -> Any:
        """The metric table as a pandas DataFrame, one row per run: the overridden keys, then
        every metric. ``df.attrs`` holds ``units`` and ``long_names`` (column -> text)."""
        pd = _need("pandas", "BatchResult.to_pandas")
        df = pd.DataFrame(self.metrics)
        df.attrs.update(_table_attrs(list(df.columns)))
        return df

    def to_xarray(self) -> Any:
        """The batch as an xarray.Dataset over ``run`` (and ``t``, and ``cylinder`` for a
        circuit's per-cylinder signals): the overridden keys and the metrics per run, and the
        kept trajectories. Each variable carries ``units`` and ``long_name`` attributes, and
        ``invalid`` runs their reasons in the Dataset's attributes. Needs xarray."""
        xr = _need("xarray", "BatchResult.to_xarray")
        n = len(self.metrics)
        data: dict[str, Any] = {name: ("run", self.metrics[name]) for name in self.metrics.dtype.names}
        coords: dict[str, Any] = {"run": np.arange(n)}
        if self.t is not None and self.trajectories:
            coords["t"] = self.t
            for k, v in self.trajectories.items():
                data[k] = (("run", "t"), v) if v.ndim == 2 else (("run", "t", "cylinder"), v)
                if v.ndim == 3:
                    coords["cylinder"] = np.arange(1, v.shape[2] + 1)
        ds = xr.Dataset(data, coords=coords)
        for name in ds.variables:
            ds[name].attrs.update(_attrs(str(name)))
        ds.attrs["invalid"] = "; ".join(f"run {i}: {m}" for i, m in sorted(self.invalid.items()))
        return ds

    def __getitem__(self, name: str) -> np.ndarray:
        if name in self.metrics.dtype.names:
            return self.metrics[name]
        return self.trajectories[name]


def _need(module: str, what: str) -> Any:
    import importlib
    try:
        return importlib.import_module(module)
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(f"{what} needs {module}: pip install {module}") from e


def _attrs(name: str) -> dict[str, str]:
    """xarray attributes (CF names) of a signal, metric, key or coordinate."""
    from .units import quantity
    if name == "run":
        return {"long_name": "run index"}
    if name == "cylinder":
        return {"long_name": "cylinder number (from 1)"}
    q = quantity(name)
    return {} if q is None else {"units": q[0], "long_name": q[1]}


def _table_attrs(columns: Sequence[str]) -> dict[str, dict[str, str]]:
    """``units`` and ``long_names`` of a table's columns, for DataFrame.attrs and Parquet metadata."""
    from .units import quantity
    units, names = {}, {}
    for c in columns:
        q = quantity(str(c))
        if q is not None:
            units[str(c)], names[str(c)] = q
    return {"units": units, "long_names": names}
