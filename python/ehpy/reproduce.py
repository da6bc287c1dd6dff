"""`ehpy reproduce`: the paper's figures, the pump-fed servo, and a report with numbers (docs/cli.md)."""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import analysis
from .build import build_info, describe
from .result import Result
from .scenario import Scenario
from .simulate import simulate

T_SKIP = 0.5
WINDOW = (1.0, 1.2)  # where the pump-fed flow interruption acts


# the lab servo without what the paper's model leaves out (its 10 kHz sampling, input limit
# and stops kept), and each unmodelled effect alone (docs/model.md, "Plants labs have")
LAB_IDEAL: dict[str, Any] = {"plant.cylinder": "load-pressure", "plant.fc": 0.0, "plant.fs": 0.0,
                             "plant.valve_wn": 0.0, "noise.position_quant": 0.0, "sim.delay": 0}
LAB_EFFECTS: dict[str, tuple[str, tuple[str, ...]]] = {
    "two_chamber": ("two-chamber cylinder (area ratio 0.59, varying volumes)", ("plant.cylinder",)),
    "friction": ("Stribeck friction (fc = 60 N, fs = 90 N)", ("plant.fc", "plant.fs")),
    "valve": ("servo valve of 150 Hz, ζ = 0.7", ("plant.valve_wn",)),
    "quant": ("16-bit position sensor (q = 1.53 µm)", ("noise.position_quant",)),
    "delay": ("one control period of delay", ("sim.delay",)),
}
LAB_L3 = 300.0


def _lab_runs() -> list[tuple[str, str, dict[str, Any]]]:
    out = []
    for suffix, extra in (("", {}), ("_dob2", {"controller.l3": LAB_L3})):
        out.append(("lab_ideal" + suffix, "lab-servo", {**LAB_IDEAL, **extra}))
        for eff, (_, keys) in LAB_EFFECTS.items():
            alone = {k: v for k, v in LAB_IDEAL.items() if k not in keys}
            out.append((f"lab_{eff}{suffix}", "lab-servo", {**alone, **extra}))
        out.append(("lab_all" + suffix, "lab-servo", dict(extra)))
    return out


def _runs() -> list[tuple[str, str, dict[str, Any]]]:
    """(name, built-in scenario, changes) of every run the report uses."""
    return _lab_runs() + [
        ("paper_dob", "paper", {}),
        ("paper_bs", "paper", {"controller.kind": "backstepping"}),
        ("paper_pid", "paper", {"controller.kind": "pid"}),
        ("paper_dob_measured_v", "paper", {"controller.velocity": "measured"}),
        ("paper_dob_l3", "paper", {"controller.l3": 300.0}),
        ("hydcyl", "hydcyl", {}),
        ("hydcyl4", "hydcyl4", {}),
        ("pump_dob12", "pump-fed", {}),
        ("pump_dob1", "pump-fed", {"controller.l3": 0.0}),
        ("pump_bs", "pump-fed", {"controller.kind": "backstepping"}),
        ("pump_dob12_measured_ps", "pump-fed", {"controller.supply": "measured"}),
        ("pump_dob12_steady", "pump-fed", {"pump.flow": {"t": [0.0], "q": [1e-3]}}),
        ("pump_dob1_steady", "pump-fed", {"pump.flow": {"t": [0.0], "q": [1e-3]}, "controller.l3": 0.0}),
        ("pump_bs_steady", "pump-fed", {"pump.flow": {"t": [0.0], "q": [1e-3]}, "controller.kind": "backstepping"}),
    ]


def run_all(progress: bool = True) -> tuple[dict[str, Result], dict[str, Scenario]]:
    from tqdm.auto import tqdm
    results: dict[str, Result] = {}
    scenarios: dict[str, Scenario] = {}
    runs = _runs()
    for name, base, changes in tqdm(runs, desc="runs", unit="run", disable=None if progress else True):
        sc = Scenario.builtin(base).replace(**changes) if changes else Scenario.builtin(base)
        scenarios[name] = sc
        results[name] = simulate(sc)
    return results, scenarios


def _fmt(v: float) -> str:
    return f"{v:.3e}"


