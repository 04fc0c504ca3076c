r"""Student-t observation noise as a Gaussian scale mixture: ``T x T`` Choleskys per span, never ``3T x 3T``.

Each observation noise term (a row ``i`` of the likelihood at step ``t``: the acceleration's nugget, and under
the multi-state likelihood the speed's and position's noise) is ``s_i e / sqrt(lambda_it)`` with ``e ~ N(0, 1)``
and a precision weight ``lambda_it ~ Gamma(nu/2, rate nu/2)``: marginally a Student-t of ``nu`` degrees of
freedom and scale ``s_i``. Given the weights the likelihood is the Gaussian one with per-step noise variances
``s_i^2 / lambda_it``, and its rank-one reduction still holds with per-step ``g_t = sum_i c_i^2 lambda_it / s_i^2``
and ``M = K + diag(1 / g_t)``.

The marginal over the weights has no closed form (the residual ``f`` couples the steps). This module scores
the collapsed mean-field bound, a lower bound of ``log p(r)`` that is tight where the posterior of the weights
given the data is nearly independent of ``f``'s:

.. math::

    \mathcal L(q) = \log \mathcal N\bigl(r;\ 0,\ (c c^\top) \otimes K + \operatorname{diag}(s_i^2/\omega_{it})\bigr)
        + \sum_{it} \tfrac12 \bigl(\mathbb E_q \log\lambda_{it} - \log \omega_{it}\bigr)
        - \sum_{it} \mathrm{KL}\bigl(q(\lambda_{it})\,\Vert\,\mathrm{Gamma}(\nu/2, \nu/2)\bigr),

with ``q(lambda_it) = Gamma(alpha, beta_it)``, ``omega = E_q lambda = alpha / beta`` and the residual's Gaussian
posterior given those weights optimised out (the first term). Coordinate ascent gives ``q`` in closed form:
``alpha = (nu + 1) / 2`` and ``beta_it = nu / 2 + E[e_it^2] / (2 s_i^2)``, where ``e_it = r_it - c_i f_t`` is the
noise given the data under the residual's posterior (its mean and variance from the same Cholesky). Each
evaluation starts from ``omega = 1`` and runs ``iterations`` such updates without gradients; the bound's
gradient with ``q`` held is then the gradient of the bound at its optimum in ``q`` (the envelope theorem), so a
MAP fit is variational EM: a closed-form update of the weights, then a gradient step of the parameters. One
evaluation costs ``iterations + 1`` Choleskys of ``T x T`` matrices and ``iterations`` triangular inverses (the
variances of the residual's posterior), against one Cholesky for Gaussian noise: an epoch of a MAP fit of the
IDM takes four to seven times as long (measured: 4.4 times on two hours of synthetic truth, about 7 on
``fhwa-hv``; the bound changes by about 1e-9 between 10 and 30 iterations). SVI takes the bound as its
likelihood term, which keeps its ELBO a lower bound of the evidence. NUTS samples the weights
themselves by Gibbs steps between its transitions, exactly (:mod:`bayes_cf.fitting.student_t_gibbs`).

:func:`student_t_bound` is the computation; :class:`MultiStateStudentT` and :class:`BatchStudentT` are the two
likelihoods' distributions, whose ``log_prob`` is the bound and whose samples draw the weights.
"""

from __future__ import annotations

import math

import torch
from linear_operator import LinearOperator
from pyro.distributions import TorchDistribution
from torch.distributions import constraints

from bayes_cf.linalg import check_finite, gaussian_core, psd_cholesky
from bayes_cf.likelihoods.multi_state_gaussian import state_coefficients

__all__ = ["BatchStudentT", "MultiStateStudentT", "noise_weights", "student_t_bound",
           "weighted_gaussian"]

_LOG_2PI = math.log(2.0 * math.pi)


