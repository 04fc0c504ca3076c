"""The public Python interface: load data, fit, evaluate, simulate, run grids and write reports in a few calls.

Everything here is reachable as ``bayes_cf.NAME`` (``import bayes_cf as bcf``), imported on first use so that
``import bayes_cf`` stays cheap. The functions wrap the layers below them (:mod:`bayes_cf.data`,
:mod:`bayes_cf.fitting`, :mod:`bayes_cf.simulate`, :mod:`bayes_cf.evaluation`, :mod:`bayes_cf.experiment`,
:mod:`bayes_cf.reporting`) with the command line's defaults, and accept spec names, spec files or spec objects
wherever a spec is asked for.

Examples
--------
>>> import bayes_cf as bcf
>>> fit = bcf.fit("idm-se", data="fhwa-hv", inference="map", out="reports/idm-se")   # doctest: +SKIP
>>> scores = fit.evaluate(samples=50)                                               # doctest: +SKIP
>>> idata = fit.to_inference_data()                                                 # doctest: +SKIP
"""

from __future__ import annotations

from pathlib import Path

from bayes_cf.data import PairTable
from bayes_cf.data import load as _load
from bayes_cf.errors import DataError, SpecError
from bayes_cf.specs import InferenceSpec, ModelSpec, load_inference_spec, load_model_spec

__all__ = ["Fit", "ablate", "evaluate", "fit", "load", "load_run", "report", "simulate_platoon",
           "simulate_rollouts"]


def load(source, **options) -> PairTable:
    """Load car-following pairs: a bundled set (``"fhwa-hv"``, ``"fhwa-acc"``), a synthetic truth
    (``"synthetic:idm-gibbs?hours=2&seed=1"``), a HighD folder, or a CSV/parquet file.

    Parameters
    ----------
    source : str or Path
        A bundled set's name, a synthetic truth, a HighD folder or a CSV/parquet file.
    **options
        Those of :func:`bayes_cf.data.load`: ``format``, ``units`` (``"si"`` or ``"ft"``), ``columns`` (canonical
        name -> the file's column), ``dt`` (default 0.2 s; ``None`` keeps the source's step), ``resample``,
        ``min_duration``.

    Returns
    -------
    PairTable
        The pairs in SI units at one step. Bad data raises :class:`~bayes_cf.errors.DataError` naming the file,
        the column and the row.

    Examples
    --------
    >>> table = bcf.load("fhwa-hv")                 # doctest: +SKIP
    >>> table = bcf.load("my_pairs.csv", units="ft", columns={"s": "Space_Headway"})   # doctest: +SKIP
    """
    return _load(source, **options)


def _model_spec(model) -> ModelSpec:
    if isinstance(model, ModelSpec):
        return model
    if isinstance(model, (str, Path)):
        return load_model_spec(model)
    raise SpecError("model", f"expected a model spec, a spec file or a shipped spec's name, got {type(model).__name__}")


def _inference_spec(inference) -> InferenceSpec:
    if inference is None:
        return InferenceSpec()
    if isinstance(inference, InferenceSpec):
        return inference
    if isinstance(inference, (str, Path)):
        return load_inference_spec(inference)
    raise SpecError("inference", "expected an inference spec, a spec file or a shipped spec's name, got "
                                 f"{type(inference).__name__}")


def _table(data, options: dict) -> PairTable:
    if isinstance(data, PairTable):
        if options:
            raise DataError(data.name, f"loading options ({', '.join(sorted(options))}) apply to a source, not "
                                       "to a table already loaded")
        return data
    if data is None:
        raise DataError("data", "no data given: pass a source (e.g. 'fhwa-hv') or a table from bcf.load")
    return _load(data, **options)


