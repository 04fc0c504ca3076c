"""The predictive distribution of the next residual given a rollout's recent history.

For rollouts with residual history ``r`` over inputs ``X`` (the last ``H`` steps), per-slot noise
variances ``n`` and the next step's inputs ``x*``, the rolling simulation needs

.. math::

    \\mu = k_*^\\top (K + N)^{-1} r, \\qquad
    \\sigma^2 = k_{**} - k_*^\\top (K + N)^{-1} k_*, \\qquad N = \\operatorname{diag}(n)

(the latent residual's conditional). What ``n`` holds decides what the draws are:

- ``conditioning = "exact"`` (the default): ``n_i = sigma_0^2`` for a residual computed from the record
  (observed with noise) and ``n_i = jitter * k(x_i, x_i)`` for one the simulation drew (a draw of the
  latent process itself; ``jitter`` is :data:`bayes_cf.settings.simulation_jitter`, 1e-6 by default).
  Then every draw is a draw of the fitted process given the noisy record, and the simulated residuals
  have the kernel's own marginal variance and autocorrelation.
- ``conditioning = "paper"``: ``n_i = sigma_0^2`` for every slot, the reference paper's Algorithm 1 taken
  literally. Simulated residuals are then treated as noisy observations, which shrinks their variance
  (an SE residual with ``sigma = 0.3`` keeps a long-run sd near 0.19).

A slot with a huge noise variance carries no information: :func:`unobserved_variance` gives one, so the
same machinery also draws the residual with no history at all (the "unconditioned" decomposition).

:func:`predict_next` computes the predictive from scratch with one Cholesky per rollout.
:class:`SlidingConditioner` keeps ``P = (K + N)^{-1}`` of each rollout's window and, when a step is
appended and the oldest dropped, updates it exactly with a rank-two correction built from the prediction
it has just made, so a step costs two passes over ``P`` (``O(H^2)`` per rollout) instead of a
factorisation (``O(H^3)``). The update does not depend on the dropped slot's noise, so mixed noise costs
nothing more. It is exact for kernels whose entries depend only on the two points (Gibbs, and stationary
kernels with their own or given parameters), not for stationary kernels fed by batch means of network
outputs, whose every entry changes with the window: use :func:`predict_next` for those.

Leading dimensions are batch (rollouts); inputs may broadcast, e.g. stationary kernels on a shared time
grid keep one ``(1, H, H)`` matrix for all rollouts.
"""

from __future__ import annotations

import torch

from bayes_cf import settings
from bayes_cf.linalg import check_finite, psd_cholesky

__all__ = ["CONDITIONING_RULES", "predict_next", "SlidingConditioner", "unobserved_variance"]

#: How the window's simulated slots are treated: ``exact`` (no nugget, a stated jitter) or ``paper``
#: (the nugget of an observation, as the paper's Algorithm 1 writes it).
CONDITIONING_RULES = ("exact", "paper")


def unobserved_variance(prior_var) -> torch.Tensor:
    """A noise variance that makes a window slot carry no information (1e12 times its prior variance)."""
    return torch.as_tensor(prior_var) * 1e12


def _check_rule(rule: str) -> str:
    if rule not in CONDITIONING_RULES:
        raise ValueError(f"conditioning must be one of {', '.join(CONDITIONING_RULES)}, got {rule!r}")
    return rule


def _kernel_dense(kernel, x1, x2, **kw) -> torch.Tensor:
    return kernel.forward(x1, x2, **kw)


