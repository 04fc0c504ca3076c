"""Ablation grids on real Dask schedulers: cells keyed by hash, skipped when finished, retried when their
worker dies, recorded when they fail, and nothing finished lost when the whole run is killed."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pandas as pd
import pytest

from bayes_cf.data import load
from bayes_cf.errors import SpecError
from bayes_cf.experiment import Cell, Protocol, grid_cells, run_grid
from bayes_cf.specs import INFERENCE_DIR, MODELS_DIR, load_inference_spec, load_model_spec

ROOT = Path(__file__).resolve().parents[1]
TINY = Protocol(samples=8, platoon_vehicles=3, platoon_duration=200.0, example_rollouts=4)
TINY_ARGS = ["--samples", "8", "--platoon-vehicles", "3", "--platoon-duration", "200"]


@pytest.fixture(scope="module")
def table():
    return load("fhwa-hv")


def _cells(tmp_path):
    return sorted((tmp_path / "cells").glob("*"))


def _records(out: Path) -> dict:
    return {p.name: json.loads((p / "cell.json").read_text()) for p in sorted((out / "cells").glob("*"))
            if (p / "cell.json").exists()}


def _bayes_cf(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "bayes_cf", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def test_grid_cells_pair_bayesian_specs_with_the_idm_only():
    cells, skipped = grid_cells(MODELS_DIR, [INFERENCE_DIR / "map.toml", INFERENCE_DIR / "nuts.toml"],
                                seeds=[0, 1])
    maps = [c for c in cells if c.label == "map"]
    nuts = [c for c in cells if c.label == "nuts"]
    assert len(maps) == 34 and len(nuts) == 10  # 17 specs x 2 seeds; 5 IDM specs (one Student-t) x 2 seeds
    assert {c.model.mean for c in nuts} == {"idm"}   # the hybrid mean has the IDM's parameters, but MAP only
    assert "idm-matern52-t" in {c.model.name for c in nuts}   # the lean sampler draws its noise weights
    # for NUTS: the 12 non-IDM specs
    assert len(skipped) == 12 and sum("IDM" in s["reason"] for s in skipped) == 12
    assert len({c.name for c in cells}) == len(cells)


def test_cell_key_depends_on_spec_seed_data_and_protocol():
    ms = load_model_spec(MODELS_DIR / "idm-se.toml")
    inf = load_inference_spec(INFERENCE_DIR / "map.toml")
    base = Cell(ms, inf, 0, "map").key("abc", TINY)
    assert Cell(ms, inf, 0, "map").key("abc", TINY) == base
    others = [Cell(ms, inf, 1, "map").key("abc", TINY), Cell(ms, inf, 0, "map").key("abd", TINY),
              Cell(ms, inf, 0, "map").key("abc", replace(TINY, samples=9)),
              Cell(replace(ms, noise=replace(ms.noise, sigma_0=0.2)), inf, 0, "map").key("abc", TINY),
              Cell(ms, replace(inf, map=replace(inf.map, lr=2e-3)), 0, "map").key("abc", TINY)]
    assert len({base, *others}) == 6
    with pytest.raises(SpecError, match="samples"):
        Protocol(samples=1)


def test_local_cluster_grid_records_a_failing_cell_and_skips_finished_ones(table, tmp_path):
    ms = load_model_spec(MODELS_DIR / "idm-se.toml")
    cells, _ = grid_cells([ms], [INFERENCE_DIR / "map.toml"], seeds=[0, 1], max_epochs=2)
    broken = replace(ms, name="idm-se-too-long", segments=replace(ms.segments, length=100000, min_span=100000))
    cells.append(Cell(broken, cells[0].inference, 0, "map"))
    out = tmp_path / "grid"
    res = run_grid(cells, table, out, TINY, workers=2, quiet=True)
    status = {r["name"]: r["status"] for r in res.records}
    assert status == {"idm-se-map-s0": "done", "idm-se-map-s1": "done", "idm-se-too-long-map-s0": "failed"}
    [bad] = res.failed
    assert "no pair is long enough" in bad["error"]
    bad_dir = out / bad["folder"]
    assert "Traceback" in (bad_dir / "cell.log").read_text()
    # the collected tables: both seeds, their spread in the summary, the failure in grid.json
    scores = pd.read_parquet(out / "scores.parquet")
    assert set(scores["seed"]) == {0, 1} and set(scores["model"]) == {"idm-se"}
    # one model: nothing to rank it against, so no best is marked
    assert "±" in (out / "summary.md").read_text() and "**" not in (out / "summary.md").read_text()
    grid = json.loads((out / "grid.json").read_text())
    assert [c["status"] for c in grid["cells"]].count("failed") == 1 and grid["provenance"]["git_commit"]
    assert "±" in res.summary().loc["CRPS(a)", "IDM"]
    # a rerun skips the finished cells (their records untouched) and tries the failed one again
    before = _records(out)
    res2 = run_grid(cells, table, out, TINY, workers=1, quiet=True)
    after = _records(out)
    for name, rec in before.items():
        if rec["status"] == "done":
            assert after[name] == rec
    assert after[bad_dir.name]["attempts"] == 2 and len(res2.failed) == 1
    assert "2 finished before, 1 to run" in (out / "grid.log").read_text()


def _wait(pred, timeout: float, proc=None, what: str = ""):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        got = pred()
        if got:
            return got
        if proc is not None and proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"process ended (rc {proc.returncode}) before {what}: {err[-3000:]}")
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def scheduler(tmp_path):
    """A real Dask scheduler and two workers (with nannies) on loopback, as a user would start them."""
    sched_file = tmp_path / "scheduler.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    procs = [subprocess.Popen(dask + ["--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file",
                                      str(sched_file)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                              start_new_session=True)]
    _wait(lambda: sched_file.exists() and sched_file.stat().st_size > 0, 60, what="the scheduler")
    address = json.loads(sched_file.read_text())["address"]
    for _ in range(2):
        procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                                       "--host", "127.0.0.1", "--no-dashboard"], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, env=env, start_new_session=True))
    from distributed import Client

    with Client(address, timeout="30s") as c:
        c.wait_for_workers(2, timeout=90)
    yield address
    for p in procs[::-1]:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait()


def test_ablate_on_a_scheduler_with_two_workers_retries_a_killed_workers_cell(scheduler, tmp_path):
    out = tmp_path / "grid"
    proc = _bayes_cf("ablate", "--models", "deepar-gibbs", "idm-se", "--inference",
                     "map", "--data", "fhwa-hv", "--seeds", "0,1", "--max-epochs", "12",
                     "--out", str(out), "--scheduler", scheduler, "--quiet", *TINY_ARGS)

    def both_deepar_cells_started():  # the two long cells start first, one on each worker
        recs = {n.rsplit("-", 1)[0]: r for n, r in _records(out).items()}
        s0, s1 = recs.get("deepar-gibbs-map-s0"), recs.get("deepar-gibbs-map-s1")
        if s0 and s1 and s0.get("status") == "running":
            return s0, s1
        return None

    rec, other = _wait(both_deepar_cells_started, 180, proc, "both DeepAR cells to start")
    assert other["pid"] != rec["pid"]  # the grid uses both workers
    os.kill(rec["pid"], signal.SIGKILL)  # the worker process dies mid-fit; its nanny starts a new one
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr
    assert json.loads(stdout.strip().splitlines()[-1]) == {"out": str(out), "cells": 4, "failed": 0, "skipped": 0}
    recs = _records(out)
    assert len(recs) == 4 and all(r["status"] == "done" for r in recs.values())
    killed = next(r for n, r in recs.items() if n.startswith("deepar-gibbs-map-s0"))
    assert killed["attempts"] == 2 and killed["pid"] != rec["pid"]
    assert "attempt 2" in (out / "cells" / next(n for n in recs if n.startswith("deepar-gibbs-map-s0")) /
                           "cell.log").read_text()
    assert json.loads((out / "grid.json").read_text())["scheduler"] == scheduler


def test_killed_ablate_run_resumes_without_losing_finished_cells(tmp_path):
    out = tmp_path / "grid"
    args = ["ablate", "--models", "idm-se", "mlp-se", "--inference",
            "map", "--data", "fhwa-hv", "--seeds", "0,1", "--max-epochs", "3", "--out", str(out),
            "--workers", "2", "--quiet", *TINY_ARGS]
    proc = _bayes_cf(*args, start_new_session=True)
    _wait(lambda: any(r.get("status") == "done" for r in _records(out).values()), 300, proc, "a finished cell")
    os.killpg(proc.pid, signal.SIGKILL)  # the client, the cluster and its workers, all at once
    proc.communicate()
    before = {n: r for n, r in _records(out).items() if r["status"] == "done"}
    assert before and len(before) < 4
    proc = _bayes_cf(*args)
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr
    after = _records(out)
    assert len(after) == 4 and all(r["status"] == "done" for r in after.values())
    for name, rec in before.items():
        assert after[name] == rec  # not run again
    assert f"{len(before)} finished before" in (out / "grid.log").read_text()
    scores = pd.read_parquet(out / "scores.parquet")
    assert scores.groupby(["model", "seed"]).ngroups == 4
    # the same numbers as a run that was never killed
    ref = tmp_path / "ref"
    proc = _bayes_cf(*[str(ref) if a == str(out) else a for a in args])
    _, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr
    key = ["model", "seed", "mode", "pair", "start", "state", "metric"]
    a = scores.drop(columns="cell").sort_values(key).reset_index(drop=True)
    b = pd.read_parquet(ref / "scores.parquet").drop(columns="cell").sort_values(key).reset_index(drop=True)
    pd.testing.assert_frame_equal(a, b)


# -- what a cell depends on besides its key; damaged grid files; names that become folders -------------------
@pytest.fixture(scope="module")
def finished_grid(table, tmp_path_factory):
    """A finished two-cell grid (IDM + SE, seeds 0 and 1, one epoch each) that tests copy and then damage."""
    out = tmp_path_factory.mktemp("finished-grid") / "grid"
    cells, _ = grid_cells(["idm-se"], ["map"], seeds=[0, 1], max_epochs=1)
    res = run_grid(cells, table, out, TINY, workers=1, quiet=True)
    assert not res.failed
    return out, cells


def _copy_grid(src: Path, dst: Path, this_code: bool = False) -> Path:
    """A copy of a grid folder; with ``this_code`` its cell records say that the code this process hashed
    computed them (the files may change while a session runs; the tests of damage are not about that)."""
    import shutil

    from bayes_cf.experiment.identity import code_identity

    shutil.copytree(src, dst)
    for record in (dst / "cells").glob("*/cell.json") if this_code else ():
        rec = json.loads(record.read_text())
        rec["depends_on"]["code"] = code_identity()
        record.write_text(json.dumps(rec))
    return dst


def test_a_cell_records_the_code_settings_and_threads_it_ran_with(finished_grid):
    from bayes_cf.experiment.identity import settings_values, source_hash

    out, _ = finished_grid
    recs = _records(out)
    assert len(recs) == 2
    for rec in recs.values():
        dep = rec["depends_on"]
        assert dep["code"]["sources"] == source_hash() and dep["code"]["version"]
        assert "git_commit" in dep["code"]
        assert dep["settings"] == settings_values() and "simulation_jitter" in dep["settings"]
        assert isinstance(dep["torch_threads"], int) and dep["torch_threads"] >= 1
    grid = json.loads((out / "grid.json").read_text())
    assert grid["code"]["sources"] == source_hash()
    assert all(c["depends_on"]["code"]["sources"] == source_hash() for c in grid["cells"])
    assert f"sources {source_hash()[:12]}" in (out / "summary.md").read_text()


def test_a_rerun_refuses_cells_of_other_settings_or_code_and_overwrite_recomputes_them(finished_grid, table,
                                                                                       tmp_path):
    from bayes_cf import settings
    from bayes_cf.runfolder import OverwriteError

    src, cells = finished_grid
    out = _copy_grid(src, tmp_path / "grid", this_code=True)
    before = _records(out)
    with settings.cholesky_jitter(1e-9), pytest.raises(OverwriteError, match=r"cholesky_jitter 1e-10 against 1e-09"):
        run_grid(cells, table, out, TINY, workers=1, quiet=True)
    # the record of another version of the code (its source hash differs), and an unfinished cell of it
    name0, name1 = sorted(before)
    for name, status in ((name0, "done"), (name1, "failed")):
        rec = before[name]
        rec["depends_on"]["code"]["sources"] = "0" * 64
        rec["status"] = status
        (out / "cells" / name / "cell.json").write_text(json.dumps(rec))
    with pytest.raises(OverwriteError) as err:
        run_grid(cells, table, out, TINY, workers=1, quiet=True)
    msg = str(err.value)
    assert name0 in msg and "other code" in msg and "000000000000" in msg and "--overwrite" in msg
    assert name1 not in msg and len(msg.splitlines()) == 1
    assert _records(out)[name0] == before[name0]          # refused: nothing touched
    res = run_grid(cells, table, out, TINY, workers=1, quiet=True, overwrite=True)
    assert not res.failed
    after = _records(out)
    from bayes_cf.experiment.identity import source_hash

    assert all(r["depends_on"]["code"]["sources"] != "0" * 64 and r["attempts"] == 1 for r in after.values())
    log = (out / "grid.log").read_text()
    assert f"{cells[0].name}: recomputing" in log and f"{cells[1].name}: starting afresh" in log
    assert "2 to run" in log
    # the same code and settings again: reused (the code as it is on disk now, as the workers hashed it)
    source_hash.cache_clear()
    run_grid(cells, table, out, TINY, workers=1, quiet=True)
    assert _records(out) == after


def test_a_cell_record_without_what_it_depends_on_is_other_code():
    from bayes_cf.experiment.identity import depends_on, differences

    now = depends_on()
    assert differences(now, now) == []
    assert "does not record" in differences(None, now)[0]
    old = json.loads(json.dumps(now))
    old["settings"]["simulation_jitter"] = 1e-3
    assert differences(old, now) == ["settings (simulation_jitter 0.001 against 1e-06 now)"]
    old["torch_threads"] = 99      # recorded, not a reason to recompute
    assert len(differences(old, now)) == 1


@pytest.mark.parametrize("name", ["scores.parquet", "calibration.parquet"])
@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty", "columns"])
def test_damaged_cell_tables_are_bad_input(finished_grid, table, tmp_path, name, damage):
    from bayes_cf.errors import DataError
    from bayes_cf.experiment import collect

    src, cells = finished_grid
    out = _copy_grid(src, tmp_path / "grid", this_code=True)
    target = sorted((out / "cells").glob("*"))[0] / name
    if damage == "garbage":
        target.write_bytes(os.urandom(500))
    elif damage == "truncated":
        target.write_bytes(target.read_bytes()[:300])
    elif damage == "empty":
        target.write_bytes(b"")
    else:
        pd.DataFrame({"x": [1.0]}).to_parquet(target)
    with pytest.raises(DataError, match=name) as err:   # refused before a cluster starts
        run_grid(cells, table, out, TINY, workers=1, quiet=True)
    assert str(target) in str(err.value) and "allow_pickle" not in str(err.value)
    if damage == "columns":
        assert "no column" in str(err.value)
    with pytest.raises(DataError, match=name):
        collect(out)


def test_cell_array_files_and_grid_records_are_checked(tmp_path):
    import numpy as np

    from bayes_cf.errors import DataError
    from bayes_cf.experiment.files import PLATOON_ARRAYS, check_grid, read_arrays

    f = tmp_path / "cells" / "c" / "platoon.npz"
    f.parent.mkdir(parents=True)
    for content in (os.urandom(300), b"", b"PK\x03\x04 truncated zip"):
        f.write_bytes(content)
        with pytest.raises(DataError, match="platoon.npz.*damaged"):
            read_arrays(f, "cell's platoon", PLATOON_ARRAYS)
    np.savez(f, t=np.arange(3.0))
    with pytest.raises(DataError, match="no array 'v'"):
        read_arrays(f, "cell's platoon", PLATOON_ARRAYS)
    np.savez(f, t=np.array([{"a": 1}], dtype=object))
    with pytest.raises(DataError, match="Python objects") as err:
        read_arrays(f, "cell's platoon", PLATOON_ARRAYS)
    assert "allow_pickle" not in str(err.value)
    np.savez(f)
    assert read_arrays(f, "x", PLATOON_ARRAYS, allow_empty=True) == {}
    ok = {"name": "c", "status": "done", "folder": "cells/c", "key": "k", "model": "m", "method": "map", "seed": 0}
    origin = tmp_path / "grid.json"
    for grid, words in [({"cells": []}, "'cells' is an empty list"), ({}, "'cells' is missing"),
                        ({"cells": "x"}, "'cells' must be a list"), ({"cells": [1]}, "'cells[0]' must be"),
                        ({"cells": [{**ok, "folder": "../../elsewhere"}]}, "'cells[0].folder' points outside"),
                        ({"cells": [{**ok, "folder": "cells"}]}, "'cells[0].folder' points outside"),
                        ({"cells": [{**ok, "seed": "0"}]}, "'cells[0].seed' must be a whole number"),
                        ({"cells": [{k: v for k, v in ok.items() if k != "key"}]}, "'cells[0].key' is missing"),
                        ({"cells": [ok, ok]}, "repeats the cell"),
                        ({"cells": [ok], "skipped": [{"model": "m"}]}, "'skipped[0]'"),
                        ({"cells": [ok], "protocol": []}, "'protocol' must be a JSON object")]:
        with pytest.raises(DataError, match=re.escape(words)):
            check_grid(grid, origin, tmp_path)
    assert check_grid({"cells": [ok], "data": None}, origin, tmp_path)["cells"] == [ok]


def test_a_cell_folder_never_leaves_the_grids_cells_folder(tmp_path):
    from bayes_cf.errors import BayesCFError

    ms = load_model_spec("idm-se")
    inf = load_inference_spec("map")
    out = tmp_path / "grid"
    for bad in ("../../../escaped", "a/b", "..", ".hidden", "x" * 101, ""):
        with pytest.raises(SpecError, match="key 'name'"):
            Cell(replace(ms, name=bad), inf, 0, "map").folder(out, "abc", TINY)
    with pytest.raises(SpecError, match="key 'label'"):
        Cell(ms, inf, 0, "../map").folder(out, "abc", TINY)
    cell = Cell(ms, inf, 0, "map")
    path = cell.folder(out, "abc", TINY)
    assert path.parent == out / "cells"
    (out / "cells").mkdir(parents=True)
    (tmp_path / "elsewhere").mkdir()
    path.symlink_to(tmp_path / "elsewhere")           # a link planted where the cell's folder goes
    with pytest.raises(BayesCFError, match="points outside"):
        cell.folder(out, "abc", TINY)


def test_workers_and_torch_threads_are_bounded_by_the_cores(monkeypatch):
    from bayes_cf.arguments import bound_workers, usable_cores
    from bayes_cf.errors import BayesCFError
    from bayes_cf.experiment.grid import THREADS_ENV, _worker_threads

    cores = usable_cores()
    assert bound_workers(cores) == cores
    with pytest.raises(BayesCFError, match=f"at most {cores} worker processes.*--force"):
        bound_workers(cores + 1)
    assert bound_workers(cores + 1, force=True) == cores + 1
    with pytest.raises(BayesCFError, match="between 1 and 1,024"):
        bound_workers(5000, force=True)
    monkeypatch.setenv(THREADS_ENV, "100000")
    assert _worker_threads() == cores
    with pytest.raises(BayesCFError, match="at most"):
        run_grid([], None, "unused", workers=cores + 1)


def test_a_grid_without_cells_is_refused_before_anything_is_written(tmp_path):
    cells, skipped = grid_cells(["mlp-se"], ["nuts"])
    assert not cells and skipped
    with pytest.raises(SpecError, match="no cells to run.*IDM"):
        run_grid(cells, None, tmp_path / "g", skipped=skipped)
    assert not (tmp_path / "g").exists()


def _gibbs_truth(lengthscale_fn, sigma_fn, **kw):
    from bayes_cf.dynamics import simulate_truth
    from bayes_cf.dynamics.synthetic import Residual

    return simulate_truth(n_pairs=8, duration=80.0, seed=0, residual=Residual("gibbs", lengthscale_fn=lengthscale_fn,
                                                                               sigma_fn=sigma_fn), **kw)


SMALL_SPLIT = {"n_test": 2, "min_test_duration": 50.0}


def test_the_oracle_of_a_simulated_gibbs_truth_with_its_own_likelihood():
    from bayes_cf.dynamics.sources import gibbs_lengthscale, gibbs_sigma
    from bayes_cf.experiment.grid import oracle_status
    from bayes_cf.fitting import fit_oracle
    from bayes_cf.specs import InferenceSpec

    inf = InferenceSpec.from_dict({"method": "map", "split": SMALL_SPLIT})
    cells, _ = grid_cells(["idm-se"], [inf], max_epochs=1)
    truth = _gibbs_truth(gibbs_lengthscale, gibbs_sigma, speed_noise=0.02, position_noise=0.01)
    [oracle], note = oracle_status(cells, truth)
    assert note is None
    spec = oracle.model
    assert spec.residual == "gibbs" and spec.mean_options["scales"] == "idm-gibbs"
    assert spec.likelihood == "multistate" and (spec.noise.sigma_v, spec.noise.sigma_p) == (0.02, 0.01)
    res = fit_oracle(oracle.inference, truth, seed=0)       # the truth's functions inside the model
    assert res.model.spec == spec and res.model.mean.truth is not None
    # speed noise without position noise: the oracle scores accelerations only, and says so
    [oracle], note = oracle_status(cells, _gibbs_truth(gibbs_lengthscale, gibbs_sigma, speed_noise=0.02))
    assert oracle.model.likelihood == "accel" and "speed noise only" in note


def test_a_gibbs_truth_without_an_oracle_says_why_in_the_summary(tmp_path):
    import numpy as np

    from bayes_cf.experiment.grid import oracle_status
    from bayes_cf.specs import InferenceSpec

    def my_lengthscale(s, dv, v):
        return 1.0 + 0.0 * np.asarray(s)

    def my_sigma(s, dv, v):
        return 0.2 + 0.0 * np.asarray(s)

    truth = _gibbs_truth(my_lengthscale, my_sigma)
    inf = InferenceSpec.from_dict({"method": "map", "split": SMALL_SPLIT})
    cells, _ = grid_cells(["idm-se"], [inf], max_epochs=1)
    extra, note = oracle_status(cells, truth)
    assert extra == [] and "no oracle row" in note and "my_lengthscale" in note
    out = tmp_path / "grid"
    res = run_grid(cells, truth, out, TINY, workers=1, quiet=True)
    assert [r["name"] for r in res.records] == [cells[0].name]
    assert "No oracle row" in (out / "summary.md").read_text()
    assert json.loads((out / "grid.json").read_text())["oracle"] == {"cells": 0, "note": note}
