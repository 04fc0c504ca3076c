"""The stationary covariance formulas of the residual, written once: squared exponential and Matérn-5/2.

For a time lag ``d``, lengthscales ``l1, l2`` (s) and scales ``s1, s2`` (m/s^2) of the two points:

.. math::

    k_\\mathrm{SE} = s_1 s_2 \\exp\\left(-\\frac{d^2}{2 l_1 l_2}\\right), \\qquad
    k_{5/2} = s_1 s_2 \\left(1 + r + \\frac{r^2}{3}\\right) e^{-r}, \\quad r = \\frac{\\sqrt5 d}{\\sqrt{l_1 l_2}}

A stationary kernel has ``l1 = l2`` and ``s1 = s2`` (the default when ``l2``, ``s2`` are not given); the
per-point form is what the synthetic truth evaluates on its per-step parameters. The functions take
NumPy arrays, torch tensors or floats (broadcasting). The synthetic truth
(:func:`~bayes_cf.dynamics.synthetic.truth_covariance`) and the closed-form potential
(:mod:`bayes_cf.fitting.potentials`, with :func:`with_lengthscale_derivative`) use them; the GPyTorch
residuals (:mod:`bayes_cf.kernels`) use GPyTorch's own ``RBFKernel`` and ``MaternKernel``, which the tests
hold to these.
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["STATIONARY", "matern52", "squared_exponential", "stationary", "with_lengthscale_derivative"]

_SQRT5 = math.sqrt(5.0)


def _exp(x):
    return torch.exp(x) if isinstance(x, torch.Tensor) else np.exp(x)


def _sqrt(x):
    return torch.sqrt(x) if isinstance(x, torch.Tensor) else np.sqrt(x)


def squared_exponential(d, l1, s1, l2=None, s2=None):
    """``s1 s2 exp(-d^2 / (2 l1 l2))``; ``l2``, ``s2`` default to ``l1``, ``s1``."""
    l2 = l1 if l2 is None else l2
    s2 = s1 if s2 is None else s2
    return s1 * s2 * _exp(-0.5 * d ** 2 / (l1 * l2))


def _matern52_terms(d, l1, l2):
    """``(r, 1 + r + r^2 / 3, exp(-r))`` of the Matérn-5/2 form."""
    r = _SQRT5 * d / _sqrt(l1 * l2)
    return r, 1.0 + r + r ** 2 / 3.0, _exp(-r)


def matern52(d, l1, s1, l2=None, s2=None):
    """``s1 s2 (1 + r + r^2 / 3) exp(-r)``, ``r = sqrt(5) d / sqrt(l1 l2)``; ``l2``, ``s2`` default to ``l1``,
    ``s1``."""
    l2 = l1 if l2 is None else l2
    s2 = s1 if s2 is None else s2
    _, poly, e = _matern52_terms(d, l1, l2)
    return s1 * s2 * poly * e


#: The stationary forms by residual name.
STATIONARY = {"se": squared_exponential, "matern52": matern52}


def stationary(kind: str, d, l1, s1, l2=None, s2=None):
    """The form :data:`STATIONARY` names ``kind``, at lag ``d``."""
    try:
        form = STATIONARY[kind]
    except KeyError:
        raise ValueError(f"no stationary form {kind!r} (one of {', '.join(STATIONARY)})") from None
    return form(d, l1, s1, l2, s2)


def with_lengthscale_derivative(kind: str, d, ell, sigma):
    """``(k, dk / d ell)`` of a stationary kernel with one lengthscale ``ell`` and scale ``sigma``:
    ``k d^2 / ell^3`` for the squared exponential, ``sigma^2 r^2 (1 + r) exp(-r) / (3 ell)`` for Matérn-5/2."""
    if kind == "se":
        k = squared_exponential(d / ell, 1.0, sigma)     # the lag in lengthscales (the potential's rounding)
        return k, k * d * d / ell ** 3
    if kind == "matern52":
        r, poly, e = _matern52_terms(d, ell, ell)
        return sigma * sigma * poly * e, sigma * sigma * r * r * (1.0 + r) / (3.0 * ell) * e
    raise ValueError(f"no stationary form {kind!r} (one of {', '.join(STATIONARY)})")