def predict_next(kernel, x_hist: torch.Tensor, r_hist: torch.Tensor, x_next: torch.Tensor, sigma_0=None,
                 noise_var=None, **kernel_params):
    """Predictive mean and variance of the next residual, from scratch.

    Parameters
    ----------
    kernel : a residual kernel
    x_hist : torch.Tensor
        ``(..., H, d)`` inputs of the history.
    r_hist : torch.Tensor
        ``(..., H)`` residuals of the history.
    x_next : torch.Tensor
        ``(..., 1, d)`` inputs of the next step.
    sigma_0 : float or torch.Tensor, optional
        Nugget standard deviation of every history residual (``N = sigma_0^2 I``).
    noise_var : torch.Tensor, optional
        ``(..., H)`` noise variance of each history slot instead (mixed noise: ``sigma_0^2`` for
        recorded residuals, a jitter for simulated ones).
    **kernel_params
        Passed to the kernel (``lengthscale=``, ``sigma=`` for stationary kernels).

    Returns
    -------
    mean, var : torch.Tensor
        ``(...,)`` each.
    """
    check_finite("predict_next", x_hist, r_hist, x_next)
    H = x_hist.shape[-2]
    batch = torch.broadcast_shapes(x_hist.shape[:-2], x_next.shape[:-2])
    X = torch.cat([x_hist.expand(*batch, *x_hist.shape[-2:]), x_next.expand(*batch, *x_next.shape[-2:])], -2)
    K = _kernel_dense(kernel, X, X, **kernel_params)             # joint, so batch-mean scales agree
    if (sigma_0 is None) == (noise_var is None):
        raise ValueError("give exactly one of sigma_0 and noise_var")
    if noise_var is None:
        s0 = torch.as_tensor(sigma_0, dtype=K.dtype, device=K.device)
        noise_var = (s0 ** 2)[..., None].expand(*s0.shape, H)
    noise_var = torch.as_tensor(noise_var, dtype=K.dtype, device=K.device)
    Khh = K[..., :H, :H] + torch.diag_embed(noise_var)  # broadcasts: one window per noise pattern
    kst = K[..., :H, H]
    L = psd_cholesky(Khh, "history covariance")
    v = torch.linalg.solve_triangular(L, kst.unsqueeze(-1), upper=False).squeeze(-1)
    alpha = torch.linalg.solve_triangular(L, r_hist.unsqueeze(-1), upper=False).squeeze(-1)  # broadcasts
    mean = (v * alpha).sum(-1)
    var = (K[..., H, H] - v.square().sum(-1)).clamp_min(0.0)
    return mean, var


