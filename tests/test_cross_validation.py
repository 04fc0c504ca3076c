"""Cross-validation by pair and by driver: every eligible pair is tested once, no driver leaks, bad folds are
refused in one line, and a cross-validated grid pools its folds' scores with intervals and comparisons."""

import json
from pathlib import Path

import pandas as pd
import pytest

import cli_runner

from bayes_cf.cli import main
from bayes_cf.data import load
from bayes_cf.data.split import fold_assignment, split_pairs
from bayes_cf.errors import DataError, SpecError
from bayes_cf.experiment import Protocol, grid_cells, run_grid
from bayes_cf.specs import InferenceSpec

ROOT = Path(__file__).resolve().parents[1]
TINY = Protocol(samples=8, platoon_vehicles=3, platoon_duration=100.0, example_rollouts=4)


@pytest.fixture(scope="module")
def table():
    return load("fhwa-hv")


@pytest.mark.parametrize("group", ["pair", "follower"])
def test_every_eligible_pair_is_tested_exactly_once_and_never_trained_on(table, group):
    folds = 4
    dur = table.durations()
    eligible = set(dur[dur > 50.0].index)
    tested = []
    followers = table.meta["follower_id"].astype(str)
    for k in range(folds):
        sp = split_pairs(table, min_test_duration=50.0, seed=3, folds=folds, fold=k, group=group)
        test, fit = set(sp.test.pair_ids), set(sp.train.pair_ids) | set(sp.val.pair_ids)
        assert test <= eligible and not test & fit
        assert len(test) + len(fit) <= len(table)
        if group == "follower":  # no driver of a test pair is trained or validated on
            assert not set(followers[list(test)]) & set(followers[list(fit)])
        else:  # every pair that is not tested in this fold fits
            assert test | fit == set(table.pair_ids)
        tested += list(test)
    assert sorted(tested) == sorted(eligible)
    fa = fold_assignment(table, folds, 50.0, seed=3, group=group)
    per_fold = fa[fa["eligible"]].drop_duplicates("group")["fold"].value_counts()
    assert per_fold.max() - per_fold.min() <= 1  # groups dealt in turn
    assert fa.equals(fold_assignment(table, folds, 50.0, seed=3, group=group))  # seeded
    assert not fa.equals(fold_assignment(table, folds, 50.0, seed=4, group=group))


def test_folds_that_cannot_be_formed_are_one_line_errors(table):
    with pytest.raises(DataError, match="16 folds need at least 16 pairs with a pair longer than 50 s, and this "
                                        "table has 15"):
        fold_assignment(table, 16, 50.0)
    with pytest.raises(DataError, match="at least 2 folds"):
        fold_assignment(table, 1, 50.0)
    with pytest.raises(DataError, match="fold must be in 0 .. 2"):
        split_pairs(table, folds=3, fold=3)
    blank = table.subset(table.pair_ids)
    blank.meta = blank.meta.assign(follower_id=None)
    with pytest.raises(DataError, match="column 'follower_id'.*needs each pair's follower_id"):
        fold_assignment(blank, 3, 50.0, group="follower")
    for split, key in (({"folds": 1}, "split.folds"), ({"folds": -2}, "split.folds"),
                       ({"folds": 3, "fold": 5}, "split.fold"), ({"group": "driver"}, "split.group")):
        with pytest.raises(SpecError, match=key.replace(".", r"\.")):
            InferenceSpec.from_dict({"method": "map", "split": split})
    with pytest.raises(SpecError, match="--folds"):
        grid_cells(["idm-se"], ["map"], folds=1)
    with pytest.raises(SpecError, match="--group"):
        grid_cells(["idm-se"], ["map"], folds=3, group="driver")


