"""The multi-state Bayesian IDM's potential written directly in torch and differentiated by autograd: the
reference that ``tests/test_nuts.py`` holds the fast form (:mod:`bayes_cf.fitting.multistate_potential`,
the acceleration-only closed form on pseudo-observations, gradient by hand) to.

The rank-one reduction of :class:`~bayes_cf.likelihoods.MultiStateGaussian`, with ``c = [1, dt, dt^2/2]``,
``g = sum_i c_i^2 / s_i^2``, ``w = sum_i c_i r_i / s_i^2`` and ``M = K + I / g``:

    log p = -(3T log 2 pi - T sum_i log(1/s_i^2) + T log g + sum_i |r_i|^2 / s_i^2 - |w|^2 / g) / 2
            - ((w/g)^T M^-1 (w/g) + log |M|) / 2.

(Until the fast form, NUTS ran this one.)
"""

from __future__ import annotations

import math

import numpy as np
import torch

from bayes_cf.dynamics.idm import idm_acceleration
from bayes_cf.fitting.potentials import IDM, _Hierarchy, _Layout, split_flat
from bayes_cf.likelihoods.multi_state_gaussian import state_coefficients

__all__ = ["MultiStateIDMPotential"]

_LOG_2PI = math.log(2.0 * math.pi)
F64 = torch.float64


class _MultiStateLikelihood:
    """``log p(a, v, p | IDM, kernel, noise)`` per segment, in torch (differentiable)."""

    def __init__(self, model, batch):
        self.residual = model.spec.residual
        self.delta = model.mean.delta
        T = batch.length - 1                                 # the last step of a span has no successor
        x = batch.context[:, batch.warmup:batch.warmup + T].double()
        self.s, self.dv, self.v = x[..., 0], x[..., 1], x[..., 2]
        self.y = model.observations(batch, "multistate").double()                     # (n, 3, T)
        v, p, dt = batch.v.double(), batch.p.double(), batch.dt
        zero = torch.zeros_like(v[:, :-1])
        self.base = torch.stack([zero, v[:, :-1], p[:, :-1] + v[:, :-1] * dt], -2)   # loc without a_IDM
        self.c = state_coefficients(dt)
        self.n, self.T = self.y.shape[0], T
        t = batch.t[:, :-1].double()
        if self.residual == "gibbs":  # the network's K per segment, fixed under NUTS
            from bayes_cf.means import MeanOutput

            with torch.no_grad():
                out = model.mean_outputs(batch)
                out = MeanOutput(out.a[:, :-1], out.l[:, :-1], out.sigma[:, :-1])
                K = model.covariance(t, out).double()
            lam, Q = torch.linalg.eigh(K)
            self.lam, self.Q = lam.clamp_min(0.0), Q
        elif self.residual != "white":
            r = (t[:, :, None] - t[:, None, :]).abs()
            if not torch.allclose(r, r[:1].expand_as(r), atol=1e-9):
                raise ValueError("the segments' time grids differ: the lean potential needs one shared grid")
            self.r = r[0]

    def _kernel(self, ell, sig):
        if self.residual == "se":
            return sig * sig * torch.exp(-0.5 * (self.r / ell) ** 2)
        u = math.sqrt(5.0) * self.r / ell                    # Matérn-5/2
        return sig * sig * (1.0 + u + u * u / 3.0) * torch.exp(-u)

    def __call__(self, idm: dict, kern: dict, noise: torch.Tensor) -> torch.Tensor:
        """``(n,)`` log-likelihoods; ``idm`` values are scalars or ``(n, 1)`` per segment; ``noise`` is
        ``(s_a, s_v, s_p)``."""
        a0 = idm_acceleration(self.s, self.dv, self.v, *(idm[k] for k in IDM), delta=self.delta)   # (n, T)
        res = self.y - self.base - self.c[:, None] * a0[:, None, :]                                 # (n, 3, T)
        prec = noise.square().reciprocal()
        g = (self.c.square() * prec).sum()
        w = ((self.c * prec)[:, None] * res).sum(-2)                                                 # (n, T)
        u = w / g
        if self.residual == "white":
            m = kern["sigma"] ** 2 + 1.0 / g
            core = -0.5 * (u.square().sum(-1) / m + self.T * torch.log(m))
        elif self.residual == "gibbs":
            d = self.lam + 1.0 / g                                                                   # (n, T)
            proj = (self.Q.transpose(-1, -2) @ u.unsqueeze(-1)).squeeze(-1)
            core = -0.5 * ((proj.square() / d).sum(-1) + torch.log(d).sum(-1))
        else:
            M = self._kernel(kern["lengthscale"], kern["sigma"]) + torch.eye(self.T, dtype=F64) / g
            L = torch.linalg.cholesky(M)
            alpha = torch.linalg.solve_triangular(L, u.T, upper=False)                               # (T, n)
            core = -0.5 * alpha.square().sum(0) - torch.log(torch.diagonal(L)).sum()
        rest = (prec[:, None] * res.square()).sum((-2, -1)) - w.square().sum(-1) / g
        T = self.T
        return -0.5 * (3 * T * _LOG_2PI - T * torch.log(prec).sum() + T * torch.log(g) + rest) + core


