"""The Bayesian IDM: pooled (and hierarchical) IDM on any GP residual, by NUTS or SVI, as ArviZ data.

Priors (``[priors]`` of the inference spec; defaults in :data:`bayes_cf.specs.DEFAULT_PRIORS`): every
positive parameter ``theta`` is log-normal around a median, ``theta = median * exp(log_sd * z)`` with
``z ~ N(0, 1)``. The sampler sees only the standard-normal ``z`` (sites ``z_v0``, ``z_T`` ...): a
non-centred, round posterior for NUTS; ``theta`` itself is recorded in the posterior.

- IDM: ``v0, T, s0, a, b`` (delta 4).
- Residual: for a stationary kernel its ``lengthscale`` and ``sigma``; with the white-noise kernel only
  ``sigma``: under the acceleration-only likelihood ``K + sigma_0^2 I = (sigma^2 + sigma_0^2) I`` cannot
  tell the two apart, so the nugget is fixed at the model spec's ``noise.sigma_0`` (the measurement
  noise the user states) and ``sigma`` is the process noise that enters the state, the same treatment
  as MAP's and the simulation's (:func:`white_nugget`); with the Gibbs kernel the network that predicts ``l(t)``, ``sigma(t)`` is a
  point estimate: fitted by MAP first and held fixed under NUTS, or learned jointly under SVI (its
  weights are ``pyro.module`` parameters, i.e. a point-mass guide) while the IDM and the nugget stay
  Bayesian.
- Nugget ``sigma_0``.

Hierarchical (``bayes.hierarchical = true``): per-driver ``z`` around a population mean, non-centred,
``z_d = mu + diag(tau) L_corr e_d`` with ``e_d ~ N(0, I)``, ``tau ~ HalfNormal(0.3)`` and an
``LKJCholesky(5, 2)`` correlation prior between the five IDM parameters.

The likelihood is the model spec's (acceleration-only or multi-state) over every segment of
``bayes.segment_length`` consecutive steps of the training pairs (``bayes.n_segments = 0``, the default),
or over a seeded subsample of ``bayes.n_segments`` of them, an explicit option that ``fit.json``
(``segments.selection``) and the report state.
"""

from __future__ import annotations

import math
import os
import warnings
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyro
import pyro.distributions as dist
import torch
from pyro.infer import MCMC

from bayes_cf import settings
from bayes_cf.data.segments import segment
from bayes_cf.data.table import PairTable
from bayes_cf.errors import DataError, SpecError
from bayes_cf.fitting.nuts import RecordingNUTS
from bayes_cf.kernels import residual_class
from bayes_cf.linalg import JitterWarning
from bayes_cf.means import IDM_PARAMS
from bayes_cf.model import CarFollowingModel, ModelBatch, to_batch
from bayes_cf.model.car_following import nugget_treatment, white_nugget
from bayes_cf.model.diagnostics import mean_diagnostics
from bayes_cf.provenance import atomic_torch_save, atomic_write_json, provenance
from bayes_cf.runfolder import RunFolder
from bayes_cf.specs import InferenceSpec, ModelSpec

__all__ = ["BayesianIDM", "BayesResult", "compare_fits", "diagnostics", "fit_bayes",
           "posterior_draws", "loo_by_group", "svi_against_nuts", "select_segments", "white_nugget"]



def available_segments(table: PairTable, length: int) -> int:
    """How many non-overlapping segments of ``length`` consecutive steps ``table``'s pairs hold."""
    segs = segment(table, length=length, warmup=0, min_span=length, lengths="exact")
    return sum(len(b) for b in segs.batches if b.length == length)