class Fit:
    """A finished fit and its run folder.

    Made by :func:`fit` or :func:`load_run`. The record (``fit.json``), the fitted model and, for NUTS or
    SVI, the posterior are read from the folder on first use. The data the model was fitted on is kept when
    it was given as a table, and reloaded by name (a bundled or synthetic source) when it is needed again.

    Parameters
    ----------
    path : str or Path
        The run folder.
    data : PairTable, optional
        The table it was fitted on.

    Attributes
    ----------
    path : pathlib.Path
        The run folder.
    """

    def __init__(self, path, data: PairTable | None = None):
        self.path = Path(path)
        self._data = data
        self._run = None

    # -- what the folder holds ------------------------------------------------------------------------
    def _loaded(self):
        if self._run is None:
            from bayes_cf.fitting import load_run as _load_run

            self._run = _load_run(self.path)
        return self._run

    @property
    def record(self) -> dict:
        """``fit.json``: specs, seed, data hash, split, history, fitted parameters, diagnostics, provenance."""
        return self._loaded().record

    @property
    def model(self):
        """The fitted :class:`~bayes_cf.model.CarFollowingModel` (for a posterior: at its posterior mean)."""
        return self._loaded().model

    @property
    def posterior(self):
        """The ArviZ ``InferenceData`` of a NUTS or SVI fit; ``None`` for MAP and the oracle."""
        return self._loaded().posterior

    @property
    def method(self) -> str:
        """``"map"``, ``"nuts"``, ``"svi"`` or ``"oracle"``."""
        return self._loaded().method

    @property
    def model_spec(self) -> ModelSpec:
        return self.model.spec

    @property
    def inference_spec(self) -> InferenceSpec:
        return InferenceSpec.from_dict(self.record["inference_spec"], str(self.path / "fit.json"))

    @property
    def parameters(self) -> dict:
        """The interpretable fitted parameters (IDM, kernel, noise) as floats."""
        return dict(self.record.get("parameters") or {})

    def __repr__(self) -> str:
        try:
            what = f"{self.model_spec.name}, {self.method}"
        except Exception:  # a damaged folder still has a readable repr
            what = "not readable"
        return f"Fit({str(self.path)!r}: {what})"

    # -- data ------------------------------------------------------------------------------------------
    def data(self) -> PairTable:
        """The table the model was fitted on (kept, or reloaded by its name and checked against its hash)."""
        if self._data is not None:
            return self._data
        info = self.record["data"]
        name = info.get("name")
        try:
            table = _load(name, dt=info.get("dt"))
        except DataError:
            raise DataError(self.path / "fit.json", f"the data this model was fitted on ({name!r}) cannot be "
                                                    "reloaded by name: pass it as data=") from None
        if table.content_hash() != info.get("hash"):
            raise DataError(self.path / "fit.json", f"the source {name!r} no longer has the content this model was "
                                                    "fitted on (its hash differs): pass the data as data=")
        self._data = table
        return table

    def test_pairs(self, data: PairTable | None = None) -> PairTable:
        """The fit's test pairs of ``data`` (default: the data it was fitted on)."""
        table = self.data() if data is None else data
        if table.content_hash() != self.record["data"].get("hash"):
            return table
        return table.subset(self.record["split"].get("test", []), name=f"{table.name}[test]")

    # -- what a fit can do ----------------------------------------------------------------------------
    def evaluate(self, data=None, out=None, samples: int = 200, horizon: float = 10.0, seed: int = 0,
                 conditioning: str = "exact", decompose: bool = False, overwrite: bool = False,
                 observed: str = "record", **options):
        """Roll the model forward along the test pairs and score it; returns the scores (a pandas DataFrame).

        As ``bayes-cf evaluate``: the fit's own test pairs when ``data`` is the data it was fitted on (the
        default), else every pair of ``data``; the rollouts scored are draws of the record (``observed =
        "record"``: the simulated states plus the fitted observation noise) or the latent states (``"latent"``). Writes ``scores.parquet``, ``summary.json`` and the calibration
        to ``out`` (default ``<run folder>/evaluation``). See :func:`bayes_cf.evaluation.evaluate_run`.
        """
        from bayes_cf.evaluation import evaluate_run

        table = self.data() if data is None else _table(data, options)
        out = self.path / "evaluation" if out is None else Path(out)
        scores, _, _ = evaluate_run(self.path, table, out, samples=samples, horizon=horizon, seed=seed,
                                    conditioning=conditioning, decompose=decompose, overwrite=overwrite,
                                    fitted=self._loaded(), observed=observed)
        return scores

    def simulate_rollouts(self, data=None, samples: int = 200, seed: int = 0, **kwargs):
        """Rollouts of the fitted model from starts along ``data``'s pairs (default: the fit's test pairs).

        A NUTS or SVI fit gives each rollout its own posterior draw. The keywords are those of
        :func:`bayes_cf.simulate.simulate_rollouts`; returns its :class:`~bayes_cf.simulate.Rollouts`.
        """
        return simulate_rollouts(self, self.test_pairs() if data is None else _table(data, {}), samples=samples,
                                 seed=seed, **kwargs)

    def simulate_platoon(self, **kwargs):
        """A platoon of followers driven by the fitted model (:func:`bayes_cf.simulate.simulate_platoon`)."""
        return simulate_platoon(self, **kwargs)

    def to_inference_data(self, data: PairTable | None = None, like=None):
        """The fit as ArviZ ``InferenceData``.

        A NUTS or SVI fit returns its posterior (with the log-likelihood per segment of its training data).
        A MAP or oracle fit returns a point mass: one chain of one draw holding the fitted parameters, with the
        log-likelihood of the observations a Bayesian fit scores: the training pairs' segments chosen as
        :func:`bayes_cf.fitting.select_segments` chooses them under ``like``'s ``[bayes]`` settings and seed
        (``like`` is a Bayesian :class:`Fit`, its run folder, or an inference spec; default this fit's own
        inference spec and seed), each segment with its pair. So ``az.compare({...}, ic="waic")`` takes a MAP
        fit beside Bayesian fits of the same split. A point mass has no leave-one-out correction (its
        ``p_waic`` is 0 and its elpd the in-sample log density), and PSIS-LOO needs more than one draw: compare
        with ``ic="waic"``. A network mean reads ``[segments] warmup`` steps before each segment, so its
        segments start that much later than the IDM's.
        """
        if self.posterior is not None:
            return self.posterior
        spec, seed = self.inference_spec, int(self.record["seed"])
        if like is not None:
            if isinstance(like, InferenceSpec):
                spec = like
            else:
                other = _as_fit(like)
                if other.record["split"] != self.record["split"]:
                    raise DataError(other.path / "fit.json", "this fit's split is not the MAP fit's: their "
                                                             "log-likelihoods would score different pairs")
                spec, seed = other.inference_spec, int(other.record["seed"])
        return _point_mass(self, self.data() if data is None else data, spec.bayes, seed)


