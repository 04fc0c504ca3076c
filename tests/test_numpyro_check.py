"""An independent check of the pooled Bayesian IDM's posterior: the same model written again in NumPyro (JAX),
sampled by NumPyro's NUTS on the same segments, against the project's lean sampler, under both likelihoods.

Nothing is shared but the data and the numbers of the priors: the IDM, the kernels, the Gaussian likelihood
and the sampler are NumPyro's and JAX's own. Posterior means must agree within 0.2 posterior standard
deviations and the standard deviations within 15 %, for the white and Matérn-5/2 residuals. The SE residual
differs from the Matérn-5/2 only in the kernel's formula, which ``test_nuts.py`` checks exactly against the Pyro
model's potential and its gradient; a third run of both samplers (80 s on a 2-core machine) would add nothing.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch

# XLA on one thread: the suite runs two workers on two cores (beside a busy core the Matern-5/2 check took 89 s
# of CPU with XLA's and BLAS's default pools, 70 s on one thread each)
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
numpyro = pytest.importorskip("numpyro")
jax = pytest.importorskip("jax")

from bayes_cf.dynamics import IDMParams, Residual, simulate_truth  # noqa: E402
from bayes_cf.fitting.bayes import select_segments  # noqa: E402
from bayes_cf.fitting.nuts import nuts_chain  # noqa: E402
from bayes_cf.fitting.potentials import potential_for  # noqa: E402
from bayes_cf.model import CarFollowingModel  # noqa: E402
from bayes_cf.model.priors import Priors  # noqa: E402
from bayes_cf.specs import DEFAULT_PRIORS, ModelSpec  # noqa: E402

IDM = ("v0", "T", "s0", "a", "b")
KERNEL_SITES = {"white": ("sigma",), "se": ("lengthscale", "sigma", "sigma_0"),
                "matern52": ("lengthscale", "sigma", "sigma_0")}


def numpyro_model(s, dv, v, t, y, residual, white_nugget):
    import jax.numpy as jnp
    import numpyro.distributions as nd

    def lognormal(name):
        median, log_sd = DEFAULT_PRIORS[name]
        z = numpyro.sample(f"z_{name}", nd.Normal(0.0, 1.0))
        return numpyro.deterministic(name, median * jnp.exp(log_sd * z))

    v0, T, s0, a, b = (lognormal(n) for n in IDM)
    s_star = s0 + jnp.maximum(0.0, v * T + v * dv / (2.0 * jnp.sqrt(a * b)))
    mean = a * (1.0 - (v / v0) ** 4 - (s_star / s) ** 2)
    if residual == "white":
        sigma = lognormal("sigma")
        numpyro.sample("obs", nd.Normal(mean, jnp.sqrt(sigma ** 2 + white_nugget ** 2)).to_event(2), obs=y)
        return
    ell, sigma, sigma_0 = (lognormal(n) for n in ("lengthscale", "sigma", "sigma_0"))
    r = jnp.abs(t[:, None] - t[None, :])
    if residual == "se":
        K = sigma ** 2 * jnp.exp(-0.5 * (r / ell) ** 2)
    else:
        u = jnp.sqrt(5.0) * r / ell
        K = sigma ** 2 * (1.0 + u + u ** 2 / 3.0) * jnp.exp(-u)
    cov = K + sigma_0 ** 2 * jnp.eye(t.shape[0])
    numpyro.sample("obs", nd.MultivariateNormal(mean, covariance_matrix=cov).to_event(1), obs=y)


def _our_chain(pot, chain: int) -> np.ndarray:
    """One chain of the project's lean NUTS: 400 warm-up iterations, 1,000 draws (BLAS on one thread, as the
    sampler's own chains run)."""
    from threadpoolctl import threadpool_limits

    q0 = np.random.default_rng(chain).uniform(-0.5, 0.5, pot.dim)
    with threadpool_limits(limits=1, user_api="blas"):
        return nuts_chain(pot, q0, 400, 1000, seed=chain)[0]


@pytest.mark.slow
@pytest.mark.parametrize("residual", ["white", "matern52"])
def test_posterior_agrees_with_numpyro(residual):
    from numpyro.infer import MCMC, NUTS

    jax.config.update("jax_enable_x64", True)
    data = simulate_truth(n_pairs=16, duration=60, idm=IDMParams(v0=25.0, T=1.3, s0=2.5, a=1.2, b=1.8),
                          residual=Residual("se", 1.0, 0.25), nugget=0.1, seed=11)
    batch = select_segments(data, 0, 30, seed=0)
    torch.manual_seed(0)
    model = CarFollowingModel(ModelSpec.from_dict(dict(name="idm", mean="idm", residual=residual)), data.dt).eval()
    pot = potential_for(model, Priors(model.spec), batch)
    z = np.concatenate([_our_chain(pot, c) for c in range(2)])  # two chains, each seeded by its number
    sites = list(IDM) + list(KERNEL_SITES[residual])
    theta_ours = {n: DEFAULT_PRIORS[n][0] * np.exp(DEFAULT_PRIORS[n][1] * z[:, i]) for i, n in enumerate(sites)}

    x = batch.context[:, batch.warmup:].double().numpy()
    args = dict(s=x[..., 0], dv=x[..., 1], v=x[..., 2], t=batch.t[0].double().numpy(),
                y=batch.a.double().numpy(), residual=residual, white_nugget=float(model.spec.noise.sigma_0))
    mcmc = MCMC(NUTS(numpyro_model), num_warmup=500, num_samples=1500, num_chains=2, chain_method="vectorized",
                progress_bar=False)
    mcmc.run(jax.random.PRNGKey(0), **args)
    theirs = {n: np.asarray(v) for n, v in mcmc.get_samples().items() if n in sites}
    assert batch.n_segments * batch.length > 1000
    for n in sites:
        m1, m2 = theta_ours[n].mean(), theirs[n].mean()
        s1, s2 = theta_ours[n].std(), theirs[n].std()
        assert abs(m1 - m2) < 0.2 * s2, (n, m1, m2, s2)
        assert abs(s1 / s2 - 1.0) < 0.15, (n, s1, s2)
    assert math.isfinite(pot(z[-1])[0])


