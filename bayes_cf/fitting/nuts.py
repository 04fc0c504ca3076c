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

The pooled model with the acceleration-only likelihood takes this path; the hierarchical model and the
multi-state likelihood go through Pyro's NUTS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["PooledIDMPotential", "nuts_chain", "supports"]

IDM = ("v0", "T", "s0", "a", "b")
DIVERGENCE = 1000.0


def supports(bm) -> bool:
    """Whether the lean sampler takes this Bayesian model (pooled, acceleration-only)."""
    return not bm.hierarchical and bm.model.spec.likelihood == "accel"


class PooledIDMPotential:
    """``U(z)`` and ``dU/dz`` of the pooled Bayesian IDM on one batch of segments.

    ``names`` are the sampled sites (``z_v0`` ... in the order of the flat vector ``z``).
    """

    def __init__(self, bm, batch):
        from bayes_cf.fitting.bayes import WHITE_NUGGET

        if not supports(bm):
            raise ValueError("the lean potential takes the pooled IDM with the acceleration-only likelihood")
        model = bm.model
        self.residual = model.spec.residual
        self.priors = bm.priors
        x = batch.context[:, batch.warmup:].double().numpy()
        self.s, self.dv, self.v = x[..., 0], x[..., 1], x[..., 2]
        self.y = model.observations(batch, "accel").double().numpy()
        self.n, self.T = self.y.shape
        sites = list(IDM)
        if self.residual in ("se", "matern52"):
            sites += ["lengthscale", "sigma", "sigma_0"]
        elif self.residual == "white":
            sites += ["sigma"]
            self.white_nugget2 = WHITE_NUGGET ** 2
        else:  # gibbs: the network's K per segment, fixed; the nugget sampled
            sites += ["sigma_0"]
            with torch.no_grad():
                K = model.covariance(batch.t, model.mean_outputs(batch))
                K = K.to_dense() if hasattr(K, "to_dense") else K
            lam, Q = np.linalg.eigh(K.double().numpy())
            self.lam, self.Q = np.clip(lam, 0.0, None), Q
        self.sites = sites
        self.names = [f"z_{k}" for k in sites]
        self.median = np.array([self.priors[k][0] for k in sites])
        self.log_sd = np.array([self.priors[k][1] for k in sites])
        if self.residual in ("se", "matern52"):
            t = batch.t.double().numpy()
            r = np.abs(t[:, :, None] - t[:, None, :])
            if not np.allclose(r, r[:1], atol=1e-9):
                raise ValueError("the segments' time grids differ: the lean potential needs one shared grid")
            self.r = r[0]
        self.dim = len(sites)

    # -- the IDM and its partial derivatives -------------------------------------------------------------
    def _idm(self, v0, T, s0, a, b):
        s, dv, v = self.s, self.dv, self.v
        sq = math.sqrt(a * b)
        i2 = v * dv / (2.0 * sq)
        inter = v * T + i2
        on = inter > 0
        s_star = s0 + np.where(on, inter, 0.0)
        ratio = s_star / s
        vv = (v / v0) ** 4
        base = 1.0 - vv - ratio ** 2
        mean = a * base
        c = -2.0 * a * ratio / s                          # d mean / d s_star
        grads = np.stack([a * 4.0 * vv / v0,              # v0
                          c * np.where(on, v, 0.0),       # T
                          c,                              # s0
                          base + c * np.where(on, -i2 / (2.0 * a), 0.0),   # a
                          c * np.where(on, -i2 / (2.0 * b), 0.0)])         # b
        return mean, grads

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

    def __call__(self, z: np.ndarray):
        """``(U, dU/dz)``; ``U = inf`` outside the model's support."""
        z = np.asarray(z, dtype=float)
        with np.errstate(over="ignore"):  # a wild warm-up proposal: zero density below, not a warning
            theta = self.median * np.exp(self.log_sd * z)
        if not np.all(np.isfinite(theta)) or np.any(theta < 1e-8) or np.any(theta > 1e6):
            return math.inf, np.zeros_like(z)
        with np.errstate(all="ignore"):
            mean, dmean = self._idm(*theta[:5])
            if not np.all(np.isfinite(mean)):
                return math.inf, np.zeros_like(z)
            res = self.y - mean
            g_theta = np.zeros_like(theta)             # d log p / d theta
            if self.residual == "white":
                var = theta[5] ** 2 + self.white_nugget2
                ll = -0.5 * np.sum(res * res) / var - 0.5 * res.size * math.log(2.0 * math.pi * var)
                alpha = res / var
                g_theta[5] = (0.5 * np.sum(res * res) / var ** 2 - 0.5 * res.size / var) * 2.0 * theta[5]
            elif self.residual == "gibbs":
                s02 = theta[5] ** 2
                d = self.lam + s02                                             # (n, T)
                proj = np.einsum("nij,ni->nj", self.Q, res)                    # Q^T r
                ll = -0.5 * np.sum(proj * proj / d) - 0.5 * np.sum(np.log(d)) - 0.5 * res.size * math.log(2 * math.pi)
                alpha = np.einsum("nij,nj->ni", self.Q, proj / d)              # C^-1 r
                g_theta[5] = 0.5 * (np.sum(alpha * alpha) - np.sum(1.0 / d)) * 2.0 * theta[5]
            else:
                ell, sig, s0n = theta[5], theta[6], theta[7]
                k, dk_dell, dk_dsig = self._stationary(ell, sig)
                C = k + s0n * s0n * np.eye(self.T)
                try:
                    L = np.linalg.cholesky(C)
                except np.linalg.LinAlgError:
                    return math.inf, np.zeros_like(z)
                Linv = _tri_inv(L)
                Cinv = Linv.T @ Linv
                alpha = res @ Cinv                                             # C symmetric: rows are C^-1 r
                ll = (-0.5 * np.sum(alpha * res) - self.n * np.sum(np.log(np.diag(L)))
                      - 0.5 * res.size * math.log(2 * math.pi))
                G = 0.5 * (alpha.T @ alpha - self.n * Cinv)                    # d ll / d C
                g_theta[5] = np.sum(G * dk_dell)
                g_theta[6] = np.sum(G * dk_dsig)
                g_theta[7] = np.trace(G) * 2.0 * s0n
            g_theta[:5] = np.einsum("pnt,nt->p", dmean, alpha)
        if not np.isfinite(ll):
            return math.inf, np.zeros_like(z)
        U = 0.5 * float(z @ z) - float(ll)
        grad = z - g_theta * self.log_sd * theta
        return U, grad

    def draws_to_sites(self, q: np.ndarray) -> dict:
        """Flat draws ``(..., dim)`` to ``{z_name: (...)}``."""
        return {name: q[..., i] for i, name in enumerate(self.names)}


