"""Likelihoods of the residual GP and its conditioning.

- :class:`BatchGaussian`: acceleration-only, ``N(loc, K + sigma_0^2 I)`` over a segment;
- :class:`MultiStateGaussian`: (a, v, p) with the Kronecker covariance, one ``T x T`` Cholesky;
- :class:`BatchStudentT`, :class:`MultiStateStudentT`: the same with Student-t observation noise (a scale
  mixture scored by its collapsed variational bound, :mod:`bayes_cf.likelihoods.student_t`);
- :func:`predict_next`, :class:`SlidingConditioner`: the next residual given a rollout's history, with
  per-slot noise (:data:`CONDITIONING_RULES`).
"""

from bayes_cf.likelihoods.batch_gaussian import BatchGaussian
from bayes_cf.likelihoods.conditioning import CONDITIONING_RULES, SlidingConditioner, predict_next, unobserved_variance
from bayes_cf.likelihoods.multi_state_gaussian import (NOISE_TERMS, MultiStateGaussian, exact_kinematics,
                                                       state_coefficients)
from bayes_cf.likelihoods.student_t import BatchStudentT, MultiStateStudentT

__all__ = ["BatchGaussian", "BatchStudentT", "CONDITIONING_RULES", "MultiStateGaussian", "MultiStateStudentT",
           "NOISE_TERMS", "SlidingConditioner",
           "exact_kinematics", "predict_next", "state_coefficients", "unobserved_variance"]
