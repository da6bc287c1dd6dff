"""`ehpy montecarlo --set KEY=VALUE --n N` (docs/cli.md): a built-in study shortened from the
command line, read as if its file said so (resume included), and bad input refused before any
work."""

from __future__ import annotations

import pandas as pd
from ehpy.study.spec import load_study
from test_cli import ehpy_cli


def test_changes_are_read_as_the_study_file_would_say_them():
    spec = load_study("robustness", changes={"sim.t_end": 0.2, "sim.t_skip": 0.05, "n": 8})
    assert spec.n == 8
    assert spec.scenario.get("sim.t_end") == 0.2
    assert spec.scenario.get("sim.t_skip") == 0.05
    base = load_study("robustness")
    # the study's own [set] stays under the changes
    for k, v in base.fixed.items():
        if k not in ("sim.t_end", "sim.t_skip"):
            assert spec.fixed[k] == v
    assert spec.fixed["sim.t_end"] == 0.2


def test_a_shortened_builtin_study_runs_and_resumes_only_with_the_same_changes(tmp_path):
    out = tmp_path / "mc"
    args = ("montecarlo", "robustness", "--set", "sim.t_end=0.1", "--set", "sim.t_skip=0.02", "--n", "4",
            "--out", str(out))
    p = ehpy_cli(*args)
    assert p.returncode in (0, 3), p.stderr
    m = pd.read_parquet(out / "metrics.parquet")
    n_ctl = len(load_study("robustness").controllers)
    assert len(m) == 4 * n_ctl
    # every run that ended on its own ended at the shortened t_end
    done = m[m["status"] == 0]
    assert len(done) > 0
    assert (done["t_stop"] == 0.1).all()
    p = ehpy_cli(*args, "--resume")
    assert p.returncode in (0, 3), p.stderr
    assert "already complete" in p.stdout
    other = ("montecarlo", "robustness", "--set", "sim.t_end=0.12", "--set", "sim.t_skip=0.02", "--n", "4",
             "--out", str(out), "--resume")
    p = ehpy_cli(*other)
    assert p.returncode == 2
    assert "different study" in p.stderr


def test_bad_changes_are_one_line_and_exit_2_with_nothing_written(tmp_path):
    for bad, word in ((("--set", "sim.t_end"), "KEY=VALUE"), (("--set", "plant.nope=3"), "unknown key"),
                      (("--n", "0"), ">= 1")):
        out = tmp_path / "x"
        p = ehpy_cli("montecarlo", "robustness", *bad, "--out", str(out))
        assert p.returncode == 2, (bad, p.stderr)
        assert word in p.stderr
        assert len(p.stderr.strip().splitlines()) == 1, p.stderr
        assert not out.exists()
