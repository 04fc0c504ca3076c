"""The multi-state (a, v, p) Bayesian IDM: NUTS on its closed-form potential against NUTS tracing the Pyro model.

    python benchmarks/nuts_multistate.py [--segments 20] [--length 50] [--warmup 150] [--draws 200]

The same model (``CarFollowingModel.model`` with the spec's priors, the multi-state likelihood), the same
synthetic segments and the same sampler settings, one chain each, run one after the other in this process:
``sampler = "lean"`` (:mod:`bayes_cf.fitting.multistate_potential`: one shared ``T x T`` Cholesky for a
stationary kernel, autograd, no trace) and ``sampler = "pyro"`` (Pyro's NUTS re-tracing the model). Prints
the seconds, the smallest bulk ESS, the bulk ESS of ``T`` and ``sigma_v`` per second and their ratio, and
both posterior means (the same posterior, up to Monte Carlo error), per residual. The recorded speeds and
positions get 0.05 m/s and 0.05 m of measurement noise.
"""

from __future__ import annotations

import argparse
import time
import warnings
from dataclasses import replace

import arviz as az
import numpy as np
import torch

from bayes_cf.dynamics import IDMParams, Residual, simulate_truth
from bayes_cf.fitting.bayes import select_segments
from bayes_cf.fitting.samplers import run_nuts
from bayes_cf.model import CarFollowingModel
from bayes_cf.model.priors import Priors
from bayes_cf.specs import ModelSpec, NutsSpec
from common import emit


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--segments", type=int, default=20)
    ap.add_argument("--length", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=150)
    ap.add_argument("--draws", type=int, default=200)
    ap.add_argument("--residuals", nargs="+", default=["se", "white"])
    args = ap.parse_args()
    data = simulate_truth(n_pairs=40, duration=60, idm=IDMParams(v0=25.0, T=1.3, s0=2.5, a=1.2, b=1.8),
                          residual=Residual("se", 1.0, 0.2), nugget=0.05, seed=0)
    batch = select_segments(data, args.segments, args.length, seed=0)
    # recorded speeds and positions carry measurement noise (the simulated ones are exact, which would
    # leave the posterior of sigma_v, sigma_p piled against zero): 0.05 m/s and 0.05 m
    rng = np.random.default_rng(1)
    batch = replace(batch, v=batch.v + torch.as_tensor(rng.normal(0, 0.05, tuple(batch.v.shape))),
                    p=batch.p + torch.as_tensor(rng.normal(0, 0.05, tuple(batch.p.shape))))
    for residual in args.residuals:
        spec = ModelSpec.from_dict(dict(name="idm", mean="idm", residual=residual, likelihood="multistate"))
        model = CarFollowingModel(spec, data.dt).eval()
        priors = Priors(spec)
        row = {"bench": f"nuts_multistate_idm_{residual}", "segments": batch.n_segments, "steps": batch.n_segments
               * (batch.length - 1), "warmup": args.warmup, "draws": args.draws}
        for sampler in ("lean", "pyro"):
            ns = NutsSpec(chains=1, warmup=args.warmup, draws=args.draws, sampler=sampler)
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                post, stats, _ = run_nuts(model, priors, batch, ns, seed=0, quiet=True)
            secs = time.perf_counter() - t0
            named = priors.constrain(post)
            row[f"{sampler}_s"] = round(secs, 2)
            row[f"{sampler}_divergences"] = int(np.asarray(stats["diverging"]).sum())
            ess = {k: float(az.ess(named[k])) for k in priors.free()}
            row[f"{sampler}_min_ess"] = round(min(ess.values()), 1)
            for k in ("T", "sigma_v"):
                row[f"{sampler}_ess_{k}_per_s"] = round(ess[k] / secs, 2)
            row[f"{sampler}_mean_T"] = round(float(named["T"].mean()), 4)
            row[f"{sampler}_mean_sigma_v"] = round(float(named["sigma_v"].mean()), 4)
        for k in ("T", "sigma_v"):
            row[f"ratio_ess_{k}_per_s"] = round(row[f"lean_ess_{k}_per_s"] / max(row[f"pyro_ess_{k}_per_s"], 1e-9), 1)
        emit(**row)


if __name__ == "__main__":
    main()
