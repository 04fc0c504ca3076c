"""The likelihoods against dense Gaussians, and the conditioning against the textbook formula."""


import numpy as np
import pyro
import pytest
import torch
from torch.distributions import MultivariateNormal

from bayes_cf import settings
from bayes_cf.errors import NumericalError
from bayes_cf.kernels import GibbsKernel, make_residual
from bayes_cf.likelihoods import BatchGaussian, MultiStateGaussian, SlidingConditioner, predict_next
from bayes_cf.likelihoods.multi_state_gaussian import state_coefficients
from bayes_cf.linalg import JitterWarning, psd_cholesky

D = torch.float64


def _gibbs_K(batch, T, seed=0, dt=0.2):
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(T, dtype=D) * dt
    l = 0.4 + 1.5 * torch.rand(*batch, T, generator=g, dtype=D)
    s = 0.1 + 0.4 * torch.rand(*batch, T, generator=g, dtype=D)
    return torch.stack([t.expand(*batch, T), l, s], -1)


def test_batch_gaussian_matches_dense_mvn():
    x = _gibbs_K((4,), 30)
    K = GibbsKernel()(x).to_dense()
    loc = torch.randn(4, 30, dtype=D)
    a = torch.randn(4, 30, dtype=D)
    s0 = torch.tensor(0.07, dtype=D)
    ours = BatchGaussian(loc, K, s0).log_prob(a)
    ref = MultivariateNormal(loc, K + s0 ** 2 * torch.eye(30, dtype=D)).log_prob(a)
    assert ours.shape == (4,)
    assert torch.allclose(ours, ref, rtol=1e-12)


def test_batch_gaussian_rsample_moments_and_pyro_site():
    K = make_residual("se", 1.0, 0.3).forward(torch.arange(6, dtype=D)[:, None] * 0.2)
    d = BatchGaussian(torch.zeros(6, dtype=D), K, 0.05)
    torch.manual_seed(0)
    x = d.rsample((20000,))
    emp = x.T @ x / 20000
    assert torch.allclose(emp, K + 0.0025 * torch.eye(6, dtype=D), atol=4e-3)

    def model(obs):
        return pyro.sample("a", BatchGaussian(torch.zeros(2, 6, dtype=D), K, 0.05).to_event(1), obs=obs)

    tr = pyro.poutine.trace(model).get_trace(x[:2])
    tr.compute_log_prob()
    assert tr.nodes["a"]["log_prob"].shape == ()


@pytest.mark.parametrize("T,dt,noise", [(5, 0.2, (0.05, 0.02, 0.01)), (40, 0.1, (0.3, 0.1, 0.5)),
                                         (64, 0.2, (0.01, 0.001, 0.002)), (17, 0.04, (1.0, 1.0, 1.0))])
@pytest.mark.parametrize("kernel", ["gibbs", "se", "white"])
def test_multi_state_matches_dense_3t_gaussian(T, dt, noise, kernel):
    torch.manual_seed(T)
    if kernel == "gibbs":
        x = _gibbs_K((3,), T, seed=T, dt=dt)
        l, s = x[..., 1].clone().requires_grad_(), x[..., 2].clone().requires_grad_()
        K = GibbsKernel()(torch.stack([x[..., 0], l, s], -1)).to_dense()
        params = (l, s)
    else:
        l = torch.tensor([0.9, 1.2, 0.5], dtype=D, requires_grad=True)
        s = torch.tensor([0.3, 0.2, 0.4], dtype=D, requires_grad=True)
        t = (torch.arange(T, dtype=D) * dt)[:, None]
        K = make_residual(kernel).forward(t, t, lengthscale=l, sigma=s)
        params = (l, s)
    sd = torch.tensor(noise, dtype=D, requires_grad=True)
    loc = torch.randn(3, 3, T, dtype=D, requires_grad=True)
    y = torch.randn(3, 3, T, dtype=D)
    ours = MultiStateGaussian(loc, K, sd, dt).log_prob(y)
    c = state_coefficients(dt)
    S = torch.kron((c[:, None] * c[None, :]), torch.ones(1, 1, dtype=D)).reshape(3, 3)
    dense = torch.stack([torch.kron(S, K[i]) + torch.kron(torch.diag(sd ** 2), torch.eye(T, dtype=D))
                         for i in range(3)])
    ref = MultivariateNormal(loc.reshape(3, 3 * T), dense).log_prob(y.reshape(3, 3 * T))
    assert ours.shape == (3,)
    assert ((ours - ref).abs() / ref.abs()).max() < 1e-10
    g1 = torch.autograd.grad(ours.sum(), (loc, sd) + params, retain_graph=True, allow_unused=True)
    g2 = torch.autograd.grad(ref.sum(), (loc, sd) + params, allow_unused=True)
    for a, b in zip(g1, g2):
        if b is None:  # the white kernel does not use its lengthscale
            assert a is None or not a.any()
            continue
        assert ((a - b).abs().max() / b.abs().max().clamp_min(1e-300)) < 1e-10


