"""NUTS under Gaussian against Student-t observation noise: PSIS-LOO's Pareto k and p_loo, and the cost.

The shipped IDM spec (``--model``, IDM + SE by default, multi-state likelihood) is fitted by the shipped
``nuts`` inference spec under both noise families (Student-t: ``[noise] nu`` of ``--nu``, the weights drawn by
Gibbs steps between the NUTS transitions, :mod:`bayes_cf.fitting.student_t_gibbs`), on a bundled record
(``--record fhwa-hv``) or on a synthetic IDM + SE truth with planted glitches (``--hours``, ``--glitch-rate``,
``--glitch-size``, noise 0.02 m/s and 0.02 m). One JSON line per fit: wall time, the sampler's diagnostics,
PSIS-LOO by segment (elpd, p_loo, segments with Pareto k > 0.7, the number of sampled parameters), the
posterior means and, on the synthetic truth, their errors relative to it.

    cd benchmarks && ../.venv/bin/python student_t_nuts.py --record fhwa-hv
    cd benchmarks && ../.venv/bin/python student_t_nuts.py --hours 0.5 --chains 2 --warmup 300 --draws 300
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

from common import emit

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from bayes_cf.data import load  # noqa: E402
from bayes_cf.fitting import fit_bayes  # noqa: E402
from bayes_cf.specs import load_inference_spec, load_model_spec  # noqa: E402



def _truth(data) -> dict:
    """The synthetic truth's IDM, kernel and noise parameters by the specs' names (empty for a record)."""
    t = data.info.get("truth") if isinstance(data.info, dict) else None
    if not t:
        return {}
    res = t["residual"]
    return {**t["idm"], "lengthscale": res["lengthscale"], "sigma": res["sigma"], "sigma_0": t["nugget"],
            **t["observation_noise"]}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--record", help="a bundled record (fhwa-hv) instead of the synthetic truth")
    ap.add_argument("--hours", type=float, default=0.5)
    ap.add_argument("--glitch-rate", type=float, default=0.01)
    ap.add_argument("--glitch-size", type=float, default=0.2)
    ap.add_argument("--model", default="idm-se")
    ap.add_argument("--nu", type=float, default=4.0)
    ap.add_argument("--families", nargs="+", default=["gaussian", "student_t"])
    ap.add_argument("--chains", type=int)
    ap.add_argument("--warmup", type=int)
    ap.add_argument("--draws", type=int)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    import arviz as az

    if args.record:
        data = load(args.record)
    else:
        data = load(f"synthetic:idm-se?hours={args.hours}&seed=1&sigma_v=0.02&sigma_p=0.02"
                    f"&glitch_rate={args.glitch_rate}&glitch_size={args.glitch_size}")
    inf = load_inference_spec("nuts")
    ns = replace(inf.nuts, workers=args.workers, **{k: getattr(args, k) for k in ("chains", "warmup", "draws")
                                                    if getattr(args, k) is not None})
    inf = replace(inf, nuts=ns, bayes=replace(inf.bayes, prior_predictive=False))
    if not args.record:
        inf = replace(inf, split=replace(inf.split, n_test=2, min_test_duration=30.0))
    base = load_model_spec(args.model)
    for family in args.families:
        spec = replace(base, name=f"{base.name}-{family}", noise_family=family, noise=replace(base.noise, nu=args.nu))
        t0 = time.perf_counter()
        r = fit_bayes(spec, inf, data, seed=args.seed, quiet=True)
        seconds = time.perf_counter() - t0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            loo = az.loo(r.idata, pointwise=True)
        post = r.idata.posterior
        sampled = [v for v in post.data_vars if v.startswith("z_")]
        truth = _truth(data)
        names = ("v0", "T", "s0", "a", "b", "lengthscale", "sigma", "sigma_0", "sigma_v", "sigma_p")
        means = {k: float(post[k].mean()) for k in names if k in post}
        out = {"data": data.name, "model": base.name, "family": family, "seconds": round(seconds, 1),
               "chains": ns.chains, "warmup": ns.warmup, "draws": ns.draws,
               "segments": int(r.idata.log_likelihood.sizes["segment"]),
               "divergences": r.diagnostics.get("divergences"), "max_r_hat": r.diagnostics.get("max_r_hat"),
               "min_ess_bulk": r.diagnostics.get("min_ess_bulk"),
               "elpd_loo": float(loo.elpd_loo), "elpd_se": float(loo.se), "p_loo": float(loo.p_loo),
               "sampled_parameters": len(sampled), "pareto_k_over_0.7": int(np.sum(loo.pareto_k.values > 0.7)),
               "max_pareto_k": float(loo.pareto_k.values.max()), "means": {k: round(v, 4) for k, v in means.items()}}
        if truth:
            out["relative_errors"] = {k: round(means[k] / truth[k] - 1.0, 4) for k in truth if k in means}
        emit(**out)


if __name__ == "__main__":
    main()
