"""How strongly do the records reject a human-like IDM?  A profile of the pooled Bayesian IDM's posterior.

On the demo's training segments of ``fhwa-hv`` (its split and seed), the posterior mode of the pooled
IDM (the closed-form potential NUTS samples) is found with the IDM's maximum acceleration ``a`` free and
then held at each value of ``--a``, every other parameter (IDM, kernel, noise) re-optimised; the table
gives the potential ``U`` (minus the log posterior, nats) over the free mode's and the parameters.

``--braking-bound B`` saturates the IDM's acceleration smoothly from below at ``-B`` m/s^2 inside the
likelihood (``-B + softplus(k (a_IDM + B)) / k``, ``k`` 4 per m/s^2), the way the simulator clips what it
applies: if the weak interaction of the fitted IDM came from a few steps where the unbounded IDM asks
for tens of m/s^2 of braking, the bound would move the mode and the profile.

    cd benchmarks && ../.venv/bin/python idm_profile.py --model idm-se --a 0.5 1.0 --braking-bound 9 5 3

Runs on the CPU in well under a minute.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
from scipy.optimize import minimize

from bayes_cf.data import load
from bayes_cf.demo import SPLIT
from bayes_cf.fitting import potentials
from bayes_cf.fitting.bayes import select_segments
from bayes_cf.fitting.map import split_for
from bayes_cf.model.car_following import CarFollowingModel
from bayes_cf.model.priors import Priors
from bayes_cf.specs import INFERENCE_DIR, MODELS_DIR, Prior, load_inference_spec, load_model_spec

SHARPNESS = 4.0  # 1 / (m/s^2): the softplus's corner


def bounded(idm, bound: float):
    """The closed form's ``_idm`` with the acceleration saturated from below at ``-bound``."""

    def wrapped(self, *theta):
        mean, grads = idm(self, *theta)
        x = SHARPNESS * (mean + bound)
        slope = 0.5 * (1.0 + np.tanh(0.5 * x))   # d softplus / dx, without overflow
        return -bound + np.logaddexp(0.0, x) / SHARPNESS, tuple(g * slope for g in grads)

    return wrapped


def mode(pot):
    """The potential's minimum from three starts: ``(U, theta)``."""
    best = None
    for z0 in (0.0, 0.5, -0.5):
        r = minimize(pot, np.full(pot.dim, z0), jac=True, method="L-BFGS-B")
        if best is None or r.fun < best.fun:
            best = r
    return float(best.fun), pot.layout.theta(best.x)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="idm-se", help="a shipped IDM spec (idm-se, idm-matern52, idm-white)")
    ap.add_argument("--a", type=float, nargs="+", default=[0.5, 1.0], help="values at which to hold a (m/s^2)")
    ap.add_argument("--braking-bound", type=float, nargs="*", default=[], help="bounds B (m/s^2) to compare")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    table = load("fhwa-hv")
    inf = load_inference_spec(INFERENCE_DIR / "nuts.toml")
    inf = replace(inf, split=replace(inf.split, **SPLIT))
    split = split_for(inf, table, args.seed)
    batch = select_segments(split.train, 0, inf.bayes.segment_length, args.seed)
    base = load_model_spec(MODELS_DIR / f"{args.model}.toml")
    print(f"{args.model} on fhwa-hv: {batch.context.shape[0]} training segments of {batch.length} steps")
    plain = potentials._Likelihood._idm
    try:
        for bound in [None, *args.braking_bound]:
            potentials._Likelihood._idm = plain if bound is None else bounded(plain, bound)
            label = "unbounded IDM" if bound is None else f"braking bounded at -{bound:g} m/s^2"
            rows = []
            for a in [None, *args.a]:
                ms = base if a is None else replace(base, priors={**base.priors, "a": Prior(family="fixed", value=a)})
                model = CarFollowingModel(ms, table.dt)
                pot = potentials.potential_for(model, Priors(ms, hierarchical=False), batch)
                u, theta = mode(pot)
                rows.append((a, u, dict(zip(pot.layout.names, theta))))
            u0 = rows[0][1]
            print(f"\n{label}: U at the free mode {u0:.1f}")
            for a, u, th in rows:
                held = "a free" if a is None else f"a = {a:g}"
                prm = "  ".join(f"{k} {v:.3g}" for k, v in th.items())
                print(f"  {held:<9} U - U(free) {u - u0:8.1f}   {prm}")
    finally:
        potentials._Likelihood._idm = plain


if __name__ == "__main__":
    main()
