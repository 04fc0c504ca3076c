"""The log score: the test record's negative log density per step under each model's own likelihood, per pair."""

import pandas as pd
import pyro
import pytest
import torch

from bayes_cf.dynamics import simulate_truth
from bayes_cf.dynamics.synthetic import Residual
from bayes_cf.evaluation.intervals import log_score_uncertainty, paired_comparisons
from bayes_cf.evaluation.log_score import as_scores, log_scores
from bayes_cf.model import CarFollowingModel
from bayes_cf.specs import ModelSpec


def _idm(table, T: float, likelihood: str = "accel") -> CarFollowingModel:
    spec = ModelSpec.from_dict({"name": f"idm-se-T{T:g}-{likelihood}", "mean": "idm", "residual": "se",
                                "likelihood": likelihood})
    m = CarFollowingModel(spec, table.dt)
    for k, v in table.info["truth"]["idm"].items():
        m.mean.set_param(k, T if k == "T" else v)
    with torch.no_grad():
        m.residual.lengthscale = 1.0
        m.residual.sigma = 0.3
        m.raw_sigma_0.copy_(m.positive.inverse_transform(torch.tensor(0.1, dtype=torch.float64)))
    m.mean.scaler.fit(torch.tensor(table.frame[["s", "dv", "v"]].to_numpy()))
    return m.eval()


@pytest.fixture(scope="module")
def truth():
    return simulate_truth(n_pairs=6, duration=80.0, residual=Residual("se", 1.0, 0.3), nugget=0.1, seed=2)


def test_the_log_score_is_the_likelihood_of_each_pair_per_step(truth):
    from bayes_cf.data.segments import segment
    from bayes_cf.model.batch import to_batch

    m = _idm(truth, truth.info["truth"]["idm"]["T"])
    ls = log_scores(m, truth)
    assert list(ls["pair"]) == [str(p) for p in truth.pair_ids] and (ls["likelihood"] == "accel").all()
    seg = m.spec.segments
    for row in ls.itertuples():  # the pair's spans through the Pyro model, written out
        spans = segment(truth.subset([row.pair]), length=seg.length, warmup=seg.warmup, min_span=seg.min_span,
                        lengths="pow2")
        total, steps = 0.0, 0
        for b in spans.batches:
            batch = to_batch(b, truth.dt)
            with torch.no_grad():
                total -= float(pyro.poutine.trace(m.model).get_trace(batch, obs=True).log_prob_sum())
            steps += m.n_observed_steps(batch)
        assert row.steps == steps and row.value == pytest.approx(total / steps, rel=1e-9)


def test_the_true_model_has_the_better_log_score_and_likelihoods_are_never_compared(truth):
    true_T = truth.info["truth"]["idm"]["T"]
    frames = [log_scores(_idm(truth, true_T), truth), log_scores(_idm(truth, 3.0 * true_T), truth),
              log_scores(_idm(truth, true_T, "multistate"), truth)]
    table = pd.concat(frames, ignore_index=True).assign(seed=0)
    comp = paired_comparisons(as_scores(table), metrics=["NLL"])
    assert len(comp) == 1 and comp.iloc[0]["state"] == "accel"          # the multi-state model stands alone
    row = comp.iloc[0]
    assert row["a"].startswith(f"idm-se-T{true_T:g}-") and row["difference"] < 0 and row["a_wins"] >= 5 / 6
    unc = log_score_uncertainty(table, draws=500)
    assert {r["state"] for r in unc["json"]["intervals"]} == {"accel", "multistate"}
    assert "NLL(accel)" in unc["markdown"][1] and "NLL(multistate)" in unc["markdown"][1]


def test_models_with_other_span_lengths_are_not_compared(truth):
    from dataclasses import replace

    true_T = truth.info["truth"]["idm"]["T"]
    short = _idm(truth, true_T)
    short.spec = replace(short.spec, name="idm-se-short", segments=replace(short.spec.segments, length=64))
    table = pd.concat([log_scores(_idm(truth, true_T), truth), log_scores(_idm(truth, 3.0 * true_T), truth),
                       log_scores(short, truth)], ignore_index=True).assign(seed=0)
    tidy = as_scores(table)
    assert set(tidy["state"]) == {"accel/256", "accel/64"}
    comp = paired_comparisons(tidy, metrics=["NLL"])
    assert len(comp) == 1 and comp.iloc[0]["state"] == "accel/256"


def test_a_pair_too_short_for_one_span_is_left_out(truth):
    short = simulate_truth(n_pairs=2, duration=2.0, residual=Residual("se", 1.0, 0.3), nugget=0.1, seed=3)
    m = _idm(truth, truth.info["truth"]["idm"]["T"])
    assert log_scores(m, short).empty


def test_a_bayesian_fit_is_scored_by_its_posterior_predictive_density(truth):
    """With posterior draws the pair's density is log mean_s p(pair | theta_s): equal to the point score when
    every draw is the point, and the log of the average of the two densities (not the density of the average
    parameter) with two draws; the model's own parameters are left as they were."""
    import arviz as az
    import numpy as np
    from scipy.special import logsumexp

    m = _idm(truth, 1.2)
    point = log_scores(m, truth)
    idm = {k: float(v.detach()) for k, v in m.mean.params().items()}
    same = az.from_dict(posterior={k: np.full((1, 4), v) for k, v in {**idm, "lengthscale": 1.0, "sigma": 0.3,
                                                                      "sigma_0": 0.1}.items()})
    got = log_scores(m, truth, method="nuts", posterior=same, draws=4)
    assert np.allclose(got["value"], point["value"], rtol=1e-10)
    assert set(got["density"]) == {"posterior predictive, 4 draws"} and set(point["density"]) == {"point"}
    two = az.from_dict(posterior={k: np.array([[v, v]]) for k, v in {**idm, "lengthscale": 1.0, "sigma_0": 0.1}.items()}
                       | {"sigma": np.array([[0.2, 0.4]])})
    mixed = log_scores(m, truth, method="nuts", posterior=two, draws=2, seed=0)
    from bayes_cf.fitting.bayes import set_parameters

    per = []
    for s in (0.2, 0.4):
        mm = _idm(truth, 1.2)
        set_parameters(mm, {"sigma": s})
        per.append(log_scores(mm, truth).set_index("pair"))
    idx = np.random.default_rng(0).choice(2, size=2, replace=False)
    sig = [0.2, 0.4]
    for row in mixed.itertuples():
        lls = [-per[[0.2, 0.4].index(sig[i])].loc[row.pair, "value"] * row.steps for i in idx]
        assert row.value == pytest.approx(-(logsumexp(lls) - np.log(2)) / row.steps, rel=1e-10)
    assert np.allclose(log_scores(m, truth)["value"], point["value"])   # the model is unchanged
