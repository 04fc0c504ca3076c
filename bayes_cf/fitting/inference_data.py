"""A Bayesian fit as ArviZ data: the posterior, pointwise log-likelihood, predictive draws, and what is read
from it (diagnostics, LOO, comparisons, draws for simulation).

The observed variable is named after the model's observed site (``accel``, or ``avp`` for the multi-state
likelihood: :attr:`bayes_cf.model.CarFollowingModel.site`); :func:`observed_name` finds it in a stored
posterior.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pyro
import torch

from bayes_cf.errors import DataError, SpecError
from bayes_cf.fitting.potentials import potential_for, supports
from bayes_cf.fitting.samplers import bayes_model, is_latent
from bayes_cf.means import IDM_PARAMS
from bayes_cf.model.car_following import SITE_ACCEL, SITE_STATES
from bayes_cf.model.priors import Priors

__all__ = ["compare_fits", "diagnostics", "inference_data", "loo_by_group", "observed_name", "posterior_draws",
           "svi_against_nuts", "write_netcdf"]

#: The named parameters a report and a simulation read from a posterior, in this order.
NAMED = (*IDM_PARAMS, "lengthscale", "sigma", "sigma_0", "sigma_v", "sigma_p")


def observed_name(idata) -> str:
    """The observed variable of a stored posterior: the model's site, ``accel`` or ``avp``."""
    names = list(idata.log_likelihood.data_vars)
    if len(names) != 1:
        raise DataError("posterior", f"expected one observed variable in log_likelihood, found {names}")
    if names[0] not in (SITE_ACCEL, SITE_STATES):
        raise DataError("posterior", f"its observed variable is {names[0]!r}, not {SITE_ACCEL!r} or {SITE_STATES!r}: "
                                     "written by another version of bayes_cf; refit into a new folder")
    return names[0]


def posterior_draws(idata, n: int, seed: int = 0, names=(*IDM_PARAMS, "lengthscale", "sigma", "sigma_0")) -> dict:
    """``n`` draws (pooled over chains, seeded) of the pooled parameters ``names`` the posterior has (by default
    the IDM, kernel and nugget parameters)."""
    post = idata.posterior
    names = [k for k in names if k in post]
    flat = {k: post[k].values.reshape(-1) for k in names}
    total = len(next(iter(flat.values())))
    idx = np.random.default_rng(seed).choice(total, size=n, replace=total < n)
    return {k: v[idx] for k, v in flat.items()}


def pointwise(model, priors: Priors, batch, post: dict, n_pred: int, seed: int):
    """Per-draw, per-segment log-likelihood, and posterior-predictive draws of the observations."""
    chains, draws = next(iter(post.values())).shape[:2]
    ll = np.empty((chains, draws, batch.n_segments))
    obs = model.observations(batch, model.spec.likelihood)
    fn = bayes_model(model, priors)
    pred_idx = np.linspace(0, draws - 1, min(n_pred, draws)).astype(int)
    pred = np.empty((chains, len(pred_idx)) + tuple(obs.shape))
    torch.manual_seed(seed)
    closed = _closed_form_ll(model, priors, batch, post)   # the pooled acceleration-only models: no trace per draw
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
                tr = pyro.poutine.trace(pyro.poutine.condition(fn, data=cond)).get_trace(batch, obs=True)
                node = tr.nodes[model.site]
                if closed is None:
                    ll[c, d] = node["fn"].log_prob(obs).numpy()
                if wanted:
                    pred[c, j] = node["fn"].sample().numpy()
    return ll, pred, obs.numpy()


def _closed_form_ll(model, priors: Priors, batch, post: dict):
    """``(chain, draw) -> (n,)`` per-segment log-likelihoods from the closed-form potential (the same
    density as the Pyro model's, tested equal), or ``None`` where it does not apply (hierarchical, a residual
    without a closed form)."""
    if priors.hierarchical or not supports(model):
        return None
    pot = potential_for(model, priors, batch)
    if not all(name in post for name in pot.names):
        return None
    return lambda c, d: pot.segment_ll(np.array([post[name][c, d] for name in pot.names], dtype=float))


def prior_draws(model, priors: Priors, batch, n: int, seed: int):
    """``n`` draws of the latent sites from the priors, and of the observations from the prior predictive."""
    pyro.set_rng_seed(seed)
    with torch.no_grad():
        s = pyro.infer.Predictive(bayes_model(model, priors), num_samples=n)(batch, obs=None)
    z = {k: v.numpy()[None] for k, v in s.items() if is_latent(k)}
    return z, s[model.site].numpy()[None]


