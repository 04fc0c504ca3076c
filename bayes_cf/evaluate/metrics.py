"""Scores of an ensemble of simulated trajectories against the truth (as the paper defines them).

For samples ``X`` of shape ``(..., M, S)`` (``M`` rollouts over ``S`` steps) and truth ``y`` ``(..., S)``:

- :func:`rmse`: per sampled trajectory over the horizon, then averaged over samples,
  ``mean_m sqrt(mean_t (X_mt - y_t)^2)``;
- :func:`crps`: per time step from the ensemble with the fair (unbiased) estimator
  ``mean_m |X_m - y| - sum_{m,k} |X_m - X_k| / (2 M (M - 1))``, averaged over the horizon;
- :func:`energy_score`: the horizon as one vector,
  ``mean_m ||X_m - y|| - sum_{m,k} ||X_m - X_k|| / (2 M^2)``.

Lower is better for all three. NumPy only; the tests check them against scoringrules.
"""

from __future__ import annotations

import numpy as np

__all__ = ["crps", "energy_score", "rmse"]


def rmse(samples: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """RMSE per sampled trajectory, averaged over samples: shape ``samples.shape[:-2]``."""
    err = samples - truth[..., None, :]
    return np.sqrt(np.mean(err ** 2, axis=-1)).mean(axis=-1)


def crps_per_step(samples: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Fair CRPS at each step, ``(..., S)``, from ``samples`` ``(..., M, S)``."""
    M = samples.shape[-2]
    if M < 2:
        raise ValueError("the fair CRPS needs at least two samples")
    skill = np.abs(samples - truth[..., None, :]).mean(axis=-2)
    x = np.sort(samples, axis=-2)
    i = np.arange(1, M + 1).reshape((M, 1))
    # sum_{m,k} |x_m - x_k| = 2 sum_i (2 i - M - 1) x_(i)
    spread = 2.0 * ((2 * i - M - 1) * x).sum(axis=-2)
    return skill - spread / (2.0 * M * (M - 1))


def crps(samples: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Fair CRPS averaged over the horizon: shape ``samples.shape[:-2]``."""
    return crps_per_step(samples, truth).mean(axis=-1)


def energy_score(samples: np.ndarray, truth: np.ndarray, chunk: int = 64) -> np.ndarray:
    """Energy score of the horizon as one vector: shape ``samples.shape[:-2]``."""
    lead = samples.shape[:-2]
    M, S = samples.shape[-2:]
    X = samples.reshape(-1, M, S)
    y = truth.reshape(-1, S)
    out = np.empty(X.shape[0])
    for c in range(0, X.shape[0], chunk):  # pairwise distances in chunks: (chunk, M, M)
        Xc = X[c:c + chunk]
        skill = np.linalg.norm(Xc - y[c:c + chunk, None, :], axis=-1).mean(-1)
        sq = (Xc ** 2).sum(-1)
        d2 = sq[:, :, None] + sq[:, None, :] - 2.0 * Xc @ Xc.transpose(0, 2, 1)
        spread = np.sqrt(np.clip(d2, 0.0, None)).sum((-2, -1)) / (2.0 * M * M)
        out[c:c + chunk] = skill - spread
    return out.reshape(lead)
