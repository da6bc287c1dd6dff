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


def strict_json(data: Mapping[str, Any], why: Mapping[str, str], indent: int | None = 1) -> str:
    """``data`` as JSON that strict parsers read: every NaN or infinity is written ``null``, and a
    top-level ``"nulls"`` object says, per value written null (its path, list items as ``[]``:
    ``history[].gen_best``), why. The reason is that of the longest field of ``why`` the path
    starts with, else "not a finite number"; a None already in ``data`` is explained too when
    ``why`` names its field."""
    import json
    import math
    nulls: dict[str, str] = {}

    def reason(path: str, x: float) -> str:
        hits = [k for k in why if path == k or path.startswith((k + ".", k + "["))]
        return why[max(hits, key=len)] if hits else f"not a finite number ({x})"

    def clean(x: Any, path: str) -> Any:
        if isinstance(x, Mapping):
            return {k: clean(v, f"{path}.{k}" if path else str(k)) for k, v in x.items()
                    if path or k != "nulls"}  # a "nulls" read back (a resumed file) is rebuilt here
        if isinstance(x, (list, tuple, np.ndarray)):
            return [clean(v, path + "[]") for v in x]
        if isinstance(x, np.generic):
            x = x.item()
        if isinstance(x, float) and not math.isfinite(x):
            nulls.setdefault(path, reason(path, x))
            return None
        if x is None and any(path == k or path.startswith((k + ".", k + "[")) for k in why):
            nulls.setdefault(path, reason(path, math.nan))  # a null the caller wrote, for the same reason
        return x

    out = clean(data, "")
    if nulls:
        out["nulls"] = nulls
    return json.dumps(out, indent=indent, allow_nan=False)
def check_out_file(opt: str, path: str | os.PathLike[str]) -> None:
    """Refuses, before any work, an output file that could not be written: a directory, a
    place under a file, a missing folder or one where no file can be made."""
    from .errors import ScenarioError
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    why = None
    if p.is_dir():
        why = "is a directory; give a file name"
    elif not parent.exists():
        why = f"folder {parent} does not exist" if not any(q.is_file() for q in parent.parents) and not \
            parent.is_file() else f"{parent} is under a file, not a folder"
    elif not parent.is_dir():
        why = f"{parent} is a file, not a folder"
    if why:
        raise ScenarioError(opt, opt, str(path), why)
    _probe(opt, path, parent)


def check_out_dir(opt: str, path: str | os.PathLike[str]) -> None:
    """Refuses, before any work, an output folder that is a file, sits under a file or could not
    be made or written in its nearest existing folder (nothing is left behind)."""
    from .errors import ScenarioError
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ScenarioError(opt, opt, str(path), "is a file, not a folder")
    near = next(q for q in (p, *p.parents) if q.exists() or q == Path(q.anchor or "."))
    if not near.is_dir():
        raise ScenarioError(opt, opt, str(path), f"{near} is a file, not a folder")
    _probe(opt, path, near)


def _probe(opt: str, path: str | os.PathLike[str], folder: Path) -> None:
    # write permission bits say nothing for root or on procfs and read-only mounts: try it
    from .errors import ScenarioError
    try:
        fd, tmp = tempfile.mkstemp(prefix=".ehpy-probe-", dir=folder)
    except OSError as e:
        raise ScenarioError(opt, opt, str(path), f"folder {folder} is not writable ({e.strerror})") from None
    os.close(fd)
    os.unlink(tmp)


