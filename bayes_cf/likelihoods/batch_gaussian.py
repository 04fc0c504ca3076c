"""The acceleration-only likelihood over a segment of consecutive steps (the paper's eq. for a_batch)."""

from __future__ import annotations

import math

import torch
from linear_operator.operators import DiagLinearOperator
from pyro.distributions import TorchDistribution
from torch.distributions import constraints

from bayes_cf.linalg import check_finite, gaussian_core, psd_cholesky

__all__ = ["BatchGaussian"]

_LOG_2PI = math.log(2.0 * math.pi)


class BatchGaussian(TorchDistribution):
    r"""``N(loc, K + sigma_0^2 I)`` over ``T`` consecutive steps.

    .. math::

        \log p(\mathbf a) = -\tfrac12\left[T \log 2\pi + \log\lvert K + \sigma_0^2 I\rvert
            + (\mathbf a - \boldsymbol\mu)^\top (K + \sigma_0^2 I)^{-1} (\mathbf a - \boldsymbol\mu)\right]

    Parameters
    ----------
    loc : torch.Tensor
        ``(..., T)`` mean accelerations (m/s^2).
    K : torch.Tensor or DiagLinearOperator
        ``(..., T, T)`` residual covariance ((m/s^2)^2). A ``DiagLinearOperator`` (a white-noise residual)
        takes the diagonal path: no ``T x T`` matrix is built to score or sample.
    sigma_0 : torch.Tensor or float
        Nugget standard deviation (m/s^2), broadcasting against the batch shape.

    Usable as ``pyro.sample(name, BatchGaussian(loc, K, sigma_0), obs=a)``: ``log_prob`` returns the
    batch shape ``loc.shape[:-1]``. The Cholesky of ``K + sigma_0^2 I`` is guarded (see
    :func:`bayes_cf.linalg.psd_cholesky`) and ``log_prob``'s gradient is the closed form
    (:func:`bayes_cf.linalg.gaussian_core`).
    """

    arg_constraints = {"loc": constraints.real_vector, "sigma_0": constraints.positive}
    support = constraints.real_vector
    has_rsample = True

    def __init__(self, loc, K, sigma_0, validate_args=None):
        sigma_0 = torch.as_tensor(sigma_0, dtype=loc.dtype, device=loc.device)
        if isinstance(K, DiagLinearOperator):
            K = K.diagonal(dim1=-2, dim2=-1)
            self.diagonal = True
        else:
            self.diagonal = False
        batch_shape = torch.broadcast_shapes(loc.shape[:-1], K.shape[:-1] if self.diagonal else K.shape[:-2],
                                             sigma_0.shape)
        T = loc.shape[-1]
        self.loc = loc.expand(*batch_shape, T)
        self.K = K.expand(*batch_shape, T) if self.diagonal else K.expand(*batch_shape, T, T)
        self.sigma_0 = sigma_0.expand(batch_shape)
        self._tril = None
        super().__init__(batch_shape, torch.Size([T]), validate_args=validate_args)

    @property
    def scale_tril(self) -> torch.Tensor:
        if self._tril is None:
            check_finite("BatchGaussian", self.loc, self.K, self.sigma_0)
            if self.diagonal:
                self._tril = torch.diag_embed(self.variance.sqrt())
            else:
                self._tril = psd_cholesky(self.covariance_matrix, "K + sigma_0^2 I")
        return self._tril

    @property
    def mean(self):
        return self.loc

    @property
    def variance(self):
        k = self.K if self.diagonal else self.K.diagonal(dim1=-2, dim2=-1)
        return k + (self.sigma_0 ** 2)[..., None]

    @property
    def covariance_matrix(self) -> torch.Tensor:
        """``K + sigma_0^2 I`` (the nugget added on the diagonal, so its gradient is a diagonal sum)."""
        if self.diagonal:
            return torch.diag_embed(self.variance)
        C = self.K.clone()
        C.diagonal(dim1=-2, dim2=-1).add_((self.sigma_0 ** 2)[..., None])
        return C

    def log_prob(self, value):
        check_finite("BatchGaussian", value, self.loc, self.K, self.sigma_0)
        T = self.loc.shape[-1]
        if self.diagonal:  # independent steps: the same Gaussian without a T x T matrix
            var = self.variance
            return -0.5 * ((value - self.loc) ** 2 / var + var.log()).sum(-1) - 0.5 * T * _LOG_2PI
        return gaussian_core(self.covariance_matrix, value - self.loc, "K + sigma_0^2 I") - 0.5 * T * _LOG_2PI

    def rsample(self, sample_shape=torch.Size()):
        shape = self._extended_shape(sample_shape)
        eps = torch.randn(shape, dtype=self.loc.dtype, device=self.loc.device)
        if self.diagonal:
            return self.loc + self.variance.sqrt() * eps
        return self.loc + (self.scale_tril @ eps.unsqueeze(-1)).squeeze(-1)

    def expand(self, batch_shape, _instance=None):
        batch_shape = torch.Size(batch_shape)
        K = (DiagLinearOperator(self.K.expand(*batch_shape, -1)) if self.diagonal
             else self.K.expand(*batch_shape, -1, -1))
        return BatchGaussian(self.loc.expand(*batch_shape, -1), K, self.sigma_0.expand(batch_shape))