def _blank(v: float) -> str:
    """A metric to 4 digits, blank for NaN (an estimate the controller does not make)."""
    return "" if math.isnan(v) else f"{v:.4g}"


def _json_metrics(m: dict[str, float]) -> dict[str, float | None]:
    """Metrics for numbers.json: NaN (an estimate not made) as null, which strict JSON reads."""
    return {k: (None if math.isnan(v) else v) for k, v in m.items()}


def build_report(R: dict[str, Result], S: dict[str, Scenario], figs: dict[str, str], bc: dict[str, Any],
                 numbers: dict[str, Any], elapsed: float) -> str:
    rep = bc["report"]
    a, b = R["paper_dob"].metrics, R["paper_bs"].metrics
    L: list[str] = []
    w = L.append
    w("# ehpy reproduce: backstepping with disturbance observers on an electro-hydraulic servo\n")
    w(f"Produced by {describe(numbers['build'])}.\n")
    w("Every number below comes from the runs of this command (the same numbers are in `numbers.json`). "
      f"Tracking metrics are over t >= {T_SKIP} s (after the start-up transient), rk4 at dt = 1e-5 s.\n")
    w("## The paper's claim: tracking with and without the disturbance observer\n")
    w(f"![tracking]({figs['tracking']})\n")
    w("| run | rmse e [m] | max abs e [m] | mean abs e [m] | std abs e [m] | rms u [V] | total variation u [V] | rms v_hat err [m/s] | rms d_hat err [N] |")
    w("|---|---|---|---|---|---|---|---|---|")
    label = {"paper_dob": "backstepping + DOB (paper)", "paper_bs": "backstepping, no DOB",
             "paper_pid": "PID", "paper_dob_measured_v": "backstepping + DOB, measured velocity",
             "paper_dob_l3": "backstepping + DOB 1 + DOB 2 (l3 = 300)"}
    for k in ("paper_dob", "paper_bs", "paper_pid", "paper_dob_measured_v", "paper_dob_l3"):
        m = R[k].metrics
        w(f"| {label[k]} | {_fmt(m['rmse_e'])} | {_fmt(m['max_abs_e'])} | {_fmt(m['mean_abs_e'])} | "
          f"{_fmt(m['std_abs_e'])} | {m['rms_u']:.4g} | {m['tv_u']:.4g} | {_fmt(m['rms_vhat_err'])} | "
          f"{_blank(m['rms_dhat_err'])} |")
    w("")
    w(f"With the DOB the largest tracking error after the transient is {_fmt(a['max_abs_e'])} m against "
      f"{_fmt(b['max_abs_e'])} m without: **{numbers['dob_improvement_max']:.0f} times smaller** "
      f"(rmse {numbers['dob_improvement_rmse']:.0f} times). The observer tracks the 200 + 100·sin(2πt) N load "
      f"to {a['rms_dhat_err']:.3g} N rms; its error is about ḋ/l0 = {numbers['ddmax']:.0f}/1490 N at most, as "
      "d̃' = −l0·d̃ + ḋ predicts.\n")
    w(f"![control input]({figs['control']})\n")
    w(f"![observers]({figs['observers']})\n")
    w("## Stability (docs/model.md, Stability tooling)\n")
    for line in rep.lines():
        w(f"- {line}")
    within = numbers["sup_V3_within"]
    w(f"- measured sup of V3 for t >= {T_SKIP} s: paper run {_fmt(bc['sup_V3'])}, measured-velocity run "
      f"{_fmt(numbers['sup_V3_measured_v'])}: " + ("below" if within else "**above**") + " the ultimate bound "
      f"{_fmt(rep.v3_bound)}.")
    w("")
    w(f"![Lyapunov]({figs['lyapunov']})\n")
    w("V3 is computed from the true states and the true d, so it shows what the observers miss. "
      + ("" if within else
         "The bound does not hold, and the reason is in the theorem, not in the simulation: the paper's error "
         "dynamics z3' = −(Ap/m)·z2 − k3·z3 assume α̇2 is exact, but α̇2 can only use the model estimate "
         "ẋ2 ≈ (Ap·x3 − k·x1 − b·v − d̂)/m and d̂' ≈ 0 (docs/model.md, the backstepping law). The exact equation carries "
         f"κ·d̃ with κ = (c2/m − l0)/Ap = {rep.kappa:.3g} (c2 = b − m(k1+k2)); the SciPy reference in the test "
         "suite confirms it to 1e-11. Completing the square on κ·z3·d̃ the same V3 needs "
         f"γ − κ²/(4k3) > 0, and for the paper's gains that is {rep.gamma_exact:.3g}: the Lyapunov argument "
         "does not prove the bound, although the loop is stable and tracks to micrometres. V3 is dominated "
         f"by ½z3² with z3 in pascal (about |κ·d̃|/k3 ≈ {abs(rep.kappa) * a['rms_dhat_err'] / rep.k3:.3g} Pa here). "
         f"Without the z3 term, V2 = V1 + ½z2² + ½d̃² of the measured-velocity run peaks at "
         f"{_fmt(numbers['sup_V2_measured_v'])} after the transient, "
         + ("below" if numbers["sup_V2_measured_v"] <= rep.v3_bound else "above") + " the bound.")
      + "\n")
    w("## The pump circuit (the paper's Fig. 5 and Fig. 6)\n")
    h = R["hydcyl"]
    w(f"![Fig. 5]({figs['fig5']})\n")
    w(f"hydcyl: final p1 = {h['p1'][-1] / 1e6:.4g} MPa (steady state Q/C2 = {0.005 / 3e-9 / 1e6:.4g} MPa), "
      f"final x = {np.ravel(h['x'])[-1] * 1e3:.4g} mm (Ac·Q/(C2·K) = {1e-3 * 0.005 / (3e-9 * 5e4) * 1e3:.4g} mm). "
      "The piston velocity jumps at 0.04 s and 0.05 s: the piston is massless.\n")
    w(f"![Fig. 6]({figs['fig6']})\n")
    w("## Beyond the paper: the servo fed by the pump\n")
    w("The servo's supply is the pump pressure p1 (docs/model.md, the pump-fed servo; Q = 1e-3 m³/s, C2 = Q/Ps so p1 = 12 MPa with no "
      "draw, supply volume 1 L). The pump flow stops for 10 ms at 1.00 s, while the servo moves at its peak "
      "velocity. The controller assumes the nominal Ps.\n")
    w(f"![pump-fed]({figs['pump']})\n")
    w(f"| controller | max abs e, steady supply [m] | max abs e, with interruption, {WINDOW[0]}–{WINDOW[1]} s [m] | cost of the interruption |")
    w("|---|---|---|---|")
    for key, lab in (("pump_bs", "no DOB"), ("pump_dob1", "DOB 1 only"), ("pump_dob12", "DOB 1 + DOB 2 (l3 = 300)")):
        st = numbers["pump"][key]["steady_max_abs_e"]
        it = numbers["pump"][key]["interruption_max_abs_e"]
        w(f"| {lab} | {_fmt(st)} | {_fmt(it)} | × {it / st:.3g} |")
    mp = numbers["pump"]["pump_dob12_measured_ps"]["interruption_max_abs_e"]
    w(f"| DOB 1 + DOB 2, controller uses the measured supply | – | {_fmt(mp)} | – |")
    w("")
    p = numbers["pump"]
    w(f"The supply falls to {numbers['pump_p1_min'] / 1e6:.3g} MPa, still above the load pressure "
      f"(|x3| <= {numbers['pump_x3_max'] / 1e6:.3g} MPa), so the valve keeps its sign and the loss is a loss "
      "of flow gain. DOB 2 sees the missing flow as an unmodelled term of the pressure equation and "
      f"cuts the peak error of the interruption from {_fmt(p['pump_dob1']['interruption_max_abs_e'])} m "
      f"(DOB 1 only) to {_fmt(p['pump_dob12']['interruption_max_abs_e'])} m "
      f"({p['pump_dob1']['interruption_max_abs_e'] / p['pump_dob12']['interruption_max_abs_e']:.2g} times). "
      "Even without the interruption the servo's own draw lowers p1 by a few per cent, which DOB 1 alone "
      f"leaves as a {_fmt(p['pump_dob1']['steady_max_abs_e'])} m error and DOB 2 removes "
      f"({_fmt(p['pump_dob12']['steady_max_abs_e'])} m). A controller that divides by the measured supply "
      f"pressure instead of the nominal one removes nearly all of it ({_fmt(mp)} m).\n")
    _lab_section(w, R, figs)
    w("## Corrections to the paper's equations (docs/model.md, Corrections to the paper)\n")
    for a_, b_ in [("eq (6) `−(Ap − m)ẏd`, `+ d̃`", "`+ m·ÿd`, `+ d̂`"),
                   ("eq (7) `z3 = x3 − ẏd − ÿd − α2`", "`z3 = x3 − α2`"),
                   ("eq (9) `+ ÿd + α̇2`", "`+ α̇2`, and `− (Ap/m)·z2`, `− D̂3`"),
                   ("eq (8) `sqrt(Ps − sgn(φ)) x3`", "`sqrt(Ps − sgn(φ)·x3)` with the 1/sqrt(ρ) in g"),
                   ("eq (15) `V2 = V1 + ½z1² + ½d̃²`", "`V2 = V1 + ½z2² + ½d̃²`"),
                   ("eq (18) `+ k2·z2²`", "`− k2·z2²`"),
                   ("eq (12)-(13) \"α1 in (8)\"", "α1 of eq (4)"),
                   ("`C_il`, `C_tl`", "one total leakage Ctl = Cil + Cel/2 = 2.48815e-14")]:
        w(f"- paper {a_} → {b_}")
    w("")
    w(f"_{len(R)} runs in {elapsed:.1f} s._\n")
    return "\n".join(L)