def select_segments(table: PairTable, n_segments: int, length: int, seed: int = 0) -> tuple[ModelBatch, np.ndarray]:
    """Segments of ``length`` consecutive steps: all of them (``n_segments = 0``, the default of the specs), or
    a subsample of ``n_segments`` spread over the pairs (seeded).

    Returns the batch and each segment's driver index (pairs of one follower share a driver); the batch's
    ``pairs`` attribute holds each segment's pair id (for leave-one-pair-out checks).
    """
    segs = segment(table, length=length, warmup=0, min_span=length, lengths="exact")
    full = [b for b in segs.batches if b.length == length]
    if not full:
        raise DataError(table.name, f"no pair has {length} consecutive steps for the Bayesian fit")
    b = full[0]
    if n_segments <= 0 or n_segments >= len(b):
        drivers = table.meta.loc[list(b.pair_id), "follower_id"].astype(str).to_numpy()
        _, driver_idx = np.unique(drivers, return_inverse=True)
        out = to_batch(b, table.dt)
        out.pairs = np.asarray(b.pair_id, dtype=str)
        return out, driver_idx
    rng = np.random.default_rng(seed)
    # round-robin over pairs so that many drivers are represented
    order = []
    by_pair = {}
    for i, p in enumerate(b.pair_id):
        by_pair.setdefault(p, []).append(i)
    lists = [rng.permutation(v).tolist() for _, v in sorted(by_pair.items())]
    rng.shuffle(lists)
    while len(order) < min(n_segments, len(b)):
        for lst in lists:
            if lst and len(order) < n_segments:
                order.append(lst.pop())
    idx = np.sort(np.array(order))
    sub = type(b)(pair_id=b.pair_id[idx], start=b.start[idx], warmup=0, length=length,
                  columns={k: v[idx] for k, v in b.columns.items()})
    drivers = table.meta.loc[list(sub.pair_id), "follower_id"].astype(str).to_numpy()
    _, driver_idx = np.unique(drivers, return_inverse=True)
    out = to_batch(sub, table.dt)
    out.pairs = np.asarray(sub.pair_id, dtype=str)
    return out, driver_idx


def _nc(name: str, prior, shape=()):
    """A log-normal parameter sampled through its standard-normal ``z_<name>``."""
    median, log_sd = prior
    z = pyro.sample(f"z_{name}", dist.Normal(torch.zeros(shape, dtype=torch.float64), 1.0).to_event(len(shape)))
    return median * torch.exp(log_sd * z)


