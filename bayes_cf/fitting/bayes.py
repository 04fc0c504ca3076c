"""Bayesian fits of the IDM (pooled or hierarchical) on any GP residual, by NUTS or SVI: ``fit_bayes``.

The model is the one Pyro model, :meth:`bayes_cf.model.CarFollowingModel.model`, with the priors of the
model spec (:class:`bayes_cf.model.priors.Priors`: log-normal, non-centred; a parameter can be fixed by
name). With the Gibbs residual the context network that predicts ``l(t)``, ``sigma(t)`` is a point
estimate: fitted by MAP first and held fixed under NUTS, or learned jointly under SVI (a point-mass guide)
while the IDM and the nugget stay Bayesian.

The likelihood is the model spec's (acceleration-only or multi-state) over every segment of
``bayes.segment_length`` consecutive steps of the training pairs (``bayes.n_segments = 0``, the default),
or over a seeded subsample of ``bayes.n_segments`` of them, an explicit option that ``fit.json``
(``segments.selection``) and the report state.

The pieces: :mod:`bayes_cf.fitting.samplers` (the chains and the guide), :mod:`bayes_cf.fitting.potentials`
(the closed-form potential NUTS runs on with ``sampler = "lean"``), :mod:`bayes_cf.fitting.inference_data`
(the ArviZ data and what is read from it).
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from bayes_cf import settings
from bayes_cf.data.segments import segment
from bayes_cf.data.table import PairTable
from bayes_cf.errors import DataError, SpecError
from bayes_cf.fitting.data_checks import require_noisy_records
from bayes_cf.fitting.inference_data import (NAMED, compare_fits, diagnostics, inference_data, loo_by_group,
                                             match_shapes, pointwise, posterior_draws, prior_draws, site_shapes,
                                             svi_against_nuts, write_netcdf)
from bayes_cf.fitting.samplers import lean, run_nuts, run_svi
from bayes_cf.kernels import residual_class
from bayes_cf.linalg import quiet_jitter
from bayes_cf.means import IDM_PARAMS
from bayes_cf.model import CarFollowingModel, ModelBatch, to_batch
from bayes_cf.model.car_following import nugget_treatment
from bayes_cf.model.diagnostics import mean_diagnostics
from bayes_cf.model.priors import Priors
from bayes_cf.provenance import atomic_torch_save, atomic_write_json, provenance
from bayes_cf.runfolder import FIT_FORMAT, RunFolder
from bayes_cf.specs import InferenceSpec, ModelSpec

__all__ = ["BayesResult", "compare_fits", "diagnostics", "fit_bayes", "loo_by_group", "posterior_draws",
           "select_segments", "svi_against_nuts"]


def available_segments(table: PairTable, length: int) -> int:
    """How many non-overlapping segments of ``length`` consecutive steps ``table``'s pairs hold."""
    segs = segment(table, length=length, warmup=0, min_span=length, lengths="exact")
    return sum(len(b) for b in segs.batches if b.length == length)


def _full_segments(table: PairTable, length: int):
    segs = segment(table, length=length, warmup=0, min_span=length, lengths="exact")
    full = [b for b in segs.batches if b.length == length]
    if not full:
        raise DataError(table.name, f"no pair has {length} consecutive steps for the Bayesian fit")
    return full[0]


def _subsample(b, n_segments: int, seed: int):
    """``n_segments`` of the segments, round-robin over the pairs (seeded), so that many drivers are in it."""
    rng = np.random.default_rng(seed)
    by_pair = {}
    for i, p in enumerate(b.pair_id):
        by_pair.setdefault(p, []).append(i)
    lists = [rng.permutation(v).tolist() for _, v in sorted(by_pair.items())]
    rng.shuffle(lists)
    order = []
    while len(order) < n_segments:
        for lst in lists:
            if lst and len(order) < n_segments:
                order.append(lst.pop())
    idx = np.sort(np.array(order))
    return type(b)(pair_id=b.pair_id[idx], start=b.start[idx], warmup=0, length=b.length,
                   columns={k: v[idx] for k, v in b.columns.items()})


