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
        """Writes .npz (all signals, metrics, status, scenario) or .csv (signals as columns)."""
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
        else:
            raise ValueError(f"{path}: unknown result format {p.suffix!r}; use .npz or .csv")

    def to_xarray(self) -> Any:
        """An xarray.Dataset over time (and cylinder for circuits); needs xarray installed."""
        try:
            import xarray as xr
        except ImportError as e:  # pragma: no cover - depends on the environment
            raise ImportError("Result.to_xarray needs xarray: pip install xarray") from e
        data = {}
        for k, v in self.signals.items():
            data[k] = ("t", v) if v.ndim == 1 else (("t", "cylinder"), v)
        ds = xr.Dataset(data, coords={"t": self.t})
        ds.attrs.update({f"metric_{k}": v for k, v in self.metrics.items()})
        ds.attrs["status"] = self.status
        ds.attrs["scenario"] = self.scenario_text
        return ds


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
        import pandas as pd
        return pd.DataFrame(self.metrics)

    def __getitem__(self, name: str) -> np.ndarray:
        if name in self.metrics.dtype.names:
            return self.metrics[name]
        return self.trajectories[name]
