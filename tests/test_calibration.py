"""Calibration on synthetic truth: the rollouts of the true process (the oracle) and of a fitted model
whose class contains the truth cover the record at their nominal rate; the paper's literal conditioning
rule does not."""

import numpy as np
import pytest
import torch

from bayes_cf.dynamics import simulate_truth
from bayes_cf.dynamics.synthetic import Residual
from bayes_cf.evaluation import calibration_frame, calibration_summary
from bayes_cf.model import CarFollowingModel
from bayes_cf.simulate import simulate_rollouts
from bayes_cf.specs import ModelSpec

ELL, SIG, NUGGET = 1.0, 0.3, 0.1


def _truth(kind: str, seed: int = 3):
    return simulate_truth(n_pairs=40, duration=100.0, residual=Residual(kind, ELL, SIG), nugget=NUGGET, seed=seed)


def oracle(table, kind: str) -> CarFollowingModel:
    """The true process as a fitted model: the truth's IDM, kernel and nugget."""
    spec = ModelSpec.from_dict({"name": f"oracle-{kind}", "mean": "idm", "residual": kind})
    m = CarFollowingModel(spec, table.dt)
    for k, v in table.info["truth"]["idm"].items():
        m.mean.set_param(k, v)
    with torch.no_grad():
        m.residual.lengthscale = ELL
        m.residual.sigma = SIG
        m.raw_sigma_0.copy_(m.positive.inverse_transform(torch.tensor(NUGGET, dtype=torch.float64)))
    m.mean.scaler.fit(torch.tensor(table.frame[["s", "dv", "v"]].to_numpy()))
    return m.eval()


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["se", "matern52"])
def test_oracle_rollouts_are_calibrated_and_the_papers_rule_is_not(kind):
    table = _truth(kind)
    m = oracle(table, kind)
    cov = {}
    for rule in ("exact", "paper"):
        ro = simulate_rollouts(m, table, samples=200, seed=0, conditioning=rule)
        assert len(ro.starts) > 500
        cal = calibration_frame(ro, "oracle", "idm", kind)
        cov[rule] = cal
        cs = calibration_summary(cal).set_index("state")
        if rule == "exact":
            for state in ("v", "s"):
                per_step = cal.loc[cal["state"] == state, "cov90"]
                assert per_step.between(0.87, 0.93).all(), (state, per_step.min(), per_step.max())
                assert cs.loc[state, "pit_p_last"] > 0.01 and cs.loc[state, "pit_p_mid"] > 0.01
                assert 0.9 < cs.loc[state, "ssr"] < 1.1
    late = lambda c: c.loc[(c["state"] == "v") & (c["step"] == c["step"].max()), "cov90"].item()  # noqa: E731
    assert late(cov["paper"]) < late(cov["exact"]) - 0.05          # the literal rule is under-dispersed


@pytest.mark.slow
def test_fitted_idm_se_on_its_own_truth_covers_speed_and_gap():
    """MAP on the acceleration-only likelihood, held-out truth pairs: coverage near nominal on average."""
    from dataclasses import replace

    from bayes_cf.fitting import fit_map
    from bayes_cf.specs import InferenceSpec

    table = simulate_truth(n_pairs=60, duration=120.0, residual=Residual("se", ELL, SIG), nugget=NUGGET, seed=3)
    spec = ModelSpec.from_dict({"name": "idm-se", "mean": "idm", "residual": "se"})
    inf = InferenceSpec.from_dict({"method": "map", "split": {"n_test": 15}})
    fit = fit_map(spec, inf, table, seed=0, quiet=True)
    test = table.subset(fit.split["test"])
    ro = simulate_rollouts(fit.model, test, samples=200, seed=0)
    cs = calibration_summary(calibration_frame(ro, "idm-se", "idm", "se")).set_index("state")
    for state in ("v", "s"):
        assert 0.87 <= cs.loc[state, "cov90"] <= 0.95, cs
    assert np.isfinite(cs["ssr"]).all()