class BayesianIDM:
    """The Bayesian IDM as a Pyro model over a batch of segments: ``model(batch, obs=True)``.

    Parameters
    ----------
    model : CarFollowingModel
        With the IDM mean (its Gibbs context network, if any, is used as it is).
    priors : dict
        ``name -> (median, log_sd)``.
    hierarchical : bool
    driver : numpy.ndarray, optional
        Driver index of each segment (hierarchical only).
    learn_network : bool
        Register the Gibbs context network with Pyro (SVI learns it jointly).
    """

    def __init__(self, model: CarFollowingModel, priors: dict, hierarchical: bool = False, driver=None,
                 learn_network: bool = False):
        if model.spec.mean != "idm":
            raise SpecError(model.spec.name, "the Bayesian methods take the IDM mean", key="mean")
        self.model, self.priors, self.hierarchical = model, priors, hierarchical
        self.driver = None if driver is None else torch.as_tensor(driver, dtype=torch.long)
        self.n_drivers = 0 if driver is None else int(self.driver.max()) + 1
        self.learn_network = learn_network

    def idm_params(self):
        if not self.hierarchical:
            return {k: _nc(k, self.priors[k]) for k in IDM_PARAMS}
        D = self.n_drivers
        mu = pyro.sample("z_pop", dist.Normal(torch.zeros(5, dtype=torch.float64), 1.0).to_event(1))
        tau = pyro.sample("tau", dist.HalfNormal(torch.full((5,), 0.3, dtype=torch.float64)).to_event(1))
        L = pyro.sample("L_corr", dist.LKJCholesky(5, torch.tensor(2.0, dtype=torch.float64)))
        with pyro.plate("drivers", D):
            e = pyro.sample("z_driver", dist.Normal(torch.zeros(5, dtype=torch.float64), 1.0).to_event(1))
        zd = mu + (tau.unsqueeze(-1) * L @ e.unsqueeze(-1)).squeeze(-1)       # (D, 5)
        per_seg = zd[..., self.driver, :]                                      # (n, 5)
        return {k: self.priors[k][0] * torch.exp(self.priors[k][1] * per_seg[..., i:i + 1])
                for i, k in enumerate(IDM_PARAMS)}

    def __call__(self, batch: ModelBatch, obs=True):
        if self.learn_network and self.model.mean.uses_scales:
            pyro.module("context", self.model.mean.context)
            pyro.module("heads", self.model.mean.heads)
        theta = self.idm_params()
        sampled = self.model.residual.sampled_scales  # the residual's own scales are sampled; Gibbs has none
        kp = {k: _nc(k, self.priors[k]) for k in sampled} or None
        fixed = white_nugget(self.model.spec)
        nugget = (torch.tensor(fixed, dtype=torch.float64) if fixed is not None
                  else _nc("sigma_0", self.priors["sigma_0"]))
        a_mean = self.model.mean(batch.context, batch.warmup, params=theta).a
        scales = [nugget] + list((kp or {}).values())
        if not (bool(torch.isfinite(a_mean).all())
                and all(bool(((x > 1e-8) & (x < 1e6)).all()) for x in scales)):
            # outside the support the sampler can handle (a warm-up proposal with v0 near 0, or a scale
            # that over- or underflows): zero density, a divergent transition for NUTS, rather than an
            # error that would end the chain
            pyro.factor("outside_support", torch.tensor(-math.inf, dtype=torch.float64))
            theta = {k: torch.tensor(self.priors[k][0], dtype=torch.float64) for k in IDM_PARAMS}
            kp = None if kp is None else {k: torch.tensor(self.priors[k][0], dtype=torch.float64) for k in kp}
            nugget = torch.tensor(fixed if fixed is not None else self.priors["sigma_0"][0], dtype=torch.float64)
        d = self.model.distribution(batch, mean_kwargs={"params": theta}, kernel_params=kp, sigma_0=nugget)
        if obs is True:
            obs = self.model.observations(batch, self.model.spec.likelihood)
        with pyro.plate("segments", batch.n_segments):
            return pyro.sample("obs", d, obs=obs)

    def constrain(self, z: dict) -> dict:
        """The named parameters (``v0`` ... ``sigma_0``) from samples of the ``z_`` sites (numpy)."""
        out = {}
        for k, (median, log_sd) in self.priors.items():
            if f"z_{k}" in z:
                out[k] = median * np.exp(log_sd * np.asarray(z[f"z_{k}"]))
        if self.hierarchical and "z_pop" in z:
            for i, k in enumerate(IDM_PARAMS):
                out[f"{k}_pop"] = self.priors[k][0] * np.exp(self.priors[k][1] * np.asarray(z["z_pop"])[..., i])
        fixed = white_nugget(self.model.spec)
        if fixed is not None:
            out["sigma_0"] = np.full(np.shape(next(iter(z.values())))[:2] if z else (), fixed)
        return out


class BayesResult:
    """What :func:`fit_bayes` returns: the ArviZ data, the diagnostics and a model at the posterior mean."""

    def __init__(self, idata, diagnostics: dict, model: CarFollowingModel, chain_errors: list, out_dir=None):
        self.idata, self.diagnostics, self.model = idata, diagnostics, model
        self.chain_errors, self.out_dir = chain_errors, out_dir

    def draws(self, n: int, seed: int = 0) -> dict:
        """``n`` posterior draws (pooled over chains) of the named parameters, for simulation."""
        return posterior_draws(self.idata, n, seed)


def posterior_draws(idata, n: int, seed: int = 0) -> dict:
    """``n`` draws (pooled over chains, seeded) of the pooled IDM, kernel and nugget parameters."""
    post = idata.posterior
    names = [k for k in (*IDM_PARAMS, "lengthscale", "sigma", "sigma_0") if k in post]
    flat = {k: post[k].values.reshape(-1) for k in names}
    total = len(next(iter(flat.values())))
    idx = np.random.default_rng(seed).choice(total, size=n, replace=total < n)
    return {k: v[idx] for k, v in flat.items()}


def _lean(bm: BayesianIDM, ns) -> bool:
    from bayes_cf.fitting.potentials import supports

    return ns.sampler == "lean" and supports(bm)