def _reduction(r, K, prec, c):
    """The rank-one reduction with per-step noise precisions ``prec`` ``(..., R, T)``: ``(g, u, M)`` with
    ``g_t = sum_i c_i^2 prec_it``, ``u = w / g`` (``w_t = sum_i c_i prec_it r_it``) and ``M = K + diag(1/g)``."""
    c_ = c[:, None]
    g = (c_.square() * prec).sum(-2)                                  # (..., T)
    u = (c_ * prec * r).sum(-2) / g
    M = K.expand(*torch.broadcast_shapes(K.shape[:-2], g.shape[:-1]), *K.shape[-2:]).clone()
    M.diagonal(dim1=-2, dim2=-1).add_(g.reciprocal())
    return g, u, M


def _moments(r, K, s2, omega, c):
    """``E[e^2]`` of each noise term under the residual's Gaussian posterior given the weights ``omega``."""
    g, u, M = _reduction(r, K, omega / s2[..., :, None], c)
    L = psd_cholesky(M, "K + diag(1/g)")
    Minv_u = torch.cholesky_solve(u.unsqueeze(-1), L).squeeze(-1)
    eye = torch.eye(L.shape[-1], dtype=L.dtype, device=L.device)
    Linv = torch.linalg.solve_triangular(L, eye.expand_as(L), upper=False)
    diag_Minv = Linv.square().sum(-2)
    mean = u - Minv_u / g                                             # E[f | r]
    var = (1.0 - diag_Minv / g) / g                                   # Var[f_t | r]
    c_ = c[:, None]
    return (r - c_ * mean.unsqueeze(-2)).square() + c_.square() * var.unsqueeze(-2)


def noise_weights(r, K, s, c, nu, iterations: int = 10):
    """The variational weights' rates ``beta`` ``(..., R, T)`` and ``alpha``, by ``iterations`` coordinate-ascent
    updates from ``omega = 1`` (no gradients). ``r``: residual rows ``(..., R, T)``; ``K``: ``(..., T, T)``;
    ``s``: noise scales ``(..., R)``; ``c``: ``(R,)`` how the residual enters each row; ``nu``: degrees of freedom."""
    with torch.no_grad():
        r, K, s = r.detach(), K.detach(), s.detach()
        nu = torch.as_tensor(nu, dtype=r.dtype, device=r.device).detach()
        s2 = s.square()
        alpha = (nu + 1.0) / 2.0
        omega = torch.ones_like(r)
        nu_b = nu[..., None, None] if nu.dim() else nu
        beta = None
        for _ in range(max(1, int(iterations))):
            e2 = _moments(r, K, s2, omega, c)
            beta = nu_b / 2.0 + e2 / (2.0 * s2[..., :, None])
            omega = (alpha[..., None, None] if alpha.dim() else alpha) / beta
        return alpha, beta


def _gamma_kl(alpha, beta, a0, b0):
    """``KL(Gamma(alpha, rate beta) || Gamma(a0, rate b0))``."""
    return ((alpha - a0) * torch.digamma(alpha) - torch.lgamma(alpha) + torch.lgamma(a0)
            + a0 * (beta.log() - b0.log()) + alpha * (b0 - beta) / beta)


def weighted_gaussian(r, K, var, c):
    """``log N(r; 0, (c c^T) (x) K + diag(var))`` ``(...,)`` for rows ``r`` ``(..., R, T)`` with per-step noise
    variances ``var`` ``(..., R, T)``: the rank-one reduction with per-step ``g_t`` (one ``T x T`` Cholesky)."""
    prec = var.reciprocal()
    g, u, M = _reduction(r, K, prec, c)
    w = g * u
    R, T = r.shape[-2], r.shape[-1]
    return (-0.5 * (R * T * _LOG_2PI - prec.log().sum((-2, -1)) + g.log().sum(-1)
                    + (prec * r.square()).sum((-2, -1)) - (w * u).sum(-1))
            + gaussian_core(M, u, "K + diag(1/g)"))


