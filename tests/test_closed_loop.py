"""The closed-loop training objective: a free-running rollout of the mean, against a per-start reference and
against a truth it contains."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from bayes_cf.data.segments import segment
from bayes_cf.dynamics import simulate_truth
from bayes_cf.dynamics.synthetic import Residual
from bayes_cf.errors import SpecError
from bayes_cf.fitting.closed_loop import closed_loop_loss, residual_paths, rollout_crps, rollout_starts
from bayes_cf.fitting.map import fit_map
from bayes_cf.model import CarFollowingModel, to_batch
from bayes_cf.specs import InferenceSpec, MODELS_DIR, SplitSpec, load_inference_spec, load_model_spec

MODELS = MODELS_DIR


@pytest.fixture(scope="module")
def truth_table():
    # a residual of 1e-6 m/s^2: the followers drive the IDM itself
    return simulate_truth(n_pairs=6, duration=80.0, residual=Residual("se", lengthscale=1.0, sigma=1e-6),
                          nugget=0.1, seed=4)


def _batch(table, warmup=10, length=128):
    segs = segment(table, length=length, warmup=warmup, min_span=length)
    return to_batch(segs.batches[0], table.dt)


def _reference_paths(model, batch, horizon, every, draws=None):
    """One start at a time: the mean primed on the recorded prefix, then stepped on its own context (plus
    the residual ``draws``, ``(starts * n, horizon)`` start-major, when given). Simulated and recorded
    speeds and gaps, ``(starts * horizon, n)`` each."""
    W, dt = batch.warmup, batch.dt
    ctx = batch.context
    n = batch.n_segments
    sv, ss, rv, rs = [], [], [], []
    for i, k in enumerate(rollout_starts(batch.length, horizon, every)):
        if model.spec.mean in ("mlp", "hybrid"):
            d = model.mean.delay - 1
            state = ctx[:, W + k - d:W + k]
        elif model.spec.mean == "deepar":
            _, state = model.mean.prime(ctx[:, :W + k])
        else:
            state = None
        p, v = batch.p[:, k].clone(), batch.v[:, k].clone()
        s, dv = ctx[:, W + k, 0].double(), ctx[:, W + k, 1].double()
        for j in range(1, horizon + 1):
            out, state = model.mean.step(torch.stack([s.clamp_min(0.1), dv, v], -1).float(), state)
            a = out.a.double() if draws is None else out.a.double() + draws[i * n:(i + 1) * n, j - 1]
            v_new = v + a * dt
            p = p + 0.5 * (v + v_new) * dt
            v = v_new
            rear = batch.p[:, k + j] + ctx[:, W + k + j, 0].double()
            s = rear - p
            dv = v - (batch.v[:, k + j] - ctx[:, W + k + j, 1].double())
            sv.append(v)
            ss.append(s)
            rv.append(batch.v[:, k + j])
            rs.append(ctx[:, W + k + j, 0].double())
    return torch.stack(sv), torch.stack(ss), torch.stack(rv), torch.stack(rs)


def _reference(model, batch, horizon, every, v_scale, s_scale, draws=None):
    v, s, v_rec, s_rec = _reference_paths(model, batch, horizon, every, draws)
    return ((v - v_rec) / v_scale).pow(2).mean() + ((s - s_rec) / s_scale).pow(2).mean()


@pytest.mark.parametrize("name", ["deepar-gibbs", "mlp-se", "idm-se", "hybrid-gibbs"])
def test_loss_equals_the_per_start_reference(truth_table, name):
    torch.manual_seed(0)
    model = CarFollowingModel(load_model_spec(MODELS / f"{name}.toml"), truth_table.dt).eval()
    batch = _batch(truth_table)
    model.mean.scaler.fit(batch.context)
    with torch.no_grad():
        got = closed_loop_loss(model, batch, horizon=25, every=20, v_scale=1.0, s_scale=2.0)
        want = _reference(model, batch, 25, 20, 1.0, 2.0)
    assert float(got) > 0
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("name", ["mlp-gibbs", "idm-se"])
def test_with_residual_draws_the_loss_is_the_reference_driven_by_the_same_draws(truth_table, name):
    torch.manual_seed(0)
    model = CarFollowingModel(load_model_spec(MODELS / f"{name}.toml"), truth_table.dt).eval()
    batch = _batch(truth_table)
    model.mean.scaler.fit(batch.context)
    starts = rollout_starts(batch.length, 25, 20)
    with torch.no_grad():
        got = closed_loop_loss(model, batch, 25, 20, residual="draws", generator=torch.Generator().manual_seed(3))
        again = closed_loop_loss(model, batch, 25, 20, residual="draws", generator=torch.Generator().manual_seed(3))
        draws = residual_paths(model, batch, starts, 25, torch.Generator().manual_seed(3))
        want = _reference(model, batch, 25, 20, 1.0, 2.0, draws=draws)
        zero = closed_loop_loss(model, batch, 25, 20)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-7)
    assert float(got) == float(again) and float(got) != float(zero)     # seeded, and the draws drive it


@pytest.mark.parametrize("name", ["deepar-gibbs", "mlp-gibbs"])
def test_the_selection_crps_is_the_fair_crps_of_reference_rollouts(truth_table, name):
    """rollout_crps drives each start with ``draws`` residual draws and scores speed and gap by the fair CRPS
    of those samples: the per-start reference driven by the same draws, scored by scoringrules."""
    import scoringrules as sr

    torch.manual_seed(0)
    model = CarFollowingModel(load_model_spec(MODELS / f"{name}.toml"), truth_table.dt).eval()
    batch = _batch(truth_table)
    model.mean.scaler.fit(batch.context)
    starts = rollout_starts(batch.length, 25, 20)
    total, count = rollout_crps(model, batch, 25, 20, draws=4, v_scale=1.0, s_scale=2.0,
                                generator=torch.Generator().manual_seed(3))
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        paths = [_reference_paths(model, batch, 25, 20, residual_paths(model, batch, starts, 25, gen))
                 for _ in range(4)]
    v = np.stack([x[0].numpy() for x in paths], -1)
    s = np.stack([x[1].numpy() for x in paths], -1)
    want = (sr.crps_ensemble(paths[0][2].numpy(), v, estimator="fair")
            + sr.crps_ensemble(paths[0][3].numpy(), s, estimator="fair") / 2.0)
    assert count == want.size == len(starts) * 25 * batch.n_segments
    assert total == pytest.approx(float(want.sum()), rel=1e-6)
    assert np.std(v, -1).max() > 0                        # the draws spread the rollouts
    with pytest.raises(ValueError, match="two draws"):
        rollout_crps(model, batch, 25, 20, draws=1)


@pytest.mark.parametrize("name, options", [("deepar-gibbs", {"dropout_at": "output"}),
                                           ("deepar-gibbs", {"layers": 2}), ("mlp-gibbs", {})],
                         ids=["deepar-output", "deepar-two-layers", "mlp"])
def test_the_networks_drive_the_rollouts_with_dropout_off_when_asked(truth_table, name, options):
    """With ``dropout=False`` a network in training mode drives the rollouts as in evaluation mode (dropout
    off, as a simulation drives it) and is left in training mode; by default dropout stays on. DeepAR's
    dropout acts on its output (``dropout_at = "output"``) or, as shipped, between two LSTM layers."""
    torch.manual_seed(0)
    spec = load_model_spec(MODELS / f"{name}.toml")
    spec = replace(spec, mean_options={**spec.mean_options, "dropout": 0.5, **options})
    model = CarFollowingModel(spec, truth_table.dt)
    batch = _batch(truth_table)
    model.mean.scaler.fit(batch.context)
    with torch.no_grad():
        model.eval()
        want = closed_loop_loss(model, batch, 25, 20)
        model.train()
        off = [closed_loop_loss(model, batch, 25, 20, dropout=False) for _ in range(2)]
        assert model.training and all(m.training for m in model.mean.modules())
        on = [float(closed_loop_loss(model, batch, 25, 20)) for _ in range(3)]
        assert model.training and all(m.training for m in model.mean.modules())
    torch.testing.assert_close(off[0], want, rtol=0, atol=0)
    torch.testing.assert_close(off[1], want, rtol=0, atol=0)
    assert len(set(on)) == 3 and float(want) not in on     # dropout perturbs the driving mean at random


def test_residual_draws_have_the_fitted_covariance(truth_table):
    model = CarFollowingModel(load_model_spec(MODELS / "idm-se.toml"), truth_table.dt)
    with torch.no_grad():
        model.residual.lengthscale, model.residual.sigma = 0.8, 0.4
    batch = _batch(truth_table)
    starts = rollout_starts(batch.length, 8, 8)
    gen = torch.Generator().manual_seed(0)
    x = torch.cat([residual_paths(model, batch, starts, 8, gen) for _ in range(300)])   # (draws, 8)
    assert x.shape[1] == 8 and x.shape[0] == 300 * len(starts) * batch.n_segments
    lag = torch.arange(8, dtype=torch.float64) * truth_table.dt
    want = 0.4 ** 2 * torch.exp(-0.5 * (lag[:, None] - lag[None]) ** 2 / 0.8 ** 2)
    emp = x.T @ x / x.shape[0]
    se = (want.diagonal()[:, None] * want.diagonal()[None] + want ** 2).sqrt() / x.shape[0] ** 0.5
    assert ((emp - want).abs() < 5 * se).all()


def test_the_true_idm_drives_its_own_record(truth_table):
    """With the true IDM as the mean and no residual, the free-running rollout is the record (the nugget is
    on the recorded acceleration only); a wrong IDM is far from it."""
    spec = load_model_spec(MODELS / "idm-se.toml")
    model = CarFollowingModel(spec, truth_table.dt)
    for k, v in truth_table.info["truth"]["idm"].items():
        model.mean.set_param(k, v)
    batch = _batch(truth_table)
    with torch.no_grad():
        exact = float(closed_loop_loss(model, batch, horizon=50, every=25))
        model.mean.set_param("T", 2.0)
        wrong = float(closed_loop_loss(model, batch, horizon=50, every=25))
    assert exact < 1e-8 and wrong > 0.1


@pytest.mark.parametrize("residual", ["zero", "draws"])
def test_the_term_trains_the_mean_not_the_residual(truth_table, residual):
    model = CarFollowingModel(load_model_spec(MODELS / "mlp-gibbs.toml"), truth_table.dt)
    batch = _batch(truth_table)
    model.mean.scaler.fit(batch.context)
    closed_loop_loss(model, batch, horizon=10, every=10, residual=residual).backward()
    grads = {n: p.grad for n, p in model.named_parameters()}
    assert grads["mean.body.0.weight"] is not None and grads["mean.body.0.weight"].abs().sum() > 0
    assert grads["raw_sigma_0"] is None                     # the nugget is the likelihood's alone
    # the lengthscale and scale heads do not drive the mean: zero gradient into their output rows
    assert grads["mean.heads.out"][1:].abs().sum() == 0


def test_too_short_spans_give_no_term(truth_table):
    model = CarFollowingModel(load_model_spec(MODELS / "idm-se.toml"), truth_table.dt)
    batch = _batch(truth_table, length=20)
    assert closed_loop_loss(model, batch, horizon=25, every=25) is None
    assert rollout_starts(20, 25, 25) == [] and rollout_starts(100, 25, 25) == [0, 25, 50]


def test_closed_loop_fit_records_its_objective(truth_table, tmp_path):
    inf = InferenceSpec(split=SplitSpec(n_test=1, min_test_duration=50.0, val_fraction=0.3))
    inf = replace(inf, map=replace(inf.map, objective="closed_loop", max_epochs=2, min_steps=1, batch_size=4))
    res = fit_map(load_model_spec(MODELS / "mlp-se.toml"), inf, truth_table, out_dir=tmp_path, seed=0, quiet=True)
    rec = res.history[-1]
    assert rec["train_rollout"] > 0 and rec["val_rollout"] > 0 and rec["val_crps"] > 0
    # early stopping watches the validation CRPS of free-running draws by default, the training term by name
    assert rec["val_objective"] == pytest.approx(rec["val_nll"] + inf.map.rollout_weight * rec["val_crps"])
    objective = replace(inf, map=replace(inf.map, selection="objective"))
    by_term = fit_map(load_model_spec(MODELS / "mlp-se.toml"), objective, truth_table, seed=0, quiet=True).history[-1]
    assert by_term["val_crps"] is None
    watched = by_term["val_nll"] + inf.map.rollout_weight * by_term["val_rollout"]
    assert by_term["val_objective"] == pytest.approx(watched)
    alone = replace(inf, map=replace(inf.map, selection_nll_weight=0.0))   # the rollouts' CRPS alone
    crps = fit_map(load_model_spec(MODELS / "mlp-se.toml"), alone, truth_table, seed=0, quiet=True).history[-1]
    assert crps["val_objective"] == pytest.approx(inf.map.rollout_weight * crps["val_crps"])
    import json

    saved = json.loads((tmp_path / "fit.json").read_text())
    assert saved["inference_spec"]["map"]["objective"] == "closed_loop"
    assert saved["inference_spec"]["map"]["rollout_residual"] == "draws"  # the default
    assert saved["inference_spec"]["map"]["rollout_dropout"] is True  # the networks drive in training mode
    assert saved["inference_spec"]["map"]["selection"] == "crps"
    # the same seed gives the same fit with draws; without them (the mean alone) another one, recorded
    again = fit_map(load_model_spec(MODELS / "mlp-se.toml"), inf, truth_table, seed=0, quiet=True)
    assert again.history[-1]["train_rollout"] == rec["train_rollout"]
    alone = replace(inf, map=replace(inf.map, rollout_residual="zero"))
    zero = fit_map(load_model_spec(MODELS / "mlp-se.toml"), alone, truth_table, out_dir=tmp_path / "zero", seed=0,
                   quiet=True)
    assert zero.history[-1]["train_rollout"] != rec["train_rollout"]
    zero_spec = json.loads((tmp_path / "zero" / "fit.json").read_text())["inference_spec"]
    assert zero_spec["map"]["rollout_residual"] == "zero"
    # the paper's objective has no such term
    plain = fit_map(load_model_spec(MODELS / "mlp-se.toml"), replace(inf, map=replace(inf.map, objective="likelihood")),
                    truth_table, seed=0, quiet=True)
    assert "train_rollout" not in plain.history[-1]


def test_objective_keys_are_checked(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('method = "map"\n[map]\nobjective = "rollout"\n')
    with pytest.raises(SpecError, match="map.objective"):
        load_inference_spec(f)
    f.write_text('method = "map"\n[map]\nobjective = "closed_loop"\nrollout_horizon = 0.0\n')
    with pytest.raises(SpecError, match="rollout_horizon"):
        load_inference_spec(f)
    f.write_text('method = "map"\n[map]\nobjective = "closed_loop"\nrollout_residual = "noise"\n')
    with pytest.raises(SpecError, match="map.rollout_residual"):
        load_inference_spec(f)
