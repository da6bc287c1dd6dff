"""Shared by the study tests: a study dict with overrides merged in, a quiet run of it, and the
check that a bad study is refused with one line before anything is written."""

import pytest
from ehpy import study as st
from ehpy.errors import ScenarioError

# the paper's loop, short: 0.4 s with metrics after 0.1 s
SHORT = {"sim.t_end": 0.4, "sim.t_skip": 0.1}


def servo_study(n, seed, sampler, third_key, third_spec):
    """A paired study of `paper` (with and without the DOB) varying βe, m and one more key."""
    return {
        "scenario": "paper", "n": n, "seed": seed, "sampler": sampler,
        "controllers": ["backstepping-dob", "backstepping"],
        "set": dict(SHORT),
        "vary": {
            "plant.beta_e": {"dist": "uniform", "rel": 0.3},
            "plant.m": {"dist": "uniform", "low": 5.0, "high": 30.0},
            third_key: third_spec,
        },
        "output": {"envelope": 0, "plots": False},
    }


def merged(d, over):
    """`d` with `over` applied; a dict value updates the section of the same name."""
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(d.get(k), dict):
            d[k] = {**d[k], **v}
        else:
            d[k] = v
    return d


def run(spec, tmp_path, name="out", **kw):
    kw.setdefault("progress", False)
    return st.run_study(spec, out=tmp_path / name, **kw)


def assert_refused_before_work(d, tmp_path, key):
    """`d` raises a one-line ScenarioError naming `key`, and leaves no output folder."""
    with pytest.raises(ScenarioError) as ei:
        st.run_study(d, out=tmp_path / "out", progress=False)
    msg = str(ei.value)
    assert "\n" not in msg and key in msg, msg
    assert not (tmp_path / "out").exists()


def interrupt_chunk(monkeypatch, at):
    """Makes the `at`-th call of the chunk function (once) raise KeyboardInterrupt, as Ctrl-C
    would; returns the list of the first runs of the chunks it was called for."""
    calls = []
    real = st.run_chunk
    left = [at]

    def flaky(*a, **k):
        calls.append(a[4])
        if len(calls) == left[0]:
            left[0] = 0
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(st.chunks, "run_chunk", flaky)
    return calls
