"""NUTS under Student-t noise (bayes_cf.fitting.student_t_gibbs): the weighted closed form against the Gaussian
one and the dense density, its gradient, the marginal per segment against brute force over the weights, and the
Gibbs-within-NUTS chain against a posterior computed on a grid."""

import math
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.special import logsumexp

from bayes_cf.dynamics import IDMParams, Residual, simulate_truth
from bayes_cf.fitting import fit_bayes
from bayes_cf.fitting.bayes import select_segments
from bayes_cf.fitting.nuts import nuts_chain
from bayes_cf.fitting.potentials import potential_for
from bayes_cf.fitting.student_t_gibbs import WeightedClosedForm, _parameters, chain_copy, gibbs_update
from bayes_cf.likelihoods.student_t import weighted_gaussian
from bayes_cf.model import CarFollowingModel
from bayes_cf.model.priors import Priors
from bayes_cf.specs import InferenceSpec, ModelSpec

TRUTH = IDMParams(v0=25.0, T=1.3, s0=2.5, a=1.2, b=1.8)


def _data(**kw):
    return simulate_truth(n_pairs=kw.pop("n_pairs", 6), duration=kw.pop("duration", 40), idm=TRUTH,
                          residual=Residual("se", 1.0, 0.2), seed=0, speed_noise=0.02, position_noise=0.02,
                          glitch_rate=kw.pop("glitch_rate", 0.05), glitch_size=0.2, **kw)


def _model(residual, likelihood, priors=None, family="student_t"):
    torch.manual_seed(0)
    spec = ModelSpec.from_dict(dict(name="x", mean="idm", residual=residual, likelihood=likelihood,
                                    noise_family=family, noise={"nu": 4.0}, priors=priors or {}))
    return CarFollowingModel(spec, 0.2).eval()


def _dense_ll(lik: WeightedClosedForm, idm, kern) -> float:
    """The same likelihood by the torch reduction (tested against the dense 3T x 3T density in test_student_t)."""
    mean, _, s, _, _, _, _, K, _, _ = lik._reduced(idm, kern, lik.weights)
    r = torch.as_tensor(lik.d - lik.c[None, :, None] * mean[:, None, :])
    var = torch.as_tensor((s * s)[None, :, None] / lik.weights)
    Kt = torch.as_tensor(np.broadcast_to(K, (lik.n, lik.T, lik.T)).copy())
    return float(weighted_gaussian(r, Kt, var, torch.as_tensor(lik.c)).sum())


@pytest.mark.parametrize("likelihood", ["accel", "multistate"])
@pytest.mark.parametrize("hierarchical", [False, True], ids=["pooled", "hierarchical"])
@pytest.mark.parametrize("residual", ["white", "se", "matern52", "gibbs"])
def test_the_weighted_potential_is_the_gaussian_one_at_unit_weights_and_exact_at_any(residual, hierarchical,
                                                                                     likelihood):
    """At weights 1 the Student-t chain's potential is the Gaussian closed form (itself tested against Pyro's
    model), value and gradient; at random weights its value is the torch reduction's and its gradient is central
    differences of its value."""
    batch = select_segments(_data(), 0, 20, seed=0)
    model, gauss = _model(residual, likelihood), _model(residual, likelihood, family="gaussian")
    gauss.load_state_dict(model.state_dict())
    pot = potential_for(model, Priors(model.spec, hierarchical=hierarchical), batch)
    ref = potential_for(gauss, Priors(gauss.spec, hierarchical=hierarchical), batch)
    assert isinstance(pot.lik, WeightedClosedForm) and pot.names == ref.names
    rng = np.random.default_rng(1)
    for _ in range(3):
        q = rng.normal(0.0, 0.5, pot.dim)
        (u, g), (u_ref, g_ref) = pot(q), ref(q)
        assert u == pytest.approx(u_ref, rel=1e-10, abs=1e-8)
        np.testing.assert_allclose(g, g_ref, rtol=1e-8, atol=1e-8)
    pot.lik.weights = rng.gamma(2.0, 0.5, pot.lik.weights.shape)
    q = rng.normal(0.0, 0.5, pot.dim)
    u, g = pot(q)
    if not hierarchical:
        idm, kern = _parameters(pot, q)
        assert pot.lik(idm, kern)[0] == pytest.approx(_dense_ll(pot.lik, idm, kern), rel=1e-10)
    fd = np.array([(pot(q + e)[0] - pot(q - e)[0]) / 2e-6 for e in np.eye(pot.dim) * 1e-6])
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(g).max()))


