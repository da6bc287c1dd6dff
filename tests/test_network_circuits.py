"""The built-in circuits written as networks (ehpy.models.circuit.as_network): the translation is
checked against the circuit core with the SciPy network reference, and the network core against
the circuit core (the pinned golden runs), to 1e-12 of scale."""

from __future__ import annotations

from typing import Any

import ehpy
import numpy as np
import pytest
from ehpy import Scenario
from ehpy.models.circuit import as_network
from reference_network import Reference


def _pairs(r: ehpy.Result) -> list[tuple[str, np.ndarray]]:
    n = r["p3"].shape[1]
    out = [("p_P1", r["p1"]), ("q_pump", r["q_pump"])]
    for i in range(n):
        out += [(f"p_P2_{i + 1}", r["p2"][:, i]), (f"p_P3_{i + 1}", r["p3"][:, i]), (f"q_valve_{i + 1}", r["q"][:, i])]
    return out


def _rod(signals: Any, length: float) -> list[tuple[str, np.ndarray]]:
    # the ends' positions give the centre and the tilt; the rod records them too
    return [("z", 0.5 * (signals["x_a"] + signals["x_b"])), ("theta", (signals["x_b"] - signals["x_a"]) / length),
            ("z", signals["z_rod"]), ("theta", signals["theta_rod"]), ("z_dot", signals["z_dot_rod"]),
            ("theta_dot", signals["theta_dot_rod"])]


def _close(got: np.ndarray, want: np.ndarray, tol: float, name: str) -> None:
    scale = max(float(np.max(np.abs(want))), 1e-300)
    err = float(np.max(np.abs(np.asarray(got) - want))) / scale
    assert err <= tol, f"{name}: {err:.3g} of scale {scale:.3g}"


@pytest.mark.parametrize("name, t_end, tol", [("hydcyl", 0.06, 1e-9), ("hydcyl4", 0.01, 3e-9), ("hydrod", 0.01, 1e-8)])
def test_translation_runs_like_the_circuit(name, t_end, tol):
    """The reference integrates the translated network; the circuit core its own model."""
    sc = Scenario.builtin(name).replace(**{"sim.t_end": t_end})
    r = ehpy.simulate(sc)
    net = Scenario(as_network(sc.resolved), f"builtin:{name}")
    t, s = Reference(net.resolved).run()
    assert np.allclose(t, r.t, rtol=0, atol=1e-12)
    for key, want in _pairs(r):
        # a valve flow near a closed edge is cd·A·ssqrt(Δp) with Δp near 0: it magnifies the
        # reference's pressure error (measured 2.5e-7 on hydrod, 1.7e-11 for its pressures)
        _close(s[key], want, 1e-6 if key.startswith("q_valve") and "rod" in sc.resolved else tol, key)
    if "rod" in sc.resolved:
        for key, got in _rod(s, sc.get("rod.length")):
            _close(got, r[key], tol, key)


def test_translation_refuses_what_a_network_cannot_say():
    sc = Scenario.builtin("hydcyl4")
    with pytest.raises(ehpy.ScenarioError, match="one fluid density"):
        as_network(sc.replace(**{"cylinder[2].rho": 900.0}).resolved)
    with pytest.raises(ehpy.ScenarioError, match='"euler" or "rk4"'):
        as_network(sc.replace(**{"sim.method": "implicit", "sim.force": True}).resolved)


@pytest.mark.parametrize("name", ["hydcyl", "hydcyl4", "hydrod"])
def test_network_core_runs_the_circuits(name):
    """The network core on the translated circuits against the circuit core (whose runs the
    golden set pins), to 1e-12 of scale (measured: 2e-15 hydcyl, 3.3e-15 hydcyl4, 3.5e-14 hydrod)."""
    sc = Scenario.builtin(name)
    r = ehpy.simulate(sc)
    n = ehpy.simulate(Scenario(as_network(sc.resolved), f"builtin:{name}"))
    assert n.status == 0 and r.status == 0
    for key, want in _pairs(r):
        _close(n[key], want, 1e-12, key)
    if "rod" in sc.resolved:
        for key, got in _rod(n.signals, sc.get("rod.length")):
            _close(got, r[key], 1e-12, key)
