"""The command line: outputs, exit codes, and one clear line for every bad input (docs/cli.md)."""

import os
import subprocess
import sys

import ehpy
import numpy as np
import pytest


def ehpy_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "ehpy", *args], check=False, capture_output=True, text=True, cwd=cwd, timeout=300)


def test_simulate_writes_npz_csv_and_plot(tmp_path):
    sc = tmp_path / "s.toml"
    sc.write_text(ehpy.scenario.builtin_text("paper").replace("t_end = 2.0", "t_end = 0.6"))
    p = ehpy_cli("simulate", str(sc), "--out", str(tmp_path / "r.npz"), "--plot", str(tmp_path / "r.png"))
    assert p.returncode == 0, p.stderr
    assert "max_abs_e" in p.stdout
    z = np.load(tmp_path / "r.npz")
    for k in ("t", "x1", "x2", "x3", "yd", "e", "u", "v_hat", "d", "d_hat", "d3_hat", "V3", "status", "scenario"):
        assert k in z.files, k
    assert int(z["status"]) == 0
    # the stored scenario text is a scenario that loads and reproduces the run
    again = ehpy.Scenario.loads(str(z["scenario"]))
    r = ehpy.simulate(again)
    np.testing.assert_array_equal(r["x1"], z["x1"])
    assert (tmp_path / "r.png").stat().st_size > 10_000
    p = ehpy_cli("simulate", str(sc), "--out", str(tmp_path / "r.csv"))
    assert p.returncode == 0, p.stderr
    data = np.genfromtxt(tmp_path / "r.csv", delimiter=",", names=True)
    np.testing.assert_array_equal(data["x1"], z["x1"])
    # written through a temporary file, but with the mode a plain write would give
    mask = os.umask(0)
    os.umask(mask)
    for name in ("r.npz", "r.csv", "r.png"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o666 & ~mask, name


def test_scenarios_list_and_show():
    p = ehpy_cli("scenarios")
    assert p.returncode == 0 and "paper" in p.stdout
    p = ehpy_cli("scenarios", "show", "paper")
    assert p.returncode == 0
    assert ehpy.Scenario.loads(p.stdout).get("controller.k1") == 350.0


def test_scenarios_lists_studies_too_and_shows_one_as_a_file(tmp_path):
    from ehpy.study import load_study
    p = ehpy_cli("scenarios")
    assert p.returncode == 0
    # each description is its file's first sentence, not its first comment line cut mid-sentence
    assert "a 16-bit" in p.stdout and "(docs/model.md)." in p.stdout
    for name in ("robustness", "sensitivity", "tune"):
        assert f"  {name} " in p.stdout
    p = ehpy_cli("scenarios", "show", "robustness")
    assert p.returncode == 0
    (tmp_path / "mine.toml").write_text(p.stdout)
    assert load_study(str(tmp_path / "mine.toml")).n == load_study("robustness").n
    p = ehpy_cli("scenarios", "show", "robustness", "--all")
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "--all" in p.stderr
    p = ehpy_cli("scenarios", "show")
    assert p.returncode == 2 and "None" not in p.stderr and "robustness" in p.stderr


def test_stability_prints_gamma_and_bound():
    p = ehpy_cli("stability", "paper")
    assert p.returncode == 0, p.stderr
    assert "condition holds" in p.stdout and "gamma = 1490" in p.stdout and "ultimate bound" in p.stdout
    p = ehpy_cli("stability", "paper", "--set", "controller.l0=1e-7")
    assert p.returncode == 3 and "FAILS" in p.stdout  # a failing condition is a result: exit 3


BAD = [
    ("[plant]\nmass = 3\n", "plant.mass", "unknown key"),
    ("[plant]\nm = \"heavy\"\n", "plant.m", "must be a number"),
    ("[plant]\nm = nan\n", "plant.m", "finite"),
    ("[plant]\nm = 0.0\n", "plant.m", "> 0"),
    ("[plant]\nvt = -1e-5\n", "plant.vt", "> 0"),
    ("[plant]\nbeta_e = 0\n", "plant.beta_e", "> 0"),
    ("[sim]\ndt = 0\n", "sim.dt", "> 0"),
    ("[sim]\nt_end = 1.0\ndt = 3e-5\n", "sim.t_end", "multiple of sim.dt"),
    ("[controller]\nkind = \"lqr\"\n", "controller.kind", "backstepping-dob"),
    ("[reference]\nkind = \"square\"\n", "reference.kind", "sine"),
    ("[sim]\nmethod = \"rk45\"\n", "sim.method", "rk4"),
    ("model = \"servo\"\n[sim\nt_end = 1\n", "line 2", "TOML syntax error"),
    ("[controller]\nlevant_order = 3\n", "controller.levant_order", "one of 1, 2"),
    ("[controller]\nkind = \"none\"\nu = {t = [0.0, 0.123456789], u = [0, 1]}\n[sim]\nt_end = 1.0\n",
     "controller.u", "not on the time grid"),
    ("[sim]\nt_end = 1000.0\ndt = 1e-6\nsave_every = 1\n", "sim.save_every", "GB"),
]


@pytest.mark.parametrize("text, key, why", BAD, ids=[b[1] for b in BAD])
def test_bad_input_is_one_line_exit_2(tmp_path, text, key, why):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    p = ehpy_cli("simulate", str(f))
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert str(f) in lines[0] and key in lines[0] and why in lines[0], lines[0]
    assert "Traceback" not in p.stderr


def test_missing_file_and_unknown_builtin(tmp_path):
    p = ehpy_cli("simulate", str(tmp_path / "nope.toml"))
    assert p.returncode == 2 and "no such file" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    p = ehpy_cli("simulate", "papr")
    assert p.returncode == 2 and "built-in" in p.stderr


def test_bad_output_suffix_refused_before_running(tmp_path):
    p = ehpy_cli("simulate", "paper", "--out", str(tmp_path / "r.txt"))
    assert p.returncode == 2 and ".npz" in p.stderr
    assert not (tmp_path / "r.txt").exists()


def test_python_api_errors_are_scenario_errors():
    with pytest.raises(ehpy.ScenarioError, match="plant.m"):
        ehpy.Scenario.builtin("paper").replace(**{"plant.m": -1.0})
    with pytest.raises(ehpy.ScenarioError, match="unknown key"):
        ehpy.Scenario.builtin("paper").replace(**{"plant.mass": 1.0})


def test_result_to_xarray():
    pytest.importorskip("xarray")
    r = ehpy.simulate(ehpy.Scenario.builtin("paper").replace(**{"sim.t_end": 0.1, "sim.t_skip": 0.0}))
    ds = r.to_xarray()
    np.testing.assert_array_equal(ds["x1"].values, r["x1"])
    assert ds.attrs["status"] == 0


def test_every_subcommand_has_a_section_in_the_cli_page():
    import argparse
    from pathlib import Path
    page = (Path(__file__).resolve().parents[1] / "docs" / "cli.md").read_text()
    from ehpy import cli
    sub = next(a for a in cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name in sub.choices:
        assert f"## `ehpy {name}`" in page, f"docs/cli.md has no section for ehpy {name}"


@pytest.mark.parametrize("argv", [
    ["linearize", "paper", "--plot", "{f}/bode.png"],
    ["linearize", "paper", "--plot", "{d}/missing/bode.png"],
    ["frequency-response", "paper", "--out", "{f}/fr"],
    ["frequency-response", "paper", "--plot", "{f}/fr.png"],
    ["tune", "tune", "--out", "{f}/t"],
    ["reproduce", "--out", "{f}/r"],
    ["fit", "{d}/log.csv", "--scenario", "paper", "--keys", "plant.kv", "--out", "{f}"],
    ["frequency-response", "paper", "--threads", "0"],
    ["fit", "{d}/log.csv", "--scenario", "paper", "--keys", "plant.kv", "--threads", "0"],
])
def test_bad_outputs_and_thread_counts_are_bad_input_before_any_work(tmp_path, capsys, argv):
    from ehpy import cli
    f = tmp_path / "a-file"
    f.write_text("x")
    argv = [a.format(f=f, d=tmp_path) for a in argv]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("ehpy: error: --") and err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]  # nothing made


def test_simulate_runs_a_python_law_and_says_when_it_raises(tmp_path):
    # the law is the built-in PID's P part with feed-forward: it must track, and its plot names it
    (tmp_path / "laws.py").write_text(
        "def pd(t, meas, ref, state):\n    return 500.0 * (ref['yd'] - meas['y']) + 97.0 * ref['yd_dot']\n"
        "def bad(t, meas, ref, state):\n    return meas['v']\n")
    run = ["simulate", "paper", "--set", "sim.control_period=1e-4", "--set", "sim.t_end=0.6", "--set", "sim.t_skip=0.1"]
    p = ehpy_cli(*run, "--controller", "laws.py:pd", "--out", "r.npz", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    r = np.load(tmp_path / "r.npz")
    assert np.max(np.abs(r["e"])) < 1e-3  # 2 cm sine tracked to under 1 mm
    builtin = ehpy_cli(*run, "--out", "b.npz", cwd=tmp_path)
    assert builtin.returncode == 0 and not np.array_equal(np.load(tmp_path / "b.npz")["u"], r["u"])
    p = ehpy_cli(*run, "--controller", "laws.py:bad", cwd=tmp_path)
    assert p.returncode == 3 and p.stderr.count("\n") == 1 and "KeyError: 'v'" in p.stderr
    for spec in ("laws.py", "laws.py:nope", "missing.py:pd"):
        p = ehpy_cli(*run, "--controller", spec, cwd=tmp_path)
        assert p.returncode == 2 and p.stderr.count("\n") == 1 and "--controller" in p.stderr
    p = ehpy_cli("simulate", "paper", "--controller", "laws.py:pd", cwd=tmp_path)
    assert p.returncode == 2 and "sim.control_period" in p.stderr
