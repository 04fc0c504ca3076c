"""A lean NUTS for the pooled Bayesian IDM: a closed-form potential and a NumPy sampler.

Pyro's NUTS re-traces the model and autograds through it at every leapfrog step, a few milliseconds for a
model whose arithmetic takes tens of microseconds. Here the same posterior is evaluated directly:

* :class:`PooledIDMPotential`: ``U(z) = |z|^2 / 2 - log p(a | theta(z))`` over the standard-normal sites
  ``z_<name>`` of :class:`~bayes_cf.fitting.bayes.BayesianIDM` (``theta = median * exp(log_sd * z)``), with
  its gradient in closed form (the IDM's partial derivatives; ``C^-1 r`` and
  ``(alpha alpha^T - C^-1) / 2`` for the Gaussian). The segments of a stationary kernel share one time
  grid, so they share one ``T x T`` covariance and one Cholesky; under NUTS the Gibbs kernel's context
  network is fixed, so each segment's ``K`` is fixed and is diagonalised once, and only the nugget moves.
  It equals Pyro's potential for the same model up to a constant (tested).
* :func:`nuts_chain`: the multinomial No-U-Turn sampler (Hoffman and Gelman 2014; Betancourt 2017) with
  the generalised U-turn criterion and the extra checks across subtrees, a diagonal metric, dual-averaging
  step-size adaptation and Stan's windowed warm-up (initial buffer, doubling windows, terminal buffer).

The pooled and the hierarchical model (:class:`HierarchicalIDMPotential`: the likelihood in closed form
per segment, the small map from the hyper-parameters to the drivers' parameters by torch) with the
acceleration-only likelihood take this path; the multi-state likelihood goes through Pyro's NUTS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["HierarchicalIDMPotential", "PooledIDMPotential", "nuts_chain", "potential_for", "supports"]

IDM = ("v0", "T", "s0", "a", "b")
DIVERGENCE = 1000.0


#: Residuals whose likelihood the lean sampler has in closed form; others run on Pyro's NUTS.
CLOSED_FORMS = ("gibbs", "matern52", "se", "white")


def supports(bm) -> bool:
    """Whether the lean sampler takes this Bayesian model (the acceleration-only likelihood, a residual of
    :data:`CLOSED_FORMS`)."""
    return bm.model.spec.likelihood == "accel" and bm.model.spec.residual in CLOSED_FORMS


def potential_for(bm, batch):
    """The lean potential of a Bayesian IDM: pooled or hierarchical."""
    return HierarchicalIDMPotential(bm, batch) if bm.hierarchical else PooledIDMPotential(bm, batch)


def _kernel_sites(residual: str) -> list:
    if residual in ("se", "matern52"):
        return ["lengthscale", "sigma", "sigma_0"]
    return ["sigma"] if residual == "white" else ["sigma_0"]


class _Likelihood:
    """``log p(a | IDM parameters, kernel parameters)`` and its gradient, in closed form.

    The IDM parameters may be per segment (arrays of shape ``(n, 1)``); the gradient then is per segment.
    """

    def __init__(self, bm, batch):
        from bayes_cf.model.car_following import white_nugget

        if not supports(bm):
            raise ValueError("the lean potential takes the acceleration-only likelihood and the residuals "
                             f"{', '.join(CLOSED_FORMS)}")
        model = bm.model
        self.residual = model.spec.residual
        x = batch.context[:, batch.warmup:].double().numpy()
        self.s, self.dv, self.v = x[..., 0], x[..., 1], x[..., 2]
        self.y = model.observations(batch, "accel").double().numpy()
        self.n, self.T = self.y.shape
        self.kernel_sites = _kernel_sites(self.residual)
        if self.residual == "white":
            self.white_nugget2 = white_nugget(model.spec) ** 2
        elif self.residual == "gibbs":  # the network's K per segment, fixed under NUTS; the nugget sampled
            with torch.no_grad():  # the kernels' forward gives dense tensors
                K = model.covariance(batch.t, model.mean_outputs(batch))
            lam, Q = np.linalg.eigh(K.double().numpy())
            self.lam, self.Q = np.clip(lam, 0.0, None), Q
        else:
            t = batch.t.double().numpy()
            r = np.abs(t[:, :, None] - t[:, None, :])
            if not np.allclose(r, r[:1], atol=1e-9):
                raise ValueError("the segments' time grids differ: the lean potential needs one shared grid")
            self.r = r[0]

    def _idm(self, v0, T, s0, a, b):
        """The IDM mean ``(n, T)`` and its partial derivatives ``(5, n, T)`` (``max(0, .)``'s subgradient 0)."""
        s, dv, v = self.s, self.dv, self.v
        i2 = v * dv * (0.5 / np.sqrt(a * b))
        inter = v * T + i2
        on = inter > 0
        s_star = s0 + np.where(on, inter, 0.0)
        ratio = s_star / s
        vv = (v / v0) ** 4
        base = 1.0 - vv - ratio ** 2
        c = -2.0 * a * ratio / s                          # d mean / d s_star
        c_on = np.where(on, c, 0.0)
        grads = (a * 4.0 * vv / v0,                       # v0
                 c_on * v,                                # T
                 c,                                       # s0
                 base - c_on * i2 / (2.0 * a),            # a
                 -c_on * i2 / (2.0 * b))                  # b
        return a * base, grads

    def _stationary(self, ell, sig):
        r = self.r
        if self.residual == "se":
            k = sig * sig * np.exp(-0.5 * (r / ell) ** 2)
            dk_dell = k * r * r / ell ** 3
        else:  # Matérn-5/2
            u = math.sqrt(5.0) * r / ell
            e = np.exp(-u)
            k = sig * sig * (1.0 + u + u * u / 3.0) * e
            dk_dell = sig * sig * u * u * (1.0 + u) / (3.0 * ell) * e
        return k, dk_dell, 2.0 * k / sig

    def segment_ll(self, idm, kern) -> np.ndarray:
        """``(n,)`` log-likelihood of each segment (no gradient); ``-inf`` everywhere outside the support."""
        with np.errstate(all="ignore"):
            mean, _ = self._idm(*idm)
            res = self.y - mean
            const = 0.5 * self.T * math.log(2.0 * math.pi)
            if self.residual == "white":
                var = kern[0] ** 2 + self.white_nugget2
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

    def __call__(self, idm, kern, per_segment: bool = False):
        """``(ll, d ll / d idm, d ll / d kern)`` for IDM parameters ``idm`` (5 scalars, or ``(5, n, 1)`` per
        segment) and kernel parameters ``kern`` (in the order of ``kernel_sites``); the IDM gradient is
        ``(5,)``, or ``(5, n)`` with ``per_segment``; ``ll = -inf`` outside the support."""
        fail = (-math.inf, None, None)
        with np.errstate(all="ignore"):
            mean, dmean = self._idm(*idm)
            if not np.all(np.isfinite(mean)):
                return fail
            res = self.y - mean
            g_k = np.zeros(len(kern))
            if self.residual == "white":
                var = kern[0] ** 2 + self.white_nugget2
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
        return float(ll), g_idm, g_k


def _lognormal(priors, names, z):
    median = np.array([priors[k][0] for k in names])
    log_sd = np.array([priors[k][1] for k in names])
    with np.errstate(over="ignore"):  # a wild warm-up proposal: zero density, not a warning
        theta = median * np.exp(log_sd * z)
    return theta, log_sd


def _in_support(theta) -> bool:
    return bool(np.all(np.isfinite(theta)) and np.all(theta > 1e-8) and np.all(theta < 1e6))


class PooledIDMPotential:
    """``U(z)`` and ``dU/dz`` of the pooled Bayesian IDM on one batch of segments.

    ``names`` are the sampled sites (``z_v0`` ... in the order of the flat vector ``z``).
    """

    def __init__(self, bm, batch):
        if bm.hierarchical:
            raise ValueError("a hierarchical model: use HierarchicalIDMPotential")
        self.lik = _Likelihood(bm, batch)
        self.priors = bm.priors
        self.sites = list(IDM) + self.lik.kernel_sites
        self.names = [f"z_{k}" for k in self.sites]
        self.dim = len(self.sites)

    def __call__(self, z: np.ndarray):
        """``(U, dU/dz)``; ``U = inf`` outside the model's support."""
        z = np.asarray(z, dtype=float)
        theta, log_sd = _lognormal(self.priors, self.sites, z)
        if not _in_support(theta):
            return math.inf, np.zeros_like(z)
        ll, g_idm, g_k = self.lik(theta[:5], theta[5:])
        if not math.isfinite(ll):
            return math.inf, np.zeros_like(z)
        g_theta = np.concatenate([g_idm, g_k])
        return 0.5 * float(z @ z) - ll, z - g_theta * log_sd * theta

    def draws_to_sites(self, q: np.ndarray) -> dict:
        """Flat draws ``(..., dim)`` to ``{z_name: (...)}``."""
        return {name: q[..., i] for i, name in enumerate(self.names)}

    def segment_ll(self, z: np.ndarray) -> np.ndarray:
        """``(n,)`` log-likelihood of each segment at the flat draw ``z`` (the pointwise values for LOO)."""
        theta, _ = _lognormal(self.priors, self.sites, np.asarray(z, dtype=float))
        return self.lik.segment_ll(theta[:5], theta[5:])


class HierarchicalIDMPotential:
    """``U`` and its gradient for the hierarchical Bayesian IDM, over the unconstrained sites.

    Sites, as in :class:`~bayes_cf.fitting.bayes.BayesianIDM`: ``z_pop`` (5), ``tau`` (5, HalfNormal(0.3),
    sampled as ``log tau``), ``L_corr`` (LKJCholesky(5, 2), sampled through torch's ``corr_cholesky``
    bijection, 10 numbers), ``z_driver`` (drivers x 5) and the pooled kernel sites. The likelihood and its
    gradient with respect to every segment's IDM parameters are closed-form (:class:`_Likelihood`); the
    small map from the sites to those parameters is differentiated by torch.
    """

    def __init__(self, bm, batch):
        import pyro.distributions as dist
        from torch.distributions import biject_to, constraints

        self.lik = _Likelihood(bm, batch)
        self.priors = bm.priors
        self.driver = bm.driver.numpy()
        self.D = bm.n_drivers
        self.kernel_sites = self.lik.kernel_sites
        self.k = len(self.kernel_sites)
        self.corr = biject_to(constraints.corr_cholesky)
        self.lkj = dist.LKJCholesky(5, torch.tensor(2.0, dtype=torch.float64))
        self.half = dist.HalfNormal(torch.full((5,), 0.3, dtype=torch.float64))
        self.median = torch.tensor([self.priors[k][0] for k in IDM], dtype=torch.float64)
        self.log_sd = torch.tensor([self.priors[k][1] for k in IDM], dtype=torch.float64)
        self.layout = [("z_pop", (5,)), ("tau", (5,)), ("L_corr", (10,)), ("z_driver", (self.D, 5))]
        self.layout += [(f"z_{k}", ()) for k in self.kernel_sites]
        self.dim = sum(int(np.prod(sh)) for _, sh in self.layout)
        self.names = [n for n, _ in self.layout]

    def _split(self, q):
        out, i = {}, 0
        for name, shape in self.layout:
            size = int(np.prod(shape))
            out[name] = q[..., i:i + size].reshape(tuple(q.shape[:-1]) + tuple(shape))
            i += size
        return out

    def __call__(self, q: np.ndarray):
        q = np.asarray(q, dtype=float)
        qt = torch.tensor(q, dtype=torch.float64, requires_grad=True)
        p = self._split(qt)
        tau = p["tau"].exp()
        L = self.corr(p["L_corr"])
        lp = (-0.5 * (p["z_pop"] ** 2).sum() - 0.5 * (p["z_driver"] ** 2).sum()
              + self.half.log_prob(tau).sum() + p["tau"].sum()
              + self.lkj.log_prob(L) + self.corr.log_abs_det_jacobian(p["L_corr"], L))
        zk = torch.stack([p[f"z_{k}"] for k in self.kernel_sites]) if self.k else qt.new_zeros(0)
        lp = lp - 0.5 * (zk ** 2).sum()
        zd = p["z_pop"] + (tau.unsqueeze(-1) * L @ p["z_driver"].unsqueeze(-1)).squeeze(-1)   # (D, 5)
        theta_seg = self.median * torch.exp(self.log_sd * zd[self.driver])                   # (n, 5)
        kmed = torch.tensor([self.priors[k][0] for k in self.kernel_sites], dtype=torch.float64)
        klsd = torch.tensor([self.priors[k][1] for k in self.kernel_sites], dtype=torch.float64)
        kern = kmed * torch.exp(klsd * zk)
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
        p = self._split(torch.as_tensor(q, dtype=torch.float64))
        out = {k: v.numpy() for k, v in p.items()}
        out["tau"] = np.exp(out["tau"])
        out["L_corr"] = self.corr(p["L_corr"]).numpy()
        return out


def _tri_inv(L: np.ndarray) -> np.ndarray:
    """``L^-1`` of a lower-triangular ``L`` (LAPACK's ``trtri``: several times faster than a triangular solve
    against the identity at the T = 50 of a segment)."""
    from scipy.linalg import lapack

    inv, info = lapack.dtrtri(L, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"trtri failed (info {info})")
    return np.tril(inv)


# -- the sampler ------------------------------------------------------------------------------------------

@dataclass
class _Point:
    q: np.ndarray
    p: np.ndarray
    U: float
    g: np.ndarray


@dataclass
class _Tree:
    left: _Point
    right: _Point
    proposal: _Point
    log_w: float
    rho: np.ndarray
    turning: bool
    diverging: bool
    sum_accept: float
    n: int


def _uturn(rho, p_left, p_right, ham) -> bool:
    return float(np.dot(ham.velocity(p_left), rho)) <= 0.0 or float(np.dot(ham.velocity(p_right), rho)) <= 0.0


class _Hamiltonian:
    """Euclidean kinetic energy ``p^T M^-1 p / 2`` with a diagonal (vector) or dense (matrix) ``M^-1``."""

    def __init__(self, potential, minv):
        self.potential = potential
        self.set_metric(minv)
        self.n_grad = 0

    def set_metric(self, minv):
        self.minv = np.asarray(minv, float)
        if self.minv.ndim == 2:  # momenta ~ N(0, M) with M = minv^-1: p = L^-T z for minv = L L^T
            self._chol = np.linalg.cholesky(self.minv)

    def velocity(self, p):
        return self.minv @ p if self.minv.ndim == 2 else self.minv * p

    def momentum(self, rng, shape):
        z = rng.standard_normal(shape)
        if self.minv.ndim == 2:
            from scipy.linalg import solve_triangular

            return solve_triangular(self._chol.T, z, lower=False)
        return z / np.sqrt(self.minv)

    def energy(self, pt: _Point) -> float:
        with np.errstate(all="ignore"):  # a diverging trajectory overflows: infinite energy, a divergence
            h = pt.U + 0.5 * float(np.dot(self.velocity(pt.p), pt.p))
        return h if math.isfinite(h) else math.inf

    def leapfrog(self, pt: _Point, eps: float) -> _Point:
        with np.errstate(all="ignore"):
            p = pt.p - 0.5 * eps * pt.g
            q = pt.q + eps * self.velocity(p)
        U, g = self.potential(q)
        self.n_grad += 1
        if not (math.isfinite(U) and np.all(np.isfinite(q))):
            return _Point(q, p, math.inf, np.zeros_like(q))
        with np.errstate(all="ignore"):
            return _Point(q, p - 0.5 * eps * g, U, g)


def _merge_checks(left: _Tree, right: _Tree, rho, ham) -> bool:
    """The U-turn criterion over the merged tree and across its two halves (Stan's extra checks)."""
    if _uturn(rho, left.left.p, right.right.p, ham):
        return True
    if _uturn(left.rho + right.left.p, left.left.p, right.left.p, ham):
        return True
    return _uturn(right.rho + left.right.p, left.right.p, right.right.p, ham)


def _build(ham: _Hamiltonian, pt: _Point, direction: int, depth: int, eps: float, H0: float, rng) -> _Tree:
    if depth == 0:
        new = ham.leapfrog(pt, direction * eps)
        H = ham.energy(new)
        dH = H - H0
        diverging = not (dH < DIVERGENCE)
        acc = math.exp(min(0.0, -dH)) if math.isfinite(dH) else 0.0
        return _Tree(new, new, new, -dH if math.isfinite(dH) else -math.inf, new.p.copy(), False, diverging, acc, 1)
    t1 = _build(ham, pt, direction, depth - 1, eps, H0, rng)
    if t1.turning or t1.diverging:
        return t1
    t2 = _build(ham, t1.right if direction > 0 else t1.left, direction, depth - 1, eps, H0, rng)
    sum_acc, n = t1.sum_accept + t2.sum_accept, t1.n + t2.n
    if t2.turning or t2.diverging:
        return _Tree(t1.left, t1.right, t1.proposal, t1.log_w, t1.rho, t2.turning, t2.diverging, sum_acc, n)
    left, right = (t1, t2) if direction > 0 else (t2, t1)
    log_w = float(np.logaddexp(t1.log_w, t2.log_w))
    proposal = t2.proposal if rng.random() < math.exp(t2.log_w - log_w) else t1.proposal  # multinomial
    rho = t1.rho + t2.rho
    return _Tree(left.left, right.right, proposal, log_w, rho, _merge_checks(left, right, rho, ham), False,
                 sum_acc, n)


def _transition(ham: _Hamiltonian, pt: _Point, eps: float, max_depth: int, rng):
    p = ham.momentum(rng, pt.q.shape)
    start = _Point(pt.q, p, pt.U, pt.g)
    H0 = ham.energy(start)
    tree = _Tree(start, start, start, 0.0, p.copy(), False, False, 0.0, 0)
    sample, n, sum_acc, diverging, depth = start, 0, 0.0, False, 0
    while depth < max_depth:
        direction = 1 if rng.random() < 0.5 else -1
        sub = _build(ham, tree.right if direction > 0 else tree.left, direction, depth, eps, H0, rng)
        n += sub.n
        sum_acc += sub.sum_accept
        depth += 1
        if sub.diverging:
            diverging = True
            break
        if sub.turning:
            break
        if rng.random() < math.exp(min(0.0, sub.log_w - tree.log_w)):  # biased progressive sampling
            sample = sub.proposal
        left, right = (tree, sub) if direction > 0 else (sub, tree)
        rho = tree.rho + sub.rho
        turning = _merge_checks(left, right, rho, ham)
        tree = _Tree(left.left, right.right, sample, float(np.logaddexp(tree.log_w, sub.log_w)), rho, turning, False,
                     0.0, 0)
        if turning:
            break
    stats = {"n_steps": n, "tree_depth": depth, "acceptance_rate": sum_acc / max(n, 1), "diverging": diverging,
             "step_size": eps, "energy": H0, "lp": -sample.U}
    return _Point(sample.q, sample.p, sample.U, sample.g), stats


def _reasonable_step(ham: _Hamiltonian, pt: _Point, eps: float, rng) -> float:
    """Hoffman and Gelman's heuristic: double (or halve) the step while one leapfrog's acceptance stays
    above (or below) 1/2."""
    p = ham.momentum(rng, pt.q.shape)
    start = _Point(pt.q, p, pt.U, pt.g)
    H0 = ham.energy(start)

    def good(e) -> bool:
        dh = H0 - ham.energy(ham.leapfrog(start, e))
        return math.isfinite(dh) and dh > math.log(0.5)

    up = good(eps)
    for _ in range(60):
        nxt = eps * 2.0 if up else eps * 0.5
        if good(nxt) != up:
            return float(eps if up else nxt)
        eps = nxt
    return float(eps)


class _DualAveraging:
    def __init__(self, eps: float, target: float):
        self.mu, self.target = math.log(10.0 * eps), target
        self.t, self.hbar, self.log_eps_bar = 0, 0.0, 0.0

    def update(self, accept: float) -> float:
        self.t += 1
        eta = 1.0 / (self.t + 10.0)
        self.hbar = (1.0 - eta) * self.hbar + eta * (self.target - accept)
        log_eps = self.mu - math.sqrt(self.t) / 0.05 * self.hbar
        w = self.t ** -0.75
        self.log_eps_bar = w * log_eps + (1.0 - w) * self.log_eps_bar
        return math.exp(log_eps)

    @property
    def final(self) -> float:
        return math.exp(self.log_eps_bar)


def warmup_windows(warmup: int) -> tuple[int, int, list]:
    """Stan's warm-up schedule: ``(initial buffer, terminal buffer, metric window ends)``."""
    init, term, base = 75, 50, 25
    if warmup < 20:
        return warmup, 0, []
    if init + base + term > warmup:
        init, term = int(0.15 * warmup), int(0.1 * warmup)
        base = warmup - init - term
    ends, start, size = [], init, base
    last = warmup - term
    while start < last:
        end = start + size
        if end + 2 * size > last:  # the next window would not fit: stretch this one to the buffer
            end = last
        ends.append(end)
        start, size = end, size * 2
    return init, term, ends


def nuts_chain(potential, q0: np.ndarray, warmup: int, draws: int, seed: int, target_accept: float = 0.8,
               max_tree_depth: int = 10, dense_mass: bool = False, progress=None):
    """Run one chain; returns ``(draws (draws, dim), stats {name: (draws,)}, info)``.

    ``potential(q) -> (U, dU/dq)``; ``q0`` a start with finite ``U``. ``dense_mass`` adapts a dense
    metric (the warm-up draws' regularised covariance) instead of a diagonal one: worth it when the
    posterior's parameters are correlated, as the IDM's are. ``progress(i)`` is called after each
    iteration, if given.
    """
    rng = np.random.default_rng(seed)
    dim = len(q0)
    minv = np.ones(dim)
    ham = _Hamiltonian(potential, minv)
    U, g = potential(np.asarray(q0, float))
    if not math.isfinite(U):
        raise ValueError("the chain's start has zero density")
    pt = _Point(np.asarray(q0, float), np.zeros(dim), U, g)
    eps = _reasonable_step(ham, pt, 1.0, rng)
    da = _DualAveraging(eps, target_accept)
    init, term, ends = warmup_windows(warmup)
    window = []
    out = np.empty((draws, dim))
    stats = []
    for i in range(warmup + draws):
        pt, st = _transition(ham, pt, eps, max_tree_depth, rng)
        if i < warmup:
            eps = da.update(st["acceptance_rate"])
            if ends and init <= i < ends[-1]:
                window.append(pt.q.copy())
            if ends and i + 1 in ends:  # a metric window closes: new metric, step size found afresh
                w = np.asarray(window)
                k = len(w)
                shrink = k / (k + 5.0)  # Stan's regularisation towards 1e-3 I
                if dense_mass and k > 1:
                    ham.set_metric(shrink * np.cov(w.T).reshape(dim, dim) + 1e-3 * (1.0 - shrink) * np.eye(dim))
                else:
                    var = w.var(0, ddof=1) if k > 1 else np.ones(dim)
                    ham.set_metric(shrink * var + 1e-3 * (1.0 - shrink))
                window = []
                eps = _reasonable_step(ham, pt, eps, rng)
                da = _DualAveraging(eps, target_accept)
            if i == warmup - 1:
                eps = da.final
        else:
            out[i - warmup] = pt.q
            stats.append(st)
        if progress is not None:
            progress(i)
    sstats = {k: np.array([s[k] for s in stats]) for k in stats[0]} if stats else {}
    return out, sstats, {"gradients": ham.n_grad, "step_size": eps, "inverse_metric": ham.minv.tolist(),
                         "dense_mass": bool(dense_mass)}