def _run_lean_nuts(bm: BayesianIDM, batch, ns, seed: int, quiet: bool):
    """The lean path: Pyro's NUTS on the closed-form potential (:mod:`bayes_cf.fitting.potentials`,
    :mod:`bayes_cf.fitting.nuts`): chains one after another, each seeded, with BLAS on
    one thread (its matrices are one segment long, T x T: a second thread only adds synchronisation, and on a
    busy machine several times the work)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return _lean_chains(bm, batch, ns, seed, quiet)


def _lean_chains(bm: BayesianIDM, batch, ns, seed: int, quiet: bool):
    from bayes_cf.fitting.nuts import nuts_chain
    from bayes_cf.fitting.potentials import potential_for

    pot = potential_for(bm, batch)
    chains, stats, errors = [], [], []
    for c in range(ns.chains):
        rng = np.random.default_rng(seed * 1009 + c)
        q0 = rng.uniform(-2.0, 2.0, pot.dim)  # Pyro's init_to_uniform radius, in the standardised space
        for _ in range(100):
            if math.isfinite(pot(q0)[0]):
                break
            q0 = rng.uniform(-2.0, 2.0, pot.dim)
        try:
            draws, st, _ = nuts_chain(pot, q0, ns.warmup, ns.draws, seed=seed * 1009 + c,
                                      target_accept=ns.target_accept, max_tree_depth=ns.max_tree_depth,
                                      dense_mass=ns.dense_mass, progress=not quiet and _tty())
        except Exception as exc:  # one failing chain does not lose the others' draws
            errors.append({"chain": c, "error": f"{type(exc).__name__}: {exc}"})
            continue
        chains.append(pot.draws_to_sites(draws))
        stats.append(st)
    if not chains:
        raise RuntimeError(f"every NUTS chain failed: {errors}")
    post = {k: np.stack([ch[k] for ch in chains]) for k in chains[0]}
    sstats = {k: np.stack([st[k] for st in stats]) for k in stats[0]}
    return post, sstats, errors


def _run_nuts(bm: BayesianIDM, batch, ns, seed: int, quiet: bool):
    if _lean(bm, ns):
        return _run_lean_nuts(bm, batch, ns, seed, quiet)
    chains, stats, errors = [], [], []
    for c in range(ns.chains):
        pyro.set_rng_seed(seed * 1009 + c)
        kernel = RecordingNUTS(bm, target_accept_prob=ns.target_accept, max_tree_depth=ns.max_tree_depth,
                               jit_compile=ns.jit, ignore_jit_warnings=True)
        mcmc = MCMC(kernel, num_samples=ns.draws, warmup_steps=ns.warmup, num_chains=1,
                    disable_progbar=quiet or not _tty())
        try:
            with warnings.catch_warnings():  # jitter on extreme warm-up proposals is expected
                warnings.simplefilter("ignore", JitterWarning)
                mcmc.run(batch)
        except Exception as exc:  # one failing chain does not lose the others' draws
            errors.append({"chain": c, "error": f"{type(exc).__name__}: {exc}"})
            continue
        chains.append({k: v.detach().numpy() for k, v in mcmc.get_samples().items()})
        stats.append(kernel.stats[-ns.draws:])
    if not chains:
        raise RuntimeError(f"every NUTS chain failed: {errors}")
    post = {k: np.stack([ch[k] for ch in chains]) for k in chains[0]}
    sstats = {k: np.array([[s[k] for s in st] for st in stats]) for k in stats[0][0]}
    return post, sstats, errors


def _run_svi(bm: BayesianIDM, batch, ss, seed: int, quiet: bool):
    from pyro.infer import SVI, Trace_ELBO
    from pyro.infer.autoguide import AutoDelta, AutoLowRankMultivariateNormal, AutoMultivariateNormal, AutoNormal

    pyro.clear_param_store()
    pyro.set_rng_seed(seed)
    guide = {"normal": AutoNormal, "lowrank": AutoLowRankMultivariateNormal, "multivariate_normal": AutoMultivariateNormal,
             "delta": AutoDelta}[ss.guide](pyro.poutine.block(bm, hide=["obs"]))
    svi = SVI(bm, guide, pyro.optim.ClippedAdam({"lr": ss.lr}), Trace_ELBO())
    losses = []
    bar = None
    if not quiet and _tty():
        from tqdm import tqdm
        bar = tqdm(total=ss.steps, desc=f"svi ({ss.guide})", unit="step", leave=False)
    for i in range(ss.steps):
        losses.append(float(svi.step(batch)))
        if bar is not None:
            bar.update(1)
            if i % 50 == 0:
                bar.set_postfix(elbo=f"{-losses[-1]:.1f}")
    if bar is not None:
        bar.close()
    n = 1 if ss.guide == "delta" else ss.draws
    with torch.no_grad():
        samples = pyro.infer.Predictive(bm, guide=guide, num_samples=n, return_sites=None)(batch, obs=None)
    latent = [k for k in samples if k.startswith("z_") or k in ("tau", "L_corr")]
    post = {k: samples[k].detach().numpy()[None] for k in latent}
    return post, {"elbo": np.array(losses)}, []


def _tty() -> bool:
    import sys

    return sys.stderr.isatty()


def _pointwise(bm: BayesianIDM, batch, post: dict, n_pred: int, seed: int):
    """Per-draw, per-segment log-likelihood, and posterior-predictive draws of the observations."""
    chains, draws = next(iter(post.values())).shape[:2]
    ll = np.empty((chains, draws, batch.n_segments))
    obs = bm.model.observations(batch, bm.model.spec.likelihood)
    pred_idx = np.linspace(0, draws - 1, min(n_pred, draws)).astype(int)
    pred = np.empty((chains, len(pred_idx)) + tuple(obs.shape))
    torch.manual_seed(seed)
    closed = _closed_form_ll(bm, batch, post)   # the pooled acceleration-only models: no trace per draw
    with torch.no_grad():
        for c in range(chains):
            for d in range(draws):
                j = np.searchsorted(pred_idx, d)
                wanted = j < len(pred_idx) and pred_idx[j] == d
                if closed is not None:
                    ll[c, d] = closed(c, d)
                    if not wanted:
                        continue
                cond = {k: torch.as_tensor(v[c, d]) for k, v in post.items()}
                tr = pyro.poutine.trace(pyro.poutine.condition(bm, data=cond)).get_trace(batch, obs=True)
                node = tr.nodes["obs"]
                if closed is None:
                    ll[c, d] = node["fn"].log_prob(obs).numpy()
                if wanted:
                    pred[c, j] = node["fn"].sample().numpy()
    return ll, pred, obs.numpy()


def _closed_form_ll(bm: BayesianIDM, batch, post: dict):
    """``(chain, draw) -> (n,)`` per-segment log-likelihoods from the closed-form potential (the same
    density as the Pyro model's, tested equal), or ``None`` where it does not apply (multi-state,
    hierarchical)."""
    from bayes_cf.fitting.potentials import PooledIDMPotential, supports

    if bm.hierarchical or not supports(bm):
        return None
    pot = PooledIDMPotential(bm, batch)
    if not all(name in post for name in pot.names):
        return None
    return lambda c, d: pot.segment_ll(np.array([post[name][c, d] for name in pot.names], dtype=float))


def _prior_draws(bm: BayesianIDM, batch, n: int, seed: int):
    pyro.set_rng_seed(seed)
    with torch.no_grad():
        s = pyro.infer.Predictive(bm, num_samples=n)(batch, obs=None)
    z = {k: v.numpy()[None] for k, v in s.items() if k.startswith("z_") or k in ("tau", "L_corr")}
    return z, s["obs"].numpy()[None]


def _site_shapes(bm: BayesianIDM, batch) -> dict:
    """The shape of one draw of each latent site (from one trace of the model)."""
    tr = pyro.poutine.trace(bm).get_trace(batch, obs=True)
    return {k: tuple(n["value"].shape) for k, n in tr.nodes.items() if n["type"] == "sample" and not n["is_observed"]}


def _match_shapes(draws: dict, shapes: dict) -> dict:
    """Predictive adds singleton plate dimensions to global sites: give each draw its site's own shape."""
    return {k: v.reshape(v.shape[:2] + shapes[k]) if k in shapes else v for k, v in draws.items()}


