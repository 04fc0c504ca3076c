"""The main job, small: every piece runs, the report holds the paper's table, the diagnostics and the
provenance, and a rerun (by an installed wheel's command line) resumes."""

import json
import subprocess
import sys

import pandas as pd


def test_quick_demo_writes_the_study(quick_demo):
    out, summary = quick_demo
    report = (out / "report.md").read_text()
    assert "| RMSE(a) |" in report and "DeepAR" in report and "IDM (NUTS)" in report
    assert "idm-se-nuts-s0 (NUTS)" in report and "LOO comparison" in report and "git commit" in report
    scores = pd.read_parquet(out / "scores.parquet")
    # 12 MAP fits, 4 closed-loop, 2 NUTS, 3 SVI on one split; three models cross-validated in three folds
    assert scores.groupby(["model", "inference"]).ngroups == 24
    assert set(scores["inference"]) == {"map", "map-closed-loop", "nuts", "svi-normal", "svi-lowrank",
                                        "svi-multivariate_normal", "map-cv"}
    cv = scores[scores["inference"] == "map-cv"]
    assert set(cv["model"]) == {"idm-se (map-cv)", "idm-white (map-cv)", "idm-matern52-t (map-cv)"}
    assert set(cv["fold"]) == {0, 1, 2}
    for _, g in cv.groupby("model"):  # every pair longer than 50 s tested once, in one fold
        assert g["pair"].nunique() == 15 and g.groupby("pair")["fold"].nunique().max() == 1
    summary_json = json.loads((out / "summary.json").read_text())
    crps_v = {r["model"]: r for r in summary_json["intervals"] if r["metric"] == "CRPS" and r["state"] == "v"}
    assert crps_v["idm-se (map-cv)"]["n_pairs"] == 15 and crps_v["idm-se"]["n_pairs"] == 10
    assert (out / "comparisons.csv").is_file() and "How sure" in report
    assert set(scores["metric"]) == {"RMSE", "CRPS", "ES", "COV50", "COV90"} and set(scores["state"]) == {"a", "v", "s"}
    assert set(scores["mode"]) == {"conditioned", "unconditioned", "off"} and set(scores["conditioning"]) == {"exact"}
    cal = pd.read_parquet(out / "calibration.parquet")
    assert cal.groupby(["model", "inference"]).ngroups == 24 and set(cal["state"]) == {"a", "v", "s"}
    assert "Calibration of the rollouts" in report and "Decomposition" in report and "conditioning: **exact**" in report
    manifest = json.loads((out / "report.json").read_text())
    assert {"calibration_coverage", "calibration_pit", "mean_response"} <= set(manifest["figures"])
    assert "What the mean models learned" in report and "Closed loop: every model's platoon" in report
    assert "Which likelihood for the IDM" in report and "SVI against NUTS" in report
    grid = json.loads((out / "grid.json").read_text())
    for rec in grid["cells"]:  # a cross-validated model's platoon once, from its first fold
        assert {"train", "test"} <= set(rec["mean_diagnostics"])
        assert ("min_gap" in rec.get("platoon", {})) == (not rec.get("fold")), rec["name"]
    assert summary["provenance"]["versions"]["torch"]
    demo = json.loads((out / "demo.json").read_text())
    assert demo["data"]["hash"] == summary["data"]["hash"]
    assert all(c["status"] == "done" for c in demo["cells"].values()) and len(demo["cells"]) == 30
    assert set(demo["nuts"]) == {"idm-se-nuts-s0", "idm-gibbs-nuts-s0"}
    assert demo["platoon"]["vehicles"] == 10


def test_an_installed_wheel_runs_the_demo_command_from_any_folder(quick_demo, tmp_path):
    """The specs and the bundled data are package data: a wheel, unpacked away from the checkout, finds them by
    name. Its command line, given a copy of the finished quick demo, resumes it: the same specs, so no cell runs
    again and the scores stay, and it writes the report and prints the summary."""
    import os
    import shutil
    import zipfile
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    src, wheels = tmp_path / "src", tmp_path / "wheels"  # built from a copy: no build folder in the checkout
    shutil.copytree(root / "bayes_cf", src / "bayes_cf", ignore=shutil.ignore_patterns("__pycache__"))
    for f in ("pyproject.toml", "README.md"):
        shutil.copy(root / f, src / f)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(wheels), str(src)], check=True, capture_output=True, timeout=300)
    site = tmp_path / "site"
    with zipfile.ZipFile(next(wheels.glob("bayes_cf-*.whl"))) as z:
        z.extractall(site)
    assert (site / "bayes_cf" / "specs" / "models" / "idm-se.toml").is_file()
    away = tmp_path / "elsewhere"
    away.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(PYTHONPATH=str(site), BAYES_CF_CACHE=str(tmp_path / "cache"))
    where = subprocess.run([sys.executable, "-c", "import bayes_cf; print(bayes_cf.__file__)"], cwd=away, env=env,
                           capture_output=True, text=True, check=True)
    assert where.stdout.strip().startswith(str(site))        # the unpacked wheel, not the checkout
    listed = subprocess.run([sys.executable, "-m", "bayes_cf", "spec", "list"], cwd=away, env=env,
                            capture_output=True, text=True, timeout=120)
    assert listed.returncode == 0 and "idm-white" in listed.stdout and "map-closed-loop" in listed.stdout
    shown = subprocess.run([sys.executable, "-m", "bayes_cf", "spec", "show", "idm-white"], cwd=away, env=env,
                           capture_output=True, text=True, timeout=120)   # a variant: its base is found in the wheel
    assert shown.returncode == 0 and 'residual = "white"' in shown.stdout and "v0 = 30.0" in shown.stdout
    out, _ = quick_demo
    shutil.copytree(out, away / "demo")  # the finished cells: the command resumes, reports and prints
    scores = pd.read_parquet(out / "scores.parquet")
    attempts = {p.parent.name: json.loads(p.read_text())["attempts"] for p in (out / "cells").glob("*/cell.json")}
    for f in ("report.html", "grid.log"):    # what the command must write again
        (away / "demo" / f).unlink()
    proc = subprocess.run([sys.executable, "-m", "bayes_cf", "demo", "--quick", "--quiet", "--out", "demo"], cwd=away,
                          env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "30 finished before, 0 to run" in (away / "demo" / "grid.log").read_text()
    assert pd.read_parquet(away / "demo" / "scores.parquet").equals(scores)
    # no cell ran again (its record is the first attempt's)
    assert attempts == {p.parent.name: json.loads(p.read_text())["attempts"]
                        for p in (away / "demo" / "cells").glob("*/cell.json")}
    assert "RMSE(a)" in proc.stdout and (away / "demo" / "report.html").is_file()
    assert json.loads(proc.stdout.strip().splitlines()[-1])["failed_cells"] == 0
