"""A servo key's bound is declared once: the core's own checks (exported by
``_core.servo_schema()``), a tighter front bound written beside the key in the schema, and the
plant's bound shared with the controller's model; what the two-chamber plant reads in place of
ap, vt and ctl is one table (``TWO_CHAMBER_READS``), which the core's runs bear out."""

import ast
from pathlib import Path

import ehpy
import numpy as np
import pytest
from ehpy.models import servo

# no end stops: a chamber area of ap must not meet the stop-volume check
LAB = {"sim.t_end": 0.05, "sim.t_skip": 0.0, "plant.x_min": -np.inf, "plant.x_max": np.inf}


def _spec(key):
    return servo.ServoModel("servo").key_spec({}, key)


def test_the_plant_and_its_controller_model_take_one_bound_per_key():
    for k in servo.PLANT_MODEL:
        p, m, both = _spec(f"plant.{k}"), _spec(f"controller.model.{k}"), _spec(f"plant+model.{k}")
        assert (p.gt, p.ge) == (m.gt, m.ge) == (both.gt, both.ge), k
    # the core checks plant.w >= 0 but its model's w > 0; the model's k >= 0 only on the plant
    with pytest.raises(ehpy.ScenarioError, match=r"plant\.w.*> 0"):
        ehpy.Scenario.builtin("paper").replace(**{"plant.w": 0.0})
    with pytest.raises(ehpy.ScenarioError, match=r"controller\.model\.k.*>= 0"):
        ehpy.Scenario.builtin("paper").replace(**{"controller.model.k": -1.0})


def test_front_bounds_are_written_beside_the_keys_not_in_a_list():
    tree = ast.parse(Path(servo.__file__).read_text())
    for node in ast.walk(tree):
        if isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            if any(getattr(t, "id", None) == "FRONT_BOUNDS" for t in targets):
                assert not isinstance(node.value, ast.Dict), "FRONT_BOUNDS is read from the schema"
    # the computed table still names every tightening, e.g. one declared with Core(ge=0)
    assert servo.FRONT_BOUNDS["controller.kaw"] == {"ge": 0}
    assert servo.FRONT_BOUNDS["plant.w"] == {"gt": 0}


@pytest.mark.parametrize("src", [k for k, (_, _, f) in servo.TWO_CHAMBER_READS.items() if f is not None])
def test_a_two_chamber_key_left_zero_is_the_stand_in_the_core_uses(src):
    _, pair, factor = servo.TWO_CHAMBER_READS[src]
    base = ehpy.Scenario.builtin("lab-servo").replace(**LAB)
    p = base.resolved["plant"]
    for key in pair:
        zero = base.replace(**{f"plant.{key}": 0.0})
        stand = base.replace(**{f"plant.{key}": factor * p[src]})
        assert servo.two_chamber_value(zero.resolved["plant"], key) == factor * p[src]
        a, b = ehpy.simulate(zero), ehpy.simulate(stand)
        assert a.status == b.status == 0
        for s in ("x1", "pa", "pb"):
            np.testing.assert_array_equal(a[s], b[s])


def test_the_shadowing_messages_name_the_keys_read_instead():
    lab = ehpy.Scenario.builtin("lab-servo").resolved
    m = servo.ServoModel("servo")
    assert "areas are plant.aa and plant.ab (ap only stands in" in m.unused(lab, "plant.ap")
    assert "volumes are plant.va0 and plant.vb0 (vt/2 only stands in" in m.unused(lab, "plant.vt")
    assert "leakage is plant.cil and plant.cel" in m.unused(lab, "plant.ctl")
    assert m.unused(lab, "plant.aa") is None and m.unused(lab, "plant.m") is None
    paper = ehpy.Scenario.builtin("paper").resolved
    assert m.unused(paper, "plant.ap") is None
