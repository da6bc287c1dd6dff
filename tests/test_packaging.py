"""What ships: the sdist holds everything its build needs (and nothing built), and the release
workflow builds and tests a wheel for every platform the README names, plus the sdist. Both are
read from the repository, so they are skipped where the tests run outside a checkout."""

import shutil
import subprocess
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
WORKFLOW = ROOT / ".github" / "workflows" / "release.yml"
checkout = pytest.mark.skipif(not (ROOT / "Cargo.toml").is_file(), reason="not run from a checkout")


def _tracked(*dirs):
    """The repository's files under `dirs`, as git lists them (untracked files count too)."""
    p = subprocess.run(["git", "-C", str(ROOT), "ls-files", "--cached", "--others", "--exclude-standard", *dirs],
                       capture_output=True, text=True, check=False)
    if p.returncode != 0:
        pytest.skip("not a git checkout")
    return {f for f in p.stdout.splitlines() if (ROOT / f).is_file()}


@checkout
def test_the_sdist_holds_what_its_build_needs(tmp_path):
    maturin = shutil.which("maturin")
    if maturin is None:
        pytest.skip("maturin not on PATH (pip install maturin)")
    subprocess.run([maturin, "sdist", "--out", str(tmp_path)], cwd=ROOT, check=True, capture_output=True,
                   timeout=300)
    (sdist,) = tmp_path.glob("ehpy-*.tar.gz")
    with tarfile.open(sdist) as tf:
        names = tf.getnames()
        top = names[0].split("/")[0]
        files = {n[len(top) + 1:] for n in names if n.startswith(top + "/")}
        cargo = tf.extractfile(f"{top}/Cargo.toml").read().decode()
    needed = {"pyproject.toml", "Cargo.toml", "Cargo.lock", "build.rs", "README.md", "LICENSE",
              "crates/ehcore/Cargo.toml"}
    needed |= {f for f in _tracked("src", "crates/ehcore/src") if f.endswith(".rs")}
    needed |= {f for f in _tracked("python/ehpy") if not f.endswith((".so", ".pyd"))}
    assert not needed - files, sorted(needed - files)
    built = [f for f in files if f.startswith(("target/", ".venv", ".ci-venv", ".wheel-")) or
             f.endswith((".so", ".pyd", ".whl")) or "__pycache__" in f]
    assert not built, built
    # the workspace the sdist builds has the core as a member, with its path dependency
    assert '"crates/ehcore"' in cargo and 'path = "crates/ehcore"' in cargo, cargo


def _workflow():
    yaml = pytest.importorskip("yaml")
    return yaml.safe_load(WORKFLOW.read_text())


def _runs(job):
    return "\n".join(s.get("run", "") for s in job["steps"])


@pytest.mark.skipif(not WORKFLOW.is_file(), reason="not run from a checkout")
def test_release_builds_and_tests_a_wheel_for_every_platform():
    wf = _workflow()
    wheel = wf["jobs"]["wheel"]
    lanes = {(m["os"], m["target"], m["manylinux"]) for m in wheel["strategy"]["matrix"]["include"]}
    assert lanes == {("linux", "x86_64", "2014"), ("linux", "aarch64", "2014"), ("macos", "x86_64", ""),
                     ("macos", "aarch64", ""), ("windows", "x64", "")}
    runners = {(m["os"], m["target"]): m["runner"] for m in wheel["strategy"]["matrix"]["include"]}
    # each lane tests its own wheel on its own CPU: aarch64 and Intel/Apple macOS runners
    assert runners[("linux", "aarch64")].endswith("-arm") and runners[("macos", "x86_64")].endswith("-intel")
    steps = wheel["steps"]
    build = next(i for i, s in enumerate(steps) if s.get("uses", "").startswith("PyO3/maturin-action@"))
    assert steps[build]["with"]["manylinux"].startswith("${{ matrix.manylinux")
    test = next(i for i, s in enumerate(steps) if "pytest" in s.get("run", ""))
    assert test > build and "dist/ehpy-*.whl" in steps[test]["run"]
    sdist = wf["jobs"]["sdist"]
    assert any(s.get("with", {}).get("command") == "sdist" for s in sdist["steps"])
    assert "pip install dist/ehpy-*.tar.gz" in _runs(sdist)
    # built for each platform's baseline: the fast loops are chosen at run time
    assert "target-cpu" not in WORKFLOW.read_text()
    publish = wf["jobs"]["publish"]
    assert set(publish["needs"]) == {"wheel", "sdist"} and "refs/tags/" in publish["if"]
