"""The Student-t observation noise: the weighted Gaussian against the dense density, the bound against the
exact marginal (importance sampling and quadrature over the weights), its limits and its gradient."""

import math

import pytest
import torch

from bayes_cf.likelihoods import MultiStateGaussian, BatchGaussian, state_coefficients
from bayes_cf.likelihoods.student_t import (BatchStudentT, MultiStateStudentT, noise_weights, student_t_bound,
                                            weighted_gaussian)

DT = 0.2
S = torch.tensor([0.1, 0.03, 0.02], dtype=torch.float64)


def _kernel(T, ell=0.6, sigma=0.3):
    t = torch.arange(T, dtype=torch.float64) * DT
    return sigma ** 2 * torch.exp(-0.5 * (t[:, None] - t[None]) ** 2 / ell ** 2)


def _draw(T, nu, gen, glitch=0.0):
    K = _kernel(T)
    c = state_coefficients(DT)
    f = torch.linalg.cholesky(K) @ torch.randn(T, dtype=torch.float64, generator=gen)
    torch.manual_seed(gen.initial_seed())                     # Gamma draws take the global stream
    lam = torch.distributions.Gamma(torch.tensor(nu / 2), torch.tensor(nu / 2)).sample((3, T)).double()
    x = c[:, None] * f + S[:, None] * torch.randn(3, T, dtype=torch.float64, generator=gen) / lam.sqrt()
    x[1, T // 2] += glitch
    return x, K, c


def _exact_by_sampling(x, K, c, s, nu, n=200_000, seed=0):
    """``log p(x)`` by averaging the dense Gaussian density over ``n`` prior draws of every weight."""
    R, T = x.shape
    torch.manual_seed(seed)
    lam = torch.distributions.Gamma(torch.tensor(nu / 2), torch.tensor(nu / 2)).sample((n, R, T)).double()
    dense = torch.kron(torch.outer(c, c), K) + torch.diag_embed((s[:, None] ** 2 / lam).reshape(n, -1))
    lp = torch.distributions.MultivariateNormal(torch.zeros(R * T, dtype=torch.float64), dense).log_prob(x.reshape(-1))
    m = lp.max()
    w = (lp - m).exp()
    return float(m + w.mean().log()), float(w.std() / w.mean() / math.sqrt(n))


def test_weighted_gaussian_is_the_dense_density():
    gen = torch.Generator().manual_seed(0)
    T = 7
    K, c = _kernel(T), state_coefficients(DT)
    var = torch.rand(2, 3, T, dtype=torch.float64, generator=gen) * 0.01 + 1e-3
    x = torch.randn(2, 3, T, dtype=torch.float64, generator=gen) * 0.1
    for b in range(2):
        dense = torch.kron(torch.outer(c, c), K) + torch.diag(var[b].reshape(-1))
        ref = torch.distributions.MultivariateNormal(torch.zeros(3 * T, dtype=torch.float64), dense)
        assert float(weighted_gaussian(x, K, var, c)[b]) == pytest.approx(float(ref.log_prob(x[b].reshape(-1))),
                                                                         rel=1e-10)


def test_many_degrees_of_freedom_give_the_gaussian_likelihood():
    gen = torch.Generator().manual_seed(1)
    x, K, c = _draw(9, 4.0, gen)
    gauss = MultiStateGaussian(torch.zeros(3, 9, dtype=torch.float64), K, S, DT).log_prob(x)
    t = MultiStateStudentT(torch.zeros(3, 9, dtype=torch.float64), K, S, DT, nu=1e8).log_prob(x)
    assert float(t) == pytest.approx(float(gauss), abs=1e-5)
    a = x[0]
    gauss_a = BatchGaussian(torch.zeros(9, dtype=torch.float64), K, 0.1).log_prob(a)
    t_a = BatchStudentT(torch.zeros(9, dtype=torch.float64), K, 0.1, nu=1e8).log_prob(a)
    assert float(t_a) == pytest.approx(float(gauss_a), abs=1e-5)


@pytest.mark.parametrize("glitch", [0.0, 0.3])
def test_bound_is_below_and_near_the_exact_marginal(glitch):
    """Against importance sampling over all 9 weights of a 3-step span: a lower bound, within 0.1 nats per
    observation of it, with and without a glitch of 10 noise scales."""
    gen = torch.Generator().manual_seed(2)
    x, K, c = _draw(3, 4.0, gen, glitch)
    exact, se = _exact_by_sampling(x, K, c, S, 4.0)
    bound = float(student_t_bound(x, K, S, c, 4.0, iterations=50))
    assert bound <= exact + 4 * se
    assert exact - bound < 0.1 * x.numel()


def test_one_step_bound_against_quadrature():
    """One acceleration, no residual to couple it: the weight's posterior is a Gamma, so the bound is the
    Student-t density itself, here by quadrature over the weight."""
    nu, s, k = 3.0, 0.2, 1e-10
    for a in (0.05, 0.4, 2.0):
        lam = torch.linspace(1e-6, 60.0, 600_001, dtype=torch.float64)
        prior = torch.distributions.Gamma(torch.tensor(nu / 2), torch.tensor(nu / 2)).log_prob(lam).double()
        dens = torch.distributions.Normal(0.0, (k + s * s / lam).sqrt()).log_prob(torch.tensor(a)) + prior
        exact = float(torch.logsumexp(dens, 0) + math.log(float(lam[1] - lam[0])))
        t = float(torch.distributions.StudentT(nu, 0.0, s).log_prob(torch.tensor(a, dtype=torch.float64)))
        bound = float(BatchStudentT(torch.zeros(1, dtype=torch.float64), torch.full((1, 1), k, dtype=torch.float64),
                                    s, nu, iterations=30).log_prob(torch.tensor([a], dtype=torch.float64)))
        assert exact == pytest.approx(t, abs=1e-3)
        assert bound == pytest.approx(t, abs=1e-6)


def test_weight_updates_never_lower_the_bound_and_downweight_a_glitch():
    gen = torch.Generator().manual_seed(3)
    x, K, c = _draw(40, 4.0, gen, glitch=0.4)
    values = [float(student_t_bound(x, K, S, c, 4.0, iterations=k)) for k in (1, 2, 3, 5, 10, 30)]
    assert all(b >= a - 1e-9 for a, b in zip(values, values[1:]))
    alpha, beta = noise_weights(x, K, S, c, 4.0, iterations=10)
    omega = alpha / beta
    assert float(omega[1, 20]) < 0.05 * float(omega[1].median())


def test_gradient_is_that_of_the_collapsed_bound():
    """With the weights at their optimum the held-weights gradient is the derivative of the bound itself
    (the envelope theorem), checked by central differences in every argument."""
    gen = torch.Generator().manual_seed(4)
    x, K, c = _draw(8, 4.0, gen, glitch=0.2)
    mu = torch.zeros(3, 8, dtype=torch.float64, requires_grad=True)
    s = S.clone().requires_grad_(True)
    nu = torch.tensor(4.0, dtype=torch.float64, requires_grad=True)
    ell = torch.tensor(0.6, dtype=torch.float64, requires_grad=True)

    def f(mu, s, nu, ell):
        t = torch.arange(8, dtype=torch.float64) * DT
        Kl = 0.09 * torch.exp(-0.5 * (t[:, None] - t[None]) ** 2 / ell ** 2)
        return student_t_bound(x - mu, Kl, s, c, nu, iterations=200)

    f(mu, s, nu, ell).backward()
    h = 1e-6
    for arg, idx in ((mu, (1, 4)), (mu, (0, 2)), (s, (1,)), (s, (2,)), (nu, ()), (ell, ())):
        args = [mu.detach().clone(), s.detach().clone(), nu.detach().clone(), ell.detach().clone()]
        i = [id(a) for a in (mu, s, nu, ell)].index(id(arg))
        up, dn = [a.clone() for a in args], [a.clone() for a in args]
        up[i][idx] += h
        dn[i][idx] -= h
        numeric = (float(f(*up)) - float(f(*dn))) / (2 * h)
        assert float(arg.grad[idx]) == pytest.approx(numeric, rel=1e-4, abs=1e-6)


def test_samples_have_student_t_noise():
    T = 4
    K = _kernel(T) * 1e-8
    d = MultiStateStudentT(torch.zeros(3, T, dtype=torch.float64), K, S, DT, nu=3.0)
    torch.manual_seed(0)
    x = d.sample((40_000,))
    kurt_excess = float(((x[:, 2] / S[2]) ** 4).mean() / ((x[:, 2] / S[2]) ** 2).mean() ** 2 - 3)
    assert kurt_excess > 5   # Gaussian: 0; Student-t with 3 degrees of freedom: infinite
    q = torch.quantile((x[:, 1] / S[1]).reshape(-1), torch.tensor([0.9, 0.99], dtype=torch.float64))
    from scipy.stats import t as student

    assert q.numpy() == pytest.approx(student.ppf([0.9, 0.99], 3.0), rel=0.05)


def test_nonpositive_or_batched_nu_is_refused():
    with pytest.raises(ValueError, match="nu must be positive"):
        BatchStudentT(torch.zeros(3, dtype=torch.float64), _kernel(3), 0.1, nu=0.0)
    with pytest.raises(ValueError, match="one number"):
        MultiStateStudentT(torch.zeros(3, 3, dtype=torch.float64), _kernel(3), S, DT, nu=torch.tensor([3.0, 4.0]))