def student_t_bound(r, K, s, c, nu, iterations: int = 10):
    """The collapsed bound of the module's text, ``(...,)``, differentiable in ``r``, ``K``, ``s`` and ``nu``.

    ``r``: ``(..., R, T)`` the observations less their means; ``K``: ``(..., T, T)`` the residual's covariance;
    ``s``: ``(..., R)`` the noise scales; ``c``: ``(R,)``; ``nu > 0``; ``iterations``: weight updates.
    """
    alpha, beta = noise_weights(r, K, s, c, nu, iterations)
    nu = torch.as_tensor(nu, dtype=r.dtype, device=r.device)
    nu_b = nu[..., None, None] if nu.dim() else nu
    alpha_b = (alpha[..., None, None] if alpha.dim() else alpha).expand_as(beta)
    omega = alpha_b / beta                                            # held: the envelope theorem
    gauss = weighted_gaussian(r, K, s.square()[..., :, None] / omega, c)
    e_log = torch.digamma(alpha_b) - beta.log()
    half = (nu_b / 2.0).expand_as(beta)
    kl = _gamma_kl(alpha_b, beta, half, half)
    return gauss + (0.5 * (e_log - omega.log()) - kl).sum((-2, -1))


def _check_nu(nu, dtype, device):
    nu = torch.as_tensor(nu, dtype=dtype, device=device)
    if nu.dim():
        raise ValueError(f"the Student-t's degrees of freedom nu must be one number, got shape {tuple(nu.shape)}")
    if not bool((nu > 0).all()):
        raise ValueError(f"the Student-t's degrees of freedom nu must be positive, got {nu}")
    return nu


def _draw_noise(shape, scale, nu, dtype, device):
    """Student-t draws ``scale * e / sqrt(lambda)`` of ``shape``, ``lambda ~ Gamma(nu/2, nu/2)``."""
    lam = torch.distributions.Gamma(nu / 2.0, nu / 2.0).sample(shape)
    return scale * torch.randn(shape, dtype=dtype, device=device) / lam.sqrt()


class _ScaleMixture(TorchDistribution):
    """What the two Student-t likelihoods share: ``log_prob`` (the bound) and ``weights`` from their rows
    (``_rows(value)`` gives ``(r, s, c)``); ``self.K``, ``self.nu``, ``self.iterations`` and ``self.loc``."""

    has_rsample = False

    def log_prob(self, value):
        r, s, c = self._rows(value)
        return student_t_bound(r, self.K, s, c, self.nu, self.iterations)

    def weights(self, value) -> torch.Tensor:
        """``(..., R, T)`` the noise weights ``E_q lambda`` given ``value``, one row per likelihood row (3
        multi-state, 1 acceleration-only): near 1 for an ordinary step, near 0 for a step the likelihood treats
        as a glitch."""
        r, s, c = self._rows(value)
        alpha, beta = noise_weights(r, self.K, s, c, self.nu, self.iterations)
        return alpha / beta

    @property
    def mean(self):
        return self.loc


