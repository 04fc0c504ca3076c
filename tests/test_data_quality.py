"""`bayes-cf data check`: each check flags the defect planted for it, and a clean synthetic record none."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bayes_cf.data.quality import CHECKS, check_records
from bayes_cf.data.table import PairTable
from bayes_cf.dynamics import simulate_truth
from bayes_cf.dynamics.synthetic import Residual

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def clean():
    return simulate_truth(n_pairs=6, duration=60.0, residual=Residual("se", 1.0, 0.3), nugget=0.05, seed=4)


def _planted(table: PairTable) -> PairTable:
    """One defect per pair: a speed glitch, a position jump, a jerk spike, a frozen speed, a wild a."""
    f = table.frame.copy()
    ids = table.pair_ids
    rows = {pid: f.index[f["pair_id"] == pid] for pid in ids}
    f.loc[rows[ids[0]][100], "v"] += 0.3                     # a speed glitch: two steps miss by 0.3 m/s
    f.loc[rows[ids[1]][100]:, "p"] += 0.5                    # a position jump: one step misses by 0.5 m
    f.loc[rows[ids[2]][100], "a"] += 6.0                     # a jerk spike (and the Euler step misses)
    frozen = rows[ids[3]][100:110]
    f.loc[frozen, "v"] = f.loc[frozen[0], "v"]               # a frozen speed over ten steps
    f.loc[rows[ids[4]][50], "a"] = 12.0                      # an implausible acceleration
    return PairTable(f, table.meta, table.dt, name="planted")


def test_a_clean_record_is_not_flagged(clean):
    per, summary = check_records(clean)
    assert len(per) == 6 and all(summary["checks"][c]["steps"] == 0 for c in CHECKS)


def test_each_check_flags_its_planted_defect(clean):
    per, summary = check_records(_planted(clean))
    per = per.set_index("pair_id")
    ids = clean.pair_ids
    assert per.loc[ids[0], "speed_step_steps"] == 2 and per.loc[ids[0], "speed_step_max"] == pytest.approx(0.3, abs=0.02)
    assert per.loc[ids[1], "position_step_steps"] == 1
    assert per.loc[ids[2], "jerk_steps"] == 2
    assert per.loc[ids[3], "frozen_steps"] == 10
    assert per.loc[ids[4], "acceleration_steps"] == 1
    assert summary["checks"]["frozen"]["worst_pairs"] == [str(ids[3])]
    assert summary["checks"]["range"]["steps"] == 0
    assert summary["checks"]["speed_step"]["share_of_steps"] == pytest.approx(
        per["speed_step_steps"].sum() / (per["steps"] - 1).sum())
    with pytest.raises(ValueError, match="unknown thresholds: speed"):
        check_records(clean, speed=1.0)


def test_the_command_prints_the_summary_and_writes_the_table(tmp_path):
    out = tmp_path / "per-pair.csv"
    res = subprocess.run([sys.executable, "-m", "bayes_cf", "data", "check", "fhwa-hv", "--per-pair", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["pairs"] == 139 and set(summary["checks"]) == set(CHECKS)
    assert summary["checks"]["speed_step"]["pairs_flagged"] >= 1   # the record's glitches (largest 0.21 m/s)
    per = pd.read_csv(out)
    assert len(per) == 139 and np.isclose(per["speed_step_max"].max(), 0.212, atol=0.005)
    again = subprocess.run([sys.executable, "-m", "bayes_cf", "data", "check", "fhwa-hv", "--per-pair", str(out)],
                           cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert again.returncode == 2 and "already exists" in again.stderr and len(again.stderr.strip().splitlines()) == 1
    assert pd.read_csv(out).equals(per)  # the file is left as it was
    bad = subprocess.run([sys.executable, "-m", "bayes_cf", "data", "check", "fhwa-hv", "--jerk-max", "0"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "--jerk-max" in bad.stderr
