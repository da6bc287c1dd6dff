"""Monte-Carlo robustness studies (docs/studies.md): a study file, sampling, chunked runs, resume, Dask.

The package, in the order a study flows: :mod:`.spec` (the file, validated), :mod:`.distributions`
and :mod:`.sampling` (the values), :mod:`.chunks` (runs of a sample range, their files),
:mod:`.executors` (here or on Dask), :mod:`.resume` (the output directory and manifest),
:mod:`.runner` (:func:`run_study`), :mod:`.summary` (summary.md), :mod:`.cli` (``ehpy montecarlo``).
Beyond sampling: :mod:`.sensitivity` (``[sensitivity]``), :mod:`.tuning` (``ehpy tune``),
:mod:`.worst_case` (``ehpy worst-case``) and :mod:`.reliability` (``[reliability]``, rare failures).

A study file (TOML)::

    scenario = "paper"          # built-in scenario name, or a file path relative to the study file
    n = 200                     # samples; every sample runs under every controller (paired)
    seed = 42                   # one seed for everything: the sampler and each sample's noise seed
    sampler = "lhs"             # "random" | "lhs" | "sobol" (scrambled, seeded)
    controllers = ["backstepping-dob", "backstepping"]   # default: the scenario's controller.kind
    chunk_size = 64             # samples per chunk (written to disk, resumable); default 128

    [set]                       # fixed changes; "plant.m" keeps the controller's model nominal,
    "sim.t_end" = 1.0           # "controller.model.m" moves the model, "plant+model.m" both (docs/keys.md)

    [vary]                      # numeric scenario keys, each mapped from the unit cube by its inverse CDF
    "plant.beta_e" = { dist = "uniform", rel = 0.3 }              # nominal ± 30 % (nominal after [set])
    "plant.m"      = { dist = "uniform", low = 5.0, high = 30.0 }
    "plant.ctl"    = { dist = "loguniform", low = 1e-14, high = 3e-13 }
    "disturbance.amplitude" = { dist = "normal", mean = 100.0, std = 30.0 }
    "plant.kv"     = { dist = "lognormal", median = 1.33e-5, sigma = 0.1 }   # or mu = mean of ln x
    "controller.k1" = { dist = "choice", values = [250.0, 350.0, 450.0] }  # optional weights = [...]

    [output]
    keep = "metrics"            # or "trajectories" (decimated, DIR/trajectories.npz)
    stride = 20                 # trajectories: keep every stride-th saved sample (default: ≤ 1001 points)
    signals = ["e", "u"]        # trajectories: signals kept ("e" always)
    envelope = 64               # keep = "metrics": samples re-run with e(t) for the envelope plot; 0 = none
    plots = true

Distributions: ``uniform`` (low, high) or (rel: nominal·(1 ± rel)); ``normal`` (mean, std; mean
defaults to the nominal, ``rel`` gives std = rel·|mean|); ``lognormal`` (sigma of ln x and either
``mu`` = mean of ln x or ``median`` = exp(mu)); ``loguniform`` (0 < low < high); ``choice``
(values, optional weights). ``normal`` and ``lognormal`` take optional ``low``/``high`` to
truncate. Varied values are checked against the key's allowed range before anything runs; an
unbounded distribution must put less than 1e-6 of its mass outside it (truncate it otherwise).
The scenario's ``noise.seed`` is replaced per sample by a seed derived from (study seed, sample),
the same for every controller.

Keys that change the time grid (``sim.*``, ``controller.levant_order``) may vary only with
``keep = "metrics"``, and then there is no envelope plot. Integer keys vary by ``choice`` only.

A circuit scenario (``model = "circuit"``, e.g. ``hydcyl4``) runs the same way with the keys of
its batch (:func:`ehpy.models.circuit.batch_keys`: ``pump.c2``, ``pump.q_scale``, ``valve.cd``,
``cylinder[2].k``, ``cylinder[4].beta``, ``rod.m``, ``sim.t_skip``, …; nominals from the
resolved scenario, so ``cylinder[i].cd`` without its own value has the ``[valve]`` one);
``[set]`` takes the same keys as :meth:`ehpy.Scenario.replace`. There is no controller (no
``controllers`` key, and the ``controller`` column reads ``"circuit"``) and no noise. Signals
(``[output] signals``) are ``p1``, ``q_pump`` and per cylinder ``x_1``, ``p3_2``, …; the envelope
shows p1(t) and x_1(t) (with a rod z(t)), ``summary.md`` the circuit metrics without a paired
comparison, ``ecdf.png`` and ``scatter.png`` max_p1 and max_x_1 (max_z).

Output in DIR: ``metrics.parquet`` (one row per sample × controller, sample-major: ``sample``,
``controller``, each varied key, every metric of docs/metrics.md), ``summary.md`` (per controller
p5/p50/p95 of every metric over the successful runs, failure counts by status, and each other
controller paired against the first: median and p95 of metric(B)/metric(A) per sample and the
fraction of samples where A is better), ``envelope.png`` (percentile bands of e(t): from all runs
with ``keep = "trajectories"``, else from the first ``envelope`` samples re-run with trajectories,
cached in ``envelope.npz``), ``ecdf.png`` (rmse_e and max_abs_e), ``scatter.png`` (rmse_e against
each varied key), ``trajectories.npz`` (``keep = "trajectories"``: t, sample, controller and each
kept signal as rows × time), ``study.json`` (manifest with a hash of everything that decides the
numbers, so ``resume`` refuses a different study) and, while running, ``chunks/`` (one
``rows-FIRST-END.parquet`` per finished chunk of samples, written under a temporary name and
renamed; a resume runs the missing sample ranges, with any chunk size; removed when complete).
"""

from __future__ import annotations

from . import chunks
from .chunks import DEFAULT_CHUNK, run_chunk
from .cli import add_montecarlo_parser, cmd_montecarlo
from .distributions import DIST_KEYS, INTEGER_KEYS, MASS_OUTSIDE, Dist
from .executors import DaskExecutor, LocalExecutor
from .resume import StudyPaths, default_out
from .runner import Study, run_study
from .sampling import SAMPLERS, noise_seeds, sample_unit
from .spec import (
    CONTROLLERS,
    DEFAULT_ENVELOPE,
    DEFAULT_POINTS,
    FORMAT,
    KEEP,
    OUTPUT_KEYS,
    TOP_KEYS,
    StudySpec,
    builtin_study_names,
    envelope_signals,
    load_study,
)
from .summary import CIRCUIT_STATUS_NAMES, STATUS_NAMES, SUMMARY_METRICS, summarize

__all__ = [
    "CIRCUIT_STATUS_NAMES", "CONTROLLERS", "DEFAULT_CHUNK", "DEFAULT_ENVELOPE", "DEFAULT_POINTS", "DIST_KEYS", "FORMAT",
    "INTEGER_KEYS", "KEEP", "MASS_OUTSIDE", "OUTPUT_KEYS", "SAMPLERS", "STATUS_NAMES", "SUMMARY_METRICS", "TOP_KEYS",
    "DaskExecutor", "Dist", "LocalExecutor", "Study", "StudyPaths", "StudySpec", "add_montecarlo_parser",
    "builtin_study_names", "chunks", "cmd_montecarlo", "default_out", "envelope_signals", "load_study", "noise_seeds",
    "run_chunk", "run_study", "sample_unit", "summarize",
]
