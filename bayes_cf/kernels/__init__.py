"""Residuals over time (one per file), each around a GPyTorch kernel.

- :class:`SEResidual` (``"se"``): squared exponential, GPyTorch's ``ScaleKernel(RBFKernel())``;
- :class:`Matern52Residual` (``"matern52"``): ``ScaleKernel(MaternKernel(nu=2.5))``;
- :class:`WhiteResidual` (``"white"``): ``sigma^2 I``, the i.i.d. ablation (:class:`WhiteNoiseKernel`);
- :class:`GibbsResidual` (``"gibbs"``): nonstationary, :class:`GibbsKernel` over rows ``[t, l(t), sigma(t)]``.

:func:`make_residual` builds one by the name a model spec gives; :func:`register_residual` adds a kind
(see :mod:`bayes_cf.kernels.residual`).
"""

from bayes_cf.kernels.residual import (RESIDUALS, GPResidual, StationaryResidual, make_residual, register_residual,
                                       residual_class)
from bayes_cf.kernels.gibbs_kernel import GibbsKernel, GibbsResidual, gibbs_matrix  # noqa: E402 - registers
from bayes_cf.kernels.matern52_kernel import Matern52Residual  # noqa: E402
from bayes_cf.kernels.se_kernel import SEResidual  # noqa: E402
from bayes_cf.kernels.white_noise_kernel import WhiteNoiseKernel, WhiteResidual  # noqa: E402

__all__ = ["GPResidual", "GibbsKernel", "GibbsResidual", "Matern52Residual", "RESIDUALS", "SEResidual",
           "StationaryResidual", "WhiteNoiseKernel", "WhiteResidual", "gibbs_matrix", "make_residual",
           "register_residual", "residual_class"]
