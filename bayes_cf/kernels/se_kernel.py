"""The squared-exponential residual: GPyTorch's ``ScaleKernel(RBFKernel())`` over time."""

from __future__ import annotations

from gpytorch.kernels import RBFKernel

from bayes_cf.kernels.residual import StationaryResidual, register_residual

__all__ = ["SEResidual"]


@register_residual("se")
class SEResidual(StationaryResidual):
    r"""Squared exponential over time:

    .. math::

        k(t, t') = \sigma^2 \exp\left(-\frac{(t - t')^2}{2 \ell^2}\right)

    with ``l`` in seconds and ``sigma`` in m/s^2 (see :class:`~bayes_cf.kernels.StationaryResidual` for
    where they come from).

    Examples
    --------
    >>> import torch
    >>> r = SEResidual(lengthscale=1.5, sigma=0.3)
    >>> t = torch.arange(5, dtype=torch.float64)[None] * 0.2  # one span of 5 steps
    >>> K = r.covariance(t)                                   # (1, 5, 5)
    """

    @staticmethod
    def base_kernel(**kwargs):
        return RBFKernel(**kwargs)