def _lab_section(w: Any, R: dict[str, Result], figs: dict[str, str]) -> None:
    w("## The paper's controller on a lab servo\n")
    w("The built-in `lab-servo` scenario: a single-rod cylinder (bore 25 mm, rod 16 mm), seal friction, a "
      "150 Hz servo valve, ±50 mm stops, a 16-bit position sensor and a 10 kHz DSP with one period of delay "
      "(typical catalogue values, docs/model.md \"Plants labs have\"). The controller keeps the paper's "
      "load-pressure model fitted to the cylinder (ap = aa, vt = va0 + vb0) and sees the load pressure "
      "pA − (ab/aa)·pB. The baseline is the same servo without the unmodelled effects (still sampled at "
      "10 kHz); each row switches one effect on alone.\n")
    if "lab" in figs:
        w(f"![lab servo]({figs['lab']})\n")
    w("| plant | rmse e, DOB 1 [m] | max abs e, DOB 1 [m] | rmse e, DOB 1 + 2 [m] | max abs e, DOB 1 + 2 [m] | status, DOB 1 and DOB 1 + 2 |")
    w("|---|---|---|---|---|---|")
    rows = [("ideal", "without the unmodelled effects")]
    rows += [(k, v[0] + " alone") for k, v in LAB_EFFECTS.items()]
    rows += [("all", "the lab servo (all effects)")]
    for key, lab in rows:
        a, b = R[f"lab_{key}"].metrics, R[f"lab_{key}_dob2"].metrics
        w(f"| {lab} | {_fmt(a['rmse_e'])} | {_fmt(a['max_abs_e'])} | {_fmt(b['rmse_e'])} | "
          f"{_fmt(b['max_abs_e'])} | {int(a['status'])}, {int(b['status'])} |")
    w("")
    ideal = R["lab_ideal"].metrics["rmse_e"]
    worst = max(LAB_EFFECTS, key=lambda k: R[f"lab_{k}"].metrics["rmse_e"])
    w(f"Alone, the {LAB_EFFECTS[worst][0]} costs the most: rmse {_fmt(R[f'lab_{worst}'].metrics['rmse_e'])} m "
      f"against {_fmt(ideal)} m without the unmodelled effects (DOB 1 only). With every effect on, DOB 2 "
      f"(l3 = {LAB_L3:g}) gives rmse {_fmt(R['lab_all_dob2'].metrics['rmse_e'])} m against "
      f"{_fmt(R['lab_all'].metrics['rmse_e'])} m with DOB 1 alone.\n")
    # DOB 2 is not a free gain: say where adding it made the tracking worse
    worse = [k for k in LAB_EFFECTS if R[f"lab_{k}_dob2"].metrics["rmse_e"] > R[f"lab_{k}"].metrics["rmse_e"]]
    for k in worse:
        w(f"DOB 2 does not help everywhere: with the {LAB_EFFECTS[k][0]} alone it raises rmse from "
          f"{_fmt(R[f'lab_{k}'].metrics['rmse_e'])} m to {_fmt(R[f'lab_{k}_dob2'].metrics['rmse_e'])} m "
          "(DOB 1 only against DOB 1 + 2).\n")