@pytest.mark.parametrize("likelihood,residual", [("multistate", "se"), ("multistate", "white"), ("accel", "se")])
def test_the_marginal_per_segment_is_the_brute_force_one(likelihood, residual):
    """``log p(y_seg | theta)`` over the weights and the residual, by importance sampling over the whitened
    residual, against brute force: prior draws of every weight, the exact Gaussian given them."""
    batch = select_segments(_data(), 3, 4, seed=0)             # 3 (or 9) weights per step, 4 steps
    model = _model(residual, likelihood)
    pot = potential_for(model, Priors(model.spec), batch)
    idm, kern = _parameters(pot, np.random.default_rng(0).normal(0.0, 0.3, pot.dim))
    lik = pot.lik
    est, ess = lik.marginal_segment_ll(idm, kern, np.random.default_rng(1), samples=4000)
    torch.manual_seed(0)
    mean, _, s, _, _, _, _, K, _, _ = lik._reduced(idm, kern, lik.weights)
    r = torch.as_tensor(lik.d - lik.c[None, :, None] * mean[:, None, :])
    Kt = torch.as_tensor(np.broadcast_to(K, (lik.n, lik.T, lik.T)).copy())
    vals = []
    for _ in range(5):
        lam = torch.distributions.Gamma(2.0, 2.0).sample((40_000,) + lik.d.shape).double()
        var = torch.as_tensor((s * s)[None, :, None]) / lam
        vals.append(weighted_gaussian(r.expand_as(var), Kt.expand(lam.shape[0], *Kt.shape), var,
                                      torch.as_tensor(lik.c)).numpy())
    brute = logsumexp(np.concatenate(vals), 0) - math.log(200_000)
    np.testing.assert_allclose(est, brute, atol=0.03)
    assert np.all(ess > 500)


def test_the_gibbs_steps_draw_weights_that_flag_the_planted_glitches():
    """After the Gibbs steps at the truth the weights of the steps carrying a planted speed or position jump are
    far below the others' (the Student-t discounts them)."""
    data = _data(glitch_rate=0.02)
    batch = select_segments(data, 0, 30, seed=0)
    model = _model("se", "multistate", priors={"sigma_0": 0.05, "sigma_v": 0.02, "sigma_p": 0.02,
                                                 "lengthscale": 1.0, "sigma": 0.2, **TRUTH.__dict__})
    pot = chain_copy(potential_for(model, Priors(model.spec), batch))
    assert pot.dim == 0
    rng = np.random.default_rng(0)
    draws = []
    for _ in range(40):
        gibbs_update(pot, np.zeros(0), rng)
        draws.append(pot.lik.weights)
    w = np.mean(draws[10:], 0)                                   # (n, 3, T) the weights' posterior means
    lik = pot.lik
    mean, _, s, *_ = lik._reduced(*_parameters(pot, np.zeros(0)), lik.weights)
    dev = np.abs(lik.d - lik.c[None, :, None] * mean[:, None, :]) / s[None, :, None]
    big = dev[:, 1:] > 6.0                                       # the speed and position rows ten noise scales off
    assert big.sum() >= 3 and np.median(w[:, 1:][big]) < 0.2 < np.median(w[:, 1:][~big])


