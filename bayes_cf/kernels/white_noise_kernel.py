"""The white-noise residual kernel (the i.i.d. ablation)."""

from __future__ import annotations

import torch

from bayes_cf.kernels.base import StationaryResidualKernel

__all__ = ["WhiteNoiseKernel"]


class WhiteNoiseKernel(StationaryResidualKernel):
    r"""White noise, ``K = sigma^2 I``:

    .. math::

        k(t, t') = \sigma^2 \, \mathbb{1}\{t = t'\}

    The paper's ablation of temporal correlation. It has a lengthscale only so that it shares the
    stationary kernels' interface; the value is not used.
    """

    def profile(self, r: torch.Tensor) -> torch.Tensor:
        return (r == 0).to(r.dtype)
