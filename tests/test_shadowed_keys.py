"""Keys the two-chamber plant does not read (docs/model.md, Two-chamber cylinder: its
equations use aa, ab, va0, vb0, cil, cel; ap and vt only stand in for a 0, ctl not at all): a
change of one alone moves nothing, so varying it is refused and setting it warns."""

import ehpy
import numpy as np
import pytest
from ehpy import study as st
from ehpy.errors import UnusedKeyWarning

LAB = {"sim.t_end": 0.2, "sim.t_skip": 0.1}


def lab(**over):
    return ehpy.Scenario.builtin("lab-servo").replace(**{**LAB, **over})


@pytest.mark.parametrize("key, value", [("plant.ctl", 1e-12), ("plant.ap", 6e-4), ("plant.vt", 1e-4)])
def test_a_key_the_two_chamber_plant_does_not_read(key, value, tmp_path):
    base = ehpy.simulate(lab())
    with pytest.warns(UnusedKeyWarning, match=rf"{key} = .*changes nothing"):
        moved = lab(**{key: value})
    # the warning is true: the run is the same to the bit
    np.testing.assert_array_equal(ehpy.simulate(moved)["x1"], base["x1"])
    with pytest.raises(ehpy.ScenarioError, match=rf"{key}.*changes nothing"):
        ehpy.simulate_batch(lab(), {key: np.array([value, 2 * value])})
    f = tmp_path / "s.toml"
    f.write_text(f'scenario = "lab-servo"\nn = 2\n[set]\n"sim.t_end" = 0.2\n"sim.t_skip" = 0.1\n'
                 f'[vary]\n"{key}" = {{ dist = "uniform", low = {value}, high = {2 * value} }}\n')
    with pytest.raises(ehpy.ScenarioError, match="changes nothing"):
        st.run_study(f, out=tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_the_keys_it_reads_and_the_model_keys_still_move_the_run():
    base = ehpy.simulate(lab())["x1"]
    for key, value in (("plant.cil", 1e-12), ("plant.aa", 5.5e-4), ("controller.model.ctl", 1e-12),
                       ("plant+model.ap", 6e-4)):
        assert np.max(np.abs(ehpy.simulate(lab(**{key: value}))["x1"] - base)) > 1e-7, key
    # with aa = ab = 0 the plant's areas are ap: then ap is read
    sym = ehpy.Scenario.builtin("paper").replace(**{**LAB, "plant.cylinder": "two-chamber"})
    b = ehpy.simulate_batch(sym, {"plant.ap": np.array([4.812e-4, 6e-4])}, keep="trajectories")
    assert np.max(np.abs(b["x1"][0] - b["x1"][1])) > 1e-7
