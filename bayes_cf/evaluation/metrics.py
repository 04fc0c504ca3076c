"""Scores of an ensemble of simulated trajectories against the truth (as the paper defines them).

For samples ``X`` of shape ``(..., M, S)`` (``M`` rollouts over ``S`` steps) and truth ``y`` ``(..., S)``:

- :func:`rmse`: per sampled trajectory over the horizon, then averaged over samples,
  ``mean_m sqrt(mean_t (X_mt - y_t)^2)``;
- :func:`crps`: per time step from the ensemble with the fair (unbiased) estimator
  ``mean_m |X_m - y| - sum_{m,k} |X_m - X_k| / (2 M (M - 1))``, averaged over the horizon;
- :func:`energy_score`: the horizon as one vector,
  ``mean_m ||X_m - y|| - sum_{m,k} ||X_m - X_k|| / (2 M^2)``.

Lower is better for all three. NumPy only; the tests check them against scoringrules.

Calibration, per time step (``(..., S)`` each):

- :func:`pit`: the probability integral transform of the truth among the ensemble, randomised over
  ties, ``(#{X_m < y} + U (#{X_m = y} + 1)) / (M + 1)`` with ``U ~ U(0, 1)``; uniform on ``[0, 1]``
  when the truth is exchangeable with the ensemble members (a calibrated forecast);
- :func:`interval_coverage`: whether the truth lies in the ensemble's central ``level`` interval, read
  off the randomised PIT, ``|PIT - 1/2| < level / 2``: exactly nominal for a calibrated ensemble of any
  size (the interval between the ensemble's empirical quantiles covers an exchangeable truth only about
  ``level (M - 1) / (M + 1)`` of the time: 0.84 for 30 members, 0.89 for 200);
- :func:`spread_skill`: the ensemble's standard deviation and the error of its mean; the spread-skill
  ratio of a set of forecasts is ``sqrt(mean spread^2 (M + 1) / M) / sqrt(mean error^2)``
  (:func:`spread_skill_ratio`), near 1 for a calibrated ensemble, below 1 when it is under-dispersed.
"""

from __future__ import annotations

import numpy as np

__all__ = ["crps", "crps_per_step", "energy_score", "interval_coverage", "pit", "rmse", "spread_skill",
           "spread_skill_ratio"]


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


def pit(samples: np.ndarray, truth: np.ndarray, rng: np.random.Generator | int | None = 0) -> np.ndarray:
    """Randomised PIT of the truth among the ensemble at each step: ``(..., S)`` in ``[0, 1]``.

    ``rng`` (a generator or a seed) breaks ties; without ties the result is
    ``(#{X_m < y} + U) / (M + 1)``.
    """
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    M = samples.shape[-2]
    y = truth[..., None, :]
    below = (samples < y).sum(axis=-2)
    equal = (samples == y).sum(axis=-2)
    u = rng.random(below.shape)
    return (below + u * (equal + 1)) / (M + 1)


def interval_coverage(samples: np.ndarray, truth: np.ndarray, level: float,
                      rng: np.random.Generator | int | None = 0, pit_values: np.ndarray | None = None) -> np.ndarray:
    """``(..., S)`` booleans: the truth lies within the ensemble's central ``level`` interval, i.e. its
    randomised PIT (``pit_values``, or computed with ``rng``) is within ``level / 2`` of 1/2."""
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    u = pit(samples, truth, rng) if pit_values is None else pit_values
    return np.abs(u - 0.5) < level / 2


def spread_skill(samples: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ensemble's standard deviation (``ddof=1``) and its mean's error ``mean_m X_m - y``, ``(..., S)`` each."""
    return samples.std(axis=-2, ddof=1), samples.mean(axis=-2) - truth


def spread_skill_ratio(spread: np.ndarray, error: np.ndarray, members: int) -> float:
    """``sqrt(mean spread^2 (M + 1) / M) / sqrt(mean error^2)`` over all the values given (NaN-free)."""
    den = float(np.sqrt(np.mean(np.square(error))))
    return float(np.sqrt(np.mean(np.square(spread)) * (members + 1) / members)) / den if den > 0 else float("nan")
