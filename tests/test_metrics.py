"""The scores against scoringrules and properscoring on random ensembles."""

import numpy as np
import properscoring
import pytest
import scoringrules as sr

from bayes_cf.evaluation.metrics import crps, crps_per_step, energy_score, rmse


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


def test_pit_against_scipy_ranks(ensemble):
    """Without ties the randomised PIT is (rank of y among the members + U) / (M + 1); with U = 1/2 it is
    scipy's percentileofscore of y (kind 'mean') rescaled from M to M + 1 members."""
    from scipy.stats import percentileofscore

    from bayes_cf.evaluation.metrics import pit

    X, y = ensemble
    M = X.shape[-2]
    u = pit(X, y, rng=3)
    U = np.random.default_rng(3).random(y.shape)
    for i in range(X.shape[0]):
        for j in range(X.shape[-1]):
            below = percentileofscore(X[i, :, j], y[i, j], kind="strict") / 100 * M
            assert u[i, j] == pytest.approx((below + U[i, j]) / (M + 1), abs=1e-12)
    # ties are shared out at random: a truth equal to every member is uniform over (0, 1)
    tied = pit(np.zeros((20000, 5, 1)), np.zeros((20000, 1)), rng=0)
    assert abs(tied.mean() - 0.5) < 0.01 and tied.min() >= 0 and tied.max() <= 1


def test_interval_coverage_against_a_loop(ensemble):
    """Covered when y's (randomised) rank among the M + 1 values lies in the central interval."""
    from scipy.stats import percentileofscore

    from bayes_cf.evaluation.metrics import interval_coverage

    X, y = ensemble
    M = X.shape[-2]
    U = np.random.default_rng(4).random(y.shape)
    for level in (0.5, 0.9):
        got = interval_coverage(X, y, level, rng=4)
        for i in range(X.shape[0]):
            for j in range(X.shape[-1]):
                rank = percentileofscore(X[i, :, j], y[i, j], kind="strict") / 100 * M + U[i, j]
                assert got[i, j] == ((1 - level) / 2 < rank / (M + 1) < (1 + level) / 2)
    # far outside the ensemble is never covered, its centre always
    assert not interval_coverage(X, y + 100.0, 0.9).any()
    assert interval_coverage(X, np.median(X, axis=-2), 0.5).all()
    with pytest.raises(ValueError):
        interval_coverage(X, y, 1.0)


def test_calibration_of_an_exchangeable_truth():
    """A truth drawn from the same distribution as the members: PIT uniform, coverage nominal, ratio 1;
    a too-narrow ensemble is caught by each of them."""
    from scipy.stats import chisquare

    from bayes_cf.evaluation.metrics import interval_coverage, pit, spread_skill, spread_skill_ratio

    rng = np.random.default_rng(1)
    n, M, S = 4000, 30, 3
    centre = rng.normal(size=(n, 1, S))
    X = centre + rng.normal(size=(n, M, S))
    y = centre[:, 0] + rng.normal(size=(n, S))
    u = pit(X, y, rng=0)
    assert chisquare(np.histogram(u[:, 0], 10, (0, 1))[0]).pvalue > 0.01
    assert abs(interval_coverage(X, y, 0.9).mean() - 0.9) < 0.015   # nominal even with 30 members
    assert abs(interval_coverage(X, y, 0.5).mean() - 0.5) < 0.02
    sp, err = spread_skill(X, y)
    assert abs(spread_skill_ratio(sp, err, M) - 1.0) < 0.03
    narrow = centre + 0.5 * (X - centre)
    u2 = pit(narrow, y, rng=0)
    assert chisquare(np.histogram(u2[:, 0], 10, (0, 1))[0]).pvalue < 1e-6
    assert interval_coverage(narrow, y, 0.9).mean() < 0.8
    sp2, err2 = spread_skill(narrow, y)
    assert spread_skill_ratio(sp2, err2, M) < 0.8
