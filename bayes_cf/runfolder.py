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
  the file and what to do (never advice to load it unsafely). :func:`read_record` also checks a record
  against its schema (:data:`FIT_SCHEMA`, :data:`SUMMARY_SCHEMA`): the keys it must have, their types, and
  the format version.
- Files are written atomically through :func:`atomic_file` and :func:`atomic_path`: into a temporary
  ``.bayes_cf-tmp-<host>-<pid>-<random>-NAME`` beside the target, renamed into place when complete. The
  temporary's name records who wrote it, so a run that takes over a dead writer's lock removes exactly the
  temporaries that the dead process on this host left behind (:func:`remove_partial_writes`) and nothing
  else: a user's own files, hidden or not, are never touched.
- :func:`locked` refuses a folder that already holds files but nothing of bayes_cf's (no record, model,
  checkpoint, log or lock): a user's project folder never silently becomes a run folder
  (:class:`ForeignFolderError`).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import shutil
import socket
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

from bayes_cf.errors import BayesCFError, DataError

__all__ = ["CellFolder", "EvalFolder", "FIT_FORMAT", "FIT_SCHEMA", "FolderBusyError", "ForeignFolderError",
           "GridFolder", "LOCK", "OverwriteError", "ReportFolder", "RunFolder", "SUMMARY_SCHEMA", "TEMP_PREFIX",
           "atomic_file", "atomic_path", "check_identity", "check_schema", "clear", "ensure_folder", "is_temporary",
           "locked", "read_json", "read_record", "remove_partial_writes", "run_folder_path", "torch_load"]

LOCK = ".bayes_cf.lock"
#: The start of every temporary file's name (see :func:`atomic_path`).
TEMP_PREFIX = ".bayes_cf-tmp-"


class FolderBusyError(BayesCFError):
    """Another process is writing the folder."""


class OverwriteError(BayesCFError):
    """The folder holds a finished result of something else."""


class ForeignFolderError(BayesCFError):
    """The folder holds files that bayes_cf did not write and is not a folder of the kind asked for."""


# ---------------------------------------------------------------------- atomic writes and their temporaries
def _host_tag(host: str | None = None) -> str:
    """Eight hex digits naming the host (a temporary's name records where its writer ran)."""
    return hashlib.sha256((host or socket.gethostname()).encode()).hexdigest()[:8]


#: ``.bayes_cf-tmp-<host>-<pid>-<random>-NAME``: mkstemp's random part is eight characters of [a-z0-9_].
_TEMP = re.compile(re.escape(TEMP_PREFIX) + r"(?P<host>[0-9a-f]{8})-(?P<pid>[0-9]+)-[a-z0-9_]{8}-.+\Z", re.S)


def is_temporary(name: str) -> bool:
    """Whether ``name`` is the name of one of bayes_cf's temporary files."""
    return _TEMP.match(name) is not None


@contextmanager
def atomic_path(path, suffix: str = ""):
    """Yield the name of a new, empty temporary file beside ``path``; when the block ends normally the
    temporary replaces ``path`` in one rename, else it is removed. For writers that take a file name."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f"{TEMP_PREFIX}{_host_tag()}-{os.getpid()}-",
                               suffix=f"-{path.name[-80:]}{suffix}", dir=path.parent)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file the mode open() would
        os.replace(tmp, path)
    except BaseException:
        if os.path.lexists(tmp):
            os.unlink(tmp)
        raise


@contextmanager
def atomic_file(path):
    """Yield a binary file open for writing; when the block ends normally its bytes are flushed to disk and
    the file replaces ``path`` in one rename (see :func:`atomic_path`), else nothing of it is left."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()


