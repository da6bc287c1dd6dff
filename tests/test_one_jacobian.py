"""One Jacobian (docs/numerics.md, the sampled-loop check): the step-size guidance and
``ehpy.linearize`` take the lab loop's matrices from the same differences of the core's own
right-hand side, so they give the same spectral radius at the same point; on the paper's plant
that radius is the closed form's. The lab plant's differences themselves are held to a Jacobian of
equations written out in the test suite (test_linear_lab.py)."""

from __future__ import annotations

import warnings

import ehpy
import numpy as np
import pytest
from ehpy import _core
from ehpy.analysis import linear

pytest.importorskip("control")


def _radius_at_guidance_point(sc: ehpy.Scenario) -> float:
    x3, xv, u, _ = _core.servo_operating_point(*sc.core_args())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", linear.LinearizationWarning)
        m = linear.closed_matrices(sc, x3, xv, u)
    return float(np.max(np.abs(np.linalg.eigvals(m.a))))


@pytest.mark.parametrize("kw", [{}, {"sim.delay": 0}, {"plant.valve_wn": 0.0}, {"sim.delay": 2}])
def test_lab_servo_guidance_and_linearize_agree(kw):
    sc = ehpy.Scenario.builtin("lab-servo").replace(**kw)
    rho, _ = _core.servo_guidance(*sc.core_args())["sampled_loop"]
    assert rho == pytest.approx(_radius_at_guidance_point(sc), rel=1e-9)


def test_lab_servo_verdict_says_the_valve_makes_it_ring():
    # the servo valve's dynamics and the delay put a pole outside the unit circle (the closed
    # form, without them, said 0.9974); the load-pressure plant alone is stable there, so the
    # run goes ahead with a warning rather than a refusal
    sc = ehpy.Scenario.builtin("lab-servo")
    g = _core.servo_guidance(*sc.core_args())
    rho, safe = g["sampled_loop"]
    assert 1.0 < rho < 1.01
    assert safe is not None and 2e-5 < safe < 1e-4
    assert g["verdict"] == "inaccurate"
    assert "diverges" in g["warnings"][0] and "not refused" in g["warnings"][0]
    no_valve = _core.servo_guidance(*sc.replace(**{"plant.valve_wn": 0.0}).core_args())
    assert no_valve["sampled_loop"][0] < 1.0


@pytest.mark.parametrize("kw", [{}, {"controller.kind": "pid"}, {"controller.l3": 300.0}])
def test_paper_guidance_is_the_closed_form_and_linearize(kw):
    # the paper's plant keeps the closed form; the core's differences give its radius
    sc = ehpy.Scenario.builtin("paper").replace(**{"sim.control_period": 1e-4, "controller.velocity": "measured",
                                                   "disturbance.offset": 800.0, **kw})
    rho, _ = _core.servo_guidance(*sc.core_args())["sampled_loop"]
    assert rho == pytest.approx(_radius_at_guidance_point(sc), rel=1e-7)
