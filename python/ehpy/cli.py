"""The ehpy command line (docs/cli.md). Exit codes: 0 ok, 2 bad input, 3 a valid run (or check) whose
outcome is not ok, 130 interrupted (129 / 143 for SIGHUP / SIGTERM), 1 a bug."""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path
from typing import Any, NoReturn

from .errors import ScenarioError
from .result import check_out_dir, check_out_file
from .status import OK

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_NOT_OK, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


def _scenario(arg: str, sets: list[str] | None = None):  # type: ignore[no-untyped-def]
    from .scenario import load_scenario_arg  # the scenario layer's, imported when a command runs
    return load_scenario_arg(arg, sets)


def cmd_simulate(args: argparse.Namespace) -> int:
    from .simulate import simulate
    for opt, allowed in (("out", (".npz", ".csv", ".mat")), ("plot", (".png", ".svg", ".pdf"))):
        p = getattr(args, opt)
        if p is not None and Path(p).suffix not in allowed:
            raise ScenarioError(f"--{opt}", f"--{opt}", p, "the file must end in " + " or ".join(allowed))
        if p is not None:
            check_out_file(f"--{opt}", p)
    sc = _scenario(args.scenario, args.set)
    from .law import LawError, is_law_spec, load_law
    law = None
    if args.controller:
        if not is_law_spec(args.controller):
            raise ScenarioError("--controller", "--controller", args.controller, 'must be "path/to/laws.py:Name" '
                                "(a law written in Python; a built-in one is --set controller.kind=...)")
        law = load_law(args.controller, None, "--controller", "--controller")
    try:
        r = simulate(sc, force=True if args.force else None, controller=law)
    except LawError as e:  # the law's own failure: the run's status 5, said in one line
        print(f"ehpy: status 5 (law_error): {e}", file=sys.stderr)
        return EXIT_NOT_OK
    if law is not None:
        from .law import law_name
        r.ehpy_law = law_name(law)  # type: ignore[attr-defined]
    print(f"{sc.source}: status {r.status} ({r.status_text}), {len(r.t)} samples")
    for line in metric_lines(r.metrics):
        print("  " + line)
    if args.out:
        _remove_stale_temporaries(args.out)
        r.save(args.out)
        print(f"wrote {args.out}")
    if args.plot:
        sc.model_impl.plot(r, args.plot, title=sc.source)
        print(f"wrote {args.plot}")
    return EXIT_OK if r.status == OK else not_ok(r.status, r.status_text, r.metrics.get("t_stop"))


def metric_lines(metrics: dict[str, float]) -> list[str]:
    """The metric list: name, value (%.4g) and unit; an estimate's error that the controller has
    no estimator for (NaN, docs/metrics.md) is left blank and said so."""
    import math

    from .models.servo import OBSERVER_METRICS
    from .units import quantity
    out = []
    for k, v in metrics.items():
        q = quantity(k)
        u = q[0] if q and q[0] != "-" else ""
        if k == "status":
            val = str(int(v))
        elif k in OBSERVER_METRICS and math.isnan(v):
            val, u = "", "(no observer: not estimated)"
        else:
            val = f"{v:.4g}"
        out.append(f"{k:20s} {val:>11s} {u}".rstrip())
    return out


def not_ok(status: int, text: str, t_stop: float | None) -> int:
    """One line on stderr for a valid run whose status is not 0; exit code 3."""
    at = f", t_stop = {t_stop:.6g} s" if t_stop is not None else ""
    print(f"ehpy: status {status} ({text}){at}", file=sys.stderr)
    return EXIT_NOT_OK


def _remove_stale_temporaries(path: str | os.PathLike[str]) -> None:
    """Removes what an earlier write of this file left when killed (kill -9): its atomic-write
    temporaries ``.NAME.XXXX.ext`` beside it."""
    p = Path(path)
    for f in p.parent.glob(f".{p.name}.*{p.suffix}"):
        try:
            f.unlink()
        except OSError:
            pass


def _first_sentence(text: str, width: int = 100, lines: int = 3) -> list[str]:
    """The first sentence of a file's leading comment block, wrapped (at most ``lines`` lines)."""
    import itertools
    import re
    import textwrap
    head = " ".join(ln.lstrip("#").strip() for ln in itertools.takewhile(lambda ln: ln.startswith("#"),
                                                                         text.splitlines()))
    m = re.search(r"[.?](?=\s+[A-Z`(]|\s*$)", head)
    out = textwrap.wrap(head[:m.end()] if m else head, width)
    return out[:lines - 1] + [textwrap.shorten(" ".join(out[lines - 1:]), width, placeholder=" …")] \
        if len(out) > lines else out


