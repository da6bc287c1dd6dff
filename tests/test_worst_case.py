"""The worst case of a study (``ehpy worst-case``, ``[worst_case]``): the search against known maxima.

Independent checks: on an analytic metric with a known interior peak the search finds the peak
while the box's vertices miss it; on the paper's servo with an uncertain disturbance frequency
(a resonance inside the box) the search comes within 3 % of a dense grid scan of the same box
while the vertices are far below; the reported worst run reproduces bit for bit with
``simulate_batch`` at its point, noise seed and stream index; the search never reports less
than the plain sample it is compared with; failures rank worst and are listed with their points.
"""

import json

import ehpy
import numpy as np
import pytest
from ehpy import cli
from ehpy import study as st
from ehpy.study import worst_case as wc

NAMES = ehpy.Scenario.builtin("paper").model_impl.metric_names(ehpy.Scenario.builtin("paper").resolved)
# an analytic metric's peak, in key units, inside the box
PEAK = {"plant.m": 12.0, "plant.beta_e": 2.1e9, "disturbance.amplitude": 140.0}
WIDTH = {"plant.m": 2.5, "plant.beta_e": 0.1e9, "disturbance.amplitude": 15.0}


def analytic_study(**worst):
    w = {"metric": "max_abs_e", "budget": 400}
    w.update(worst)
    return {
        "scenario": "paper", "n": 8, "seed": 4, "controllers": ["backstepping-dob"],
        "set": {"sim.t_end": 0.2, "sim.t_skip": 0.1},
        "vary": {"plant.m": {"dist": "uniform", "low": 5.0, "high": 30.0},
                 "plant.beta_e": {"dist": "uniform", "rel": 0.3},
                 "disturbance.amplitude": {"dist": "normal", "mean": 100.0, "std": 30.0}},
        "worst_case": w,
        "output": {"plots": False},
    }


def _peak(values, keys):
    z = sum(((values[:, j] - PEAK[k]) / WIDTH[k]) ** 2 for j, k in enumerate(keys))
    return np.exp(-z)


def fake_runs(monkeypatch, fail=None):
    """Replaces the model by the analytic peak (1 at PEAK); ``fail(values)`` marks runs with
    status 1. Returns the batch sizes it was called with."""
    sizes = []

    def run_chunk(scenarios, keys, values, seeds, first, trajectories=False, signals=(), threads=None,
                  progress=None):
        names = NAMES
        m = len(values)
        sizes.append(m)
        out = np.zeros((len(scenarios), m, len(names)))
        out[:, :, names.index("max_abs_e")] = _peak(values, keys)
        if fail is not None:
            bad = fail(values)
            out[:, bad, names.index("status")] = 1
            out[:, bad, names.index("max_abs_e")] = np.nan
        return {"first": first, "metrics": out, "t": None, "traj": {},
                "reasons": np.full((len(scenarios), m), "", dtype=object)}

    monkeypatch.setattr(st.chunks, "run_chunk", run_chunk)
    return sizes


def test_search_finds_an_interior_peak_that_the_vertices_and_the_sample_miss(monkeypatch, tmp_path):
    sizes = fake_runs(monkeypatch)
    r = wc.worst_case(analytic_study(), out=tmp_path / "wc", progress=False)
    e = r["backstepping-dob"]
    assert e["value"] > 0.99  # the peak is 1
    for k, v in e["worst"].items():
        assert abs(v - PEAK[k]) < 0.1 * WIDTH[k], (k, v)
    assert e["source"] == "search" and e["vertices"] and not e["failed"]
    vertex = [h for h in e["history"] if h["source"] == "vertex"]
    assert len(vertex) == 1 and vertex[0]["batch_best"] < 1e-3  # 8 vertices, all far from the peak
    assert e["runs"] <= 400 and e["mc_runs"] == e["runs"]
    assert e["value"] >= e["mc_max"]
    assert e["mc_max"] < 0.9  # a plain sample of the same size misses a narrow peak
    # one batch per population: the vertices, then CMA-ES's populations, then the plain sample
    pops = [h["runs"] - p["runs"] for p, h in zip(e["history"], e["history"][1:])]
    assert sizes[: len(e["history"])] == [8] + pops and sizes[-1] == e["runs"]
    assert e["restarts"] >= 1
    # an unbounded normal is searched within its [tail, 1 - tail] quantiles
    rng = r.data["keys"]["disturbance.amplitude"]["range"]
    assert rng == pytest.approx([100 - 30 * 3.0902323, 100 + 30 * 3.0902323], rel=1e-6)
    text = (tmp_path / "wc" / "worst_case.json").read_text()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"not strict JSON: {c}"))