def remove_partial_writes(folder, depth: int = 3) -> list[Path]:
    """Remove the temporaries (:func:`atomic_path`) that dead writers on this host left in ``folder`` and in
    its folders up to ``depth`` levels below (symbolic links are not followed); returns what was removed.

    A file is removed only when its name has the temporaries' exact form, records this host, and records
    a process that no longer runs: a live writer's temporary, another host's, and every other file stay.
    """
    folder, me, removed = Path(folder), _host_tag(), []
    for root, dirs, files in os.walk(folder):
        if len(Path(root).relative_to(folder).parts) >= depth:
            dirs[:] = []
        for name in files:
            m = _TEMP.match(name)
            if m is None or m["host"] != me or _alive(int(m["pid"])):
                continue
            p = Path(root) / name
            if p.is_file() and not p.is_symlink():
                p.unlink(missing_ok=True)
                removed.append(p)
    return removed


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
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, OverflowError, ValueError):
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
    created is removed again if the block leaves it empty (a fit that failed before writing anything).

    ``what`` names the folder's kind in messages (``"run folder"``, ``"evaluation folder"``, ``"grid
    folder"``); an existing folder that holds files but none of bayes_cf's (:func:`check_not_foreign`) is
    refused with :class:`ForeignFolderError`."""
    created = not Path(folder).exists()
    folder = ensure_folder(folder)
    if not created:
        check_not_foreign(folder, what)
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
            remove_partial_writes(folder)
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


def check_not_foreign(folder, what: str = "run folder") -> None:
    """Refuse (:class:`ForeignFolderError`) an existing folder that holds something while nothing in it is
    bayes_cf's (a run, evaluation or grid folder's records, model, checkpoint, log, lock or temporaries):
    bayes_cf writes into an empty folder, or into one of its own. ``what`` names the kind in the message."""
    folder = Path(folder)
    try:
        names = sorted(os.listdir(folder))
    except OSError:
        return  # not listable: the write itself reports the problem
    if not names:
        return
    if any(n in _ALL_MARKERS or n.startswith(LOCK) or is_temporary(n) for n in names):
        return
    shown = ", ".join(repr(n) for n in names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
    raise ForeignFolderError(f"{folder}: holds files that bayes_cf did not write ({shown}) and is not a {what}; "
                             "nothing was written: give --out a new or empty folder")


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


# ---------------------------------------------------------------------- what the records must hold
#: The format of ``fit.json`` this version writes and reads (a record without the key is of format 1).
FIT_FORMAT = 1


class Key:
    """One key of a record's schema: the JSON types its value may have, whether it must be there, whether
    ``null`` is allowed, and the schema of the table it holds (``keys``) or of its list's items (``items``)."""

    def __init__(self, *types, required: bool = True, null: bool = False, keys: dict | None = None,
                 items: tuple = ()):
        self.types, self.required, self.null, self.keys, self.items = types, required, null, keys, items


def _optional(*types, **kw) -> Key:
    return Key(*types, required=False, **kw)


_TYPE_NAMES = {dict: "table", list: "list", str: "string", int: "integer", float: "number", bool: "true/false"}