def _check_outputs(args: argparse.Namespace) -> None:
    """Every subcommand's --threads, --plot file and --out folder, checked before any work
    (simulate and montecarlo check their own files, montecarlo its folder with the study's lock,
    network its drawing)."""
    from .simulate import check_threads
    check_threads(getattr(args, "threads", None))
    if args.command in ("simulate", "montecarlo", "network"):
        return
    if getattr(args, "plot", None):
        check_out_file("--plot", args.plot)
    if getattr(args, "out", None):
        check_out_dir("--out", args.out)


def cmd_scenarios(args: argparse.Namespace) -> int:
    from importlib import resources

    from .scenario import builtin_names, builtin_text
    # listed from the package's files, not ehpy.study: this must work without pandas and pyarrow
    studies = sorted(f.name[:-5] for f in resources.files("ehpy").joinpath("studies").iterdir()
                     if f.name.endswith(".toml"))

    def study_text(name: str) -> str:
        return resources.files("ehpy").joinpath("studies", f"{name}.toml").read_text()

    if args.action == "show":
        if not args.name:
            raise ScenarioError("scenarios show", "NAME", "", "give a built-in scenario or study: "
                                + ", ".join(builtin_names() + studies))
        if args.name in studies and args.name not in builtin_names():
            if args.all:
                raise ScenarioError("scenarios show", "--all", args.name, "is for a scenario; a study file "
                                    "is shown as it is (docs/studies.md)")
            sys.stdout.write(study_text(args.name))
            return 0
        sys.stdout.write(_every_key(args.name) if args.all else builtin_text(args.name))
        return 0
    for names, text, what in ((builtin_names(), builtin_text, "scenarios (ehpy simulate NAME)"),
                              (studies, study_text, ("studies (ehpy montecarlo NAME; with [tune]: ehpy tune NAME; "
                               "ehpy worst-case NAME)"))):
        print(f"built-in {what}:")
        for name in names:
            first = _first_sentence(text(name), 100 - 21)
            print(f"  {name:18s} " + ("\n" + " " * 21).join(first))
    print("ehpy scenarios show NAME prints one as a file to start from.")
    return 0


def _every_key(arg: str) -> str:
    """A scenario with every key written out, each with its unit and meaning as a comment."""
    from ._toml import dumps
    from .scenario import Scenario
    from .units import doc_entry
    sc = Scenario.from_arg(arg)
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in sc.model_impl.written(sc.resolved).items()}
    foot = []
    ctl = data.get("controller")
    if isinstance(ctl, dict) and "model" in ctl:
        ctl = data["controller"] = dict(ctl)
        model = ctl.pop("model")
        differ = {k: v for k, v in model.items() if v != sc.resolved["plant"][k]}
        if differ:
            ctl["model"] = differ
        foot = ["# [controller.model]: the plant the controller and observers assume; every key not set there",
                "# is the [plant] value (docs/keys.md: plant.m moves the true plant, controller.model.m the",
                "# controller's model, plant+model.m both)."]
    def note(key: str) -> str | None:
        entry = doc_entry(key, sc.model, sc.resolved)
        if entry is None:
            return None
        unit, meaning = entry
        return meaning if unit == "-" else f"[{unit}] {meaning}"

    head = [f"# {sc.source}: every key, with its unit and meaning (docs/keys.md has defaults and bounds)", ""]
    return "\n".join(head) + dumps(data, comment=note) + ("\n" + "\n".join(foot) + "\n" if foot else "")


def cmd_stability(args: argparse.Namespace) -> int:
    from .stability import check
    sc = _scenario(args.scenario, args.set)
    if not sc.model_impl.has_controller:
        # no controller: the step-size guidance is all there is to check
        from .guidance import guidance_lines
        print(f"{sc.source}:")
        for line in guidance_lines(sc):
            print("  " + line)
        return 0
    rep = check(sc.resolved, ddmax=args.ddmax, theta=args.theta)
    print(f"{sc.source}:")
    for line in rep.lines():
        print("  " + line)
    try:
        from .guidance import guidance_lines
    except ImportError:
        pass
    else:
        for line in guidance_lines(sc):
            print("  " + line)
    for line in _lab_sampled_lines(sc):
        print("  " + line)
    # a condition that fails is a result of a valid check: exit 3, like a run whose status is not 0
    return EXIT_OK if rep.holds else EXIT_NOT_OK


