"""The Matérn-5/2 residual: GPyTorch's ``ScaleKernel(MaternKernel(nu=2.5))`` over time."""

from __future__ import annotations

from gpytorch.kernels import MaternKernel

from bayes_cf.kernels.residual import StationaryResidual, register_residual

__all__ = ["Matern52Residual"]


@register_residual("matern52")
class Matern52Residual(StationaryResidual):
    r"""Matérn with smoothness 5/2 over time:

    .. math::

        k(t, t') = \sigma^2 \left(1 + \frac{\sqrt5 d}{\ell} + \frac{5 d^2}{3 \ell^2}\right)
            \exp\left(-\frac{\sqrt5 d}{\ell}\right), \qquad d = |t - t'|

    with ``l`` in seconds and ``sigma`` in m/s^2.
    """

    @staticmethod
    def base_kernel(**kwargs):
        return MaternKernel(nu=2.5, **kwargs)
