"""NUTS over a closed-form potential: Pyro's sampler, recording the statistics the report needs.

:func:`nuts_chain` runs Pyro's ``NUTS(potential_fn=...)`` (multinomial NUTS, dual-averaging step size and
windowed mass-matrix adaptation) on a NumPy potential ``U(q) -> (U, dU/dq)`` such as
:class:`~bayes_cf.fitting.potentials.PooledIDMPotential`: the potential enters as a torch function whose
gradient is the closed form, so no model is traced. The project had its own NumPy NUTS here; measured beside
this one on the same potential (``benchmarks/nuts_pyro_potential.py``) it was 3-4x faster only on
toy problems of 1,000-2,000 steps and no faster on data of realistic size, where the potential dominates,
so Pyro's sampler runs it.

:class:`RecordingNUTS` is Pyro's NUTS with per-iteration statistics (leapfrog steps, tree depth, acceptance,
divergence, step size, energy), for ArviZ's ``sample_stats``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from pyro.infer import MCMC, NUTS

__all__ = ["RecordingNUTS", "nuts_chain"]


class RecordingNUTS(NUTS):
    """Pyro's NUTS, recording per-iteration statistics: leapfrog steps, tree depth, mean acceptance,
    divergence, step size and the Hamiltonian after the momentum refresh (for BFMI)."""

    def setup(self, warmup_steps, *args, **kwargs):
        self.stats = []
        super().setup(warmup_steps, *args, **kwargs)

    def _sample_r(self, name):
        r, r_unscaled = super()._sample_r(name)
        self._kinetic_now = float(self._kinetic_energy(r_unscaled))
        return r, r_unscaled

    def _build_basetree(self, *args, **kwargs):
        tree = super()._build_basetree(*args, **kwargs)
        self._steps_now += 1
        self._acc_now += float(tree.sum_accept_probs)
        return tree

    def sample(self, params):
        self._steps_now, self._acc_now, self._kinetic_now = 0, 0.0, float("nan")
        _, pe, _ = self._fetch_from_cache()
        n_div = len(self._divergences)
        out = super().sample(params)
        _, pe_new, _ = self._fetch_from_cache()
        n = max(self._steps_now, 1)
        self.stats.append({
            "n_steps": self._steps_now, "tree_depth": int(math.ceil(math.log2(n + 1))) if self._steps_now else 0,
            "acceptance_rate": self._acc_now / n, "diverging": len(self._divergences) > n_div,
            "step_size": float(self.step_size),
            "energy": (float(pe) if pe is not None else float("nan")) + self._kinetic_now,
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