def _to_idata(bm, post, sstats, ll, pred, obs, prior, method, batch):
    import arviz as az

    named = bm.constrain(post)
    posterior = {**post, **named}
    dims = {"obs": ["segment", "step"] if obs.ndim == 2 else ["segment", "state", "step"],
            "log_likelihood_obs": ["segment"], "z_driver": ["driver", "idm_param"], "z_pop": ["idm_param"],
            "tau": ["idm_param"], "L_corr": ["idm_param", "idm_param_bis"]}
    coords = {"segment": np.arange(batch.n_segments), "step": np.arange(obs.shape[-1]),
              "idm_param": list(IDM_PARAMS), "idm_param_bis": list(IDM_PARAMS)}
    if obs.ndim == 3:
        coords["state"] = ["a", "v", "p"]
    kw = dict(posterior=posterior, log_likelihood={"obs": ll}, posterior_predictive={"obs": pred},
              observed_data={"obs": obs}, coords=coords,
              dims={k: v for k, v in dims.items() if k != "log_likelihood_obs"})
    if method == "nuts":
        kw["sample_stats"] = sstats
    if prior is not None:
        z, pp = prior
        kw["prior"] = {**z, **bm.constrain(z)}
        kw["prior_predictive"] = {"obs": pp}
    idata = az.from_dict(**kw)
    pairs = getattr(batch, "pairs", None)
    if pairs is not None:  # each segment's pair: PSIS-LOO by pair sums a pair's segments
        idata.log_likelihood = idata.log_likelihood.assign_coords(pair=("segment", [str(p) for p in pairs]))
    if method != "nuts":
        elbo = -sstats["elbo"]
        idata.add_groups({"sample_stats": {"elbo": elbo[None, None]}},
                         coords={"chain": [0], "draw": [0], "svi_step": np.arange(len(elbo))},
                         dims={"elbo": ["svi_step"]})
    return idata


