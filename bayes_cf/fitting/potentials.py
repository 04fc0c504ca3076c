"""The Bayesian IDM's posterior in closed form: the potential ``U(z)`` and its gradient, without tracing.

Pyro's NUTS on the Pyro model re-traces the model and autograds through it at every leapfrog step, a few
milliseconds for a model whose arithmetic takes tens of microseconds. Here the same posterior is evaluated
directly:

* :class:`PooledIDMPotential`: ``U(z) = |z|^2 / 2 - log p(a | theta(z))`` over the standard-normal sites
  ``z_<name>`` of the model's priors (:class:`~bayes_cf.model.priors.Priors`, ``theta = median * exp(log_sd * z)``;
  a parameter the spec fixes is held), with
  its gradient in closed form (the IDM's partial derivatives; ``C^-1 r`` and
  ``(alpha alpha^T - C^-1) / 2`` for the Gaussian). The segments of a stationary kernel share one time
  grid, so they share one ``T x T`` covariance and one Cholesky; under NUTS the Gibbs kernel's context
  network is fixed, so each segment's ``K`` is fixed and is diagonalised once, and only the nugget moves.
  It equals Pyro's potential for the same model up to a constant (tested).
* :class:`HierarchicalIDMPotential`: the likelihood in closed form per segment, the small map from the
  hyper-parameters to the drivers' parameters by torch.

A residual of :data:`CLOSED_FORMS` takes this path under the acceleration-only likelihood and, through
:mod:`bayes_cf.fitting.multistate_potential`, under the multi-state one; the sampler that runs it is Pyro's
NUTS (:mod:`bayes_cf.fitting.nuts`).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from bayes_cf.covariances import with_lengthscale_derivative
from bayes_cf.dynamics.idm import idm_partials

__all__ = ["CLOSED_FORMS", "HierarchicalIDMPotential", "PooledIDMPotential", "potential_for", "supports"]

IDM = ("v0", "T", "s0", "a", "b")


#: Residuals whose likelihood is written out here; others run NUTS on the traced Pyro model.
CLOSED_FORMS = ("gibbs", "matern52", "se", "white")


def supports(model) -> bool:
    """Whether the closed-form path takes this model (an IDM mean and a residual of :data:`CLOSED_FORMS`,
    under either likelihood)."""
    spec = model.spec
    return spec.mean == "idm" and spec.residual in CLOSED_FORMS


def potential_for(model, priors, batch):
    """The closed-form potential of ``model.model(batch, obs=True, priors=priors)``: pooled or hierarchical,
    acceleration-only or multi-state (:mod:`bayes_cf.fitting.multistate_potential`); under Student-t noise the
    Gaussian given the precision weights (:mod:`bayes_cf.fitting.student_t_gibbs`)."""
    cls = HierarchicalIDMPotential if priors.hierarchical else PooledIDMPotential
    if model.spec.noise_family == "student_t":  # the Gaussian given per-step weights, which Gibbs steps draw
        from bayes_cf.fitting.student_t_gibbs import WeightedClosedForm

        return cls(model, priors, batch, lik=WeightedClosedForm(model, priors, batch))
    if model.spec.likelihood == "multistate":
        from bayes_cf.fitting.multistate_potential import multistate_potential

        return multistate_potential(model, priors, batch)
    return cls(model, priors, batch)


class _Likelihood:
    """``log p(a | IDM parameters, kernel parameters)`` and its gradient, in closed form.

    The IDM parameters may be per segment (arrays of shape ``(n, 1)``); the gradient then is per segment.
    """

    def __init__(self, model, priors, batch, steps: int | None = None):
        from bayes_cf.model.car_following import white_nugget

        if not supports(model) or (steps is None and model.spec.likelihood != "accel"):
            raise ValueError("this potential takes the IDM mean, the acceleration-only likelihood and the "
                             f"residuals {', '.join(CLOSED_FORMS)}")
        # ``steps``: the first steps of each segment only, the observations given with each call (the
        # multi-state likelihood's pseudo-observations, :mod:`bayes_cf.fitting.multistate_potential`)
        self.residual = model.spec.residual
        self.delta = model.mean.delta
        T = batch.length if steps is None else steps
        x = batch.context[:, batch.warmup:batch.warmup + T].double().numpy()
        self.s, self.dv, self.v = x[..., 0], x[..., 1], x[..., 2]
        self.inv_s, self.v_dv = 1.0 / self.s, self.v * self.dv   # what every evaluation of the IDM reuses
        self.y = model.observations(batch, "accel").double().numpy() if steps is None else None
        self.n, self.T = self.s.shape
        self.kernel_sites = priors.kernel + priors.noise  # the residual's own scales, then the nugget
        if self.residual == "white":
            self.white_nugget2 = (white_nugget(model.spec) or 0.0) ** 2
        elif self.residual == "gibbs":  # the network's K per segment, fixed under NUTS; the nugget sampled
            with torch.no_grad():  # the kernels' forward gives dense tensors
                K = model.covariance(batch.t, model.mean_outputs(batch))[:, :T, :T]
            lam, Q = np.linalg.eigh(K.double().numpy())
            self.lam, self.Q = np.clip(lam, 0.0, None), Q
        else:
            t = batch.t[:, :T].double().numpy()
            r = np.abs(t[:, :, None] - t[:, None, :])
            if not np.allclose(r, r[:1], atol=1e-9):
                raise ValueError("the segments' time grids differ: the lean potential needs one shared grid")
            self.r = r[0]

    def _idm(self, v0, T, s0, a, b):
        """The IDM mean ``(n, T)`` and its partial derivatives ``(5, n, T)``
        (:func:`~bayes_cf.dynamics.idm.idm_partials` on the batch's contexts)."""
        return idm_partials(None, None, self.v, v0, T, s0, a, b, self.delta, inv_s=self.inv_s, v_dv=self.v_dv)

    def _stationary(self, ell, sig):
        """The kernel on the shared grid, ``dK / d ell`` and ``dK / d sigma``."""
        k, dk_dell = with_lengthscale_derivative(self.residual, self.r, ell, sig)
        return k, dk_dell, 2.0 * k / sig

    def segment_ll(self, idm, kern, y=None, white_nugget2=None) -> np.ndarray:
        """``(n,)`` log-likelihood of each segment (no gradient); ``-inf`` everywhere outside the support."""
        with np.errstate(all="ignore"):
            mean, _ = self._idm(*idm)
            res = (self.y if y is None else y) - mean
            const = 0.5 * self.T * math.log(2.0 * math.pi)
            if self.residual == "white":
                var = kern[0] ** 2 + (self.white_nugget2 if white_nugget2 is None else white_nugget2)
                ll = -0.5 * np.sum(res * res, -1) / var - 0.5 * self.T * math.log(var) - const
            elif self.residual == "gibbs":
                d = self.lam + kern[0] ** 2
                proj = np.einsum("nij,ni->nj", self.Q, res)
                ll = -0.5 * np.sum(proj * proj / d, -1) - 0.5 * np.sum(np.log(d), -1) - const
            else:
                ell, sig, s0n = kern
                k, _, _ = self._stationary(ell, sig)
                try:
                    L = np.linalg.cholesky(k + s0n * s0n * np.eye(self.T))
                except np.linalg.LinAlgError:
                    return np.full(self.n, -math.inf)
                Linv = _tri_inv(L)
                w = res @ Linv.T                                               # rows L^-1 r
                ll = -0.5 * np.sum(w * w, -1) - np.sum(np.log(np.diag(L))) - const
        return np.where(np.isfinite(ll), ll, -math.inf)

    def __call__(self, idm, kern, per_segment: bool = False, with_alpha: bool = False, y=None, white_nugget2=None):
        """``(ll, d ll / d idm, d ll / d kern)`` for IDM parameters ``idm`` (5 scalars, or ``(5, n, 1)`` per
        segment) and kernel parameters ``kern`` (in the order of ``kernel_sites``); the IDM gradient is
        ``(5,)``, or ``(5, n)`` with ``per_segment``; ``ll = -inf`` outside the support. ``with_alpha``: also
        ``alpha = C^-1 (y - mean)`` (``(n, T)``; ``d ll / d y = -alpha``). ``y``, ``white_nugget2``: other
        observations ``(n, T)`` and white-noise nugget variance than the batch's and the spec's."""
        fail = (-math.inf, None, None) + ((None,) if with_alpha else ())
        with np.errstate(all="ignore"):
            mean, dmean = self._idm(*idm)
            if not np.all(np.isfinite(mean)):
                return fail
            res = (self.y if y is None else y) - mean
            g_k = np.zeros(len(kern))
            if self.residual == "white":
                var = kern[0] ** 2 + (self.white_nugget2 if white_nugget2 is None else white_nugget2)
                ll = -0.5 * np.sum(res * res) / var - 0.5 * res.size * math.log(2.0 * math.pi * var)
                alpha = res / var
                g_k[0] = (0.5 * np.sum(res * res) / var ** 2 - 0.5 * res.size / var) * 2.0 * kern[0]
            elif self.residual == "gibbs":
                d = self.lam + kern[0] ** 2                                    # (n, T)
                proj = np.einsum("nij,ni->nj", self.Q, res)                    # Q^T r
                ll = -0.5 * np.sum(proj * proj / d) - 0.5 * np.sum(np.log(d)) - 0.5 * res.size * math.log(2 * math.pi)
                alpha = np.einsum("nij,nj->ni", self.Q, proj / d)              # C^-1 r
                g_k[0] = 0.5 * (np.sum(alpha * alpha) - np.sum(1.0 / d)) * 2.0 * kern[0]
            else:
                ell, sig, s0n = kern
                k, dk_dell, dk_dsig = self._stationary(ell, sig)
                C = k + s0n * s0n * np.eye(self.T)
                try:
                    L = np.linalg.cholesky(C)
                except np.linalg.LinAlgError:
                    return fail
                Linv = _tri_inv(L)
                Cinv = Linv.T @ Linv
                alpha = res @ Cinv                                             # C symmetric: rows are C^-1 r
                ll = (-0.5 * np.sum(alpha * res) - self.n * np.sum(np.log(np.diag(L)))
                      - 0.5 * res.size * math.log(2 * math.pi))
                G = 0.5 * (alpha.T @ alpha - self.n * Cinv)                    # d ll / d C
                g_k[:] = np.sum(G * dk_dell), np.sum(G * dk_dsig), np.trace(G) * 2.0 * s0n
            if per_segment:
                g_idm = np.stack([np.sum(d * alpha, -1) for d in dmean])      # (5, n)
            else:
                g_idm = np.array([float(np.vdot(d, alpha)) for d in dmean])  # (5,)
        if not np.isfinite(ll):
            return fail
        return (float(ll), g_idm, g_k) + ((alpha,) if with_alpha else ())


class _Layout:
    """The flat vector of a potential: the free parameters' ``z`` in the order of ``names``; fixed ones held."""

    def __init__(self, priors, names):
        self.names = list(names)
        self.free = np.array([not priors.table[k].fixed for k in self.names], dtype=bool)
        self.median = np.array([priors.median(k) for k in self.names])
        self.log_sd = np.array([0.0 if priors.table[k].fixed else priors.table[k].log_sd for k in self.names])

    def theta(self, z):
        """Every parameter (fixed ones at their values) from the free ``z``."""
        full = np.zeros(len(self.names))
        full[self.free] = z
        with np.errstate(over="ignore"):  # a wild warm-up proposal: zero density, not a warning
            return self.median * np.exp(self.log_sd * full)


def _in_support(theta) -> bool:
    return bool(np.all(np.isfinite(theta)) and np.all(theta > 1e-8) and np.all(theta < 1e6))


class PooledIDMPotential:
    """``U(z)`` and ``dU/dz`` of the pooled Bayesian IDM on one batch of segments.

    ``names`` are the sampled sites (``z_v0`` ... in the order of the flat vector ``z``). ``lik``: the
    likelihood in closed form (default the acceleration-only one; the multi-state one is
    :class:`~bayes_cf.fitting.multistate_potential.MultiStateClosedForm`).
    """

    def __init__(self, model, priors, batch, lik=None):
        if priors.hierarchical:
            raise ValueError("a hierarchical model: use HierarchicalIDMPotential")
        self.lik = lik if lik is not None else _Likelihood(model, priors, batch)
        self.layout = _Layout(priors, list(IDM) + self.lik.kernel_sites)
        self.sites = [k for k, f in zip(self.layout.names, self.layout.free) if f]
        self.names = [f"z_{k}" for k in self.sites]
        self.dim = len(self.sites)

    def __call__(self, z: np.ndarray):
        """``(U, dU/dz)``; ``U = inf`` outside the model's support."""
        z = np.asarray(z, dtype=float)
        theta = self.layout.theta(z)
        if not _in_support(theta):
            return math.inf, np.zeros_like(z)
        ll, g_idm, g_k = self.lik(theta[:5], theta[5:])
        if not math.isfinite(ll):
            return math.inf, np.zeros_like(z)
        free = self.layout.free
        g_theta = np.concatenate([g_idm, g_k])[free]
        return 0.5 * float(z @ z) - ll, z - g_theta * self.layout.log_sd[free] * theta[free]

    def draws_to_sites(self, q: np.ndarray) -> dict:
        """Flat draws ``(..., dim)`` to ``{z_name: (...)}``."""
        return {name: q[..., i] for i, name in enumerate(self.names)}

    def segment_ll(self, z: np.ndarray) -> np.ndarray:
        """``(n,)`` log-likelihood of each segment at the flat draw ``z`` (the pointwise values for LOO)."""
        theta = self.layout.theta(np.asarray(z, dtype=float))
        return self.lik.segment_ll(theta[:5], theta[5:])


def split_flat(q, layout) -> dict:
    """A flat vector ``(..., dim)`` to ``{site: (..., *shape)}`` in the order of ``layout`` (name, shape)."""
    out, i = {}, 0
    for name, shape in layout:
        size = int(np.prod(shape))
        out[name] = q[..., i:i + size].reshape(tuple(q.shape[:-1]) + tuple(shape))
        i += size
    return out


class _Hierarchy:
    """The hierarchical IDM's sites and prior in torch: ``z_pop`` (5), ``log tau`` (5), ``L_corr`` (10 numbers
    through ``corr_cholesky``), ``z_driver`` (drivers x 5); each segment's IDM parameters from its driver's."""

    def __init__(self, priors, batch):
        import pyro.distributions as dist
        from torch.distributions import biject_to, constraints

        if batch.driver is None:
            raise ValueError("a hierarchical model needs the batch's driver index (ModelBatch.driver)")
        self.driver = batch.driver
        self.D = int(self.driver.max()) + 1
        self.corr = biject_to(constraints.corr_cholesky)
        hyper = priors.hyper
        # no argument validation: the values are the bijections' images, in the support by construction
        self.lkj = dist.LKJCholesky(5, torch.tensor(hyper.lkj_concentration, dtype=torch.float64), validate_args=False)
        self.half = dist.HalfNormal(torch.full((5,), hyper.tau_scale, dtype=torch.float64), validate_args=False)
        self.median = torch.tensor([priors.median(k) for k in IDM], dtype=torch.float64)
        self.log_sd = torch.tensor([priors.table[k].log_sd for k in IDM], dtype=torch.float64)
        self.layout = [("z_pop", (5,)), ("tau", (5,)), ("L_corr", (10,)), ("z_driver", (self.D, 5))]
        self._numpy_setup()

    def __call__(self, p: dict):
        """``(log prior, (n, 5) IDM parameters per segment)`` from the split sites ``p`` (torch)."""
        tau = p["tau"].exp()
        L = self.corr(p["L_corr"])
        lp = (-0.5 * (p["z_pop"] ** 2).sum() - 0.5 * (p["z_driver"] ** 2).sum()
              + self.half.log_prob(tau).sum() + p["tau"].sum()
              + self.lkj.log_prob(L) + self.corr.log_abs_det_jacobian(p["L_corr"], L))
        zd = p["z_pop"] + (tau.unsqueeze(-1) * L @ p["z_driver"].unsqueeze(-1)).squeeze(-1)   # (D, 5)
        return lp, self.median * torch.exp(self.log_sd * zd[self.driver])                    # (n, 5)

    def numpy_prior(self, q: np.ndarray):
        """The same map in NumPy with its gradient by hand (a call of the torch graph above costs several times
        more at these sizes): ``(log prior, (n, 5) IDM parameters, backward)`` from the flat hierarchy part of
        ``q`` (the first ``20 + 5 D`` numbers); ``backward(G)`` takes ``d f / d theta`` ``(n, 5)`` of a function
        ``f`` of the segments' parameters and returns ``d (log prior + f) / d q`` over those numbers.

        ``L_corr``: ``r = tanh(x)`` row by row into the strictly lower triangle, ``L_ij = r_ij prod_{k<j}
        sqrt(1 - r_ik^2)`` and ``L_ii = prod_{k<i} sqrt(1 - r_ik^2)`` (torch's ``corr_cholesky``). The LKJ density,
        the stick-breaking and the tanh log-Jacobians are each a sum of ``c_ik log(1 - r_ik^2)``, so their sum
        is ``sum c_ik log(1 - r_ik^2)`` with the coefficients ``c`` precomputed."""
        D, med, lsd = self.D, self._np["median"], self._np["log_sd"]
        z_pop, u, x, z_drv = q[:5], q[5:10], q[10:20], q[20:20 + 5 * D].reshape(D, 5)
        tau = np.exp(u)
        R, S1 = np.zeros((5, 5)), np.ones((5, 5))
        R[self._tril] = np.tanh(x)
        S1[self._tril] = 1.0 / np.cosh(x)                                      # sqrt(1 - r^2), without cancellation
        P = np.ones((5, 5))
        P[:, 1:] = np.cumprod(S1, axis=1)[:, :-1]
        L = (R + np.eye(5)) * P
        ax = np.abs(x)
        log1m_r2 = 2.0 * (math.log(2.0) - ax - np.log1p(np.exp(-2.0 * ax)))    # log(1 - tanh(x)^2), stably
        s2 = self._np["tau_scale"] ** 2
        lp = (-0.5 * z_pop @ z_pop - 0.5 * np.sum(z_drv * z_drv) + self._np["half_const"] - 0.5 * np.sum(tau * tau / s2)
              + np.sum(u) + self._np["lkj_const"] + self._np["c"] @ log1m_r2)
        W = z_drv @ L.T                                                         # (D, 5): rows L z_d
        zd = z_pop + tau * W
        theta = med * np.exp(lsd * zd[self._driver])                            # (n, 5)

        def backward(G):
            H = np.zeros((D, 5))
            np.add.at(H, self._driver, G * theta * lsd)                         # d f / d zd
            TH = tau * H
            GL = TH.T @ z_drv                                                    # d f / d L (5 x 5, lower part)
            GLL = GL * L
            T = np.zeros((5, 5))                                                 # T_ik = sum_{j > k} GL_ij L_ij
            T[:, :-1] = np.cumsum(GLL[:, ::-1], axis=1)[:, ::-1][:, 1:]
            dx = (GL * P * S1 * S1 - R * T)[self._tril] - 2.0 * R[self._tril] * self._np["c"]
            g = np.empty(20 + 5 * D)
            g[:5] = -z_pop + H.sum(0)
            g[5:10] = -tau * tau / s2 + 1.0 + np.sum(H * W, 0) * tau
            g[10:20] = dx
            g[20:] = (-z_drv + TH @ L).ravel()
            return g

        return lp, theta, backward

    def _numpy_setup(self):
        eta = float(self.lkj.concentration)
        rows = torch.tril_indices(5, 5, -1)
        i, k = rows[0].numpy(), rows[1].numpy()
        order = 2.0 * (eta - 1.0) + 5 - (i + 1)                                   # torch's LKJCholesky exponents
        c = 0.5 * order + 0.5 * np.where(k <= i - 2, i - 1 - k, 0) + 1.0
        scale = float(self.half.scale[0])
        self._tril = (i.copy(), k.copy())
        # copies, not views of the tensors' memory: the potential is pickled into worker processes
        driver = self.driver.numpy() if isinstance(self.driver, torch.Tensor) else self.driver
        self._driver = np.array(driver, dtype=np.int64)
        self._np = {"median": self.median.numpy().copy(), "log_sd": self.log_sd.numpy().copy(), "c": c,
                    "tau_scale": scale,
                    "half_const": 5 * (0.5 * math.log(2.0 / math.pi) - math.log(scale)),
                    "lkj_const": float(self.lkj.log_prob(torch.eye(5, dtype=torch.float64)))}

    def to_sites(self, p: dict) -> dict:
        """The split sites as the model's (numpy; ``tau > 0``, ``L_corr`` 5 x 5)."""
        out = {k: v.numpy() for k, v in p.items()}
        out["tau"] = np.exp(out["tau"])
        out["L_corr"] = self.corr(p["L_corr"]).numpy()
        return out


class HierarchicalIDMPotential:
    """``U`` and its gradient for the hierarchical Bayesian IDM, over the unconstrained sites.

    Sites, as in :class:`~bayes_cf.model.priors.Priors`: ``z_pop`` (5), ``tau`` (5, HalfNormal(tau_scale),
    sampled as ``log tau``), ``L_corr`` (LKJCholesky(5, lkj_concentration), sampled through torch's
    ``corr_cholesky`` bijection, 10 numbers), ``z_driver`` (drivers x 5) and the free pooled kernel sites. The likelihood and its
    gradient with respect to every segment's IDM parameters are closed-form (``lik``: :class:`_Likelihood`, or
    the multi-state :class:`~bayes_cf.fitting.multistate_potential.MultiStateClosedForm`); the small map from
    the sites to those parameters and the prior are differentiated by hand (:meth:`_Hierarchy.numpy_prior`),
    tested against the same map through torch's autograd (:meth:`torch_call`).
    """

    def __init__(self, model, priors, batch, lik=None):
        self.lik = lik if lik is not None else _Likelihood(model, priors, batch)
        self.hierarchy = _Hierarchy(priors, batch)
        self.kernel_layout = _Layout(priors, self.lik.kernel_sites)
        self.kernel_sites = [k for k, f in zip(self.kernel_layout.names, self.kernel_layout.free) if f]
        self.k = len(self.kernel_sites)
        self.layout = self.hierarchy.layout + [(f"z_{k}", ()) for k in self.kernel_sites]
        self.dim = sum(int(np.prod(sh)) for _, sh in self.layout)
        self.names = [n for n, _ in self.layout]

    def __call__(self, q: np.ndarray):
        q = np.asarray(q, dtype=float)
        h = self.dim - self.k
        with np.errstate(over="ignore", invalid="ignore"):  # a wild warm-up proposal: zero density, not a warning
            lp, theta_seg, backward = self.hierarchy.numpy_prior(q[:h])
        lay, zk = self.kernel_layout, q[h:]
        kern = lay.theta(zk)
        lp = lp - 0.5 * float(zk @ zk)
        if not (_in_support(theta_seg) and _in_support(kern) and math.isfinite(lp)):
            return math.inf, np.zeros_like(q)
        ll, g_idm, g_k = self.lik(theta_seg.T[:, :, None], kern, per_segment=True)
        if not math.isfinite(ll):
            return math.inf, np.zeros_like(q)
        grad = np.empty_like(q)
        grad[:h] = backward(np.asarray(g_idm).T)
        grad[h:] = -zk + (np.asarray(g_k) * kern * lay.log_sd)[lay.free]
        return -(lp + ll), -grad

    def torch_call(self, q: np.ndarray):
        """The same ``(U, dU/dq)`` with the hierarchy through torch's graph and autograd (the reference the
        NumPy path is tested against)."""
        q = np.asarray(q, dtype=float)
        qt = torch.tensor(q, dtype=torch.float64, requires_grad=True)
        p = split_flat(qt, self.layout)
        lp, theta_seg = self.hierarchy(p)
        zk = torch.stack([p[f"z_{k}"] for k in self.kernel_sites]) if self.k else qt.new_zeros(0)
        lp = lp - 0.5 * (zk ** 2).sum()
        lay = self.kernel_layout
        free = torch.as_tensor(lay.free)
        zfull = qt.new_zeros(len(lay.names)).masked_scatter(free, zk) if self.k else qt.new_zeros(len(lay.names))
        kern = torch.as_tensor(lay.median) * torch.exp(torch.as_tensor(lay.log_sd) * zfull)
        th, kn = theta_seg.detach().numpy(), kern.detach().numpy()
        if not (_in_support(th) and _in_support(kn) and bool(torch.isfinite(lp.detach()))):
            return math.inf, np.zeros_like(q)
        ll, g_idm, g_k = self.lik(th.T[:, :, None], kn, per_segment=True)
        if not math.isfinite(ll):
            return math.inf, np.zeros_like(q)
        # a surrogate whose gradient is the posterior's: the likelihood's gradient held as a constant
        surrogate = lp + (theta_seg * torch.as_tensor(g_idm.T)).sum() + (kern * torch.as_tensor(g_k)).sum()
        (grad,) = torch.autograd.grad(surrogate, qt)
        return -(lp.detach().item() + ll), -grad.numpy()

    def draws_to_sites(self, q: np.ndarray) -> dict:
        """Flat draws ``(..., dim)`` to the model's sites, constrained (``tau > 0``, ``L_corr`` 5 x 5)."""
        return self.hierarchy.to_sites(split_flat(torch.as_tensor(q, dtype=torch.float64), self.layout))


def _tri_inv(L: np.ndarray) -> np.ndarray:
    """``L^-1`` of a lower-triangular ``L`` (LAPACK's ``trtri``: several times faster than a triangular solve
    against the identity at the T = 50 of a segment)."""
    from scipy.linalg import lapack

    inv, info = lapack.dtrtri(L, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"trtri failed (info {info})")
    return np.tril(inv)
