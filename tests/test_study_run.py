"""Monte-Carlo studies: identical numbers for any thread count, chunking and cluster; Ctrl-C and resume."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import ehpy
import numpy as np
import pandas as pd
import pytest
from ehpy import study as st
from study_helpers import SHORT, servo_study


def study(n=40, **over):
    d = servo_study(n, 3, "sobol", "plant.ctl", {"dist": "loguniform", "low": 1e-14, "high": 3e-13})
    d.update(over)
    return d


def run(d, path, **kw):
    kw.setdefault("progress", False)
    return st.run_study(d, out=path, **kw)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return run(study(), tmp_path_factory.mktemp("ref") / "out", threads=2, chunk_size=40).metrics


def test_threads_give_identical_tables(tmp_path, reference):
    one = run(study(), tmp_path / "t1", threads=1, chunk_size=40).metrics
    pd.testing.assert_frame_equal(one, reference, check_exact=True)


@pytest.mark.parametrize("chunk", [16, 7, 1])
def test_chunk_sizes_give_identical_tables(tmp_path, reference, chunk):
    other = run(study(), tmp_path / "c", threads=2, chunk_size=chunk).metrics
    pd.testing.assert_frame_equal(other, reference, check_exact=True)


def test_noisy_study_is_chunk_invariant(tmp_path):
    d = study(n=32, set={**SHORT, "noise.position_std": 2e-6})
    a = run(d, tmp_path / "a", chunk_size=32).metrics
    b = run(d, tmp_path / "b", chunk_size=16).metrics
    pd.testing.assert_frame_equal(a, b, check_exact=True)


def test_noise_is_paired_and_differs_between_samples(tmp_path):
    """Same noise seed under each controller; every sample its own noise."""
    d = study(n=16, set={**SHORT, "noise.position_std": 2e-6}, controllers=["backstepping-dob", "pid"],
              vary={})
    res = run(d, tmp_path / "n", chunk_size=16)
    df = res.metrics
    assert len(np.unique(df.loc[df["controller"] == "pid", "rmse_e"])) == 16
    quiet = run(study(n=16, controllers=["backstepping-dob", "pid"], vary={}), tmp_path / "q").metrics
    assert len(np.unique(quiet.loc[quiet["controller"] == "pid", "rmse_e"])) == 1


# ---------------------------------------------------------------------------------------------
# Dask


def test_dask_cluster_gives_the_local_table(tmp_path):
    distributed = pytest.importorskip("distributed")
    d = study(n=24, output={"envelope": 4, "plots": False})
    local = run(d, tmp_path / "local", chunk_size=8)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        remote = run(d, tmp_path / "client", client=client, chunk_size=8)
        by_address = run(d, tmp_path / "address", client=cluster.scheduler_address, chunk_size=8)
        threads = client.run(lambda dask_worker: dask_worker.state.nthreads)
    assert set(threads.values()) == {1}
    # each chunk records the build of the worker that ran it (the same install here)
    builds = json.loads((tmp_path / "client" / "study.json").read_text())["builds"]
    assert [b["build"] for b in builds] == [ehpy.build_info()]
    assert sorted(map(tuple, builds[0]["chunks"])) == [(0, 8), (8, 16), (16, 24)]
    pd.testing.assert_frame_equal(remote.metrics, local.metrics, check_exact=True)
    pd.testing.assert_frame_equal(by_address.metrics, local.metrics, check_exact=True)
    assert remote.summary == local.summary
    with np.load(local.out.envelope) as a, np.load(remote.out.envelope) as b:
        np.testing.assert_array_equal(a["e"], b["e"])


# ---------------------------------------------------------------------------------------------
# Ctrl-C in the command line, then --resume


def _ehpy_cmd():
    script = Path(sys.executable).with_name("ehpy")
    return [str(script)] if script.exists() else [sys.executable, "-m", "ehpy.cli"]


# sized so that one chunk takes a quarter second or more on the fastest machines seen (8 ns a
# run-step), so the signal lands before the study ends
LONG = """scenario = "paper"
n = 96
seed = 11
sampler = "lhs"
controllers = ["backstepping-dob", "backstepping"]
chunk_size = 16

[set]
"sim.t_end" = 20.0
"sim.t_skip" = 0.1

[vary]
"plant.m" = { dist = "uniform", low = 5.0, high = 30.0 }
"disturbance.amplitude" = { dist = "normal", mean = 100.0, std = 30.0 }

[output]
envelope = 0
plots = false
"""


def sigint_then_resume(cmd, tmp_path):
    sfile = tmp_path / "long.toml"
    sfile.write_text(LONG)
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen([*cmd, "montecarlo", str(sfile), "--out", str(out), "--threads", "2"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    chunks = out / "chunks"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and p.poll() is None:
        if chunks.is_dir() and any(f.name.startswith("rows-") for f in chunks.iterdir()):
            break
        time.sleep(0.005)
    assert p.poll() is None, "the study finished before it could be interrupted"
    t0 = time.monotonic()
    p.send_signal(signal.SIGINT)
    # the stop is timed to "ehpy: interrupted", printed once the study has cleaned up; the
    # interpreter's shutdown after it scales with the machine and is not the claim
    head = []
    for ln in p.stderr:
        head.append(ln)
        if ln.startswith("ehpy: interrupted"):
            break
    stopped = time.monotonic() - t0
    _, rest = p.communicate(timeout=30)
    err = "".join(head) + rest
    assert stopped < 1.0, (stopped, err)
    assert p.returncode == 130, err
    assert "Traceback" not in err
    names = sorted(f.name for f in chunks.iterdir())
    assert all(f.startswith("rows-") for f in names), names  # no temporary leftovers
    assert 1 <= len(names) < 6
    assert not (out / "metrics.parquet").exists()
    r = subprocess.run([*cmd, "montecarlo", str(sfile), "--out", str(out), "--resume"], check=False, capture_output=True,
                       text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    assert str(out / "metrics.parquet") in r.stdout
    resumed = pd.read_parquet(out / "metrics.parquet")
    whole = run(st.load_study(sfile), tmp_path / "whole").metrics
    pd.testing.assert_frame_equal(resumed, whole, check_exact=True)
    # a different study is refused in that directory, with one line and exit 2
    sfile.write_text(LONG.replace("seed = 11", "seed = 12"))
    r = subprocess.run([*cmd, "montecarlo", str(sfile), "--out", str(out), "--resume"], check=False, capture_output=True,
                       text=True, env=env, timeout=60)
    assert r.returncode == 2 and "different study" in r.stderr and "Traceback" not in r.stderr


def test_ctrl_c_keeps_finished_chunks_and_resume_completes(tmp_path):
    sigint_then_resume(_ehpy_cmd(), tmp_path)
