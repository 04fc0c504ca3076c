"""What the residual kernels share: time inputs, and the stationary kernels' two sources of scales."""

from __future__ import annotations

import torch
from gpytorch.constraints import Positive
from gpytorch.kernels import Kernel

from bayes_cf import settings

__all__ = ["StationaryResidualKernel", "time_distance"]


def time_distance(x1: torch.Tensor, x2: torch.Tensor, diag: bool = False) -> torch.Tensor:
    """``|t - t'|`` from the first input column: ``(..., n, m)``, or ``(..., n)`` with ``diag``."""
    t1, t2 = x1[..., 0], x2[..., 0]
    if diag:
        return (t1 - t2).abs()
    return (t1.unsqueeze(-1) - t2.unsqueeze(-2)).abs()


class StationaryResidualKernel(Kernel):
    """A stationary kernel ``sigma^2 rho(|t - t'| / l)`` over time in seconds.

    Its lengthscale ``l`` (s) and scale ``sigma`` (m/s^2) come from one of three places, first match wins:

    1. keyword arguments ``lengthscale=``, ``sigma=`` of the call (tensors broadcasting against the batch
       shape: how a Pyro model feeds sampled values);
    2. the inputs, when they have three columns ``[t, l(t), sigma(t)]`` predicted by a network: the kernel
       then uses the means of the ``l`` and ``sigma`` columns over the points of both arguments (the
       paper's batch-mean rule), so build a joint covariance in one call to keep its blocks consistent;
    3. its own positive-constrained parameters ``raw_lengthscale``, ``raw_sigma`` (with optional priors).

    Parameters
    ----------
    lengthscale, sigma : float
        Initial values of the own parameters.
    lengthscale_prior, sigma_prior : gpytorch.priors.Prior, optional
    batch_shape : torch.Size
        Batch shape of the own parameters.
    """

    has_lengthscale = False  # managed here: one lengthscale in seconds, stored raw

    def __init__(self, lengthscale: float = 1.0, sigma: float = 0.3, lengthscale_prior=None, sigma_prior=None,
                 batch_shape: torch.Size = torch.Size([]), **kwargs):
        super().__init__(batch_shape=batch_shape, **kwargs)
        dtype = settings.gp_dtype.value()  # GP parameters live in the GP's dtype (float64 by default)
        self.register_parameter("raw_lengthscale", torch.nn.Parameter(torch.zeros(*self.batch_shape, 1, dtype=dtype)))
        self.register_parameter("raw_sigma", torch.nn.Parameter(torch.zeros(*self.batch_shape, 1, dtype=dtype)))
        self.register_constraint("raw_lengthscale", Positive())
        self.register_constraint("raw_sigma", Positive())
        if lengthscale_prior is not None:
            self.register_prior("lengthscale_prior", lengthscale_prior, lambda m: m.lengthscale,
                                lambda m, v: m._set_lengthscale(v))
        if sigma_prior is not None:
            self.register_prior("sigma_prior", sigma_prior, lambda m: m.sigma, lambda m, v: m._set_sigma(v))
        self._set_lengthscale(lengthscale)
        self._set_sigma(sigma)

    @property
    def lengthscale(self) -> torch.Tensor:
        return self.raw_lengthscale_constraint.transform(self.raw_lengthscale)

    @lengthscale.setter
    def lengthscale(self, value):
        self._set_lengthscale(value)

    @property
    def sigma(self) -> torch.Tensor:
        return self.raw_sigma_constraint.transform(self.raw_sigma)

    @sigma.setter
    def sigma(self, value):
        self._set_sigma(value)

    def _set_lengthscale(self, value):
        value = torch.as_tensor(value, dtype=self.raw_lengthscale.dtype).expand_as(self.raw_lengthscale)
        self.initialize(raw_lengthscale=self.raw_lengthscale_constraint.inverse_transform(value))

    def _set_sigma(self, value):
        value = torch.as_tensor(value, dtype=self.raw_sigma.dtype).expand_as(self.raw_sigma)
        self.initialize(raw_sigma=self.raw_sigma_constraint.inverse_transform(value))

    def scales(self, x1, x2, lengthscale=None, sigma=None):
        """The ``(l, sigma)`` this call uses, shaped ``(..., 1, 1)`` to broadcast against a matrix."""
        if lengthscale is not None or sigma is not None:
            if lengthscale is None or sigma is None:
                raise ValueError("pass both lengthscale and sigma, or neither")
            l = torch.as_tensor(lengthscale, dtype=x1.dtype, device=x1.device)
            s = torch.as_tensor(sigma, dtype=x1.dtype, device=x1.device)
            return l[..., None, None], s[..., None, None]
        if x1.shape[-1] == 3:
            cols = x1[..., 1:] if x2 is x1 or torch.equal(x1, x2) else torch.cat([x1[..., 1:], x2[..., 1:]], -2)
            m = cols.mean(-2)
            return m[..., 0, None, None], m[..., 1, None, None]
        if x1.shape[-1] != 1:
            raise ValueError(f"inputs must have 1 column [t] or 3 columns [t, l, sigma], got {x1.shape[-1]}")
        return (self.lengthscale.to(x1)[..., None], self.sigma.to(x1)[..., None])

    def profile(self, r: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        """The correlation as a function of the scaled distance ``r = |t - t'| / l``."""
        raise NotImplementedError

    def forward(self, x1, x2, diag: bool = False, last_dim_is_batch: bool = False, lengthscale=None,
                sigma=None, **params):
        if last_dim_is_batch:
            raise NotImplementedError("residual kernels act on time; last_dim_is_batch is not supported")
        l, s = self.scales(x1, x2, lengthscale, sigma)
        d = time_distance(x1, x2, diag)
        if diag:
            l, s = l[..., 0], s[..., 0]
        return s ** 2 * self.profile(d / l)