def test_multi_state_rsample_covariance():
    T, dt = 5, 0.2
    K = make_residual("se", 1.0, 0.4).forward(torch.arange(T, dtype=D)[:, None] * dt)
    sd = torch.tensor([0.05, 0.03, 0.02], dtype=D)
    d = MultiStateGaussian(torch.zeros(3, T, dtype=D), K, sd, dt)
    torch.manual_seed(1)
    x = d.rsample((40000,)).reshape(40000, 3 * T)
    c = state_coefficients(dt)
    dense = torch.kron(c[:, None] * c[None, :], K) + torch.kron(torch.diag(sd ** 2), torch.eye(T, dtype=D))
    assert torch.allclose(x.T @ x / 40000, dense, atol=5e-3)


def test_jitter_escalates_with_a_warning_and_then_fails_clearly():
    t = torch.arange(60, dtype=D)[:, None] * 0.2
    K = make_residual("se", 3.0, 1.0).forward(t)       # numerically singular
    with pytest.warns(JitterWarning, match="added jitter"):
        psd_cholesky(K.expand(3, 60, 60).clone(), "test")
    bad = torch.eye(4, dtype=D).expand(3, 4, 4).clone()
    bad[1, 0, 0] = -1.0
    with settings.cholesky_max_tries(2), pytest.raises(NumericalError, match=r"segment 1 .*smallest eigenvalue -1"):
        psd_cholesky(bad, "test")
    with pytest.raises(NumericalError, match="nan"):
        BatchGaussian(torch.zeros(4, dtype=D), torch.eye(4, dtype=D), 0.1).log_prob(torch.tensor([0, float("nan"), 0, 0], dtype=D))


def test_settings_are_scoped():
    assert settings.cholesky_jitter.value() == 1e-10
    with settings.cholesky_jitter(1e-6):
        assert settings.cholesky_jitter.value() == 1e-6
    assert settings.cholesky_jitter.value() == 1e-10
    with pytest.raises(ValueError):
        settings.cholesky_jitter(-1.0).__enter__()


def _textbook(K_joint, r, s0):
    H = K_joint.shape[-1] - 1
    Khh = K_joint[..., :H, :H] + s0 ** 2 * torch.eye(H, dtype=D)
    ks = K_joint[..., H, :H]
    sol = torch.linalg.solve(Khh, torch.stack([r, ks], -1))
    return (ks * sol[..., 0]).sum(-1), K_joint[..., H, H] - (ks * sol[..., 1]).sum(-1)


