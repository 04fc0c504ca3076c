"""The Matérn-5/2 residual kernel."""

from __future__ import annotations

import math

import torch

from bayes_cf.kernels.base import StationaryResidualKernel

__all__ = ["Matern52Kernel"]

_SQRT5 = math.sqrt(5.0)


class Matern52Kernel(StationaryResidualKernel):
    r"""Matérn with smoothness 5/2 over time:

    .. math::

        k(t, t') = \sigma^2 \left(1 + \frac{\sqrt5 d}{\ell} + \frac{5 d^2}{3 \ell^2}\right)
            \exp\left(-\frac{\sqrt5 d}{\ell}\right), \qquad d = |t - t'|

    with ``l`` in seconds and ``sigma`` in m/s^2.
    """

    def profile(self, r: torch.Tensor) -> torch.Tensor:
        z = _SQRT5 * r
        return (1.0 + z + z ** 2 / 3.0) * torch.exp(-z)
