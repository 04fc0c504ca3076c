"""The NumPy NUTS that bayes_cf ran until issue 13, kept here as the reference its replacement was measured
against (``nuts_pyro_potential.py``): multinomial NUTS (Hoffman and Gelman 2014; Betancourt 2017) with the
generalised U-turn criterion and the extra checks across subtrees, a diagonal or dense metric, dual-averaging
step size and Stan's windowed warm-up. Not part of the package."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DIVERGENCE = 1000.0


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
