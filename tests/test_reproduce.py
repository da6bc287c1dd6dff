"""`ehpy reproduce` end to end, and the pump-fed servo (docs/model.md, docs/cli.md)."""

import json
import re
import subprocess
import sys

import ehpy
import numpy as np
import pytest
from ehpy import analysis


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    out = tmp_path_factory.mktemp("rep") / "results"
    p = subprocess.run([sys.executable, "-m", "ehpy", "reproduce", "--out", str(out)], capture_output=True,
                       text=True, timeout=600, check=False)
    assert p.returncode == 0, p.stderr
    return out


def test_every_cited_figure_exists(reproduced):
    text = (reproduced / "report.md").read_text()
    cited = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert len(cited) >= 7
    for f in cited:
        assert (reproduced / f).stat().st_size > 20_000, f
    for needed in ("fig5_hydcyl.png", "fig6_hydcyl4.png", "tracking.png", "observers.png", "control.png",
                   "lyapunov.png", "pump_fed.png"):
        assert needed in cited
    assert not list(reproduced.parent.glob(".ehpy-reproduce-*")), "temporary folder left behind"


def test_report_and_numbers_name_the_build(reproduced):
    info = ehpy.build_info()
    header = (reproduced / "report.md").read_text().splitlines()[:4]
    assert any(ln.startswith("Produced by ehpy ") and f"commit {info['commit']}" in ln
               and f"SIMD path {info['simd_path']}" in ln for ln in header), header
    assert json.loads((reproduced / "numbers.json").read_text())["build"] == info


def test_report_numbers_match_the_runs(reproduced):
    text = (reproduced / "report.md").read_text()
    nums = json.loads((reproduced / "numbers.json").read_text())
    r = ehpy.simulate(ehpy.Scenario.builtin("paper"))
    b = ehpy.simulate(ehpy.Scenario.builtin("paper").replace(**{"controller.kind": "backstepping"}))
    for key, run in (("paper_dob", r), ("paper_bs", b)):
        for m in ("rmse_e", "max_abs_e", "rms_dhat_err"):
            got = nums["metrics"][key][m]
            # null in numbers.json: an estimate the controller does not make (no DOB: NaN)
            assert (got is None and np.isnan(run.metrics[m])) or got == run.metrics[m], (key, m)
    row = next(ln for ln in text.splitlines() if ln.startswith("| backstepping + DOB (paper)"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert float(cells[1]) == pytest.approx(r.metrics["rmse_e"], rel=1e-3)
    assert float(cells[2]) == pytest.approx(r.metrics["max_abs_e"], rel=1e-3)
    assert f"{nums['dob_improvement_max']:.0f} times smaller" in text
    assert nums["dob_improvement_max"] >= 50
    assert f"gamma = {nums['gamma']:.6g}" in text


def _pump(**over):
    r = ehpy.simulate(ehpy.Scenario.builtin("pump-fed").replace(**over))
    assert r.status == 0
    return r


STEADY = {"pump.flow": {"t": [0.0], "q": [1e-3]}}


def test_steady_supply_is_the_paper_ps_when_the_servo_holds_still():
    r = _pump(**STEADY, **{"reference.kind": "constant", "reference.value": 0.0, "disturbance.amplitude": 0.0,
                           "sim.t_end": 1.0})
    assert r["ps"][-1] == pytest.approx(12e6, rel=1e-4)
    assert abs(r["qs"][-1]) < 1e-6 * 1e-3 * 100  # only the leakage that holds the load


def test_servo_draw_loads_the_pump_and_the_algebraic_loop_is_exact():
    r = _pump(**STEADY, **{"pump.vs": 0.0, "sim.t_end": 1.0})
    c2, q = 1e-3 / 12e6, 1e-3
    np.testing.assert_allclose(c2 * r["ps"] + r["qs"], q, rtol=1e-12)
    assert r["ps"][r.t > 0.1].min() < 0.99 * 12e6  # the draw lowers the supply
    s = _pump(**STEADY, **{"sim.t_end": 1.0})  # with the supply volume p1 is a state near the same values
    assert np.abs(s["ps"] - r["ps"])[s.t > 0.1].max() < 0.01 * 12e6


def test_interruption_shows_in_x3_and_error_and_dob2_reduces_it():
    w = (1.0, 1.2)
    dob1 = _pump(**{"controller.l3": 0.0})
    dob12 = _pump()
    steady = _pump(**STEADY, **{"controller.l3": 0.0})
    m = analysis.window(dob1, *w)
    assert dob1["ps"][m].min() < 0.5 * 12e6
    assert np.abs(dob1["x3"][m] - steady["x3"][m]).max() > 1e5  # the load pressure feels it
    e1 = analysis.window_metrics(dob1, *w)["max_abs_e"]
    e0 = analysis.window_metrics(steady, *w)["max_abs_e"]
    e12 = analysis.window_metrics(dob12, *w)["max_abs_e"]
    assert e1 > 5 * e0
    assert e12 < 0.6 * e1  # DOB 2 cuts the interruption's error while the supply stays above x3
    assert (dob12["ps"][m] > np.abs(dob12["x3"][m])).all()


def test_window_metrics_agree_with_core_metrics():
    r = ehpy.simulate(ehpy.Scenario.builtin("paper").replace(**{"sim.save_every": 1, "sim.t_end": 1.0}))
    wm = analysis.window_metrics(r, 0.5)
    for k in ("rmse_e", "max_abs_e", "mean_abs_e", "std_abs_e", "rms_u", "rms_vhat_err", "rms_dhat_err"):
        assert wm[k] == pytest.approx(r.metrics[k], rel=1e-9), k


def test_lab_section_says_where_dob2_makes_tracking_worse(reproduced):
    # an independent reading of the lab table: every row whose DOB 1 + 2 rmse exceeds its DOB 1
    # rmse must be named in the text below the table, and the status column says which is which
    text = (reproduced / "report.md").read_text()
    lab = text.split("## The paper's controller on a lab servo", 1)[1].split("\n## ", 1)[0]
    header = next(ln for ln in lab.splitlines() if ln.startswith("| plant |"))
    assert header.rstrip(" |").endswith("status, DOB 1 and DOB 1 + 2")
    rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in lab.splitlines() if ln.startswith("| ")]
    rows = [r for r in rows if r[0].endswith(" alone")]
    assert len(rows) == 5
    worse = [r[0].removesuffix(" alone") for r in rows if float(r[3]) > float(r[1])]
    for name in worse:
        assert f"DOB 2 does not help everywhere: with the {name} alone" in lab
    assert lab.count("DOB 2 does not help everywhere") == len(worse)
