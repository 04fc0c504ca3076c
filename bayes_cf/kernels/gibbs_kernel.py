"""The nonstationary Gibbs residual kernel, with lengthscale and scale given per time step."""

from __future__ import annotations

import torch
from gpytorch.kernels import Kernel

from bayes_cf.kernels.residual import GPResidual, register_residual

__all__ = ["GibbsKernel", "GibbsResidual", "gibbs_matrix"]


class _GibbsMatrix(torch.autograd.Function):
    """``K_ij = s_i s'_j sqrt(2 l_i l'_j / q_ij) exp(-d_ij^2 / q_ij)``, ``q_ij = l_i^2 + l'_j^2``.

    Both passes are written out and work in place: the forward pass allocates two ``(..., n, m)``
    buffers, and the backward pass recomputes ``q`` and ``d^2`` rather than keeping them, so training
    keeps one ``(..., n, m)`` tensor per matrix instead of the half-dozen that autograd would keep.
    """

    @staticmethod
    def forward(ctx, t1, l1, s1, t2, l2, s2):
        # in place where possible: two (..., n, m) buffers in all, since allocating is what costs here
        K = torch.sub(t1.unsqueeze(-1), t2.unsqueeze(-2)).square_()                   # d^2
        inv_q = torch.add(l1.square().unsqueeze(-1), l2.square().unsqueeze(-2)).reciprocal_()
        K.mul_(inv_q).neg_().exp_()                                                      # exp(-d^2 / q)
        K.mul_(inv_q.mul_(2.0).sqrt_())                                                  # * sqrt(2 / q)
        K.mul_((s1 * l1.sqrt()).unsqueeze(-1)).mul_((s2 * l2.sqrt()).unsqueeze(-2))     # * s s' sqrt(l l')
        ctx.save_for_backward(t1, l1, s1, t2, l2, s2, K)
        return K

    @staticmethod
    def backward(ctx, G):
        t1, l1, s1, t2, l2, s2, K = ctx.saved_tensors
        need = ctx.needs_input_grad
        H = G * K                                                                        # G K
        h1, h2 = H.sum(-1), H.sum(-2)
        inv_q = torch.add(l1.square().unsqueeze(-1), l2.square().unsqueeze(-2)).reciprocal_()
        A = H.mul_(inv_q)                                                                # G K / q (reuses H)
        a1, a2 = A.sum(-1), A.sum(-2)
        gt1 = gt2 = None  # times are data: no gradient flows to them
        B = A.mul_(torch.sub(t1.unsqueeze(-1), t2.unsqueeze(-2)).square_().mul_(inv_q))  # G K d^2 / q^2
        b1, b2 = B.sum(-1), B.sum(-2)
        gl1 = h1 / (2.0 * l1) - l1 * a1 + 2.0 * l1 * b1 if need[1] else None
        gl2 = h2 / (2.0 * l2) - l2 * a2 + 2.0 * l2 * b2 if need[4] else None
        gs1 = h1 / s1 if need[2] else None
        gs2 = h2 / s2 if need[5] else None
        return (_unbroadcast(gt1, t1), _unbroadcast(gl1, l1), _unbroadcast(gs1, s1),
                _unbroadcast(gt2, t2), _unbroadcast(gl2, l2), _unbroadcast(gs2, s2))


class _GibbsMatrixSym(torch.autograd.Function):
    """The symmetric case ``K(x, x)`` (training): row sums only, half the reductions of :class:`_GibbsMatrix`.

    A point enters its row and its column, so with ``S = G + G^T`` and row sums ``h, a, b`` of ``S K``,
    ``S K / q`` and ``S K d^2 / q^2``: ``dl_i = h_i / (2 l_i) - l_i a_i + 2 l_i b_i`` and
    ``ds_i = h_i / s_i``. ``d^2`` is built once when every row of ``t`` is the same
    grid (segments aligned at 0), which is the common case.
    """

    @staticmethod
    def forward(ctx, t, l, s):
        d2 = _sq_dist(t)
        inv_q = torch.add(l.square().unsqueeze(-1), l.square().unsqueeze(-2)).reciprocal_()
        K = torch.mul(d2, inv_q).neg_().exp_()
        K.mul_(inv_q.mul_(2.0).sqrt_())
        u = s * l.sqrt()
        K.mul_(u.unsqueeze(-1)).mul_(u.unsqueeze(-2))
        ctx.save_for_backward(t, l, s, K)
        return K

    @staticmethod
    def backward(ctx, G):
        t, l, s, K = ctx.saved_tensors
        H = (G + G.mT).mul_(K)  # a point's row and column slots both depend on it
        h = H.sum(-1)
        inv_q = torch.add(l.square().unsqueeze(-1), l.square().unsqueeze(-2)).reciprocal_()
        a = H.mul_(inv_q).sum(-1)
        b = H.mul_(_sq_dist(t)).mul_(inv_q).sum(-1)
        gl = h / (2.0 * l) - l * a + 2.0 * l * b if ctx.needs_input_grad[1] else None
        gs = h / s if ctx.needs_input_grad[2] else None
        return None, gl, gs


def _sq_dist(t: torch.Tensor) -> torch.Tensor:
    """``(t_i - t_j)^2``, ``(..., n, n)``, or ``(1, n, n)`` when all rows of ``t`` are one grid."""
    if t.dim() >= 2 and t.shape[0] > 1 and torch.equal(t, t[:1].expand_as(t)):
        t = t[:1]
    return torch.sub(t.unsqueeze(-1), t.unsqueeze(-2)).square_()