def numpyro_multistate(s, dv, v0_row, p0_row, t, y, dt):
    """The multi-state (a, v, p) model written out densely: ``3T x 3T`` covariance ``(c c^T) (x) K +
    diag(s_a^2, s_v^2, s_p^2) (x) I``, the SE residual, one-step means from the recorded state."""
    import jax.numpy as jnp
    import numpyro.distributions as nd

    def lognormal(name):
        median, log_sd = DEFAULT_PRIORS[name]
        z = numpyro.sample(f"z_{name}", nd.Normal(0.0, 1.0))
        return numpyro.deterministic(name, median * jnp.exp(log_sd * z))

    v0, T, s0, a, b = (lognormal(n) for n in IDM)
    ell, sigma, sa, sv, sp = (lognormal(n) for n in ("lengthscale", "sigma", "sigma_0", "sigma_v", "sigma_p"))
    s_star = s0 + jnp.maximum(0.0, v0_row * T + v0_row * dv / (2.0 * jnp.sqrt(a * b)))
    m = a * (1.0 - (v0_row / v0) ** 4 - (s_star / s) ** 2)
    loc = jnp.concatenate([m, v0_row + m * dt, p0_row + v0_row * dt + 0.5 * m * dt * dt], -1)
    c = jnp.array([1.0, dt, 0.5 * dt * dt])
    K = sigma ** 2 * jnp.exp(-0.5 * ((t[:, None] - t[None, :]) / ell) ** 2)
    n = t.shape[0]
    cov = jnp.kron(jnp.outer(c, c), K) + jnp.diag(jnp.repeat(jnp.array([sa, sv, sp]) ** 2, n))
    numpyro.sample("obs", nd.MultivariateNormal(loc, covariance_matrix=cov).to_event(1), obs=y)


@pytest.mark.slow
def test_multistate_posterior_agrees_with_numpyro():
    """The shipped IDM specs' likelihood: the project's closed form (the rank-one reduction, one ``T x T``
    Cholesky, hand-written gradient) under its lean NUTS against NumPyro's NUTS on the dense ``3T x 3T``
    density, on a truth with speed and position noise. Same tolerances as above."""
    from numpyro.infer import MCMC, NUTS

    jax.config.update("jax_enable_x64", True)
    data = simulate_truth(n_pairs=12, duration=60, idm=IDMParams(v0=25.0, T=1.3, s0=2.5, a=1.2, b=1.8),
                          residual=Residual("se", 1.0, 0.25), nugget=0.1, seed=12, speed_noise=0.02,
                          position_noise=0.02)
    batch = select_segments(data, 0, 11, seed=0)
    torch.manual_seed(0)
    spec = ModelSpec.from_dict(dict(name="idm-se", mean="idm", residual="se", likelihood="multistate"))
    model = CarFollowingModel(spec, data.dt).eval()
    pot = potential_for(model, Priors(model.spec), batch)
    z = np.concatenate([_our_chain(pot, c) for c in range(2)])
    sites = [name[2:] for name in pot.names]
    assert sites == list(IDM) + ["lengthscale", "sigma", "sigma_0", "sigma_v", "sigma_p"]
    theta_ours = {n: DEFAULT_PRIORS[n][0] * np.exp(DEFAULT_PRIORS[n][1] * z[:, i]) for i, n in enumerate(sites)}

    x = batch.context[:, batch.warmup:].double().numpy()[:, :-1]
    v, p = batch.v.double().numpy(), batch.p.double().numpy()
    y = model.observations(batch, "multistate").double().numpy()
    args = dict(s=x[..., 0], dv=x[..., 1], v0_row=v[:, :-1], p0_row=p[:, :-1], t=batch.t[0, :-1].double().numpy(),
                y=y.reshape(y.shape[0], -1), dt=float(data.dt))
    np.testing.assert_allclose(x[..., 2], v[:, :-1])        # the mean's speed input is the recorded speed
    mcmc = MCMC(NUTS(numpyro_multistate), num_warmup=500, num_samples=1500, num_chains=2, chain_method="vectorized",
                progress_bar=False)
    mcmc.run(jax.random.PRNGKey(0), **args)
    theirs = {n: np.asarray(v) for n, v in mcmc.get_samples().items() if n in sites}
    assert batch.n_segments * (batch.length - 1) > 1000
    for n in sites:
        m1, m2 = theta_ours[n].mean(), theirs[n].mean()
        s1, s2 = theta_ours[n].std(), theirs[n].std()
        assert abs(m1 - m2) < 0.2 * s2, (n, m1, m2, s2)
        assert abs(s1 / s2 - 1.0) < 0.15, (n, s1, s2)
