"""Ablation grids on real Dask schedulers: cells keyed by hash, skipped when finished, retried when their
worker dies, recorded when they fail, and nothing finished lost when the whole run is killed."""

import json
import os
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
    assert len(maps) == 32 and len(nuts) == 8  # 16 specs x 2 seeds; 4 IDM specs x 2 seeds
    assert {c.model.mean for c in nuts} == {"idm"}   # the hybrid mean has the IDM's parameters, but MAP only
    assert len(skipped) == 12 and all("IDM" in s["reason"] for s in skipped)   # the 12 non-IDM specs, for NUTS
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
    assert "±" in (out / "summary.md").read_text() and "**" in (out / "summary.md").read_text()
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
