"""The main job, small: every piece runs, the report holds the paper's table, the diagnostics and the
provenance, and a rerun resumes."""

import json
import subprocess
import sys

import pandas as pd

from bayes_cf.demo import run_demo


def test_quick_demo_writes_the_study(quick_demo):
    out, summary = quick_demo
    report = (out / "report.md").read_text()
    assert "| RMSE(a) |" in report and "DeepAR" in report and "IDM (NUTS)" in report
    assert "idm-se-nuts-s0 (NUTS)" in report and "LOO comparison" in report and "git commit" in report
    scores = pd.read_parquet(out / "scores.parquet")
    assert scores.groupby(["model", "inference"]).ngroups == 21  # 12 MAP fits, 4 closed-loop, 2 NUTS, 3 SVI
    assert set(scores["inference"]) == {"map", "map-closed-loop", "nuts", "svi-normal", "svi-lowrank",
                                        "svi-multivariate_normal"}
    assert set(scores["metric"]) == {"RMSE", "CRPS", "ES", "COV50", "COV90"} and set(scores["state"]) == {"a", "v", "s"}
    assert set(scores["mode"]) == {"conditioned", "unconditioned", "off"} and set(scores["conditioning"]) == {"exact"}
    cal = pd.read_parquet(out / "calibration.parquet")
    assert cal.groupby(["model", "inference"]).ngroups == 21 and set(cal["state"]) == {"a", "v", "s"}
    assert "Calibration of the rollouts" in report and "Decomposition" in report and "conditioning: **exact**" in report
    manifest = json.loads((out / "report.json").read_text())
    assert {"calibration_coverage", "calibration_pit", "mean_response"} <= set(manifest["figures"])
    assert "What the mean models learned" in report and "Closed loop: every model's platoon" in report
    assert "Which likelihood for the IDM" in report and "SVI against NUTS" in report
    grid = json.loads((out / "grid.json").read_text())
    for rec in grid["cells"]:
        assert {"train", "test"} <= set(rec["mean_diagnostics"]) and "min_gap" in rec["platoon"]
    assert summary["provenance"]["versions"]["torch"]
    demo = json.loads((out / "demo.json").read_text())
    assert demo["data"]["hash"] == summary["data"]["hash"]
    assert all(c["status"] == "done" for c in demo["cells"].values()) and len(demo["cells"]) == 21
    assert set(demo["nuts"]) == {"idm-se-nuts-s0", "idm-gibbs-nuts-s0"}
    assert demo["platoon"]["vehicles"] == 10


def test_quick_demo_rerun_resumes(quick_demo):
    out, summary = quick_demo
    scores = pd.read_parquet(out / "scores.parquet")
    attempts = {p.parent.name: json.loads(p.read_text())["attempts"] for p in (out / "cells").glob("*/cell.json")}
    run_demo(out=out, quick=True, seed=0, quiet=True)
    assert pd.read_parquet(out / "scores.parquet").equals(scores)
    assert "21 finished before, 0 to run" in (out / "grid.log").read_text()
    # no cell ran again (its record is the first attempt's)
    assert attempts == {p.parent.name: json.loads(p.read_text())["attempts"]
                        for p in (out / "cells").glob("*/cell.json")}


def test_demo_command_line(quick_demo, tmp_path):
    import shutil

    out, _ = quick_demo
    shutil.copytree(out, tmp_path / "d")  # the finished cells: the command resumes, reports and prints
    proc = subprocess.run([sys.executable, "-m", "bayes_cf", "demo", "--quick", "--quiet", "--out",
                           str(tmp_path / "d")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "RMSE(a)" in proc.stdout and (tmp_path / "d" / "report.html").exists()
    assert json.loads(proc.stdout.strip().splitlines()[-1])["failed_cells"] == 0
