"""Multi-state likelihood and Gibbs matrix, each beside its reference, in one run.

    python benchmarks/gp_likelihood.py [--segments 64] [--T 256]

- ``multistate``: ``MultiStateGaussian.log_prob`` + gradient with respect to ``K``, the means and the
  noise (float64), beside the acceleration-only
  ``BatchGaussian`` (target: at most 1.5x its time) and the dense 3T x 3T ``MultivariateNormal``
  (target: at least 20x faster).
- ``gibbs_matrix``: the Gibbs kernel matrix with gradient through ``l(t)``, ``sigma(t)`` beside a naive
  loop-free autograd formula.
"""

from __future__ import annotations

import argparse

import torch
from torch.distributions import MultivariateNormal

from bayes_cf.kernels import GibbsKernel
from bayes_cf.likelihoods import BatchGaussian, MultiStateGaussian
from bayes_cf.likelihoods.multi_state_gaussian import state_coefficients
from common import best_time, emit

D = torch.float64


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--segments", type=int, default=64)
    ap.add_argument("--T", type=int, default=256)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    B, T, dt = args.segments, args.T, 0.2
    g = torch.Generator().manual_seed(0)
    t = (torch.arange(T, dtype=D) * dt).expand(B, T)
    l0 = 0.4 + 1.5 * torch.rand(B, T, generator=g, dtype=D)
    s0 = 0.1 + 0.4 * torch.rand(B, T, generator=g, dtype=D)
    y3 = torch.randn(B, 3, T, generator=g, dtype=D)
    loc3 = torch.randn(B, 3, T, generator=g, dtype=D)
    kern = GibbsKernel()

    with torch.no_grad():
        K0 = kern.forward(torch.stack([t, l0, s0], -1), torch.stack([t, l0, s0], -1))

    def leaves():  # the likelihood alone: K, the means and the noise are the leaves
        return (K0.clone().requires_grad_(), loc3.clone().requires_grad_(),
                torch.tensor([0.05, 0.02, 0.01], dtype=D, requires_grad=True))

    def run_multi():
        K, loc, sd = leaves()
        MultiStateGaussian(loc, K, sd, dt).log_prob(y3).sum().backward()

    def run_batch():
        K, loc, sd = leaves()
        BatchGaussian(loc[:, 0], K, sd[0]).log_prob(y3[:, 0]).sum().backward()

    c = state_coefficients(dt)
    eye = torch.eye(T, dtype=D)

    def run_dense():
        K, loc, sd = leaves()
        S = c[:, None] * c[None, :]
        cov = (S[None, :, None, :, None] * K[:, None, :, None, :]).reshape(B, 3 * T, 3 * T) + \
            torch.kron(torch.diag(sd ** 2), eye)
        MultivariateNormal(loc.reshape(B, 3 * T), cov).log_prob(y3.reshape(B, 3 * T)).sum().backward()

    tm, tb = best_time(run_multi, args.repeat), best_time(run_batch, args.repeat)
    td = best_time(run_dense, max(2, args.repeat // 2))
    emit(bench="multistate_logprob_grad", segments=B, T=T, dtype="float64", multistate_s=round(tm, 4),
         batch_gaussian_s=round(tb, 4), dense_3T_s=round(td, 4), ratio_to_batch=round(tm / tb, 3),
         speedup_vs_dense=round(td / tm, 1), target="ratio_to_batch <= 1.5, speedup_vs_dense >= 20")

    G = torch.randn(B, T, T, generator=g, dtype=D)

    def run_ours():
        l, s = l0.clone().requires_grad_(), s0.clone().requires_grad_()
        x = torch.stack([t, l, s], -1)
        (kern.forward(x, x) * G).sum().backward()

    def run_naive():
        l, s = l0.clone().requires_grad_(), s0.clone().requires_grad_()
        q = l[..., :, None] ** 2 + l[..., None, :] ** 2
        K = s[..., :, None] * s[..., None, :] * torch.sqrt(2 * l[..., :, None] * l[..., None, :] / q) * \
            torch.exp(-(t[..., :, None] - t[..., None, :]) ** 2 / q)
        (K * G).sum().backward()

    to, tn = best_time(run_ours, args.repeat), best_time(run_naive, args.repeat)
    emit(bench="gibbs_matrix_grad", segments=B, T=T, dtype="float64", ours_s=round(to, 4),
         naive_autograd_s=round(tn, 4), speedup=round(tn / to, 2))


if __name__ == "__main__":
    main()
