"""The project's NUTS (Pyro's, on the closed-form potential) against the hand-written NumPy NUTS it replaced.

    python benchmarks/nuts_pyro_potential.py [--warmup 300] [--draws 300] [--chains 2] [--cases se:40:256]

The question of issue 13: is a hand-written sampler worth keeping once the likelihood is in closed form
anyway? Both samplers run the very same potential (:class:`~bayes_cf.fitting.potentials.PooledIDMPotential`,
the pooled Bayesian IDM's non-centred posterior): ``numpy`` is the sampler bayes_cf had
(``numpy_nuts.py``, kept here as the reference), ``pyro`` is :func:`bayes_cf.fitting.nuts.nuts_chain`
(Pyro's ``NUTS(potential_fn=...)``, the potential as a torch function whose gradient is the closed form).
Same segments of synthetic truth, warm-up, draws, target acceptance, tree depth and a diagonal mass matrix;
chains one after another with BLAS on one thread, as ``fit_bayes`` runs them. Printed: ESS (bulk, ArviZ,
over the chains) of ``T`` and the minimum over the parameters per second of wall time (warm-up included),
their ratio (NumPy over Pyro), the gradient evaluations and the divergences. The rule was: keep the
hand-written sampler only if it is at least 3x faster.
"""

from __future__ import annotations

import argparse
import time

import arviz as az
import numpy as np
from threadpoolctl import threadpool_limits

from bayes_cf.dynamics import IDMParams, Residual, simulate_truth
from bayes_cf.fitting.bayes import select_segments
from bayes_cf.fitting.nuts import nuts_chain
from bayes_cf.fitting.potentials import PooledIDMPotential
from bayes_cf.model import CarFollowingModel
from bayes_cf.model.priors import Priors
from bayes_cf.specs import ModelSpec
from common import emit
from numpy_nuts import nuts_chain as numpy_nuts_chain


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--warmup", type=int, default=300)
    ap.add_argument("--draws", type=int, default=300)
    ap.add_argument("--chains", type=int, default=2)
    ap.add_argument("--cases", default="white:40:50,se:20:50,se:40:256",
                    help="residual:segments:steps, comma-separated")
    args = ap.parse_args()
    truth = IDMParams(v0=25.0, T=1.3, s0=2.5, a=1.2, b=1.8)
    cases = [(r, int(n), int(L)) for r, n, L in (c.split(":") for c in args.cases.split(","))]
    for residual, n_seg, length in cases:
        data = simulate_truth(n_pairs=40, duration=120, idm=truth, residual=Residual(residual, 1.0, 0.2),
                              nugget=0.05, seed=0)
        batch = select_segments(data, n_seg, length, seed=0)
        model = CarFollowingModel(ModelSpec.from_dict(dict(name="idm", mean="idm", residual=residual)), data.dt)
        priors = Priors(model.spec)
        pot = PooledIDMPotential(model, priors, batch)
        res = {}
        with threadpool_limits(limits=1, user_api="blas"):
            for name in ("numpy", "pyro"):
                zs, grads, divs = [], 0, 0
                t0 = time.perf_counter()
                for c in range(args.chains):
                    q0 = np.random.default_rng(1009 + c).uniform(-2.0, 2.0, pot.dim)
                    chain = numpy_nuts_chain if name == "numpy" else nuts_chain
                    q, stats, info = chain(pot, q0, args.warmup, args.draws, seed=c, target_accept=0.8,
                                           max_tree_depth=10)
                    grads += info["gradients"]
                    divs += int(np.sum(stats["diverging"]))
                    zs.append(q)
                secs = time.perf_counter() - t0
                post = priors.constrain(pot.draws_to_sites(np.stack(zs)))
                ess = {k: float(az.ess(np.asarray(v))) for k, v in post.items() if np.asarray(v).ndim == 2}
                res[name] = dict(seconds=round(secs, 2), gradients=grads, divergences=divs,
                                 ess_T_per_s=round(ess["T"] / secs, 2), min_ess_per_s=round(min(ess.values()) / secs, 2),
                                 mean_T=round(float(np.mean(post["T"])), 4))
        emit(bench=f"nuts_numpy_vs_pyro_on_closed_form_{residual}", segments=n_seg, length=length,
             steps=n_seg * length, chains=args.chains, warmup=args.warmup, draws=args.draws, numpy=res["numpy"],
             pyro=res["pyro"], ratio_ess_T_per_s=round(res["numpy"]["ess_T_per_s"] / res["pyro"]["ess_T_per_s"], 2),
             ratio_min_ess_per_s=round(res["numpy"]["min_ess_per_s"] / res["pyro"]["min_ess_per_s"], 2),
             keep_numpy_if="ratio >= 3")


if __name__ == "__main__":
    main()
