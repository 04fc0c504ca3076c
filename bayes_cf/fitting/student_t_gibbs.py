r"""NUTS under Student-t observation noise: the precision weights sampled by Gibbs steps between NUTS steps.

A Student-t noise term is a Gaussian scale mixture (:mod:`bayes_cf.likelihoods.student_t`): row ``i`` of step
``t`` has noise ``s_i e / sqrt(lambda_it)``, ``e ~ N(0, 1)``, ``lambda_it ~ Gamma(nu/2, rate nu/2)``. The
marginal over the weights has no closed form, so the chain runs on the joint posterior of the parameters
``theta`` and the weights ``lambda`` (the residual ``f`` drawn as an auxiliary), a blocked Gibbs sampler:

1. ``theta | lambda, y``: one NUTS transition on the Gaussian likelihood with per-step noise variances
   ``s_i^2 / lambda_it``, ``f`` integrated out in closed form (:class:`WeightedClosedForm`: the rank-one
   reduction with per-step ``g_t = sum_i c_i^2 lambda_it / s_i^2``, one ``T x T`` Cholesky per segment);
2. ``f | theta, lambda, y``: a draw of the residual from its Gaussian posterior (Matheron's rule: a prior draw
   corrected by ``K M^-1``);
3. ``lambda_it | f, theta, y ~ Gamma((nu + 1)/2, rate nu/2 + e_it^2 / (2 s_i^2))`` with the noise
   ``e_it = r_it - c_i f_t``;
4. each sampled noise scale moved with its row of weights, ``s_i -> s_i e^k``, ``lambda_i -> lambda_i e^(2k)``
   (:func:`rescale_noise`: the likelihood depends on them only through ``lambda / s^2``).

Step 1 leaves ``p(theta | lambda, y)`` invariant and step 2 draws ``f`` afresh from ``p(f | theta, lambda, y)``,
so the pair leaves ``p(theta, f | lambda, y)`` invariant; steps 3 and 4 leave the joint posterior invariant:
the chain's ``theta`` are draws of the exact Student-t posterior (no bound enters). The weights start at 1 (Gaussian noise) and are updated
after every transition of the warm-up as well, so the step size and metric adapt to the joint chain.

The pointwise log-likelihood of a segment for PSIS-LOO is the marginal ``log p(y_seg | theta)`` over its
weights and residual, which :meth:`WeightedClosedForm.marginal_segment_ll` estimates by importance sampling
over the whitened residual ``z`` (``f = A z``, ``A A^T = K``), given which the rows are independent
Student-t densities: the proposal is a multivariate t around the residual's posterior under the variational
weights of :func:`~bayes_cf.likelihoods.student_t.noise_weights` (computed here in NumPy).
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch
from scipy.special import gammaln, logsumexp

from bayes_cf.fitting.potentials import _Likelihood
from bayes_cf.fitting.multistate_potential import multistate_rows
from bayes_cf.likelihoods.multi_state_gaussian import NOISE_TERMS

__all__ = ["WeightedClosedForm", "augmented", "chain_copy", "gibbs_update"]

_LOG_2PI = math.log(2.0 * math.pi)

#: Importance draws per segment of the pointwise marginal log-likelihood (PSIS-LOO's input).
MARGINAL_SAMPLES = 64


def _batched_tri_inv(L: np.ndarray) -> np.ndarray:
    """``L^-1`` of a stack of lower-triangular matrices ``(n, T, T)`` (torch's batched triangular solve: several
    times faster than a loop of LAPACK calls over the segments)."""
    Lt = torch.from_numpy(np.ascontiguousarray(L))
    eye = torch.eye(L.shape[-1], dtype=Lt.dtype).expand_as(Lt)
    return torch.linalg.solve_triangular(Lt, eye, upper=False).numpy()


def _cholesky(M: np.ndarray):
    """The Cholesky factors of a stack ``(n, T, T)``, or ``None`` where one is not positive definite."""
    L, info = torch.linalg.cholesky_ex(torch.from_numpy(M))
    return None if bool((info != 0).any()) else L.numpy()


class WeightedClosedForm:
    """``log p(rows | IDM, kernel, noise, weights)`` with per-step precision weights, and its gradient; the
    weights' Gibbs update; the marginal per segment over the weights for LOO.

    The same call as :class:`~bayes_cf.fitting.potentials._Likelihood` and
    :class:`~bayes_cf.fitting.multistate_potential.MultiStateClosedForm` (``kern`` holds the residual's own
    scales, then the sampled noise scales), so the pooled and hierarchical potentials take it. Rows: the
    acceleration (``accel``), or acceleration, speed and position less their kinematic base (``multistate``).
    """

    def __init__(self, model, priors, batch):
        spec = model.spec
        self.multistate = spec.likelihood == "multistate"
        T = batch.length - 1 if self.multistate else batch.length
        self.acc = _Likelihood(model, priors, batch, steps=T)
        self.residual = spec.residual
        self.own = len(priors.kernel)
        self.noise = list(priors.noise)
        self.kernel_sites = list(priors.kernel) + self.noise
        self.nu = float(spec.noise.nu)
        self.iterations = int(spec.noise.weight_iterations)
        if self.multistate:
            self.d, self.c = multistate_rows(model, batch)                                 # (n, 3, T), (3,)
            self.rows = list(NOISE_TERMS)
        else:
            self.d = model.observations(batch, "accel").double().numpy()[:, None, :]       # (n, 1, T)
            self.c = np.ones(1)
            self.rows = ["sigma_0"]
        self.fixed_scale = priors.white_nugget      # a row's scale where no site samples it
        self.n, self.R, self.T = self.d.shape
        self.weights = np.ones_like(self.d)
        if self.residual == "gibbs":                                 # K_n = Q diag(lam) Q^T, fixed under NUTS
            self.K_fixed = np.einsum("nij,nj,nkj->nik", self.acc.Q, self.acc.lam, self.acc.Q)

    # -- the pieces
    def _scales(self, kern) -> np.ndarray:
        named = dict(zip(self.noise, kern[self.own:]))
        return np.array([named[k] if k in named else self.fixed_scale for k in self.rows], dtype=float)

    def _kernel(self, own):
        """``K`` (``(T, T)`` shared or ``(n, T, T)``) and its derivatives in the residual's own scales."""
        if self.residual == "gibbs":
            return self.K_fixed, []
        if self.residual == "white":
            eye = np.eye(self.T)
            return own[0] ** 2 * eye, [2.0 * own[0] * eye]
        k, dk_dell, dk_dsig = self.acc._stationary(*own)
        return k, [dk_dell, dk_dsig]

    def _sqrt_kernel(self, own) -> np.ndarray:
        """``A`` with ``A A^T = K``, ``(n, T, T)`` (eigenvalues clipped at zero: a smooth kernel is singular)."""
        K, _ = self._kernel(own)
        if self.residual == "gibbs":
            return self.acc.Q * np.sqrt(self.acc.lam)[:, None, :]
        lam, Q = np.linalg.eigh(K)
        return np.broadcast_to(Q * np.sqrt(np.clip(lam, 0.0, None))[None, :], (self.n, self.T, self.T))

    def _reduced(self, idm, kern, weights):
        """``(mean, dmean, s, prec, g, ytil, u, K, dK, L)`` at the parameters and weights: ``L`` the Cholesky of
        ``M = K + diag(1/g)`` per segment, ``None`` where it fails."""
        own = [float(x) for x in kern[:self.own]]
        s = self._scales(kern)
        mean, dmean = self.acc._idm(*idm)
        prec = weights / (s * s)[None, :, None]
        c = self.c[None, :, None]
        g = np.sum(c * c * prec, 1)                                          # (n, T)
        ytil = np.sum(c * prec * self.d, 1) / g
        u = ytil - mean
        K, dK = self._kernel(own)
        M = np.broadcast_to(K, (self.n, self.T, self.T)).copy()
        idx = np.arange(self.T)
        M[:, idx, idx] += 1.0 / g
        L = _cholesky(M)
        return mean, dmean, s, prec, g, ytil, u, K, dK, L

    # -- the likelihood given the weights
    def __call__(self, idm, kern, per_segment: bool = False):
        """``(ll, d ll / d idm, d ll / d kern)`` given the current weights; ``ll = -inf`` outside the support."""
        fail = (-math.inf, None, None)
        with np.errstate(all="ignore"):
            mean, dmean, s, prec, g, ytil, u, K, dK, L = self._reduced(idm, kern, self.weights)
            if L is None or not np.all(np.isfinite(mean)):
                return fail
            Linv = _batched_tri_inv(L)
            alpha = np.matmul(Linv.transpose(0, 2, 1), np.matmul(Linv, u[..., None]))[..., 0]   # M^-1 u
            diag_Minv = np.sum(Linv * Linv, 1)                               # (n, T)
            c = self.c[None, :, None]
            dev = self.d - c * ytil[:, None, :]                              # d_it - c_i y~_t
            ll = (-0.5 * np.sum(u * alpha) - np.sum(np.log(np.diagonal(L, axis1=1, axis2=2)))
                  - 0.5 * (self.R * self.n * self.T * _LOG_2PI - np.sum(np.log(prec)) + np.sum(np.log(g))
                           + np.sum(prec * dev * dev)))
            if not math.isfinite(ll):
                return fail
            # the kernel's own scales: d ll / d K = (alpha alpha^T - M^-1) / 2 per segment
            g_own = []
            if dK:                                        # a kernel shared by the segments: sum_n M_n^-1 by one product
                flat = Linv.reshape(-1, self.T)
                G = 0.5 * (alpha.T @ alpha - flat.T @ flat)
                g_own = [float(np.sum(G * dk)) for dk in dK]
            # the noise scales through prec_it = w_it / s_i^2
            h = 0.5 * (alpha * alpha - diag_Minv)                            # d ll / d (1/g_t)
            d_prec = (-alpha[:, None, :] * c * dev / g[:, None, :] - h[:, None, :] * c * c / (g * g)[:, None, :]
                      - 0.5 * (-1.0 / prec + c * c / g[:, None, :] + dev * dev))
            d_s = np.sum(d_prec * prec, (0, 2)) * (-2.0 / s)
            g_noise = [d_s[self.rows.index(k)] for k in self.noise]
            if per_segment:
                g_idm = np.stack([np.sum(dm * alpha, -1) for dm in dmean])  # (5, n)
            else:
                g_idm = np.array([float(np.vdot(dm, alpha)) for dm in dmean])
            g_out = np.array(g_own + g_noise, dtype=float)
        if not (np.all(np.isfinite(g_out)) and np.all(np.isfinite(g_idm))):
            return fail
        return float(ll), g_idm, g_out

    # -- the Gibbs steps of the residual and the weights
    def update(self, idm, kern, rng) -> None:
        """Draw ``f | theta, lambda, y``, then ``lambda | f, theta, y`` (the module's steps 2 and 3)."""
        with np.errstate(all="ignore"):
            mean, _, s, prec, g, ytil, u, K, _, L = self._reduced(idm, kern, self.weights)
            if L is None:
                return
            own = [float(x) for x in kern[:self.own]]
            A = self._sqrt_kernel(own)
            f0 = np.einsum("nij,nj->ni", A, rng.standard_normal((self.n, self.T)))
            eps = rng.standard_normal((self.n, self.T)) / np.sqrt(g)
            resid = u - f0 - eps
            Linv = _batched_tri_inv(L)
            x = np.matmul(Linv.transpose(0, 2, 1), np.matmul(Linv, resid[..., None]))[..., 0]  # M^-1 (u - f0 - eps)
            f = f0 + (np.einsum("ij,nj->ni", K, x) if np.ndim(K) == 2 else np.einsum("nij,nj->ni", K, x))
            e = self.d - self.c[None, :, None] * (mean + f)[:, None, :]
            rate = 0.5 * self.nu + 0.5 * e * e / (s * s)[None, :, None]
            w = rng.gamma(0.5 * (self.nu + 1.0), 1.0 / rate)
            if np.all(np.isfinite(w)) and np.all(w > 0):
                self.weights = w

    def reset(self) -> None:
        """The weights of a new chain: 1 (Gaussian noise)."""
        self.weights = np.ones_like(self.d)

    # -- the marginal over the weights, per segment
    def variational_weights(self, idm, kern, iterations: int | None = None) -> np.ndarray:
        """``E_q lambda`` ``(n, R, T)`` by ``iterations`` (default the spec's ``weight_iterations``) updates of the
        coordinate ascent of :func:`~bayes_cf.likelihoods.student_t.noise_weights`."""
        omega = np.ones_like(self.d)
        alpha_q = 0.5 * (self.nu + 1.0)
        with np.errstate(all="ignore"):
            for _ in range(max(1, self.iterations if iterations is None else int(iterations))):
                mean, _, s, prec, g, ytil, u, K, _, L = self._reduced(idm, kern, omega)
                if L is None:
                    break
                Linv = _batched_tri_inv(L)
                Minv_u = np.matmul(Linv.transpose(0, 2, 1), np.matmul(Linv, u[..., None]))[..., 0]
                diag_Minv = np.sum(Linv * Linv, 1)
                f_mean = u - Minv_u / g                                        # E[f | y] given the weights
                f_var = (1.0 - diag_Minv / g) / g
                c = self.c[None, :, None]
                e2 = (self.d - c * (mean + f_mean)[:, None, :]) ** 2 + c * c * f_var[:, None, :]
                omega = alpha_q / (0.5 * self.nu + 0.5 * e2 / (s * s)[None, :, None])
        return omega

    def marginal_segment_ll(self, idm, kern, rng, samples: int = MARGINAL_SAMPLES, proposal_df: float = 8.0,
                            proposal_iterations: int = 3):
        """``((n,) log p(y_seg | theta), (n,) effective sample sizes)``: importance sampling over the whitened
        residual (the module's text) with ``samples`` draws of a multivariate t of ``proposal_df`` degrees of
        freedom around its posterior under the variational weights (``proposal_iterations`` updates: the
        proposal need only be near the posterior, the estimate is consistent for any)."""
        with np.errstate(all="ignore"):
            own = [float(x) for x in kern[:self.own]]
            omega = self.variational_weights(idm, kern, proposal_iterations)
            mean, _, s, prec, g, ytil, u, K, _, _ = self._reduced(idm, kern, omega)
            A = self._sqrt_kernel(own)                                        # (n, T, T)
            At = A.transpose(0, 2, 1)
            P = np.eye(self.T)[None] + np.matmul(At * g[:, None, :], A)    # the whitened posterior's precision
            LP = _cholesky(P)
            m = np.linalg.solve(P, np.matmul(At, (g * u)[..., None]))[..., 0]
            LPinv_t = _batched_tri_inv(LP).transpose(0, 2, 1)
            # z = m + L_P^-T eps * sqrt(df / chi2): a multivariate t with scale P^-1
            eps = rng.standard_normal((self.n, self.T, samples))
            chi = rng.chisquare(proposal_df, samples)
            k = np.sqrt(proposal_df / chi)
            z = m[..., None] + np.matmul(LPinv_t, eps) * k                     # (n, T, samples)
            T = self.T
            # log q(z): the t density with scale P^-1; (z - m)^T P (z - m) = |eps|^2 k^2
            maha = (np.sum(eps * eps, 1) * k * k).T                           # (samples, n)
            logdet = np.sum(np.log(np.diagonal(LP, axis1=1, axis2=2)), -1)   # half of log det P, (n,)
            log_q = (gammaln(0.5 * (proposal_df + T)) - gammaln(0.5 * proposal_df) - 0.5 * T * math.log(proposal_df * math.pi)
                     + logdet - 0.5 * (proposal_df + T) * np.log1p(maha / proposal_df))
            log_prior = -0.5 * np.sum(z * z, 1).T - 0.5 * T * _LOG_2PI
            f = np.matmul(A, z).transpose(2, 0, 1)                          # (samples, n, T)
            nu = self.nu
            scaled = (self.d - self.c[None, :, None] * mean[:, None, :]) / s[None, :, None]   # (n, R, T)
            x = scaled[None] - (self.c / s)[None, None, :, None] * f[:, :, None, :]
            const = self.R * T * (gammaln(0.5 * (nu + 1.0)) - gammaln(0.5 * nu) - 0.5 * math.log(nu * math.pi))
            log_t = const - T * np.sum(np.log(s)) - 0.5 * (nu + 1.0) * np.sum(np.log1p(x * x / nu), (2, 3))
            log_w = log_t + log_prior - log_q                                 # (samples, n)
            ll = logsumexp(log_w, 0) - math.log(samples)
            w = np.exp(log_w - log_w.max(0))
            ess = w.sum(0) ** 2 / np.sum(w * w, 0)
        return np.where(np.isfinite(ll), ll, -math.inf), ess

    def segment_ll(self, idm, kern, rng=None, samples: int = MARGINAL_SAMPLES) -> np.ndarray:
        """``(n,)`` the marginal log-likelihood of each segment (:meth:`marginal_segment_ll`; the same importance
        draws at every ``theta`` unless ``rng`` is given, so that its noise does not vary from draw to draw)."""
        rng = np.random.default_rng(0) if rng is None else rng
        return self.marginal_segment_ll(idm, kern, rng, samples)[0]


