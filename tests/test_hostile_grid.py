"""A hostile corpus for grids, through the real command line in a subprocess: damaged cell files and grid
records, a spec name that would escape the output folder, more workers than cores, and cells that other code
computed. Every refusal is exit status 2 and one line on stderr that names the file (and key) and never
advises loading a file unsafely."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import cli_runner

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--samples", "8", "--platoon-vehicles", "3", "--platoon-duration", "200", "--max-epochs", "1"]


def cli(*args, cwd=ROOT, timeout=600):
    """``python -m bayes_cf ARGS`` in a process of its own, forked warm (tests/cli_runner.py)."""
    return cli_runner.run(*args, cwd=cwd, timeout=timeout)


def refused(proc, *words):
    """Exit 2, exactly one line on stderr, no traceback, and the key words in it."""
    err = proc.stderr.strip()
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for w in words:
        assert w.lower() in err.lower(), (w, err)
    return err


def ablate(out, *extra):
    return cli("ablate", "--models", "idm-se", "--inference", "map", "--data", "fhwa-hv", "--out", out,
               "--workers", "1", "--quiet", *TINY, *extra)


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """A finished one-cell grid and its report."""
    out = tmp_path_factory.mktemp("hostile-grid") / "grid"
    proc = ablate(out)
    assert proc.returncode == 0, proc.stderr
    return out


def _copy(src, dst) -> Path:
    shutil.copytree(src, dst)
    return dst


def _as_this_code(out: Path) -> Path:
    """Say in each cell record that the code on disk now computed it (the files may change while a session
    runs), so that a rerun's answer is about the damage a test made, not about the code identity."""
    from bayes_cf.experiment.identity import code_identity, source_hash

    source_hash.cache_clear()
    for record in (out / "cells").glob("*/cell.json"):
        rec = json.loads(record.read_text())
        rec["depends_on"]["code"] = code_identity()
        record.write_text(json.dumps(rec))
    return out


def _cell(out: Path) -> Path:
    [cell] = sorted((out / "cells").glob("*"))
    return cell


def _damage(target: Path, how: str) -> None:
    if how == "garbage":
        target.write_bytes(b"\x00\x17garbage" * 60)
    elif how == "truncated":
        target.write_bytes(target.read_bytes()[:200])
    elif how == "empty":
        target.write_bytes(b"")
    elif how == "columns":
        pd.DataFrame({"x": [1.0, 2.0]}).to_parquet(target)
    elif how == "arrays":
        np.savez(target, t=np.arange(3.0))
    elif how == "pickled":
        np.savez(target, pair_id=np.array([{"rm": "-rf"}], dtype=object))
    elif how == "folder":
        target.unlink()
        target.mkdir()
    else:
        raise AssertionError(how)


# -- damaged cell files: the report and a rerun of the grid ---------------------------------------------------
@pytest.mark.parametrize("name,how,words", [
    ("examples.npz", "garbage", ["damaged"]),
    ("examples.npz", "pickled", ["python objects"]),
    ("examples.npz", "arrays", ["no array"]),
    ("platoon.npz", "truncated", ["damaged"]),
    ("platoon.npz", "empty", ["damaged"]),
    ("platoon.npz", "folder", ["not a file"]),
])
def test_a_damaged_cell_figure_file_is_refused_by_the_report(grid, tmp_path, name, how, words):
    out = _copy(grid, tmp_path / "grid")
    target = _cell(out) / name
    _damage(target, how)
    err = refused(cli("report", out), str(target), *words)
    assert "allow_pickle" not in err and "pickle.load" not in err


@pytest.mark.parametrize("name,how,words", [
    ("scores.parquet", "garbage", ["damaged"]),
    ("scores.parquet", "columns", ["no column"]),
    ("calibration.parquet", "truncated", ["damaged"]),
    ("calibration.parquet", "empty", ["damaged"]),
    ("cell.json", "types", ["cell.json", "key 'seed'", "whole number"]),
])
def test_a_damaged_cell_table_is_refused_by_a_rerun(grid, tmp_path, name, how, words):
    out = _as_this_code(_copy(grid, tmp_path / "grid"))
    target = _cell(out) / name
    if how == "types":
        rec = json.loads(target.read_text())
        target.write_text(json.dumps({**rec, "seed": "zero"}))
    else:
        _damage(target, how)
    refused(ablate(out), name, *words)


@pytest.mark.parametrize("name,how", [("scores.parquet", "garbage"), ("scores.parquet", "columns"),
                                      ("calibration.parquet", "truncated")])
def test_a_damaged_collected_table_is_refused_by_the_report(grid, tmp_path, name, how):
    out = _copy(grid, tmp_path / "grid")
    _damage(out / name, how)
    refused(cli("report", out), str(out / name))