def _point_mass(fit: Fit, table: PairTable, bs, seed: int):
    """A MAP fit as a one-draw ``InferenceData`` with its per-segment log-likelihood."""
    import arviz as az
    import numpy as np
    import torch

    from bayes_cf.data import segment
    from bayes_cf.fitting import select_segments
    from bayes_cf.model.batch import to_batch

    model, record = fit.model, fit.record
    train = table.subset(record["split"].get("train", []), name=f"{table.name}[train]")
    if model.mean.min_warmup == 0:   # the Bayesian fits' own selection: the same segments, the same pairs
        batch = select_segments(train, bs.n_segments, bs.segment_length, seed)
        pairs = [str(p) for p in batch.pairs]
    else:
        L, warmup = bs.segment_length, model.spec.segments.warmup
        full = [b for b in segment(train, length=L, warmup=warmup, min_span=L, lengths="exact").batches
                if b.length == L]
        if not full:
            raise DataError(table.name, f"no training pair has {warmup} + {L} consecutive steps to score")
        batch, pairs = to_batch(full[0], table.dt), [str(p) for p in full[0].pair_id]
    with torch.no_grad():
        obs = model.observations(batch, model.spec.likelihood)
        ll = model.distribution(batch).log_prob(obs).double().numpy()
    site = model.site
    posterior = {k: np.array([[v]]) for k, v in fit.parameters.items()}
    coords = {"segment": np.arange(len(ll)), "step": np.arange(obs.shape[-1])}
    dims = {site: ["segment", "step"] if obs.ndim == 2 else ["segment", "state", "step"]}
    if obs.ndim == 3:
        coords["state"] = ["a", "v", "p"]
    idata = az.from_dict(posterior=posterior, log_likelihood={site: ll[None, None]},
                         observed_data={site: obs.double().numpy()}, coords=coords, dims=dims,
                         attrs={"inference": fit.method, "point_mass": 1, "model": model.spec.name})
    idata.log_likelihood = idata.log_likelihood.assign_coords(pair=("segment", pairs))
    return idata