def augmented(pot) -> bool:
    """Whether a potential's likelihood carries weights that Gibbs steps update (Student-t noise)."""
    return isinstance(getattr(pot, "lik", None), WeightedClosedForm)


def chain_copy(pot):
    """A copy of ``pot`` with its own weights, reset to 1: each chain's Gibbs steps change only its own."""
    out = copy.copy(pot)
    out.lik = copy.copy(pot.lik)
    out.lik.reset()
    return out


def _parameters(pot, q):
    """``(idm, kern)`` of the flat point ``q`` in the likelihood's arguments (pooled or hierarchical)."""
    from bayes_cf.fitting.potentials import HierarchicalIDMPotential, split_flat

    q = np.asarray(q, dtype=float)
    if isinstance(pot, HierarchicalIDMPotential):
        import torch

        with torch.no_grad():
            qt = torch.as_tensor(q, dtype=torch.float64)
            p = split_flat(qt, pot.layout)
            _, theta_seg = pot.hierarchy(p)
            lay = pot.kernel_layout
            zfull = np.zeros(len(lay.names))
            zfull[lay.free] = [float(p[f"z_{k}"]) for k in pot.kernel_sites]
            kern = lay.median * np.exp(lay.log_sd * zfull)
        return theta_seg.numpy().T[:, :, None], kern
    theta = pot.layout.theta(q)
    return theta[:5], theta[5:]