def _lab_sampled_lines(sc) -> list[str]:  # type: ignore[no-untyped-def]
    """The sampled loop with the lab plant's effects (docs/linear.md) at the run's start: the
    guidance checks the same loop (the core's one Jacobian) at its own operating point, the mean
    load and the reference's peak velocity; said, not enforced."""
    sim, p = sc.resolved["sim"], sc.resolved["plant"]
    lab = (p["cylinder"] == "two-chamber" or p["valve_wn"] > 0 or p["fc"] > 0 or p["fs"] > 0
           or sim.get("delay", 0) > 0)
    if not lab or sim.get("control_period", 0.0) <= 0 or sc.resolved["controller"]["kind"] == "none":
        return []
    head = ("the sampled loop above is at the mean load and the reference's peak velocity, with the servo "
            "valve, the chambers and sim.delay")
    try:
        import warnings

        import numpy as np

        from .analysis.linear import LinearizationWarning, linearize
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", LinearizationWarning)
            cl = linearize(sc, "closed", 0.0)
    except ScenarioError as e:
        return [head + f"; the lab plant's linearisation is not available here ({e.allowed})"]
    poles = np.asarray(cl.poles())
    r = float(np.max(np.abs(poles)))
    k = int(np.argmax(np.abs(poles)))
    f = abs(np.angle(poles[k])) / (2 * np.pi * cl.dt)
    verdict = "stable" if r < 1 else "UNSTABLE"
    name = sc.source.removeprefix("builtin:")
    return [head + ";",
            (f"at the run's start (linearised at t = 0 s, docs/linear.md): spectral radius {r:.4f} ({verdict}), "
             f"dominant pole at {f:.0f} Hz; see `ehpy linearize {name} --loop closed --at T`")]


class UsageError(Exception):
    """What argparse refuses (a non-number for an integer option, an unknown option, a missing
    value): main() prints it as the one line every other error is."""


class _Parser(argparse.ArgumentParser):
    """argparse without its usage block on an error (``--help`` still shows it); subcommands
    share the class."""

    def error(self, message: str) -> NoReturn:
        hint = ""
        opt = message.removeprefix("argument ").split(":", 1)[0].split("/")[0]
        if "expected one argument" in message and opt.startswith("--"):
            # "--freqs -1,5": a value starting with "-" reads as an option; "--freqs=-1,5" passes it
            hint = f" (a value starting with '-' is written {opt}=VALUE)"
        raise UsageError(f"{self.prog}: {message}{hint}; see {self.prog} --help")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="ehpy", description="Electro-hydraulic servo and circuit simulation.")
    p.add_argument("--version", action=_Version, help="print the version, commit and SIMD path, and exit")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("simulate", help="run one scenario and print its metrics")
    s.add_argument("scenario", help="a scenario file or a built-in name (ehpy scenarios)")
    s.add_argument("--out", help="write the result (.npz, .csv, or .mat for MATLAB)")
    s.add_argument("--plot", help="draw the run (.png, .svg or .pdf)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="change a key (repeatable), e.g. --set plant.m=12")
    s.add_argument("--force", action="store_true",
                   help="run even when dt exceeds the method's stability limit (sim.force = true)")
    s.add_argument("--controller", metavar="LAWS.py:NAME",
                   help="run a law written in Python instead of the scenario's (docs/laws.md; needs "
                        "sim.control_period > 0)")
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("scenarios", help="list the built-in scenarios, or show one as a file")
    s.add_argument("action", nargs="?", choices=["list", "show"], default="list",
                   help="list (default): the built-in scenarios and studies; show NAME: print one as a file")
    s.add_argument("name", nargs="?", help="show: a built-in scenario or study")
    s.add_argument("--all", action="store_true",
                   help="show: every key with its value, unit and meaning, not only the ones the file sets")
    s.set_defaults(func=cmd_scenarios)

    s = sub.add_parser("stability", help="the paper's stability condition, gamma and the ultimate bound, and the "
                       "step-size guidance (fastest modes, limit dt per method)")
    s.add_argument("scenario", help="a scenario file or a built-in name (ehpy scenarios)")
    s.add_argument("--ddmax", type=float, help="bound on |d'| [N/s] (default: from the disturbance)")
    s.add_argument("--theta", type=float, default=0.5, help="theta in (0, 1), default 0.5")
    s.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="change a key (repeatable), e.g. --set controller.l0=2000")
    s.set_defaults(func=cmd_stability)

    for mod, fn, name, what in SUBCOMMANDS:
        try:
            module = _load(mod)
        except ImportError as e:
            # the subcommand stays, and says what to install (never argparse's "invalid choice")
            missing = (e.name or "").split(".")[0] or str(e)
            s = sub.add_parser(name, help=f"{what} (needs {missing}: pip install {_PIP.get(missing, missing)})")
            s.add_argument("args", nargs=argparse.REMAINDER)
            s.set_defaults(func=_unavailable(name, missing))
            continue
        getattr(module, fn)(sub)
    for mod in ("linear", "frequency", "fit", "convergence"):
        __import__(f"ehpy.analysis.{mod}", fromlist=["add_parsers"]).add_parsers(sub)
    return p


