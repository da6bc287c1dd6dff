"""``[vary] from_fit`` (docs/robustness.md, "Uncertainty from the rig's data"): a study draws the
fitted keys jointly from the fit's normal distribution, truncated to the bounds, beside its other
[vary] keys; its samples have the fit's means, standard deviations and correlations, and a
changed fit.json is a different study."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import ehpy
import numpy as np
import pytest
from ehpy.analysis.fit import FitResult
from ehpy.study import load_study
from scipy import stats

MEAN = {"plant.fc": 150.0, "plant.fs": 250.0}
SD = {"plant.fc": 2.0, "plant.fs": 5.0}
RHO = -0.7
N = 4000


def write_fit(path: Path, mean=MEAN, sd=SD, rho=RHO, bounds=None, **extra: object) -> Path:
    """A fit.json as ehpy fit writes it (FitResult.to_dict)."""
    keys = list(mean)
    cov = {a: {b: sd[a] * sd[b] * (1.0 if a == b else rho) for b in keys} for a in keys}
    res = FitResult(dict(mean), {k: sd[k] for k in keys}, dict(mean), np.zeros(1), {}, {}, {}, 0.0, 1, 1, True,
                    "", covariance=cov, bounds=bounds or {k: (mean[k] / 10, mean[k] * 10) for k in keys})
    d = res.to_dict()
    d.update(extra)
    path.write_text(json.dumps(d))
    return path


def study(tmp_path: Path, vary: str = "", n: int = N, sampler: str = "random", extra: str = "") -> Path:
    p = tmp_path / "study.toml"
    p.write_text(f'scenario = "lab-servo"\nn = {n}\nseed = 5\nsampler = "{sampler}"\n'
                 'controllers = ["backstepping-dob"]\n'
                 f'{extra}[vary]\nfrom_fit = "fit.json"\n{vary}')
    return p


@pytest.mark.parametrize("sampler", ["random", "lhs"])
def test_samples_have_the_fits_moments_beside_other_keys(tmp_path, sampler):
    write_fit(tmp_path / "fit.json")
    spec = load_study(study(tmp_path, '"plant.m" = { dist = "uniform", low = 8.0, high = 12.0 }\n', sampler=sampler))
    assert spec.keys == ["plant.m", "plant.fc", "plant.fs"]
    x = spec.samples()
    assert x.shape == (N, 3)
    fc, fs, m = x[:, 1], x[:, 2], x[:, 0]
    for col, k in ((fc, "plant.fc"), (fs, "plant.fs")):
        assert abs(col.mean() - MEAN[k]) < 4 * SD[k] / math.sqrt(N)
        assert col.std(ddof=1) == pytest.approx(SD[k], rel=0.05)
    # the correlation of a normal sample has standard error (1 - rho^2)/sqrt(n) = 0.008
    assert np.corrcoef(fc, fs)[0, 1] == pytest.approx(RHO, abs=0.035)
    assert abs(np.corrcoef(fc, m)[0, 1]) < 0.06 and abs(np.corrcoef(fs, m)[0, 1]) < 0.06
    assert m.min() >= 8.0 and m.max() <= 12.0 and abs(m.mean() - 10.0) < 0.05
    # the summary names the source and the correlation
    assert "from fit.json" in spec.vary[1].describe() and "-0.70" in spec.vary[1].describe()


def test_the_bounds_truncate_the_joint_draw(tmp_path):
    # a lower bound on fc at mean - 0.5 sd: fc's marginal is then exactly a truncated normal
    lo = MEAN["plant.fc"] - 0.5 * SD["plant.fc"]
    write_fit(tmp_path / "fit.json", bounds={"plant.fc": (lo, 1000.0), "plant.fs": (25.0, 2500.0)})
    x = load_study(study(tmp_path)).samples()
    fc, fs = x[:, 0], x[:, 1]
    assert fc.min() >= lo
    tn = stats.truncnorm(-0.5, np.inf, loc=MEAN["plant.fc"], scale=SD["plant.fc"])
    assert abs(fc.mean() - tn.mean()) < 4 * tn.std() / math.sqrt(N)
    assert fc.std(ddof=1) == pytest.approx(tn.std(), rel=0.05)
    # fs follows fc through the correlation: its mean moves by rho·sd_fs·E[z_fc]
    shift = RHO * SD["plant.fs"] * (tn.mean() - MEAN["plant.fc"]) / SD["plant.fc"]
    assert abs(fs.mean() - (MEAN["plant.fs"] + shift)) < 4 * SD["plant.fs"] / math.sqrt(N)
    # the same study draws the same samples
    np.testing.assert_array_equal(x, load_study(study(tmp_path)).samples())


def test_the_identity_includes_the_fit_file(tmp_path):
    write_fit(tmp_path / "fit.json")
    h0 = load_study(study(tmp_path)).hash()
    write_fit(tmp_path / "fit.json")
    assert load_study(study(tmp_path)).hash() == h0
    write_fit(tmp_path / "fit.json", sd={"plant.fc": 2.0, "plant.fs": 5.000001})
    assert load_study(study(tmp_path)).hash() != h0
    write_fit(tmp_path / "fit.json", notes=["a note changes the file, so the study too"])
    assert load_study(study(tmp_path)).hash() != h0


def test_a_fit_with_warnings_warns_the_study(tmp_path):
    write_fit(tmp_path / "fit.json", warnings=["residual of y: rms 9e-06 is 9× its noise level"])
    with pytest.warns(UserWarning, match="may not be credible: residual of y"):
        load_study(study(tmp_path))


def test_a_study_runs_with_the_drawn_plants(tmp_path):
    write_fit(tmp_path / "fit.json")
    st = ehpy.montecarlo(study(tmp_path, n=3, extra='[set]\n"sim.t_end" = 0.02\n"sim.t_skip" = 0.0\n'),
                         progress=False)
    want = st.spec.samples()
    np.testing.assert_array_equal(st.metrics["plant.fc"].to_numpy(), want[:, 0])
    np.testing.assert_array_equal(st.metrics["plant.fs"].to_numpy(), want[:, 1])


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "ehpy", *args], check=False, capture_output=True, text=True)


@pytest.mark.parametrize("make, match", [
    (lambda p: None, "no such file"),
    (lambda p: p.write_text(json.dumps({"estimates": MEAN, "std_errors": SD})), "has no covariance"),
    (lambda p: write_fit(p, mean={"plant.fc": 150.0, "plant.bogus": 1.0}, sd={"plant.fc": 1.0, "plant.bogus": 0.1}),
     "plant.bogus is not a numeric key"),
    (lambda p: write_fit(p, bounds={"plant.fc": (300.0, 400.0), "plant.fs": (25.0, 2500.0)}), "keep only"),
    (lambda p: write_fit(p, rho=1.0), "not positive definite"),
])
def test_bad_from_fit_is_one_line_and_exit_2(tmp_path, make, match):
    make(tmp_path / "fit.json")
    r = _cli("montecarlo", str(study(tmp_path, n=2)), "--out", str(tmp_path / "out"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and match in r.stderr, r.stderr
    assert "vary.from_fit" in r.stderr
    assert not (tmp_path / "out").exists()


def test_from_fit_beside_the_same_key_or_sensitivity_is_refused(tmp_path):
    write_fit(tmp_path / "fit.json")
    with pytest.raises(ehpy.ScenarioError, match="also in"):
        load_study(study(tmp_path, '"plant.fc" = { dist = "uniform", rel = 0.1 }\n'))
    with pytest.raises(ehpy.ScenarioError, match="independent"):
        load_study(study(tmp_path, extra='[sensitivity]\nmethod = "sobol"\n'))
