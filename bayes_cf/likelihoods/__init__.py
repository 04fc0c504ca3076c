"""Likelihoods of the residual GP and its conditioning.

- :class:`BatchGaussian`: acceleration-only, ``N(loc, K + sigma_0^2 I)`` over a segment;
- :class:`MultiStateGaussian`: (a, v, p) with the Kronecker covariance, one ``T x T`` Cholesky;
- :func:`predict_next`, :class:`SlidingConditioner`: the next residual given a rollout's history, with
  per-slot noise (:data:`CONDITIONING_RULES`).
"""

from bayes_cf.likelihoods.batch_gaussian import BatchGaussian
from bayes_cf.likelihoods.conditioning import CONDITIONING_RULES, SlidingConditioner, predict_next, unobserved_variance
from bayes_cf.likelihoods.multi_state_gaussian import (NOISE_TERMS, MultiStateGaussian, exact_kinematics,
                                                       state_coefficients)

__all__ = ["BatchGaussian", "CONDITIONING_RULES", "MultiStateGaussian", "NOISE_TERMS", "SlidingConditioner",
           "exact_kinematics", "predict_next", "state_coefficients", "unobserved_variance"]
