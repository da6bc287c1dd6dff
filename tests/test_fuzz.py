"""Fuzzing (hypothesis) of scenario files, ``Scenario.replace``, ``simulate_batch`` overrides and
study files, with one property: every case ends within a time limit in a result (exit 0 / 3) or a
one-line error (ScenarioError, exit 2), with no traceback and no NaN metric under status 0.

Cases run in a worker process (restarted after a timeout), so a hang fails the test instead of
hanging pytest. Profiles: ``ci`` (default, about a minute) and ``long`` (10^4 cases, by hand:
``EHPY_FUZZ=long python -m pytest tests/test_fuzz.py``).

The targeted reproducers of the bug classes issue 17 found are in test_reliability.py; none is
excluded here any more.
"""

from __future__ import annotations

import json
import math
import os
import select
import subprocess
import sys
from pathlib import Path

import ehpy
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

PKG = Path(ehpy.__file__).resolve().parent

settings.register_profile("ci", max_examples=1200, deadline=None, database=None, derandomize=True, print_blob=True,
                          suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
settings.register_profile("long", max_examples=3300, deadline=None, database=None, print_blob=True,
                          suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
PROFILE = os.environ.get("EHPY_FUZZ", "ci")
FUZZ = settings(settings.get_profile(PROFILE))
STUDY_FUZZ = settings(FUZZ, max_examples=max(10, FUZZ.max_examples // 5))

CASE_LIMIT = 15.0  # s for one simulate / replace / batch case (each is a few ms of stepping)
STUDY_LIMIT = 60.0

# ---------------------------------------------------------------------------------------------
# the worker: runs one case per JSON line, answers one JSON line

WORKER = r'''
import contextlib, io, json, math, os, sys, tempfile, traceback, warnings
warnings.simplefilter("ignore")
import numpy as np
import ehpy
from ehpy.errors import ScenarioError
from ehpy.cli import main

# rms_dhat_err is left out: it is empty (NaN) for a controller without the force observer
METRICS = ["rmse_e", "max_abs_e", "mean_abs_e", "std_abs_e", "iae", "ise", "rms_u", "max_abs_u", "tv_u",
           "max_abs_x3_over_ps", "rms_vhat_err"]
SHORT = {"sim.t_end": 0.02, "sim.t_skip": 0.01, "sim.save_every": 50}
tmp = tempfile.mkdtemp(prefix="ehpy-fuzz-")

def fin(x):
    return None if x is None or not math.isfinite(x) else x

def metrics_of(m):
    return {k: (float(v) if math.isfinite(float(v)) else str(float(v))) for k, v in m.items()}

def base(name):
    sc = ehpy.Scenario.builtin(name)
    return sc.replace(**({"sim.t_end": 0.02} if sc.model == "circuit" else SHORT))

def run(case):
    op = case["op"]
    if op in ("file", "study"):
        path = os.path.join(tmp, "case.toml")
        with open(path, "w") as f:
            f.write(case["text"])
        argv = ["simulate", path] if op == "file" else ["montecarlo", path, "--out",
                                                        os.path.join(tmp, "out%d" % case["i"])]
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main(argv)
            except SystemExit as e:
                rc = e.code if isinstance(e.code, int) else 1
        ans = {"rc": rc, "out": out.getvalue()[-4000:], "err": err.getvalue()[-4000:]}
        if op == "study" and rc in (0, 3):
            import pandas as pd
            p = os.path.join(tmp, "out%d" % case["i"], "metrics.parquet")
            if os.path.exists(p):
                df = pd.read_parquet(p)
                names = [c for c in METRICS if c in df.columns]
                ok = df[df["status"] == 0]
                ans["nan_under_0"] = int((~np.isfinite(ok[names].to_numpy(float))).any(axis=1).sum())
                ans["failed"] = int((df["status"] != 0).sum())
        return ans
    if op == "replace":
        try:
            sc = base(case["base"]).replace(**case["changes"])
            r = ehpy.simulate(sc)
        except ScenarioError as e:
            return {"error": str(e)}
        sim = sc.resolved["sim"]
        return {"status": r.status, "metrics": metrics_of(r.metrics), "t_end": sim["t_end"],
                "t_skip": sim.get("t_skip", 0.0)}
    if op == "batch":
        sc = base(case["base"])
        ov = case["overrides"]
        try:
            b = ehpy.simulate_batch(sc, {k: np.asarray(v) for k, v in ov.items()})
        except ScenarioError as e:
            return {"error": str(e)}
        rows = []
        n = len(next(iter(ov.values())))
        for i in range(n):
            try:
                sc.replace(**{k: v[i] for k, v in ov.items()})
                valid = True
            except ScenarioError:
                valid = False
            m = {k: float(b.metrics[k][i]) for k in b.metric_names}
            rows.append({"status": int(b.status[i]), "valid": valid, "invalid": b.invalid.get(i),
                         "metrics": metrics_of(m)})
        return {"rows": rows, "t_skip": sc.resolved["sim"].get("t_skip", 0.0), "t_end": sc.resolved["sim"]["t_end"]}
    raise ValueError(op)

for line in sys.stdin:
    case = json.loads(line)
    try:
        ans = run(case)
    except BaseException:
        ans = {"traceback": traceback.format_exc()[-4000:]}
    sys.stdout.write(json.dumps(ans) + "\n")
    sys.stdout.flush()
'''


class Worker:
    def __init__(self):
        self.p: subprocess.Popen | None = None
        self.counter = 0

    def start(self):
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(PKG.parent), env.get("PYTHONPATH", "")])
        self.p = subprocess.Popen([sys.executable, "-c", WORKER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  stderr=subprocess.DEVNULL, text=True, env=env, start_new_session=True)

    def stop(self):
        if self.p is not None and self.p.poll() is None:
            self.p.kill()
            self.p.wait()
        self.p = None

    def _send(self, case: dict):
        self.p.stdin.write(json.dumps(case) + "\n")
        self.p.stdin.flush()

    def ask(self, case: dict, limit: float) -> dict | None:
        """The worker's answer, or None when it did not answer within `limit` (then restarted)."""
        if self.p is None or self.p.poll() is not None:
            self.start()
            # the imports of a fresh worker do not count against the case's limit
            self._send({"op": "replace", "base": "paper", "changes": {}})
            if not select.select([self.p.stdout], [], [], 120.0)[0] or not self.p.stdout.readline():
                self.stop()
                return {"traceback": "the worker did not start"}
        self.counter += 1
        self._send({**case, "i": self.counter})
        ready, _, _ = select.select([self.p.stdout], [], [], limit)
        if not ready:
            self.stop()
            return None
        line = self.p.stdout.readline()
        if not line:
            self.stop()
            return {"traceback": "the worker died"}
        return json.loads(line)


@pytest.fixture(scope="module")
def worker():
    w = Worker()
    w.start()
    # the first case pays the imports
    assert w.ask({"op": "replace", "base": "paper", "changes": {}}, 120.0).get("status") == 0
    yield w
    w.stop()


# ---------------------------------------------------------------------------------------------
# values

NOMINAL = {
    "plant.m": 10.0, "plant.k": 50.0, "plant.b": 1000.0, "plant.ap": 4.812e-4, "plant.beta_e": 1.8e9,
    "plant.vt": 6.2e-5, "plant.ctl": 2.48815e-14, "plant.w": 5.2e-3, "plant.rho": 840.0, "plant.cd": 0.6,
    "plant.kv": 1.33e-5, "plant.ps": 12e6, "plant.u_max": 10.0, "plant.valve_tau": 1e-3,
    "controller.k1": 350.0, "controller.k2": 1700.0, "controller.k3": 130.0, "controller.l0": 1490.0,
    "controller.l3": 300.0, "controller.levant_l": 50.0, "controller.eps": 1e-3, "controller.kp": 5000.0,
    "controller.ki": 2e5, "controller.kd": 1.0, "controller.tf": 1e-3, "controller.kaw": 1.0,
    "controller.model.m": 10.0, "controller.model.ap": 4.812e-4, "controller.model.beta_e": 1.8e9,
    "controller.model.ctl": 2.48815e-14, "controller.model.k": 50.0, "controller.model.b": 1000.0,
    "reference.amplitude": 0.02, "reference.frequency": 0.5, "reference.offset": 0.0, "reference.phase": 1.0,
    "reference.from": 0.0, "reference.to": 0.01, "reference.t0": 0.0, "reference.duration": 0.01,
    "reference.value": 0.01, "reference.omega": 50.0,
    "disturbance.offset": 200.0, "disturbance.amplitude": 100.0, "disturbance.frequency": 1.0,
    "disturbance.phase": 0.0, "disturbance.step": 100.0, "disturbance.step_time": 0.01,
    "flow_disturbance.offset": 1e-6, "flow_disturbance.amplitude": 1e-6, "flow_disturbance.step": 1e-6,
    "noise.position_std": 1e-6, "noise.position_bound": 1e-6,
}
TEXTS = {
    "controller.kind": ["backstepping-dob", "backstepping", "pid", "none", "bogus"],
    "controller.velocity": ["levant", "measured", "x"],
    "controller.supply": ["nominal", "measured"],
    "reference.kind": ["sine", "smooth-step", "constant", "filtered", "ramp"],
    "sim.method": ["euler", "rk4", "implicit", "rk45"],
}
INTS = {"controller.levant_order": [1, 2, 3, 0], "noise.seed": [0, 1, 2 ** 40, -1], "sim.save_every": [1, 7, 0]}

EXTREME = [1e300, -1e300, 1.7e308, -1.7e308, 5e-324, -5e-324, 1e-300, 1e50, 1e-50]


def number_for(nominal: float):
    scale = nominal if nominal != 0 else 1.0
    parts = [
        st.just(nominal),
        st.floats(-3, 3).map(lambda e: scale * 10 ** e),
        st.floats(-2, 2).map(lambda e: scale * 10 ** e),
        st.floats(-3, 3).map(lambda e: -scale * 10 ** e),
        st.sampled_from([0.0, -0.0, 1, -1, math.nan, math.inf, -math.inf]),
    ]
    parts += [st.floats(-6, 6).map(lambda e: scale * 10 ** e), st.sampled_from(EXTREME),
              st.floats(allow_nan=True, allow_infinity=True), st.floats(-60, 60).map(lambda e: scale * 10 ** e)]
    return st.one_of(*parts)


def junk():
    return st.one_of(st.text(max_size=4), st.booleans(), st.lists(st.floats(-1, 1), max_size=3))


def value_for(key: str):
    if key in TEXTS:
        return st.one_of(st.sampled_from(TEXTS[key][:-1]), st.sampled_from(TEXTS[key]), junk())
    if key in INTS:
        return st.one_of(st.sampled_from(INTS[key]), st.integers(-5, 5), number_for(1.0))
    if key in NOMINAL:
        n = number_for(NOMINAL[key])
        return st.one_of(n, n, n, n, junk())  # mostly numbers: most cases should run
    return junk()


KEYS = sorted(NOMINAL) + sorted(TEXTS) + sorted(INTS)
NUMERIC_KEYS = sorted(NOMINAL)


@st.composite
def changes(draw, keys=KEYS, max_keys=4):
    ks = draw(st.lists(st.sampled_from(keys), min_size=1, max_size=max_keys, unique=True))
    return {k: draw(value_for(k)) for k in ks}


def sim_section():
    # short runs on a grid the core accepts: the cost of one case stays in milliseconds
    return st.fixed_dictionaries({
        "sim.dt": st.sampled_from([1e-5, 2e-5, 5e-6]),
        "sim.t_end": st.sampled_from([0.01, 0.02, 0.03]),
        "sim.t_skip": st.sampled_from([0.0, 0.005, 0.01]),
        "sim.save_every": st.sampled_from([1, 10, 100]),
        "sim.control_period": st.sampled_from([0.0, 0.0, 1e-4, 3e-5, 1.5e-5]),
        "sim.force": st.booleans(),
    })


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(v)


def to_toml(model: str, flat: dict) -> str:
    top, sections = [], {}
    for k, v in flat.items():
        sec, _, name = k.rpartition(".")
        sections.setdefault(sec, []).append(f"{name} = {toml_value(v)}")
    top.append(f'model = "{model}"')
    for sec, lines in sections.items():
        top.append(f"[{sec}]")
        top.extend(lines)
    return "\n".join(top) + "\n"


# ---------------------------------------------------------------------------------------------
# the property

def check_cli(ans: dict | None, what: str):
    assert ans is not None, f"no answer within the time limit: {what}"
    assert "traceback" not in ans, ans["traceback"] + "\n" + what
    rc, err = ans["rc"], ans["err"]
    event(f"exit {rc}")
    assert "Traceback" not in err, err + "\n" + what
    assert rc in (0, 2, 3), (rc, err, what)
    if rc == 3:  # a valid run whose status is not 0 (a study: failed runs) says so on one line
        assert len([ln for ln in err.splitlines() if ln.startswith("ehpy: ")]) >= 1, (err, what)
    if rc == 2:
        assert len([ln for ln in err.splitlines() if ln.startswith("ehpy: error:")]) == 1, (err, what)


def metrics_nan(metrics: dict) -> list[str]:
    # rms_dhat_err: empty (NaN) without the force observer (docs/metrics.md)
    return [k for k, v in metrics.items() if isinstance(v, str) and k not in ("t_stop", "rms_dhat_err")]


def check_result(ans: dict, what: str):
    event("error" if "error" in ans else f"status {ans['status']}")
    if "error" in ans:
        assert "\n" not in ans["error"].strip(), (ans, what)
        return
    assert ans["status"] in (0, 1, 2), (ans, what)
    if ans["status"] == 0:
        assert ans["t_end"] > ans["t_skip"], (ans, what)
        assert metrics_nan(ans["metrics"]) == [], (ans, what)


@FUZZ
@given(model=st.sampled_from(["servo", "servo", "pump-fed"]), sim=sim_section(), ch=changes(max_keys=3),
       garbage=st.sampled_from(["", "", "", "[plant]\nmm = 1\n", "this is not toml\n", "[sim]\nt_end = 1\n"]))
def test_fuzz_scenario_files(worker, model, sim, ch, garbage):
    flat = {**sim, **ch}
    text = to_toml(model, flat) + garbage
    check_cli(worker.ask({"op": "file", "text": text}, CASE_LIMIT), text)


@FUZZ
@given(ch=changes(max_keys=4), extra=sim_section())
def test_fuzz_replace(worker, ch, extra):
    ch = {**{k: v for k, v in extra.items() if k not in ("sim.dt", "sim.force")}, "sim.force": True, **ch}
    ans = worker.ask({"op": "replace", "base": "paper", "changes": ch}, CASE_LIMIT)
    assert ans is not None, f"no answer within the time limit: {ch}"
    assert "traceback" not in ans, ans["traceback"] + f"\n{ch}"
    check_result(ans, repr(ch))


CIRCUIT_KEYS = ["pump.c2", "pump.q_scale", "valve.cd", "valve.rho", "valve.c1", "cylinder[1].k", "cylinder[1].ac",
                "cylinder[1].v30", "cylinder[1].beta", "sim.t_skip"]
CIRCUIT_NOMINAL = {"pump.c2": 3e-9, "pump.q_scale": 1.0, "valve.cd": 0.61, "valve.rho": 800.0, "valve.c1": 2e-8,
                   "cylinder[1].k": 5e4, "cylinder[1].ac": 1e-3, "cylinder[1].v30": 2.5e-5, "cylinder[1].beta": 7e8,
                   "sim.t_skip": 0.005}


@st.composite
def batch_case(draw):
    circuit = draw(st.booleans().map(lambda b: b and draw(st.integers(0, 3)) == 0))
    n = draw(st.integers(1, 4))
    keys = CIRCUIT_KEYS if circuit else NUMERIC_KEYS
    nominal = CIRCUIT_NOMINAL if circuit else NOMINAL
    ks = draw(st.lists(st.sampled_from(keys), min_size=1, max_size=3, unique=True))
    ov = {k: [float(draw(number_for(nominal[k]).filter(lambda x: not isinstance(x, bool)))) for _ in range(n)]
          for k in ks}
    return ("hydcyl" if circuit else "paper"), ov


@FUZZ
@given(case=batch_case())
def test_fuzz_batch_overrides(worker, case):
    base, ov = case
    ans = worker.ask({"op": "batch", "base": base, "overrides": ov}, CASE_LIMIT)
    assert ans is not None, f"no answer within the time limit: {base} {ov}"
    assert "traceback" not in ans, ans["traceback"] + f"\n{base} {ov}"
    if "error" in ans:
        assert "\n" not in ans["error"].strip(), ans
        return
    checked = 0
    event("statuses " + ",".join(sorted({str(r["status"]) for r in ans["rows"]})))
    for i, row in enumerate(ans["rows"]):
        what = f"{base} run {i} of {ov}"
        if row["status"] == 3:
            assert row["invalid"], what
            continue
        assert row["valid"], what  # a run replace() refuses has status 3
        assert row["status"] in (0, 1, 2), what
        if row["status"] == 0:
            assert metrics_nan(row["metrics"]) == [], (row, what)
        checked += 1


STUDY_KEYS = ["plant.m", "plant.beta_e", "plant.ctl", "controller.k1", "controller.l0", "disturbance.amplitude",
              "noise.position_std", "sim.t_skip", "reference.frequency", "controller.levant_order", "sim.save_every"]


@st.composite
def vary_spec(draw, key):
    if key in INTS:  # integer keys: a choice of integers, some of them refused
        return {"dist": "choice", "values": draw(st.lists(st.sampled_from(INTS[key]), min_size=1, max_size=3))}
    nominal = NOMINAL.get(key, 0.01 if key == "sim.t_skip" else 1.0)
    kind = draw(st.sampled_from(["sane", "sane", "sane", "uniform", "rel", "loguniform", "normal", "choice", "bogus"]))
    num = number_for(nominal).filter(lambda x: isinstance(x, (int, float)) and not isinstance(x, bool))
    if kind == "sane":  # a spread around the nominal value: most studies should run
        lo = draw(st.floats(0.1, 1.0)) * nominal
        return {"dist": draw(st.sampled_from(["uniform", "loguniform"])), "low": lo,
                "high": lo + draw(st.floats(0.01, 2.0)) * abs(nominal)}
    if kind == "uniform":
        return {"dist": "uniform", "low": draw(num), "high": draw(num)}
    if kind == "rel":
        return {"dist": "uniform", "rel": draw(st.sampled_from([0.1, 0.5, 1.0, 2.0, -0.3, 0.0]))}
    if kind == "loguniform":
        return {"dist": "loguniform", "low": draw(num), "high": draw(num)}
    if kind == "normal":
        return {"dist": "normal", "mean": draw(num), "std": draw(num)}
    if kind == "choice":
        return {"dist": "choice", "values": draw(st.lists(num, min_size=1, max_size=3))}
    return {"dist": "bogus", "x": 1.0}


def inline(d: dict) -> str:
    return "{ " + ", ".join(f"{k} = {toml_value(v)}" for k, v in d.items()) + " }"


@st.composite
def study_text(draw):
    keys = draw(st.lists(st.sampled_from(STUDY_KEYS), min_size=1, max_size=3, unique=True))
    vary = {k: draw(vary_spec(k)) for k in keys}
    n = draw(st.sampled_from([2, 2, 2, 3, 4, 0]))
    sampler = draw(st.sampled_from(["random", "random", "random", "lhs", "sobol", "grid"]))
    ctls = draw(st.sampled_from(['["backstepping-dob"]', '["backstepping-dob"]', '["backstepping-dob", "backstepping"]',
                                 '["pid"]', '["none"]', '[]']))
    scen = draw(st.sampled_from(["paper", "paper", "paper", "pump-fed", "nosuch"]))
    lines = [f'scenario = "{scen}"', f"n = {n}",
             f"seed = {draw(st.integers(0, 3))}", f'sampler = "{sampler}"', f"controllers = {ctls}",
             "[set]", '"sim.t_end" = 0.02', '"sim.save_every" = 100']
    if "sim.t_skip" not in vary:
        lines.append('"sim.t_skip" = 0.01')
    lines.append("[vary]")
    lines += [f'"{k}" = {inline(v)}' for k, v in vary.items()]
    lines += ["[output]", "envelope = 0", f"plots = {draw(st.sampled_from(['false', 'false', 'true']))}"]
    return "\n".join(lines) + "\n", vary


@STUDY_FUZZ
@given(case=study_text())
def test_fuzz_study_files(worker, case):
    text, _vary = case
    ans = worker.ask({"op": "study", "text": text}, STUDY_LIMIT)
    check_cli(ans, text)
    if ans["rc"] in (0, 3) and "nan_under_0" in ans:
        assert ans["nan_under_0"] == 0, text
        assert (ans["rc"] == 3) == (ans["failed"] > 0), (ans, text)


def test_worker_reports_a_hang_as_no_answer():
    # the watchdog itself: a process that never answers is reported as None and stopped
    w = Worker()
    try:
        w.p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, text=True)
        assert w.ask({"op": "replace", "base": "paper", "changes": {}}, 1.0) is None
        assert w.p is None
    finally:
        w.stop()
