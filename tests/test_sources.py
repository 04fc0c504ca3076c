"""Named synthetic sources and the oracle: the truth they carry is the truth their oracle rolls out."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from bayes_cf.data import load
from bayes_cf.dynamics.sources import parse_source
from bayes_cf.errors import DataError
from bayes_cf.fitting import fit_oracle, load_fitted, oracle_spec
from bayes_cf.model.batch import to_batch
from bayes_cf.data.segments import segment
from bayes_cf.specs import InferenceSpec, MODELS_DIR, SplitSpec, load_model_spec

MODELS = MODELS_DIR

SMALL = "synthetic:idm-gibbs?hours=0.3&seed=2"


@pytest.fixture(scope="module")
def gibbs_table(tmp_path_factory):
    return load(SMALL, cache_dir=tmp_path_factory.mktemp("cache"))


def test_parse_source_fills_defaults_and_refuses_unknowns():
    quiet = {"sigma_v": 0.0, "sigma_p": 0.0, "glitch_rate": 0.0, "glitch_size": 0.2}
    assert parse_source("synthetic:idm-se") == ("idm-se", {"hours": 10.0, "seed": 0, **quiet})
    assert parse_source("synthetic:idm-gibbs?hours=2&seed=3") == ("idm-gibbs", {"hours": 2.0, "seed": 3, **quiet})
    assert parse_source("synthetic:idm-se?sigma_v=0.01&sigma_p=0.02")[1] == {**quiet, "hours": 10.0, "seed": 0,
                                                                              "sigma_v": 0.01, "sigma_p": 0.02}
    for bad, word in (("synthetic:idm-xx", "unknown synthetic source"), ("synthetic:idm-se?speed=3", "speed"),
                      ("synthetic:idm-se?hours=0", "hours"), ("synthetic:idm-se?hours=abc", "number"),
                      ("synthetic:idm-se?hours=1e9", "hours"), ("synthetic:idm-se?seed=-1", "seed"),
                      ("synthetic:idm-se?sigma_v=-0.1", "sigma_v"), ("synthetic:idm-se?sigma_p=nan", "sigma_p"),
                      ("synthetic:idm-se?glitch_rate=1", "glitch_rate"), ("synthetic:idm-se?glitch_size=-1", "glitch_size")):
        with pytest.raises(DataError, match=word):
            parse_source(bad)


def test_a_source_is_simulated_once_then_read_from_its_cache(tmp_path):
    first = load("synthetic:idm-se?hours=0.2", cache_dir=tmp_path)
    again = load("synthetic:idm-se?hours=0.2", cache_dir=tmp_path)
    assert first.info["synthetic_cache"] == "miss" and again.info["synthetic_cache"] == "hit"
    assert first.content_hash() == again.content_hash()
    assert again.info["truth"]["residual"] == {"kind": "se", "lengthscale": 1.0, "sigma": 0.3}
    assert abs(first.durations().sum() / 3600 - 0.2) < 0.05
    other = load("synthetic:idm-se?hours=0.2&seed=1", cache_dir=tmp_path)
    assert other.content_hash() != first.content_hash()


def test_observation_noise_is_the_multi_state_likelihoods_own(tmp_path):
    """With ``sigma_v``, ``sigma_p`` each step's speed and position are the kinematic update of the previous
    recorded ones under the true acceleration (without the nugget), plus that noise: the multi-state model.
    Without them the table is the one made before the options existed (same label, same content)."""
    plain = load("synthetic:idm-se?hours=0.2", cache_dir=tmp_path)
    assert plain.name == "synthetic:idm-se?hours=0.2&seed=0" and "observation_noise" not in plain.info["truth"]
    noisy = load("synthetic:idm-se?hours=0.2&sigma_v=0.02&sigma_p=0.03", cache_dir=tmp_path)
    assert noisy.name == "synthetic:idm-se?hours=0.2&seed=0&sigma_v=0.02&sigma_p=0.03"
    assert noisy.info["truth"]["observation_noise"] == {"sigma_v": 0.02, "sigma_p": 0.03}
    dt = noisy.dt
    for table, sv, sp in ((plain, 0.0, 0.0), (noisy, 0.02, 0.03)):
        ev, ep = [], []
        for _, g in table.groups():
            a = (g["a_mean"] + g["residual"]).to_numpy()
            v, p = g["v"].to_numpy(), g["p"].to_numpy()
            moving = v[1:] > 0                      # a stop clips the speed (counted by the truth)
            ev.append((v[1:] - v[:-1] - a[:-1] * dt)[moving])
            ep.append((p[1:] - p[:-1] - v[:-1] * dt - 0.5 * a[:-1] * dt * dt)[moving])
        ev, ep = np.concatenate(ev), np.concatenate(ep)
        assert abs(ev.std() - sv) < 0.05 * sv + 1e-9 and abs(ep.std() - sp) < 0.05 * sp + 1e-9
        assert abs(np.corrcoef(ev[:-1], ev[1:])[0, 1]) < 0.05 if sv else True   # independent, step to step
    assert not np.allclose(noisy.frame["a"], plain.frame["a"])   # the follower reacts to its noisy state


def test_ten_hours_mix_recorded_and_stop_and_go_leaders(tmp_path):
    table = load("synthetic:idm-se?hours=1.2", cache_dir=tmp_path)
    kinds = table.meta["leader_class"].value_counts()
    assert set(kinds.index) == {"recorded", "generated"}
    gen = table.frame[table.frame["pair_id"].str.startswith("gen-")]
    low = gen.groupby("pair_id")["v_leader"].min()
    assert (low < 3.0).mean() > 0.5   # most generated leaders stop and go


def test_cli_names_a_bad_synthetic_source_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "bayes_cf.cli", "data", "info", "synthetic:nope"],
                          capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "synthetic:nope" in lines[0] and "unknown synthetic source" in lines[0]


def test_gibbs_oracle_is_the_truth_itself(gibbs_table):
    """The oracle's mean is the true IDM at the recorded context and its l, sigma the true functions: on the
    table's own spans they equal the columns the generator wrote."""
    res = fit_oracle(InferenceSpec(method="oracle", split=SplitSpec(n_test=3, min_test_duration=50.0)), gibbs_table)
    model = res.model
    assert model.spec.mean == "idm" and model.spec.residual == "gibbs"
    segs = segment(gibbs_table, length=64, warmup=10, min_span=10)
    frame = gibbs_table.frame
    for sb in segs.batches[:2]:
        with torch.no_grad():
            out = model.mean_outputs(to_batch(sb, gibbs_table.dt))
        rows = [frame.index[(frame["pair_id"] == p)][st:st + sb.length] for p, st in zip(sb.pair_id, sb.start)]
        for i, idx in enumerate(rows):
            np.testing.assert_allclose(out.a[i].numpy(), frame.loc[idx, "a_mean"], atol=1e-4)
            np.testing.assert_allclose(out.l[i].numpy(), frame.loc[idx, "true_l"], rtol=1e-4)
            np.testing.assert_allclose(out.sigma[i].numpy(), frame.loc[idx, "true_sigma"], rtol=1e-4)
    truth = res.mean_diagnostics["train"]["truth"]
    assert truth["rmse_to_true_mean"] < 1e-4 and truth["explained_true_mean"] > 0.9999
    assert truth["gap_response_rmse"] < 1e-4 and truth["closing_speed_response_rmse"] < 1e-4
    # its partial derivatives at the recorded contexts are the true IDM's (the IDM brakes harder when closer)
    assert truth["gap_partial_median_abs"] < 1e-3 and truth["closing_speed_partial_median_abs"] < 1e-3
    assert truth["gap_partial_true"] > 0 > truth["closing_speed_partial_true"]