# -- damaged grid records ----------------------------------------------------------------------------------
@pytest.mark.parametrize("edit,words", [
    (lambda g: {**g, "cells": []}, ["key 'cells'", "empty"]),
    (lambda g: {k: v for k, v in g.items() if k != "cells"}, ["key 'cells'", "missing"]),
    (lambda g: {**g, "cells": {"a": 1}}, ["key 'cells'", "list"]),
    (lambda g: {**g, "cells": ["cell"]}, ["key 'cells[0]'"]),
    (lambda g: {**g, "cells": [{**g["cells"][0], "folder": "../../../../etc"}]}, ["cells[0].folder", "outside"]),
    (lambda g: {**g, "cells": [{**g["cells"][0], "status": 1}]}, ["cells[0].status"]),
    (lambda g: {**g, "cells": [{k: v for k, v in g["cells"][0].items() if k != "name"}]}, ["cells[0].name"]),
    (lambda g: {**g, "cells": g["cells"] * 2}, ["repeats"]),
    (lambda g: {**g, "skipped": ["x"]}, ["skipped[0]"]),
    (lambda g: {**g, "data": "fhwa-hv"}, ["key 'data'"]),
])
def test_a_damaged_grid_record_is_refused_by_the_report(grid, tmp_path, edit, words):
    out = _copy(grid, tmp_path / "grid")
    record = out / "grid.json"
    record.write_text(json.dumps(edit(json.loads(record.read_text()))))
    refused(cli("report", out), "grid.json", *words)


# -- names that become paths ----------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["../../../escaped", "sub/dir", "..", ".hidden"])
def test_a_spec_name_that_would_leave_the_output_folder_is_refused(tmp_path, name):
    spec = tmp_path / "specs" / "evil.toml"
    spec.parent.mkdir()
    spec.write_text(f'base = "idm-se"\nname = "{name}"\n')
    out = tmp_path / "a" / "b" / "grid"
    refused(cli("ablate", "--models", spec, "--inference", "map", "--data", "fhwa-hv", "--out", out, "--quiet",
                *TINY), "evil.toml", "key 'name'", "cannot name a folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["specs"]     # nothing written anywhere
    refused(cli("fit", spec, "--data", "fhwa-hv", "--out", tmp_path / "run"), "evil.toml", "key 'name'")


# -- resources ------------------------------------------------------------------------------------------------
def test_more_workers_than_cores_are_refused_before_anything_starts(tmp_path):
    n = len(os.sched_getaffinity(0)) + 1
    refused(ablate(tmp_path / "g", "--workers", n), f"--workers {n}", "cores", "--force")
    refused(ablate(tmp_path / "g", "--workers", "1000"), "--workers 1000", "cores")
    refused(ablate(tmp_path / "g", "--workers", "100000", "--force"), "--workers", "between 1 and 1,024")
    refused(cli("demo", "--quick", "--out", tmp_path / "d", "--workers", "1000"), "--workers 1000", "cores")
    assert not (tmp_path / "g").exists() and not (tmp_path / "d").exists()


# -- cells of other code ------------------------------------------------------------------------------------------
def test_a_cell_of_other_code_is_refused_and_overwrite_recomputes_it(grid, tmp_path):
    out = _copy(grid, tmp_path / "grid")
    cell = _cell(out)
    rec = json.loads((cell / "cell.json").read_text())
    ours = rec["depends_on"]["code"]["sources"]
    rec["depends_on"]["code"].update(sources="f" * 64, version="0.0.1")
    (cell / "cell.json").write_text(json.dumps(rec))
    refused(ablate(out), str(cell), "other code", "0.0.1", "ffffffffffff", "--overwrite")
    legacy = {k: v for k, v in rec.items() if k != "depends_on"}     # a record that does not say
    (cell / "cell.json").write_text(json.dumps(legacy))
    refused(ablate(out), str(cell), "does not record which code")
    proc = ablate(out, "--overwrite")
    assert proc.returncode == 0, proc.stderr
    new = json.loads((cell / "cell.json").read_text())
    assert new["status"] == "done" and new["attempts"] == 1 and new["depends_on"]["code"]["sources"] != "f" * 64
    assert len(new["depends_on"]["code"]["sources"]) == len(ours) == 64
    assert "recomputing" in (out / "grid.log").read_text()
    proc = cli("report", out)
    assert proc.returncode == 0, proc.stderr
    md = (out / "report.md").read_text()
    assert f"sources {new['depends_on']['code']['sources'][:12]}" in md and "| code |" in md


@pytest.mark.parametrize("what", ["cells", "cell"])
def test_a_file_where_the_grid_keeps_its_cells_is_refused(grid, tmp_path, what):
    out = _as_this_code(_copy(grid, tmp_path / "grid"))
    target = out / "cells" if what == "cells" else _cell(out)
    shutil.rmtree(target)
    target.write_text("not a folder")
    refused(ablate(out), str(target), "is a file")
