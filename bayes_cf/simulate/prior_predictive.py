"""The prior predictive check of a Bayesian IDM: rollouts with parameters drawn from the priors.

It simulates, so it lives here, with the simulator; :func:`bayes_cf.fitting.fit_bayes` runs it when it is
given it (``prior_check=prior_predictive_check``), as ``bayes-cf fit`` and the grid do.
"""

from __future__ import annotations

import numpy as np

from bayes_cf.data.table import PairTable
from bayes_cf.means import IDM_PARAMS
from bayes_cf.model import CarFollowingModel
from bayes_cf.model.priors import Priors
from bayes_cf.simulate.rollout import forecast_starts, simulate_rollouts

__all__ = ["prior_predictive_check"]


def prior_predictive_check(model: CarFollowingModel, table: PairTable, priors: Priors, n_draws: int = 100,
                           horizon: float = 10.0, seed: int = 0, max_starts: int = 5) -> dict:
    """Simulate rollouts with parameters drawn from the priors; report implausible outcomes.

    Returns the share of rollouts with any ``|a| > 9 m/s^2``, the share that collide, and how many
    rollouts and starts that covered.
    """
    rng = np.random.default_rng(seed)
    names = list(IDM_PARAMS) + [k for k in ("lengthscale", "sigma", "sigma_0")
                                if k != "lengthscale" or k in model.residual.sampled_scales]
    draws = priors.draw(n_draws, rng, names=names)
    draws.update({k: np.full(n_draws, v) for k, v in priors.held().items() if k in names})
    starts = forecast_starts(table, 60, every=10.0, horizon=horizon)
    if len(starts) == 0:
        return {"rollouts": 0, "note": "no pair long enough for a prior predictive check"}
    starts = starts.iloc[np.linspace(0, len(starts) - 1, min(max_starts, len(starts))).astype(int)]
    ro = simulate_rollouts(model, table, samples=n_draws, horizon=horizon, seed=seed, starts=starts,
                           draws=draws, keep_scales=False, observed="latent")  # the physical states
    big = (np.abs(ro.sim["a"]) > 9.0).any(-1)
    return {"rollouts": ro.n_rollouts, "starts": len(starts), "share_abs_a_over_9": float(big.mean()),
            "share_collisions": float(ro.collided.mean()),
            "share_implausible": float((big | ro.collided).mean())}
