"""The multi-state (a, v, p) Bayesian IDM's posterior in closed form, for the lean NUTS.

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
through ``y~`` and ``g``. :class:`MultiStateIDMPotential` writes the reduction directly in torch and
differentiates it by autograd: the reference the tests hold the fast one to.

Both use the structure of the data: the segments of a stationary kernel share one time grid, hence one ``M``
and one Cholesky for all of them (the traced Pyro model factorises one per segment); under NUTS the Gibbs
kernel's network is fixed, so each segment's ``K`` is diagonalised once and ``M``'s eigenvalues are
``lambda + 1/g``; white noise makes ``M`` diagonal. Pooled or hierarchical, as
:class:`~bayes_cf.model.priors.Priors` says; equal to the Pyro model's potential up to a constant (tested).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from bayes_cf.dynamics.idm import idm_acceleration
from bayes_cf.fitting.potentials import IDM, _Hierarchy, _Layout, _Likelihood, split_flat
from bayes_cf.likelihoods.multi_state_gaussian import state_coefficients

__all__ = ["MultiStateClosedForm", "MultiStateIDMPotential", "multistate_potential"]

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


def multistate_potential(model, priors, batch):
    """The multi-state potential, pooled or hierarchical: :class:`~bayes_cf.fitting.potentials.PooledIDMPotential`
    or :class:`~bayes_cf.fitting.potentials.HierarchicalIDMPotential` on :class:`MultiStateClosedForm` (NumPy,
    gradient by hand); :class:`MultiStateIDMPotential` (torch, autograd) is the reference it is tested against."""
    from bayes_cf.fitting.potentials import HierarchicalIDMPotential, PooledIDMPotential

    cls = HierarchicalIDMPotential if priors.hierarchical else PooledIDMPotential
    return cls(model, priors, batch, lik=MultiStateClosedForm(model, priors, batch))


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
        y = model.observations(batch, "multistate").double().numpy()                  # (n, 3, T)
        v, p, dt = batch.v.double().numpy(), batch.p.double().numpy(), batch.dt
        base = np.stack([np.zeros_like(v[:, :-1]), v[:, :-1], p[:, :-1] + v[:, :-1] * dt], -2)
        self.d = y - base                                                               # rows less the base
        self.c = state_coefficients(dt).numpy()
        self.S = np.einsum("nit,njt->ij", self.d, self.d)                               # sum_nt d_i d_j
        self.n, self.T = self.d.shape[0], T

    def _prepare(self, kern):
        """``(prec, y~, g, the acceleration-only likelihood's kernel arguments)``; sets its observations."""
        named = dict(zip(self.noise, kern[self.own:]))
        s = np.array([named.get("sigma_0", self.white_nugget), named["sigma_v"], named["sigma_p"]], dtype=float)
        prec = 1.0 / (s * s)
        c = self.c
        g = float(np.sum(c * c * prec))
        ytil = np.einsum("i,nit->nt", c * prec, self.d) / g
        self.acc.y = ytil
        own = [float(x) for x in kern[:self.own]]
        if self.residual == "white":
            self.acc.white_nugget2 = 1.0 / g                # sigma^2 + 1/g
            return prec, ytil, g, own
        return prec, ytil, g, own + [1.0 / math.sqrt(g)]

    def __call__(self, idm, kern, per_segment: bool = False):
        """``(ll, d ll / d idm, d ll / d kern)``, as :class:`~bayes_cf.fitting.potentials._Likelihood`."""
        with np.errstate(all="ignore"):
            prec, ytil, g, ak = self._prepare(kern)
            ll_a, g_idm, g_k, alpha = self.acc(idm, ak, per_segment, with_alpha=True)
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
            g_noise = [d_s[("sigma_0", "sigma_v", "sigma_p").index(k)] for k in self.noise]
            g_out = np.concatenate([g_own, g_noise])
        if not (math.isfinite(ll) and np.all(np.isfinite(g_out)) and np.all(np.isfinite(g_idm))):
            return -math.inf, None, None
        return float(ll), g_idm, g_out

    def segment_ll(self, idm, kern) -> np.ndarray:
        """``(n,)`` log-likelihood of each segment (no gradient)."""
        prec, ytil, g, ak = self._prepare(kern)
        ll_a = self.acc.segment_ll(idm, ak)
        T = self.T
        rest = np.einsum("i,nit->n", prec, self.d * self.d) - g * np.sum(ytil * ytil, -1)
        return ll_a - 0.5 * (2 * T * math.log(2 * math.pi) - T * np.sum(np.log(prec)) + T * math.log(g) + rest)