def diagnostics(idata, method: str) -> dict:
    """R-hat, bulk and tail ESS, MCSE per parameter; divergences and BFMI per chain (NUTS). SVI's draws are
    independent draws of the fitted guide (one "chain"): mean, sd and HDI only, as R-hat and ESS say nothing
    about them."""
    import arviz as az

    names = [k for k in (*IDM_PARAMS, "lengthscale", "sigma", "sigma_0") if k in idata.posterior]
    out = {"method": method, "parameters": names}
    # a statistic that a short or one-draw posterior cannot give is NaN in the table, not a warning
    with np.errstate(divide="ignore", invalid="ignore"), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Degrees of freedom <= 0", category=RuntimeWarning)
        summ = az.summary(idata, var_names=names, kind="all" if method == "nuts" else "stats", round_to="none")
    out["summary"] = summ.reset_index().rename(columns={"index": "parameter"}).to_dict(orient="records")
    if method == "nuts":
        ss = idata.sample_stats
        out["divergences"] = int(ss["diverging"].values.sum())
        out["divergences_per_chain"] = ss["diverging"].values.sum(1).astype(int).tolist()
        with np.errstate(divide="ignore", invalid="ignore"):
            out["bfmi"] = [float(x) for x in az.bfmi(idata)]
        out["max_r_hat"] = float(summ["r_hat"].max())
        out["min_ess_bulk"] = float(summ["ess_bulk"].min())
        out["mean_tree_depth"] = float(ss["tree_depth"].values.mean())
    return out


def compare_fits(fits: dict, ic: str = "loo"):
    """Rank Bayesian fits (``name -> InferenceData`` or :class:`BayesResult`) by LOO (``az.compare``).

    All fits must score the same segments (same data, seed and ``bayes`` settings), so that their
    pointwise log-likelihoods line up: across residual kernels, or pooled against hierarchical.
    """
    import arviz as az

    data = {k: getattr(v, "idata", v) for k, v in fits.items()}
    sizes = {k: int(d.log_likelihood.sizes["segment"]) for k, d in data.items()}
    if len(set(sizes.values())) > 1:
        raise SpecError("compare", f"the fits score different numbers of segments: {sizes}", key="bayes.n_segments")
    with warnings.catch_warnings():  # a large Pareto k is in the table's "warning" column, not a warning
        warnings.filterwarnings("ignore", message="Estimated shape parameter of Pareto", category=UserWarning)
        return az.compare(data, ic=ic)


