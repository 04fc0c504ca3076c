"""The multi-state (a, v, p) likelihood at the cost of one T x T Cholesky."""

from __future__ import annotations

import math

import torch
from linear_operator import LinearOperator
from pyro.distributions import TorchDistribution
from torch.distributions import constraints

from bayes_cf.linalg import check_finite, gaussian_core, psd_cholesky

__all__ = ["MultiStateGaussian", "state_coefficients"]

_LOG_2PI = math.log(2.0 * math.pi)


def state_coefficients(dt, dtype=torch.float64, device=None) -> torch.Tensor:
    """``c = [1, dt, dt^2 / 2]``: how a residual acceleration enters acceleration, speed and position."""
    dt = float(dt)
    return torch.tensor([1.0, dt, 0.5 * dt * dt], dtype=dtype, device=device)


class MultiStateGaussian(TorchDistribution):
    r"""The paper's appendix likelihood for acceleration, speed and position together.

    .. math::

        \begin{bmatrix}\mathbf a\\ \mathbf v\\ \mathbf p\end{bmatrix} \sim
        \mathcal N\!\left(\boldsymbol\mu,\; (\mathbf c \mathbf c^\top) \otimes K
            + \operatorname{diag}(s_a^2, s_v^2, s_p^2) \otimes I_T\right),
        \qquad \mathbf c = [1, \Delta t, \Delta t^2/2]

    Because ``c c^T`` has rank one, with ``g = sum_i c_i^2 / s_i^2`` and ``w = sum_i c_i r_i / s_i^2``,

    .. math::

        \log\lvert\Sigma\rvert = T \textstyle\sum_i \log s_i^2 + T \log g + \log\lvert K + I/g\rvert, \\
        r^\top \Sigma^{-1} r = \textstyle\sum_i \lVert r_i\rVert^2 / s_i^2 - \lVert w\rVert^2 / g
            + w^\top (K + I/g)^{-1} w / g^2,

    exact, at the cost of one ``T x T`` Cholesky; the ``3T x 3T`` matrix is never formed.

    Parameters
    ----------
    loc : torch.Tensor
        ``(..., 3, T)`` means of (a, v, p) in m/s^2, m/s, m.
    K : torch.Tensor
        ``(..., T, T)`` residual covariance of the acceleration.
    noise_std : torch.Tensor
        ``(3,)`` or ``(..., 3)`` observation noise standard deviations ``(s_a, s_v, s_p)``.
    dt : float
        Step in seconds.
    """

    arg_constraints = {"noise_std": constraints.positive}
    support = constraints.independent(constraints.real, 2)
    has_rsample = True

    def __init__(self, loc, K, noise_std, dt, validate_args=None):
        noise_std = torch.as_tensor(noise_std, dtype=loc.dtype, device=loc.device)
        if loc.shape[-2] != 3 or noise_std.shape[-1] != 3:
            raise ValueError("loc must be (..., 3, T) and noise_std (..., 3), in the order (a, v, p)")
        T = loc.shape[-1]
        if isinstance(K, LinearOperator):  # a DiagLinearOperator (white noise): the T x T form serves here
            K = K.to_dense()
        batch_shape = torch.broadcast_shapes(loc.shape[:-2], K.shape[:-2], noise_std.shape[:-1])
        self.loc = loc.expand(*batch_shape, 3, T)
        self.K = K.expand(*batch_shape, T, T)
        self.noise_std = noise_std.expand(*batch_shape, 3)
        self.dt = float(dt)
        super().__init__(batch_shape, torch.Size([3, T]), validate_args=validate_args)

    def log_prob(self, value):
        check_finite("MultiStateGaussian", value, self.loc, self.K, self.noise_std)
        c = state_coefficients(self.dt, self.loc.dtype, self.loc.device)
        prec = self.noise_std.square().reciprocal()                   # 1 / s_i^2, (..., 3)
        g = (c.square() * prec).sum(-1)                               # (...,)
        T = self.loc.shape[-1]
        r = value - self.loc                                           # (..., 3, T)
        w = ((c * prec)[..., :, None] * r).sum(-2)                     # (..., T)
        M = self.K.clone()
        M.diagonal(dim1=-2, dim2=-1).add_(g.reciprocal()[..., None])
        # core = -(w/g)^T M^-1 (w/g) / 2 - log|M| / 2
        core = gaussian_core(M, w / g[..., None], "K + I/g")
        rest = (prec[..., :, None] * r.square()).sum((-2, -1)) - w.square().sum(-1) / g
        return -0.5 * (3 * T * _LOG_2PI - T * prec.log().sum(-1) + T * g.log() + rest) + core

    @property
    def mean(self):
        return self.loc

    def rsample(self, sample_shape=torch.Size()):
        shape = self._extended_shape(sample_shape)
        T = self.loc.shape[-1]
        c = state_coefficients(self.dt, self.loc.dtype, self.loc.device)
        LK = psd_cholesky(self.K, "K")
        eps1 = torch.randn(shape[:-2] + (T, 1), dtype=self.loc.dtype, device=self.loc.device)
        delta = (LK @ eps1).squeeze(-1)                                # (..., T)
        eps2 = torch.randn(shape, dtype=self.loc.dtype, device=self.loc.device)
        return self.loc + c[:, None] * delta.unsqueeze(-2) + self.noise_std[..., :, None] * eps2

    def expand(self, batch_shape, _instance=None):
        batch_shape = torch.Size(batch_shape)
        return MultiStateGaussian(self.loc.expand(*batch_shape, 3, -1), self.K.expand(*batch_shape, -1, -1),
                                  self.noise_std.expand(*batch_shape, 3), self.dt)
