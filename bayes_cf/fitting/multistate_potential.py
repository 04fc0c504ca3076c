"""The multi-state (a, v, p) Bayesian IDM's posterior in closed form, for the lean NUTS
(``sampler = "lean"``).

The likelihood is :class:`~bayes_cf.likelihoods.MultiStateGaussian`'s rank-one reduction: with
``c = [1, dt, dt^2/2]``, per-state noise ``s_i``, ``g = sum_i c_i^2 / s_i^2`` and ``w = sum_i c_i r_i / s_i^2``,

    log p = -(3T log 2 pi - T sum_i log(1/s_i^2) + T log g + sum_i |r_i|^2 / s_i^2 - |w|^2 / g) / 2
            - ((w/g)^T M^-1 (w/g) + log |M|) / 2,       M = K + I / g,

so one ``T x T`` matrix ``M`` carries the kernel. The IDM mean enters only through ``u = w / g = y~ - a_IDM``
with the pseudo-observation ``y~ = sum_i c_i r0_i / (s_i^2 g)`` (``r0_i``: the rows less the kinematic base), and
``sum_i |r_i|^2 / s_i^2 - |w|^2 / g`` does not depend on it; so the multi-state likelihood is the
acceleration-only one of ``y~`` with nugget variance ``1 / g``, plus a term of the noise alone. NUTS runs it
that way (:class:`MultiStateClosedForm` under the acceleration-only potentials, pooled and hierarchical): the
acceleration-only closed form and its hand-written gradient (NumPy), with the noise terms' derivatives
through ``y~`` and ``g``. The tests hold it to the reduction written directly in torch and differentiated
by autograd (``tests/multistate_reference.py``).

It uses the structure of the data: the segments of a stationary kernel share one time grid, hence one ``M``
and one Cholesky for all of them (the traced Pyro model factorises one per segment); under NUTS the Gibbs
kernel's network is fixed, so each segment's ``K`` is diagonalised once and ``M``'s eigenvalues are
``lambda + 1/g``; white noise makes ``M`` diagonal. Pooled or hierarchical, as
:class:`~bayes_cf.model.priors.Priors` says; equal to the Pyro model's potential up to a constant (tested).
"""

from __future__ import annotations

import math

import numpy as np

from bayes_cf.fitting.potentials import _Likelihood
from bayes_cf.likelihoods.multi_state_gaussian import NOISE_TERMS, state_coefficients

__all__ = ["MultiStateClosedForm", "multistate_potential", "multistate_rows"]


def multistate_potential(model, priors, batch):
    """The multi-state potential, pooled or hierarchical: :class:`~bayes_cf.fitting.potentials.PooledIDMPotential`
    or :class:`~bayes_cf.fitting.potentials.HierarchicalIDMPotential` on :class:`MultiStateClosedForm` (NumPy,
    gradient by hand)."""
    from bayes_cf.fitting.potentials import HierarchicalIDMPotential, PooledIDMPotential

    cls = HierarchicalIDMPotential if priors.hierarchical else PooledIDMPotential
    return cls(model, priors, batch, lik=MultiStateClosedForm(model, priors, batch))


def multistate_rows(model, batch):
    """``(d, c)``: the observed rows (a, v, p) less their kinematic base, ``(n, 3, T)``, and ``c = [1, dt, dt^2/2]``,
    how the residual acceleration enters each row."""
    y = model.observations(batch, "multistate").double().numpy()                      # (n, 3, T)
    v, p, dt = batch.v.double().numpy(), batch.p.double().numpy(), batch.dt
    base = np.stack([np.zeros_like(v[:, :-1]), v[:, :-1], p[:, :-1] + v[:, :-1] * dt], -2)
    return y - base, state_coefficients(dt).numpy()


