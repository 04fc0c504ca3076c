"""The Bayesian IDM at scale: pooled on hours of driving, hierarchical on every driver of the bundled data.

    python benchmarks/nuts_scale.py pooled [--hours 10] [--chains 4] [--warmup 500] [--draws 500] [--workers 2]
    python benchmarks/nuts_scale.py hierarchical [--residual white] [--chains 4] [--warmup 500] [--draws 500]

``pooled``: IDM + SE on every pair of ``synthetic:idm-se?hours=H`` (every segment of 50 steps; under the
multi-state likelihood the source carries ``--observation-noise`` on speed and position, without which that
likelihood is unbounded and the fit refuses the records), by
``fit_bayes`` with the shipped NUTS settings (lean sampler, chains in ``--workers`` processes). Targets
(issue 12, this 2-core machine): 10 hours (180,000 steps), 4 chains of 500 + 500 in under 10 minutes,
R-hat at most 1.01 and bulk ESS at least 400 for every parameter; the true IDM should sit inside the
posterior. ``hierarchical``: every driver of ``fhwa-hv``, target under 30 minutes and fewer than 1 %
divergences. Prints one JSON line: wall seconds, steps, segments, drivers, R-hat, ESS, divergences, and
the posterior means beside the truth where there is one.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

from bayes_cf.data import load
from bayes_cf.fitting import fit_bayes
from bayes_cf.specs import load_inference_spec, load_model_spec
from common import emit


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("case", choices=["pooled", "hierarchical"])
    ap.add_argument("--hours", type=float, default=10.0)
    ap.add_argument("--residual", default=None, help="default: se (pooled), white (hierarchical)")
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--warmup", type=int, default=500)
    ap.add_argument("--draws", type=int, default=500)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--likelihood", choices=["multistate", "accel"], default=None,
                    help="default: the shipped spec's (multistate); the README's figures name the one they ran")
    ap.add_argument("--observation-noise", type=float, default=0.01,
                    help="the synthetic source's sigma_v (m/s) and sigma_p (m) under the multi-state likelihood "
                         "(default 0.01, about the bundled records' size)")
    ap.add_argument("--out", help="a run folder to keep the fit in (posterior.nc, diagnostics.json)")
    args = ap.parse_args()
    residual = args.residual or ("se" if args.case == "pooled" else "white")
    spec = load_model_spec(f"idm-{residual}")
    spec = replace(spec, likelihood=args.likelihood or spec.likelihood)
    if args.case == "pooled":
        noise = args.observation_noise if spec.likelihood == "multistate" else 0.0
        extra = f"&sigma_v={noise:g}&sigma_p={noise:g}" if noise > 0 else ""
        data = load(f"synthetic:idm-se?hours={args.hours:g}{extra}")
    else:
        data = load("fhwa-hv")
    inf = load_inference_spec("nuts")
    inf = replace(inf, nuts=replace(inf.nuts, chains=args.chains, warmup=args.warmup, draws=args.draws,
                                    workers=args.workers),
                  bayes=replace(inf.bayes, hierarchical=args.case == "hierarchical", prior_predictive=False,
                                posterior_predictive_draws=20))
    inf = replace(inf, split=replace(inf.split, n_test=0, val_fraction=0.0))  # every pair (and driver) is fitted
    t0 = time.perf_counter()
    res = fit_bayes(spec, inf, data, seed=args.seed, quiet=True, out_dir=args.out,
                    overwrite=True)
    wall = time.perf_counter() - t0
    d = res.diagnostics
    post = res.idata.posterior
    n_seg = int(post.sizes.get("segment", 0)) or int(res.idata.log_likelihood.sizes["segment"])
    row = {"bench": f"nuts_{args.case}_idm_{residual}", "likelihood": spec.likelihood, "data": data.name,
           "segments": n_seg,
           "steps": n_seg * inf.bayes.segment_length, "chains": args.chains, "warmup": args.warmup,
           "draws": args.draws, "workers": args.workers, "wall_s": round(wall, 1),
           "max_r_hat": round(d["max_r_hat"], 4), "min_ess_bulk": round(d["min_ess_bulk"], 1),
           "divergences": d["divergences"], "divergence_share": round(d["divergences"] / (args.chains * args.draws), 4),
           "mean_tree_depth": round(d["mean_tree_depth"], 2)}
    if args.case == "hierarchical":
        row["drivers"] = int(post.sizes["driver"])
        names = [f"{k}_pop" for k in ("v0", "T", "s0", "a", "b")]
    else:
        names = ["v0", "T", "s0", "a", "b", "lengthscale", "sigma", "sigma_0", "sigma_v", "sigma_p"]
        truth = data.info.get("truth", {})
        row["truth"] = {**truth.get("idm", {}), **{k: truth.get("residual", {}).get(k) for k in ("lengthscale", "sigma")},
                        "sigma_0": truth.get("nugget"), **truth.get("observation_noise", {})}
    row["posterior_mean"] = {k: round(float(post[k].mean()), 4) for k in names if k in post}
    row["posterior_sd"] = {k: round(float(post[k].std()), 4) for k in names if k in post}
    emit(**row)


if __name__ == "__main__":
    main()
