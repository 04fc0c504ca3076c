"""The hierarchical Bayesian IDM's potential: the NumPy prior with its gradient by hand beside the same map
through torch's graph and autograd (``HierarchicalIDMPotential.torch_call``), on every driver of a bundled set.

    python benchmarks/hierarchical_potential.py [--data fhwa-hv] [--likelihood accel|multistate]
                                                [--residual white] [--segment-length 50] [--chain 150]

Prints one JSON line per likelihood: the segments and drivers, seconds per call of each (the best of five
runs of 200 calls at a prior draw), the ratio, the largest difference of value and gradient over 20 random
draws, and the wall time of one short NUTS chain (``--chain`` warm-up and as many draws, the same seed) on
each. The two chains start alike and part after the first rounding difference (a NUTS trajectory amplifies
it; ``max_draw_diff`` says how far), so their times compare chains of one length, not one trajectory; the
per-call ratio is the like-for-like figure.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
import torch

from bayes_cf.data import load
from bayes_cf.fitting.bayes import select_segments
from bayes_cf.fitting.nuts import nuts_chain
from bayes_cf.fitting.potentials import potential_for
from bayes_cf.model import CarFollowingModel
from bayes_cf.model.priors import Priors
from bayes_cf.specs import load_model_spec
from common import best_time, emit


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="fhwa-hv")
    ap.add_argument("--likelihood", choices=["accel", "multistate"], nargs="+", default=["accel", "multistate"])
    ap.add_argument("--residual", default="white")
    ap.add_argument("--segment-length", type=int, default=50)
    ap.add_argument("--chain", type=int, default=150, help="warm-up iterations and draws of the timed chains")
    args = ap.parse_args()
    torch.set_num_threads(1)
    data = load(args.data)
    batch = select_segments(data, 0, args.segment_length, seed=0)
    for likelihood in args.likelihood:
        spec = replace(load_model_spec(f"idm-{args.residual}"), likelihood=likelihood)
        model = CarFollowingModel(spec, data.dt)
        model.mean.scaler.fit(torch.tensor(data.frame[["s", "dv", "v"]].to_numpy()))
        pot = potential_for(model.eval(), Priors(spec, hierarchical=True), batch)
        rng = np.random.default_rng(0)
        worst_u = worst_g = 0.0
        for _ in range(20):
            q = rng.normal(0.0, 0.5, pot.dim)
            (u, g), (u_ref, g_ref) = pot(q), pot.torch_call(q)
            if np.isfinite(u_ref):
                worst_u = max(worst_u, abs(u - u_ref) / max(1.0, abs(u_ref)))
                worst_g = max(worst_g, float(np.max(np.abs(g - g_ref)) / max(1.0, np.max(np.abs(g_ref)))))
        q = np.zeros(pot.dim)
        t_np = best_time(lambda: [pot(q) for _ in range(200)]) / 200
        t_torch = best_time(lambda: [pot.torch_call(q) for _ in range(200)]) / 200
        walls, draws = {}, {}
        for name, fn in (("numpy", pot), ("torch", pot.torch_call)):
            t0 = time.perf_counter()
            draws[name] = nuts_chain(fn, np.zeros(pot.dim), args.chain, args.chain, seed=0)[0]
            walls[name] = time.perf_counter() - t0
        emit(bench="hierarchical_potential", data=data.name, likelihood=likelihood, residual=args.residual,
             segments=int(batch.n_segments), drivers=int(batch.driver.max()) + 1, dim=int(pot.dim),
             call_ms_numpy=round(t_np * 1e3, 3), call_ms_torch=round(t_torch * 1e3, 3),
             ratio=round(t_torch / t_np, 2), max_rel_diff_value=worst_u, max_rel_diff_grad=worst_g,
             chain=f"{args.chain} + {args.chain}", chain_s_numpy=round(walls["numpy"], 1),
             chain_s_torch=round(walls["torch"], 1), chain_ratio=round(walls["torch"] / walls["numpy"], 2),
             max_draw_diff=float(np.max(np.abs(draws["numpy"] - draws["torch"]))))


if __name__ == "__main__":
    main()
