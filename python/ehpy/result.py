"""Results of one run: arrays by signal name, metrics, status, and writers."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

STATUS_TEXT = {0: "ok", 1: "non-finite state", 2: "pressure left the physical range",
               3: "invalid parameters", 4: "cancelled"}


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
    are 2-D, samples × cylinders), ``r.metrics`` the metrics of SPEC §8.3, ``r.status`` 0 when ok.
    """

    def __init__(self, t: np.ndarray, signals: Mapping[str, np.ndarray], metrics: Mapping[str, float],
                 status: int, scenario_text: str, kind: str):
        self.t = t
        self.signals: dict[str, np.ndarray] = dict(signals)
        self.metrics: dict[str, float] = dict(metrics)
        self.status = int(status)
        self.scenario_text = scenario_text
        self.kind = kind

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
        return STATUS_TEXT.get(self.status, str(self.status))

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