def _unbroadcast(g, like):
    if g is None or g.shape == like.shape:
        return g
    while g.dim() > like.dim():
        g = g.sum(0)
    for i, (a, b) in enumerate(zip(g.shape, like.shape)):
        if b == 1 and a != 1:
            g = g.sum(i, keepdim=True)
    return g


def gibbs_matrix(t1, l1, s1, t2, l2, s2) -> torch.Tensor:
    """The Gibbs covariance between points ``(t1, l1, s1)`` ``(..., n)`` and ``(t2, l2, s2)`` ``(..., m)``."""
    shape = torch.broadcast_shapes(t1.shape[:-1], l1.shape[:-1], s1.shape[:-1], t2.shape[:-1], l2.shape[:-1],
                                   s2.shape[:-1])
    args = [x.expand(*shape, x.shape[-1]) for x in (t1, l1, s1, t2, l2, s2)]
    return _GibbsMatrix.apply(*args)


class GibbsKernel(Kernel):
    r"""Gibbs (1997) nonstationary squared exponential with per-point lengthscale and scale.

    .. math::

        k(t, t') = \sigma(t)\,\sigma(t') \sqrt{\frac{2\,\ell(t)\,\ell(t')}{\ell(t)^2 + \ell(t')^2}}
            \exp\left(-\frac{(t - t')^2}{\ell(t)^2 + \ell(t')^2}\right)

    Each input row is ``[t, l(t), sigma(t)]``: time in seconds, lengthscale in seconds and scale in
    m/s^2, predicted by a network outside the kernel (the kernel only computes covariance). It has no
    parameters of its own. With constant ``l`` and ``sigma`` it equals the squared exponential
    (:class:`~bayes_cf.kernels.SEResidual`).

    A zero buffer of shape ``(*batch_shape, 1, 1)`` (not part of the state dict) carries the kernel's
    ``dtype`` and ``device`` and its batch shape through GPyTorch's ``kernel[i]`` and ``expand_batch``;
    a kernel with a batch shape broadcasts its output over it, as GPyTorch's kernels do.

    Examples
    --------
    >>> import torch
    >>> t = torch.arange(4, dtype=torch.float64) * 0.2
    >>> x = torch.stack([t, torch.full_like(t, 1.0), torch.full_like(t, 0.3)], -1)
    >>> K = GibbsKernel()(x).to_dense()                        # (4, 4)
    """

    has_lengthscale = False

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.register_buffer("anchor", torch.zeros(*self.batch_shape, 1, 1), persistent=False)

    @property
    def dtype(self) -> torch.dtype:
        dtypes = {self.anchor.dtype} | {p.dtype for p in self.parameters()}
        if len(dtypes) > 1:
            raise RuntimeError(f"The kernel's parameters have multiple dtypes: {dtypes}.")
        return dtypes.pop()

    @property
    def device(self) -> torch.device:
        devices = {self.anchor.device} | {p.device for p in self.parameters()}
        if len(devices) > 1:
            raise RuntimeError(f"The kernel's parameters are on multiple devices: {devices}.")
        return devices.pop()

    def forward(self, x1, x2, diag: bool = False, last_dim_is_batch: bool = False, **params):
        K = self._covariance(x1, x2, diag, last_dim_is_batch)
        if not self.batch_shape:
            return K
        core = K.shape[-1:] if diag else K.shape[-2:]
        return K.expand(*torch.broadcast_shapes(self.batch_shape, K.shape[:-len(core)]), *core)

    def _covariance(self, x1, x2, diag: bool, last_dim_is_batch: bool) -> torch.Tensor:
        if last_dim_is_batch:
            raise NotImplementedError("residual kernels act on time; last_dim_is_batch is not supported")
        if x1.shape[-1] != 3 or x2.shape[-1] != 3:
            raise ValueError(f"Gibbs inputs are rows [t, l, sigma]; got {x1.shape[-1]} columns")
        t1, l1, s1 = x1.unbind(-1)
        t2, l2, s2 = x2.unbind(-1)
        if diag:
            q = l1 ** 2 + l2 ** 2
            return s1 * s2 * torch.sqrt(2.0 * l1 * l2 / q) * torch.exp(-((t1 - t2) ** 2) / q)
        if x1 is x2:
            return _GibbsMatrixSym.apply(t1, l1, s1)
        return gibbs_matrix(t1, l1, s1, t2, l2, s2)


@register_residual("gibbs")
class GibbsResidual(GPResidual):
    """The nonstationary residual: :class:`GibbsKernel` at the lengthscale and scale the mean model predicts
    from the driving context at every step (:attr:`context_scales`). It has no parameters of its own."""

    context_scales = True

    def __init__(self, lengthscale: float = 1.0, sigma: float = 0.3):
        super().__init__()  # the starting scales are the mean model's heads' (``residual_init``)
        self.kernel = GibbsKernel()

    def inputs(self, t: torch.Tensor, out=None) -> torch.Tensor:
        if out is None or out.l is None:
            raise ValueError("the Gibbs residual needs the lengthscale and scale the mean model predicts")
        gp = t.dtype
        return torch.stack(torch.broadcast_tensors(t, out.l.to(gp), out.sigma.to(gp)), -1)

    def forward(self, x1, x2=None, diag: bool = False, **hyper) -> torch.Tensor:
        return self.kernel.forward(x1, x1 if x2 is None else x2, diag=diag)