@pytest.mark.parametrize("name", ["gibbs", "se", "matern52", "white", "se-network"])
def test_predict_next_matches_textbook(name):
    N, H = 6, 12
    x = _gibbs_K((N,), H + 1, seed=3)
    kp = {}
    if name == "gibbs":
        k, xx = make_residual("gibbs"), x
    elif name == "se-network":              # the batch means of a network's l, sigma over the window
        k, xx = make_residual("se"), x[..., :1]
        kp = {"lengthscale": x[..., 1].mean(-1), "sigma": x[..., 2].mean(-1)}
    else:
        k = make_residual(name, lengthscale=0.9, sigma=0.3)
        xx = x[..., :1]
    r = torch.randn(N, H, dtype=D) * 0.2
    mean, var = predict_next(k, xx[:, :H], r, xx[:, H:], 0.05, **kp)
    m2, v2 = _textbook(k.forward(xx, **kp).detach(), r, 0.05)
    assert torch.allclose(mean, m2, atol=1e-12) and torch.allclose(var, v2, atol=1e-12)
    if name == "white":
        assert torch.allclose(mean, torch.zeros_like(mean)) and torch.allclose(var, torch.full_like(var, 0.09))


@pytest.mark.parametrize("rule", ["exact", "paper"])
@pytest.mark.parametrize("name", ["gibbs", "se", "matern52", "white"])
def test_sliding_conditioner_agrees_with_scratch(name, rule):
    """Mixed noise: sigma_0^2 on the recorded slots, the jitter (exact) or sigma_0^2 (paper) on pushed ones."""
    from bayes_cf import settings

    N, H, steps = 5, 15, 40
    x = _gibbs_K((N,), H + steps, seed=4)
    if name == "gibbs":
        k, xx = make_residual("gibbs"), x
    else:
        k = make_residual(name, lengthscale=0.9, sigma=0.3)
        xx = x[:1, :, :1]                      # one shared time grid for all rollouts
    r = torch.randn(N, H + steps, dtype=D) * 0.2
    z = torch.randn(N, steps, dtype=D)
    tol = 1e-10 if rule == "paper" else 1e-4
    cond = SlidingConditioner(k, xx[:, :H], r[:, :H], 0.05, conditioning=rule)
    with torch.no_grad():
        prior = k.forward(xx, xx, diag=True).expand(N, H + steps)
    pushed = 0.05 ** 2 if rule == "paper" else settings.simulation_jitter.value() * prior
    noise = torch.where(torch.arange(H + steps) < H, torch.full_like(prior, 0.05 ** 2), pushed)
    for i in range(steps):
        xn = xx[:, H + i:H + i + 1]
        m1, v1 = cond.predict(xn)
        m2, v2 = predict_next(k, xx[:, i:H + i], r[:, i:H + i], xn, noise_var=noise[:, i:H + i])
        # near-noise-free slots make the window ill-conditioned (condition numbers ~6e7): the two ways agree to
        # ~1e-8 of 0.09 on one machine and to 7e-6 on another (its BLAS rounds otherwise); that is round-off,
        # not drift (refactoring every 5 pushes leaves it as large), and a wrong update would be off by ~1e-2
        assert torch.allclose(m1, m2, atol=tol) and torch.allclose(v1, v2, atol=tol), i
        r[:, H + i] = m1 + v1.sqrt() * z[:, i]   # what a rollout pushes: a draw of the process
        cond.push(xn, r[:, H + i])
    if name != "gibbs":
        assert cond.P.shape[0] == 1            # stayed shared



def _walking_scales_window(refresh, N=16, H=10, steps=1000):
    """Push ``steps`` draws into a Gibbs window whose l(t), sigma(t) random-walk (as a network's heads do along
    a simulated path, from 0.08 to 2.7 s and 0.37 to 13 m/s^2); the largest relative error of the window's
    inverse against a from-scratch one, checked every 100 pushes between refreshes."""
    from bayes_cf.likelihoods import unobserved_variance

    k = make_residual("gibbs")
    g = torch.Generator().manual_seed(0)
    walk = torch.zeros(N, 2, dtype=D)
    lo, hi = torch.tensor([-2.5, -1.0], dtype=D), torch.tensor([1.0, 2.6], dtype=D)

    def inputs(i):
        nonlocal walk
        walk = torch.minimum(torch.maximum(walk + torch.randn(N, 2, generator=g, dtype=D) * torch.tensor(
            [0.05, 0.1], dtype=D), lo), hi)
        return torch.cat([torch.full((N, 1), i * 0.2, dtype=D), walk.exp()], -1)[:, None]

    X = torch.cat([inputs(i) for i in range(-H, 0)], 1)
    worst = 0.0
    with torch.no_grad():
        cond = SlidingConditioner(k, X, torch.zeros(N, H, dtype=D), 0.1, refresh=refresh,
                                  history_var=unobserved_variance(k.forward(X, X, diag=True)))
        for i in range(steps):
            xn = inputs(i)
            m, v = cond.predict(xn)
            cond.push(xn, m + v.sqrt() * torch.randn(N, generator=g, dtype=D))
            if i % 100 == 94:   # mid-way between refreshes
                worst = max(worst, cond.inverse_error())
    return worst


