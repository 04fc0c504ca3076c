"""A finished fit read back from its run folder, once: the record, the model and the posterior."""

from __future__ import annotations

from typing import NamedTuple

from bayes_cf.errors import DataError
from bayes_cf.fitting.map import load_fitted
from bayes_cf.runfolder import RunFolder

__all__ = ["FittedRun", "load_posterior", "load_run"]


class FittedRun(NamedTuple):
    """What a run folder holds, loaded: ``record`` is ``fit.json``; ``posterior`` is ``None`` for a MAP fit."""

    folder: RunFolder
    record: dict
    model: object
    posterior: object | None

    @property
    def method(self) -> str:
        return (self.record.get("inference_spec") or {}).get("method", "map")


def load_posterior(path):
    """An ArviZ ``InferenceData`` from a run folder's ``posterior.nc``; a damaged file is bad input."""
    import arviz as az

    try:
        return az.from_netcdf(path)
    except Exception as exc:  # netCDF/HDF5 raise OSError, ValueError, KeyError ... for damaged files
        raise DataError(path, f"this posterior is damaged or not bayes_cf's ({type(exc).__name__}); refit into "
                              "a new folder") from None


def load_run(path) -> FittedRun:
    """Read a finished fit: its record (checked against :data:`~bayes_cf.runfolder.FIT_SCHEMA`), its model (which
    must be of the fit the record describes) and its posterior."""
    run = RunFolder(path)
    record = run.read_fit()
    model = load_fitted(run.path, record=record)   # a model.pt of another fit is refused
    posterior = load_posterior(run.posterior) if run.has_posterior() else None
    return FittedRun(run, record, model, posterior)
