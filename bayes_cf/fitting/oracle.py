"""The oracle: the true process of a synthetic source, written into a run folder like a fit.

A table from :func:`bayes_cf.dynamics.simulate_truth` or a named synthetic source carries its truth in
``info["truth"]``. :func:`oracle_spec` writes that truth as a model spec (the IDM mean at the true
parameters; the true residual: a stationary kernel at its true lengthscale and scale, or a Gibbs residual
whose lengthscale and scale are the named truth's functions of the context; the nugget as ``sigma_0``), so
the oracle is an ordinary :class:`~bayes_cf.model.CarFollowingModel` that nothing learned.
:func:`fit_oracle` splits the data exactly as a fit with the same inference spec and seed does and saves
the model, so that ``evaluate_run``, the grid and the report roll it out from the same starts by the same
protocol as every fitted model: the row every other model is measured against.
"""

from __future__ import annotations

from pathlib import Path

from bayes_cf.data.table import PairTable
from bayes_cf.errors import DataError
from bayes_cf.model import CarFollowingModel
from bayes_cf.model.diagnostics import mean_diagnostics
from bayes_cf.specs import InferenceSpec, ModelSpec

__all__ = ["fit_oracle", "oracle_spec"]


def oracle_spec(truth: dict, origin: str = "synthetic truth") -> ModelSpec:
    """The model spec of a truth record (``table.info["truth"]``)."""
    res = truth.get("residual") or {}
    kind = res.get("kind")
    opts = {k: float(v) for k, v in (truth.get("idm") or {}).items()}
    init = {}
    if kind == "gibbs":
        source = truth.get("source")
        from bayes_cf.dynamics.sources import GIBBS_FUNCTIONS

        if source not in GIBBS_FUNCTIONS:
            raise DataError(origin, "this Gibbs truth has no named lengthscale and scale functions, so it has no "
                                    "oracle; use a named synthetic source (synthetic:idm-gibbs)")
        opts["scales"] = source
    elif kind in ("se", "matern52", "white"):
        init = {"lengthscale": float(res.get("lengthscale", 1.0)), "sigma": float(res["sigma"])}
    else:
        raise DataError(origin, f"no oracle for a truth with residual {kind!r}")
    name = f"oracle-{truth.get('source') or 'idm-' + kind}"
    return ModelSpec.from_dict({"name": name, "mean": "idm", "residual": kind, "likelihood": "accel",
                                "mean_options": opts, "residual_init": init,
                                "noise": {"sigma_0": float(truth["nugget"])}}, origin)


def fit_oracle(inference_spec: InferenceSpec, data: PairTable, out_dir=None, seed: int = 0, quiet: bool = True,
               overwrite: bool = False, lock: bool = True):
    """Write the oracle of ``data`` into ``out_dir`` as a fit (``model.pt``, ``fit.json``); returns a
    :class:`~bayes_cf.fitting.FitResult` with ``stopped = "oracle"`` and no history.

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
