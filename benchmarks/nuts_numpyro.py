"""The pooled Bayesian IDM: the project's NUTS beside NumPyro's on the same model and data, ESS per second.

    python benchmarks/nuts_numpyro.py [--segments 0] [--length 50] [--warmup 500] [--draws 500] [--chains 2]
                                      [--pairs 16]

The model is the one ``tests/test_numpyro_check.py`` writes independently in NumPyro (JAX on CPU, float64)
and checks against the project's posterior; the data are the same segments of a synthetic truth (every
segment by default). Both run their chains one after another in this process. NumPyro's time is given with
its JIT compilation (a first run) and without it (the same run again); the project's lean NUTS has no
compilation. Pyro's NUTS kernel on the same closed-form potential (``--pyro-kernel 1``) runs beside them. Prints wall seconds, bulk ESS of ``T`` and the smallest over parameters, per second, and ratios.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import arviz as az
import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from bayes_cf.dynamics import IDMParams, Residual, simulate_truth  # noqa: E402
from bayes_cf.fitting.bayes import select_segments  # noqa: E402
from bayes_cf.fitting.nuts import nuts_chain, pyro_nuts_chain  # noqa: E402
from bayes_cf.fitting.potentials import potential_for  # noqa: E402
from bayes_cf.model import CarFollowingModel  # noqa: E402
from bayes_cf.model.priors import Priors  # noqa: E402
from bayes_cf.specs import ModelSpec  # noqa: E402
from common import emit  # noqa: E402
from test_numpyro_check import IDM, KERNEL_SITES, numpyro_model  # noqa: E402


def main() -> None:
    import jax
    from numpyro.infer import MCMC, NUTS

    ap = argparse.ArgumentParser()
    ap.add_argument("--segments", type=int, default=0, help="0: every segment")
    ap.add_argument("--length", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=500)
    ap.add_argument("--draws", type=int, default=500)
    ap.add_argument("--chains", type=int, default=2)
    ap.add_argument("--residuals", nargs="+", default=["white", "se"])
    ap.add_argument("--pairs", type=int, default=16, help="followers of the synthetic truth (60 s each)")
    ap.add_argument("--pyro-kernel", type=int, default=1, choices=(0, 1),
                    help="1: also Pyro's NUTS kernel on the same potential (the sampler the lean one replaced)")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    data = simulate_truth(n_pairs=args.pairs, duration=60, idm=IDMParams(v0=25.0, T=1.3, s0=2.5, a=1.2, b=1.8),
                          residual=Residual("se", 1.0, 0.25), nugget=0.1, seed=11)
    batch = select_segments(data, args.segments, args.length, seed=0)
    for residual in args.residuals:
        model = CarFollowingModel(ModelSpec.from_dict(dict(name="idm", mean="idm", residual=residual)), data.dt).eval()
        priors = Priors(model.spec)
        pot = potential_for(model, priors, batch)
        sites = list(IDM) + list(KERNEL_SITES[residual])
        runs = {}
        for label, chain in (("ours", nuts_chain), ("pyro_kernel", pyro_nuts_chain))[:1 + args.pyro_kernel]:
            t0 = time.perf_counter()
            draws = []
            with threadpool_limits(limits=1, user_api="blas"):
                for c in range(args.chains):
                    q0 = np.random.default_rng(c).uniform(-0.5, 0.5, pot.dim)
                    draws.append(chain(pot, q0, args.warmup, args.draws, seed=c)[0])
            named = priors.constrain(pot.draws_to_sites(np.stack(draws)))
            runs[label] = (time.perf_counter() - t0, {n: float(az.ess(named[n])) for n in sites}, named)
        t_ours, ess_o, named = runs["ours"]
        x = batch.context[:, batch.warmup:].double().numpy()
        kw = dict(s=x[..., 0], dv=x[..., 1], v=x[..., 2], t=batch.t[0].double().numpy(), y=batch.a.double().numpy(),
                  residual=residual, white_nugget=float(model.spec.noise.sigma_0))
        times = []
        mcmc = MCMC(NUTS(numpyro_model), num_warmup=args.warmup, num_samples=args.draws, num_chains=args.chains,
                    chain_method="sequential", progress_bar=False)
        for _ in range(2):  # the first run compiles; the second reuses the compiled sampler
            t0 = time.perf_counter()
            mcmc.run(jax.random.PRNGKey(0), **kw)
            theirs = {n: np.asarray(v).reshape(args.chains, -1) for n, v in mcmc.get_samples(group_by_chain=True).items()
                      if n in sites}
            times.append(time.perf_counter() - t0)
        ess_n = {n: float(az.ess(theirs[n])) for n in sites}
        emit(bench=f"nuts_vs_numpyro_idm_{residual}", steps=batch.n_segments * batch.length, chains=args.chains,
             warmup=args.warmup, draws=args.draws, ours_s=round(t_ours, 1), numpyro_s_with_compile=round(times[0], 1),
             numpyro_s=round(times[1], 1), ours_ess_T_per_s=round(ess_o["T"] / t_ours, 1),
             numpyro_ess_T_per_s=round(ess_n["T"] / times[1], 1),
             ours_min_ess_per_s=round(min(ess_o.values()) / t_ours, 1),
             numpyro_min_ess_per_s=round(min(ess_n.values()) / times[1], 1),
             ratio_T=round((ess_o["T"] / t_ours) / (ess_n["T"] / times[1]), 2),
             ratio_min=round((min(ess_o.values()) / t_ours) / (min(ess_n.values()) / times[1]), 2),
             mean_T_ours=round(float(named["T"].mean()), 4), mean_T_numpyro=round(float(theirs["T"].mean()), 4),
             **({} if "pyro_kernel" not in runs else dict(
                 pyro_kernel_s=round(runs["pyro_kernel"][0], 1),
                 pyro_kernel_ess_T_per_s=round(runs["pyro_kernel"][1]["T"] / runs["pyro_kernel"][0], 1),
                 ratio_T_to_pyro_kernel=round((ess_o["T"] / t_ours) / (runs["pyro_kernel"][1]["T"] / runs["pyro_kernel"][0]), 2),
                 mean_T_pyro_kernel=round(float(runs["pyro_kernel"][2]["T"].mean()), 4))))


if __name__ == "__main__":
    main()
