"""ehpy.fit on a two-chamber plant from logged chamber pressures (docs/linear.md, fit): the
plant's x3 is pA - (ab/aa)·pB (docs/model.md), so pA - pB is not it; the fit must recover the
valve gain that made the data."""

import ehpy
import numpy as np
import pytest
from ehpy.analysis.fit import replay


def test_fit_from_pa_pb_on_the_lab_cylinder_recovers_kv():
    sc = ehpy.Scenario.builtin("lab-servo").replace(**{"disturbance.offset": 0.0, "disturbance.amplitude": 0.0,
                                                       "sim.delay": 0, "noise.position_quant": 0.0})
    t = np.arange(2001) * 1e-4
    u = 0.2 * np.sin(2 * np.pi * 40 * t)
    r = replay(sc.replace(**{"plant.kv": 1.4e-5}), t, u)
    # the area ratio matters here: with it pA - pB differs from the load pressure by far more than noise
    ratio = sc.get("plant.ab") / sc.get("plant.aa")
    assert ratio == pytest.approx(0.59, abs=0.01)
    np.testing.assert_allclose(r["x3"], r["pa"] - ratio * r["pb"], rtol=0, atol=1e-6 * np.ptp(r["x3"]))
    res = ehpy.fit({"t": t, "u": u, "y": r["x1"], "pa": r["pa"], "pb": r["pb"]}, sc, ["plant.kv"])
    assert res.estimates["plant.kv"] == pytest.approx(1.4e-5, rel=1e-6)
    assert set(res.measured) == {"y", "pa", "pb"}