def test_the_search_never_reports_less_than_the_plain_sample(monkeypatch, tmp_path):
    fake_runs(monkeypatch)
    # a budget too small to reach the peak by search: the reported worst is the larger of the two
    r = wc.worst_case(analytic_study(budget=12, popsize=6), out=tmp_path / "wc", progress=False)
    e = r["backstepping-dob"]
    assert e["value"] == max(e["search_worst"]["value"], e["mc_max"])
    assert e["source"] in ("search", "sample")


def test_a_failure_ranks_worst_and_is_listed_with_its_point(monkeypatch, tmp_path):
    # the runs with a light mass and a large load fail (a corner of the box, far from the peak)
    fake_runs(monkeypatch, fail=lambda v: (v[:, 0] < 7.0) & (v[:, 2] > 150.0))
    r = wc.worst_case(analytic_study(), out=tmp_path / "wc", progress=False)
    e = r["backstepping-dob"]
    assert e["failed"] and e["value"] is None and e["n_failures"] >= 1
    f = e["failures"][0]
    assert f["status"] == 1 and f["point"]["plant.m"] < 7.0 and f["point"]["disturbance.amplitude"] > 150.0
    assert f["reason"].startswith("status 1")
    assert e["worst"] == e["failures"][0]["point"] or e["source"] == "sample"
    # a failure outranks the peak, so the search stays in the failing corner; the worst
    # successful run is still reported beside it
    assert e["worst_finite"] is not None and not e["worst_finite"]["failed"]
    assert sum(f["source"] == "search" for f in e["failures"]) > e["runs"] / 4
    rc = cli.main(["worst-case", str(_write(tmp_path, analytic_study())), "--out", str(tmp_path / "cli")])
    assert rc == 3