def fit(model, data=None, inference="map", out=None, seed: int = 0, max_epochs: int | None = None,
        quiet: bool = True, overwrite: bool = False, **options) -> Fit:
    """Fit a model spec to data by the inference spec's method; returns a :class:`Fit`.

    Parameters
    ----------
    model : str, Path or ModelSpec
        A shipped spec's name (``"idm-se"``, ``"deepar-gibbs"``), a spec file, or a spec.
    data : str, Path or PairTable
        A source for :func:`load` or a table it returned.
    inference : str, Path or InferenceSpec
        ``"map"`` (default), ``"map-closed-loop"``, ``"nuts"``, ``"svi"``, ``"oracle"`` (a synthetic truth's
        own model), a spec file, or a spec.
    out : path, optional
        The run folder (default ``reports/<model>-<method>-seed<seed>`` under the working directory). A rerun
        with the same specs, seed and data resumes or returns the finished fit; a folder holding another fit is
        refused unless ``overwrite``.
    seed : int
        Seeds the split, the initial weights, the batch order and the sampler.
    max_epochs : int, optional
        Caps a MAP fit's epochs.
    quiet : bool
        No progress output (default True; the command line shows progress).
    overwrite : bool
        Replace another fit's finished result in ``out``.
    **options
        Loading options for ``data`` given as a source (``units``, ``columns``, ``dt``, ...).

    Returns
    -------
    Fit
        The finished fit, with its run folder.

    Examples
    --------
    >>> fit = bcf.fit("idm-se", data="fhwa-hv", inference="map", out="reports/idm-se")     # doctest: +SKIP
    >>> fit.parameters["T"]                                                               # doctest: +SKIP
    """
    model_spec = _model_spec(model)
    inference_spec = _inference_spec(inference)
    table = _table(data, options)
    out = (Path("reports") / f"{model_spec.name}-{inference_spec.method}-seed{seed}") if out is None else Path(out)
    from bayes_cf.fitting import fit_bayes, fit_map, fit_oracle

    method = inference_spec.method
    if method == "oracle":
        fit_oracle(inference_spec, table, out_dir=out, seed=seed, quiet=quiet, overwrite=overwrite)
    elif method in ("nuts", "svi"):
        from bayes_cf.simulate import prior_predictive_check

        fit_bayes(model_spec, inference_spec, table, out_dir=out, seed=seed, quiet=quiet, overwrite=overwrite,
                  prior_check=prior_predictive_check)
    else:
        fit_map(model_spec, inference_spec, table, out_dir=out, seed=seed, max_epochs=max_epochs, quiet=quiet,
                overwrite=overwrite)
    return Fit(out, data=table)


def load_run(path, data: PairTable | None = None) -> Fit:
    """Read the fit in a run folder (written by :func:`fit`, ``bayes-cf fit`` or a grid's cell).

    Parameters
    ----------
    path : str or Path
        The run folder, or a grid cell's folder (its fit is the cell's ``run/``).
    data : PairTable, optional
        The table it was fitted on, if at hand (else it is reloaded by name when needed).

    Returns
    -------
    Fit
        Read now: a missing or damaged folder raises :class:`~bayes_cf.errors.DataError` here, not on first use.
    """
    from bayes_cf.runfolder import run_folder_path

    f = Fit(run_folder_path(path), data=data)
    f._loaded()
    return f


