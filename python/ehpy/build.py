"""What produced a result: the package's version, the commit its extension was built from, the
vector features it was compiled for and the SIMD loop this CPU runs (docs/performance.md)."""

from __future__ import annotations

from typing import Any

from . import _core


def build_info() -> dict[str, Any]:
    """The version, commit, compiled target features and SIMD path of this install.

    The extension is compiled for the target's baseline (on x86_64: SSE2, no AVX), and its batch
    loop once more for AVX2 + FMA and for AVX-512F + FMA; the running CPU picks one when a batch
    starts. Every path computes the same bits, only the speed differs.

    Returns
    -------
    dict
        ``version`` (str), ``commit`` (the git commit the extension was built from, "unknown"
        when built outside a git checkout, e.g. from an sdist), ``target_arch`` (str),
        ``target_features`` (list of str: the vector features enabled for all of the code) and
        ``simd_path``: the batch loop this CPU takes, ``"avx512"``, ``"avx2"`` or
        ``"portable"`` (the baseline code; every CPU that is not x86_64, and an x86_64
        without AVX2 and FMA).

    Examples
    --------
    >>> info = ehpy.build_info()
    >>> info["simd_path"] in ("avx512", "avx2", "portable")
    True
    """
    info = dict(_core.build_info())
    info["target_features"] = list(info["target_features"])
    return info


def describe(info: dict[str, Any] | None = None) -> str:
    """One line for `ehpy --version` and a report's header."""
    i = build_info() if info is None else info
    features = " ".join(i["target_features"]) or "none"
    return (f"ehpy {i['version']} (commit {i['commit']}; {i['target_arch']} compiled for {features}; "
            f"SIMD path {i['simd_path']})")