def svi_against_nuts(svi: dict, nuts, names=None):
    """Each SVI posterior (``label -> InferenceData``) against the NUTS one, per parameter: NUTS mean and sd,
    the SVI mean's distance from the NUTS mean in NUTS standard deviations, and the ratio of the sds."""
    import pandas as pd

    ref = nuts.posterior
    names = names or [n for n in ("v0", "T", "s0", "a", "b", "lengthscale", "sigma", "sigma_0")
                      if n in ref and ref[n].ndim == 2]
    rows = []
    for label, idata in svi.items():
        post = idata.posterior
        for n in names:
            if n not in post:
                continue
            a, b = np.asarray(ref[n]).reshape(-1), np.asarray(post[n]).reshape(-1)
            sd = float(a.std())
            rows.append({"guide": label, "parameter": n, "NUTS mean": float(a.mean()), "NUTS sd": sd,
                         "SVI mean": float(b.mean()), "SVI sd": float(b.std()),
                         "mean shift (NUTS sd)": (float(b.mean()) - float(a.mean())) / sd if sd > 0 else float("nan"),
                         "sd ratio": float(b.std()) / sd if sd > 0 else float("nan")})
    return pd.DataFrame(rows)


def loo_by_group(idata, by: str = "segment"):
    """PSIS-LOO leaving out one segment (``by="segment"``) or one pair (``by="pair"``: a pair's segments summed,
    since segments of one pair are not independent); returns ``(az.ELPDData, Pareto k per left-out unit)``."""
    import arviz as az

    ll = idata.log_likelihood["obs"]
    if by == "pair":
        if "pair" not in ll.coords:
            raise DataError("posterior", "this posterior does not record each segment's pair (refit to get LOO by pair)")
        ll = ll.groupby("pair").sum("segment")
    elif by != "segment":
        raise ValueError(f"by must be segment or pair, got {by!r}")
    with warnings.catch_warnings():  # a large Pareto k is reported with the values returned, not as a warning
        warnings.filterwarnings("ignore", message="Estimated shape parameter of Pareto", category=UserWarning)
        loo = az.loo(az.InferenceData(posterior=idata.posterior, log_likelihood=ll.to_dataset(name="obs")),
                     pointwise=True)
    return loo, loo.pareto_k.to_series()


