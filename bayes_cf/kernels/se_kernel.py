"""The squared-exponential residual kernel."""

from __future__ import annotations

import torch

from bayes_cf.kernels.base import StationaryResidualKernel

__all__ = ["SEKernel"]


class SEKernel(StationaryResidualKernel):
    r"""Squared exponential over time:

    .. math::

        k(t, t') = \sigma^2 \exp\left(-\frac{(t - t')^2}{2 \ell^2}\right)

    with ``l`` in seconds and ``sigma`` in m/s^2 (see :class:`StationaryResidualKernel` for where they
    come from).

    Examples
    --------
    >>> import torch
    >>> k = SEKernel(lengthscale=1.5, sigma=0.3).double()
    >>> t = torch.arange(5, dtype=torch.float64)[:, None] * 0.2
    >>> K = k(t).to_dense()                                    # (5, 5)
    """

    def profile(self, r: torch.Tensor) -> torch.Tensor:
        return torch.exp(-0.5 * r ** 2)