class MultiStateIDMPotential:
    """``U(q)`` and ``dU/dq`` of the multi-state Bayesian IDM (pooled or hierarchical) on one batch.

    Pooled: ``q`` holds the free ``z_<name>`` sites in the order of :attr:`names`. Hierarchical: ``z_pop``,
    ``log tau``, ``L_corr`` (torch's ``corr_cholesky`` bijection), ``z_driver``, then the free kernel and
    noise sites, as :class:`~bayes_cf.fitting.potentials.HierarchicalIDMPotential` lays them out.
    """

    def __init__(self, model, priors, batch):
        self.lik = _MultiStateLikelihood(model, batch)
        self.hierarchical = priors.hierarchical
        self.white_nugget = priors.white_nugget          # None: the multi-state likelihood samples sigma_0
        pooled = ([] if self.hierarchical else list(IDM)) + priors.kernel + priors.noise
        self.pooled = _Layout(priors, pooled)
        self.free_pooled = [k for k, f in zip(self.pooled.names, self.pooled.free) if f]
        self.layout = [(f"z_{k}", ()) for k in self.free_pooled]
        if self.hierarchical:
            self.hierarchy = _Hierarchy(priors, batch)
            self.layout = self.hierarchy.layout + self.layout
        self.names = [n for n, _ in self.layout]
        self.dim = sum(int(np.prod(sh)) for _, sh in self.layout)

    def _parameters(self, q: torch.Tensor):
        """``(log prior, IDM, kernel, noise)`` at the flat point ``q`` (torch, differentiable)."""
        p = split_flat(q, self.layout)
        lay = self.pooled
        zfull = q.new_zeros(len(lay.names))
        if self.free_pooled:
            zfree = torch.stack([p[f"z_{k}"] for k in self.free_pooled])
            zfull = zfull.masked_scatter(torch.as_tensor(lay.free), zfree)
        else:
            zfree = q.new_zeros(0)
        theta = torch.as_tensor(lay.median) * torch.exp(torch.as_tensor(lay.log_sd) * zfull)
        named = dict(zip(lay.names, theta))
        lp = -0.5 * zfree.square().sum()
        if self.hierarchical:
            lp_h, per_seg = self.hierarchy(p)
            lp = lp + lp_h
            idm = {k: per_seg[:, i:i + 1] for i, k in enumerate(IDM)}
        else:
            idm = {k: named[k] for k in IDM}
        kern = {k: named[k] for k in ("lengthscale", "sigma") if k in named}
        s_a = named["sigma_0"] if "sigma_0" in named else torch.tensor(self.white_nugget, dtype=F64)
        noise = torch.stack([s_a, named["sigma_v"], named["sigma_p"]])
        return lp, idm, kern, noise, theta

    def _in_support(self, idm, theta) -> bool:
        vals = [theta.detach()] + [v.detach().reshape(-1) for v in idm.values()]
        return all(bool(torch.isfinite(x).all() and (x > 1e-8).all() and (x < 1e6).all()) for x in vals)

    def __call__(self, q: np.ndarray):
        """``(U, dU/dq)``; ``U = inf`` outside the model's support."""
        qt = torch.tensor(np.asarray(q, dtype=float), dtype=F64, requires_grad=True)
        try:
            lp, idm, kern, noise, theta = self._parameters(qt)
            if not (self._in_support(idm, theta) and bool(torch.isfinite(lp))):
                return math.inf, np.zeros(self.dim)
            logp = lp + self.lik(idm, kern, noise).sum()
            if not bool(torch.isfinite(logp)):
                return math.inf, np.zeros(self.dim)
            (grad,) = torch.autograd.grad(logp, qt)
        except (RuntimeError, torch.linalg.LinAlgError):  # a Cholesky that fails at a wild proposal
            return math.inf, np.zeros(self.dim)
        return -float(logp.detach()), -grad.numpy()

    def draws_to_sites(self, q: np.ndarray) -> dict:
        """Flat draws ``(..., dim)`` to the model's sites (``tau > 0``, ``L_corr`` 5 x 5 when hierarchical)."""
        p = split_flat(torch.as_tensor(q, dtype=F64), self.layout)
        return self.hierarchy.to_sites(p) if self.hierarchical else {k: v.numpy() for k, v in p.items()}

    def segment_ll(self, q: np.ndarray) -> np.ndarray:
        """``(n,)`` log-likelihood of each segment at the flat draw ``q`` (the pointwise values for LOO)."""
        with torch.no_grad():
            _, idm, kern, noise, _ = self._parameters(torch.as_tensor(np.asarray(q, dtype=float), dtype=F64))
            return self.lik(idm, kern, noise).numpy()
