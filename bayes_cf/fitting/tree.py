"""Multinomial NUTS in NumPy over a closed-form potential: the lean sampler's tree builder and adaptation.

The algorithm is Stan's (Betancourt 2017, "A conceptual introduction to Hamiltonian Monte Carlo", appendix A;
Hoffman and Gelman 2014 for the dual averaging): trajectories doubled forwards or backwards at random, states
drawn from each new subtree in proportion to their density (biased progressive sampling between subtrees,
uniform multinomial inside one), the generalised no-U-turn criterion on the momenta sharpened by the inverse
metric, checked on every subtree and across the two halves of every merge, and a divergence where the energy
error passes 1,000. Warm-up adapts the step size by dual averaging towards ``target_accept`` (the mean over a
transition's leapfrog steps of ``min(1, exp(H_0 - H))``) and a diagonal or dense inverse metric from the draws of
doubling windows (Stan's: an initial fast buffer of 75 iterations, slow windows from 25 and a final fast buffer
of 50, scaled to 15 % / 75 % / 10 % of a warm-up shorter than 150), regularised towards ``1e-3`` as Stan does.

Each leapfrog step is one call of the potential ``U(q) -> (U, dU/dq)`` and a few vector operations, where
Pyro's kernel (:func:`bayes_cf.fitting.nuts.pyro_nuts_chain`) runs a torch autograd function, dictionaries of
tensors and its hooks: on the potentials of a few thousand steps that overhead was most of a chain's time.
``U = inf`` (outside the support) or NaN ends a trajectory as a divergence.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["adaptation_windows", "nuts"]

MAX_ENERGY_ERROR = 1000.0


def adaptation_windows(warmup: int) -> list[tuple[int, int]]:
    """Stan's slow windows ``(start, end)`` of the inverse metric's adaptation over ``warmup`` iterations (the
    metric is updated at each window's end); none below 20 iterations."""
    if warmup < 20:
        return []
    init, term, base = 75, 50, 25
    if init + term + base > warmup:
        init, term = int(0.15 * warmup), int(0.1 * warmup)
        base = warmup - init - term
    end_slow = warmup - term
    windows, start, size = [(init, init + base)], init + base, 2 * base
    while start < end_slow:
        end = start + size
        if end + 2 * size >= end_slow:  # the next window would not fit: this one runs to the end of the slow phase
            end = end_slow
        windows.append((start, end))
        start, size = end, 2 * size
    return windows


class _Metric:
    """The inverse metric ``Minv`` (diagonal vector or dense matrix): momentum draws, velocities, kinetic energy."""

    def __init__(self, inv, dense: bool):
        self.dense, self.inv = dense, np.asarray(inv, float)
        if dense:
            self.chol = np.linalg.cholesky(self.inv)  # Minv = L L^T, so p = L^{-T} z has covariance M = Minv^{-1}
        else:
            self.scale = 1.0 / np.sqrt(self.inv)

    def momentum(self, rng) -> np.ndarray:
        z = rng.standard_normal(self.inv.shape[0])
        if self.dense:
            return np.linalg.solve(self.chol.T, z)
        return z * self.scale

    def velocity(self, p: np.ndarray) -> np.ndarray:
        return self.inv @ p if self.dense else self.inv * p

    def kinetic(self, p: np.ndarray) -> float:
        return 0.5 * float(p @ self.velocity(p))


class _Leapfrog:
    """Leapfrog steps of size ``eps`` on ``potential`` under ``metric``, counting the potential's calls."""

    def __init__(self, potential, metric: _Metric):
        self.potential, self.metric, self.calls = potential, metric, 0

    def evaluate(self, q):
        self.calls += 1
        U, g = self.potential(q)
        U = float(U)
        if not math.isfinite(U):
            return math.inf, np.zeros_like(q)
        return U, np.asarray(g, float)

    def __call__(self, q, p, g, eps):
        p = p - 0.5 * eps * g
        q = q + eps * self.metric.velocity(p)
        U, g = self.evaluate(q)
        if not math.isfinite(U):
            return q, p, g, U
        p = p - 0.5 * eps * g
        return q, p, g, U


class _Tree:
    """A subtree: its two ends (position, momentum, sharp momentum, gradient), its proposal (position, ``U``,
    gradient), the log of its total weight, the sum of its momenta, and its steps' acceptance."""

    __slots__ = ("q_minus", "p_minus", "ps_minus", "g_minus", "q_plus", "p_plus", "ps_plus", "g_plus",
                 "q", "U", "g", "log_w", "rho", "accept", "steps", "turning", "diverging")


def _state(q, p, ps, g, U) -> _Tree:
    """A tree of the one state ``(q, p)`` (sharp momentum ``ps``, gradient ``g``, potential ``U``); weight 1,
    no steps."""
    t = _Tree()
    t.q_minus = t.q_plus = t.q = q
    t.p_minus = t.p_plus = t.rho = p
    t.ps_minus = t.ps_plus = ps
    t.g_minus = t.g_plus = t.g = g
    t.U, t.log_w, t.accept, t.steps = U, 0.0, 0.0, 0
    t.turning = t.diverging = False
    return t


def _leaf(step: _Leapfrog, q, p, g, eps, H0) -> _Tree:
    q, p, g, U = step(q, p, g, eps)
    H = U + step.metric.kinetic(p) if math.isfinite(U) else math.inf
    if math.isnan(H):
        H = math.inf
    t = _state(q, p, step.metric.velocity(p), g, U)
    t.log_w = H0 - H
    t.accept = 1.0 if H <= H0 else math.exp(H0 - H)  # 0 for an infinite H
    t.steps = 1
    t.diverging = (H - H0) > MAX_ENERGY_ERROR
    return t


def _turning(ps_minus, ps_plus, rho) -> bool:
    """The generalised no-U-turn criterion of a (sub)trajectory from its sharp end momenta and momentum sum."""
    return float(ps_plus @ rho) <= 0.0 or float(ps_minus @ rho) <= 0.0


def _merged_turning(t: _Tree, lo: _Tree, hi: _Tree) -> bool:
    """The criterion on ``t``, the merge of ``lo`` and the later ``hi``, and on each half with the first state
    of the other (Stan's extra checks)."""
    return (_turning(t.ps_minus, t.ps_plus, t.rho)
            or _turning(lo.ps_minus, hi.ps_minus, lo.rho + hi.p_minus)
            or _turning(lo.ps_plus, hi.ps_plus, hi.rho + lo.p_plus))


def _build(step: _Leapfrog, q, p, g, depth: int, eps: float, H0: float, rng) -> _Tree:
    """A subtree of ``2**depth`` leapfrog steps of signed size ``eps`` from ``(q, p, g)``, in the order taken
    (for ``eps < 0`` its ``minus`` end is the last state reached, as seen backwards in time)."""
    if depth == 0:
        return _leaf(step, q, p, g, eps, H0)
    first = _build(step, q, p, g, depth - 1, eps, H0, rng)
    if first.turning or first.diverging:
        return first
    if eps > 0:
        second = _build(step, first.q_plus, first.p_plus, first.g_plus, depth - 1, eps, H0, rng)
    else:
        second = _build(step, first.q_minus, first.p_minus, first.g_minus, depth - 1, eps, H0, rng)
    t = _merge(first, second, eps > 0, rng, progressive=False)
    if second.turning or second.diverging:
        t.turning, t.diverging = second.turning, second.diverging
        return t
    t.turning = _merged_turning(t, *((first, second) if eps > 0 else (second, first)))
    return t


def _merge(old: _Tree, new: _Tree, forward: bool, rng, progressive: bool) -> _Tree:
    """``old`` extended by ``new`` (after it in time when ``forward``); the proposal drawn from the two in
    proportion to their weights, or with ``progressive`` (the top level) by ``min(1, w_new / w_old)``."""
    t = _Tree()
    lo, hi = (old, new) if forward else (new, old)
    t.q_minus, t.p_minus, t.ps_minus, t.g_minus = lo.q_minus, lo.p_minus, lo.ps_minus, lo.g_minus
    t.q_plus, t.p_plus, t.ps_plus, t.g_plus = hi.q_plus, hi.p_plus, hi.ps_plus, hi.g_plus
    log_w = np.logaddexp(old.log_w, new.log_w)
    log_accept = new.log_w - old.log_w if progressive else new.log_w - log_w
    take = not (new.turning or new.diverging) and rng.uniform() < math.exp(min(0.0, log_accept))
    src = new if take else old
    t.q, t.U, t.g = src.q, src.U, src.g
    t.log_w = float(log_w)
    t.rho = old.rho + new.rho
    t.accept, t.steps = old.accept + new.accept, old.steps + new.steps
    t.turning = t.diverging = False
    return t


def _transition(step: _Leapfrog, q, U, g, eps: float, max_depth: int, rng) -> tuple:
    """One NUTS transition from ``(q, U, g)``: ``(q, U, g, stats)``."""
    p = step.metric.momentum(rng)
    H0 = U + step.metric.kinetic(p)
    tree = _state(q, p, step.metric.velocity(p), g, U)
    depth, diverging = 0, False
    while depth < max_depth:
        forward = rng.uniform() < 0.5
        if forward:
            sub = _build(step, tree.q_plus, tree.p_plus, tree.g_plus, depth, eps, H0, rng)
        else:
            sub = _build(step, tree.q_minus, tree.p_minus, tree.g_minus, depth, -eps, H0, rng)
        merged = _merge(tree, sub, forward, rng, progressive=True)
        if sub.turning or sub.diverging:  # the new subtree is discarded; its steps count in the statistics
            diverging = sub.diverging
            tree.accept, tree.steps = merged.accept, merged.steps
            break
        depth += 1
        lo, hi = (tree, sub) if forward else (sub, tree)
        tree = merged
        if _merged_turning(tree, lo, hi):
            break
    n = max(tree.steps, 1)
    stats = {"n_steps": tree.steps, "tree_depth": depth, "acceptance_rate": tree.accept / n,
             "diverging": diverging, "step_size": eps, "energy": H0, "lp": -tree.U}
    return tree.q, tree.U, tree.g, stats


class _DualAveraging:
    """Hoffman and Gelman's dual averaging of ``log eps`` towards an acceptance target (Stan's constants)."""

    def __init__(self, eps: float, target: float, gamma=0.05, t0=10.0, kappa=0.75):
        self.target, self.gamma, self.t0, self.kappa = target, gamma, t0, kappa
        self.restart(eps)

    def restart(self, eps: float) -> None:
        self.mu, self.t, self.h_bar, self.log_eps, self.log_eps_bar = math.log(10 * eps), 0, 0.0, math.log(eps), 0.0

    def update(self, accept: float) -> float:
        self.t += 1
        w = 1.0 / (self.t + self.t0)
        self.h_bar = (1 - w) * self.h_bar + w * (self.target - accept)
        self.log_eps = self.mu - math.sqrt(self.t) / self.gamma * self.h_bar
        eta = self.t ** -self.kappa
        self.log_eps_bar = eta * self.log_eps + (1 - eta) * self.log_eps_bar
        return math.exp(self.log_eps)

    @property
    def final(self) -> float:
        return math.exp(self.log_eps_bar)


def _reasonable_step(step: _Leapfrog, q, U, g, eps: float, rng) -> float:
    """Stan's initial step size: doubled or halved until one leapfrog step's acceptance crosses 0.8."""
    direction = 0
    for _ in range(100):
        p = step.metric.momentum(rng)
        H0 = U + step.metric.kinetic(p)
        _, p1, _, U1 = step(q, p, g, eps)
        H1 = U1 + step.metric.kinetic(p1) if math.isfinite(U1) else math.inf
        delta = H0 - H1 if not math.isnan(H1) else -math.inf
        d = 1 if delta > math.log(0.8) else -1
        if direction == 0:
            direction = d
        if d != direction:
            break
        eps = eps * 2.0 if direction == 1 else eps / 2.0
        if not 1e-10 < eps < 1e7:
            break
    return eps


def _regularised(draws: np.ndarray, dense: bool):
    """Stan's estimate of the inverse metric from a window's draws, shrunk towards ``1e-3``."""
    n = draws.shape[0]
    if dense:
        cov = np.cov(draws, rowvar=False).reshape(draws.shape[1], draws.shape[1])
        return (n / (n + 5.0)) * cov + 1e-3 * (5.0 / (n + 5.0)) * np.eye(draws.shape[1])
    return (n / (n + 5.0)) * draws.var(0, ddof=1) + 1e-3 * (5.0 / (n + 5.0))


def nuts(potential, q0: np.ndarray, warmup: int, draws: int, seed: int, target_accept: float = 0.8,
         max_tree_depth: int = 10, dense_mass: bool = False, progress: bool = False, between=None):
    """One chain of multinomial NUTS on ``potential(q) -> (U, dU/dq)`` from ``q0``: ``warmup`` adaptation
    iterations, then ``draws`` kept.

    Returns ``(draws (draws, dim), stats {name: (draws,)}, info)``: per draw ``n_steps``, ``tree_depth``,
    ``acceptance_rate``, ``diverging``, ``step_size``, ``energy`` (the Hamiltonian after the momentum refresh)
    and ``lp`` (``-U`` at the draw); ``info`` has the potential's calls (``gradients``), the final step size, the
    inverse metric and ``dense_mass``. ``progress`` shows a progress bar. ``between(q, rng)``, where given, runs
    after every transition (Gibbs steps of variables the potential conditions on, which change the potential,
    and possibly of ``q`` itself: it returns the new ``q`` or ``None``; the potential is evaluated again after).
    """
    rng = np.random.default_rng(int(seed))
    q = np.asarray(q0, float).copy()
    dim = q.shape[0]
    metric = _Metric(np.eye(dim) if dense_mass else np.ones(dim), dense_mass)
    step = _Leapfrog(potential, metric)
    U, g = step.evaluate(q)
    if not math.isfinite(U):
        raise ValueError("the chain's start has zero density")
    eps = _reasonable_step(step, q, U, g, 1.0, rng)
    adapt = _DualAveraging(eps, target_accept)
    windows = adaptation_windows(int(warmup))
    slow = (windows[0][0], windows[-1][1]) if windows else (0, 0)
    ends = {end for _, end in windows}
    window: list[np.ndarray] = []
    kept, stats = np.empty((int(draws), dim)), []
    bar = _bar(warmup + draws, progress)
    for it in range(int(warmup) + int(draws)):
        q, U, g, st = _transition(step, q, U, g, eps, int(max_tree_depth), rng)
        if between is not None:
            moved = between(q, rng)
            q = q if moved is None else np.asarray(moved, float)
            U, g = step.evaluate(q)
        if it < warmup:
            eps = adapt.update(st["acceptance_rate"])
            if slow[0] <= it < slow[1]:
                window.append(q)
            if it + 1 in ends:  # the end of a slow window: a new metric, and the step size searched again
                step.metric = _Metric(_regularised(np.array(window), dense_mass), dense_mass)
                window = []
                eps = _reasonable_step(step, q, U, g, eps, rng)
                adapt.restart(eps)
            if it + 1 == warmup:
                eps = adapt.final
        else:
            kept[it - warmup] = q
            stats.append(st)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    out = {k: np.array([s[k] for s in stats]) for k in stats[0]} if stats else {}
    inv = step.metric.inv
    return kept, out, {"gradients": step.calls, "step_size": float(eps), "inverse_metric": inv.tolist(),
                       "dense_mass": bool(dense_mass)}


def _bar(total: int, progress: bool):
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="NUTS", leave=False)
