"""The white-noise residual (the i.i.d. ablation): ``sigma^2 I``."""

from __future__ import annotations

from copy import deepcopy

import torch
from gpytorch.kernels import Kernel

from bayes_cf.kernels.residual import StationaryResidual, register_residual

__all__ = ["WhiteNoiseKernel", "WhiteResidual"]


class WhiteNoiseKernel(Kernel):
    r"""The correlation of white noise, :math:`k(x, x') = \mathbb{1}\{x = x'\}` (all active columns equal).

    GPyTorch has no white-noise kernel of its own; this one has no parameters, and a ``ScaleKernel``
    around it gives ``sigma^2 I``.
    """

    has_lengthscale = False

    def __getitem__(self, index):
        """Index the batch: with no parameter to index, the batch shape is indexed on its own."""
        if len(self.batch_shape) == 0:
            return self
        new = deepcopy(self)
        new.batch_shape = torch.empty(self.batch_shape)[index].shape
        return new

    def forward(self, x1, x2, diag: bool = False, last_dim_is_batch: bool = False, **params):
        if last_dim_is_batch:
            x1 = x1.mT.unsqueeze(-1)
            x2 = x2.mT.unsqueeze(-1)
        if diag:
            return (x1 == x2).all(-1).to(x1.dtype)
        return (x1.unsqueeze(-2) == x2.unsqueeze(-3)).all(-1).to(x1.dtype)


@register_residual("white")
class WhiteResidual(StationaryResidual):
    r"""White noise, ``K = sigma^2 I``: the paper's ablation of temporal correlation.

    It is :attr:`~bayes_cf.kernels.GPResidual.diagonal`, so the likelihood uses the diagonal Gaussian and a
    simulation keeps a short window; it has no lengthscale.
    """

    diagonal = True
    sampled_scales = ("sigma",)

    @staticmethod
    def base_kernel(**kwargs):
        return WhiteNoiseKernel(**kwargs)