def _tri_inv(L: np.ndarray) -> np.ndarray:
    from scipy.linalg import solve_triangular

    return solve_triangular(L, np.eye(L.shape[0]), lower=True)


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


def _uturn(rho, p_left, p_right, minv) -> bool:
    return float(np.dot(minv * p_left, rho)) <= 0.0 or float(np.dot(minv * p_right, rho)) <= 0.0


class _Hamiltonian:
    def __init__(self, potential, minv):
        self.potential, self.minv = potential, minv
        self.n_grad = 0

    def energy(self, pt: _Point) -> float:
        h = pt.U + 0.5 * float(np.dot(self.minv * pt.p, pt.p))
        return h if math.isfinite(h) else math.inf

    def leapfrog(self, pt: _Point, eps: float) -> _Point:
        p = pt.p - 0.5 * eps * pt.g
        q = pt.q + eps * self.minv * p
        U, g = self.potential(q)
        self.n_grad += 1
        if not math.isfinite(U):
            return _Point(q, p, math.inf, np.zeros_like(q))
        return _Point(q, p - 0.5 * eps * g, U, g)


def _merge_checks(left: _Tree, right: _Tree, rho, minv) -> bool:
    """The U-turn criterion over the merged tree and across its two halves (Stan's extra checks)."""
    if _uturn(rho, left.left.p, right.right.p, minv):
        return True
    if _uturn(left.rho + right.left.p, left.left.p, right.left.p, minv):
        return True
    return _uturn(right.rho + left.right.p, left.right.p, right.right.p, minv)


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
    return _Tree(left.left, right.right, proposal, log_w, rho, _merge_checks(left, right, rho, ham.minv), False,
                 sum_acc, n)


def _transition(ham: _Hamiltonian, pt: _Point, eps: float, max_depth: int, rng):
    p = rng.standard_normal(pt.q.shape) / np.sqrt(ham.minv)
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
        turning = _merge_checks(left, right, rho, ham.minv)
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
    p = rng.standard_normal(pt.q.shape) / np.sqrt(ham.minv)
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
               max_tree_depth: int = 10, progress=None):
    """Run one chain; returns ``(draws (draws, dim), stats {name: (draws,)}, info)``.

    ``potential(q) -> (U, dU/dq)``; ``q0`` a start with finite ``U``. ``progress(i)`` is called after
    each iteration, if given.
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
                var = w.var(0, ddof=1) if k > 1 else np.ones(dim)
                ham.minv = (k / (k + 5.0)) * var + 1e-3 * (5.0 / (k + 5.0))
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
    return out, sstats, {"gradients": ham.n_grad, "step_size": eps, "inverse_metric": ham.minv.tolist()}