class Result:
    """One simulated run, as :func:`ehpy.simulate` returns it.

    ``r["x1"]`` is a signal on the saved grid (docs/metrics.md lists every signal with its
    unit); a circuit's per-cylinder signals are 2-D, samples × cylinders.

    Parameters
    ----------
    t : ndarray
        The saved time grid.
    signals : mapping of str to ndarray
        Each signal by name.
    metrics : mapping of str to float
        Each metric by name.
    status : int
        The run's status code.
    scenario_text : str
        The scenario of the run, every key written out (TOML).
    kind : str
        The model: ``"servo"``, ``"pump-fed"`` or ``"circuit"``.
    statuses : ehpy.status.StatusTable, optional
        The status texts of the model (default: the servo's).

    Attributes
    ----------
    t : ndarray
        The saved time grid [s].
    signals : dict of str to ndarray
        Each signal by name.
    metrics : dict of str to float
        The metrics of docs/metrics.md.
    status : int
        0 when the run finished normally (docs/status.md).
    scenario_text : str
        The scenario, every key written out.
    kind : str
        The model.

    See Also
    --------
    simulate : Returns a Result.

    Examples
    --------
    >>> r = ehpy.simulate(ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.2, "sim.t_skip": 0.1}))
    >>> r["e"].shape == r.t.shape, "x1" in r
    (True, True)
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
        """The meaning of :attr:`status` for the run's model (docs/status.md).

        Examples
        --------
        >>> r = ehpy.simulate(ehpy.Scenario.builtin("hydcyl").replace(**{"sim.t_end": 0.01}))
        >>> r.status, r.status_text
        (0, 'ok')
        """
        return self.statuses.text(self.status)

    def __repr__(self) -> str:
        return (f"Result(kind={self.kind!r}, samples={len(self.t)}, status={self.status} "
                f"({self.status_text}), signals={list(self.signals)})")

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the run to a file, by its suffix.

        ``.npz`` and ``.mat`` (MATLAB, column vectors) hold every signal, the metrics
        (``metric_<name>`` in .npz, a ``metrics`` struct in .mat), ``status`` and the scenario
        text; ``.csv`` holds the signals as columns (a per-cylinder signal ``x`` as ``x_1``, …).
        The file appears complete or not at all (written under a temporary name, then renamed).

        Parameters
        ----------
        path : str or path
            The file to write: ``.npz``, ``.csv`` or ``.mat``.

        Raises
        ------
        ValueError
            For any other suffix.

        Examples
        --------
        >>> import pathlib, tempfile
        >>> from scipy.io import loadmat
        >>> r = ehpy.simulate(ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.1, "sim.t_skip": 0.0}))
        >>> f = pathlib.Path(tempfile.mkdtemp()) / "run.mat"
        >>> r.save(f)
        >>> loadmat(f)["x1"].shape
        (1001, 1)
        """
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
        """The run as an xarray Dataset over time (and cylinder for a circuit).

        Returns
        -------
        xarray.Dataset
            One variable per signal, each with ``units`` and ``long_name`` attributes; the
            Dataset's attributes hold the metrics (``metric_<name>``), ``status`` and the
            scenario text.

        Raises
        ------
        ImportError
            When xarray is not installed (``pip install xarray``).

        Examples
        --------
        >>> r = ehpy.simulate(ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.1, "sim.t_skip": 0.0}))
        >>> ds = r.to_xarray()
        >>> ds["x3"].attrs["units"], ds.attrs["status"]
        ('Pa', 0)
        """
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
        """The signals as a pandas DataFrame indexed by time.

        Returns
        -------
        pandas.DataFrame
            One column per signal (a per-cylinder signal ``x`` as ``x_1``, ``x_2``, …), indexed
            by ``t``; ``df.attrs`` holds ``units`` and ``long_names`` (column to text),
            ``metrics``, ``status`` and ``scenario``.

        Examples
        --------
        >>> r = ehpy.simulate(ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.1, "sim.t_skip": 0.0}))
        >>> df = r.to_pandas()
        >>> df.index.name, df.attrs["units"]["x1"], df.attrs["long_names"]["x1"]
        ('t', 'm', 'piston position')
        """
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
    """The runs of a batch, as :func:`ehpy.simulate_batch` returns them.

    ``b["rmse_e"]`` is a metric (or an overridden key) over the runs, ``b["e"]`` a kept
    trajectory (N, T).

    Parameters
    ----------
    overrides : mapping of str to ndarray
        The overridden keys and their N values.
    metrics : ndarray
        (N, M): the metrics of each run, in the order of ``metric_names``.
    t : ndarray or None
        The saved time grid, when trajectories were kept.
    traj : ndarray or None
        (N, S, T): the kept signals, in the order of ``signal_names``.
    invalid : sequence of (int, str)
        The runs whose values were invalid, with the reason.
    metric_names : sequence of str
        The metric names.
    signal_names : sequence of str
        The signal names.

    Attributes
    ----------
    metrics : numpy structured array
        One row per run: the overridden keys, then every metric.
    metric_names : tuple of str
        The metric names.
    t : ndarray or None
        The saved time grid [s], when trajectories were kept.
    trajectories : dict of str to ndarray
        Signal name to (N, T) (a circuit's per-cylinder signals (N, T, cylinders)); empty when
        only metrics were kept.
    invalid : dict of int to str
        Run index to the reason its values were refused (status 3).

    See Also
    --------
    simulate_batch : Returns a BatchResult.

    Examples
    --------
    >>> import numpy as np
    >>> sc = ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.1, "sim.t_skip": 0.0})
    >>> b = ehpy.simulate_batch(sc, {"controller.k1": np.array([300.0, 400.0])}, keep="trajectories")
    >>> b["controller.k1"].tolist(), b["e"].shape
    ([300.0, 400.0], (2, 1001))
    """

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

    def add_columns(self, cols: Mapping[str, np.ndarray]) -> None:
        """Appends float columns to the table (after the metrics): the run's own step-size flag."""
        old = self.metrics
        names = [k for k in cols if k not in (old.dtype.names or ())]
        table = np.empty(len(old), dtype=old.dtype.descr + [(k, "f8") for k in names])
        for k in old.dtype.names or ():
            table[k] = old[k]
        for k, v in cols.items():
            table[k] = v
        self.metrics = table

    @property
    def status(self) -> np.ndarray:
        """The status code of each run (docs/status.md), an integer array of length N.

        Examples
        --------
        >>> import numpy as np
        >>> sc = ehpy.Scenario.builtin("hydcyl4").replace(**{"sim.t_end": 0.01})
        >>> b = ehpy.simulate_batch(sc, {"cylinder[1].k": np.array([5e4, -1.0])})
        >>> b.status.tolist(), b.invalid[1]
        ([0, 3], 'cylinder[1].k = -1.0: must be a number > 0')
        """
        return self.metrics["status"]

    def to_pandas(self) -> Any:
        """The metric table as a pandas DataFrame.

        Returns
        -------
        pandas.DataFrame
            One row per run: the overridden keys, then every metric; ``df.attrs`` holds
            ``units`` and ``long_names`` (column to text).

        Examples
        --------
        >>> import numpy as np
        >>> sc = ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.1, "sim.t_skip": 0.0})
        >>> df = ehpy.simulate_batch(sc, {"plant.m": np.array([8.0, 12.0])}).to_pandas()
        >>> list(df.columns[:2]), df.attrs["units"]["plant.m"]
        (['plant.m', 'rmse_e'], 'kg')
        """
        pd = _need("pandas", "BatchResult.to_pandas")
        df = pd.DataFrame(self.metrics)
        df.attrs.update(_table_attrs(list(df.columns)))
        return df

    def to_xarray(self) -> Any:
        """The batch as an xarray Dataset.

        Returns
        -------
        xarray.Dataset
            Over ``run`` (and ``t``, and ``cylinder`` for a circuit's per-cylinder signals):
            the overridden keys and the metrics per run, and the kept trajectories. Each
            variable carries ``units`` and ``long_name`` attributes; the attribute ``invalid``
            lists the refused runs with their reasons.

        Raises
        ------
        ImportError
            When xarray is not installed (``pip install xarray``).

        Examples
        --------
        >>> import numpy as np
        >>> sc = ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.1, "sim.t_skip": 0.0})
        >>> ds = ehpy.simulate_batch(sc, {"plant.m": np.array([8.0, 12.0])}, keep="trajectories").to_xarray()
        >>> ds["e"].dims, ds["e"].attrs["units"], ds["plant.m"].attrs["units"]
        (('run', 't'), 'm', 'kg')
        """
        xr = _need("xarray", "BatchResult.to_xarray")
        n = len(self.metrics)
        data: dict[str, Any] = {name: ("run", self.metrics[name]) for name in self.metrics.dtype.names or ()}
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
