"""A run that fails for a known reason (a Python law that raised, a value the scenario refuses)
keeps that reason in the study's table (`reason` column of metrics.parquet) and in summary.md."""

import shutil
from pathlib import Path

import pandas as pd
from ehpy import study as st
from ehpy.law import LAW_ERROR

LAWS = Path(__file__).parent / "laws"


def _study(tmp_path, controllers, vary):
    d = tmp_path / "study"
    d.mkdir(exist_ok=True)
    shutil.copy(LAWS / "paper_laws.py", d / "my_laws.py")
    lines = ['scenario = "paper"', "n = 6", "seed = 4", "controllers = [" + ", ".join(f'"{c}"' for c in controllers) + "]",
             "[set]", '"sim.t_end" = 0.12', '"sim.t_skip" = 0.1', '"sim.control_period" = 1e-4',
             "[vary]", vary, "[output]", "plots = false", "envelope = 0"]
    (d / "study.toml").write_text("\n".join(lines) + "\n")
    return d / "study.toml"


def test_a_raising_law_leaves_its_message_in_the_table_and_the_summary(tmp_path):
    f = _study(tmp_path, ["backstepping-dob", "my_laws.py:Raises"], '"plant.m" = { dist = "uniform", rel = 0.2 }')
    out = tmp_path / "out"
    st.run_study(f, out=out, progress=False, chunk_size=4)
    df = pd.read_parquet(out / "metrics.parquet")
    bad = df[df.controller == "my_laws.py:Raises"]
    good = df[df.controller == "backstepping-dob"]
    assert (bad.status == LAW_ERROR).all() and (good.status == 0).all()
    assert (good.reason == "").all()
    # the message names the law and the time it raised at
    assert all("Raises" in r and " t = " in r for r in bad.reason)
    summary = (out / "summary.md").read_text()
    assert "Why runs failed" in summary and f"6 runs (my_laws.py:Raises, first sample 0): {bad.reason.iloc[0]}" in summary


def test_a_refused_value_leaves_its_reason(tmp_path):
    # each value is in its own range, but a lower end stop above the upper one is no stroke
    f = _study(tmp_path, ["backstepping-dob"], '"plant.x_min" = { dist = "uniform", low = -0.2, high = 0.2 }')
    text = f.read_text().replace("[vary]", '"plant.x_max" = 0.1\n[vary]')
    f.write_text(text)
    out = tmp_path / "out"
    st.run_study(f, out=out, progress=False)
    df = pd.read_parquet(out / "metrics.parquet")
    refused = df[df["plant.x_min"] >= 0.1]
    assert len(refused) > 0 and (refused.status == 3).all()
    assert all("plant.x_min" in r or "plant.x_max" in r for r in refused.reason)
    assert (df[df.status == 0].reason == "").all()
