"""Ablation grids: every model spec x inference spec x seed is one cell (fit, evaluate, save), run on Dask.

A cell's folder is named after the cell and keyed by a hash of its model spec, inference spec, seed, the
data's content hash and the evaluation protocol, so that

* a rerun skips the cells whose folder already says ``done``, provided they were computed by the same code
  and settings: each cell records what it depends on besides its key (``depends_on``: the package's version,
  git commit and source hash, the values of :mod:`bayes_cf.settings`, the torch threads;
  :mod:`bayes_cf.experiment.identity`), and a finished cell of other code or settings is refused
  (:class:`~bayes_cf.runfolder.OverwriteError`) unless ``overwrite=True`` recomputes it; an unfinished one
  is started afresh rather than resumed from the other code's checkpoint,
* a cell whose worker died is run again by the scheduler (Dask reschedules the tasks of a lost worker up
  to ``distributed.scheduler.allowed-failures`` times), and a MAP fit continues from its last checkpoint,
* a cell that raises records the error in its ``cell.json`` and ``cell.log``, and the grid goes on,
* nothing finished is lost when the whole run is interrupted: every file is written atomically as soon
  as its step is done.

Cells run as tasks on Dask distributed: a ``LocalCluster`` sized to the machine by default, or the
scheduler at ``scheduler="tcp://host:8786"`` (whose workers must see ``out`` at the same path, e.g. on a
shared file system, since each cell writes its own folder). From Python::

    from bayes_cf.data import load
    from bayes_cf.experiment import grid_cells, run_grid

    cells = grid_cells("all", ["map"], seeds=[0, 1, 2])
    result = run_grid(cells, load("fhwa-hv"), out="runs/ablation")
    print(result.summary())
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import socket
import time
import traceback
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import pandas as pd

from bayes_cf.data.table import PairTable
from bayes_cf.errors import DataError, SpecError
from bayes_cf.experiment import files
from bayes_cf.experiment.identity import depends_on, differences
from bayes_cf.provenance import atomic_write_json, atomic_write_npz, atomic_write_parquet, atomic_write_text, provenance
from bayes_cf.runfolder import CellFolder, GridFolder, OverwriteError, RunFolder, clear, ensure_folder, locked
from bayes_cf.specs import InferenceSpec, ModelSpec, check_name, load_inference_spec, load_model_spec

__all__ = ["Cell", "GridResult", "Protocol", "collect", "grid_cells", "oracle_cells", "run_cell", "run_grid"]

CELL_FORMAT = 1


@dataclass(frozen=True)
class Protocol:
    """What every cell does after its fit.

    ``samples`` rollouts per start over ``horizon`` seconds (the paper: 200, 10 s); a platoon of
    ``platoon_vehicles`` followers for ``platoon_duration`` seconds; ``examples`` test pairs with
    ``example_rollouts`` rollouts each kept for the report's figures. ``conditioning`` is how rollouts
    treat their own simulated residuals (``exact``, the default, or the paper's literal ``paper``);
    ``decompose`` also scores each model with the residual unconditioned and off. ``a_min`` and ``a_max``
    bound the applied acceleration of every simulated follower (m/s^2; hits are counted). ``observed`` is what
    the scores and calibration compare with the record: draws of the record (``record``, the default: the
    simulated states plus the fitted observation noise) or the latent states (``latent``). ``sumo`` names a
    SUMO scenario (``ring``, ``platoon`` or ``merge``; empty: none) each cell's model drives for
    ``sumo_duration`` seconds (:func:`bayes_cf.sumo.study.sumo_study`, in the cell's ``sumo/`` folder).
    """

    samples: int = 200
    horizon: float = 10.0
    platoon_vehicles: int = 20
    platoon_duration: float = 300.0
    examples: int = 3
    example_rollouts: int = 100
    conditioning: str = "exact"
    decompose: bool = False
    a_min: float = -9.0
    a_max: float = 5.0
    observed: str = "record"
    sumo: str = ""
    sumo_duration: float = 300.0

    @property
    def limits(self):
        from bayes_cf.simulate import PhysicalLimits

        return PhysicalLimits(a_min=float(self.a_min), a_max=float(self.a_max))

    def __post_init__(self):
        from bayes_cf.likelihoods import CONDITIONING_RULES

        if self.conditioning not in CONDITIONING_RULES:
            raise SpecError("protocol", f"must be one of {', '.join(CONDITIONING_RULES)}, got {self.conditioning!r}",
                            key="conditioning")
        from bayes_cf.simulate.rollout import OBSERVED

        if self.observed not in OBSERVED:
            raise SpecError("protocol", f"must be one of {', '.join(OBSERVED)}, got {self.observed!r}",
                            key="observed")
        from bayes_cf.arguments import RULES

        for key, rule in (("samples", "samples"), ("example_rollouts", "samples"), ("platoon_vehicles", "vehicles"),
                          ("examples", "count"), ("horizon", "horizon"), ("platoon_duration", "duration")):
            try:
                RULES[rule](getattr(self, key))
            except ValueError as exc:
                raise SpecError("protocol", str(exc), key=key) from None
        from bayes_cf.sumo.scenarios import SCENARIOS

        if self.sumo not in ("", *SCENARIOS):
            raise SpecError("protocol", f"must be one of {', '.join(SCENARIOS)} (or empty), got {self.sumo!r}",
                            key="sumo")
        try:
            RULES["duration"](self.sumo_duration)
        except ValueError as exc:
            raise SpecError("protocol", str(exc), key="sumo_duration") from None
        if not (float(self.a_min) < 0 < float(self.a_max)):
            raise SpecError("protocol", f"need a_min < 0 < a_max, got {self.a_min} and {self.a_max}", key="a_min")

    def to_dict(self) -> dict:
        d = asdict(self)
        if not self.sumo:   # a grid without SUMO keeps the cell keys it had before the option existed
            d.pop("sumo")
            d.pop("sumo_duration")
        return d


@dataclass(frozen=True)
class Cell:
    """One model spec x inference spec x seed; ``label`` names the inference spec (its file's stem)."""

    model: ModelSpec
    inference: InferenceSpec
    seed: int
    label: str

    @property
    def fold(self) -> int | None:
        """The fold this cell tests under cross-validation (``[split] folds >= 2``), else ``None``."""
        return int(self.inference.split.fold) if self.inference.split.folds else None

    @property
    def name(self) -> str:
        return f"{self.model.name}-{self.label}-s{self.seed}" + ("" if self.fold is None else f"-k{self.fold}")

    def key(self, data_hash: str, protocol: Protocol) -> str:
        """A hash of everything the cell's results depend on."""
        blob = json.dumps({"format": CELL_FORMAT, "model": self.model.to_dict(), "inference": self.inference.to_dict(),
                           "seed": int(self.seed), "data": data_hash, "protocol": protocol.to_dict()},
                          sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def folder(self, out, data_hash: str, protocol: Protocol) -> Path:
        """``out/cells/<name>-<key>``; a name that is not a safe folder name, or a folder that would resolve
        outside ``out/cells`` (through a link), is :class:`~bayes_cf.errors.BayesCFError`."""
        check_name(self.model.name, f"model spec {self.model.name!r}")
        check_name(self.label, f"inference spec {self.label!r}", key="label")
        gf = GridFolder(out)
        path = gf.cell(f"{self.name}-{self.key(data_hash, protocol)[:10]}").path
        files.inside(path, gf.cells, path, "name")
        return path


def _specs_from(items, loader, kind: str):
    """Spec objects with labels from paths (files or folders of TOML files) or spec objects."""
    if isinstance(items, (str, Path)):
        items = [items]
    out = []
    for item in items:
        if isinstance(item, (ModelSpec, InferenceSpec)):
            out.append((item, getattr(item, "name", None) or item.method))
            continue
        if isinstance(item, str) and item == "all":  # every shipped spec of this kind
            from bayes_cf.specs import shipped_specs

            out += [(loader(name), name) for name in shipped_specs(kind)]
            continue
        path = Path(item)
        if path.is_dir():
            files = sorted(path.glob("*.toml"))
            if not files:
                raise SpecError(path, f"no {kind} specs (*.toml) in this folder")
            out += [(loader(f), f.stem) for f in files]
        else:
            out.append((loader(path), path.stem))
    return out


def grid_cells(models, inferences, seeds=(0,), max_epochs: int | None = None,
               train_fractions=None, folds: int | None = None, group: str | None = None) -> tuple[list[Cell], list[dict]]:
    """Every model spec x inference spec x seed; returns ``(cells, skipped)``.

    ``models`` and ``inferences`` are spec files, shipped specs' names, folders of spec files, ``"all"`` (every
    shipped spec of the kind), or spec objects. A Bayesian inference spec (NUTS, SVI) is paired only with IDM
    models, and NUTS with Student-t noise only on the lean sampler; the other pairs are listed in ``skipped``
    with the reason.
    ``max_epochs`` caps every MAP fit (and the MAP pre-fit of a Bayesian Gibbs model).
    ``train_fractions`` (values in (0, 1]) is a learning curve's axis: each inference spec runs once per share
    of the training pairs' driving time (``[split] train_fraction``), labelled ``<label>-f<fraction>``;
    validation and test pairs stay the same. ``folds`` (at least 2) cross-validates every inference spec
    (``[split] folds``, and ``group``: ``pair`` or ``follower``); an inference spec whose ``[split]`` asks
    for folds itself is cross-validated too. Each fold is a cell of its own (``...-k<fold>``) under the spec's
    label, so that the scores of the folds pool by test pair.
    """
    model_specs = _specs_from(models, load_model_spec, "model")
    inf_specs = _specs_from(inferences, load_inference_spec, "inference")
    labels = [lab for _, lab in inf_specs]
    if len(set(labels)) != len(labels):
        raise SpecError("inference specs", f"two inference specs share a name: {labels}")
    if folds is not None or group is not None:
        k = int(folds) if folds is not None else None
        if k is not None and (k < 0 or k == 1):
            raise SpecError("--folds", f"must be 0 (a single split) or at least 2, got {k}")
        if group is not None and group not in ("pair", "follower"):
            raise SpecError("--group", f"must be one of pair, follower, got {group!r}")
        inf_specs = [(replace(inf, split=replace(inf.split, folds=inf.split.folds if k is None else k, fold=0,
                                                 group=group or inf.split.group)), label)
                     for inf, label in inf_specs]
        if group is not None and not any(inf.split.folds for inf, _ in inf_specs):
            raise SpecError("--group", "groups folds: give --folds K (or an inference spec with [split] folds)")
    inf_specs = [(replace(inf, split=replace(inf.split, fold=f)), label) for inf, label in inf_specs
                 for f in (range(inf.split.folds) if inf.split.folds else [inf.split.fold])]
    if train_fractions:
        fractions = sorted({float(f) for f in train_fractions})
        if not all(0 < f <= 1 for f in fractions):
            raise SpecError("--train-fractions", f"each must be in (0, 1], got {fractions}")
        inf_specs = [(replace(inf, split=replace(inf.split, train_fraction=f)), f"{label}-f{f:g}")
                     for inf, label in inf_specs for f in fractions]
    for _, label in inf_specs:
        check_name(label, f"inference spec {label!r}", key="label")
    cells, skipped = [], []
    for inf, label in inf_specs:
        if max_epochs is not None:
            inf = replace(inf, map=replace(inf.map, max_epochs=int(max_epochs)))
        for ms, _ in model_specs:
            if inf.method != "map" and ms.mean != "idm":
                skipped.append({"model": ms.name, "inference": label,
                                "reason": f"{inf.method} fits the Bayesian IDM only (mean = idm)"})
                continue
            if inf.method == "nuts" and ms.noise_family == "student_t" and inf.nuts.sampler != "lean":
                from bayes_cf.fitting.bayes import STUDENT_T_NUTS

                skipped.append({"model": ms.name, "inference": label, "reason": STUDENT_T_NUTS})
                continue
            for seed in seeds:
                cells.append(Cell(ms, inf, int(seed), label))
    names = [c.name for c in cells]
    if len(set(names)) != len(names):
        raise SpecError("model specs", "two model specs share a name; give each its own [model] name")
    return cells, skipped


def is_done(folder: Path) -> bool:
    return CellFolder(folder).done()


THREADS_ENV = "BAYES_CF_TORCH_THREADS"


def _worker_threads() -> int:
    """Torch threads for a cell: what the grid's worker plugin set, else the cores over the worker's threads."""
    from bayes_cf.arguments import usable_cores

    if os.environ.get(THREADS_ENV, "").isdigit():  # bounded by the cores: more threads only oversubscribe them
        return max(1, min(int(os.environ[THREADS_ENV]), usable_cores()))
    try:
        from distributed import get_worker

        per = get_worker().state.nthreads
    except (ImportError, ValueError, AttributeError):
        per = 1
    return max(1, (os.cpu_count() or 1) // max(per, 1))


def _share_cores(client) -> None:
    """Give each worker an equal share of its machine's cores for torch, so that several workers on one
    machine do not oversubscribe it (a worker the nanny restarts, or one that joins later, gets the same
    share through the plugin's setup)."""
    from urllib.parse import urlparse

    from distributed.diagnostics.plugin import WorkerPlugin

    workers = client.scheduler_info()["workers"]
    cpus = client.run(os.cpu_count)
    load, cores = {}, {}
    for addr, w in workers.items():
        host = urlparse(addr).hostname
        load[host] = load.get(host, 0) + int(w.get("nthreads", 1))
        cores[host] = int(cpus.get(addr) or 1)
    share = {h: max(1, cores[h] // load[h]) for h in load}

    class TorchThreads(WorkerPlugin):
        name = "bayes-cf-torch-threads"

        def __init__(self, share):
            self.share = share

        def setup(self, worker):
            host = urlparse(worker.address).hostname
            n = self.share.get(host) or max(1, (os.cpu_count() or 1) // max(worker.state.nthreads, 1))
            os.environ[THREADS_ENV] = str(n)

    client.register_plugin(TorchThreads(share))


def run_cell(cell: Cell, table: PairTable, folder, protocol: Protocol = Protocol(), threads: int | None = None) -> dict:
    """Fit, evaluate and save one cell in ``folder``; returns its record (also ``folder/cell.json``).

    An exception inside the cell is caught and recorded (``status = "failed"``, ``error``, the traceback in
    ``cell.log``); a fit interrupted earlier resumes from its checkpoint. The fitted model and its posterior
    are read from the run folder once, for the evaluation and the figures both.
    """
    import torch

    cf = CellFolder(folder)
    cf.path.mkdir(parents=True, exist_ok=True)
    threads = threads or _worker_threads()
    record = _cell_record(cell, table, protocol, cf.read_record(), threads)
    atomic_write_json(cf.record, record)

    def note(line: str) -> None:
        with open(cf.log, "a") as fh:
            fh.write(f"{time.strftime('%H:%M:%S')} {line}\n")

    old_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    t_cell = time.perf_counter()
    try:
        note(f"attempt {record['attempts']} on {record['host']} (pid {os.getpid()}, {threads} torch threads)")
        fitted = _timed(record, "fit", note, lambda: _fit_cell(cell, table, cf.run))
        _record_fit(record, fitted.record, cell, table)
        scores, cal = _timed(record, "evaluate", note, lambda: _evaluate_cell(cell, table, cf, protocol, fitted,
                                                                                record))
        if not cell.fold:  # one model's figures and platoon once, from its first fold under cross-validation
            _timed(record, "figures_and_platoon", note, lambda: _figures_cell(cell, table, cf, protocol, fitted,
                                                                              record))
            if protocol.sumo:   # an addition to the cell: its failure is recorded and loses nothing computed
                try:
                    _timed(record, "sumo", note, lambda: _sumo_cell(cell, cf, protocol, record))
                except Exception as exc:  # noqa: BLE001 - reported in the record and the report
                    record["sumo"] = {"scenario": protocol.sumo, "error": f"{type(exc).__name__}: {exc}"}
                    note(f"SUMO scenario failed: {record['sumo']['error']}\n{traceback.format_exc()}")
        atomic_write_parquet(cf.calibration, cal)
        atomic_write_parquet(cf.scores, scores)
        record["status"] = "done"
        note("done")
    except Exception as exc:  # the grid goes on; the record says what went wrong
        record["status"] = "failed"
        record["error"] = f"{type(exc).__name__}: {exc}"
        note(f"failed: {record['error']}\n{traceback.format_exc()}")
    finally:
        torch.set_num_threads(old_threads)
    record["wall_seconds"]["total"] = round(time.perf_counter() - t_cell, 3)
    record["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    atomic_write_json(cf.record, record)
    return record


def _cell_record(cell: Cell, table: PairTable, protocol: Protocol, prev: dict, threads: int | None = None) -> dict:
    data_hash = table.content_hash()
    return {"format": CELL_FORMAT, "name": cell.name, "key": cell.key(data_hash, protocol),
            "model": cell.model.name, "mean": cell.model.mean, "residual": cell.model.residual,
            "likelihood": cell.model.likelihood, "inference": cell.label, "method": cell.inference.method,
            "seed": cell.seed, "fold": cell.fold, "data": {"name": table.name, "hash": data_hash},
            "model_spec": cell.model.to_dict(), "inference_spec": cell.inference.to_dict(),
            "protocol": protocol.to_dict(), "attempts": int(prev.get("attempts", 0)) + 1,
            "status": "running", "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "host": socket.gethostname(), "pid": os.getpid(), "depends_on": depends_on(threads), "wall_seconds": {}}


def _timed(record: dict, step: str, note, work):
    t0 = time.perf_counter()
    out = work()
    record["wall_seconds"][step] = round(time.perf_counter() - t0, 3)
    note(f"{step} done in {record['wall_seconds'][step]} s")
    return out


def _fit_cell(cell: Cell, table: PairTable, run: RunFolder):
    """The cell's fit (unless a finished one is there), read back once."""
    from bayes_cf.fitting import fit_bayes, fit_map, fit_oracle, load_run

    if not run.finished():
        # the grid's lock covers its cells (a retried cell may run on another host than its first attempt)
        if cell.inference.method == "map":
            fit_map(cell.model, cell.inference, table, out_dir=run.path, seed=cell.seed, quiet=True, lock=False)
        elif cell.inference.method == "oracle":
            fit_oracle(cell.inference, table, out_dir=run.path, seed=cell.seed, lock=False)
        else:
            from bayes_cf.simulate import prior_predictive_check

            fit_bayes(cell.model, cell.inference, table, out_dir=run.path, seed=cell.seed, quiet=True, lock=False,
                      prior_check=prior_predictive_check)
    return load_run(run.path)


def _record_fit(record: dict, fit: dict, cell: Cell, table: PairTable) -> None:
    record["parameters"] = fit.get("parameters")
    train_ids = (fit.get("split") or {}).get("train", [])
    record["train_hours"] = round(float(table.subset(train_ids).durations().sum()) / 3600.0, 4)
    record["train_fraction"] = cell.inference.split.train_fraction
    record["mean_diagnostics"] = {k: {kk: vv for kk, vv in v.items() if kk != "response"}
                                  for k, v in (fit.get("mean_diagnostics") or {}).items()}
    if "diagnostics" in fit:
        record["diagnostics"] = fit["diagnostics"]


def _evaluate_cell(cell: Cell, table: PairTable, cf: CellFolder, protocol: Protocol, fitted, record: dict):
    from bayes_cf.evaluation import evaluate_run

    scores, ro, _ = evaluate_run(cf.run.path, table, cf.eval.path, samples=protocol.samples,
                                 horizon=protocol.horizon, seed=cell.seed, workers=1,
                                 conditioning=protocol.conditioning, decompose=protocol.decompose,
                                 limits=protocol.limits, overwrite=True, lock=False, fitted=fitted,
                                 observed=protocol.observed)
    # one model under several inference specs of one method (map, map-closed-loop): its rows named apart
    shown = cell.model.name if cell.label == cell.inference.method else f"{cell.model.name} ({cell.label})"
    tags = dict(seed=cell.seed, inference=cell.label, cell=record["key"], model=shown,
                fold=-1 if cell.fold is None else cell.fold)
    record["rollouts"] = ro.summary()
    test_md = cf.eval.read_summary().get("mean_diagnostics")
    if test_md:
        record["mean_diagnostics"]["test"] = test_md
    cal = files.read_table(cf.eval.calibration, "evaluation's calibration table", files.CALIBRATION_COLUMNS[:-3])
    if cf.eval.log_scores.exists():
        logs = files.read_table(cf.eval.log_scores, "evaluation's log scores", files.LOG_SCORE_COLUMNS[:-4])
        atomic_write_parquet(cf.log_scores, logs.assign(**tags))
    return scores.assign(**tags), cal.assign(**tags)


def _figures_cell(cell: Cell, table: PairTable, cf: CellFolder, protocol: Protocol, fitted, record: dict) -> None:
    from bayes_cf.experiment.figdata import context_scales, example_rollouts, platoon_arrays

    model = fitted.model
    test = table.subset(fitted.record["split"]["test"], name=f"{table.name}[test]")
    draws = None
    if fitted.posterior is not None:
        from bayes_cf.fitting.inference_data import posterior_draws

        draws = posterior_draws(fitted.posterior, protocol.example_rollouts, cell.seed)
    figs = example_rollouts(model, test, n_pairs=protocol.examples, samples=protocol.example_rollouts,
                            seed=cell.seed, draws=draws, conditioning=protocol.conditioning,
                            observed=protocol.observed)
    cs = context_scales(model, test)
    if cs is not None:
        atomic_write_parquet(cf.context_scales, cs)
    atomic_write_npz(cf.examples, figs)
    plat, info, ss = platoon_arrays(model, protocol.platoon_vehicles, protocol.platoon_duration, cell.seed,
                                    conditioning=protocol.conditioning, limits=protocol.limits)
    atomic_write_npz(cf.platoon, plat)
    atomic_write_text(cf.string_stability, ss.to_csv(index=False))
    record["platoon"] = info


#: What a cell's record keeps of its SUMO run's summary (``summary.json`` in its ``sumo/`` folder has it all).
SUMO_KEYS = ("scenario", "vehicles", "model_vehicles", "collisions", "contacts", "sumo_collision_events",
             "sumo_emergency_braking", "sumo_emergency_stops", "min_gap", "share_ttc_under_1_5s", "mean_speed",
             "oscillation_amplitude", "oscillation_amplitude_kmh", "wave_speed_kmh", "last_vehicle_amplification",
             "throughput_veh_per_h", "baselines")


def _sumo_cell(cell: Cell, cf: CellFolder, protocol: Protocol, record: dict) -> None:
    """The cell's model in the protocol's SUMO scenario (defaults of :func:`bayes_cf.sumo.study.sumo_study`
    for the vehicles and the merge's share), its measures into the cell's record."""
    from bayes_cf.sumo.study import sumo_study

    summary = sumo_study(cf.run.path, protocol.sumo, cf.sumo, duration=protocol.sumo_duration, seed=cell.seed,
                         quiet=True, overwrite=True, conditioning=protocol.conditioning, limits=protocol.limits)
    record["sumo"] = {k: summary[k] for k in SUMO_KEYS if k in summary}


@dataclass
class GridResult:
    """What a grid left in ``out``: the tidy scores of its finished cells and every cell's record."""

    out: Path
    scores: pd.DataFrame
    records: list
    skipped: list = field(default_factory=list)

    @property
    def failed(self) -> list:
        return [r for r in self.records if r.get("status") != "done"]

    def summary(self, mark: tuple[str, str] | None = None) -> pd.DataFrame:
        """The paper's summary table, means and spread across seeds."""
        from bayes_cf.evaluation import summary_table

        return summary_table(self.scores, mark=mark)


def _client(scheduler: str | None, workers: int | None, quiet: bool):
    import logging

    from distributed import Client, LocalCluster

    if scheduler:
        return Client(scheduler, timeout="30s"), None
    from bayes_cf.arguments import usable_cores

    n = int(workers or usable_cores())
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                           silence_logs=logging.CRITICAL)  # a cell's errors go to its record; Dask's own
    # shutdown chatter (a worker's last heartbeat to a closed scheduler) is not the user's business
    return Client(cluster), cluster


def oracle_cells(cells: list[Cell], data: PairTable) -> list[Cell]:
    """One oracle cell per split spec and seed of ``cells`` when ``data`` has a synthetic truth with an oracle
    (:func:`~bayes_cf.fitting.fit_oracle`), so the truth is a row of the summary beside the fitted models.
    :func:`oracle_status` also says why there is none."""
    return oracle_status(cells, data)[0]


def oracle_status(cells: list[Cell], data: PairTable) -> tuple[list[Cell], str | None]:
    """``(oracle cells, note)``: the cells of :func:`oracle_cells`, and for a synthetic truth why it has no
    oracle, or what its oracle's likelihood leaves out (``None`` when there is nothing to say: not a synthetic
    truth, oracle cells given, or an oracle with the truth's own likelihood)."""
    from bayes_cf.fitting.oracle import oracle_likelihood_note, oracle_spec

    truth = data.info.get("truth")
    if not truth or any(c.inference.method == "oracle" for c in cells):
        return [], None
    try:
        spec = oracle_spec(truth, data.name)
    except DataError as exc:
        return [], f"no oracle row: {exc.problem}"
    splits = []
    for c in cells:  # the test pairs do not depend on the share of the training pairs used
        key = (replace(c.inference.split, train_fraction=1.0), c.seed)
        if key not in splits:
            splits.append(key)
    distinct = list(dict.fromkeys(replace(sp, fold=0) for sp, _ in splits))  # the folds of one split: one label
    labels = {sp: "oracle" if len(distinct) == 1 else f"oracle{i + 1}" for i, sp in enumerate(distinct)}
    labels = {sp: labels[replace(sp, fold=0)] for sp, _ in splits}
    note = oracle_likelihood_note(truth)
    return ([Cell(spec, InferenceSpec(method="oracle", split=sp), seed, labels[sp]) for sp, seed in splits],
            f"oracle: {note}" if note else None)


def check_folds(cells: list[Cell], data: PairTable) -> None:
    """Every cross-validated cell's folds can be formed on ``data`` (else one
    :class:`~bayes_cf.errors.DataError` before anything runs: too many folds for the eligible groups, a group
    column that is missing)."""
    from bayes_cf.data.split import fold_assignment

    seen = set()
    for c in cells:
        sp = c.inference.split
        key = (sp.folds, sp.min_test_duration, sp.group, c.seed)
        if sp.folds and key not in seen:
            seen.add(key)
            fold_assignment(data, sp.folds, sp.min_test_duration, c.seed, sp.group)


def run_grid(cells: list[Cell], data: PairTable, out, protocol: Protocol = Protocol(), scheduler: str | None = None,
             workers: int | None = None, quiet: bool = False, skipped: list | None = None,
             oracle: bool = True, overwrite: bool = False, force: bool = False) -> GridResult:
    """Run the cells that are not finished on Dask and collect every cell's results in ``out``.

    Parameters
    ----------
    cells : list of Cell
        From :func:`grid_cells`.
    data : PairTable
        The data every cell splits (by its seed), fits and is evaluated on.
    out : path
        The grid's folder: ``cells/<name>-<key>/`` per cell, and the collected ``scores.parquet``,
        ``scores.csv``, ``summary.md``, ``grid.json``, ``grid.log``.
    scheduler : str, optional
        The address of a running Dask scheduler; default a ``LocalCluster`` of ``workers`` processes
        (default one per core) with one thread each.
    quiet : bool
        No progress output (``grid.log`` is always written).
    oracle : bool
        When ``data`` is a synthetic truth, add its oracle (:func:`oracle_cells`) as cells of the grid; where
        it has none, ``summary.md`` and ``grid.json`` (``oracle``) say why.
    overwrite : bool
        Recompute the finished cells that other code or settings computed (without it they are refused with
        :class:`~bayes_cf.runfolder.OverwriteError`, naming the cell's folder and what differs).
    force : bool
        Allow more LocalCluster workers than this process has cores
        (:func:`~bayes_cf.arguments.bound_workers`).

    The grid's folder is locked while the grid runs (a second grid on it gets
    :class:`~bayes_cf.runfolder.FolderBusyError`; a lock left by a killed run is taken over).
    """
    from bayes_cf.arguments import bound_workers

    if scheduler is None and workers is not None:
        workers = bound_workers(workers, force)
    if not cells:
        reasons = "; ".join(f"{s['model']} x {s['inference']}: {s['reason']}" for s in (skipped or [])[:3])
        raise SpecError("grid", "no cells to run" + (f" (every pair of specs was skipped: {reasons})" if reasons
                                                     else ""))
    check_folds(cells, data)
    note = None
    if oracle:
        extra, note = oracle_status(cells, data)
        cells = extra + list(cells)
    if protocol.sumo:
        from bayes_cf.sumo.engine import SumoMissing, sumo_version

        if sumo_version() is None:
            raise SumoMissing("the grid's SUMO scenario needs SUMO: install the optional extra: "
                              "pip install 'bayes_cf[sumo]'")
    with locked(ensure_folder(out), "grid folder"):
        return _run_grid(cells, data, Path(out), protocol, scheduler, workers, quiet, skipped, overwrite, note)


class _GridLog:
    """``grid.log`` (time-stamped lines) and, unless quiet, the console (above the progress bar when one runs)."""

    def __init__(self, path, quiet: bool):
        self.path, self.quiet, self.bar = path, quiet, None

    def __call__(self, line: str) -> None:
        with open(self.path, "a") as fh:
            fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {line}\n")
        if self.quiet:
            return
        if self.bar is not None:
            self.bar.write(f"[grid] {line}")
        else:
            print(f"[grid] {line}", flush=True)


def _run_grid(cells, data, out, protocol, scheduler, workers, quiet, skipped, overwrite=False,
              oracle_note=None) -> GridResult:
    data_hash = data.content_hash()
    folders = {c.name: c.folder(out, data_hash, protocol) for c in cells}
    say = _GridLog(GridFolder(out).log, quiet)
    from bayes_cf.arguments import usable_cores

    _check_reuse(cells, folders, out, overwrite, say, None if scheduler else (workers or usable_cores()))
    todo = [c for c in cells if not is_done(folders[c.name])]
    t_start = time.perf_counter()
    say(f"{len(cells)} cells, {len(cells) - len(todo)} finished before, {len(todo)} to run")
    if oracle_note:
        say(oracle_note)
    if todo:
        client, cluster = _client(scheduler, workers, quiet)
        try:
            say(f"scheduler {client.scheduler.address}, {len(client.scheduler_info()['workers'])} workers")
            _share_cores(client)
            _run_cells(client, todo, data, folders, protocol, data_hash, say)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    result = collect(out, cells, data, protocol, skipped=skipped or [],
                     wall_seconds=round(time.perf_counter() - t_start, 2), scheduler=scheduler,
                     oracle={"cells": sum(c.inference.method == "oracle" for c in cells), "note": oracle_note})
    say(f"collected {len(result.records) - len(result.failed)} finished cells, {len(result.failed)} failed; "
        f"{GridFolder(out).summary_md}")
    return result


#: What a cell writes (removed together when the cell is recomputed); its log is kept and appended to.
CELL_OUTPUTS = (CellFolder.RECORD, CellFolder.RUN, CellFolder.EVAL, CellFolder.SCORES, CellFolder.CALIBRATION,
                CellFolder.LOG_SCORES, CellFolder.EXAMPLES, CellFolder.PLATOON, CellFolder.STRING_STABILITY,
                CellFolder.CONTEXT_SCALES, CellFolder.SUMO)


def _check_done_files(cf: CellFolder) -> None:
    """A finished cell's tables read back (a damaged one is refused before the grid starts a cluster)."""
    files.read_table(cf.scores, "cell's scores table", files.SCORES_COLUMNS)
    if cf.calibration.exists():
        files.read_table(cf.calibration, "cell's calibration table", files.CALIBRATION_COLUMNS)
    if cf.log_scores.exists():
        files.read_table(cf.log_scores, "cell's log scores", files.LOG_SCORE_COLUMNS)


def _check_reuse(cells, folders: dict, out: Path, overwrite: bool, say, local_workers) -> None:
    """Whether the cells already in ``out`` can be reused by this code and these settings.

    A finished cell that other code or settings computed is refused (one :class:`OverwriteError` naming the
    first such cell's folder, what differs and how many more there are) unless ``overwrite``, which clears it
    for recomputation; an unfinished one of other code is cleared and started afresh (its checkpoint is the
    other code's). A finished cell reused with another torch thread count than this run gives its cells is
    noted in ``grid.log``."""
    cells_dir = GridFolder(out).cells
    if cells_dir.exists() and not cells_dir.is_dir():
        raise DataError(cells_dir, "is a file, not the grid's folder of cells: remove it or use another output folder")
    current = depends_on()
    stale, reused = [], []
    for c in cells:
        cf = CellFolder(folders[c.name])
        if cf.path.exists() and not cf.path.is_dir():
            raise DataError(cf.path, "is a file, not a cell's folder: remove it or use another output folder")
        rec = cf.read_record()
        if not rec:
            continue
        files.check_cell_record(rec, cf.record)
        diff = differences(rec.get("depends_on"), current)
        if diff:
            stale.append((c, cf, cf.done(), diff))
        elif cf.done():
            _check_done_files(cf)
            reused.append(rec)
    finished = [x for x in stale if x[2]]
    if finished and not overwrite:
        c, cf, _, diff = finished[0]
        more = f" (and {len(finished) - 1} more cells)" if len(finished) > 1 else ""
        raise OverwriteError(f"{cf.path}: a finished cell computed by other {'; other '.join(diff)}{more}; rerun with "
                             "--overwrite to recompute it, or use another output folder")
    for c, cf, done, diff in stale:
        clear(cf.path, CELL_OUTPUTS)
        with open(cf.log, "a") as fh:
            fh.write(f"{time.strftime('%H:%M:%S')} cleared: computed by other {'; other '.join(diff)}\n")
        say(f"{c.name}: {'recomputing' if done else 'starting afresh'}: computed by other {'; other '.join(diff)}")
    if local_workers is None:  # a scheduler's workers: their shares are not known before they are asked
        return
    share = max(1, (os.cpu_count() or 1) // max(int(local_workers), 1))
    other = [r["name"] for r in reused if (r.get("depends_on") or {}).get("torch_threads") not in (None, share)]
    if other:
        say(f"note: {len(other)} reused cells ran with another torch thread count than the {share} this run gives "
            f"its cells (the order of floating-point sums differs, so a refit could differ in its last digits): "
            f"{', '.join(other[:5])}{' ...' if len(other) > 5 else ''}")


def _run_cells(client, todo: list, data, folders: dict, protocol, data_hash: str, say: _GridLog) -> None:
    """Every cell of ``todo`` as a task, the longest first; a cell is given to a worker only when one is free
    (cells submitted all at once were assigned eagerly, and a worker that finished its share idled)."""
    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    from bayes_cf import settings

    [data_f] = client.scatter([data], broadcast=True)
    task = settings.carried(run_cell)  # the caller's numerical knobs, applied on the worker around each cell
    slots = max(1, sum(w.get("nthreads", 1) for w in client.scheduler_info()["workers"].values()))
    pending = sorted(todo, key=_cost, reverse=True)
    futs = {}

    def submit(c):
        fut = client.submit(task, c, data_f, str(folders[c.name]), protocol, priority=_cost(c),
                            key=f"cell-{c.name}-{c.key(data_hash, protocol)}", pure=False)
        futs[fut] = c
        return fut

    ac = as_completed([submit(pending.pop(0)) for _ in range(min(slots, len(pending)))])
    if not say.quiet and _tty():
        from tqdm.auto import tqdm

        say.bar = tqdm(total=len(todo), desc="grid", unit="cell")
    try:
        for fut in ac:
            if pending:
                ac.add(submit(pending.pop(0)))
            cell = futs[fut]
            try:
                rec = fut.result()
            except KilledWorker as exc:
                rec = _lost(cell, folders[cell.name], f"KilledWorker: the workers running this cell died "
                                                      f"repeatedly ({exc})")
            except Exception as exc:  # the task itself could not run (e.g. unpicklable input)
                rec = _lost(cell, folders[cell.name], f"{type(exc).__name__}: {exc}")
            extra = f" after {rec['attempts']} attempts" if rec.get("attempts", 1) > 1 else ""
            state = "done" if rec["status"] == "done" else f"FAILED ({rec.get('error')})"
            say(f"{cell.name}: {state} in {rec['wall_seconds'].get('total', 0):.1f} s{extra}")
            if say.bar is not None:
                say.bar.update(1)
    finally:
        if say.bar is not None:
            say.bar.close()
            say.bar = None


def _cost(cell: Cell) -> int:
    """A rough rank of a cell's run time, so that the long cells start first (a shorter makespan)."""
    method = cell.inference.method
    if method == "oracle":
        return -1
    if method != "map":
        return 2
    return (1 if cell.model.mean != "idm" else 0) + (cell.inference.map.objective == "closed_loop")


def _tty() -> bool:
    import sys

    return sys.stderr.isatty()


def _lost(cell: Cell, folder: Path, error: str) -> dict:
    cf = CellFolder(folder)
    rec = cf.read_record() or {"name": cell.name, "model": cell.model.name, "seed": cell.seed,
                               "inference": cell.label, "attempts": 1}
    rec.update(status="failed", error=error)
    rec.setdefault("wall_seconds", {})
    cf.path.mkdir(parents=True, exist_ok=True)
    atomic_write_json(cf.record, rec)
    return rec


def _data_record(data, data_hash) -> dict:
    """The grid's data: name, hash, pairs, step, and the checks of ``bayes-cf data check`` over all of it."""
    from bayes_cf.data.quality import check_records

    checks = check_records(data)[1]
    return {"name": data.name, "hash": data_hash, "pairs": len(data), "dt": data.dt,
            "checks": {"steps": checks["steps"], "thresholds": checks["thresholds"], "checks": checks["checks"]}}


def collect(out, cells: list[Cell] | None = None, data: PairTable | None = None, protocol: Protocol | None = None,
            skipped: list | None = None, **extra) -> GridResult:
    """Gather the finished cells under ``out/cells`` into the grid's tables and ``grid.json``.

    With ``cells`` (and ``data``, ``protocol``) only those cells are collected; without, every cell
    folder is. Each cell's record and tables are checked as they are read (a damaged one is
    :class:`~bayes_cf.errors.DataError` naming the file); ``grid.json`` records this process's code identity
    (``code``) beside each cell's own ``depends_on``, and ``summary.md`` which code computed the cells.
    """
    from bayes_cf.experiment.identity import code_identity
    from bayes_cf.evaluation import calibration_summary, decomposition_table, markdown_table, summary_table
    from bayes_cf.evaluation.intervals import log_score_uncertainty, uncertainty

    out = Path(out)
    gf = GridFolder(out)
    data_hash = data.content_hash() if data is not None else None  # hashes the whole table: once
    if cells is not None:
        folders = [CellFolder(c.folder(out, data_hash, protocol)) for c in cells]
    else:
        folders = [cf for cf in gf.cell_folders() if cf.record.exists()]
    records, frames, cals, logs = [], [], [], []
    for cf in folders:
        f = cf.path
        rec = cf.read_record() or {"name": f.name, "status": "not run"}
        files.check_cell_record(rec, cf.record)
        rec["folder"] = str(f.relative_to(out)) if f.is_relative_to(out) else str(f)
        records.append(rec)
        if rec.get("status") == "done" and cf.scores.exists():
            frames.append(files.read_table(cf.scores, "cell's scores table", files.SCORES_COLUMNS))
            if cf.calibration.exists():
                cals.append(files.read_table(cf.calibration, "cell's calibration table", files.CALIBRATION_COLUMNS))
            if cf.log_scores.exists():
                logs.append(files.read_table(cf.log_scores, "cell's log scores", files.LOG_SCORE_COLUMNS))
    scores = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(
        columns=["model", "mean", "residual", "method", "pair", "start", "t0", "state", "metric", "value", "seed",
                 "inference", "cell"])
    atomic_write_parquet(gf.scores, scores)
    atomic_write_text(gf / gf.SCORES_CSV, scores.to_csv(index=False))
    summary = {}
    if len(scores):
        md = markdown_table(summary_table(scores, mark=("**", "**")))
        seeds = sorted(set(scores["seed"]))
        rule = ", ".join(sorted(scores["conditioning"].unique())) if "conditioning" in scores else "exact"
        note = (f"Cells: Gibbs / Matérn-5/2 / SE / white noise; mean over forecast starts, then over seeds "
                f"{seeds}{' (± their standard deviation)' if len(seeds) > 1 else ''}, with its standard error over "
                f"test pairs in parentheses; the best of a row in bold where its lead over the runner-up is outside "
                f"their paired 95 % interval over test pairs (a row without bold: the best is not distinguishable "
                f"from the runner-up). Lower is better. Residual conditioning: {rule}.")
        unc = uncertainty(scores)
        summary = unc["json"]
        atomic_write_parquet(gf.comparisons, unc["comparisons"])
        atomic_write_text(gf / gf.COMPARISONS_CSV, unc["comparisons"].to_csv(index=False))
        parts = [md, note, *unc["markdown"]]
        if logs:
            log_table = pd.concat(logs, ignore_index=True)
            atomic_write_parquet(gf.log_scores, log_table)
            lunc = log_score_uncertainty(log_table)
            summary["log_score"] = lunc["json"]["intervals"]
            parts += lunc["markdown"]
        parts.append(_code_line(records))
        oracle_note = (extra.get("oracle") or {}).get("note")
        if oracle_note:
            parts.append(oracle_note[0].upper() + oracle_note[1:] + ".")
        if cals:
            cal = pd.concat(cals, ignore_index=True)
            atomic_write_parquet(gf.calibration, cal)
            atomic_write_text(gf / gf.CALIBRATION_CSV, cal.to_csv(index=False))
            cs = calibration_summary(cal)
            cs = cs[cs["mode"] == "conditioned"] if "mode" in cs else cs
            parts += ["Calibration of the conditioned rollouts (nominal coverage 0.50 / 0.90, spread-skill ratio 1; "
                      "PIT uniformity p-values at the last and the middle step of the horizon):",
                      markdown_table(cs.set_index("model")[["method", "state", "cov50", "cov90", "ssr", "pit_p_last",
                                                            "pit_p_mid"]].round(3))]
        if "mode" in scores and scores["mode"].nunique() > 1:
            parts += ["Decomposition: CRPS with the residual off (the mean alone), unconditioned (no history) and "
                      "conditioned (the protocol):", markdown_table(decomposition_table(scores).round(3))]
        atomic_write_text(gf.summary_md, "\n\n".join(parts) + "\n")
    grid = {"cells": records, "skipped": skipped or [], "data": _data_record(data, data_hash) if data else None,
            "protocol": protocol.to_dict() if protocol else None, "provenance": provenance(),
            "code": code_identity(), "machine": machine(), **extra}
    atomic_write_json(gf.grid, grid)
    atomic_write_json(gf.summary, {"data": grid["data"], "protocol": grid["protocol"], **summary})
    return GridResult(out, scores, records, skipped or [])


def code_label(rec: dict) -> str:
    """Which code computed a cell, in a few words: ``bayes_cf <version> <source hash, 12 digits>``, and the git
    commit where it was recorded; ``not recorded`` for a cell that did not record it."""
    code = (rec.get("depends_on") or {}).get("code") if isinstance(rec.get("depends_on"), dict) else None
    if not isinstance(code, dict) or not code.get("sources"):
        return "not recorded"
    commit = str(code.get("git_commit") or "unknown")
    commit = "" if commit == "unknown" else f", commit {commit[:12]}{'-dirty' if commit.endswith('-dirty') else ''}"
    return f"bayes_cf {code.get('version')} sources {str(code['sources'])[:12]}{commit}"


def _code_line(records: list) -> str:
    labels = {}
    for r in records:
        if r.get("status") == "done":
            labels.setdefault(code_label(r), []).append(r.get("name"))
    if len(labels) <= 1:
        return f"Code: {next(iter(labels), 'no finished cells')}."
    return "Code (the cells were computed by different code): " + "; ".join(
        f"{label}: {', '.join(map(str, names))}" for label, names in labels.items()) + "."


def machine() -> dict:
    """What ran the grid: platform, processor, cores and memory (no paths, no user names)."""
    info = {"platform": platform.platform(), "machine": platform.machine(), "python": platform.python_version(),
            "cpus": os.cpu_count()}
    try:
        info["memory_gb"] = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError, AttributeError):
        pass
    return info
