"""The files of a grid folder, read as bad input when damaged: one schema, one line naming the file and the key.

A grid's folder (``bayes-cf ablate``, ``demo``) holds ``grid.json``, the collected ``scores.parquet`` and
``calibration.parquet``, and per cell ``cells/<cell>/`` with ``cell.json``, ``scores.parquet``,
``calibration.parquet``, ``context_scales.parquet``, ``examples.npz`` and ``platoon.npz``. Every reader of
these files (the grid's collection, the report) goes through the functions here:

* :func:`read_table` reads a parquet file and checks its columns;
* :func:`read_arrays` loads an ``.npz`` with ``allow_pickle=False`` and checks its arrays;
* :func:`check_grid` and :func:`check_cell_record` check what ``grid.json`` and ``cell.json`` hold, including
  that a cell's folder lies inside the grid's ``cells/`` folder.

A truncated, empty, foreign or damaged file, a table without the columns bayes_cf writes or an archive
without its arrays is a :class:`~bayes_cf.errors.DataError` whose message names the file (and the key or
column), says what is wrong and what to do; it never advises loading a file unsafely.
"""

from __future__ import annotations

from pathlib import Path

from bayes_cf.errors import DataError

__all__ = ["CALIBRATION_COLUMNS", "CONTEXT_SCALES_COLUMNS", "EXAMPLES_ARRAYS", "LOG_SCORE_COLUMNS", "PLATOON_ARRAYS",
           "SCORES_COLUMNS", "check_cell_files", "check_cell_record", "check_grid", "read_arrays", "read_table"]

#: The columns every reader of a scores table relies on.
SCORES_COLUMNS = ("model", "mean", "residual", "method", "pair", "start", "state", "metric", "value", "seed",
                  "inference", "cell")
#: The columns of a calibration table that the summary and the report read.
CALIBRATION_COLUMNS = ("model", "method", "state", "step", "cov50", "cov90", "ssr", "seed", "inference", "cell")
#: The columns of a log-score table (an evaluation's; a cell's adds the last four, its tags).
LOG_SCORE_COLUMNS = ("model", "mean", "residual", "method", "likelihood", "pair", "steps", "value", "seed",
                     "inference", "cell", "fold")
#: A cell's learned scales along its test pairs.
CONTEXT_SCALES_COLUMNS = ("pair_id", "t", "s", "dv", "v", "a", "l", "sigma")
#: A cell's example rollouts (an empty archive means: no test pair long enough for an example).
EXAMPLES_ARRAYS = ("pair_id", "t0", "t", "hist_t", "sim_a", "sim_v", "sim_s", "true_a", "true_v", "true_s",
                   "hist_a", "hist_v", "hist_s", "K")
#: A cell's platoon.
PLATOON_ARRAYS = ("t", "v", "p", "gap", "dv", "collided")

_REDO = "delete the cell's folder and rerun the grid to recompute it"


def _advice(path: Path) -> str:
    return _REDO if path.parent.parent.name == "cells" else "rerun the grid (bayes-cf ablate) to collect it anew"


def read_table(path, what: str, columns: tuple = ()):
    """The pandas frame in the parquet file ``path``; a damaged file or one without ``columns`` is
    :class:`~bayes_cf.errors.DataError`."""
    import pandas as pd

    path = Path(path)
    if not path.is_file():
        raise DataError(path, f"no {what} here" if not path.exists() else f"this {what} is not a file")
    try:
        frame = pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises ArrowInvalid, OSError, ... for damaged files
        raise DataError(path, f"this {what} is damaged, truncated or not bayes_cf's ({type(exc).__name__}); "
                              f"{_advice(path)}") from None
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise DataError(path, f"this {what} is not bayes_cf's: no column {', '.join(map(repr, missing))}; "
                              f"{_advice(path)}", column=missing[0])
    return frame


def read_arrays(path, what: str, arrays: tuple = (), allow_empty: bool = False) -> dict:
    """The arrays of the ``.npz`` file ``path`` (loaded with ``allow_pickle=False``), as a dict; a damaged
    file, one holding objects or one without ``arrays`` is :class:`~bayes_cf.errors.DataError`. An empty
    archive is accepted when ``allow_empty``."""
    import numpy as np

    path = Path(path)
    if not path.is_file():
        raise DataError(path, f"no {what} here" if not path.exists() else f"this {what} is not a file")
    try:
        with open(path, "rb") as fh:
            zipped = fh.read(4) in (b"PK\x03\x04", b"PK\x05\x06")  # an .npz is a zip of .npy files (or empty)
        if not zipped:
            raise DataError(path, f"this {what} is damaged, truncated or not bayes_cf's (not an .npz archive); "
                                  f"{_advice(path)}")
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except ValueError as exc:
        if "pickle" in str(exc):
            raise DataError(path, f"this {what} holds Python objects, not plain arrays, so it is not bayes_cf's and "
                                  f"is not loaded; {_advice(path)}") from None
        raise DataError(path, f"this {what} is damaged, truncated or not bayes_cf's (ValueError); "
                              f"{_advice(path)}") from None
    except DataError:
        raise
    except Exception as exc:  # BadZipFile, EOFError, OSError, zlib.error, ... for damaged files
        raise DataError(path, f"this {what} is damaged, truncated or not bayes_cf's ({type(exc).__name__}); "
                              f"{_advice(path)}") from None
    if not out and allow_empty:
        return out
    missing = [k for k in arrays if k not in out]
    if missing:
        raise DataError(path, f"this {what} is not bayes_cf's: no array {', '.join(map(repr, missing))}; "
                              f"{_advice(path)}")
    return out