def test_a_grid_runs_one_cell_per_fold_under_the_specs_label():
    cells, _ = grid_cells(["idm-se", "mlp-white"], ["map"], seeds=[0, 1], folds=3, group="follower")
    assert len(cells) == 2 * 2 * 3
    assert {c.label for c in cells} == {"map"}
    assert sorted(c.name for c in cells if c.model.name == "idm-se" and c.seed == 0) == [
        "idm-se-map-s0-k0", "idm-se-map-s0-k1", "idm-se-map-s0-k2"]
    assert all(c.inference.split.group == "follower" and c.inference.split.folds == 3 for c in cells)
    assert len({c.key("h", TINY) for c in cells}) == len(cells)
    single, _ = grid_cells(["idm-se"], ["map"])
    assert [c.name for c in single] == ["idm-se-map-s0"] and single[0].fold is None


def test_the_cli_refuses_bad_folds_in_one_line(tmp_path):
    for args, words in ((["--folds", "1"], "folds must be 0"), (["--folds", "40"], "40 folds need at least 40"),
                        (["--folds", "3", "--group", "driver"], "invalid choice")):
        res = cli_runner.run("ablate", "--data", "fhwa-hv", "--models", "idm-se", "--inference", "map",
                             "--out", tmp_path / "g", *args, cwd=ROOT)
        assert res.returncode == 2, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1 and words in res.stderr and "Traceback" not in res.stderr
        assert not (tmp_path / "g" / "cells").exists()


@pytest.mark.slow
def test_a_cross_validated_grid_scores_every_eligible_pair_once_with_intervals(table, tmp_path, capsys):
    out = tmp_path / "cv"
    cells, _ = grid_cells(["idm-white", "idm-se"], ["map"], max_epochs=1, folds=3)
    res = run_grid(cells, table, out, TINY, workers=2, quiet=True)
    assert not res.failed and len(res.records) == 6
    dur = table.durations()
    eligible = sorted(dur[dur > 50.0].index)
    s = res.scores
    assert set(s["fold"]) == {0, 1, 2}
    for _, g in s.groupby("model"):
        assert sorted(g["pair"].unique()) == eligible
        assert g.groupby("pair")["fold"].nunique().max() == 1  # each pair tested in one fold
    summary = json.loads((out / "summary.json").read_text())
    rows = [r for r in summary["intervals"] if r["metric"] == "CRPS" and r["state"] == "v"]
    assert {r["model"] for r in rows} == {"idm-white", "idm-se"}
    for r in rows:
        assert r["n_pairs"] == 15 and r["ci_low"] < r["mean"] < r["ci_high"] and r["se"] > 0
        mine = s[(s["model"] == r["model"]) & (s["metric"] == "CRPS") & (s["state"] == "v")]
        assert r["mean"] == pytest.approx(mine["value"].mean())
    comp = pd.read_csv(out / "comparisons.csv")
    assert len(comp) == 9 and (comp["n_pairs"] == 15).all()
    md = (out / "summary.md").read_text()
    assert "95 % interval from a bootstrap over test pairs (15 pairs" in md
    # the log score of every eligible pair, pooled over the folds too
    logs = pd.read_parquet(out / "log_scores.parquet")
    assert set(logs["likelihood"]) == {"multistate"} and logs.groupby("model")["pair"].nunique().eq(15).all()
    nll = {r["model"]: r for r in summary["log_score"]}
    assert set(nll) == {"idm-white", "idm-se"} and all(r["n_pairs"] == 15 for r in nll.values())
    assert "NLL(multistate)" in md
    # only the first fold draws the figures and the platoon
    platoons = sorted(p.parent.name.rsplit("-", 1)[0] for p in (out / "cells").glob("*/platoon.npz"))
    assert platoons == ["idm-se-map-s0-k0", "idm-white-map-s0-k0"]
    assert main(["compare", str(out), "--state", "v"]) == 0
    printed = capsys.readouterr().out
    assert "idm-se" in printed and "idm-white" in printed and ("not distinguishable" in printed or "better" in printed)
    assert main(["compare", str(out), "--reference", "mlp-gibbs"]) == 2
    assert "reference model 'mlp-gibbs' is not in the scores" in capsys.readouterr().err