@pytest.mark.slow
def test_nuts_with_gibbs_weights_samples_the_exact_student_t_posterior():
    """Gibbs-within-NUTS on two free parameters (the IDM's T and the speed noise) against the posterior on a
    grid, whose density is the prior times the marginal likelihood over every weight and the residual
    (importance sampling, tested above): means within four Monte Carlo standard errors, sds within 15 %."""
    import arviz as az

    data = _data(n_pairs=3, glitch_rate=0.03)
    batch = select_segments(data, 3, 25, seed=0)
    fixed = {"sigma_0": 0.05, "sigma_p": 0.02, "lengthscale": 1.0, "sigma": 0.2,
             **{k: v for k, v in TRUTH.__dict__.items() if k != "T"}}
    model = _model("se", "multistate", priors=fixed)
    pot = potential_for(model, Priors(model.spec), batch)
    assert pot.sites == ["T", "sigma_v"]
    chains = []
    for c in range(4):
        pc = chain_copy(pot)
        q, _, _ = nuts_chain(pc, np.zeros(2), 200, 400, seed=c, between=lambda q, rng, pc=pc: gibbs_update(pc, q, rng))
        chains.append(q)
    draws = np.stack(chains)                                      # (4, 400, 2)
    ess = np.array([float(az.ess(draws[..., i])) for i in range(2)])
    mu, sd = draws.reshape(-1, 2).mean(0), draws.reshape(-1, 2).std(0)
    # the grid: z over mean +- 6 sd; log posterior = -|z|^2 / 2 + sum of the segments' marginals
    axes = [np.linspace(m - 6 * s, m + 6 * s, 31) for m, s in zip(mu, sd)]
    logp = np.empty((31, 31))
    for i, a in enumerate(axes[0]):
        for j, b in enumerate(axes[1]):
            z = np.array([a, b])
            idm, kern = _parameters(pot, z)
            ll, _ = pot.lik.marginal_segment_ll(idm, kern, np.random.default_rng(7), samples=500)
            logp[i, j] = -0.5 * z @ z + ll.sum()
    p = np.exp(logp - logp.max())
    p /= p.sum()
    ref_mu = np.array([np.sum(p.sum(1) * axes[0]), np.sum(p.sum(0) * axes[1])])
    ref_sd = np.sqrt([np.sum(p.sum(1) * (axes[0] - ref_mu[0]) ** 2), np.sum(p.sum(0) * (axes[1] - ref_mu[1]) ** 2)])
    assert np.all(np.abs(mu - ref_mu) < 4.0 * ref_sd / np.sqrt(ess)), (mu, ref_mu, ref_sd, ess)
    np.testing.assert_allclose(sd, ref_sd, rtol=0.15)


def test_fit_bayes_runs_nuts_under_student_t_noise_with_its_loo():
    """The command's path: NUTS with the Gibbs weights, the pointwise marginal log-likelihood that PSIS-LOO reads,
    and the record of how it was sampled."""
    import arviz as az

    data = _data(n_pairs=4, duration=30)
    inf = InferenceSpec.from_dict({"method": "nuts", "nuts": {"chains": 2, "warmup": 40, "draws": 40, "workers": 1},
                                   "split": {"n_test": 0},
                                   "bayes": {"n_segments": 4, "segment_length": 20, "posterior_predictive_draws": 3,
                                             "prior_predictive": False}})
    spec = replace(_model("se", "multistate").spec)
    r = fit_bayes(spec, inf, data, seed=0, quiet=True)
    ll = r.idata.log_likelihood["avp"].values
    assert ll.shape[:2] == (2, 40) and np.isfinite(ll).all()
    with warnings.catch_warnings():          # ArviZ's Pareto-k notice on 4 segments of 80 draws: not the point here
        warnings.simplefilter("ignore", UserWarning)
        assert np.isfinite(az.loo(r.idata).elpd_loo)
    assert r.diagnostics["sampler"] == "lean" and r.diagnostics["noise_weights"] == "gibbs"