# subcommands whose module needs more than the core: (module, parser function, name, help)
SUBCOMMANDS = (("study", "add_montecarlo_parser", "montecarlo", "run a Monte-Carlo study"),
               ("reproduce", "add_reproduce_parser", "reproduce", "the paper's figures and a report"),
               ("study.tuning", "add_parser", "tune", "tune controller gains over a study's sample"),
               ("study.worst_case", "add_parser", "worst-case", "search the worst plant of a study's uncertainty set"),
               ("network", "add_parsers", "network", "networks: draw one"))
_PIP = {"SALib": "SALib", "yaml": "pyyaml", "sklearn": "scikit-learn"}


def _load(mod: str):  # type: ignore[no-untyped-def]
    import importlib
    return importlib.import_module(f"ehpy.{mod}")


def _unavailable(name: str, missing: str):  # type: ignore[no-untyped-def]
    def run(args: argparse.Namespace) -> int:
        print(f"ehpy: error: ehpy {name} needs the Python package {missing!r}, which is not installed: "
              f"pip install {_PIP.get(missing, missing)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return run


class _Version(argparse.Action):
    """`--version`: the line of ehpy.build.describe(), unwrapped (argparse's own action wraps it)."""

    def __init__(self, option_strings: Any, dest: str = argparse.SUPPRESS, default: Any = argparse.SUPPRESS,
                 help: str | None = None) -> None:
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser: Any, namespace: Any, values: Any, option_string: Any = None) -> None:
        from .build import describe
        print(describe())
        parser.exit()


def _one_line_warning(message, category, filename, lineno, file=None, line=None):  # type: ignore[no-untyped-def]
    print(f"ehpy: warning: {message}", file=sys.stderr if file is None else file)


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised like Ctrl-C so the same clean-up paths remove temporaries."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


_stopping: list[int] = []  # the signal that is stopping this command, once one has


def _terminate(signum: int, frame: object) -> None:
    _stopping.append(signum)
    if len(_stopping) > 2:  # the clean-up hangs (or something swallowed the first): end now
        _exit_now(128 + signum)
    if len(_stopping) > 1:  # already stopping: a second signal must not cut the clean-up short
        return
    raise Terminated(signum)


def _exit_now(code: int) -> None:
    """Ends the process at once after a SIGTERM or SIGHUP, once the clean-up (the finally
    blocks the signal unwound) has run: the interpreter's finalisation is skipped, where an
    extension whose import the signal cut short (matplotlib's ft2font) can abort the process."""
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


def _install_signal_handlers() -> dict[int, object]:
    old: dict[int, object] = {}
    for name in ("SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is None:
            continue
        try:
            old[sig] = signal.signal(sig, _terminate)
        except ValueError:  # not the main thread: leave the process's handlers alone
            pass
    return old


def main(argv: list[str] | None = None) -> int:
    import warnings
    _stopping.clear()
    old = _install_signal_handlers()  # first: a signal while the commands load is handled too
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except UsageError as e:
            print(f"ehpy: error: {e}", file=sys.stderr)
            return EXIT_BAD_INPUT
        with warnings.catch_warnings():
            # the step-size warnings as one line each, without a source line
            from .guidance import StepSizeWarning
            warnings.simplefilter("default", StepSizeWarning)
            warnings.showwarning = _one_line_warning
            _check_outputs(args)
            return int(args.func(args) or 0)
    except ScenarioError as e:
        print(f"ehpy: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt as e:
        sig = getattr(e, "signum", None)
        print("ehpy: interrupted" + (f" ({signal.Signals(sig).name})" if sig else ""), file=sys.stderr)
        if sig:
            _exit_now(128 + sig)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return EXIT_FAILED
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)  # type: ignore[arg-type]


if __name__ == "__main__":
    sys.exit(main())
