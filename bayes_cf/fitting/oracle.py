"""The oracle: the true process of a synthetic source, written into a run folder like a fit.

A table from :func:`bayes_cf.dynamics.simulate_truth` or a named synthetic source carries its truth in
``info["truth"]``. :func:`oracle_spec` writes that truth as a model spec (the IDM mean at the true
parameters; the true residual: a stationary kernel at its true lengthscale and scale, or a Gibbs residual
whose lengthscale and scale are the truth's functions of the context, which must be a registered pair of
:data:`~bayes_cf.dynamics.sources.GIBBS_FUNCTIONS`; the nugget as ``sigma_0``; and the truth's own
likelihood: the multi-state (a, v, p) likelihood with the truth's speed and position noise as ``sigma_v``
and ``sigma_p`` when the truth adds both, else the acceleration-only likelihood, which is the truth's when
speeds and positions are the exact integrals of the accelerations), so the oracle is an ordinary
:class:`~bayes_cf.model.CarFollowingModel` that nothing learned.
:func:`fit_oracle` fits nothing: it splits the data exactly as a fit with the same inference spec and seed
does and writes that model as a run folder, so that ``evaluate_run``, the grid and the report roll it out
from the same starts by the same protocol as every fitted model: the row every other model is measured
against.
"""

from __future__ import annotations

from pathlib import Path

from bayes_cf.data.table import PairTable
from bayes_cf.errors import DataError
from bayes_cf.model import CarFollowingModel
from bayes_cf.model.diagnostics import mean_diagnostics
from bayes_cf.specs import InferenceSpec, ModelSpec

__all__ = ["fit_oracle", "oracle_likelihood_note", "oracle_spec"]


def oracle_spec(truth: dict, origin: str = "synthetic truth") -> ModelSpec:
    """The model spec of a truth record (``table.info["truth"]``)."""
    res = truth.get("residual") or {}
    kind = res.get("kind")
    opts = {k: float(v) for k, v in (truth.get("idm") or {}).items()}
    init = {}
    if kind == "gibbs":
        from bayes_cf.dynamics.sources import GIBBS_FUNCTIONS

        scales = res.get("scales") or truth.get("source")
        if scales not in GIBBS_FUNCTIONS:
            raise DataError(origin, f"this Gibbs truth has no named lengthscale and scale functions "
                                    f"({res.get('lengthscale_fn')} and {res.get('sigma_fn')} are not a registered "
                                    f"pair of bayes_cf.dynamics.sources.GIBBS_FUNCTIONS: {', '.join(GIBBS_FUNCTIONS)}), "
                                    "so no model can use them and it has no oracle")
        opts["scales"] = scales
    elif kind in ("se", "matern52", "white"):
        init = {"lengthscale": float(res.get("lengthscale", 1.0)), "sigma": float(res["sigma"])}
    else:
        raise DataError(origin, f"no oracle for a truth with residual {kind!r}")
    noise = {"sigma_0": float(truth["nugget"])}
    obs = truth.get("observation_noise") or {}
    sigma_v, sigma_p = float(obs.get("sigma_v", 0.0)), float(obs.get("sigma_p", 0.0))
    likelihood = "multistate" if sigma_v > 0 and sigma_p > 0 else "accel"
    if likelihood == "multistate":
        noise.update(sigma_v=sigma_v, sigma_p=sigma_p)
    name = f"oracle-{truth.get('source') or 'idm-' + kind}"
    return ModelSpec.from_dict({"name": name, "mean": "idm", "residual": kind, "likelihood": likelihood,
                                "mean_options": opts, "residual_init": init, "noise": noise}, origin)


def oracle_likelihood_note(truth: dict) -> str | None:
    """Why the oracle's likelihood is not quite the truth's, or ``None`` when it is: a truth that adds noise to
    only one of speed and position has no multi-state likelihood (which needs both), so its oracle scores the
    accelerations alone."""
    obs = truth.get("observation_noise") or {}
    sv, sp = float(obs.get("sigma_v", 0.0)), float(obs.get("sigma_p", 0.0))
    if (sv > 0) != (sp > 0):
        return (f"the truth adds {'speed' if sv > 0 else 'position'} noise only, which the multi-state likelihood "
                "cannot express (it needs both), so the oracle uses the acceleration-only likelihood")
    return None


def fit_oracle(inference_spec: InferenceSpec, data: PairTable, out_dir=None, seed: int = 0, quiet: bool = True,
               overwrite: bool = False, lock: bool = True):
    """Write the truth's model (:func:`oracle_spec`) into ``out_dir`` as a run folder (``model.pt``,
    ``fit.json``), so that it is evaluated like a fit. Nothing is fitted: no parameter is estimated and no
    optimiser runs. Returns a :class:`~bayes_cf.fitting.FitResult` with ``stopped = "oracle"`` and no
    history.

    The split is ``inference_spec.split`` with ``seed``, as :func:`~bayes_cf.fitting.fit_map` makes it, so
    the oracle's test pairs are the fitted models' test pairs.
    """
    from bayes_cf.fitting.map import FitResult, guard_run_folder, save_fitted, split_for

    truth = data.info.get("truth")
    if not truth:
        raise DataError(data.name, "this table has no synthetic truth (info['truth']); the oracle needs one")
    spec = oracle_spec(truth, data.name)
    data_hash = data.content_hash()
    split = split_for(inference_spec, data, seed)
    model = CarFollowingModel(spec, data.dt)
    import torch

    rows = torch.tensor(split.train.frame[["s", "dv", "v"]].to_numpy(), dtype=torch.float32)
    model.mean.scaler.fit(rows)   # the training range, for the simulations' out-of-range share
    model.eval()
    diag = {"train": mean_diagnostics(model, split.train)}
    if len(split.val):
        diag["validation"] = mean_diagnostics(model, split.val)
    result = FitResult(model=model, history=[], best_epoch=0, stopped="oracle", split=split.ids(),
                       data_hash=data_hash, seed=seed, out_dir=Path(out_dir) if out_dir else None,
                       segments={}, mean_diagnostics=diag)
    if out_dir is None:
        return result
    from bayes_cf.runfolder import ensure_folder, locked

    def write():
        guard_run_folder(out_dir, spec, inference_spec, seed, data, overwrite, data_hash)
        save_fitted(result, out_dir, inference_spec, data)

    if lock:
        with locked(out_dir, "run folder"):
            write()
    else:
        ensure_folder(out_dir)
        write()
    return result