class MultiStateClosedForm:
    """``log p(a, v, p | IDM, kernel, noise)`` and its gradient: the acceleration-only closed form
    (:class:`~bayes_cf.fitting.potentials._Likelihood`) on the pseudo-observations ``y~`` with nugget variance
    ``1/g``, plus the noise-only term (the module's text), with the noise terms' derivatives through ``y~``
    and ``g``. The same call as the acceleration-only likelihood: ``kern`` holds the values of
    :attr:`kernel_sites` (the residual's own scales, then ``sigma_0``, ``sigma_v``, ``sigma_p``).
    """

    def __init__(self, model, priors, batch):
        T = batch.length - 1                                 # the last step of a span has no successor
        self.acc = _Likelihood(model, priors, batch, steps=T)
        self.residual = model.spec.residual
        self.own = len(priors.kernel)
        self.noise = list(priors.noise)
        self.kernel_sites = list(priors.kernel) + self.noise
        self.white_nugget = priors.white_nugget
        self.d, self.c = multistate_rows(model, batch)
        self.S = np.einsum("nit,njt->ij", self.d, self.d)                               # sum_nt d_i d_j
        self.n, self.T = self.d.shape[0], T

    def _prepare(self, kern):
        """``(prec, y~, g, the acceleration-only likelihood's arguments)``: its kernel arguments, and the
        pseudo-observations and (white noise) nugget variance to call it with."""
        named = dict(zip(self.noise, kern[self.own:]))
        s = np.array([named.get(k, self.white_nugget) for k in NOISE_TERMS], dtype=float)   # s_a, s_v, s_p
        prec = 1.0 / (s * s)
        c = self.c
        g = float(np.sum(c * c * prec))
        ytil = np.einsum("i,nit->nt", c * prec, self.d) / g
        own = [float(x) for x in kern[:self.own]]
        if self.residual == "white":                        # sigma^2 + 1/g
            return prec, ytil, g, (own, {"y": ytil, "white_nugget2": 1.0 / g})
        return prec, ytil, g, (own + [1.0 / math.sqrt(g)], {"y": ytil})

    def __call__(self, idm, kern, per_segment: bool = False):
        """``(ll, d ll / d idm, d ll / d kern)``, as :class:`~bayes_cf.fitting.potentials._Likelihood`."""
        with np.errstate(all="ignore"):
            prec, ytil, g, (ak, given) = self._prepare(kern)
            ll_a, g_idm, g_k, alpha = self.acc(idm, ak, per_segment, with_alpha=True, **given)
            if not math.isfinite(ll_a):
                return -math.inf, None, None
            c, S, N = self.c, self.S, self.n * self.T
            # the noise-only term: -(2 N log 2 pi - N sum log prec + N log g + R) / 2,
            # R = sum_i prec_i S_ii - (sum_ij c_i c_j prec_i prec_j S_ij) / g
            cp = c * prec
            quad = float(cp @ S @ cp)
            R = float(prec @ np.diag(S)) - quad / g
            ll = ll_a - 0.5 * (2 * N * math.log(2 * math.pi) - N * np.sum(np.log(prec)) + N * math.log(g) + R)
            # d ll / d prec_k: through y~ (d y~ / d prec_k = (c_k d_k - c_k^2 y~) / g; d ll / d y~ = -alpha),
            # through the nugget variance 1/g, and the noise-only term
            ad = np.einsum("nt,nit->i", alpha, self.d)
            ay = float(np.sum(alpha * ytil))
            d_ytil = -(c * ad - c * c * ay) / g
            nug = ak[0] if self.residual == "white" else ak[-1]      # sigma (white) or the nugget's sd
            d_var = g_k[0 if self.residual == "white" else -1] / (2.0 * nug)
            d_nug = d_var * (-(c * c) / (g * g))
            dR = np.diag(S) - 2.0 * c * (S @ cp) / g + (c * c) * quad / (g * g)
            d_rest = -0.5 * (-N / prec + N * c * c / g + dR)
            d_s = (d_ytil + d_nug + d_rest) * (-2.0 * prec ** 1.5)  # d prec / d s = -2 / s^3
            g_own = np.asarray(g_k)[:self.own]
            g_noise = [d_s[NOISE_TERMS.index(k)] for k in self.noise]
            g_out = np.concatenate([g_own, g_noise])
        if not (math.isfinite(ll) and np.all(np.isfinite(g_out)) and np.all(np.isfinite(g_idm))):
            return -math.inf, None, None
        return float(ll), g_idm, g_out

    def segment_ll(self, idm, kern) -> np.ndarray:
        """``(n,)`` log-likelihood of each segment (no gradient)."""
        prec, ytil, g, (ak, given) = self._prepare(kern)
        ll_a = self.acc.segment_ll(idm, ak, **given)
        T = self.T
        rest = np.einsum("i,nit->n", prec, self.d * self.d) - g * np.sum(ytil * ytil, -1)
        return ll_a - 0.5 * (2 * T * math.log(2 * math.pi) - T * np.sum(np.log(prec)) + T * math.log(g) + rest)
