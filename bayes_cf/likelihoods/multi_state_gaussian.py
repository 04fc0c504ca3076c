"""The multi-state (a, v, p) likelihood at the cost of one T x T Cholesky."""

from __future__ import annotations

import math

import numpy as np
import torch
from linear_operator import LinearOperator
from pyro.distributions import TorchDistribution
from torch.distributions import constraints

from bayes_cf.linalg import check_finite, gaussian_core, psd_cholesky

__all__ = ["MultiStateGaussian", "NOISE_TERMS", "exact_kinematics", "state_coefficients"]

_LOG_2PI = math.log(2.0 * math.pi)


def state_coefficients(dt, dtype=torch.float64, device=None) -> torch.Tensor:
    """``c = [1, dt, dt^2 / 2]``: how a residual acceleration enters acceleration, speed and position."""
    dt = float(dt)
    return torch.tensor([1.0, dt, 0.5 * dt * dt], dtype=dtype, device=device)


#: The observation noise terms of the three rows (acceleration, speed, position), in the specs' names.
NOISE_TERMS = ("sigma_0", "sigma_v", "sigma_p")


def exact_kinematics(pairs, dt: float, tol: float = 1e-6) -> dict | None:
    """Whether the records satisfy an exact linear relation that the likelihood's noise has to explain.

    Under the model each row is ``base + c (mean + f) + noise``, so any combination ``lam . r`` with
    ``lam . c = 0`` carries noise only. Two such combinations span them all: the speed's Euler residual
    ``e_v = v[t+1] - v[t] - a[t] dt`` (``lam = (dt, -1, 0)``) and the position's trapezoid residual
    ``e_p = p[t+1] - p[t] - (v[t] + v[t+1]) dt / 2`` (``lam = (0, dt/2, -1)``). When some combination of
    them is zero in the data (positions integrated from speeds, as in a simulation, or speeds from the
    recorded accelerations) its variance ``sum_i lam_i^2 s_i^2`` can go to zero and the likelihood has no
    upper bound: the noise terms with weight in ``lam`` run to zero unless one of them is held fixed.

    ``pairs``: an iterable of ``(a, v, p)`` arrays, one per pair. Returns ``None`` when no combination is
    smaller than ``tol`` (m/s or m, root mean square), else ``{"relation", "rms", "terms"}``: the relation in
    words, its size in the data and the noise terms (:data:`NOISE_TERMS`) that carry it.
    """
    ev, ep = [], []
    for a, v, p in pairs:
        a, v, p = (np.asarray(x, dtype=float) for x in (a, v, p))
        ev.append(v[1:] - v[:-1] - a[:-1] * dt)
        ep.append(p[1:] - p[:-1] - 0.5 * (v[1:] + v[:-1]) * dt)
    if not ev or not sum(len(x) for x in ev):
        return None
    E = np.stack([np.concatenate(ev), np.concatenate(ep)], 1) / math.sqrt(sum(len(x) for x in ev))
    _, sv, vt = np.linalg.svd(E, full_matrices=False)
    if sv[-1] >= tol:
        return None
    al, be = vt[-1]
    lam = np.array([al * dt, -al + be * dt / 2.0, -be])
    terms = [n for n, x in zip(NOISE_TERMS, lam) if abs(x) > 1e-3 * np.abs(lam).max()]
    if abs(al) < 1e-3 * abs(be):
        relation = "the positions are the trapezoid integral of the speeds"
    elif abs(be) < 1e-3 * abs(al):
        relation = "the speeds are the Euler integral of the recorded accelerations"
    else:
        relation = "the speeds and positions are an exact integral of the recorded accelerations"
    return {"relation": relation, "rms": float(sv[-1]), "terms": terms}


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
