"""What produced a result: package versions, git commit, machine, and atomic file writing."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
from importlib import metadata
from pathlib import Path

__all__ = ["atomic_write_bytes", "atomic_write_json", "atomic_write_npz", "atomic_write_parquet", "atomic_write_text",
           "atomic_torch_save", "git_commit", "package_versions",
           "provenance"]

PACKAGES = ("bayes_cf", "torch", "pyro-ppl", "gpytorch", "numpy", "pandas", "arviz", "dask", "distributed")


def package_versions() -> dict:
    out = {"python": sys.version.split()[0]}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_commit() -> str:
    """The commit of the checkout bayes_cf runs from (with ``-dirty`` if modified), or ``"unknown"``."""
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        if sha.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=5)
        return sha.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def provenance() -> dict:
    return {"versions": package_versions(), "git_commit": git_commit(),
            "machine": {"platform": platform.platform(), "processor": platform.machine(),
                        "cpus": os.cpu_count()}}


def _atomic(path: Path, write) -> Path:
    """``write(fh)`` into a temporary file that then replaces ``path`` (:func:`bayes_cf.runfolder.atomic_file`)."""
    from bayes_cf.runfolder import atomic_file

    path = Path(path)
    with atomic_file(path) as fh:
        write(fh)
    return path


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write to a temporary file beside ``path``, then rename it into place."""
    return _atomic(path, lambda fh: fh.write(data))


def atomic_write_text(path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode())


def atomic_write_json(path, obj) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=str))


def atomic_write_parquet(path, frame) -> Path:
    """A pandas frame as parquet (without its index), atomically."""
    return _atomic(path, lambda fh: frame.to_parquet(fh, index=False))


def atomic_write_npz(path, arrays: dict) -> Path:
    """NumPy arrays as a compressed ``.npz`` (plain arrays: it loads with ``allow_pickle=False``), atomically."""
    import numpy as np

    return _atomic(path, lambda fh: np.savez_compressed(fh, **arrays))


def publish_cache_folder(entry, write) -> bool:
    """Fill a cache folder atomically: ``write(tmp)`` fills a temporary folder beside ``entry``, which is then
    renamed into place. A process that filled ``entry`` first wins (the temporary folder is removed); an
    unwritable cache is not an error. Returns whether this call published ``entry``."""
    import shutil

    entry = Path(entry)
    try:
        entry.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{entry.name[:12]}-", dir=entry.parent))
        write(tmp)
        try:
            os.replace(tmp, entry)
        except OSError:  # another process filled the entry first
            shutil.rmtree(tmp, ignore_errors=True)
            return False
    except OSError:
        return False
    return True


def atomic_torch_save(path, obj) -> Path:
    import torch

    return _atomic(path, lambda fh: torch.save(obj, fh))
