"""The model protocol: each registered model's names agree with what its runs return."""

from __future__ import annotations

import numpy as np
import pytest
from ehpy import Scenario, ScenarioError, simulate, simulate_batch
from ehpy.models import MODELS, get

SHORT = {"servo": ("paper", {"sim.t_end": 0.05, "sim.t_skip": 0.0}),
         "pump-fed": ("pump-fed", {"sim.t_end": 0.05, "sim.t_skip": 0.0}),
         "circuit": ("hydcyl4", {}),
         "network": ("pump-valve-cylinder", {"sim.t_end": 0.01})}


@pytest.mark.parametrize("name", list(MODELS))
def test_names_match_a_run(name):
    base, changes = SHORT[name]
    sc = Scenario.builtin(base).replace(**changes)
    model = sc.model_impl
    assert model is get(name) and sc.model == name
    r = simulate(sc)
    assert list(r.metrics) == model.metric_names(sc.resolved)
    b = simulate_batch(sc, {}, keep="trajectories")
    for s in model.signal_names(sc.resolved):
        assert model.signal(b.trajectories, s).shape == (1, len(r.t)), s
    assert set(model.envelope_signals(sc.resolved)) <= set(model.signal_names(sc.resolved))
    assert r.status_text == model.statuses.text(r.status) == "ok"


def test_status_two_reads_per_model():
    assert "pressure" in get("servo").statuses.text(2)
    assert "chamber volume" in get("circuit").statuses.text(2)


def test_unknown_model_names_the_allowed_ones():
    with pytest.raises(ScenarioError, match='"servo", "circuit", "pump-fed"'):
        Scenario({"model": "pump"})
    assert np.isfinite(get("circuit").nominal(Scenario.builtin("hydcyl4").resolved, "cylinder[2].k"))
