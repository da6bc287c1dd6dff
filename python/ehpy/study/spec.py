"""A study file: reading, validation and the resolved :class:`StudySpec` (everything a run needs)."""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .. import _toml
from .._core import __version__
from ..errors import ScenarioError
from ..law import is_law_spec
from ..models import Model
from ..models.base import available_bytes
from ..scenario import Scenario, builtin_names
from ..schema import did_you_mean
from .distributions import Dist, _int, _parse_dist
from .sampling import SAMPLERS, sample_unit

CONTROLLERS = ("backstepping-dob", "backstepping-dob2", "backstepping", "pid", "none")
# "backstepping-dob2": the paper's controller with DOB 2 on (controller.l3 of the scenario, or
# DOB2_L3 where the scenario leaves it off)
DOB2_L3 = 300.0


KEEP = ("metrics", "trajectories")


DEFAULT_ENVELOPE = 64


DEFAULT_POINTS = 1000          # default trajectory stride keeps at most this many intervals




TOP_KEYS = ("scenario", "n", "seed", "sampler", "controllers", "chunk_size", "set", "vary", "output",
            "sensitivity", "tune", "worst_case", "reliability")


OUTPUT_KEYS = ("keep", "stride", "signals", "envelope", "plots")


_BYTES = 8                     # float64
SAMPLE_COPIES = 4              # the unit samples, the values and their copies on the way to the core
KEPT_SIGNAL_SHARE = 0.5        # one kept signal of all runs may fill at most this share of free memory


FORMAT = "ehpy-study/1"


def builtin_study_names() -> list[str]:
    files = resources.files("ehpy").joinpath("studies")
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def _flatten(d: Mapping[str, Any], prefix: str, is_leaf: Callable[[Any], bool]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict) and not is_leaf(v):
            out.update(_flatten(v, key, is_leaf))
        else:
            out[key] = v
    return out


def envelope_signals(sc: Scenario) -> list[str]:
    """Signals of the envelope plot, always kept: e for the servo; p1 and the first cylinder's
    x (the rod's z) for a circuit."""
    return sc.model_impl.envelope_signals(sc.resolved)


@dataclass
class StudySpec:
    """A validated study: everything needed to run it, resolved."""

    source: str
    name: str
    scenario: Scenario
    scenario_label: str
    n: int
    seed: int
    sampler: str
    controllers: list[str]
    vary: list[Dist]
    fixed: dict[str, Any]
    keep: str
    stride: int
    signals: list[str]
    envelope: int
    plots: bool
    chunk_size: int | None
    scenarios: dict[str, Scenario] = field(default_factory=dict)
    laws: dict[str, str] = field(default_factory=dict)   # controller -> law marker (see _law_marker)
    sensitivity: Any = None     # study.sensitivity.Design: its design replaces the sampler
    tune: Any = None            # the raw [tune] table, read by study.tuning
    from_fit: Any = None        # study.from_fit.FitDraw: [vary] from_fit, drawn jointly
    worst_case: Any = None      # the raw [worst_case] table, read by study.worst_case
    reliability: Any = None     # study.reliability.Method: the rare-event estimate replaces the sampler
    _hash: str = ""

    @property
    def model(self) -> Model:
        return self.scenario.model_impl

    @property
    def circuit(self) -> bool:
        """Kept for callers of the old attribute; the package itself asks :attr:`model`."""
        return self.model.noun == "circuit"

    @property
    def metric_names(self) -> list[str]:
        """The metric columns, in the core's order."""
        return self.model.metric_names(self.scenario.resolved)

    @property
    def envelope_signals(self) -> list[str]:
        return envelope_signals(self.scenario)

    @property
    def keys(self) -> list[str]:
        return [d.key for d in self.vary]

    @property
    def n_runs(self) -> int:
        return self.n * len(self.controllers)

    @property
    def grid_varied(self) -> bool:
        return any(self.model.changes_grid(k) for k in self.keys)

    @property
    def noisy(self) -> bool:
        if not self.model.noisy:
            return False
        return self.scenario.get("noise.position_std") > 0 or "noise.position_std" in self.keys

    def run_texts(self, trajectories: bool) -> list[str]:
        """Scenario TOML per controller, as run (with trajectories: save_every × stride)."""
        out = []
        for c in self.controllers:
            sc = self.scenarios[c]
            if trajectories and self.stride > 1:
                sc = sc.replace(**{"sim.save_every": int(sc.get("sim.save_every")) * self.stride})
            # a Python law travels with its scenario text (to a Dask worker too), as a first line
            out.append((self.laws[c] + "\n" if c in self.laws else "") + sc.to_toml())
        return out

    def unit_samples(self) -> np.ndarray:
        if self.sensitivity is not None:
            return self.sensitivity.unit_design()
        return sample_unit(self.sampler, self.n, len(self.vary), self.seed)

    def samples(self) -> np.ndarray:
        """The (n, d) parameter values, sample by sample."""
        return self.values_from_unit(self.unit_samples(), self.seed)

    def values_from_unit(self, u: np.ndarray, seed: int) -> np.ndarray:
        """(n, d) values of the [vary] keys from (n, d) points of the unit cube: each key by its
        inverse CDF, the keys of ``from_fit`` jointly (``seed`` fixes the draws that replace
        those outside the bounds)."""
        if not self.vary:
            return np.zeros((len(u), 0))
        cols = [d.ppf(u[:, j]) if d.dist != "fit" else u[:, j] for j, d in enumerate(self.vary)]
        out = np.column_stack(cols).astype(np.float64)
        if self.from_fit is not None:
            idx = [j for j, d in enumerate(self.vary) if d.dist == "fit"]
            out[:, idx] = self.from_fit.draw(u[:, idx], seed)
        return out

    def identity(self) -> dict[str, Any]:
        """Everything that decides the numbers (hashed into the manifest)."""
        return {"format": FORMAT, "ehpy": __version__, "n": self.n, "seed": self.seed, "sampler": self.sampler,
                "controllers": self.controllers, "vary": [d.to_json() for d in self.vary], "keep": self.keep,
                "stride": self.stride if self.keep == "trajectories" else None,
                "signals": self.signals if self.keep == "trajectories" else None,
                "scenarios": self.run_texts(self.keep == "trajectories"),
                **({"sensitivity": self.sensitivity.identity()} if self.sensitivity is not None else {}),
                **({"reliability": self.reliability.identity()} if self.reliability is not None else {})}

    def hash(self) -> str:
        if not self._hash:
            text = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"))
            self._hash = hashlib.sha256(text.encode()).hexdigest()
        return self._hash


