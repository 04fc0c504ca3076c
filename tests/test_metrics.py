"""The scores against scoringrules and properscoring on random ensembles."""

import numpy as np
import properscoring
import pytest
import scoringrules as sr

from bayes_cf.evaluate.metrics import crps, crps_per_step, energy_score, rmse


@pytest.fixture
def ensemble():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(4, 37, 12)) * rng.uniform(0.5, 2, size=(4, 1, 12)) + rng.normal(size=(4, 1, 12))
    y = rng.normal(size=(4, 12))
    return X, y


def test_crps_is_the_fair_estimator(ensemble):
    X, y = ensemble
    ref = sr.crps_ensemble(y, X, m_axis=-2, estimator="fair")
    assert np.allclose(crps_per_step(X, y), ref, rtol=1e-10)
    assert np.allclose(crps(X, y), ref.mean(-1), rtol=1e-10)
    # the fair estimator differs from the plain (properscoring) one by the known M/(M-1) spread factor
    M = X.shape[-2]
    plain = properscoring.crps_ensemble(y, np.moveaxis(X, -2, -1))
    skill = np.abs(X - y[:, None]).mean(-2)
    assert np.allclose(skill - (skill - plain) * M / (M - 1), crps_per_step(X, y), rtol=1e-10)


def test_energy_score_matches_scoringrules(ensemble):
    X, y = ensemble
    ref = sr.energy_score(y, X, m_axis=-2, v_axis=-1)
    assert np.allclose(energy_score(X, y, chunk=3), ref, rtol=1e-10)


def test_rmse_is_per_trajectory_then_averaged(ensemble):
    X, y = ensemble
    expect = np.mean([[np.sqrt(np.mean((X[i, m] - y[i]) ** 2)) for m in range(X.shape[1])] for i in range(4)], 1)
    assert np.allclose(rmse(X, y), expect)


def test_a_sharper_correct_ensemble_scores_better():
    rng = np.random.default_rng(1)
    y = np.zeros((200, 10))
    good = rng.normal(0, 0.5, size=(200, 50, 10))
    bad = rng.normal(1.0, 0.5, size=(200, 50, 10))
    assert crps(good, y).mean() < crps(bad, y).mean()
    assert energy_score(good, y).mean() < energy_score(bad, y).mean()
