"""What an install says about itself (ehpy.build_info(), `ehpy --version`), checked against what
the CPU and the files say independently; and its record in a study's study.json, outside the
study's identity (docs/api.md, docs/studies.md)."""

import json
import platform
import re
import subprocess
import sys
from pathlib import Path

import ehpy
import pytest
from ehpy import study as st
from ehpy.study import chunks as study_chunks
from study_helpers import SHORT

X86 = platform.machine().lower() in ("x86_64", "amd64")


def _cpu_flags():
    """The CPU's feature flags as the OS reports them (lower case), or None where unknown."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() in ("flags", "Features"):
                return set(value.split())
        return set()
    if sys.platform == "darwin":
        flags = set()
        for key in ("machdep.cpu.features", "machdep.cpu.leaf7_features"):
            p = subprocess.run(["sysctl", "-n", key], capture_output=True, text=True, check=False)
            flags |= {f.lower().replace(".", "_") for f in p.stdout.split()}
        return flags
    return None


def test_build_info_names_this_install():
    info = ehpy.build_info()
    assert set(info) == {"version", "commit", "target_arch", "target_features", "simd_path"}
    assert info["version"] == ehpy.__version__
    assert re.fullmatch(r"[0-9a-f]{40}|unknown", info["commit"]), info["commit"]
    assert info["target_arch"] == ("x86_64" if X86 else info["target_arch"])
    assert all(isinstance(f, str) for f in info["target_features"])


def test_the_batch_takes_the_best_path_this_cpu_offers():
    flags = _cpu_flags()
    if X86 and flags is None:
        pytest.skip("no independent record of this CPU's features on this OS")
    if not X86:
        want = "portable"  # the vector loops exist for x86_64 only
    elif {"avx512f", "fma"} <= flags:
        want = "avx512"
    elif {"avx2", "fma"} <= flags:
        want = "avx2"
    else:
        want = "portable"
    assert ehpy.build_info()["simd_path"] == want, sorted(flags or ())


@pytest.mark.skipif(not X86, reason="x86_64 baseline")
def test_compiled_for_the_x86_64_baseline():
    # AVX anywhere but in the run-time chosen loops would crash an older CPU (SIGILL); a build
    # with -C target-cpu=native shows here
    features = set(ehpy.build_info()["target_features"])
    assert "sse2" in features
    assert not features & {"avx", "avx2", "fma", "avx512f"}, sorted(features)


def test_version_prints_the_build():
    p = subprocess.run([sys.executable, "-m", "ehpy", "--version"], capture_output=True, text=True,
                       timeout=120, check=False)
    assert p.returncode == 0, p.stderr
    info = ehpy.build_info()
    line = p.stdout.strip()
    assert "\n" not in line, p.stdout
    assert line.startswith(f"ehpy {ehpy.__version__} ")
    assert f"commit {info['commit']}" in line and f"SIMD path {info['simd_path']}" in line
    assert " ".join(info["target_features"]) in line


def _study(n):
    return {"scenario": "paper", "n": n, "seed": 5, "sampler": "random", "controllers": ["backstepping-dob"],
            "set": dict(SHORT), "vary": {"plant.m": {"dist": "uniform", "low": 8.0, "high": 12.0}},
            "output": {"envelope": 0, "plots": False}}


def test_study_json_records_the_build_of_each_chunk(tmp_path):
    res = st.run_study(_study(6), out=tmp_path / "s", chunk_size=4, progress=False, threads=1)
    manifest = json.loads((res.out.dir / "study.json").read_text())
    assert manifest["complete"]
    assert manifest["builds"] == [{"build": ehpy.build_info(), "chunks": [[0, 4], [4, 6]]}]


def test_builds_that_differ_are_recorded_apart_and_leave_the_study_the_same(tmp_path, monkeypatch):
    # two workers that take different paths (as on a mixed cluster): one study, its numbers equal
    mine = ehpy.build_info()
    other = {**mine, "simd_path": "portable" if mine["simd_path"] != "portable" else "avx2"}
    calls = iter([other, mine, other])
    monkeypatch.setattr(study_chunks, "build_info", lambda: next(calls))
    mixed = st.run_study(_study(9), out=tmp_path / "mixed", chunk_size=3, progress=False, threads=1)
    monkeypatch.undo()
    plain = st.run_study(_study(9), out=tmp_path / "plain", chunk_size=3, progress=False, threads=1)
    m = json.loads((mixed.out.dir / "study.json").read_text())
    p = json.loads((plain.out.dir / "study.json").read_text())
    assert m["builds"] == [{"build": other, "chunks": [[0, 3], [6, 9]]}, {"build": mine, "chunks": [[3, 6]]}]
    assert m["hash"] == p["hash"] and m["study"] == p["study"]
    assert mixed.metrics.equals(plain.metrics)
