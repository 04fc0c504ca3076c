"""Sphinx configuration of bayes_cf's documentation (built by ``python3 tasks.py docs``).

The build is offline: no intersphinx, no theme icons or analytics fetched at build or view time, and the
notebooks under ``tutorials/`` are executed by myst-nb with the project's own kernel. Warnings are errors
(``sphinx-build -W --keep-going``), in ``tasks.py`` and in ``tests/test_docs.py``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))   # the checkout's package, also when it is not installed in editable mode
os.environ.setdefault("MPLBACKEND", "Agg")   # notebooks and autodoc never open a window

import bayes_cf  # noqa: E402

project = "bayes_cf"
author = "the bayes_cf authors"
copyright = "the bayes_cf authors, Apache-2.0"
release = version = bayes_cf.__version__

extensions = [
    "myst_nb",                    # MyST Markdown pages and executed .ipynb notebooks (it brings myst_parser)
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "numpydoc",
]

source_suffix = {".rst": "restructuredtext", ".md": "myst-nb", ".ipynb": "myst-nb"}
root_doc = "index"
# tutorials/reports: what the notebooks write when they run (run folders with Markdown summaries), not pages
exclude_patterns = ["_build", "jupyter_execute", "tutorials/reports", "**.ipynb_checkpoints", "Thumbs.db",
                    ".DS_Store"]

# MyST: heading anchors so pages can link to sections (page.md#a-heading), and ``:::`` fences.
myst_enable_extensions = ["colon_fence", "deflist"]
myst_heading_anchors = 3

# myst-nb: every notebook is executed when the docs build (cached by its code cells' content), in a temporary
# folder, and a cell that raises fails the build; each cell has ten minutes.
nb_execution_mode = "cache"
nb_execution_in_temp = True   # each notebook runs in a fresh temporary folder: its fits never land in docs/
nb_execution_raise_on_error = True
nb_execution_timeout = 600
nb_execution_show_tb = True
nb_merge_streams = True

# autodoc / autosummary / numpydoc: pages generated from the docstrings.
autosummary_generate = True
autosummary_imported_members = True
autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": False}
autodoc_member_order = "bysource"
autodoc_typehints = "none"          # numpydoc's Parameters sections carry the types
autodoc_mock_imports: list[str] = []
numpydoc_show_class_members = False  # members are documented by autodoc below each class
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False
numpydoc_validation_checks: set[str] = set()   # formatting is reported, not enforced, for now (see README)

# HTML: the PyData theme, with nothing fetched from the network.
html_theme = "pydata_sphinx_theme"
html_title = f"bayes_cf {release}"
html_static_path: list[str] = []
html_theme_options = {
    "icon_links": [],
    "navbar_end": ["navbar-icon-links"],
    "show_toc_level": 2,
    "navigation_with_keys": False,
    "use_edit_page_button": False,
    "show_version_warning_banner": False,
}
html_show_sourcelink = False
html_last_updated_fmt = None

# No intersphinx: the build must work offline. Cross-references to other projects are plain text.
nitpicky = False