def check_cell_files(folder) -> None:
    """A finished cell's figure data read back (those that are there): its context scales, example rollouts and
    platoon, so that a damaged one is refused before anything is built from the others."""
    from bayes_cf.runfolder import CellFolder

    cf = CellFolder(folder)
    if cf.context_scales.exists():
        read_table(cf.context_scales, "cell's context scales", CONTEXT_SCALES_COLUMNS)
    if cf.examples.exists():
        read_arrays(cf.examples, "cell's example rollouts", EXAMPLES_ARRAYS, allow_empty=True)
    if cf.platoon.exists():
        read_arrays(cf.platoon, "cell's platoon", PLATOON_ARRAYS)


# ---------------------------------------------------------------------- grid.json and cell.json
#: Keys of a cell record and the types their values must have where present (``None`` allowed for all).
_CELL_TYPES = {"name": str, "status": str, "folder": str, "key": str, "model": str, "mean": str, "residual": str,
               "likelihood": str, "inference": str, "method": str, "seed": int, "attempts": int, "error": str,
               "data": dict, "model_spec": dict, "inference_spec": dict, "protocol": dict, "wall_seconds": dict,
               "parameters": dict, "mean_diagnostics": dict, "rollouts": dict, "platoon": dict, "fold": int,
               "depends_on": dict, "train_hours": (int, float), "train_fraction": (int, float)}
#: A finished cell's record must say what it is.
_DONE_REQUIRED = ("name", "key", "model", "method", "seed")
#: Keys of ``grid.json`` and their types (``None`` allowed for ``data`` and ``protocol``).
_GRID_TYPES = {"cells": list, "skipped": list, "data": dict, "protocol": dict, "provenance": dict, "machine": dict,
               "wall_seconds": (int, float), "scheduler": str, "code": dict, "oracle": dict}


def _type_name(t) -> str:
    names = {str: "a string", int: "a whole number", dict: "a JSON object", list: "a list", float: "a number"}
    return " or ".join(names.get(x, x.__name__) for x in (t if isinstance(t, tuple) else (t,)))


def _bad_type(value, want) -> bool:
    if value is None:
        return False
    if isinstance(value, bool):
        return True
    return not isinstance(value, want)


def check_cell_record(rec, origin, key: str = "", root=None) -> dict:
    """``rec`` (a cell's record, from its ``cell.json`` or an entry ``key`` of ``grid.json``) checked: an object
    whose known keys hold values of their types, with ``name``, ``key``, ``model``, ``method`` and ``seed`` when
    it is finished, and (with ``root``, the grid's folder) a ``folder`` inside ``root/cells``."""
    where = f"{key}." if key else ""
    if not isinstance(rec, dict):
        raise DataError(origin, f"key '{key or 'cells'}' must be a JSON object (a cell's record), got "
                                f"{type(rec).__name__}: the file is damaged or not bayes_cf's; rerun the grid")
    for k, want in _CELL_TYPES.items():
        if k in rec and _bad_type(rec[k], want):
            raise DataError(origin, f"key '{where}{k}' must be {_type_name(want)}, got {rec[k]!r:.60}: the file is "
                                    "damaged or not bayes_cf's; rerun the grid")
    if rec.get("status") == "done":
        missing = [k for k in _DONE_REQUIRED if rec.get(k) is None]
        if missing:
            raise DataError(origin, f"key '{where}{missing[0]}' is missing from a finished cell's record: the file "
                                    "is damaged or not bayes_cf's; rerun the grid")
    if root is not None:
        if not isinstance(rec.get("folder"), str) or not rec["folder"]:
            raise DataError(origin, f"key '{where}folder' is missing: the file is damaged or not bayes_cf's; "
                                    "rerun the grid")
        inside(Path(root) / rec["folder"], Path(root) / "cells", origin, f"{where}folder")
    return rec


def inside(path: Path, folder: Path, origin, key: str) -> Path:
    """``path`` resolved, checked to lie strictly inside ``folder`` (resolved); else :class:`DataError`."""
    resolved, base = Path(path).resolve(), Path(folder).resolve()
    if resolved == base or not resolved.is_relative_to(base):
        raise DataError(origin, f"key '{key}' points outside the grid's {folder.name}/ folder ({path}); "
                                "bayes_cf reads and writes cells only inside it")
    return resolved


def check_grid(grid, origin, root) -> dict:
    """``grid.json``'s content checked (see :func:`check_cell_record` for each of its ``cells``)."""
    if not isinstance(grid, dict):
        raise DataError(origin, f"this grid record is not bayes_cf's (a JSON {type(grid).__name__}, not an object); "
                                "rerun the grid")
    if "cells" not in grid:
        raise DataError(origin, "key 'cells' is missing: the grid record is damaged or not bayes_cf's; rerun the "
                                "grid")
    for k, want in _GRID_TYPES.items():
        if k in grid and _bad_type(grid[k], want):
            raise DataError(origin, f"key '{k}' must be {_type_name(want)}, got {grid[k]!r:.60}: the grid record is "
                                    "damaged or not bayes_cf's; rerun the grid")
    if not grid["cells"]:
        raise DataError(origin, "key 'cells' is an empty list: this grid ran no cells, so there is nothing to "
                                "report; rerun the grid")
    names = set()
    for i, rec in enumerate(grid["cells"]):
        check_cell_record(rec, origin, f"cells[{i}]", root)
        if rec.get("name") in names:
            raise DataError(origin, f"key 'cells[{i}].name' repeats the cell {rec['name']!r}: the grid record is "
                                    "damaged; rerun the grid")
        names.add(rec.get("name"))
    for i, s in enumerate(grid.get("skipped") or []):
        if not isinstance(s, dict) or not all(isinstance(s.get(k), str) for k in ("model", "inference", "reason")):
            raise DataError(origin, f"key 'skipped[{i}]' must be an object with model, inference and reason: the "
                                    "grid record is damaged; rerun the grid")
    return grid
