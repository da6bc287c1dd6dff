"""Shared by the study tests: a study dict with overrides merged in, and a quiet run of it."""

from ehpy import study as st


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
