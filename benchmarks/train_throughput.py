"""DeepAR + Gibbs MAP training throughput, beside a straightforward reference, in one run.

    python benchmarks/train_throughput.py [--steps 12] [--profile]

Both train the same DeepAR mean (one LSTM layer, 64 units) on batches of 64 segments of 256 steps
(float64 GP): the project through its Pyro model (fast Gibbs matrix, closed-form Gaussian gradient), the
reference with the Gibbs matrix written densely with autograd, ``torch.linalg.cholesky`` and
``MultivariateNormal``. Prints likelihood steps per second, the time a 1,000,000-step epoch takes
(measured over ``--steps`` optimiser steps of a synthetic 1,000,000-step set), a full epoch on the
bundled data, and with ``--profile`` the top operators of the project's step.
"""

from __future__ import annotations

import argparse
import time

import pyro
import torch
from torch.distributions import MultivariateNormal

from bayes_cf.data import load
from bayes_cf.fitting.map import _batches_of, _plan, _score, segment_for
from bayes_cf.model import CarFollowingModel, ModelBatch
from bayes_cf.specs import ModelSpec
from common import emit

D = torch.float64
SPEC = ModelSpec.from_dict(dict(name="deepar-gibbs", mean="deepar", residual="gibbs"))


def synthetic_batches(n_steps: int, B: int = 64, L: int = 256, W: int = 10, dt: float = 0.2, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    n_seg = n_steps // L
    out = []
    for i in range(0, n_seg, B):
        n = min(B, n_seg - i)
        v = 15 + torch.cumsum(0.05 * torch.randn(n, W + L, generator=g), 1)
        dv = torch.cumsum(0.05 * torch.randn(n, W + L, generator=g), 1)
        s = 20 + torch.cumsum(-dv * dt, 1)
        ctx = torch.stack([s.clamp_min(2.0), dv, v], -1)
        t = (torch.arange(L, dtype=D) * dt).expand(n, L).contiguous()
        a = 0.3 * torch.randn(n, L, generator=g, dtype=D)
        out.append(ModelBatch(ctx, t, a, v[:, W:].double(), torch.cumsum(v[:, W:].double() * dt, 1), W, dt))
    return out


def reference_loss(model: CarFollowingModel, batch: ModelBatch):
    out = model.mean(batch.context, batch.warmup)
    t, l, s = batch.t, out.l.double(), out.sigma.double()
    q = l[..., :, None] ** 2 + l[..., None, :] ** 2
    K = s[..., :, None] * s[..., None, :] * torch.sqrt(2 * l[..., :, None] * l[..., None, :] / q) * \
        torch.exp(-(t[..., :, None] - t[..., None, :]) ** 2 / q)
    C = K + model.sigma_0 ** 2 * torch.eye(batch.length, dtype=D)
    L = torch.linalg.cholesky(C)
    nll = -MultivariateNormal(out.a.double(), scale_tril=L).log_prob(batch.a).sum()
    return nll, batch.n_segments * batch.length


def project_loss(model, batch):
    return _score(model, batch)


def run_steps(model, opt, batches, loss_fn, n):
    steps = 0
    t0 = time.perf_counter()
    for i in range(n):
        b = batches[i % len(batches)]
        opt.zero_grad(set_to_none=True)
        nll, k = loss_fn(model, b)
        (nll / k).backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        steps += k
    return time.perf_counter() - t0, steps


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=12, help="optimiser steps measured for each")
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args()
    torch.manual_seed(0)
    batches = synthetic_batches(1_000_000)
    per_epoch = len(batches)
    results = {}
    for name, fn in (("project", project_loss), ("reference", reference_loss)):
        torch.manual_seed(0)
        model = CarFollowingModel(SPEC, 0.2)
        model.mean.scaler.fit(batches[0].context.reshape(-1, 3))
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        run_steps(model, opt, batches, fn, 2)  # warm-up
        secs, steps = run_steps(model, opt, batches, fn, args.steps)
        results[name] = (secs, steps)
    (ps, pn), (rs, rn) = results["project"], results["reference"]
    emit(bench="train_deepar_gibbs_synthetic_1M", batch="64 x 256", optimiser_steps_measured=args.steps,
         project_steps_per_s=round(pn / ps), reference_steps_per_s=round(rn / rs),
         project_s_per_1M_epoch=round(ps / args.steps * per_epoch, 1),
         reference_s_per_1M_epoch=round(rs / args.steps * per_epoch, 1), speedup=round(rs / ps, 2),
         target_s_per_1M_epoch=20.0)

    # a full epoch on the bundled data, as the trainer runs it
    table = load("fhwa-hv")
    groups = _batches_of(segment_for(SPEC, table), table.dt)
    torch.manual_seed(0)
    model = CarFollowingModel(SPEC, table.dt)
    model.mean.scaler.fit(torch.cat([g.context.reshape(-1, 3) for g in groups]))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(0)
    t0 = time.perf_counter()
    steps = 0
    for gi, idx in _plan(groups, 64, gen):
        b = groups[gi][idx]
        opt.zero_grad(set_to_none=True)
        nll, k = _score(model, b)
        (nll / k).backward()
        opt.step()
        steps += k
    secs = time.perf_counter() - t0
    emit(bench="train_deepar_gibbs_bundled_epoch", data="fhwa-hv", steps=steps, seconds=round(secs, 3),
         steps_per_s=round(steps / secs))

    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        torch.manual_seed(0)
        model = CarFollowingModel(SPEC, 0.2)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            run_steps(model, opt, batches, project_loss, 3)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))


if __name__ == "__main__":
    pyro.clear_param_store()
    main()