class MultiStateStudentT(_ScaleMixture):
    """The multi-state (a, v, p) likelihood of :class:`~bayes_cf.likelihoods.MultiStateGaussian` with
    Student-t noise of ``nu`` degrees of freedom and scales ``noise_std`` on each row; ``log_prob`` is the
    module's bound (``iterations`` weight updates)."""

    arg_constraints = {"noise_std": constraints.positive}
    support = constraints.independent(constraints.real, 2)

    def __init__(self, loc, K, noise_std, dt, nu, iterations: int = 10, validate_args=None):
        noise_std = torch.as_tensor(noise_std, dtype=loc.dtype, device=loc.device)
        if loc.shape[-2] != 3 or noise_std.shape[-1] != 3:
            raise ValueError("loc must be (..., 3, T) and noise_std (..., 3), in the order (a, v, p)")
        if isinstance(K, LinearOperator):
            K = K.to_dense()
        T = loc.shape[-1]
        batch_shape = torch.broadcast_shapes(loc.shape[:-2], K.shape[:-2], noise_std.shape[:-1])
        self.loc = loc.expand(*batch_shape, 3, T)
        self.K = K.expand(*batch_shape, T, T)
        self.noise_std = noise_std.expand(*batch_shape, 3)
        self.dt, self.iterations = float(dt), int(iterations)
        self.nu = _check_nu(nu, loc.dtype, loc.device)
        super().__init__(batch_shape, torch.Size([3, T]), validate_args=validate_args)

    def _rows(self, value):
        """``(r, s, c)`` of :func:`student_t_bound`: the three rows less their means, their scales, ``c``."""
        check_finite("MultiStateStudentT", value, self.loc, self.K, self.noise_std)
        return value - self.loc, self.noise_std, state_coefficients(self.dt, self.loc.dtype, self.loc.device)

    def sample(self, sample_shape=torch.Size()):
        with torch.no_grad():
            shape = self._extended_shape(sample_shape)
            T = self.loc.shape[-1]
            c = state_coefficients(self.dt, self.loc.dtype, self.loc.device)
            LK = psd_cholesky(self.K, "K")
            eps = torch.randn(shape[:-2] + (T, 1), dtype=self.loc.dtype, device=self.loc.device)
            delta = (LK @ eps).squeeze(-1)
            noise = _draw_noise(shape, self.noise_std[..., :, None], self.nu, self.loc.dtype, self.loc.device)
            return self.loc + c[:, None] * delta.unsqueeze(-2) + noise

    def expand(self, batch_shape, _instance=None):
        batch_shape = torch.Size(batch_shape)
        return MultiStateStudentT(self.loc.expand(*batch_shape, 3, -1), self.K.expand(*batch_shape, -1, -1),
                                  self.noise_std.expand(*batch_shape, 3), self.dt, self.nu, self.iterations)


class BatchStudentT(_ScaleMixture):
    """The acceleration-only likelihood of :class:`~bayes_cf.likelihoods.BatchGaussian` with a Student-t
    nugget of ``nu`` degrees of freedom and scale ``sigma_0``; ``log_prob`` is the module's bound."""

    arg_constraints = {"loc": constraints.real_vector, "sigma_0": constraints.positive}
    support = constraints.real_vector

    def __init__(self, loc, K, sigma_0, nu, iterations: int = 10, validate_args=None):
        sigma_0 = torch.as_tensor(sigma_0, dtype=loc.dtype, device=loc.device)
        if isinstance(K, LinearOperator):
            K = K.to_dense()
        T = loc.shape[-1]
        batch_shape = torch.broadcast_shapes(loc.shape[:-1], K.shape[:-2], sigma_0.shape)
        self.loc = loc.expand(*batch_shape, T)
        self.K = K.expand(*batch_shape, T, T)
        self.sigma_0 = sigma_0.expand(batch_shape)
        self.iterations = int(iterations)
        self.nu = _check_nu(nu, loc.dtype, loc.device)
        super().__init__(batch_shape, torch.Size([T]), validate_args=validate_args)

    def _rows(self, value):
        """``(r, s, c)`` of :func:`student_t_bound`: one row, the accelerations less their means."""
        check_finite("BatchStudentT", value, self.loc, self.K, self.sigma_0)
        c = torch.ones(1, dtype=self.loc.dtype, device=self.loc.device)
        return (value - self.loc).unsqueeze(-2), self.sigma_0[..., None], c

    def sample(self, sample_shape=torch.Size()):
        with torch.no_grad():
            shape = self._extended_shape(sample_shape)
            LK = psd_cholesky(self.K, "K")
            delta = (LK @ torch.randn(shape + (1,), dtype=self.loc.dtype, device=self.loc.device)).squeeze(-1)
            noise = _draw_noise(shape, self.sigma_0[..., None], self.nu, self.loc.dtype, self.loc.device)
            return self.loc + delta + noise

    def expand(self, batch_shape, _instance=None):
        batch_shape = torch.Size(batch_shape)
        return BatchStudentT(self.loc.expand(*batch_shape, -1), self.K.expand(*batch_shape, -1, -1),
                             self.sigma_0.expand(batch_shape), self.nu, self.iterations)