def load_study(study: str | os.PathLike | Mapping[str, Any] | StudySpec, source: str | None = None,
               changes: Mapping[str, Any] | None = None) -> StudySpec:
    """Reads and validates a study: a file path, a built-in study name, or a dict of its contents.

    ``changes`` (``ehpy montecarlo --set``) are dotted scenario keys added to the study's
    ``[set]`` table, over what it sets, and ``n`` for the number of samples; the study is then
    read as if its file said so (its hash too, so a resume must give the same changes)."""
    if isinstance(study, StudySpec):
        if changes:
            raise ScenarioError(study.source, "", "", "changes apply to a study file or name, not a read study")
        return study
    base_dir = Path.cwd()
    name = "study"
    if isinstance(study, Mapping):
        raw = dict(study)
        source = source or "<study>"
    else:
        arg = os.fspath(study)
        p = Path(arg)
        if p.is_file():
            source, base_dir, name = source or arg, p.resolve().parent, p.stem
            try:
                text = p.read_text()
            except (OSError, UnicodeDecodeError) as e:
                raise ScenarioError(arg, "", "", f"cannot read: {e}") from None
        elif not arg.endswith(".toml") and arg in builtin_study_names():
            source, name = source or f"builtin:{arg}", arg
            text = resources.files("ehpy").joinpath("studies", f"{arg}.toml").read_text()
        else:
            raise ScenarioError(arg, "", "", "no such study file" + ("" if arg.endswith(".toml") else
                                "; built-in studies: " + ", ".join(builtin_study_names())))
        try:
            raw = _toml.loads(text)
        except _toml.TOMLDecodeError as e:
            raise ScenarioError(source, "", "", f"TOML syntax error: {e}") from None
    if changes:
        raw = dict(raw)
        setv = raw.get("set", {})
        fixed = _flatten(setv, "", lambda v: "t" in v) if isinstance(setv, dict) else setv
        for k, v in changes.items():
            if k == "n":
                raw["n"] = v
            elif isinstance(fixed, dict):
                fixed[k] = v
        raw["set"] = fixed
    return _parse_study(raw, source, base_dir, name)


def _law_marker(source: str, base_dir: Path, c: str, sc: Scenario) -> str:
    """Checks a Python law named by a study (it loads, the scenario has a control period) and
    returns the line its runs carry: the file (absolute), the name and the file's hash, so that
    a changed law never resumes an old study."""
    from ..law import LAW_MARKER, load_law
    path, _, attr = c.rpartition(":")
    full = Path(path) if Path(path).is_absolute() else base_dir / path
    if not sc.get("sim.control_period") > 0:
        raise ScenarioError(source, "controllers", c, "a law written in Python runs at the control period: "
                            "set sim.control_period > 0 in the scenario or in [set]")
    try:
        load_law(os.fspath(full) + ":" + attr, None, source)
    except ScenarioError as e:  # the controller as the study file writes it
        raise ScenarioError(source, "controllers", c, e.allowed) from None
    digest = hashlib.sha256(full.read_bytes()).hexdigest()[:16]
    return f"{LAW_MARKER}{full.resolve()}:{attr} {digest}"


