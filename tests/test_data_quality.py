"""`bayes-cf data check`: each check flags the defect planted for it, and a clean synthetic record none."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import cli_runner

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
    res = cli_runner.run("data", "check", "fhwa-hv", "--per-pair", out, cwd=ROOT, timeout=300)
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["pairs"] == 139 and set(summary["checks"]) == set(CHECKS)
    assert summary["checks"]["speed_step"]["pairs_flagged"] >= 1   # the record's glitches (largest 0.21 m/s)
    per = pd.read_csv(out)
    assert len(per) == 139 and np.isclose(per["speed_step_max"].max(), 0.212, atol=0.005)
    again = cli_runner.run("data", "check", "fhwa-hv", "--per-pair", out, cwd=ROOT, timeout=300)
    assert again.returncode == 2 and "already exists" in again.stderr and len(again.stderr.strip().splitlines()) == 1
    assert pd.read_csv(out).equals(per)  # the file is left as it was
    bad = cli_runner.run("data", "check", "fhwa-hv", "--jerk-max", "0", cwd=ROOT, timeout=300)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "--jerk-max" in bad.stderr


# -- the smoother of --clean ----------------------------------------------------------------------------------
def test_the_smoother_is_the_posterior_mean_of_the_dense_gaussian():
    """The Kalman filter and Rauch-Tung-Striebel pass against the joint Gaussian of the 25 states and their
    records, conditioned directly (no recursion): the first state N(y_0, R), the records y_1 .. y_24 observed."""
    from bayes_cf.data.smooth import rts_smooth, transition

    rng = np.random.default_rng(0)
    n, dt = 25, 0.2
    st = {"sigma_p": 0.05, "sigma_v": 0.08, "sigma_a": 0.3, "q": 2.0}
    y = np.cumsum(rng.normal(size=(n, 3)), 0) * [1.0, 0.3, 0.1] + [0.0, 10.0, 0.0]
    F, Q = transition(dt, st["q"])
    R = np.diag([st["sigma_p"] ** 2, st["sigma_v"] ** 2, st["sigma_a"] ** 2])
    # states x_t = F^t x_0 + sum_k F^(t-k) w_k, x_0 ~ N(y_0, R); records y_t = x_t + e_t
    Fp = [np.linalg.matrix_power(F, t) for t in range(n)]
    cov = np.zeros((3 * n, 3 * n))
    for s in range(n):
        for t in range(n):
            c = Fp[s] @ R @ Fp[t].T
            for k in range(1, min(s, t) + 1):
                c += Fp[s - k] @ Q @ Fp[t - k].T
            cov[3 * s:3 * s + 3, 3 * t:3 * t + 3] = c
    mean = np.concatenate([Fp[t] @ y[0] for t in range(n)])
    obs = slice(3, 3 * n)                                     # y_0 is the prior's mean, not observed again
    S = cov[obs, obs] + np.kron(np.eye(n - 1), R)
    post = mean + cov[:, obs] @ np.linalg.solve(S, y.reshape(-1)[obs] - mean[obs])
    np.testing.assert_allclose(rts_smooth(y, dt, **st), post.reshape(n, 3), rtol=1e-8, atol=1e-9)


def test_the_smoother_brings_a_noisy_record_closer_to_the_truth():
    from bayes_cf.data.smooth import smooth_table

    t = simulate_truth(n_pairs=6, duration=100, residual=Residual("se", 1.0, 0.3), nugget=0.1, seed=0,
                       speed_noise=0.02, position_noise=0.02)
    c, changes = smooth_table(t)
    true_a = (t.frame["a_mean"] + t.frame["residual"]).to_numpy()
    before = np.sqrt(np.mean((t.frame["a"] - true_a) ** 2))
    after = np.sqrt(np.mean((c.frame["a"] - true_a) ** 2))
    assert after < 0.85 * before                                # measured: 0.117 -> 0.090 m/s^2
    f = c.frame                                                 # gap and closing speed moved with the vehicles
    np.testing.assert_allclose(f["dv"], f["v"] - f["v_leader"], atol=1e-9)
    np.testing.assert_allclose(f["s"] - t.frame["s"], (f["p_leader"] - t.frame["p_leader"]) - (f["p"] - t.frame["p"]),
                               atol=1e-9)
    assert set(changes["changes"]) >= {"p", "v", "a", "s", "dv"} and changes["settings"]["q"] == 1.0
    with pytest.raises(ValueError, match="unknown smoother settings"):
        smooth_table(t, sigma=1.0)


def test_clean_writes_a_new_parquet_source_and_says_what_changed(clean, tmp_path):
    out = tmp_path / "clean.parquet"
    src = tmp_path / "rec.csv"
    clean.frame.to_csv(src, index=False)

    def run(*args):
        return cli_runner.run("data", "check", src, *args, cwd=ROOT, timeout=300)

    proc = run("--clean", out)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)["clean"]
    assert report["file"] == str(out) and set(report["checks_after"]) == set(CHECKS)
    from bayes_cf.data import load

    back = load(str(out))
    assert len(back) == len(clean) and np.abs(back.frame["a"].to_numpy() - clean.frame["a"].to_numpy()).max() > 0
    for args, words in ((["--clean", out], "already exists"), (["--clean", tmp_path / "x.csv"], "parquet")):
        again = run(*args)
        err = again.stderr.strip()
        assert again.returncode == 2 and len(err.splitlines()) == 1 and words in err, err
