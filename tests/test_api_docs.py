"""The public API's docstrings: numpydoc-valid (the checks docs/conf.py turns on), and their
examples run and print what they say."""

from __future__ import annotations

import doctest
import importlib.util
from pathlib import Path

import ehpy
import pytest

API = [
    "ehpy.Scenario", "ehpy.Scenario.load", "ehpy.Scenario.loads", "ehpy.Scenario.builtin",
    "ehpy.Scenario.from_arg", "ehpy.Scenario.replace", "ehpy.Scenario.get", "ehpy.Scenario.to_toml",
    "ehpy.Scenario.save",
    "ehpy.Network", "ehpy.Network.node", "ehpy.Network.add", "ehpy.Network.to_dict", "ehpy.Network.scenario",
    "ehpy.simulate", "ehpy.simulate_batch", "ehpy.montecarlo", "ehpy.sensitivity", "ehpy.tune",
    "ehpy.worst_case", "ehpy.reliability",
    "ehpy.linearize", "ehpy.loop_gain", "ehpy.margins", "ehpy.frequency_response", "ehpy.fit", "ehpy.convergence",
    "ehpy.Result", "ehpy.Result.status_text", "ehpy.Result.save", "ehpy.Result.to_pandas",
    "ehpy.Result.to_xarray", "ehpy.BatchResult", "ehpy.BatchResult.status", "ehpy.BatchResult.to_pandas",
    "ehpy.BatchResult.to_xarray", "ehpy.ScenarioError", "ehpy.build_info",
]
CONF = Path(__file__).resolve().parents[1] / "docs" / "conf.py"


def _obj(name):
    obj = ehpy
    for part in name.split(".")[1:]:
        obj = obj.__dict__[part] if isinstance(obj, type) and part in obj.__dict__ else getattr(obj, part)
    return obj


def _checks():
    """numpydoc_validation_checks of docs/conf.py, read without running it."""
    import ast
    for node in ast.parse(CONF.read_text()).body:
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "numpydoc_validation_checks":
            return ast.literal_eval(node.value)
    raise AssertionError("docs/conf.py sets no numpydoc_validation_checks")


def test_the_api_page_documents_every_public_name():
    page = (CONF.parent / "api.md").read_text()
    for name in ehpy.__all__:
        if name != "__version__":
            assert f"ehpy.{name}" in page or f"   {name}\n" in page, name


@pytest.mark.parametrize("name", API)
def test_numpydoc_valid(name):
    if importlib.util.find_spec("numpydoc") is None:
        pytest.skip("numpydoc not installed (pip install .[docs])")
    from numpydoc.validate import validate
    checks = _checks()
    assert "all" in checks
    skipped = checks - {"all"}
    errors = [(code, msg) for code, msg in validate(name)["errors"] if code not in skipped]
    assert not errors, errors


@pytest.mark.parametrize("name", API)
def test_examples_run(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # an example that writes, writes here
    obj = _obj(name)
    doc = obj.__doc__ if not isinstance(obj, property) else obj.fget.__doc__
    test = doctest.DocTestParser().get_doctest(doc, {"ehpy": ehpy}, name, None, 0)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    res = runner.run(test)
    assert res.attempted > 0 or name in ("ehpy.sensitivity", "ehpy.tune"), f"{name} has no runnable example"
    assert res.failed == 0, f"{name}: {res.failed} example(s) failed"
