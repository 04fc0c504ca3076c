"""NUTS effective samples per second for the pooled Bayesian IDM, beside plain, untuned Pyro.

    python benchmarks/nuts_ess.py [--warmup 150] [--draws 200]

Two cases on synthetic truth: the white-noise residual on 2,000 steps (40 segments of 50), and the SE
residual on 20 segments of 50 steps. The project: the lean path (Pyro's NUTS on the closed-form potential of
:mod:`bayes_cf.fitting.potentials`, :func:`bayes_cf.fitting.nuts.nuts_chain`; what
``bayes-cf fit --inference nuts`` runs for these models: the closed-form potential of
:meth:`bayes_cf.model.CarFollowingModel.model`'s non-centred posterior with the spec's priors). Beside it, in the same
run: ``pyro_ours``, Pyro's NUTS on the project's Pyro model (``sampler = "pyro"``), and the reference,
the same model written plainly in Pyro (log-normal priors on the parameters themselves, i.e. centred;
``MultivariateNormal``/``Normal`` likelihood; default NUTS, no JIT). One chain each, the same warm-up and
draws; ESS (bulk, ArviZ) of ``T`` and the minimum over parameters, per second of sampling wall time
(warm-up included).
"""

from __future__ import annotations

import argparse
import math
import time
import warnings

import arviz as az
import pyro
import pyro.distributions as dist
import torch
from pyro.infer import MCMC, NUTS

from bayes_cf.dynamics import IDMParams, Residual, idm_acceleration, simulate_truth
from bayes_cf.fitting.bayes import select_segments
from bayes_cf.fitting.nuts import RecordingNUTS, nuts_chain
from bayes_cf.fitting.potentials import PooledIDMPotential
from bayes_cf.fitting.samplers import bayes_model
from bayes_cf.model import CarFollowingModel
from bayes_cf.model.priors import Priors
from bayes_cf.specs import DEFAULT_PRIORS, ModelSpec
from common import emit

D = torch.float64
NAMES = ("v0", "T", "s0", "a", "b")


def plain_model(x, a_obs, t, residual):
    p = {k: pyro.sample(k, dist.LogNormal(math.log(DEFAULT_PRIORS[k][0]), DEFAULT_PRIORS[k][1])) for k in NAMES}
    sigma = pyro.sample("sigma", dist.LogNormal(math.log(0.3), 0.5))
    mean = idm_acceleration(x[..., 0], x[..., 1], x[..., 2], *(p[k] for k in NAMES))
    if residual == "white":
        with pyro.plate("steps", a_obs.numel()):
            pyro.sample("obs", dist.Normal(mean.reshape(-1), (sigma ** 2 + 1e-6).sqrt()), obs=a_obs.reshape(-1))
        return
    ell = pyro.sample("lengthscale", dist.LogNormal(0.0, 0.5))
    s0 = pyro.sample("sigma_0", dist.LogNormal(math.log(0.1), 0.5))
    d2 = (t[..., :, None] - t[..., None, :]) ** 2
    K = sigma ** 2 * torch.exp(-0.5 * d2 / ell ** 2) + s0 ** 2 * torch.eye(t.shape[-1], dtype=D)
    with pyro.plate("segments", a_obs.shape[0]):
        pyro.sample("obs", dist.MultivariateNormal(mean, K), obs=a_obs)


def run(kernel, args_, warmup, draws, seed):
    pyro.set_rng_seed(seed)
    mcmc = MCMC(kernel, num_samples=draws, warmup_steps=warmup, disable_progbar=True)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mcmc.run(*args_)
    secs = time.perf_counter() - t0
    return {k: v.detach().numpy()[None] for k, v in mcmc.get_samples().items()}, secs


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--warmup", type=int, default=150)
    ap.add_argument("--draws", type=int, default=200)
    args = ap.parse_args()
    truth = IDMParams(v0=25.0, T=1.3, s0=2.5, a=1.2, b=1.8)
    for residual, n_seg in (("white", 40), ("se", 20)):
        data = simulate_truth(n_pairs=40, duration=60, idm=truth, residual=Residual(residual, 1.0, 0.2),
                              nugget=0.05, seed=0)
        batch = select_segments(data, n_seg, 50, seed=0)
        model = CarFollowingModel(ModelSpec.from_dict(dict(name="idm", mean="idm", residual=residual)), data.dt)
        priors = Priors(model.spec)
        bm = bayes_model(model, priors)
        pot = PooledIDMPotential(model, priors, batch)
        rng = __import__("numpy").random.default_rng(0)
        t0 = time.perf_counter()
        q, stats, info = nuts_chain(pot, rng.uniform(-2, 2, pot.dim), args.warmup, args.draws, seed=0)
        t_lean = time.perf_counter() - t0
        lean = priors.constrain(pot.draws_to_sites(q[None]))
        ours, t_ours = run(RecordingNUTS(bm), (batch,), args.warmup, args.draws, 0)
        named = priors.constrain(ours)
        x = batch.context.double()
        plain, t_plain = run(NUTS(plain_model), (x, batch.a, batch.t, residual), args.warmup, args.draws, 0)
        keys = [k for k in (*NAMES, "sigma", "lengthscale", "sigma_0") if k in plain and k in named]
        ess_l = {k: float(az.ess(lean[k])) for k in keys}
        ess_o = {k: float(az.ess(named[k])) for k in keys}
        ess_p = {k: float(az.ess(plain[k])) for k in keys}
        emit(bench=f"nuts_pooled_idm_{residual}", steps=int(batch.n_segments * batch.length), segments=n_seg,
             warmup=args.warmup, draws=args.draws, lean_s=round(t_lean, 2), pyro_ours_s=round(t_ours, 1),
             plain_s=round(t_plain, 1), lean_gradients=info["gradients"],
             lean_ms_per_gradient=round(1e3 * t_lean / info["gradients"], 3),
             lean_divergences=int(stats["diverging"].sum()),
             lean_ess_T_per_s=round(ess_l["T"] / t_lean, 1), pyro_ours_ess_T_per_s=round(ess_o["T"] / t_ours, 2),
             plain_ess_T_per_s=round(ess_p["T"] / t_plain, 2),
             ratio_T=round((ess_l["T"] / t_lean) / (ess_p["T"] / t_plain), 1),
             lean_min_ess_per_s=round(min(ess_l.values()) / t_lean, 1),
             plain_min_ess_per_s=round(min(ess_p.values()) / t_plain, 2),
             ratio_min=round((min(ess_l.values()) / t_lean) / (min(ess_p.values()) / t_plain), 1),
             posterior_mean_T={"lean": round(float(lean["T"].mean()), 3), "pyro_ours": round(float(named["T"].mean()), 3),
                               "plain": round(float(plain["T"].mean()), 3)},
             target="ratio_T >= 10")


if __name__ == "__main__":
    main()
