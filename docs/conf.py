"""Sphinx configuration of the ehpy documentation.

Build from the repository root against the installed package (``pip install .[docs]``):
``sphinx-build -W --keep-going -b html docs docs/_build/html``.
"""

from __future__ import annotations

import sys
from pathlib import Path

# the local extensions only; ehpy itself is imported as installed
sys.path.insert(0, str(Path(__file__).parent / "_ext"))

import ehpy

project = "ehpy"
author = "The ehpy authors"
copyright = "2026, The ehpy authors"
release = ehpy.__version__
version = ".".join(release.split(".")[:2])

extensions = [
    "myst_nb",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "numpydoc",
    "ehpy_keys",
]

source_suffix = {".md": "myst-nb", ".rst": "restructuredtext"}
exclude_patterns = ["_build", "jupyter_execute", "**.ipynb_checkpoints"]
root_doc = "index"

myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3

# examples run at every build; one failing cell fails the build
nb_execution_mode = "force"
nb_execution_timeout = 120
nb_execution_raise_on_error = True
nb_execution_show_tb = True
nb_merge_streams = True

autodoc_typehints = "none"
autodoc_member_order = "bysource"
autosummary_generate = False
numpydoc_show_class_members = False
# the public API's docstrings are checked at every build (docs/api.md lists them): "all" but the
# extended summary, See Also and the order of sections
numpydoc_validation_checks = {"all", "ES01", "SA01", "GL07"}
# objects of the page that are not numpydoc-checked API (none today)
numpydoc_validation_exclude: set[str] = set()

html_theme = "furo"
html_title = f"ehpy {release}"
html_static_path: list[str] = []
smartquotes = False