def _json_type(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true/false"
    for t in (dict, list, str, int, float):
        if isinstance(value, t):
            return _TYPE_NAMES[t]
    return type(value).__name__


def _is(value, types) -> bool:
    if isinstance(value, bool):   # JSON true/false is not a number
        return bool in types
    if isinstance(value, float) and float in types:
        return math.isfinite(value)
    if isinstance(value, int) and (int in types or float in types):
        return True
    return any(t not in (int, float, bool) and isinstance(value, t) for t in types)


_SPEC = {"name": Key(str), "mean": Key(str), "residual": Key(str), "likelihood": _optional(str)}
#: ``fit.json`` of a run folder (``bayes-cf fit``, the grid's cells).
FIT_SCHEMA = {
    "format": Key(int),
    "model_spec": Key(dict, keys=_SPEC),
    "inference_spec": Key(dict, keys={"method": Key(str)}),
    "seed": Key(int),
    "data": Key(dict, keys={"name": Key(str), "hash": Key(str), "dt": Key(float), "pairs": Key(int)}),
    "split": Key(dict, keys={"train": Key(list, items=(str,)), "val": _optional(list, items=(str,)),
                             "test": Key(list, items=(str,))}),
    "parameters": Key(dict),
    "segments": _optional(dict),
    "best_epoch": _optional(int),
    "stopped": _optional(str, null=True),
    "history": _optional(list, items=(dict,)),
    "nugget": _optional(str),
    "mean_diagnostics": _optional(dict),
    "data_checks": _optional(dict),
    "diagnostics": _optional(dict),
    "provenance": _optional(dict),
}
#: ``summary.json`` of an evaluation folder (``bayes-cf evaluate``, the grid's cells).
SUMMARY_SCHEMA = {
    "model": _optional(str),
    "run": _optional(str),
    "pairs": _optional(str),
    "rollouts": _optional(dict),
    "conditioning": _optional(str),
    "decompose": _optional(bool),
    "protocol": _optional(dict),
    "mean_diagnostics": _optional(dict),
    "calibration": _optional(list, items=(dict,)),
    "uncertainty": _optional(dict),
    "intervals": _optional(list, items=(dict,)),
    "comparisons": _optional(int),
    "log_score": _optional(list, items=(dict,)),
    "by_model": Key(list, items=(dict,)),
}


def check_schema(obj, schema: dict, path, what: str = "record", remedy: str = "refit into a new folder",
                 _at: str = "") -> dict:
    """``obj`` if it holds what ``schema`` asks (:class:`Key` by key), else
    :class:`~bayes_cf.errors.DataError` naming the file and the first missing or wrong key (dotted within
    tables, ``[i]`` within lists)."""
    def bad(key, problem):
        raise DataError(path, f"key '{key}' {problem}: this {what} is damaged or not bayes_cf's; {remedy}")

    def a(word: str) -> str:
        return f"{'an' if word[0] in 'aeiou' else 'a'} {word}"

    if not isinstance(obj, dict):
        bad(_at.rstrip(".") or "(top)", f"is {a(_json_type(obj))}, not a table")
    for name, key in schema.items():
        full = f"{_at}{name}"
        if name not in obj:
            if key.required:
                bad(full, "is missing")
            continue
        value = obj[name]
        want = " or ".join(_TYPE_NAMES[t] for t in key.types)
        if value is None:
            if key.null:
                continue
            bad(full, f"is null, not {a(want)}")
        if isinstance(value, float) and not math.isfinite(value) and float in key.types:
            bad(full, f"is not finite ({value})")
        if not _is(value, key.types):
            bad(full, f"is {a(_json_type(value))}, not {a(want)}")
        if key.keys is not None:
            check_schema(value, key.keys, path, what, remedy, f"{full}.")
        if key.items and isinstance(value, list):
            for i, item in enumerate(value):
                if not _is(item, key.items):
                    bad(f"{full}[{i}]", f"is {a(_json_type(item))}, not "
                                        f"{a(' or '.join(_TYPE_NAMES[t] for t in key.items))}")
    return obj


#: The schema of each record by file name, with what it is called and what to do about a damaged one.
_RECORDS = {"fit.json": (FIT_SCHEMA, "fit record", "refit into a new folder"),
            "summary.json": (SUMMARY_SCHEMA, "evaluation summary", "evaluate again into a new folder")}


def read_record(path, what: str | None = None) -> dict:
    """A run folder's ``fit.json`` or an evaluation's ``summary.json``, checked against its schema
    (:data:`FIT_SCHEMA`, :data:`SUMMARY_SCHEMA`) and format version; anything else is
    :class:`~bayes_cf.errors.DataError`, one line naming the file and the key."""
    path = Path(path)
    schema, name, remedy = _RECORDS[path.name]
    what = what or name
    obj = read_json(path, what)
    if path.name == "fit.json":
        fmt = obj.get("format")
        if fmt != FIT_FORMAT:
            said = repr(fmt) if "format" in obj else "missing"
            raise DataError(path, f"key 'format' is {said}: this {what} was written by another version of "
                                  f"bayes_cf (this one reads format {FIT_FORMAT}); {remedy}")
    return check_schema(obj, schema, path, what, remedy)


def check_identity(folder, record: str, want: dict, overwrite: bool, what: str) -> bool:
    """Whether ``folder`` already holds a finished result in ``record`` (``fit.json``, ``summary.json``).

    ``want`` maps keys of that file to the values this run will write; a finished result whose values
    differ is refused (:class:`OverwriteError`) unless ``overwrite``, and so is a record that fails its
    schema (:func:`read_record`). Returns True when a finished result of something else, or a damaged one,
    is there (and ``overwrite`` allows replacing it).
    """
    path = Path(folder) / record
    if not path.exists():
        return False
    try:
        old = read_record(path) if record in _RECORDS else read_json(path, record)
    except DataError:
        if not overwrite:
            raise
        return True     # a damaged record is replaced when asked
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
    COMPARISONS = "comparisons.parquet"
    COMPARISONS_CSV = "comparisons.csv"
    LOG_SCORES = "log_scores.parquet"
    OUTPUTS = (SCORES_CSV, SCORES, SUMMARY_MD, SUMMARY, CALIBRATION_CSV, CALIBRATION, COMPARISONS_CSV, COMPARISONS,
               LOG_SCORES)

    scores = _File(SCORES)
    summary = _File(SUMMARY)
    calibration = _File(CALIBRATION)
    comparisons = _File(COMPARISONS)
    log_scores = _File(LOG_SCORES)

    def read_summary(self) -> dict:
        """``summary.json``, checked against :data:`SUMMARY_SCHEMA`."""
        return read_record(self.summary, "evaluation summary")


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
        """The fit record, checked against :data:`FIT_SCHEMA` (a folder without one is not a run folder);
        ``tables`` are further keys that must hold tables."""
        if not self.fit.exists():
            raise DataError(self.path, f"not a run folder (no {self.FIT}): fit a model there first")
        rec = read_record(self.fit, "fit record")
        check_schema(rec, {key: Key(dict) for key in tables}, self.fit, "fit record")
        return rec


def run_folder_path(path) -> Path:
    """The run folder ``path`` names: itself, or, for a grid cell's folder (no ``fit.json`` of its own), the
    cell's ``run/``."""
    path = Path(path)
    if not (path / RunFolder.FIT).exists() and (path / CellFolder.RUN / RunFolder.FIT).exists():
        return path / CellFolder.RUN
    return path


class CellFolder(_Folder):
    """One grid cell: its fit (``run/``), its evaluation (``eval/``), its record and figure data."""

    RECORD = "cell.json"
    LOG = "cell.log"
    RUN = "run"
    EVAL = "eval"
    SCORES = "scores.parquet"
    CALIBRATION = "calibration.parquet"
    LOG_SCORES = "log_scores.parquet"
    EXAMPLES = "examples.npz"
    PLATOON = "platoon.npz"
    STRING_STABILITY = "platoon_string_stability.csv"
    CONTEXT_SCALES = "context_scales.parquet"
    SUMO = "sumo"

    record = _File(RECORD)
    log = _File(LOG)
    run = _File(RUN, RunFolder)
    eval = _File(EVAL, EvalFolder)
    scores = _File(SCORES)
    calibration = _File(CALIBRATION)
    log_scores = _File(LOG_SCORES)
    examples = _File(EXAMPLES)
    platoon = _File(PLATOON)
    string_stability = _File(STRING_STABILITY)
    context_scales = _File(CONTEXT_SCALES)
    sumo = _File(SUMO)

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
    COMPARISONS = "comparisons.parquet"
    COMPARISONS_CSV = "comparisons.csv"
    LOG_SCORES = "log_scores.parquet"
    SUMMARY = "summary.json"
    SUMMARY_MD = "summary.md"
    GRID = "grid.json"
    LOG = "grid.log"
    DEMO = "demo.json"

    cells = _File(CELLS)
    scores = _File(SCORES)
    calibration = _File(CALIBRATION)
    comparisons = _File(COMPARISONS)
    log_scores = _File(LOG_SCORES)
    summary = _File(SUMMARY)
    summary_md = _File(SUMMARY_MD)
    grid = _File(GRID)
    demo = _File(DEMO)
    log = _File(LOG)

    def cell(self, name: str) -> CellFolder:
        return CellFolder(self.path / self.CELLS / name)

    def cell_folders(self) -> list[CellFolder]:
        return [CellFolder(p) for p in sorted(self.cells.glob("*")) if p.is_dir()] if self.cells.is_dir() else []


#: The names that make a folder one of the kind (:func:`check_not_foreign` takes any of them as bayes_cf's).
_MARKERS = {
    "run folder": {RunFolder.MODEL, RunFolder.FIT, RunFolder.CHECKPOINT, RunFolder.LOG, RunFolder.POSTERIOR,
                   RunFolder.DIAGNOSTICS},
    "evaluation folder": set(EvalFolder.OUTPUTS),
    "grid folder": {GridFolder.CELLS, GridFolder.GRID, GridFolder.LOG, GridFolder.DEMO, GridFolder.SCORES,
                    GridFolder.SUMMARY},
    "SUMO run folder": {"sumo.json"},   # bayes_cf.sumo.study: the settings of a run, written before SUMO starts
}
_ALL_MARKERS = set().union(*_MARKERS.values())
