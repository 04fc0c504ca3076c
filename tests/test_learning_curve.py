"""A training-data axis for grids (learning curves) and the oracle's row, down to the report."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from bayes_cf.data import load, split_pairs
from bayes_cf.errors import DataError, SpecError
from bayes_cf.experiment import Protocol, grid_cells, run_grid
from bayes_cf.specs import MODELS_DIR, INFERENCE_DIR

ROOT = Path(__file__).resolve().parents[1]
TINY = Protocol(samples=8, platoon_vehicles=3, platoon_duration=100.0, example_rollouts=4)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    return load("synthetic:idm-se?hours=0.3&seed=5", cache_dir=tmp_path_factory.mktemp("cache"))


def test_train_fraction_keeps_nested_shares_of_the_driving_time(synthetic):
    full = split_pairs(synthetic, n_test=4, seed=3)
    dur = synthetic.durations()
    total = dur[full.train.pair_ids].sum()
    prev = set()
    for f in (0.2, 0.5, 1.0):
        sp = split_pairs(synthetic, n_test=4, seed=3, train_fraction=f)
        hours = dur[sp.train.pair_ids].sum()
        assert f * total - 1e-9 <= hours < f * total + dur[full.train.pair_ids].max()
        assert sp.val.pair_ids == full.val.pair_ids and sp.test.pair_ids == full.test.pair_ids
        assert prev <= set(sp.train.pair_ids)        # a larger share adds pairs, it does not swap them
        prev = set(sp.train.pair_ids)
    with pytest.raises(DataError, match="train_fraction"):
        split_pairs(synthetic, train_fraction=0.0)


def test_grid_cells_take_a_training_data_axis():
    cells, _ = grid_cells([MODELS_DIR / "idm-se.toml"], [INFERENCE_DIR / "map.toml"],
                          train_fractions=[1, 0.25])
    assert [c.label for c in cells] == ["map-f0.25", "map-f1"]
    assert [c.inference.split.train_fraction for c in cells] == [0.25, 1.0]
    with pytest.raises(SpecError, match="train-fractions"):
        grid_cells([MODELS_DIR / "idm-se.toml"], [INFERENCE_DIR / "map.toml"], train_fractions=[1.5])


def test_learning_curve_and_oracle_reach_the_report(synthetic, tmp_path):
    from bayes_cf.reporting import build_report

    cells, _ = grid_cells([MODELS_DIR / "idm-se.toml"], [INFERENCE_DIR / "map.toml"], max_epochs=1,
                          train_fractions=[0.3, 1.0])
    cells = [replace(c, inference=replace(c.inference, split=replace(c.inference.split, n_test=4),
                                          map=replace(c.inference.map, min_steps=1, batch_size=8))) for c in cells]
    out = tmp_path / "grid"
    res = run_grid(cells, synthetic, out, TINY, workers=2, quiet=True)
    status = {r["name"]: r["status"] for r in res.records}
    assert status == {"oracle-idm-se-oracle-s0": "done", "idm-se-map-f0.3-s0": "done", "idm-se-map-f1-s0": "done"}
    hours = {r["name"]: r["train_hours"] for r in res.records}
    assert 0 < hours["idm-se-map-f0.3-s0"] < hours["idm-se-map-f1-s0"]
    summary = (out / "summary.md").read_text()
    assert "Oracle (the truth)" in summary and "IDM (MAP-F0.3)" in summary
    rep = build_report(out)
    assert "Against the oracle (synthetic truth)" in rep["sections"] and "Learning curves" in rep["sections"]
    assert any("learning_curve" in f for f in rep["figures"])
    md = Path(rep["markdown"]).read_text()
    assert "CRPS(v) / oracle" in md and "explained true mean" in md
    manifest = json.loads((out / "report.json").read_text())
    assert manifest["sections"] == rep["sections"]