def site_shapes(model, priors: Priors, batch) -> dict:
    """The shape of one draw of each latent site (from one trace of the model)."""
    tr = pyro.poutine.trace(bayes_model(model, priors)).get_trace(batch, obs=True)
    return {k: tuple(n["value"].shape) for k, n in tr.nodes.items() if n["type"] == "sample" and not n["is_observed"]}


def match_shapes(draws: dict, shapes: dict) -> dict:
    """Predictive adds singleton plate dimensions to global sites: give each draw its site's own shape."""
    return {k: v.reshape(v.shape[:2] + shapes[k]) if k in shapes else v for k, v in draws.items()}


def inference_data(model, priors: Priors, post, sstats, ll, pred, obs, prior, method, batch):
    """The ArviZ ``InferenceData`` of a fit: posterior (sites and named parameters), log-likelihood per
    segment (with each segment's pair), posterior and prior predictive, observed data, sample stats (NUTS)
    or the loss per step (SVI)."""
    import arviz as az

    site = model.site
    posterior = {**post, **priors.constrain(post)}
    dims = {site: ["segment", "step"] if obs.ndim == 2 else ["segment", "state", "step"],
            "z_driver": ["driver", "idm_param"], "z_pop": ["idm_param"],
            "tau": ["idm_param"], "L_corr": ["idm_param", "idm_param_bis"]}
    coords = {"segment": np.arange(batch.n_segments), "step": np.arange(obs.shape[-1]),
              "idm_param": list(IDM_PARAMS), "idm_param_bis": list(IDM_PARAMS)}
    if obs.ndim == 3:
        coords["state"] = ["a", "v", "p"]
    kw = dict(posterior=posterior, log_likelihood={site: ll}, posterior_predictive={site: pred},
              observed_data={site: obs}, coords=coords, dims=dims)
    if method == "nuts":
        kw["sample_stats"] = sstats
    if prior is not None:
        z, pp = prior
        kw["prior"] = {**z, **priors.constrain(z)}
        kw["prior_predictive"] = {site: pp}
    idata = az.from_dict(**kw)
    pairs = batch.pairs
    if pairs is not None:  # each segment's pair: PSIS-LOO by pair sums a pair's segments
        idata.log_likelihood = idata.log_likelihood.assign_coords(pair=("segment", [str(p) for p in pairs]))
    if method != "nuts":
        elbo = -sstats["elbo"]
        idata.add_groups({"sample_stats": {"elbo": elbo[None, None]}},
                         coords={"chain": [0], "draw": [0], "svi_step": np.arange(len(elbo))},
                         dims={"elbo": ["svi_step"]})
    return idata


def diagnostics(idata, method: str, fixed=()) -> dict:
    """R-hat, bulk and tail ESS, MCSE per parameter (the pooled ones, and a hierarchy's population parameters
    and spreads ``tau``); divergences and BFMI per chain (NUTS). SVI's draws are
    independent draws of the fitted guide (one "chain"): mean, sd and HDI only, as R-hat and ESS say nothing
    about them."""
    import arviz as az

    post = idata.posterior
    names = [k for k in NAMED if k in post and k not in fixed and post[k].ndim == 2]   # pooled parameters
    names += [k for k in (*(f"{p}_pop" for p in IDM_PARAMS), "tau") if k in post]      # a hierarchy's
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
    names = names or [n for n in NAMED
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

    name = observed_name(idata)
    ll = idata.log_likelihood[name]
    if by == "pair":
        if "pair" not in ll.coords:
            raise DataError("posterior", "this posterior does not record each segment's pair (refit to get LOO by pair)")
        ll = ll.groupby("pair").sum("segment")
    elif by != "segment":
        raise ValueError(f"by must be segment or pair, got {by!r}")
    with warnings.catch_warnings():  # a large Pareto k is reported with the values returned, not as a warning
        warnings.filterwarnings("ignore", message="Estimated shape parameter of Pareto", category=UserWarning)
        loo = az.loo(az.InferenceData(posterior=idata.posterior, log_likelihood=ll.to_dataset(name=name)),
                     pointwise=True)
    return loo, loo.pareto_k.to_series()


def write_netcdf(idata, path: Path) -> None:
    from bayes_cf.runfolder import atomic_path

    with atomic_path(path) as tmp:   # a temporary beside ``path``, renamed into place when written
        idata.to_netcdf(tmp)