def _parse_study(raw: Mapping[str, Any], source: str, base_dir: Path, name: str) -> StudySpec:
    for k in raw:
        if k not in TOP_KEYS:
            raise ScenarioError(source, k, raw[k], "unknown key; allowed: " + ", ".join(TOP_KEYS))
    # scenario
    if "scenario" not in raw:
        # an empty (or comment-only) file would otherwise run a default study of the paper
        what = "the file is empty" if not raw else "the file sets " + ", ".join(raw)
        raise ScenarioError(source, "", "", f"missing key scenario: a study names its scenario, e.g. scenario = "
                            f"\"paper\" (a built-in name) or a file path ({what}; docs/studies.md)")
    sarg = raw["scenario"]
    if not isinstance(sarg, str) or not sarg:
        raise ScenarioError(source, "scenario", sarg, "must be a built-in scenario name or a file path")
    cand = Path(sarg) if Path(sarg).is_absolute() else base_dir / sarg
    if cand.is_file() or Path(sarg).suffix or "/" in sarg:
        if not cand.is_file():
            raise ScenarioError(source, "scenario", sarg, f"no such scenario file ({cand})")
        sc = Scenario.load(cand)
        label = str(cand)
    else:
        if sarg not in builtin_names():
            raise ScenarioError(source, "scenario", sarg, "no such file or built-in scenario; built-in: "
                                + ", ".join(builtin_names()))
        sc = Scenario.builtin(sarg)
        label = f"builtin:{sarg}"
    model = sc.model_impl
    # fixed changes
    setv = raw.get("set", {})
    if not isinstance(setv, dict):
        raise ScenarioError(source, "set", setv, "must be a table of dotted scenario keys")
    fixed = _flatten(setv, "", lambda v: "t" in v)
    if fixed:
        # the rule of every change (docs/keys.md): the controller keeps its nominal model
        base = copy.deepcopy(sc.raw)
        model.pin(base, sc.resolved)
        sc = Scenario(sc.edited(base, fixed, f"{source} [set]"), f"{source} [set]")
        label += " + [set] " + ", ".join(f"{k} = {v!r}" for k, v in fixed.items())
    n = _int(source, "n", raw.get("n", 100), 1)
    seed = _int(source, "seed", raw.get("seed", 0), 0, 2 ** 63)
    sampler = raw.get("sampler", "random")
    if sampler not in SAMPLERS:
        raise ScenarioError(source, "sampler", sampler, "must be one of " + ", ".join(f'"{s}"' for s in SAMPLERS))
    if not model.has_controller and "controllers" in raw:
        raise ScenarioError(source, "controllers", raw["controllers"], f"a {model.name} scenario has no "
                            "controller; remove controllers")
    # a study without a controller runs one "controller" named after the model, so that its table
    # has the servo study's columns and every per-controller step (chunks, bands, plots) applies as is
    ctl = raw.get("controllers", model.default_controllers(sc.resolved))
    if isinstance(ctl, str):
        ctl = [ctl]
    if not isinstance(ctl, list) or not ctl or not all(isinstance(c, str) for c in ctl):
        raise ScenarioError(source, "controllers", ctl, "must be a non-empty list of: " + ", ".join(CONTROLLERS))
    laws: dict[str, str] = {}
    for c in (ctl if model.has_controller else []):
        if is_law_spec(c):
            laws[c] = _law_marker(source, base_dir, c, sc)
        elif c not in CONTROLLERS:
            raise ScenarioError(source, "controllers", c, "must be one of " + ", ".join(f'"{x}"' for x in CONTROLLERS)
                                + ', or a law written in Python, "path/to/laws.py:Name"')
    if len(set(ctl)) != len(ctl):
        raise ScenarioError(source, "controllers", ctl, "must not repeat a controller")
    chunk = raw.get("chunk_size")
    chunk = None if chunk is None else _int(source, "chunk_size", chunk, 1)
    # output
    out = raw.get("output", {})
    if not isinstance(out, dict):
        raise ScenarioError(source, "output", out, "must be a table")
    for k in out:
        if k not in OUTPUT_KEYS:
            raise ScenarioError(source, f"output.{k}", out[k], "unknown key; allowed: " + ", ".join(OUTPUT_KEYS))
    keep = out.get("keep", "metrics")
    if keep not in KEEP:
        raise ScenarioError(source, "output.keep", keep, 'must be "metrics" or "trajectories"')
    saved = round(sc.get("sim.t_end") / sc.get("sim.dt")) // int(sc.get("sim.save_every"))
    stride = _int(source, "output.stride", out.get("stride", max(1, math.ceil(saved / DEFAULT_POINTS))), 1)
    all_signals = model.signal_names(sc.resolved)
    first = envelope_signals(sc)
    sig = out.get("signals", model.study_signals(sc.resolved))
    if not isinstance(sig, list) or not all(isinstance(s, str) for s in sig):
        raise ScenarioError(source, "output.signals", sig, "must be a list of: " + ", ".join(all_signals))
    for s in sig:
        if s not in all_signals:
            raise ScenarioError(source, "output.signals", s, "no such signal; signals: " + ", ".join(all_signals))
    signals = first + [s for s in dict.fromkeys(sig) if s not in first]
    envelope = _int(source, "output.envelope", out.get("envelope", DEFAULT_ENVELOPE), 0)
    plots = out.get("plots", True)
    if not isinstance(plots, bool):
        raise ScenarioError(source, "output.plots", plots, "must be true or false")
    # varied keys
    vary_raw = raw.get("vary", {})
    if not isinstance(vary_raw, dict):
        raise ScenarioError(source, "vary", vary_raw, "must be a table of dotted scenario keys")
    flat = _flatten(vary_raw, "", lambda v: "dist" in v)
    from_fit_arg = flat.pop("from_fit", None)
    numeric = set(model.batch_keys(sc.resolved))
    listed = [k for k in model.batch_keys(sc.resolved) if k != "noise.seed"]
    vary = []
    for key, spec in flat.items():
        if key not in numeric:
            raise ScenarioError(source, f'vary."{key}"', spec, f"not a numeric {model.noun} key"
                                + (did_you_mean(key, listed) or ";") + " numeric keys: " + ", ".join(listed))
        if key == "noise.seed":
            raise ScenarioError(source, f'vary."{key}"', spec, "the study sets noise.seed per sample "
                                "(from the study seed); vary another key")
        if key in fixed:
            raise ScenarioError(source, f'vary."{key}"', spec, "is also fixed in [set]; keep one")
        if keep == "trajectories" and model.changes_grid(key):
            raise ScenarioError(source, f'vary."{key}"', spec, 'changes the time grid, so it can only vary '
                                'with [output] keep = "metrics"')
        vary.append(_parse_dist(source, key, spec, sc))
    joint = None
    if from_fit_arg is not None:
        from .from_fit import load_from_fit
        if "sensitivity" in raw:
            raise ScenarioError(source, "vary.from_fit", from_fit_arg, "[sensitivity] needs independent keys, and "
                                "from_fit draws its keys jointly (correlated); vary them one by one instead")
        joint = load_from_fit(source, base_dir, from_fit_arg, sc, set(flat) | set(fixed))
        vary.extend(joint.dists())
    spec_ = StudySpec(source=source, name=name, scenario=sc, scenario_label=label, n=n, seed=seed, sampler=sampler,
                      controllers=list(ctl), vary=vary, fixed=fixed, keep=keep, stride=stride, signals=signals,
                      envelope=envelope, plots=plots, chunk_size=chunk, from_fit=joint)
    for c in ctl:
        if model.has_controller and c == "backstepping-dob2":
            l3 = sc.get("controller.l3") or DOB2_L3
            spec_.scenarios[c] = sc.replace(**{"controller.kind": "backstepping-dob", "controller.l3": l3})
        else:
            spec_.scenarios[c] = sc.replace(**{"controller.kind": c}) if model.has_controller and c not in laws else sc
    spec_.laws = laws
    spec_.tune = raw.get("tune")
    spec_.worst_case = raw.get("worst_case")
    if "reliability" in raw:  # the estimate's own runs replace the sampler
        if "sensitivity" in raw:
            raise ScenarioError(source, "reliability", raw["reliability"], "a study has either [sensitivity] or "
                                "[reliability]; remove one")
        if joint is not None:
            # its map to standard normal space is per key; correlated keys would be drawn as independent
            raise ScenarioError(source, "vary.from_fit", from_fit_arg, "[reliability] maps independent keys to "
                                "standard normal space; vary the fitted keys one by one instead")
        from . import reliability
        reliability.attach(spec_, raw["reliability"])
    if "sensitivity" in raw:  # the method's design replaces the sampler (spec_.n becomes its rows)
        from . import sensitivity
        sensitivity.attach(spec_, raw["sensitivity"])
    if n * max(1, len(vary)) * _BYTES * SAMPLE_COPIES > available_bytes():
        raise ScenarioError(source, "n", n, "the samples alone would not fit in memory")
    if keep == "trajectories":
        t_pts = saved // stride + 1
        need = spec_.n_runs * t_pts * _BYTES
        if need > KEPT_SIGNAL_SHARE * available_bytes():
            raise ScenarioError(source, "output.stride", stride, f"one kept signal of all runs would need "
                                f"{need / 1e9:.2f} GB; raise output.stride or keep metrics")
    return spec_
