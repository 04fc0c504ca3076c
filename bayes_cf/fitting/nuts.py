"""NUTS over a closed-form potential, recording the statistics the report needs.

:func:`nuts_chain` is the lean sampler: multinomial NUTS in NumPy (:mod:`bayes_cf.fitting.tree`).
:func:`pyro_nuts_chain`, its reference, runs Pyro's ``NUTS(potential_fn=...)`` (multinomial NUTS, dual-averaging step size and
windowed mass-matrix adaptation) on a NumPy potential ``U(q) -> (U, dU/dq)`` such as
:class:`~bayes_cf.fitting.potentials.PooledIDMPotential`: the potential enters as a torch function whose
gradient is the closed form, so no model is traced.

:class:`RecordingNUTS` is Pyro's NUTS with per-iteration statistics (leapfrog steps, tree depth, acceptance,
divergence, step size, energy), for ArviZ's ``sample_stats``, taken through Pyro's public hooks (the
kernel's mass-matrix adapter and potential function, its step size and diagnostics).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from pyro.infer import MCMC, NUTS
from pyro.infer.mcmc.adaptation import BlockMassMatrix

from bayes_cf.fitting.tree import nuts

__all__ = ["RecordingMassMatrix", "RecordingNUTS", "WatchedPotential", "nuts_chain", "pyro_nuts_chain"]


def _kinetic(r_unscaled: dict) -> torch.Tensor:
    """``|r|^2 / 2`` of an unscaled momentum, summed as Pyro's HMC sums it."""
    energy = 0.0
    for value in r_unscaled.values():
        energy = energy + value.dot(value)
    return 0.5 * energy


class RecordingMassMatrix(BlockMassMatrix):
    """Pyro's block mass matrix, reporting the kinetic energy of every momentum it scales (a momentum refresh)
    and unscales (a leapfrog step) to ``kernel``'s :meth:`RecordingNUTS.refreshed` and
    :meth:`RecordingNUTS.stepped`."""

    def __init__(self, kernel: "RecordingNUTS"):
        super().__init__()
        self.kernel = kernel

    def scale(self, r_unscaled, r_prototype):
        self.kernel.refreshed(_kinetic(r_unscaled))
        return super().scale(r_unscaled, r_prototype)

    def unscale(self, r):
        u = super().unscale(r)
        self.kernel.stepped(_kinetic(u))
        return u


class WatchedPotential:
    """A potential ``U(params)`` that reports each value it returns to ``kernel``'s :meth:`RecordingNUTS.evaluated`
    (NaN when it raised)."""

    def __init__(self, fn, kernel: "RecordingNUTS"):
        self.fn, self.kernel = fn, kernel

    def __call__(self, params):
        self.kernel.evaluated(params, None)
        pe = self.fn(params)
        self.kernel.evaluated(params, pe)
        return pe


class _Iteration:
    """What one NUTS transition did: the Hamiltonian at the refresh, and each leapfrog step's acceptance."""

    def __init__(self, pe_start):
        self.pe_start, self.kinetic, self.closed = pe_start, None, False
        self.pe_last = None
        self.points = []  # (params, U) of every potential evaluated in the transition
        self.steps, self.accept = 0, 0.0

    def energy(self):
        return self.kinetic + self.pe_start  # the order of Pyro's NUTS: the same float