def reproduce(out: str | os.PathLike[str] = "ehpy-results", progress: bool = True) -> Path:
    """Runs everything and writes figures, report.md and numbers.json to `out` (atomically)."""
    t0 = time.perf_counter()
    out = Path(out)
    # matplotlib before the runs: a signal then never lands in its import in the middle of the work
    from .plots.paper import paper_figures
    R, S = run_all(progress)
    a = R["paper_dob"]
    bc = analysis.bound_check(a, S["paper_dob"].resolved, t0=T_SKIP)
    rep = bc["report"]
    mv = analysis.bound_check(R["paper_dob_measured_v"], S["paper_dob_measured_v"].resolved, t0=T_SKIP)
    pump: dict[str, dict[str, float]] = {}
    for key in ("pump_bs", "pump_dob1", "pump_dob12", "pump_dob12_measured_ps"):
        r = R[key]
        wm = analysis.window_metrics(r, *WINDOW)
        entry = {"interruption_max_abs_e": wm["max_abs_e"], "interruption_rmse_e": wm["rmse_e"]}
        steady = R.get(key + "_steady")
        if steady is not None:
            entry["steady_max_abs_e"] = analysis.window_metrics(steady, *WINDOW)["max_abs_e"]
        pump[key] = entry
    numbers: dict[str, Any] = {
        "metrics": {k: _json_metrics(r.metrics) for k, r in R.items() if S[k].model_impl.has_controller},
        "lab_servo": {k: _json_metrics(R[k].metrics) for k in R if k.startswith("lab_")},
        "dob_improvement_max": R["paper_bs"].metrics["max_abs_e"] / a.metrics["max_abs_e"],
        "dob_improvement_rmse": R["paper_bs"].metrics["rmse_e"] / a.metrics["rmse_e"],
        "gamma": rep.gamma, "condition_holds": rep.holds, "ddmax": rep.ddmax, "theta": rep.theta,
        "v3_bound": rep.v3_bound, "sup_V3": bc["sup_V3"], "sup_V3_measured_v": mv["sup_V3"],
        "sup_V3_within": bool(bc["within"] and mv["within"]),
        "sup_V2_measured_v": float(R["paper_dob_measured_v"]["V2"][analysis.window(R["paper_dob_measured_v"], T_SKIP)].max()),
        "pump": pump,
        "pump_p1_min": float(R["pump_dob12"]["ps"].min()),
        "pump_x3_max": float(np.abs(R["pump_dob12"]["x3"]).max()),
        "build": build_info(),
    }
    tmp = Path(tempfile.mkdtemp(prefix=".ehpy-reproduce-", dir=out.parent if out.parent.exists() else None))
    try:
        figs = paper_figures(tmp, R, rep.v3_bound, T_SKIP)
        text = build_report(R, S, figs, bc, numbers, time.perf_counter() - t0)
        (tmp / "report.md").write_text(text)
        (tmp / "numbers.json").write_text(json.dumps(numbers, indent=1, default=float))
        out.mkdir(parents=True, exist_ok=True)
        for f in tmp.iterdir():
            os.replace(f, out / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def cmd_reproduce(args: argparse.Namespace) -> int:
    out = reproduce(args.out, progress=True)
    print(f"wrote {out / 'report.md'} and its figures")
    return 0


def add_reproduce_parser(sub: Any) -> None:
    s = sub.add_parser("reproduce", help="run the built-in scenarios, write the paper's figures and a report")
    s.add_argument("--out", default="ehpy-results", help="output folder (default ehpy-results/)")
    s.set_defaults(func=cmd_reproduce)