def _as_fit(run) -> Fit:
    return run if isinstance(run, Fit) else load_run(run)


def evaluate(run, data=None, out=None, **kwargs):
    """Score a fit on its test pairs, as ``bayes-cf evaluate``.

    Parameters
    ----------
    run : Fit or str or Path
        A fit, or its run folder.
    data : PairTable or str, optional
        Default the data it was fitted on (its own test pairs); other data is scored on every pair.
    out : path, optional
        Where the scores go (default ``<run folder>/evaluation``).
    **kwargs
        ``samples``, ``horizon``, ``seed``, ``conditioning``, ``decompose``, ``overwrite``: see :meth:`Fit.evaluate`.

    Returns
    -------
    pandas.DataFrame
        One row per model, start, state and metric.
    """
    return _as_fit(run).evaluate(data=data, out=out, **kwargs)


def _model_and_draws(model, samples: int, seed: int, draws):
    """The model to simulate, and per-rollout posterior draws for a Bayesian :class:`Fit`."""
    if isinstance(model, (str, Path)):
        model = load_run(model)
    if isinstance(model, Fit):
        if draws is None and model.posterior is not None:
            from bayes_cf.fitting.inference_data import posterior_draws

            draws = posterior_draws(model.posterior, samples, seed)
        model = model.model
    return model, draws


def simulate_rollouts(model, table, samples: int = 200, seed: int = 0, draws: dict | None = None, **kwargs):
    """Roll a fitted model forward from starts along ``table``'s pairs, ``samples`` rollouts per start.

    Parameters
    ----------
    model : Fit, str, Path or CarFollowingModel
        A fit, its run folder, or a fitted model. A Bayesian fit gives rollout ``m`` of every start its
        posterior draw ``m``.
    table : PairTable or str
        The pairs (recorded leaders and the truth), or a source for :func:`load`.
    samples : int
        Rollouts per start.
    seed : int
        Seeds the residual draws (and the choice of posterior draws).
    draws : dict, optional
        Explicit per-rollout parameter draws instead of the posterior's.
    **kwargs
        ``horizon``, ``every``, ``history``, ``starts``, ``conditioning``, ``residual``, ``limits``, ...: see
        :func:`bayes_cf.simulate.simulate_rollouts`.

    Returns
    -------
    Rollouts
        The simulated states, the truth, and their ``summary()``.
    """
    from bayes_cf.simulate import simulate_rollouts as _simulate

    model, draws = _model_and_draws(model, samples, seed, draws)
    return _simulate(model, _table(table, {}), samples=samples, seed=seed, draws=draws, **kwargs)


def simulate_platoon(model, n_vehicles: int = 100, duration: float = 1000.0, seed: int = 0, **kwargs):
    """Drive a platoon of ``n_vehicles`` followers behind a trapezoidal leader for ``duration`` seconds.

    Parameters
    ----------
    model : Fit, str, Path or CarFollowingModel
        A fit, its run folder, or a fitted model; a Bayesian fit drives at its posterior mean.
    n_vehicles : int
        Followers (the paper: 100).
    duration : float
        Seconds (the paper: 1,000).
    seed : int
        Seeds every follower's residual draws.
    **kwargs
        ``leader``, ``vehicle_length``, ``history``, ``conditioning``, ``limits``: see
        :func:`bayes_cf.simulate.simulate_platoon`.

    Returns
    -------
    Platoon
        Positions, speeds and accelerations of every vehicle, contacts, ``safety()``,
        ``string_stability()`` and ``time_space()``.
    """
    from bayes_cf.simulate import simulate_platoon as _platoon

    if isinstance(model, (str, Path)):
        model = load_run(model)
    if isinstance(model, Fit):
        model = model.model
    return _platoon(model, n_vehicles=n_vehicles, duration=duration, seed=seed, **kwargs)