def select_segments(table: PairTable, n_segments: int, length: int, seed: int = 0) -> ModelBatch:
    """Segments of ``length`` consecutive steps: all of them (``n_segments = 0``, the default of the specs), or
    a subsample of ``n_segments`` spread over the pairs (seeded).

    The batch records each segment's pair id (``pairs``, for leave-one-pair-out checks) and driver index
    (``driver``: the pairs of one follower share a driver; for the hierarchical model).
    """
    b = _full_segments(table, length)
    if 0 < n_segments < len(b):
        b = _subsample(b, n_segments, seed)
    drivers = table.meta.loc[list(b.pair_id), "follower_id"].astype(str).to_numpy()
    _, driver_idx = np.unique(drivers, return_inverse=True)
    out = to_batch(b, table.dt)
    out.pairs = np.asarray(b.pair_id, dtype=str)
    out.driver = torch.as_tensor(driver_idx, dtype=torch.long)
    return out


class BayesResult:
    """What :func:`fit_bayes` returns: the ArviZ data, the diagnostics and a model at the posterior mean."""

    def __init__(self, idata, diagnostics: dict, model: CarFollowingModel, chain_errors: list, out_dir=None):
        self.idata, self.diagnostics, self.model = idata, diagnostics, model
        self.chain_errors, self.out_dir = chain_errors, out_dir

    def draws(self, n: int, seed: int = 0) -> dict:
        """``n`` posterior draws (pooled over chains) of the named parameters, for simulation."""
        return posterior_draws(self.idata, n, seed)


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
    _check_bayes(model_spec, inference_spec)
    t0 = time.perf_counter()
    bs = inference_spec.bayes
    split = _split(inference_spec, data, seed)
    kinematics = require_noisy_records(model_spec, split.train)   # before any work: a singular posterior
    model = _starting_model(model_spec, inference_spec, data, split, seed, quiet)
    batch = select_segments(split.train, bs.n_segments, bs.segment_length, seed)
    priors = Priors(model_spec, hierarchical=bs.hierarchical)
    idata, errors = _sample(model, priors, batch, inference_spec, seed, quiet)
    diag = diagnostics(idata, inference_spec.method, fixed=tuple(priors.held()))
    diag["chain_errors"] = errors
    if inference_spec.method == "nuts":
        diag["sampler"] = "lean" if lean(model, inference_spec.nuts) else "pyro"
        if model_spec.noise_family == "student_t":
            from bayes_cf.fitting.student_t_gibbs import MARGINAL_SAMPLES

            diag["noise_weights"] = "gibbs"
            diag["pointwise_log_likelihood"] = (
                "the variational bound of the marginal over the noise weights (hierarchical)" if priors.hierarchical
                else "the marginal over the noise weights and the residual, by importance sampling "
                     f"({MARGINAL_SAMPLES} draws per segment and posterior draw)")
    if bs.prior_predictive:
        diag["prior_predictive_check"] = (prior_check(model, split.train, priors, seed=seed)
                                          if prior_check is not None else
                                          {"note": "not run: fit_bayes was given no prior_check (pass "
                                                   "bayes_cf.simulate.prior_predictive_check)"})
    diag["fixed"] = priors.held()
    diag["kinematics_check"] = kinematics
    diag["seconds"] = time.perf_counter() - t0
    _at_posterior_mean(model, idata)
    if out_dir is not None:
        _write(Path(out_dir), model, idata, diag, model_spec, inference_spec, data, seed, split, batch)
    return BayesResult(idata, diag, model, errors, out_dir)


#: Why NUTS takes ``noise_family = "student_t"`` only on the lean sampler.
STUDENT_T_NUTS = ("NUTS under Student-t noise samples the noise weights by Gibbs steps on the closed-form potential: "
                  "it needs sampler = \"lean\" (the traced Pyro model scores the weights' variational bound, not the "
                  "exact likelihood)")


def _check_bayes(model_spec: ModelSpec, inference_spec: InferenceSpec) -> None:
    if inference_spec.method not in ("nuts", "svi"):
        raise SpecError("inference spec", f"fit_bayes needs method nuts or svi, got {inference_spec.method!r}",
                        key="method")
    if model_spec.mean != "idm":
        raise SpecError(model_spec.name, "the Bayesian methods take the IDM mean (models/idm-*.toml)", key="mean")
    if (inference_spec.method == "nuts" and model_spec.noise_family == "student_t"
            and inference_spec.nuts.sampler != "lean"):
        raise SpecError("inference spec", STUDENT_T_NUTS, key="nuts.sampler")


