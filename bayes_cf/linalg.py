"""Guarded linear algebra for the GP parts: Cholesky with bounded jitter, triangular solves.

The jitter policy lives in :mod:`bayes_cf.settings`. A factorisation that fails adds
``cholesky_jitter * mean(diag)`` to the diagonal of the failing batch elements, then ten times more, up to
``cholesky_max_tries`` times, warning each time with the amount added; if even that fails it raises
:class:`~bayes_cf.errors.NumericalError` naming the batch element and its smallest eigenvalue. NaN or
inf in the matrix is an error at once, never a NaN loss.
"""

from __future__ import annotations

import warnings
from contextlib import contextmanager

import torch

from bayes_cf import settings
from bayes_cf.errors import NumericalError

__all__ = ["JitterWarning", "check_finite", "gaussian_core", "psd_cholesky", "quiet_jitter"]


class JitterWarning(UserWarning):
    """Jitter was added to a covariance matrix to factorise it."""


@contextmanager
def quiet_jitter():
    """Silence :class:`JitterWarning` inside the block: for work over many parameter draws (chains, guide
    draws, the scoring of draws), where a jitter of 1e-10 on a smooth kernel at some draw is expected."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", JitterWarning)
        yield


def check_finite(name: str, *tensors) -> None:
    """Raise :class:`NumericalError` if any tensor holds NaN or inf."""
    for i, t in enumerate(tensors):
        if t is None or not t.is_floating_point():
            continue
        if bool(torch.isfinite(t.detach().sum())):  # one pass; NaN and inf both make the sum non-finite
            continue
        bad = ~torch.isfinite(t.detach())
        if not bad.any():  # the sum overflowed on finite values
            continue
        if bad.any():
            idx = tuple(int(j) for j in torch.nonzero(bad)[0])
            raise NumericalError(f"{name}: input {i} holds {t.detach()[idx].item()} at index {idx}")


def _where(index: torch.Tensor, batch_shape) -> str:
    if not batch_shape:
        return "the matrix"
    idx = tuple(int(j) for j in torch.unravel_index(index, batch_shape))
    return f"segment {idx[0] if len(idx) == 1 else idx}"


def psd_cholesky(A: torch.Tensor, name: str = "covariance") -> torch.Tensor:
    """Lower Cholesky factor of a batch of symmetric positive-definite matrices ``(..., n, n)``.

    Parameters
    ----------
    A : torch.Tensor
    name : str
        What the matrix is, for warnings and errors.
    """
    check_finite(name, A)
    L, info = torch.linalg.cholesky_ex(A)
    if not bool((info > 0).any()):
        return L
    batch_shape = A.shape[:-2]
    n = A.shape[-1]
    eye = torch.eye(n, dtype=A.dtype, device=A.device)
    scale = A.detach().diagonal(dim1=-2, dim2=-1).mean(-1).abs().clamp_min(torch.finfo(A.dtype).tiny)
    jitter = settings.cholesky_jitter.value()
    failed = (info > 0)
    for _ in range(settings.cholesky_max_tries.value()):
        added = (jitter * scale * failed.to(A.dtype))
        L, info = torch.linalg.cholesky_ex(A + added[..., None, None] * eye)
        if not bool((info > 0).any()):
            warnings.warn(f"{name}: added jitter of {jitter:.1e} x the mean diagonal "
                          f"(at most {float(added.max()):.3g}) to {int(failed.sum())} of "
                          f"{max(failed.numel(), 1)} matrices to factorise them", JitterWarning, stacklevel=2)
            return L
        failed = failed | (info > 0)
        jitter *= 10.0
    first = torch.nonzero((info > 0).reshape(-1))[0, 0]
    flat = A.detach().reshape(-1, n, n)[first]
    eig = torch.linalg.eigvalsh(0.5 * (flat + flat.mT)).min().item()
    raise NumericalError(f"{name}: {_where(first, batch_shape)} is not positive definite even with a jitter of "
                         f"{jitter / 10:.1e} x its mean diagonal (smallest eigenvalue {eig:.3e})")


class _GaussianCore(torch.autograd.Function):
    """``-(r^T C^-1 r + log|C|) / 2`` with the textbook gradients.

    ``d/dr = -C^-1 r`` and ``d/dC = (a a^T - C^-1) / 2`` with ``a = C^-1 r``: one Cholesky forward and
    one ``cholesky_inverse`` backward, instead of differentiating through the factorisation.
    """

    @staticmethod
    def forward(ctx, C, r, name):
        L = psd_cholesky(C, name)
        z = torch.linalg.solve_triangular(L, r.unsqueeze(-1), upper=False)
        out = -0.5 * z.squeeze(-1).square().sum(-1) - L.diagonal(dim1=-2, dim2=-1).log().sum(-1)
        ctx.save_for_backward(L, z)
        return out

    @staticmethod
    def backward(ctx, g):
        L, z = ctx.saved_tensors
        alpha = torch.linalg.solve_triangular(L.mT, z, upper=True)          # C^-1 r, (..., n, 1)
        gC = None
        if ctx.needs_input_grad[0]:  # (a a^T - C^-1) g / 2, in place on C^-1
            gC = torch.cholesky_inverse(L).neg_().add_(alpha @ alpha.mT).mul_((0.5 * g)[..., None, None])
        gr = -(g[..., None] * alpha.squeeze(-1)) if ctx.needs_input_grad[1] else None
        return gC, gr, None


def gaussian_core(C: torch.Tensor, r: torch.Tensor, name: str = "covariance") -> torch.Tensor:
    """``-(r^T C^{-1} r + log det C) / 2`` for batches ``C`` ``(..., n, n)`` and ``r`` ``(..., n)``.

    The Gaussian log-density without its ``-n log(2 pi) / 2``; the Cholesky is guarded by
    :func:`psd_cholesky`. Its backward pass uses the closed-form gradients.
    """
    batch = torch.broadcast_shapes(C.shape[:-2], r.shape[:-1])
    n = C.shape[-1]
    return _GaussianCore.apply(C.expand(*batch, n, n), r.expand(*batch, n), name)