def _atomic_netcdf(idata, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".nc", dir=path.parent)
    os.close(fd)
    try:
        idata.to_netcdf(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def fit_bayes(model_spec: ModelSpec, inference_spec: InferenceSpec, data: PairTable, out_dir=None, seed: int = 0,
              quiet: bool = False, overwrite: bool = False, lock: bool = True, prior_check=None) -> BayesResult:
    """Fit the Bayesian IDM by NUTS or SVI; write ``posterior.nc``, ``diagnostics.json``, ``model.pt``.

    For the Gibbs residual the context network is first fitted by MAP (``inference_spec.map``) and, under
    NUTS, held fixed. ``out_dir`` is locked while written (``lock=False`` when the caller holds a lock above
    it); a folder holding another fit's finished result is refused unless ``overwrite``.

    ``prior_check(model, train_table, priors, seed=)`` runs the prior predictive check when the spec asks for
    one (``[bayes] prior_predictive``); it simulates, so it lives with the simulator
    (:func:`bayes_cf.simulate.prior_predictive_check`, what ``bayes-cf fit`` and the grid pass). Without it the
    diagnostics say the check was not run.
    """
    if out_dir is None:
        return _fit_bayes(model_spec, inference_spec, data, None, seed, quiet, prior_check)
    from bayes_cf.fitting.map import guard_run_folder
    from bayes_cf.runfolder import ensure_folder, locked

    if not lock:
        ensure_folder(out_dir)
        guard_run_folder(out_dir, model_spec, inference_spec, seed, data, overwrite)
        return _fit_bayes(model_spec, inference_spec, data, out_dir, seed, quiet, prior_check)
    with locked(out_dir, "run folder"):
        guard_run_folder(out_dir, model_spec, inference_spec, seed, data, overwrite)
        return _fit_bayes(model_spec, inference_spec, data, out_dir, seed, quiet, prior_check)


def _fit_bayes(model_spec, inference_spec, data, out_dir, seed, quiet, prior_check=None) -> BayesResult:
    from bayes_cf.fitting.map import fit_map, fitted_parameters, split_for

    method = inference_spec.method
    if method not in ("nuts", "svi"):
        raise SpecError("inference spec", f"fit_bayes needs method nuts or svi, got {method!r}", key="method")
    if model_spec.mean != "idm":
        raise SpecError(model_spec.name, "the Bayesian methods take the IDM mean (models/idm-*.toml)", key="mean")
    t0 = time.perf_counter()
    bs = inference_spec.bayes
    split = split_for(inference_spec, data, seed)
    if residual_class(model_spec.residual).context_scales:  # the context network by MAP first
        pre = fit_map(model_spec, replace(inference_spec, method="map"), data, seed=seed, quiet=quiet)
        model = pre.model
    else:
        torch.manual_seed(seed)
        model = CarFollowingModel(model_spec, data.dt)
        train_rows = split.train.frame[["s", "dv", "v"]].to_numpy()
        model.mean.scaler.fit(torch.tensor(train_rows))  # the training range, for the simulations' checks
    model.eval()
    batch, driver = select_segments(split.train, bs.n_segments, bs.segment_length, seed)
    bm = BayesianIDM(model, inference_spec.priors, hierarchical=bs.hierarchical,
                     driver=driver if bs.hierarchical else None, learn_network=method == "svi")
    if method == "nuts":
        post, sstats, errors = _run_nuts(bm, batch, inference_spec.nuts, seed, quiet)
    else:
        post, sstats, errors = _run_svi(bm, batch, inference_spec.svi, seed, quiet)
    shapes = _site_shapes(bm, batch)
    post = _match_shapes(post, shapes)
    ll, pred, obs = _pointwise(bm, batch, post, bs.posterior_predictive_draws, seed)
    prior = None
    if bs.prior_predictive:
        z, pp = _prior_draws(bm, batch, 200, seed)
        prior = (_match_shapes(z, shapes), pp)
    idata = _to_idata(bm, post, sstats, ll, pred, obs, prior, method, batch)
    diag = diagnostics(idata, method)
    diag["chain_errors"] = errors
    if method == "nuts":
        diag["sampler"] = "lean" if _lean(bm, inference_spec.nuts) else "pyro"
    if bs.prior_predictive:
        diag["prior_predictive_check"] = (prior_check(model, split.train, inference_spec.priors, seed=seed)
                                          if prior_check is not None else
                                          {"note": "not run: fit_bayes was given no prior_check (pass "
                                                   "bayes_cf.simulate.prior_predictive_check)"})
    diag["seconds"] = time.perf_counter() - t0
    # a model at the posterior mean (for single-model uses); simulation takes the draws
    named = bm.constrain(post)
    with torch.no_grad():
        for k in IDM_PARAMS:
            if k in named:
                model.mean.set_param(k, float(np.mean(named[k])))
        if "lengthscale" in named:
            model.residual.lengthscale = float(np.mean(named["lengthscale"]))
        if "sigma" in named:
            model.residual.sigma = float(np.mean(named["sigma"]))
        if "sigma_0" in named and white_nugget(model_spec) is None:
            model.raw_sigma_0.copy_(model.positive.inverse_transform(
                torch.tensor(float(np.mean(named["sigma_0"])), dtype=settings.gp_dtype.value())))
    result = BayesResult(idata, diag, model, errors, out_dir)
    if out_dir is not None:
        out_dir = Path(out_dir)
        run = RunFolder(out_dir)
        _atomic_netcdf(idata, run.posterior)
        atomic_write_json(run.diagnostics, diag)
        atomic_torch_save(run.model, {
            "format": 1, "model_spec": model_spec.to_dict(), "dt": model.dt, "state": model.state_dict(),
            "data_hash": data.content_hash(), "seed": seed, "best_epoch": 0})
        atomic_write_json(run.fit, {
            "model_spec": model_spec.to_dict(), "inference_spec": inference_spec.to_dict(), "seed": seed,
            "data": {"name": data.name, "hash": data.content_hash(), "dt": data.dt, "pairs": len(data)},
            "split": split.ids(), "segments": {"n_segments": batch.n_segments, "segment_length": batch.length,
                                               "steps": batch.n_segments * batch.length,
                                               "available": available_segments(split.train, batch.length),
                                               "selection": "all" if bs.n_segments <= 0 else "subsample"},
            "parameters": fitted_parameters(model), "nugget": nugget_treatment(model_spec),
            "mean_diagnostics": {"train": mean_diagnostics(model, split.train),
                                 **({"validation": mean_diagnostics(model, split.val)} if len(split.val) else {})},
            "diagnostics": {k: v for k, v in diag.items() if k != "summary"},
            "provenance": provenance()})
    return result