def _split(inference_spec, data, seed):
    from bayes_cf.fitting.map import split_for

    return split_for(inference_spec, data, seed)


def _starting_model(model_spec, inference_spec, data, split, seed, quiet) -> CarFollowingModel:
    """The model the priors are put on: with the Gibbs residual its context network fitted by MAP first."""
    from bayes_cf.fitting.map import fit_map

    if residual_class(model_spec.residual).context_scales:
        model = fit_map(model_spec, replace(inference_spec, method="map"), data, seed=seed, quiet=quiet).model
    else:
        torch.manual_seed(seed)
        model = CarFollowingModel(model_spec, data.dt)
        train_rows = split.train.frame[["s", "dv", "v"]].to_numpy()
        model.mean.scaler.fit(torch.tensor(train_rows))  # the training range, for the simulations' checks
    return model.eval()


def _sample(model, priors: Priors, batch, inference_spec, seed: int, quiet: bool):
    """Run the method, then score every draw: the ArviZ data and the chains that failed."""
    method, bs = inference_spec.method, inference_spec.bayes
    if method == "nuts":
        post, sstats, errors = run_nuts(model, priors, batch, inference_spec.nuts, seed, quiet)
    else:
        post, sstats, errors = run_svi(model, priors, batch, inference_spec.svi, seed, quiet)
    with quiet_jitter():  # a jitter of 1e-10 on a smooth kernel at a prior's or a chain's draw is expected
        shapes = site_shapes(model, priors, batch)
        post = match_shapes(post, shapes)
        ll, pred, obs = pointwise(model, priors, batch, post, bs.posterior_predictive_draws, seed)
        prior = None
        if bs.prior_predictive:
            z, pp = prior_draws(model, priors, batch, 200, seed)
            prior = (match_shapes(z, shapes), pp)
    return inference_data(model, priors, post, sstats, ll, pred, obs, prior, method, batch), errors


def _at_posterior_mean(model: CarFollowingModel, idata) -> None:
    """Set the model's parameters to their posterior means (for single-model uses; simulation takes draws)."""
    post = idata.posterior
    set_parameters(model, {k: float(post[k].values.mean()) for k in NAMED if k in post})


def set_parameters(model: CarFollowingModel, values: dict) -> None:
    """Set the model's IDM, kernel and noise parameters to ``values`` (names of
    :data:`~bayes_cf.fitting.inference_data.NAMED`; the others are left as they are, and so is a nugget the spec
    holds)."""
    mean = values
    gp = settings.gp_dtype.value()
    with torch.no_grad():
        for k in IDM_PARAMS:
            if k in mean:
                model.mean.set_param(k, mean[k])
        for k in ("lengthscale", "sigma"):
            if k in mean and k in model.residual.sampled_scales:
                setattr(model.residual, k, mean[k])
        if "sigma_0" in mean and model.raw_sigma_0.requires_grad:  # a held nugget stays where it is
            model.raw_sigma_0.copy_(model.positive.inverse_transform(torch.tensor(mean["sigma_0"], dtype=gp)))
        if "sigma_v" in mean and model.spec.likelihood == "multistate":
            model.raw_sigma_vp.copy_(model.positive.inverse_transform(
                torch.tensor([mean["sigma_v"], mean["sigma_p"]], dtype=gp)))


def _write(out_dir: Path, model, idata, diag, model_spec, inference_spec, data, seed, split, batch) -> None:
    from bayes_cf.fitting.map import FORMAT as MODEL_FORMAT, fitted_parameters

    bs = inference_spec.bayes
    run = RunFolder(out_dir)
    write_netcdf(idata, run.posterior)
    atomic_write_json(run.diagnostics, diag)
    atomic_torch_save(run.model, {
        "format": MODEL_FORMAT, "model_spec": model_spec.to_dict(), "inference_spec": inference_spec.to_dict(),
        "dt": model.dt, "state": model.state_dict(), "data_hash": data.content_hash(), "seed": seed, "best_epoch": 0})
    atomic_write_json(run.fit, {
        "format": FIT_FORMAT, "model_spec": model_spec.to_dict(), "inference_spec": inference_spec.to_dict(),
        "seed": seed,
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