class SlidingConditioner:
    """Incremental predictive distributions over a sliding window of ``H`` steps.

    The window is a ring of ``H`` slots: a push writes the new step into the oldest step's slot, and
    ``P = (K + N)^{-1}`` over the slots is updated in place by the exact rank-two correction of "append
    the new point, then take the Schur complement that drops the oldest", whose vectors are the
    prediction's own ``w = P k*`` and ``gamma = sigma^2 + n*`` (``n*`` the new slot's noise variance).
    The order of the slots does not matter to the predictions.

    Parameters
    ----------
    kernel : a residual kernel (Gibbs, or stationary with its own or given parameters)
    x_hist : torch.Tensor
        ``(N, H, d)`` (or broadcastable, e.g. ``(1, H, 1)``) inputs of the initial window, oldest first.
    r_hist : torch.Tensor
        ``(N, H)`` residuals of the initial window, oldest first.
    sigma_0 : float or torch.Tensor
        Nugget standard deviation of a recorded residual (``(N,)`` for one per rollout).
    refresh : int, optional
        Recompute ``P`` from scratch every ``refresh`` pushes (bounds round-off drift; off by default: a
        rollout's 50 steps drift to about 5e-5, a platoon's thousands to percents, so the platoon sets
        ``refresh = H``). :meth:`inverse_error` measures the drift.
    conditioning : {"exact", "paper"}
        The noise of the slots the simulation pushes: a jitter of ``settings.simulation_jitter`` times
        the slot's prior variance (``exact``, the default), or ``sigma_0^2`` (``paper``).
    history_var : torch.Tensor, optional
        ``(N, H)`` noise variances of the initial slots (default ``sigma_0^2`` each); use
        :func:`unobserved_variance` for slots that carry no information.

    Examples
    --------
    >>> cond = SlidingConditioner(kernel, x_hist, r_hist, sigma_0)      # doctest: +SKIP
    >>> mean, var = cond.predict(x_next)                                # doctest: +SKIP
    >>> cond.push(x_next, mean + var.sqrt() * torch.randn_like(mean))   # doctest: +SKIP
    """

    def __init__(self, kernel, x_hist, r_hist, sigma_0, refresh: int | None = None, conditioning: str = "exact",
                 history_var=None, **kernel_params):
        check_finite("SlidingConditioner", x_hist, r_hist)
        self.kernel, self.kernel_params, self.refresh = kernel, kernel_params, refresh
        self.conditioning = _check_rule(conditioning)
        self.jitter = settings.simulation_jitter.value()
        self.H = x_hist.shape[-2]
        self.X = x_hist.clone()
        self.R = r_hist.clone()
        self.s0sq = torch.as_tensor(sigma_0, dtype=x_hist.dtype, device=x_hist.device) ** 2
        if history_var is None:
            history_var = self.s0sq[..., None].expand(*self.s0sq.shape, self.H)
        self.noise = torch.as_tensor(history_var, dtype=x_hist.dtype, device=x_hist.device).clone()
        self._pushes = 0
        self._pending = None
        self._refactor()

    @property
    def oldest(self) -> int:
        """The slot holding the oldest step (the next push overwrites it)."""
        return self._pushes % self.H

    def _scratch_inverse(self) -> torch.Tensor:
        """``(K + N)^{-1}`` of the current window by one Cholesky factorisation."""
        K = _kernel_dense(self.kernel, self.X, self.X, **self.kernel_params)
        noise = self.noise.expand(*torch.broadcast_shapes(K.shape[:-2], self.noise.shape[:-1]), self.H)
        return torch.cholesky_inverse(psd_cholesky(K + torch.diag_embed(noise), "window covariance"))

    def _refactor(self):
        self.P = self._scratch_inverse().contiguous()  # row-major, so in-place updates are fast

    def inverse_error(self) -> float:
        """The largest relative error of the running ``P`` against the window's inverse computed from
        scratch (``max |P - (K + N)^{-1}| / max |(K + N)^{-1}|`` over rollouts): the round-off the rank-two
        updates have gathered since the last refactor."""
        with torch.no_grad():
            exact = self._scratch_inverse()
            err = (self.P - exact).abs().amax((-2, -1)) / exact.abs().amax((-2, -1))
        return float(err.max())

    def predict(self, x_next: torch.Tensor):
        """Mean and variance ``(N,)`` of the next residual at inputs ``x_next`` ``(N, 1, d)``."""
        kst = _kernel_dense(self.kernel, x_next, self.X, **self.kernel_params).squeeze(-2)   # (N, H)
        kss = _kernel_dense(self.kernel, x_next, x_next, diag=True, **self.kernel_params).squeeze(-1)
        w = torch.einsum("...ij,...j->...i", self.P, kst)                                      # P k*
        mean = (w * self.R).sum(-1)
        var = (kss - (kst * w).sum(-1)).clamp_min(0.0)
        self._pending = (x_next, w, var, kss)
        return mean, var

    def push(self, x_next: torch.Tensor, r_next: torch.Tensor) -> None:
        """Replace the oldest step by the one just predicted (inputs ``x_next``, residual ``r_next``)."""
        if self._pending is None or self._pending[0] is not x_next:
            self.predict(x_next)
        _, w, var, kss = self._pending
        self._pending = None
        j = self.oldest
        n_new = self.s0sq if self.conditioning == "paper" else self.jitter * kss
        g = (var + n_new).unsqueeze(-1)                           # gamma = k** + n* - k*^T P k*
        P = self.P
        batch = torch.broadcast_shapes(P.shape[:-2], w.shape[:-1])
        if P.shape[:-2] != batch:
            P = P.expand(*batch, self.H, self.H).clone()
        wj = w[..., j:j + 1]
        inv_g = g.reciprocal()
        bvec = P[..., j, :] + w * (wj * inv_g)                    # column j after appending (P is symmetric:
        #                                                           read as row j, contiguous); bvec_j = beta
        inv_beta = bvec[..., j:j + 1].reciprocal()
        wg = w * inv_g
        new_col = bvec * (wj * inv_g * inv_beta) - wg             # the new point against the kept slots
        new_col[..., j] = (inv_g - wj.square() * inv_g.square() * inv_beta).squeeze(-1)
        # The kept slots take the rank-two correction wg w^T - bvec bvec^T / beta; slot j's row and column
        # become new_col. Both go into one in-place pass over P as a rank-four update
        #   P += wg w^T - (bvec / beta) bvec^T + e_j d^T + d e_j^T,
        # where d is new_col minus what the rank-two part leaves in row j (halved at j, which both terms hit):
        # no strided writes of column j, one sweep of memory.
        row_j = P[..., j, :] + wg[..., j:j + 1] * w - bvec        # row j after the rank-two part (bvec_j = beta)
        d = new_col - row_j
        d[..., j] *= 0.5
        e = torch.zeros_like(w)
        e[..., j] = 1.0
        U = torch.stack([wg, bvec * -inv_beta, e, d], -2)         # (N, 4, H): P += U^T V
        V = torch.stack([w, bvec, d, e], -2)
        flat = P.reshape(-1, self.H, self.H)
        flat.baddbmm_(U.reshape(-1, 4, self.H).mT, V.reshape(-1, 4, self.H))
        self.P = P
        if self.X.shape[:-2] != x_next.shape[:-2]:
            self.X = self.X.expand(*torch.broadcast_shapes(self.X.shape[:-2], x_next.shape[:-2]),
                                   *self.X.shape[-2:]).clone()
        self.X[..., j, :] = x_next[..., 0, :]
        self.R[..., j] = r_next
        n_new = torch.as_tensor(n_new, dtype=var.dtype).expand_as(var)  # kept for refactoring from scratch
        if self.noise.shape[:-1] != n_new.shape:
            self.noise = self.noise.expand(*torch.broadcast_shapes(self.noise.shape[:-1], n_new.shape),
                                           self.H).clone()
        self.noise[..., j] = n_new
        self._pushes += 1
        if self.refresh and self._pushes % self.refresh == 0:
            self._refactor()


