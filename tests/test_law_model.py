"""A law written in Python runs through the model (``Model.run(sc, controller=law)``,
``Model.batch(..., controller=law)``), which builds its Result as it builds the built-in law's:
the same signals, by the same names, for each cylinder. The law under test, the P law of
tests/laws/paper_laws.py, is written from docs/model.md and equals the core's ``pid`` with
ki = kd = 0 (tests/test_python_law.py), so the two runs agree to the bit."""

import sys
from pathlib import Path

import ehpy
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent / "laws"))
from paper_laws import P

pytestmark = pytest.mark.filterwarnings("ignore::ehpy.guidance.StepSizeWarning")


def pid_p(**over):
    return ehpy.Scenario.builtin("paper").replace(**{
        "sim.t_end": 0.05, "sim.t_skip": 0.0, "sim.control_period": 1e-4, "controller.kind": "pid",
        "controller.kp": 2000.0, "controller.ki": 0.0, "controller.kd": 0.0, "sim.force": True, **over})


@pytest.mark.parametrize("cylinder", ["load-pressure", "two-chamber"])
def test_a_python_law_result_has_exactly_the_builtin_runs_signals(cylinder):
    sc = pid_p(**{"plant.cylinder": cylinder})
    ref = ehpy.simulate(sc)
    r = ehpy.simulate(sc, controller=P(2000.0))
    assert r.status == ref.status == 0
    assert list(r.signals) == list(ref.signals)
    assert ("pa" in r.signals) == ("pb" in r.signals) == (cylinder == "two-chamber")
    for s in ref.signals:
        np.testing.assert_array_equal(r[s], ref[s], err_msg=s)
    assert list(r.metrics) == list(ref.metrics)
    # in a batch too
    m = np.array([8.0, 12.0])
    b0 = ehpy.simulate_batch(sc, {"plant.m": m}, keep="trajectories")
    b1 = ehpy.simulate_batch(sc, {"plant.m": m}, keep="trajectories", controller=P(2000.0))
    assert list(b1.trajectories) == list(b0.trajectories) == list(ref.signals)
    for s in b0.trajectories:
        np.testing.assert_array_equal(b1[s], b0[s], err_msg=s)


def test_the_model_builds_the_law_run_and_keeps_its_signals():
    sc = pid_p()
    r = sc.model_impl.run(sc, controller=P(2000.0))
    assert isinstance(r, ehpy.Result) and r.status == 0 and hasattr(r, "law_signals")
    assert r.kind == sc.model and r.scenario_text == sc.to_toml()
    assert list(r.signals) == sc.model_impl.signal_names(sc.resolved)


def test_a_model_without_python_laws_refuses_one():
    sc = ehpy.Scenario.builtin("hydcyl").replace(**{"sim.t_end": 0.002})
    assert not sc.model_impl.python_laws
    with pytest.raises(ehpy.ScenarioError, match=r'model.*"servo" or "pump-fed"'):
        ehpy.simulate(sc, controller=P(1.0))
    with pytest.raises(ehpy.ScenarioError, match=r'model.*"servo" or "pump-fed"'):
        ehpy.simulate_batch(sc, {}, controller=P(1.0))
