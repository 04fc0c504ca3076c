"""What a grid cell's results depend on besides its specs, data and protocol: the code, the numerical
settings and the torch threads.

* :func:`code_identity`: the package's version, the git commit of its checkout where there is one (with
  ``-dirty`` when modified), and a SHA-256 over the package's own source files (``bayes_cf/**/*.py``, by
  relative path and content). The source hash is what identifies the code: it works for an editable
  checkout with uncommitted changes and for an installed wheel alike, and two processes running the same
  files agree on it.
* :func:`settings_values`: the value of every knob of :mod:`bayes_cf.settings`.
* :func:`depends_on`: both, plus the torch threads a cell runs with, as a cell records them.
* :func:`differences`: what differs between a cell's record and this process, in words.

The source hash and the settings decide whether a finished cell can be reused; the torch threads are
recorded (they change the floating-point order of a fit's sums, not what it computes) and a cell reused
with other threads is noted in ``grid.log``.
"""

from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path

__all__ = ["code_identity", "depends_on", "differences", "settings_values", "source_hash"]


@lru_cache(maxsize=1)
def source_hash() -> str:
    """SHA-256 over ``bayes_cf``'s ``*.py`` files (sorted relative paths and their bytes), computed once per
    process."""
    import bayes_cf

    root = Path(bayes_cf.__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*.py") if "__pycache__" not in p.parts):
        rel = path.relative_to(root).as_posix()
        h.update(rel.encode() + b"\0")
        h.update(path.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


@lru_cache(maxsize=1)
def _commit() -> str:
    from bayes_cf.provenance import git_commit

    return git_commit()


def code_identity() -> dict:
    """``{"version", "git_commit", "sources"}`` of the bayes_cf this process runs."""
    from bayes_cf import __version__

    return {"version": __version__, "git_commit": _commit(), "sources": source_hash()}


def settings_values() -> dict:
    """``knob name -> value`` of every knob of :mod:`bayes_cf.settings` (a dtype as its name)."""
    from bayes_cf import settings

    out = {}
    for name in sorted(getattr(settings, "__all__", ())):
        knob = getattr(settings, name, None)
        if not callable(getattr(knob, "value", None)):
            continue
        value = knob.value()
        out[name] = value if isinstance(value, (bool, int, float, str)) else str(value)
    return out


def depends_on(torch_threads: int | None = None) -> dict:
    """What a cell computed now depends on: ``code``, ``settings`` and ``torch_threads``."""
    return {"code": code_identity(), "settings": settings_values(), "torch_threads": torch_threads}


def _short(x) -> str:
    return str(x)[:12] if x else "not recorded"


def differences(recorded: dict | None, current: dict | None = None) -> list[str]:
    """The ways a cell record's ``depends_on`` (``recorded``) differs from ``current`` (default: this process)
    in code or settings, each in words; empty when the cell can be reused. A record without ``depends_on``
    (a cell of a bayes_cf that did not record it) differs in its code."""
    current = current or depends_on()
    if not isinstance(recorded, dict) or not isinstance(recorded.get("code"), dict):
        return [f"code (the cell does not record which code computed it; this code is bayes_cf "
                f"{current['code']['version']}, sources {_short(current['code']['sources'])})"]
    out = []
    old, new = recorded["code"], current["code"]
    if old.get("sources") != new["sources"]:
        out.append(f"code (bayes_cf {old.get('version')}, commit {_short(old.get('git_commit'))}, sources "
                   f"{_short(old.get('sources'))}; this code: bayes_cf {new['version']}, commit "
                   f"{_short(new['git_commit'])}, sources {_short(new['sources'])})")
    old_s, new_s = recorded.get("settings") or {}, current["settings"]
    changed = [k for k in sorted(set(old_s) | set(new_s)) if old_s.get(k) != new_s.get(k)]
    if changed:
        out.append("settings (" + ", ".join(f"{k} {old_s.get(k, 'not recorded')} against {new_s.get(k, 'unset')} now"
                                            for k in changed) + ")")
    return out
