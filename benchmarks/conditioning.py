"""Predictive mean and variance of the next residual for many rollouts: from scratch and incrementally.

    python benchmarks/conditioning.py [--rollouts 100000] [--H 25]

Gibbs kernel, float64. ``scratch`` builds each rollout's (H+1) x (H+1) kernel matrix and factorises it
(:func:`predict_next`); ``incremental`` is one step of :class:`SlidingConditioner` (predict, then push
the new step and drop the oldest). The two agree to round-off (checked here too). Prints rollouts per
second for both and their ratio.
"""

from __future__ import annotations

import argparse
import time

import torch

from bayes_cf.kernels import GibbsKernel, make_residual
from bayes_cf.likelihoods import SlidingConditioner, predict_next
from common import best_time, emit

D = torch.float64


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rollouts", type=int, default=100_000)
    ap.add_argument("--H", type=int, default=25)
    ap.add_argument("--steps", type=int, default=5)
    args = ap.parse_args()
    N, H = args.rollouts, args.H
    g = torch.Generator().manual_seed(0)
    n = H + args.steps + 3
    t = (torch.arange(n, dtype=D) * 0.2).expand(N, n)
    x = torch.stack([t, 0.4 + 1.5 * torch.rand(N, n, generator=g, dtype=D),
                     0.1 + 0.4 * torch.rand(N, n, generator=g, dtype=D)], -1)
    r = 0.2 * torch.randn(N, n, generator=g, dtype=D)
    kern = GibbsKernel()
    with torch.no_grad():
        ts = best_time(lambda: predict_next(kern, x[:, :H], r[:, :H], x[:, H:H + 1], 0.05), repeat=2)
        cond = SlidingConditioner(kern, x[:, :H], r[:, :H], 0.05)
        times, err = [], 0.0
        for i in range(args.steps + 1):
            xn = x[:, H + i:H + i + 1]
            t0 = time.perf_counter()
            mean, var = cond.predict(xn)
            cond.push(xn, r[:, H + i])
            if i:
                times.append(time.perf_counter() - t0)
            m2, v2 = predict_next(kern, x[:, i:H + i], r[:, i:H + i], xn, 0.05)
            err = max(err, float((mean - m2).abs().max()), float((var - v2).abs().max()))
        ti = min(times)
        # stationary kernel with its own parameters on a shared grid: one P for all rollouts
        se = make_residual("se", lengthscale=1.2, sigma=0.3)
        ts_se = best_time(lambda: predict_next(se, x[:, :H, :1], r[:, :H], x[:, H:H + 1, :1], 0.05), repeat=2)
        cse = SlidingConditioner(se, x[:1, :H, :1], r[:, :H], 0.05)
        xs = x[:1, H:H + 1, :1]

        def step_se():
            cse.predict(xs)
            cse.push(xs, r[:, H])

        ti_se = best_time(step_se, repeat=3)
    emit(bench="conditioning_gibbs", rollouts=N, H=H, scratch_s=round(ts, 4), incremental_step_s=round(ti, 4),
         scratch_rollouts_per_s=round(N / ts), incremental_rollouts_per_s=round(N / ti),
         speedup=round(ts / ti, 1), max_abs_diff=err, target_90k_incremental_s="well under 0.2",
         incremental_s_at_90k_est=round(ti * 90_000 / N, 4))
    emit(bench="conditioning_se_shared_grid", rollouts=N, H=H, scratch_s=round(ts_se, 4),
         incremental_step_s=round(ti_se, 5), scratch_rollouts_per_s=round(N / ts_se),
         incremental_rollouts_per_s=round(N / ti_se))


if __name__ == "__main__":
    main()