class RecordingNUTS(NUTS):
    """Pyro's NUTS, recording per-iteration statistics: leapfrog steps, tree depth, mean acceptance,
    divergence, step size and the Hamiltonian after the momentum refresh (for BFMI).

    It uses Pyro's public extension points only: the kernel's ``mass_matrix_adapter`` (a
    :class:`RecordingMassMatrix` sees every momentum), its ``potential_fn`` (a :class:`WatchedPotential` sees
    every potential energy), its ``step_size`` and ``diagnostics()``. A leapfrog step's acceptance is
    ``min(1, exp(H_0 - H))`` from those, as the sampler computes it. ``stats`` holds one dict per iteration.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.mass_matrix_adapter = RecordingMassMatrix(self)
        self.stats, self.now, self.pe_current = [], None, None
        self.iteration, self.warmup, self.divergences_seen = 0, 0, 0

    def setup(self, warmup_steps, *args, **kwargs):
        self.stats, self.now, self.pe_current = [], None, None
        self.iteration, self.warmup, self.divergences_seen = 0, int(warmup_steps), 0
        if self.model is None:  # the setup's first evaluation is the start's potential
            self.potential_fn = self.watched(self.potential_fn)
        super().setup(warmup_steps, *args, **kwargs)
        if self.model is not None:  # the model's potential exists once set up
            try:
                self.pe_current = self.potential_fn(self.initial_params).detach()
            except Exception:  # the setup evaluated it already: Pyro's handlers made it NaN
                self.pe_current = torch.tensor(float("nan"))
            self.potential_fn = self.watched(self.potential_fn)

    def watched(self, fn):
        """``fn`` as a :class:`WatchedPotential` of this kernel (once)."""
        return fn if isinstance(fn, WatchedPotential) else WatchedPotential(fn, self)

    # -- what the hooks report
    def evaluated(self, params, pe) -> None:
        """A potential evaluation: ``pe`` at ``params`` (``None`` just before, so that one that raises is NaN).
        Outside a transition only the first (the start's, during :meth:`setup`) is kept."""
        if self.now is None:
            if pe is not None and self.pe_current is None:
                self.pe_current = pe.detach()
            return
        if self.now.closed:
            return
        if pe is None:  # a potential that raises is NaN to the sampler
            self.now.pe_last = float("nan")
            return
        pe = pe.detach()
        self.now.pe_last = pe
        self.now.points.append(({k: v.detach() for k, v in params.items()}, pe))

    def refreshed(self, kinetic) -> None:
        """A momentum refresh with this kinetic energy: the transition's first; a second one closes it."""
        if self.now is None:
            return
        if self.now.kinetic is None:
            self.now.kinetic = kinetic
        else:  # a second refresh in a transition: the adaptation's step-size search, not the tree
            self.now.closed = True

    def stepped(self, kinetic) -> None:
        """A leapfrog step ending at this kinetic energy (and the potential evaluated last): its acceptance
        ``min(1, exp(H_0 - H))``, with a NaN Hamiltonian as infinite."""
        now = self.now
        if now is None or now.closed or now.kinetic is None:
            return
        energy_new = now.pe_last + kinetic
        if bool(torch.isnan(energy_new)):  # as the sampler treats it: a divergent step
            energy_new = torch.full_like(energy_new, float("inf"))
        accept = (-(energy_new - now.energy())).exp().clamp(max=1.0)
        now.steps += 1
        now.accept += float(accept)

    def potential_at(self, z, now: _Iteration):
        """``U`` at the transition's result: a point it evaluated, or the start."""
        for params, pe in reversed(now.points):
            if params.keys() == z.keys() and all(torch.equal(params[k], z[k]) for k in z):
                return pe
        return now.pe_start

    def sample(self, params):
        """Pyro's transition, then its statistics appended to :attr:`stats`."""
        now = self.now = _Iteration(self.pe_current)
        try:
            out = super().sample(params)
        finally:
            self.now = None
        diverging = False
        if self.iteration >= self.warmup:  # Pyro counts divergences after the warm-up only
            n_div = len(self.diagnostics()["divergences"])
            diverging, self.divergences_seen = n_div > self.divergences_seen, n_div
        self.iteration += 1
        pe_new = self.potential_at(out, now) if out else None
        self.pe_current = pe_new
        n = max(now.steps, 1)
        pe = float(now.pe_start) if now.pe_start is not None else float("nan")
        kin = float(now.kinetic) if now.kinetic is not None else float("nan")
        self.stats.append({
            "n_steps": now.steps, "tree_depth": int(math.ceil(math.log2(n + 1))) if now.steps else 0,
            "acceptance_rate": now.accept / n, "diverging": diverging,
            "step_size": float(self.step_size), "energy": pe + kin,
            "lp": -float(pe_new) if pe_new is not None else float("nan")})
        return out


class _Potential(torch.autograd.Function):
    """``U(q)`` of a NumPy potential as a torch function; its backward is the potential's own gradient."""

    @staticmethod
    def forward(ctx, q, potential, counter):
        with torch.enable_grad():  # a potential may differentiate a small map itself (the hierarchical one)
            U, g = potential(q.detach().numpy())
        counter[0] += 1
        ctx.save_for_backward(torch.as_tensor(np.asarray(g, dtype=float), dtype=q.dtype))
        return torch.tensor(float(U), dtype=q.dtype)

    @staticmethod
    def backward(ctx, grad_out):
        (g,) = ctx.saved_tensors
        return grad_out * g, None, None


def nuts_chain(potential, q0: np.ndarray, warmup: int, draws: int, seed: int, target_accept: float = 0.8,
               max_tree_depth: int = 10, dense_mass: bool = False, progress: bool = False, between=None):
    """One chain of the lean sampler on ``potential(q) -> (U, dU/dq)`` from ``q0``: multinomial NUTS with Stan's
    adaptation in NumPy (:func:`bayes_cf.fitting.tree.nuts`, which documents the arguments and the result).
    :func:`pyro_nuts_chain` runs Pyro's kernel on the same potential (its reference)."""
    return nuts(potential, q0, warmup, draws, seed, target_accept=target_accept, max_tree_depth=max_tree_depth,
                dense_mass=dense_mass, progress=progress, between=between)


def pyro_nuts_chain(potential, q0: np.ndarray, warmup: int, draws: int, seed: int, target_accept: float = 0.8,
                    max_tree_depth: int = 10, dense_mass: bool = False, progress: bool = False):
    """Run one chain of Pyro's NUTS on ``potential(q) -> (U, dU/dq)`` from ``q0``.

    Returns ``(draws (draws, dim), stats {name: (draws,)}, info)``; ``U = inf`` outside the support is a
    divergent transition. ``dense_mass`` adapts a dense mass matrix (the IDM's parameters are correlated).
    ``progress`` shows Pyro's progress bar.
    """
    q0 = np.asarray(q0, dtype=float)
    if not math.isfinite(potential(q0)[0]):
        raise ValueError("the chain's start has zero density")
    counter = [0]

    def potential_fn(params):
        return _Potential.apply(params["q"], potential, counter)

    kernel = RecordingNUTS(potential_fn=potential_fn, target_accept_prob=target_accept, max_tree_depth=max_tree_depth,
                           adapt_step_size=True, adapt_mass_matrix=True, full_mass=bool(dense_mass))
    torch.manual_seed(int(seed))
    mcmc = MCMC(kernel, num_samples=int(draws), warmup_steps=int(warmup),
                initial_params={"q": torch.as_tensor(q0, dtype=torch.float64)}, disable_progbar=not progress)
    mcmc.run()
    out = mcmc.get_samples()["q"].detach().numpy().reshape(int(draws), -1)
    recorded = kernel.stats[-int(draws):] if draws else []
    stats = {k: np.array([s[k] for s in recorded]) for k in recorded[0]} if recorded else {}
    inv = next(iter(kernel.inverse_mass_matrix.values())).detach().numpy()
    return out, stats, {"gradients": counter[0], "step_size": float(kernel.step_size), "inverse_metric": inv.tolist(),
                        "dense_mass": bool(dense_mass)}
