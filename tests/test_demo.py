"""The main job, small: every piece runs and the report holds the paper's table and the provenance."""

import json
import subprocess
import sys

import pandas as pd

from bayes_cf.experiment import run_demo


def test_quick_demo_writes_the_study_and_resumes(tmp_path):
    out = tmp_path / "demo"
    summary = run_demo(out=out, quick=True, seed=0, quiet=True)
    report = (out / "report.md").read_text()
    assert "| RMSE(a) |" in report and "DeepAR" in report and "NUTS diagnostics" in report
    assert "git_commit" in report
    scores = pd.read_parquet(out / "scores.parquet")
    assert scores["model"].nunique() == 14  # twelve MAP fits and two NUTS fits
    assert set(scores["metric"]) == {"RMSE", "CRPS", "ES"} and set(scores["state"]) == {"a", "v", "s"}
    assert summary["provenance"]["versions"]["torch"]
    assert json.loads((out / "demo.json").read_text())["data"]["hash"] == summary["data"]["hash"]
    # a rerun reads the finished fits and evaluations back and gives the same scores
    again = run_demo(out=out, quick=True, seed=0, quiet=True)
    assert pd.read_parquet(out / "scores.parquet").equals(scores)
    assert again["wall_seconds"]["total"] < summary["wall_seconds"]["total"]


def test_demo_command_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "bayes_cf", "demo", "--quick", "--quiet", "--out",
                           str(tmp_path / "d")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "RMSE(a)" in proc.stdout and (tmp_path / "d" / "report.md").exists()