def test_refreshing_keeps_a_long_sliding_window_exact():
    """On an ill-conditioned window (condition numbers ~1e7) the rank-one updates drift over a thousand
    pushes to a relative error of percents; refactored every ``H`` pushes it stays under 1e-3."""
    assert _walking_scales_window(refresh=None) > 1e-2
    assert _walking_scales_window(refresh=10) < 1e-3


def test_paper_rule_is_the_nugget_on_every_slot():
    """conditioning="paper" is exactly the old rule: scratch conditioning with sigma_0 on every slot."""
    N, H, steps = 3, 10, 25
    k = make_residual("se", lengthscale=0.8, sigma=0.3)
    t = (torch.arange(H + steps, dtype=D) * 0.2)[None, :, None]
    r = torch.randn(N, H + steps, dtype=D, generator=torch.Generator().manual_seed(1)) * 0.2
    cond = SlidingConditioner(k, t[:, :H], r[:, :H], 0.1, conditioning="paper")
    for i in range(steps):
        m1, v1 = cond.predict(t[:, H + i:H + i + 1])
        m2, v2 = predict_next(k, t[:, i:H + i], r[:, i:H + i], t[:, H + i:H + i + 1], 0.1)
        assert torch.allclose(m1, m2, atol=1e-10) and torch.allclose(v1, v2, atol=1e-10)
        cond.push(t[:, H + i:H + i + 1], r[:, H + i])


@pytest.mark.parametrize("kind", ["se", "matern52", "gibbs"])
def test_simulated_residuals_have_the_kernels_sd_and_autocorrelation(kind):
    """Draws of the exact rule, chained through the sliding window, are draws of the fitted process:
    marginal sd and autocorrelation at lags 1, 5, 10 within Monte Carlo error (the paper's rule
    under-disperses them)."""
    from bayes_cf.likelihoods import unobserved_variance

    N, H, steps, dt, ell, sig = 1500, 15, 160, 0.2, 0.8, 0.3
    g = torch.Generator().manual_seed(11)
    t = (torch.arange(-H, steps, dtype=D) * dt)[None, :, None]
    if kind == "gibbs":                      # constant l, sigma: the process is stationary and equals SE
        k = make_residual("gibbs")
        x = torch.cat([t.expand(N, -1, -1), torch.full((N, H + steps, 1), ell, dtype=D),
                       torch.full((N, H + steps, 1), sig, dtype=D)], -1)
        ref = make_residual("se", lengthscale=ell, sigma=sig)
    else:
        k = make_residual(kind, lengthscale=ell, sigma=sig)
        x, ref = t, k
    out = {}
    for rule in ("exact", "paper"):
        cond = SlidingConditioner(k, x[:, :H], torch.zeros(N, H, dtype=D), 0.1, conditioning=rule,
                                  history_var=unobserved_variance(sig ** 2) * torch.ones(N, H, dtype=D))
        draws = []
        with torch.no_grad():
            for i in range(steps):
                xn = x[:, H + i:H + i + 1]
                m, v = cond.predict(xn)
                d = m + v.sqrt() * torch.randn(N, generator=g, dtype=D)
                cond.push(xn, d)
                draws.append(d)
        out[rule] = torch.stack(draws, 1)[:, 40:]
    X = out["exact"]
    lags = (1, 5, 10)
    with torch.no_grad():
        z = torch.zeros(1, 1, 1, dtype=D)
        true_acf = [float(ref.forward(z, torch.full((1, 1, 1), L * dt, dtype=D)).squeeze()) / sig ** 2 for L in lags]
    # rollouts are independent: the sd over rollouts of a per-rollout statistic gives its Monte Carlo error
    sd_r = X.pow(2).mean(1).sqrt()
    assert abs(float(sd_r.mean()) - sig) < 4 * float(sd_r.std()) / N ** 0.5 + 0.005
    for L, rho in zip(lags, true_acf):
        per = (X[:, :-L] * X[:, L:]).mean(1) / sig ** 2
        assert abs(float(per.mean()) - rho) < 4 * float(per.std()) / N ** 0.5 + 0.01, (L, float(per.mean()), rho)
    assert float(out["paper"].std()) < 0.85 * sig          # the literal rule is under-dispersed


