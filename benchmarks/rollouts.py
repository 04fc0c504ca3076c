"""Rollout throughput: 90,000 rollouts (30 pairs x 15 starts x 200 samples) x 50 steps, H = 25.

    python benchmarks/rollouts.py [--samples 200] [--reference-rollouts 8]

For DeepAR + Gibbs and IDM + SE (weights as initialised: throughput does not depend on training), beside

- ``reference``: a plain per-rollout, per-step Python loop that conditions from scratch (the test's
  reference), timed on ``--reference-rollouts`` rollouts and reported per sample-step;
- ``rebuild`` (DeepAR + Gibbs): the straightforward batched version that rebuilds every rollout's H x H
  Gibbs matrix densely and factorises it at every step, timed over two steps.

Prints sample-steps per second and ratios, and the wall time of a 100-vehicle, 1,000 s platoon. Targets:
at least 300,000 sample-steps per second (the 90,000 x 50 run in under 15 s), at least 100x the
reference loop, and the platoon in under 60 s.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from bayes_cf.dynamics import IDMParams, Residual, simulate_truth  # noqa: E402
from bayes_cf.model import CarFollowingModel  # noqa: E402
from bayes_cf.simulate import simulate_platoon, simulate_rollouts  # noqa: E402
from bayes_cf.specs import ModelSpec  # noqa: E402
from common import emit  # noqa: E402
from test_simulate import reference_rollout  # noqa: E402

D = torch.float64
H = 25


def rebuild_step_seconds(R: int, reps: int = 2) -> float:
    """One step of the straightforward version: dense Gibbs window matrix + Cholesky, for R rollouts."""
    g = torch.Generator().manual_seed(0)
    t = (torch.arange(H + 1, dtype=D) * 0.2).expand(R, H + 1)
    l = 0.5 + torch.rand(R, H + 1, generator=g, dtype=D)
    s = 0.1 + 0.3 * torch.rand(R, H + 1, generator=g, dtype=D)
    r = torch.randn(R, H, generator=g, dtype=D)
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        q = l[:, :, None] ** 2 + l[:, None, :] ** 2
        K = s[:, :, None] * s[:, None, :] * torch.sqrt(2 * l[:, :, None] * l[:, None, :] / q) * \
            torch.exp(-(t[:, :, None] - t[:, None, :]) ** 2 / q)
        Khh = K[:, :H, :H] + 0.01 * torch.eye(H, dtype=D)
        L = torch.linalg.cholesky(Khh)
        sol = torch.cholesky_solve(torch.stack([r, K[:, :H, H]], -1), L)
        mu = (K[:, :H, H] * sol[..., 0]).sum(-1)
        var = K[:, H, H] - (K[:, :H, H] * sol[..., 1]).sum(-1)
        (mu + var.sqrt()).sum().item()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--reference-rollouts", type=int, default=8)
    ap.add_argument("--workers", type=int, default=None, help="threads over rollout chunks (default: the library's)")
    args = ap.parse_args()
    table = simulate_truth(n_pairs=30, duration=96.0, idm=IDMParams(), residual=Residual("se", 1.2, 0.3), seed=0)
    for name, mean, residual in (("deepar-gibbs", "deepar", "gibbs"), ("idm-se", "idm", "se")):
        torch.manual_seed(0)
        model = CarFollowingModel(ModelSpec.from_dict(dict(name=name, mean=mean, residual=residual)), table.dt)
        model.mean.scaler.fit(torch.tensor(table.frame[["s", "dv", "v"]].to_numpy()))
        model.eval()
        t0 = time.perf_counter()
        ro = simulate_rollouts(model, table, samples=args.samples, history=H, seed=0, keep_scales=False,
                               workers=args.workers)
        secs = time.perf_counter() - t0
        R, S = ro.n_rollouts, ro.sim["a"].shape[-1]
        rate = R * S / secs
        # reference loop on a few rollouts
        groups = {pid: g.reset_index(drop=True) for pid, g in table.groups()}
        W = max(model.spec.segments.warmup, getattr(model.mean, "delay", 1) - 1) + 50
        z = torch.randn(S, dtype=D)
        n_ref = args.reference_rollouts
        t0 = time.perf_counter()
        with torch.no_grad():
            for i in range(n_ref):
                pid, k0 = ro.starts["pair_id"][i], int(ro.starts["k0"][i])
                reference_rollout(model, groups[pid], k0, H, S, z, W)
        ref_rate = n_ref * S / (time.perf_counter() - t0)
        line = dict(bench=f"rollouts_{name}", rollouts=R, steps=S, H=H, seconds=round(secs, 2),
                    sample_steps_per_s=round(rate), reference_loop_sample_steps_per_s=round(ref_rate, 1),
                    speedup_vs_reference=round(rate / ref_rate, 1), target="seconds < 15, >= 300000/s, >= 100x")
        if residual == "gibbs":
            step = rebuild_step_seconds(R)
            line.update(rebuild_step_s=round(step, 3), rebuild_sample_steps_per_s_conditioning_only=round(R / step),
                        speedup_vs_rebuild=round(rate / (R / step), 2))
        emit(**line)
        t0 = time.perf_counter()
        pl = simulate_platoon(model, n_vehicles=100, duration=1000.0, seed=0)
        emit(bench=f"platoon_{name}", vehicles=100, seconds_simulated=1000.0, steps=len(pl.t) - 1,
             wall_s=round(time.perf_counter() - t0, 2), target_wall_s=60.0)


if __name__ == "__main__":
    main()