def _noise_sites(pot) -> list:
    """``(row, index in q, log_sd)`` of every sampled noise scale of the potential's flat point."""
    from bayes_cf.fitting.potentials import HierarchicalIDMPotential

    lik, out = pot.lik, []
    if isinstance(pot, HierarchicalIDMPotential):
        offsets, i = {}, 0
        for name, shape in pot.layout:
            offsets[name] = i
            i += int(np.prod(shape))
        lay = pot.kernel_layout
        for k in lik.noise:
            if f"z_{k}" in offsets:
                out.append((lik.rows.index(k), offsets[f"z_{k}"], float(lay.log_sd[lay.names.index(k)])))
        return out
    for k in lik.noise:
        if k in pot.sites:
            out.append((lik.rows.index(k), pot.sites.index(k), float(pot.layout.log_sd[pot.layout.names.index(k)])))
    return out


def rescale_noise(pot, q, rng) -> np.ndarray:
    """A move along the ridge of a noise scale and its weights (marginal augmentation): ``s_i -> s_i e^k`` with
    ``lambda_i -> lambda_i e^(2k)`` leaves the likelihood unchanged, so ``k`` is drawn from its conditional
    ``-(z_i + k / l_i)^2 / 2 + nu N k - nu e^(2k) sum(lambda_i) / 2`` (the prior of ``z_i``, the weights' Gamma
    prior and their Jacobian ``e^(2kN)``, ``N`` weights of the row) by an independence Metropolis step from its
    Laplace approximation. Without it the chain crawls along that ridge (the weights and the scale explain the
    same spread). Returns the new flat point."""
    lik, q = pot.lik, np.array(q, dtype=float)
    nu, N = lik.nu, lik.n * lik.T
    for row, i, ell in _noise_sites(pot):
        lam_sum = float(lik.weights[:, row].sum())
        z0 = q[i]

        def logp(k):
            return -0.5 * (z0 + k / ell) ** 2 + nu * N * k - 0.5 * nu * math.exp(2.0 * k) * lam_sum

        k = 0.0
        for _ in range(20):                                            # Newton steps to the mode (concave)
            grad = -(z0 + k / ell) / ell + nu * N - nu * math.exp(2.0 * k) * lam_sum
            hess = -1.0 / ell ** 2 - 2.0 * nu * math.exp(2.0 * k) * lam_sum
            step = grad / hess
            k -= step
            if abs(step) < 1e-12:
                break
        sd = 1.0 / math.sqrt(-(-1.0 / ell ** 2 - 2.0 * nu * math.exp(2.0 * k) * lam_sum))
        prop = k + sd * rng.standard_normal()

        def logq(x):
            return -0.5 * ((x - k) / sd) ** 2

        if math.log(rng.uniform()) < logp(prop) - logp(0.0) + logq(0.0) - logq(prop):
            q[i] = z0 + prop / ell
            lik.weights[:, row] *= math.exp(2.0 * prop)
    return q


def gibbs_update(pot, q, rng) -> np.ndarray:
    """The Gibbs steps at the chain's point ``q`` (after a NUTS transition): the residual and the weights, then
    each sampled noise scale rescaled with its weights (:func:`rescale_noise`). Returns the new point."""
    idm, kern = _parameters(pot, q)
    pot.lik.update(idm, kern, rng)
    return rescale_noise(pot, q, rng)