def test_gaussian_core_gradients():
    from bayes_cf.linalg import gaussian_core
    g = torch.Generator().manual_seed(0)
    A = torch.randn(2, 5, 5, generator=g, dtype=D)
    C = (A @ A.mT + 5 * torch.eye(5, dtype=D)).requires_grad_()
    r = torch.randn(2, 5, generator=g, dtype=D, requires_grad=True)
    assert torch.autograd.gradcheck(lambda C, r: gaussian_core(0.5 * (C + C.mT), r), (C, r))


def test_batch_gaussian_gradients_match_dense():
    x = _gibbs_K((3,), 25, seed=2)
    l = x[..., 1].clone().requires_grad_()
    s0 = torch.tensor(0.06, dtype=D, requires_grad=True)
    g = torch.Generator().manual_seed(2)  # its own numbers: the result must not depend on the tests run before
    loc = torch.randn(3, 25, dtype=D, generator=g).requires_grad_()
    a = torch.randn(3, 25, dtype=D, generator=g)
    K = GibbsKernel()(torch.stack([x[..., 0], l, x[..., 2]], -1)).to_dense()
    ours = BatchGaussian(loc, K, s0).log_prob(a).sum()
    ref = MultivariateNormal(loc, K + s0 ** 2 * torch.eye(25, dtype=D)).log_prob(a).sum()
    g1 = torch.autograd.grad(ours, (l, s0, loc), retain_graph=True)
    g2 = torch.autograd.grad(ref, (l, s0, loc))
    for u, v in zip(g1, g2):
        assert torch.allclose(u, v, rtol=1e-10, atol=1e-12)


def test_exact_kinematics_finds_the_relation_that_leaves_the_multi_state_noise_unbounded():
    """The two combinations of the rows that carry noise only (the speed's Euler residual from the recorded
    accelerations, the position's trapezoid residual from the speeds): zero in the data is found and named
    with the noise terms that carry it; records with noise on both pass."""
    from bayes_cf.likelihoods import exact_kinematics

    rng = np.random.default_rng(0)
    dt, n = 0.2, 300
    a = rng.normal(0, 0.5, n)
    v = 10 + np.cumsum(a) * dt + rng.normal(0, 0.02, n)             # speeds not the integral of a
    trapz = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])
    found = exact_kinematics([(a, v, trapz)], dt)
    assert found["relation"].startswith("the positions are the trapezoid") and found["terms"] == ["sigma_v", "sigma_p"]
    assert found["rms"] < 1e-9
    v_euler = 10 + np.concatenate([[0.0], np.cumsum(a[:-1] * dt)])    # speeds from the recorded accelerations
    p_noisy = np.concatenate([[0.0], np.cumsum(v_euler[:-1] * dt)]) + rng.normal(0, 0.02, n)
    found = exact_kinematics([(a, v_euler, p_noisy)], dt)
    assert found["relation"].startswith("the speeds are the Euler") and found["terms"] == ["sigma_0", "sigma_v"]
    assert exact_kinematics([(a, v, trapz + rng.normal(0, 0.02, n))], dt) is None
    assert exact_kinematics([], dt) is None