def _write(tmp_path, d):
    lines = [f'scenario = "{d["scenario"]}"', f'n = {d["n"]}', f'seed = {d["seed"]}',
             'controllers = ["backstepping-dob"]', "[set]"]
    lines += [f'"{k}" = {v}' for k, v in d["set"].items()]
    lines += ["[vary]"]
    for k, v in d["vary"].items():
        inner = ", ".join(f'{a} = "{b}"' if isinstance(b, str) else f"{a} = {b}" for a, b in v.items())
        lines.append(f'"{k}" = {{ {inner} }}')
    lines += ["[worst_case]"] + [f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {v}"
                                 for k, v in d["worst_case"].items()]
    lines += ["[output]", "plots = false"]
    p = tmp_path / "study.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_resonance_inside_the_box_found_and_reproduced(tmp_path):
    # the paper's loop against a load force of uncertain frequency: the tracking error peaks near
    # 40 Hz (the disturbance observer's band), far inside 0.5 … 300 Hz; a sensor noise makes the
    # run's noise stream matter for its reproduction
    d = {
        "scenario": "paper", "n": 8, "seed": 11, "controllers": ["backstepping-dob"],
        "set": {"sim.t_end": 0.4, "sim.t_skip": 0.1, "noise.position_std": 1e-7},
        "vary": {"disturbance.frequency": {"dist": "loguniform", "low": 0.5, "high": 300.0},
                 "plant.m": {"dist": "uniform", "low": 5.0, "high": 30.0}},
        "worst_case": {"metric": "max_abs_e", "budget": 160},
    }
    r = wc.worst_case(d, out=tmp_path / "wc", progress=False)
    e = r["backstepping-dob"]
    # the reference: a dense scan of the same box, run apart
    sc = st.load_study(d).scenarios["backstepping-dob"]
    f = np.geomspace(10.0, 120.0, 60)
    m = np.array([5.0, 17.5, 30.0])
    F, M = (a.ravel() for a in np.meshgrid(f, m))
    grid = ehpy.simulate_batch(sc.replace(**{"noise.position_std": 0.0}), {"disturbance.frequency": F,
                                                                            "plant.m": M}).metrics["max_abs_e"]
    best = float(grid.max())
    assert 10.0 < F[np.argmax(grid)] < 120.0
    assert e["value"] >= 0.97 * best, (e["value"], best)
    assert 15.0 < e["worst"]["disturbance.frequency"] < 100.0
    vertex = next(h for h in e["history"] if h["source"] == "vertex")
    assert vertex["batch_best"] < 0.5 * best
    assert e["value"] >= e["mc_max"]
    # the worst run again, alone: the same point, noise seed and stream index
    over = {k: np.array([v]) for k, v in e["worst"].items()}
    over["noise.seed"] = np.array([r.data["noise_seed"]])
    again = ehpy.simulate_batch(sc, over, first_index=e["index"]).metrics
    assert again["max_abs_e"][0] == e["value"]
    other = ehpy.simulate_batch(sc, over, first_index=e["index"] + 1).metrics
    assert other["max_abs_e"][0] != e["value"]  # the stream index does matter here
    assert (tmp_path / "wc" / "convergence.png").is_file()
    assert (tmp_path / "wc" / "worst-backstepping-dob.png").is_file()


@pytest.mark.parametrize(("table", "key"), [
    ({"metric": "nope"}, "worst_case.metric"),
    ({"tail": 0.7}, "worst_case.tail"),
    ({"budget": 3}, "worst_case.budget"),
    ({"minimise": "yes"}, "worst_case.minimise"),
    ({"typo": 1}, "worst_case.typo"),
])
def test_bad_worst_case_table_is_one_line_before_any_run(tmp_path, capsys, table, key):
    d = analytic_study(**table)
    rc = cli.main(["worst-case", str(_write(tmp_path, d)), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and key in err and err.count("\n") == 1, err
    assert not (tmp_path / "out").exists()


def test_minimise_searches_the_smallest_value(monkeypatch, tmp_path):
    fake_runs(monkeypatch)
    real = st.chunks.run_chunk

    def upside_down(*a, **k):  # a margin metric: -ln(peak), smallest (0) at PEAK
        res = real(*a, **k)
        i = NAMES.index("max_abs_e")
        res["metrics"][:, :, i] = -np.log(res["metrics"][:, :, i])
        return res

    monkeypatch.setattr(st.chunks, "run_chunk", upside_down)
    r = wc.worst_case(analytic_study(minimise=True), out=tmp_path / "wc", progress=False)
    e = r["backstepping-dob"]
    assert r.data["direction"] == "min" and e["value"] < 0.01
    assert e["value"] <= e["mc_max"]  # with minimise, mc_max is the plain sample's smallest value
    for k, v in e["worst"].items():
        assert abs(v - PEAK[k]) < 0.2 * WIDTH[k], (k, v)


@pytest.mark.parametrize("argv", [
    ["worst-case", "worst-case", "--out", "{f}/w"],
    ["worst-case", "worst-case", "--threads", "0", "--out", "{d}/w"],
])
def test_bad_output_and_thread_count_are_bad_input_before_any_work(tmp_path, capsys, argv):
    f = tmp_path / "a-file"
    f.write_text("x")
    assert cli.main([a.format(f=f, d=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ehpy: error: --") and err.count("\n") == 1, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]