def test_oracle_run_folder_loads_and_shares_the_fit_split(gibbs_table, tmp_path):
    from bayes_cf.fitting.map import fit_map

    inf = InferenceSpec(method="oracle", split=SplitSpec(n_test=3, min_test_duration=50.0))
    res = fit_oracle(inf, gibbs_table, out_dir=tmp_path / "oracle", seed=1)
    model = load_fitted(tmp_path / "oracle")
    assert model.spec == res.model.spec
    mp = replace(InferenceSpec(), split=inf.split, map=replace(InferenceSpec().map, max_epochs=1, min_steps=1))
    fitted = fit_map(load_model_spec(MODELS / "idm-se.toml"), mp, gibbs_table, seed=1, quiet=True)
    assert fitted.split["test"] == res.split["test"]


def test_a_truth_without_named_functions_has_no_oracle():
    with pytest.raises(DataError, match="no named"):
        oracle_spec({"idm": {}, "residual": {"kind": "gibbs"}, "nugget": 0.1})
    spec = oracle_spec({"idm": {"v0": 25.0, "T": 1.0, "s0": 2.0, "a": 1.0, "b": 2.0}, "nugget": 0.05,
                        "residual": {"kind": "se", "lengthscale": 1.5, "sigma": 0.2}})
    assert spec.mean_options["v0"] == 25.0 and spec.residual_init.lengthscale == 1.5 and spec.noise.sigma_0 == 0.05


def test_grid_puts_the_oracle_beside_the_fitted_models(gibbs_table, tmp_path):
    from bayes_cf.experiment.grid import Cell, oracle_cells

    mp = replace(InferenceSpec(), split=SplitSpec(n_test=3))
    cells = [Cell(load_model_spec(MODELS / f"{m}.toml"), mp, 0, "map") for m in ("idm-se", "mlp-gibbs")]
    extra = oracle_cells(cells, gibbs_table)
    assert len(extra) == 1 and extra[0].inference.method == "oracle" and extra[0].inference.split == mp.split
    assert extra[0].model.mean_options["scales"] == "idm-gibbs"
    assert oracle_cells(cells, load("fhwa-hv")) == []     # recorded data has no truth


def test_oracle_rollouts_run_from_the_same_starts(gibbs_table):
    from bayes_cf.simulate import simulate_rollouts

    res = fit_oracle(InferenceSpec(method="oracle", split=SplitSpec(n_test=3, min_test_duration=50.0)), gibbs_table)
    test = gibbs_table.subset(res.split["test"])
    ro = simulate_rollouts(res.model, test, samples=20, seed=0)
    assert np.isfinite(ro.sim["v"]).all() and ro.summary()["collisions"] == 0
    ell = ro.scales["l"]            # the truth's lengthscale function of the simulated context: 0.6-1.8 s
    assert ell.min() >= 0.6 - 1e-6 and ell.max() <= 1.8 + 1e-6 and ell.std() > 0.01
