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


def test_the_record_is_the_latent_state_plus_a_draw_of_the_fitted_observation_noise():
    """Same seed, same latent paths; the record's rollouts differ from them by the fitted noise of each state, as
    the multi-state likelihood has it (speed and position noise per step, accumulated along the path)."""
    from bayes_cf.specs import MODELS_DIR, load_model_spec

    table = simulate_truth(n_pairs=3, duration=60.0, residual=Residual("se", ELL, SIG), nugget=NUGGET, seed=5,
                           speed_noise=0.02, position_noise=0.02)
    spec = load_model_spec(MODELS_DIR / "idm-se.toml")           # the shipped spec: the multi-state likelihood
    m = CarFollowingModel(spec, table.dt)
    m.mean.scaler.fit(torch.tensor(table.frame[["s", "dv", "v"]].to_numpy()))
    latent = simulate_rollouts(m, table, samples=400, horizon=4.0, seed=1, observed="latent")
    record = simulate_rollouts(m, table, samples=400, horizon=4.0, seed=1)
    s0, sv, sp = m.noise_std.detach().numpy()
    dt = table.dt
    assert record.info["observed"] == "record" and latent.summary()["observed"] == "latent"
    diff = {k: record.sim[k] - latent.sim[k] for k in ("a", "v", "s")}
    assert diff["a"].std() == pytest.approx(s0, rel=0.05)                    # i.i.d. on the acceleration
    k = np.arange(1, diff["v"].shape[-1] + 1)
    # the speed's and the position's step noise accumulate as the likelihood has them: D_v[k] = D_v[k-1] + e_v[k]
    # and D_p[k] = D_p[k-1] + D_v[k-1] dt + e_p[k], so Var D_v[k] = k sv^2 and Var D_p[k] = k sp^2 + sv^2 dt^2
    # sum_{m < k} m^2 (and the gap loses D_p)
    np.testing.assert_allclose(diff["v"].reshape(-1, len(k)).var(0) / (k * sv ** 2), 1.0, atol=0.03)
    var_p = k * sp ** 2 + sv ** 2 * dt ** 2 * np.array([sum(m * m for m in range(kk)) for kk in k])
    np.testing.assert_allclose(diff["s"].reshape(-1, len(k)).var(0) / var_p, 1.0, atol=0.03)
    assert np.corrcoef(diff["v"][..., -2].ravel(), -diff["s"][..., -1].ravel())[0, 1] > 0.1  # a speed error moves p
    assert record.summary()["observation_noise"] == pytest.approx({"a": s0, "v": sv, "p": sp})
    with pytest.raises(Exception, match="observed must be one of record, latent"):
        simulate_rollouts(m, table, samples=2, horizon=1.0, observed="truth")


@pytest.mark.slow
def test_the_record_not_the_latent_state_is_covered_from_the_first_step():
    """Held-out IDM + SE truth with 0.02 m/s speed and 0.02 m position noise, MAP on the shipped multi-state
    spec: the latent states' intervals are too narrow for the record at the first steps; with the fitted
    observation noise drawn in they cover at about the nominal rate from the first step on."""
    from bayes_cf.fitting import fit_map
    from bayes_cf.specs import InferenceSpec, MODELS_DIR, load_model_spec

    table = simulate_truth(n_pairs=48, duration=120.0, residual=Residual("se", ELL, SIG), nugget=0.05, seed=7,
                           speed_noise=0.02, position_noise=0.02)
    inf = InferenceSpec.from_dict({"method": "map", "map": {"max_epochs": 30}, "split": {"n_test": 10}})
    fit = fit_map(load_model_spec(MODELS_DIR / "idm-se.toml"), inf, table, seed=0, quiet=True)
    test = table.subset(fit.split["test"])
    cov = {}
    for observed in ("latent", "record"):
        ro = simulate_rollouts(fit.model, test, samples=200, seed=0, observed=observed)
        cal = calibration_frame(ro, "idm-se", "idm", "se")
        cov[observed] = {st: cal[cal["state"] == st].set_index("step")["cov90"] for st in ("v", "s")}
    for st in ("v", "s"):
        assert cov["latent"][st].iloc[0] < 0.7, (st, cov["latent"][st].iloc[0])
        assert cov["record"][st].min() >= 0.8, (st, cov["record"][st].min())  # at every step, the first included
        assert 0.85 <= cov["record"][st].mean() <= 0.95, (st, cov["record"][st].mean())
