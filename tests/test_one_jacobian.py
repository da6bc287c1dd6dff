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


def _map_written_out(lin: dict, period: float, delay: int) -> np.ndarray:
    """The sampled loop's one-period map assembled here, not in the core: the plant by zero-order
    hold (scipy.linalg.expm of [[A, bu], [0, 0]]·T), the law at the samples from what it read
    `delay` periods ago (every channel delayed, unused ones add zero eigenvalues), the observers
    by one Euler step of T."""
    from scipy.linalg import expm
    a, bu, cm = lin["a"], lin["bu"][:, 0], lin["cm"]
    km, ko, gm, go = lin["km"][0], lin["ko"][0], lin["gm"], lin["go"]
    npl, no, nch = a.shape[0], go.shape[0], cm.shape[0]
    aug = np.zeros((npl + 1, npl + 1))
    aug[:npl, :npl], aug[:npl, npl] = a, bu
    e = expm(aug * period)
    phi, gam = e[:npl, :npl], e[:npl, npl]
    n = npl + no + delay * nch
    read = np.zeros((nch, n))  # what the law reads at a sample, from the state
    if delay == 0:
        read[:, :npl] = cm
    else:
        read[:, npl + no + (delay - 1) * nch:] = np.eye(nch)
    k = km @ read
    k[npl:npl + no] += ko
    m = np.zeros((n, n))
    m[:npl, :npl] = phi
    m[:npl] += np.outer(gam, k)
    m[npl:npl + no] = period * (gm @ read)
    m[npl:npl + no, npl:npl + no] += np.eye(no) + period * go
    for d in range(delay):
        r0 = npl + no + d * nch
        if d == 0:
            m[r0:r0 + nch, :npl] = cm
        else:
            m[r0:r0 + nch, r0 - nch:r0] = np.eye(nch)
    return m


@pytest.mark.parametrize("kw", [{}, {"sim.delay": 0}, {"sim.delay": 3}, {"plant.valve_wn": 0.0}])
def test_lab_servo_radius_against_a_map_written_out_with_scipy(kw):
    """Independent of the core's map (solve/jacobian.rs sampled_map) and of linear.py's: the
    one-period map is assembled in this test with SciPy's expm from the Jacobian's halves. The
    halves themselves are held to the plant's equations written out entry by entry in the Rust
    test lab_plant_is_its_equations_written_out, and the linear model to the run's own ~260 Hz
    oscillation in test_linear_lab.py."""
    sc = ehpy.Scenario.builtin("lab-servo").replace(**kw)
    args = sc.core_args()
    _, _, u, x = _core.servo_operating_point(*args)
    lin = _core.servo_linearization(*args, 0.0, x, u, 0.0)
    sim = sc.resolved["sim"]
    m = _map_written_out(lin, sim["control_period"], int(sim["delay"]))
    rho_ref = float(np.max(np.abs(np.linalg.eigvals(m))))
    rho, _ = _core.servo_guidance(*args)["sampled_loop"]
    assert rho == pytest.approx(rho_ref, rel=1e-9)


def test_stability_prints_the_radius_linearize_gives():
    """`ehpy stability lab-servo` prints the guidance's radius; `ehpy.linearize` at the same
    point (the guidance's operating point) gives it to 1e-6 (issue 22: 0.9974 against 1.0047
    before, at different points and from different Jacobians)."""
    import re

    from test_cli import ehpy_cli
    p = ehpy_cli("stability", "lab-servo")
    m = re.search(r"sampled loop \(plant held .*?\): spectral radius ([\d.]+);", p.stdout)
    assert m, p.stdout
    sc = ehpy.Scenario.builtin("lab-servo")
    rho_lin = _radius_at_guidance_point(sc)
    assert float(m.group(1)) == pytest.approx(rho_lin, abs=5e-5)
    rho, _ = _core.servo_guidance(*sc.core_args())["sampled_loop"]
    assert abs(rho - rho_lin) < 1e-6 * rho_lin
    assert rho > 1.0  # the valve and the delay put the 265 Hz pole outside (docs/numerics.md)