def ablate(models, inferences=("map",), data=None, out=None, seeds=(0,), max_epochs: int | None = None,
           train_fractions=None, protocol=None, scheduler: str | None = None, workers: int | None = None,
           quiet: bool = True, overwrite: bool = False, force: bool = False, folds: int | None = None,
           group: str | None = None, **options):
    """Run an ablation grid, every model spec x inference spec x seed, on Dask; returns its
    :class:`~bayes_cf.experiment.GridResult` (``.scores``, ``.summary()``, ``.records``).

    As ``bayes-cf ablate``: cells run on a new ``LocalCluster`` (``workers`` processes, default one per core)
    or on the scheduler at ``scheduler``; a rerun skips finished cells. ``models`` and ``inferences`` are spec
    names, files, folders, spec objects or ``"all"``; ``protocol`` is a :class:`~bayes_cf.experiment.Protocol`
    (default the paper's: 200 rollouts per start, 10 s horizon) or a dict of its fields.

    Parameters
    ----------
    models, inferences : spec, name, file, folder, or a list of them
        The grid's axes (NUTS and SVI are paired with the IDM means only; the other pairs are skipped and
        listed).
    data : PairTable or str
        The table every cell splits (by its seed), fits and is scored on.
    out : path
        The grid's folder.
    seeds : sequence of int
        One cell per seed.
    max_epochs : int, optional
        Caps every MAP fit.
    train_fractions : sequence of float, optional
        A learning curve: every cell once per share of the training pairs' driving time.
    protocol : Protocol or dict, optional
        What every cell does after its fit.
    folds, group : int, str, optional
        Cross-validation: ``folds`` (at least 2) folds of the eligible pairs, each a test set once, grouped by
        ``"pair"`` or ``"follower"`` (default: each inference spec's ``[split]``).
    scheduler : str, optional
        A running Dask scheduler's address (default a new ``LocalCluster``).
    workers : int, optional
        The ``LocalCluster``'s worker processes.
    quiet : bool
        No progress output.
    overwrite : bool
        Recompute finished cells that other code or settings computed (without it they are refused).
    force : bool
        Allow more ``workers`` than the machine has cores.
    **options
        Loading options for ``data`` given as a source.

    Returns
    -------
    GridResult
        ``scores`` (every cell's), ``records``, ``failed`` and ``summary()``.

    Examples
    --------
    >>> res = bcf.ablate(["idm-se", "mlp-gibbs"], ["map"], data="fhwa-hv", out="reports/grid",
    ...                  max_epochs=5)                                                  # doctest: +SKIP
    >>> res.summary()                                                                   # doctest: +SKIP
    """
    from bayes_cf.experiment import Protocol, grid_cells, run_grid

    if out is None:
        raise DataError("out", "a grid needs its folder: pass out=")
    models = [models] if isinstance(models, (str, Path, ModelSpec)) else list(models)
    inferences = [inferences] if isinstance(inferences, (str, Path, InferenceSpec)) else list(inferences)
    cells, skipped = grid_cells(models, inferences, seeds=list(seeds), max_epochs=max_epochs,
                                train_fractions=train_fractions, folds=folds, group=group)
    table = _table(data, options)
    if protocol is None:
        protocol = Protocol()
    elif isinstance(protocol, dict):
        protocol = Protocol(**protocol)
    return run_grid(cells, table, out, protocol, scheduler=scheduler, workers=workers, quiet=quiet, skipped=skipped,
                    overwrite=overwrite, force=force)


def report(directory, out=None, title: str | None = None) -> dict:
    """Write the HTML report and its Markdown twin for a grid folder or a run folder, as ``bayes-cf report``.

    Parameters
    ----------
    directory : str or Path
        A grid's folder (``grid.json``: :func:`ablate`, the demo) or one fit's run folder (``fit.json``).
    out : path, optional
        Where the report goes (default ``directory``).
    title : str, optional
        The report's title.

    Returns
    -------
    dict
        The paths written (``html``, ``markdown``) and the manifest of figures and tables.
    """
    from bayes_cf.reporting import build_report

    return build_report(directory, out=out, title=title)
