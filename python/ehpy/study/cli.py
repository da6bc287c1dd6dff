"""``ehpy montecarlo``: the command-line entry of a study."""

from __future__ import annotations

import argparse
from typing import Any

from .._toml import parse_value
from ..errors import ScenarioError
from .resume import default_out
from .runner import run_study
from .spec import builtin_study_names, load_study


def add_montecarlo_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Adds ``montecarlo STUDY.toml [--out DIR] [--threads N] [--scheduler ADDRESS] [--resume]
    [--chunk-size N]`` to an argparse subparsers object."""
    p = subparsers.add_parser(
        "montecarlo", help="run a Monte-Carlo study (docs/studies.md)",
        description="Runs a Monte-Carlo study file (or a built-in study: " + ", ".join(builtin_study_names())
        + ") and writes metrics.parquet, summary.md and plots to DIR.")
    p.add_argument("study", metavar="STUDY.toml", help="study file or built-in study name")
    p.add_argument("--out", metavar="DIR", help="output directory (default ehpy-results/montecarlo-NAME)")
    p.add_argument("--threads", type=int, metavar="N", help="threads (default: all cores; with --scheduler: "
                   "each worker's own)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run the chunks on a Dask distributed scheduler")
    p.add_argument("--resume", action="store_true", help="complete an interrupted study in DIR")
    p.add_argument("--chunk-size", type=int, metavar="N", dest="chunk_size", help="samples per chunk")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="a scenario key over the study's [set] (repeatable), e.g. --set sim.t_end=0.3")
    p.add_argument("--n", type=int, metavar="N", help="samples, over the study's n")
    p.set_defaults(func=cmd_montecarlo)
    return p


def cmd_montecarlo(args: argparse.Namespace) -> int:
    """Runs ``ehpy montecarlo``; ScenarioError and KeyboardInterrupt propagate to main()."""
    changes: dict[str, Any] = {}
    for item in args.set or []:
        if "=" not in item:
            raise ScenarioError("--set", item, item, "must be KEY=VALUE, e.g. sim.t_end=0.3")
        k, v = item.split("=", 1)
        changes[k.strip()] = parse_value(v.strip())
    if args.n is not None:
        if args.n < 1:
            raise ScenarioError("--n", "n", args.n, "must be an integer >= 1")
        changes["n"] = args.n
    spec = load_study(args.study, changes=changes)
    st = run_study(spec, out=args.out or default_out(spec), client=args.scheduler, progress=True, threads=args.threads,
                   resume=args.resume, chunk_size=args.chunk_size)
    if spec.reliability is not None:
        from .reliability import print_summary
        return print_summary(st, args.resume)
    if args.resume and not st.runs_this_call:
        print(f"{st.spec.name}: already complete in {st.out.dir}; nothing to run (summary and plots redrawn)")
    rate = st.runs_this_call / st.elapsed if st.elapsed > 0 else float("nan")
    print(f"{st.spec.name}: {st.spec.n_runs} runs ({st.runs_this_call} run now) in {st.elapsed:.1f} s"
          + (f", {rate:.0f} runs/s" if st.runs_this_call else ""))
    failed = int((st.metrics["status"] != 0).sum())
    print(f"failed runs: {failed} of {len(st.metrics)}")
    print(f"metrics:  {st.out.metrics}")
    print(f"summary:  {st.out.summary}")
    if st.out.trajectories:
        print(f"trajectories: {st.out.trajectories}")
    for p in st.out.plots:
        print(f"plot:     {p}")
    if failed:
        import sys
        print(f"ehpy: {failed} of {len(st.metrics)} runs failed (status not 0; see the status column of "
              f"{st.out.metrics})", file=sys.stderr)
        return 3
    return 0
