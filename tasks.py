#!/usr/bin/env python3
"""Bootstrap and run bayes_cf's entry points with nothing but Python 3.11 and git.

    python3 tasks.py demo [ARGS...]   # the demo study on the bundled data (``bayes-cf demo ARGS``)
    python3 tasks.py test [ARGS...]   # the whole test suite (``pytest ARGS``), the docs build included
    python3 tasks.py docs [ARGS...]   # the documentation site into docs/_build/html (``sphinx-build ARGS``)

Each creates (or reuses) a virtual environment in ``.venv`` beside this file, installs ``torch==2.13.0``
first when torch is absent (any other torch request would pull a multi-GB CUDA build), then installs
this project with its ``test``, ``docs`` and ``sumo`` extras (one environment for all three commands: the
test suite builds the documentation too, in ``tests/test_docs.py``, and drives Eclipse SUMO in
``tests/test_sumo.py``). The install is skipped when ``pyproject.toml`` has not
changed since the last one. ``test`` also installs Debian's chromium, when it is missing and this runs as
root, for the report's browser test. ``docs`` builds offline with warnings as errors. Only the standard
library is used here.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
TORCH = "torch==2.13.0"
EXTRAS = "test,docs,sumo"
#: ``python3 tasks.py docs``: the same build as ``tests/test_docs.py``, warnings as errors
DOCS = ["-m", "sphinx", "-W", "--keep-going", "-b", "html", "docs", "docs/_build/html"]


def _venv_python() -> Path:
    sub = "Scripts" if os.name == "nt" else "bin"
    return VENV / sub / ("python.exe" if os.name == "nt" else "python")


def _run(cmd: list[str], **kw) -> int:
    return subprocess.call([str(c) for c in cmd], **kw)


def _ensure_env() -> Path:
    py = _venv_python()
    if not py.exists():
        print(f"[tasks] creating virtual environment in {VENV.name}/", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    stamp = VENV / ".bayes_cf-install"
    want = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    if stamp.exists() and stamp.read_text().strip() == want:
        return py
    pip = [py, "-m", "pip", "install", "--disable-pip-version-check", "-q"]
    has_torch = _run([py, "-c", "import torch"], stderr=subprocess.DEVNULL) == 0
    if not has_torch:
        print(f"[tasks] installing {TORCH} (CPU build)", flush=True)
        if _run(pip + [TORCH]) != 0:
            sys.exit(f"[tasks] could not install {TORCH}")
    print(f"[tasks] installing bayes_cf and its extras ({EXTRAS})", flush=True)
    if _run(pip + ["-e", f"{ROOT}[{EXTRAS}]"]) != 0:
        sys.exit("[tasks] could not install bayes_cf")
    stamp.write_text(want)
    return py


def _ensure_browser() -> None:
    """The report's browser test needs Chromium: install Debian's package when it is absent and we may."""
    import shutil

    if any(shutil.which(b) for b in ("chromium", "chromium-browser", "google-chrome")):
        return
    if not shutil.which("apt-get") or not hasattr(os, "geteuid") or os.geteuid() != 0:
        print("[tasks] no Chromium and no way to install it here: the report's browser test will be skipped",
              flush=True)
        return
    print("[tasks] installing Debian's chromium for the report's browser test", flush=True)
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    apt = ["apt-get", "install", "-y", "-q", "--no-install-recommends", "chromium"]
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    if _run(apt, env=env, **quiet) != 0 and (_run(["apt-get", "update", "-q"], env=env, **quiet) != 0
                                             or _run(apt, env=env, **quiet) != 0):
        print("[tasks] could not install chromium: the report's browser test will be skipped", flush=True)


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in {"demo", "test", "docs"}:
        print(__doc__.strip())
        return 2
    task, rest = argv[0], argv[1:]
    py = _ensure_env()
    if task == "demo":
        return _run([py, "-m", "bayes_cf", "demo", *rest], cwd=ROOT)
    if task == "docs":
        rc = _run([py, *DOCS, *rest], cwd=ROOT)
        if rc == 0:
            print(f"[tasks] the documentation is in {(ROOT / 'docs' / '_build' / 'html').relative_to(ROOT)}/index.html",
                  flush=True)
        return rc
    _ensure_browser()
    return _run([py, "-m", "pytest", *rest], cwd=ROOT)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
