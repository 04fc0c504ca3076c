"""Run folders that cannot be clobbered: one writer at a time, no silent overwrite, damaged files as bad input.

A run folder (``bayes-cf fit``), an evaluation folder (``bayes-cf evaluate``) and a grid folder
(``bayes-cf ablate`` / ``demo``) are written by one process at a time:

- :func:`locked` takes ``.bayes_cf.lock`` in the folder (created with ``O_EXCL``, holding the writer's pid,
  host and start time) for the time a command writes there. A second writer gets
  :class:`FolderBusyError` naming the holder's pid. A lock whose process no longer runs (killed, the machine
  rebooted) is detected and taken over: it is renamed away atomically, so two processes cannot both take
  it over; a lock written on another host is only taken over once it is older than ``stale_after`` seconds.
- :func:`check_identity` refuses to write into a folder that holds a finished result made with other specs,
  seed or data (its ``fit.json`` or ``summary.json`` says so) unless the user asks for it with
  ``overwrite=True``; :func:`clear` then removes the old outputs, so that stale files never sit beside new
  ones.
- :func:`read_json` and :func:`torch_load` read a run folder's files with ``torch.load(weights_only=True)``
  and turn a truncated, damaged or foreign file into :class:`~bayes_cf.errors.DataError`, one line naming
  the file and what to do (never advice to load it unsafely).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import time
from contextlib import contextmanager
from pathlib import Path

from bayes_cf.errors import BayesCFError, DataError

__all__ = ["CellFolder", "EvalFolder", "FolderBusyError", "GridFolder", "LOCK", "OverwriteError", "ReportFolder",
           "RunFolder", "check_identity", "clear", "ensure_folder", "locked",
           "read_json", "torch_load"]

LOCK = ".bayes_cf.lock"


class FolderBusyError(BayesCFError):
    """Another process is writing the folder."""


class OverwriteError(BayesCFError):
    """The folder holds a finished result of something else."""


def ensure_folder(path) -> Path:
    """Create ``path`` (and parents) as a folder; a file in the way or no permission is bad input."""
    path = Path(path)
    for p in [path, *path.parents]:
        if p.exists() and not p.is_dir():
            raise DataError(p, "is a file, not a folder: choose another output folder")
        if p.exists():
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
    except PermissionError:
        raise DataError(path, "cannot create this folder: permission denied") from None
    except OSError as exc:
        raise DataError(path, f"cannot create this folder: {exc.strerror or exc}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise DataError(path, "this folder is not writable: permission denied")
    return path


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


def _holder(lock: Path) -> dict:
    try:
        return json.loads(lock.read_text())
    except (OSError, ValueError):
        return {}


@contextmanager
def locked(folder, what: str = "run folder", stale_after: float = 24 * 3600.0):
    """Hold the folder's lock while the block writes there (see the module's notes). A folder this call
    created is removed again if the block leaves it empty (a fit that failed before writing anything)."""
    created = not Path(folder).exists()
    folder = ensure_folder(folder)
    lock = folder / LOCK
    me = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
          "time": time.time()}
    for _ in range(5):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            held = _holder(lock)
            pid, host = held.get("pid"), held.get("host")
            same_host = host == me["host"]
            if pid == me["pid"] and same_host:  # re-entrant within one process (e.g. a fit inside a cell)
                yield folder
                return
            stale = (same_host and isinstance(pid, int) and not _alive(pid)) or (
                not same_host and time.time() - float(held.get("time", 0)) > stale_after) or not held
            if not stale:
                raise FolderBusyError(f"{folder}: the {what} is being written by pid {pid}"
                                      f"{'' if same_host else ' on ' + str(host)} since {held.get('since', '?')}; "
                                      "wait for it to finish or use another output folder") from None
            try:  # take a stale lock over: only one process wins the rename
                os.replace(lock, folder / f"{LOCK}.stale-{os.getpid()}")
                (folder / f"{LOCK}.stale-{os.getpid()}").unlink(missing_ok=True)
            except FileNotFoundError:
                continue
            _remove_partial_writes(folder)
            continue
        except PermissionError:
            raise DataError(folder, "this folder is not writable: permission denied") from None
        with os.fdopen(fd, "w") as fh:
            json.dump(me, fh)
        try:
            yield folder
        finally:
            if _holder(lock).get("pid") == me["pid"]:
                lock.unlink(missing_ok=True)
            if created:
                _remove_if_empty(folder)
        return
    raise FolderBusyError(f"{folder}: could not take the {what}'s lock (another process keeps taking it)")


def _remove_if_empty(folder: Path) -> None:
    try:
        folder.rmdir()          # only succeeds when nothing is in it
    except OSError:
        pass


def _remove_partial_writes(folder: Path) -> None:
    """Temporary files a killed writer left behind (``.NAME.XXXXXXXX`` of the atomic writes), in ``folder`` and
    one level below it; the finished files they were to replace are untouched."""
    for p in [*folder.glob(".*.*"), *folder.glob("*/.*.*")]:
        if p.is_file() and not p.name.startswith(LOCK):
            p.unlink(missing_ok=True)


def read_json(path, what: str = "file") -> dict:
    """A JSON object from a run folder's file; missing keys are the caller's business, a damaged or non-object
    file is :class:`~bayes_cf.errors.DataError`."""
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(path, f"no {what} here") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise DataError(path, f"this {what} is damaged or not bayes_cf's ({type(exc).__name__}); refit into a "
                              "new folder") from None
    if not isinstance(obj, dict):
        raise DataError(path, f"this {what} is not bayes_cf's (a JSON {type(obj).__name__}, not an object); "
                              "refit into a new folder")
    return obj


def torch_load(path, what: str = "file", required: tuple = ()) -> dict:
    """``torch.load(path, weights_only=True)`` of a bayes_cf checkpoint or model; a truncated, damaged or
    foreign file (or one without the ``required`` keys) is :class:`~bayes_cf.errors.DataError`."""
    import torch

    path = Path(path)
    if not path.exists():
        raise DataError(path, f"no {what} here")
    try:
        blob = torch.load(path, weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError, ... for bad files
        kind = type(exc).__name__
        raise DataError(path, f"this {what} is damaged, truncated or not bayes_cf's ({kind}); it cannot be "
                              "loaded safely: refit into a new folder (or remove the file)") from None
    missing = [k for k in required if not isinstance(blob, dict) or k not in blob]
    if missing:
        raise DataError(path, f"this {what} is not bayes_cf's (no {', '.join(missing)}); refit into a new folder "
                              "(or remove the file)")
    return blob


def check_identity(folder, record: str, want: dict, overwrite: bool, what: str) -> bool:
    """Whether ``folder`` already holds a finished result in ``record`` (``fit.json``, ``summary.json``).

    ``want`` maps keys of that file to the values this run will write; a finished result whose values
    differ is refused (:class:`OverwriteError`) unless ``overwrite``. Returns True when a finished result
    of something else is there (and ``overwrite`` allows replacing it).
    """
    path = Path(folder) / record
    if not path.exists():
        return False
    old = read_json(path, record)
    differ = [k for k, v in want.items() if old.get(k) != v]
    if not differ:
        return False
    if not overwrite:
        raise OverwriteError(f"{folder}: holds a finished {what} made with a different "
                             f"{', '.join(k.replace('_', ' ') for k in differ)}; use another output folder, or "
                             "--overwrite to replace it")
    return True


def clear(folder, names) -> None:
    """Remove the named outputs (files or folders) of ``folder`` before it is written anew."""
    folder = Path(folder)
    for name in names:
        p = folder / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()


# ---------------------------------------------------------------------- the folders' schema
class _File:
    """A named entry of a folder kind: on an instance the path (or a folder object of ``kind``), on the class
    the name."""

    def __init__(self, name: str, kind=None):
        self.name, self.kind = name, kind

    def __get__(self, folder, owner=None):
        if folder is None:
            return self.name
        path = folder.path / self.name
        return path if self.kind is None else self.kind(path)


class _Folder:
    """A folder of a known kind: its files by name (class attributes), as paths under :attr:`path`."""

    #: What the kind's writer produces (removed together when ``overwrite`` replaces a result).
    OUTPUTS: tuple = ()

    def __init__(self, path):
        self.path = Path(path)

    def __truediv__(self, name) -> Path:
        return self.path / name

    def __fspath__(self) -> str:
        return str(self.path)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r})"


class ReportFolder(_Folder):
    """What ``bayes-cf report`` writes (into a run or a grid folder, or one of the user's choosing)."""

    HTML = "report.html"
    MD = "report.md"
    JSON = "report.json"
    FILES = "report_files"
    OUTPUTS = (HTML, MD, JSON, FILES)

    html = _File(HTML)
    md = _File(MD)
    json = _File(JSON)
    files = _File(FILES)


class EvalFolder(_Folder):
    """What ``bayes-cf evaluate`` writes."""

    SCORES = "scores.parquet"
    SCORES_CSV = "scores.csv"
    SUMMARY = "summary.json"
    SUMMARY_MD = "summary.md"
    CALIBRATION = "calibration.parquet"
    CALIBRATION_CSV = "calibration.csv"
    OUTPUTS = (SCORES_CSV, SCORES, SUMMARY_MD, SUMMARY, CALIBRATION_CSV, CALIBRATION)

    scores = _File(SCORES)
    summary = _File(SUMMARY)
    calibration = _File(CALIBRATION)

    def read_summary(self) -> dict:
        return read_json(self.summary, "evaluation summary")


class RunFolder(_Folder):
    """What ``bayes-cf fit`` writes (MAP, NUTS, SVI, the oracle), and its evaluation and report."""

    FIT = "fit.json"
    MODEL = "model.pt"
    CHECKPOINT = "checkpoint.pt"
    LOG = "fit.log"
    POSTERIOR = "posterior.nc"
    DIAGNOSTICS = "diagnostics.json"
    EVAL = "eval"
    OUTPUTS = (MODEL, FIT, CHECKPOINT, LOG, EVAL, POSTERIOR, DIAGNOSTICS, *ReportFolder.OUTPUTS)

    fit = _File(FIT)
    model = _File(MODEL)
    checkpoint = _File(CHECKPOINT)
    log = _File(LOG)
    posterior = _File(POSTERIOR)
    diagnostics = _File(DIAGNOSTICS)
    eval = _File(EVAL, EvalFolder)

    def finished(self) -> bool:
        """A fit finished here: its model and its record are written (the record last)."""
        return self.model.exists() and self.fit.exists()

    def has_posterior(self) -> bool:
        return self.posterior.exists()

    def read_fit(self, tables: tuple = ()) -> dict:
        """The fit record; ``tables`` are keys that must hold tables (a record without them is damaged)."""
        if not self.fit.exists():
            raise DataError(self.path, f"not a run folder (no {self.FIT}): fit a model there first")
        rec = read_json(self.fit, "fit record")
        for key in tables:
            if not isinstance(rec.get(key), dict):
                raise DataError(self.fit, f"this fit record has no '{key}' table: it is damaged or not "
                                          "bayes_cf's; refit into a new folder")
        return rec


class CellFolder(_Folder):
    """One grid cell: its fit (``run/``), its evaluation (``eval/``), its record and figure data."""

    RECORD = "cell.json"
    LOG = "cell.log"
    RUN = "run"
    EVAL = "eval"
    SCORES = "scores.parquet"
    CALIBRATION = "calibration.parquet"
    EXAMPLES = "examples.npz"
    PLATOON = "platoon.npz"
    STRING_STABILITY = "platoon_string_stability.csv"
    CONTEXT_SCALES = "context_scales.parquet"

    record = _File(RECORD)
    log = _File(LOG)
    run = _File(RUN, RunFolder)
    eval = _File(EVAL, EvalFolder)
    scores = _File(SCORES)
    calibration = _File(CALIBRATION)
    examples = _File(EXAMPLES)
    platoon = _File(PLATOON)
    string_stability = _File(STRING_STABILITY)
    context_scales = _File(CONTEXT_SCALES)

    def read_record(self) -> dict:
        """The cell's record, or ``{}`` where there is none yet or it cannot be read (the cell then reruns)."""
        try:
            return read_json(self.record, "cell record")
        except DataError:
            return {}

    def done(self) -> bool:
        return self.read_record().get("status") == "done" and self.scores.exists()


class GridFolder(_Folder):
    """An ablation grid (``bayes-cf ablate``, ``demo``): ``cells/<name>-<key>/`` and the collected tables."""

    CELLS = "cells"
    SCORES = "scores.parquet"
    SCORES_CSV = "scores.csv"
    CALIBRATION = "calibration.parquet"
    CALIBRATION_CSV = "calibration.csv"
    SUMMARY = "summary.json"
    SUMMARY_MD = "summary.md"
    GRID = "grid.json"
    LOG = "grid.log"
    DEMO = "demo.json"

    cells = _File(CELLS)
    scores = _File(SCORES)
    calibration = _File(CALIBRATION)
    summary = _File(SUMMARY)
    summary_md = _File(SUMMARY_MD)
    grid = _File(GRID)
    demo = _File(DEMO)
    log = _File(LOG)

    def cell(self, name: str) -> CellFolder:
        return CellFolder(self.path / self.CELLS / name)

    def cell_folders(self) -> list[CellFolder]:
        return [CellFolder(p) for p in sorted(self.cells.glob("*")) if p.is_dir()] if self.cells.is_dir() else []
