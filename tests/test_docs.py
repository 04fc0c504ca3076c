"""The documentation site builds, offline, with warnings as errors (the build of ``python3 tasks.py docs``)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"


def test_api_page_lists_the_public_namespace():
    """Every name ``bayes_cf.__all__`` exports is on the API page (a renamed or added export must be documented)."""
    import bayes_cf

    page = (DOCS / "api" / "index.md").read_text()
    listed = set(re.findall(r"^\s+~?(?:[\w.]+\.)?(\w+)\s*$", page, flags=re.MULTILINE))
    missing = sorted(set(bayes_cf.__all__) - {"__version__"} - listed)
    assert not missing, f"exported by bayes_cf but not on docs/api/index.md: {missing}"


@pytest.mark.slow
def test_docs_build_without_warnings(tmp_path):
    """sphinx-build -W --keep-going into a fresh folder: the notebooks run, the API pages are generated from the
    docstrings, and any warning (a broken link, a docstring numpydoc cannot parse, a cell that raises) fails."""
    pytest.importorskip("sphinx")
    pytest.importorskip("myst_nb")
    warnings = tmp_path / "warnings.txt"
    cmd = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-b", "html", "-w", str(warnings),
           "-d", str(tmp_path / "doctrees"), str(DOCS), str(tmp_path / "html")]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    found = warnings.read_text() if warnings.exists() else ""
    assert proc.returncode == 0 and not found.strip(), (
        f"sphinx-build exited {proc.returncode}\n{found or proc.stderr[-4000:]}")
    assert (tmp_path / "html" / "index.html").exists()
    assert (tmp_path / "html" / "api" / "index.html").exists()
