"""MAP (maximum-likelihood with weight decay) training of a car-following model, resumable.

The paper's settings by default (``inference/map.toml``): Adam, learning rate 1e-3, weight decay 1e-3 on
the networks' weights (not on the IDM's physical parameters, the kernel's or the noise, which have their
own learning rate ``physical_lr``, 1e-2 by default, since the paper gives none), gradient-norm
clipping at 1, up to 500 epochs, early stopping on the validation NLL with the best parameters kept.
Each optimiser step scores a batch of spans of one length (:func:`spans_per_step`): the inference spec's
``batch_size`` when it sets one, otherwise the model spec's ``[segments] per_step``, which is 1, the paper's
unit of one span of 256 consecutive steps, for the IDM and 16 for the shipped networks (whose validation NLL
under the multi-state likelihood swings by up to a nat per step between epochs with one span per step;
docs/decisions/multistate-default.md). Early stopping cannot end a fit before ``min_steps`` optimiser steps;
the log records the steps of every epoch and in total, ``fit.json`` the spans per step and which spec set it.

``lr_decay < 1`` lowers every learning rate by that factor each time ``lr_patience`` epochs have passed
without a better criterion (a plateau schedule, as GluonTS's trainer and Keras's ``ReduceLROnPlateau``
have it), never below ``min_lr_factor`` of the starting rates; the paper keeps its rate constant, which is
the default (``lr_decay = 1``). Every epoch's record carries the networks' learning rate.

Early stopping watches the validation NLL per step; under the closed-loop objective it adds
``rollout_weight`` times, by default (``selection = "crps"``), the CRPS of the free-running speed and gap
over ``selection_draws`` residual draws per start (``val_crps`` in the record), a proper score of what a
simulation of the model gives, or (``selection = "objective"``) the training term itself (``val_rollout``);
``selection_nll_weight`` (1) weighs the validation NLL in that sum (0: the rollouts' score alone, as the
shipped ``map-closed-loop`` spec has it).
Measured on the IDM + Gibbs truth, the squared error of single draws preferred an early epoch whose
CRPS(v) and CRPS(s) on the test pairs were 5.6 % and 7.4 % above a later one's; the CRPS ranked the two as
the test pairs do (:mod:`bayes_cf.fitting.closed_loop`).

After the fit, :func:`~bayes_cf.model.diagnostics.mean_diagnostics` checks what the mean learned (its
teacher-forced explained variance and its response to the gap and closing speed) on the training and
validation pairs; ``fit.json`` keeps the figures, and a degenerate mean (nearly constant, or explaining
almost nothing) is a warning in ``fit.log``, on the console and in the report.

A checkpoint is written atomically after every epoch (parameters, optimiser state, RNG states, the best
parameters so far, the history, the specs, seed and data hash); a run that finds one for the same specs,
seed and data resumes from it and ends with exactly the parameters of a run that was never interrupted.
"""

from __future__ import annotations

import copy
import json
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import pyro
import torch

from bayes_cf.data.segments import Segments, segment
from bayes_cf.data.split import split_pairs
from bayes_cf.data.table import PairTable
from bayes_cf.errors import DataError, NumericalError, SpecError
from bayes_cf.fitting.closed_loop import closed_loop_loss, rollout_crps
from bayes_cf.fitting.data_checks import describe, kinematics_check
from bayes_cf.model import CarFollowingModel, to_batch
from bayes_cf.model.car_following import nugget_treatment
from bayes_cf.model.diagnostics import mean_diagnostics
from bayes_cf.provenance import atomic_torch_save, atomic_write_json, provenance
from bayes_cf.runfolder import FIT_FORMAT, RunFolder
from bayes_cf.specs import IDM_MEANS, InferenceSpec, ModelSpec

__all__ = ["FitResult", "fit_map", "guard_run_folder", "load_fitted", "save_fitted", "segment_for", "spans_per_step"]
FORMAT = 1
#: Seed of the residual draws of the closed-loop term on the validation pairs (the same draws every epoch)
VALIDATION_DRAWS_SEED = 0


@dataclass
class FitResult:
    """What :func:`fit_map` returns."""

    model: CarFollowingModel
    history: list
    best_epoch: int
    stopped: str
    split: dict
    data_hash: str
    seed: int
    out_dir: Path | None = None
    segments: dict = field(default_factory=dict)
    mean_diagnostics: dict = field(default_factory=dict)
    data_checks: dict = field(default_factory=dict)
    noise: dict = field(default_factory=dict)


def split_for(inference_spec: InferenceSpec, data: PairTable, seed: int):
    """The train/validation/test split an inference spec's ``[split]`` makes of ``data`` with ``seed``."""
    sp = inference_spec.split
    return split_pairs(data, n_test=sp.n_test, min_test_duration=sp.min_test_duration, val_fraction=sp.val_fraction,
                       seed=seed, test_selection=sp.test_selection, train_fraction=sp.train_fraction,
                       folds=sp.folds, fold=sp.fold, group=sp.group)


def short_test_note(inference_spec: InferenceSpec, split) -> str | None:
    """What to say when a single split asked for more test pairs than the data has long enough (all of them
    are then the test set and nothing is drawn); ``None`` when it got them, or under cross-validation."""
    sp = inference_spec.split
    if sp.folds or sp.n_test <= 0 or len(split.test) >= sp.n_test:
        return None
    return (f"[split] n_test = {sp.n_test}, but only {len(split.test)} pairs last longer than "
            f"{sp.min_test_duration:g} s: all of them are the test set and none is drawn (set n_test lower, or "
            f"cross-validate with folds = K)")


def segment_for(spec: ModelSpec, table: PairTable) -> Segments:
    """The training segments a model spec asks for (power-of-two tails, so short pairs batch well)."""
    s = spec.segments
    return segment(table, length=s.length, warmup=s.warmup, min_span=s.min_span, lengths="pow2")


def _batches_of(segs: Segments, dt: float):
    return [to_batch(b, dt) for b in segs.batches]


def _plan(groups, batch_size: int, gen: torch.Generator):
    """A shuffled list of (group, index) batches covering every segment once."""
    plan = []
    for gi, g in enumerate(groups):
        perm = torch.randperm(g.n_segments, generator=gen)
        plan += [(gi, perm[i:i + batch_size]) for i in range(0, g.n_segments, batch_size)]
    order = torch.randperm(len(plan), generator=gen)
    return [plan[i] for i in order]


def _score(model: CarFollowingModel, batch) -> tuple[torch.Tensor, int]:
    """``(-log p, steps)`` of a batch through the Pyro model."""
    tr = pyro.poutine.trace(model.model).get_trace(batch, obs=True)
    return -tr.log_prob_sum(), model.n_observed_steps(batch)


def _eval_batches(model: CarFollowingModel, groups, batch_size: int):
    """Every segment of ``groups`` in batches of ``batch_size``, in eval mode without gradients (the model's
    mode is restored afterwards)."""
    was = model.training
    model.eval()
    try:
        with torch.no_grad():
            for g in groups:
                for i in range(0, g.n_segments, batch_size):
                    yield g[i:i + batch_size]
    finally:
        model.train(was)


def nll_total(model: CarFollowingModel, groups, batch_size: int = 256) -> tuple[float, int]:
    """``(-log p, observed steps)`` summed over all segments of ``groups`` (eval mode, no gradients)."""
    total, steps = 0.0, 0
    for b in _eval_batches(model, groups, batch_size):
        nll, n = _score(model, b)
        total += float(nll)
        steps += n
    return total, steps


def evaluate_nll(model: CarFollowingModel, groups, batch_size: int = 256) -> float:
    """NLL per observed step over all segments (eval mode, no gradients)."""
    total, steps = nll_total(model, groups, batch_size)
    return total / max(steps, 1)


def _rollout_steps(ms, dt: float) -> tuple[int, int]:
    """The closed-loop rollouts' horizon and the steps between their starts, from seconds."""
    return max(1, round(ms.rollout_horizon / dt)), max(1, round(ms.rollout_every / dt))


def _rollout_term(model: CarFollowingModel, batch, ms, dt: float, gen: torch.Generator | None = None):
    """The closed-loop objective's free-running term of a batch (``None`` if off or no span is long enough);
    residual draws, where the spec asks for them, come from ``gen``."""
    if ms.objective != "closed_loop":
        return None
    horizon, every = _rollout_steps(ms, dt)
    return closed_loop_loss(model, batch, horizon=horizon, every=every, v_scale=ms.rollout_v_scale,
                            s_scale=ms.rollout_s_scale, residual=ms.rollout_residual, generator=gen,
                            dropout=ms.rollout_dropout)


def evaluate_rollout(model: CarFollowingModel, groups, ms, dt: float, batch_size: int = 256) -> float | None:
    """The free-running term averaged over the segments long enough for a rollout (eval mode)."""
    if ms.objective != "closed_loop":
        return None
    total, count = 0.0, 0
    gen = torch.Generator().manual_seed(VALIDATION_DRAWS_SEED)  # the same residual draws every epoch
    for b in _eval_batches(model, groups, batch_size):
        term = _rollout_term(model, b, ms, dt, gen)
        if term is not None:
            total += float(term) * b.n_segments
            count += b.n_segments
    return total / count if count else None


def evaluate_rollout_crps(model: CarFollowingModel, groups, ms, dt: float, batch_size: int = 256) -> float | None:
    """``CRPS(v) / c_v + CRPS(s) / c_s`` of free-running rollouts per simulated step, ``selection_draws`` residual
    draws per start (eval mode; :func:`~bayes_cf.fitting.closed_loop.rollout_crps`), or ``None``."""
    if ms.objective != "closed_loop":
        return None
    total, count = 0.0, 0
    gen = torch.Generator().manual_seed(VALIDATION_DRAWS_SEED)  # the same residual draws every epoch
    for b in _eval_batches(model, groups, batch_size):
        got = rollout_crps(model, b, *_rollout_steps(ms, dt), draws=ms.selection_draws,
                           v_scale=ms.rollout_v_scale, s_scale=ms.rollout_s_scale, generator=gen)
        if got is not None:
            total += got[0]
            count += got[1]
    return total / count if count else None


def _normalisation_rows(groups) -> torch.Tensor:
    return torch.cat([g.context.reshape(-1, 3) for g in groups])


def _identity(model_spec, inference_spec, seed: int, data_hash: str) -> dict:
    """What a checkpoint must match to be resumed: the specs, the seed and the data."""
    return {"model_spec": model_spec.to_dict(), "inference_spec": inference_spec.to_dict(), "seed": seed,
            "data_hash": data_hash}


def _check_resume(ck: dict, identity: dict, path):
    for key, want in identity.items():
        if ck.get(key) != want:
            raise SpecError(path, f"this checkpoint was made with a different {key.replace('_', ' ')}; "
                            "use another output folder, or --overwrite to replace it", key=key)


def guard_run_folder(out_dir, model_spec: ModelSpec, inference_spec: InferenceSpec, seed: int, data: PairTable,
                     overwrite: bool = False, data_hash: str | None = None) -> None:
    """Refuse to write a fit into a folder holding another fit's finished result (other specs, seed or data)
    or a checkpoint of another fit, unless ``overwrite``; with it, remove the old outputs first."""
    from bayes_cf.runfolder import check_identity, clear, torch_load

    out_dir = Path(out_dir)
    data_hash = data_hash or data.content_hash()
    want = {"model_spec": model_spec.to_dict(), "inference_spec": inference_spec.to_dict(), "seed": seed}
    run = RunFolder(out_dir)
    other = check_identity(out_dir, RunFolder.FIT, want, overwrite, "fit")
    if not other and run.fit.exists():
        from bayes_cf.runfolder import read_json

        if (read_json(run.fit, "fit record").get("data") or {}).get("hash") != data_hash:
            if not overwrite:
                from bayes_cf.runfolder import OverwriteError

                raise OverwriteError(f"{out_dir}: holds a finished fit made with different data; use another "
                                     "output folder, or --overwrite to replace it")
            other = True
    ck = run.checkpoint
    if not other and ck.exists() and inference_spec.method == "map":
        blob = torch_load(ck, "checkpoint", required=("model_spec", "inference_spec", "seed", "data_hash"))
        try:
            _check_resume(blob, _identity(model_spec, inference_spec, seed, data_hash), ck)
        except SpecError:
            if not overwrite:
                raise
            other = True
    if other:
        clear(out_dir, RunFolder.OUTPUTS)


def fit_map(model_spec: ModelSpec, inference_spec: InferenceSpec, data: PairTable, out_dir=None, seed: int = 0,
            max_epochs: int | None = None, quiet: bool = False, resume: bool = True, callback=None,
            overwrite: bool = False, lock: bool = True) -> FitResult:
    """Fit a model by MAP.

    The run folder is locked while the fit writes it (a second writer gets
    :class:`~bayes_cf.runfolder.FolderBusyError`; ``lock=False`` when the caller holds a lock above it, as a
    grid does); a folder holding a finished result of another fit is refused unless ``overwrite``.

    Parameters
    ----------
    model_spec, inference_spec : specs
    data : PairTable
        The whole table; it is split by pair with ``inference_spec.split`` and ``seed``.
    out_dir : path, optional
        Where checkpoints, the fitted model, ``fit.json`` and ``fit.log`` go (nothing is written without).
    seed : int
        Seeds the split, the initial weights, dropout and the batch order.
    max_epochs : int, optional
        Overrides the spec's ``max_epochs``.
    quiet : bool
        No progress output.
    resume : bool
        Resume from ``out_dir``'s checkpoint when it matches.
    callback : callable, optional
        Called as ``callback(epoch, record)`` after each epoch's checkpoint is written.
    overwrite : bool
        Replace another fit's finished result in ``out_dir`` (its outputs are removed first).
    lock : bool
        Hold ``out_dir``'s lock while writing.
    """
    data_hash = data.content_hash()  # once: it reads the whole table
    args = (model_spec, inference_spec, data, out_dir, seed, max_epochs, quiet, resume, callback, data_hash)
    if out_dir is None:
        return _fit_map(*args)
    from bayes_cf.runfolder import ensure_folder, locked

    if not lock:
        ensure_folder(out_dir)
        guard_run_folder(out_dir, model_spec, inference_spec, seed, data, overwrite, data_hash)
        return _fit_map(*args)
    with locked(out_dir, "run folder"):
        guard_run_folder(out_dir, model_spec, inference_spec, seed, data, overwrite, data_hash)
        return _fit_map(*args)


@dataclass
class _TrainState:
    """Where a MAP fit stands after an epoch: what a checkpoint stores beside the model and optimiser."""

    best_state: dict
    history: list = field(default_factory=list)
    best_val: float = float("inf")
    best_epoch: int = 0
    bad: int = 0          # epochs since the best
    epoch: int = 0
    opt_steps: int = 0
    lr_scale: float = 1.0  # the learning rates' share of their starting values (lr_decay)

    def stopped_early(self, ms) -> bool:
        """Patience used up, and the networks have had their minimum of optimiser steps."""
        return self.bad >= ms.patience and self.opt_steps >= ms.min_steps

    def judge(self, criterion: float, model: CarFollowingModel) -> None:
        """Keep the parameters of the best epoch so far."""
        if criterion < self.best_val:
            self.best_val, self.best_epoch, self.bad = criterion, self.epoch, 0
            self.best_state = copy.deepcopy(model.state_dict())
        else:
            self.bad += 1

    def decay(self, ms, opt) -> None:
        """Lower the learning rates after every ``lr_patience`` epochs without a better criterion."""
        if ms.lr_decay >= 1 or self.bad == 0 or self.bad % ms.lr_patience:
            return
        self.lr_scale = max(self.lr_scale * ms.lr_decay, ms.min_lr_factor)
        for group, lr in zip(opt.param_groups, _start_lrs(ms)):
            group["lr"] = lr * self.lr_scale

    def checkpoint(self, model, opt, gen, identity: dict) -> dict:
        return {"format": FORMAT, "epoch": self.epoch, "model": model.state_dict(), "optimizer": opt.state_dict(),
                "best_state": self.best_state, "best_val": self.best_val, "best_epoch": self.best_epoch,
                "bad_epochs": self.bad, "history": self.history, "torch_rng": torch.get_rng_state(),
                "shuffle_rng": gen.get_state(), "optimizer_steps": self.opt_steps, "lr_scale": self.lr_scale,
                **identity}


def _start_lrs(ms) -> tuple[float, float]:
    """The starting learning rates of the optimiser's two groups: the networks', the physical parameters'."""
    return ms.lr, ms.physical_lr


def spans_per_step(model_spec: ModelSpec, map_spec) -> tuple[int, str]:
    """Spans per optimiser step and the spec that set them: the inference spec's ``[map] batch_size`` when
    it is not 0 (one setting for every model of a grid), otherwise the model spec's ``[segments] per_step``."""
    if map_spec.batch_size:
        return map_spec.batch_size, "inference spec"
    return model_spec.segments.per_step, "model spec"


def _settings(inference_spec: InferenceSpec, max_epochs):
    if inference_spec.method != "map":
        raise SpecError("inference spec", f"fit_map needs method = 'map', got {inference_spec.method!r}",
                        key="method")
    ms = inference_spec.map
    max_epochs = ms.max_epochs if max_epochs is None else int(max_epochs)
    if max_epochs < 1:
        raise SpecError("--max-epochs", f"must be at least 1, got {max_epochs}")
    return ms, max_epochs


def _training_batches(model_spec: ModelSpec, split, dt: float):
    """The training segments, their batches, and the validation batches (the training ones when the data
    has too few pairs for a validation set: early stopping then watches the training NLL)."""
    train_segs = segment_for(model_spec, split.train)
    train = _batches_of(train_segs, dt)
    val = _batches_of(segment_for(model_spec, split.val), dt) if len(split.val) else []
    return train_segs, train, val or train


def _model_and_optimiser(model_spec: ModelSpec, ms, train, dt: float):
    """A fresh model scaled to the training contexts, and Adam with weight decay on the networks only."""
    model = CarFollowingModel(model_spec, dt)
    model.mean.scaler.fit(_normalisation_rows(train))
    return model, optimiser_for(model, ms)


def optimiser_for(model: CarFollowingModel, ms) -> torch.optim.Adam:
    """Adam over ``model``'s two parameter groups: the networks' (with weight decay) and the physical ones."""
    nets, physical = _start_lrs(ms)
    groups = [{"params": model.network_parameters(), "weight_decay": ms.weight_decay, "lr": nets},
              {"params": model.physical_parameters(), "weight_decay": 0.0, "lr": physical}]
    return torch.optim.Adam(groups, lr=nets)


def _resume(ck_path: Path, model, opt, gen, identity: dict, log) -> _TrainState:
    """Load a matching checkpoint into the model, the optimiser and the RNGs; the state it was saved in."""
    from bayes_cf.runfolder import torch_load

    ck = torch_load(ck_path, "checkpoint", required=("format", "model", "optimizer", "epoch", "history", "best_state",
                                                      "optimizer_steps", "lr_scale"))
    if ck["format"] != FORMAT:
        raise DataError(ck_path, f"this checkpoint was written by another version of bayes_cf (format {ck['format']!r}; "
                                 f"this one reads format {FORMAT}); remove it to start the fit afresh")
    _check_resume(ck, identity, ck_path)
    try:
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        torch.set_rng_state(ck["torch_rng"])
        gen.set_state(ck["shuffle_rng"])
    except (RuntimeError, TypeError, ValueError, KeyError) as exc:
        raise DataError(ck_path, "this checkpoint does not match the model (saved by another version of "
                                 f"bayes_cf, or damaged: {str(exc).splitlines()[0][:100]}); remove it to "
                                 "start the fit afresh, or use another output folder") from None
    history = list(ck["history"])
    state = _TrainState(best_state=ck["best_state"], history=history, best_val=ck["best_val"],
                        best_epoch=ck["best_epoch"], bad=ck["bad_epochs"], epoch=ck["epoch"],
                        opt_steps=int(ck["optimizer_steps"]), lr_scale=float(ck["lr_scale"]))
    _log(log, f"resumed from {ck_path} after epoch {state.epoch}")
    return state


def _train_epoch(model, opt, train, ms, gen, dt: float, name: str, epoch: int) -> dict:
    """One pass over the training batches in a seeded order: one optimiser step per batch."""
    model.train()
    total, steps, n_opt, roll_total, roll_n = 0.0, 0, 0, 0.0, 0
    for gi, idx in _plan(train, ms.batch_size, gen):
        batch = train[gi][idx]
        opt.zero_grad(set_to_none=True)
        nll, n = _score(model, batch)
        loss = nll / n
        term = _rollout_term(model, batch, ms, dt, gen)
        if term is not None:
            loss = loss + ms.rollout_weight * term
            roll_total += term.detach().item()
            roll_n += 1
        if not torch.isfinite(loss):
            raise NumericalError(f"{name}: the loss became {loss.item()} in epoch {epoch + 1}")
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), ms.clip_norm)
        opt.step()
        n_opt += 1
        total += nll.item()
        steps += n
    return {"train_nll": total / steps, "steps": steps, "optimizer_steps": n_opt,
            "train_rollout": roll_total / roll_n if roll_n else None}


def _epoch(model, opt, train, val, ms, gen, dt: float, name: str, state: _TrainState) -> dict:
    """Train one epoch, validate, keep the best parameters; the epoch's record (also appended to the history)."""
    t0 = time.perf_counter()
    trained = _train_epoch(model, opt, train, ms, gen, dt, name, state.epoch)
    state.epoch += 1
    state.opt_steps += trained["optimizer_steps"]
    val_nll = evaluate_nll(model, val)
    val_roll = evaluate_rollout(model, val, ms, dt)
    val_crps = evaluate_rollout_crps(model, val, ms, dt) if ms.selection == "crps" else None
    watched = val_crps if ms.selection == "crps" else val_roll
    criterion = ((ms.selection_nll_weight * val_nll + ms.rollout_weight * watched) if watched is not None
                 else val_nll)
    lr = opt.param_groups[0]["lr"]  # the rate this epoch trained with
    state.judge(criterion, model)
    state.decay(ms, opt)
    record = {"epoch": state.epoch, "train_nll": trained["train_nll"], "val_nll": val_nll,
              "seconds": time.perf_counter() - t0, "steps": trained["steps"],
              "optimizer_steps": trained["optimizer_steps"], "optimizer_steps_total": state.opt_steps, "lr": lr}
    if ms.objective == "closed_loop":
        record.update(train_rollout=trained["train_rollout"], val_rollout=val_roll, val_crps=val_crps,
                      val_objective=criterion)
    state.history.append(record)
    return record


def _check_mean(model, split, name: str, run: RunFolder | None, quiet: bool) -> dict:
    """The fitted mean's diagnostics on the training (and validation) pairs; a degenerate one is a warning in
    the log and on the console."""
    diag = {"train": mean_diagnostics(model, split.train)}
    if len(split.val):
        diag["validation"] = mean_diagnostics(model, split.val)
    judged = diag.get("validation", diag["train"])
    if judged.get("degenerate"):
        line = (f"warning: {name}: the fitted mean is degenerate on the "
                f"{'validation' if 'validation' in diag else 'training'} pairs: {judged['reason']}")
        if run is not None:
            with open(run.log, "a") as fh:
                _log(fh, line)
        if not quiet:
            print(f"[fit] {line}", file=sys.stderr, flush=True)
    return diag


def _check_records(model_spec, train, log, quiet: bool) -> dict | None:
    """The multi-state likelihood's check of the training records: a warning in the log and on the console
    when nothing bounds it (MAP's early stopping keeps the noise terms finite; its optimum does not exist)."""
    found = kinematics_check(model_spec, train)
    if found is not None and not found["held"]:
        _warn(log, f"warning: {model_spec.name}: {train.name}: {describe(found)}", quiet)
    return found


def _warn(log, line: str, quiet: bool) -> None:
    """A warning line in the fit's log and, unless quiet, on the console."""
    _log(log, line)
    if not quiet:
        print(f"[fit] {line}", file=sys.stderr, flush=True)


def _check_glitches(model_spec, train, log, quiet: bool) -> dict | None:
    """Under the multi-state likelihood, the training records' speed and position steps that miss their
    kinematics by more than :data:`~bayes_cf.data.quality.THRESHOLDS` (``bayes-cf data check``); with Gaussian
    noise, a warning when there are any: each costs the likelihood hundreds of nats once its noise is small."""
    if model_spec.likelihood != "multistate" or not len(train):
        return None
    from bayes_cf.data.quality import THRESHOLDS, check_records

    checks = check_records(train)[1]["checks"]
    found = {k: checks[k]["steps"] for k in ("speed_step", "position_step")}
    if model_spec.noise_family == "gaussian" and any(found.values()):
        line = (f"warning: {model_spec.name}: {train.name}: {found['speed_step']} speed and {found['position_step']} "
                f"position steps of the training pairs miss their kinematics by more than "
                f"{THRESHOLDS['speed_tol']:g} m/s or {THRESHOLDS['position_tol']:g} m (bayes-cf data check); under "
                f"Gaussian noise they rule the likelihood: noise_family = \"student_t\" is robust to them")
        _warn(log, line, quiet)
    return found


def _fit_map(model_spec, inference_spec, data, out_dir, seed, max_epochs, quiet, resume, callback,
             data_hash) -> FitResult:
    ms, max_epochs = _settings(inference_spec, max_epochs)
    per_step, per_step_from = spans_per_step(model_spec, ms)
    ms = replace(ms, batch_size=per_step)
    run = RunFolder(Path(out_dir)) if out_dir is not None else None
    split = split_for(inference_spec, data, seed)
    train_segs, train, val = _training_batches(model_spec, split, data.dt)
    torch.manual_seed(seed)
    model, opt = _model_and_optimiser(model_spec, ms, train, data.dt)
    gen = torch.Generator().manual_seed(seed if ms.shuffle_seed < 0 else ms.shuffle_seed)
    identity = _identity(model_spec, inference_spec, seed, data_hash)
    state = _TrainState(best_state=copy.deepcopy(model.state_dict()))
    log = None
    if run is not None:
        run.path.mkdir(parents=True, exist_ok=True)
        log = open(run.log, "a")
    checks = {"kinematics": _check_records(model_spec, split.train, log, quiet),
              "glitches": _check_glitches(model_spec, split.train, log, quiet)}
    short = short_test_note(inference_spec, split)
    if short:
        _log(log, f"warning: {model_spec.name}: {data.name}: {short}")
        if not quiet:
            print(f"[fit] warning: {model_spec.name}: {data.name}: {short}", file=sys.stderr, flush=True)
        checks["test_set"] = short
    progress = None
    try:
        if run is not None and run.checkpoint.exists() and resume:
            state = _resume(run.checkpoint, model, opt, gen, identity, log)
        progress = _progress(max_epochs, state.epoch, quiet, model_spec.name)
        while state.epoch < max_epochs and not state.stopped_early(ms):
            record = _epoch(model, opt, train, val, ms, gen, data.dt, model_spec.name, state)
            if run is not None:
                atomic_torch_save(run.checkpoint, state.checkpoint(model, opt, gen, {**identity, "dt": data.dt}))
            _log(log, json.dumps(record))
            progress(state.epoch, record)
            if callback is not None:
                callback(state.epoch, record)
    finally:
        if progress is not None:
            progress(None, None)
        if log:
            log.close()
    model.load_state_dict(state.best_state)
    model.eval()
    result = FitResult(model=model, history=state.history, best_epoch=state.best_epoch,
                       stopped="early stopping" if state.stopped_early(ms) else "max epochs", split=split.ids(),
                       data_hash=data_hash, seed=seed, out_dir=run.path if run is not None else None,
                       segments={"train_segments": train_segs.n_segments, "train_steps": train_segs.n_steps,
                                 "dropped": train_segs.dropped, "batch_size": ms.batch_size,
                                 "batch_size_from": per_step_from,
                                 "optimizer_steps": state.opt_steps},
                       mean_diagnostics=_check_mean(model, split, model_spec.name, run, quiet),
                       data_checks=checks, noise=noise_summary(model, train))
    if run is not None:
        save_fitted(result, run.path, inference_spec, data)
    return result


#: A noise weight below this marks a step the Student-t likelihood treats as a glitch (its noise variance
#: ten times the scale's).
GLITCH_WEIGHT = 0.1


def noise_summary(model: CarFollowingModel, groups, batch_size: int = 256) -> dict:
    """The observation noise a fit used: its family, and for Student-t noise its degrees of freedom and, per
    likelihood row (``a``; ``v``, ``p`` under the multi-state likelihood), the share of the steps of ``groups``
    whose noise weight is below :data:`GLITCH_WEIGHT` and the median weight."""
    spec = model.spec
    out = {"family": spec.noise_family}
    if spec.noise_family != "student_t":
        return out
    rows = ("a", "v", "p") if spec.likelihood == "multistate" else ("a",)
    weights = [[] for _ in rows]
    for b in _eval_batches(model, groups, batch_size):
        w = model.distribution(b).weights(model.observations(b, spec.likelihood))
        for i in range(len(rows)):
            weights[i].append(w[..., i, :].reshape(-1))
    out.update(nu=float(spec.noise.nu), threshold=GLITCH_WEIGHT)
    for name, ws in zip(rows, weights):
        if ws:
            w = torch.cat(ws)
            out[name] = {"downweighted": float((w < GLITCH_WEIGHT).double().mean()), "median": float(w.median()),
                         "steps": int(w.numel())}
    return out


def _log(fh, line: str) -> None:
    if fh:
        fh.write(line + "\n")
        fh.flush()


def _progress(total: int, start: int, quiet: bool, name: str):
    """An epoch progress bar on a terminal; nothing when quiet or not a terminal."""
    if quiet or not sys.stderr.isatty():
        return lambda epoch, record: None
    from tqdm import tqdm

    bar = tqdm(total=total, initial=start, desc=f"fit {name}", unit="epoch", leave=False, file=sys.stderr)

    def update(epoch, record):
        if epoch is None:
            bar.close()
            return
        bar.update(1)
        bar.set_postfix(train=f"{record['train_nll']:.3f}", val=f"{record['val_nll']:.3f}",
                        s=f"{record['seconds']:.1f}")

    return update


def save_fitted(result: FitResult, out_dir, inference_spec: InferenceSpec, data: PairTable) -> None:
    """Write ``model.pt`` (loadable with ``weights_only=True``) and ``fit.json`` atomically."""
    out_dir = Path(out_dir)
    m = result.model
    atomic_torch_save(RunFolder(out_dir).model, {
        "format": FORMAT, "model_spec": m.spec.to_dict(), "inference_spec": inference_spec.to_dict(), "dt": m.dt,
        "state": m.state_dict(), "data_hash": result.data_hash, "seed": result.seed, "best_epoch": result.best_epoch})
    atomic_write_json(RunFolder(out_dir).fit, {
        "format": FIT_FORMAT, "model_spec": m.spec.to_dict(), "inference_spec": inference_spec.to_dict(),
        "seed": result.seed,
        "data": {"name": data.name, "hash": result.data_hash, "dt": data.dt, "pairs": len(data)},
        "split": result.split, "segments": result.segments, "best_epoch": result.best_epoch,
        "stopped": result.stopped, "history": result.history, "parameters": fitted_parameters(m),
        "nugget": nugget_treatment(m.spec), "mean_diagnostics": result.mean_diagnostics,
        "data_checks": result.data_checks, "noise": result.noise,
        "provenance": provenance()})


def fitted_parameters(model: CarFollowingModel) -> dict:
    """The interpretable parameters of a fitted model (IDM, kernel, noise), as floats."""
    with torch.no_grad():
        return _fitted_parameters(model)


def _fitted_parameters(model: CarFollowingModel) -> dict:
    out = {"sigma_0": float(model.sigma_0)}
    if model.spec.likelihood == "multistate":
        out["sigma_v"], out["sigma_p"] = (float(x) for x in model.noise_std[1:])
    if model.spec.mean in IDM_MEANS:
        out.update({k: float(v) for k, v in model.mean.params().items()})
    if not model.mean.uses_scales:
        out.update(model.residual.own_scales())
    return out


def load_fitted(path, spec: ModelSpec | None = None, record: dict | None = None) -> CarFollowingModel:
    """Load a fitted model from a run folder or a ``model.pt`` (with ``weights_only=True``).

    Raises :class:`~bayes_cf.errors.SpecError` when ``spec`` is given and differs from the saved one, and
    :class:`~bayes_cf.errors.DataError` when ``record`` (the run's ``fit.json``) is given and the model file
    is of another fit (:func:`check_model_record`).
    """
    path = Path(path)
    if path.is_dir():
        path = RunFolder(path).model
    if not path.exists():
        raise DataError(path, "no fitted model here (model.pt)")
    from bayes_cf.runfolder import torch_load

    blob = torch_load(path, "fitted model", required=("model_spec", "dt", "state"))
    if not isinstance(blob["model_spec"], dict):
        raise DataError(path, "this fitted model is not bayes_cf's (its model_spec is not a table); refit")
    if blob.get("format") != FORMAT:
        raise DataError(path, f"this fitted model was written by another version of bayes_cf (format "
                              f"{blob.get('format')!r}; this one reads format {FORMAT}); refit into a new folder")
    if record is not None:
        check_model_record(blob, record, path)
    saved = ModelSpec.from_dict(blob["model_spec"], str(path))
    if spec is not None and spec.to_dict() != saved.to_dict():
        diff = [k for k in spec.to_dict() if spec.to_dict()[k] != saved.to_dict().get(k)]
        raise SpecError(path, f"the model was fitted with a different spec ({', '.join(diff)} differ)", key=diff[0])
    model = CarFollowingModel(saved, blob["dt"])
    try:
        model.load_state_dict(blob["state"])
    except (RuntimeError, TypeError, AttributeError) as exc:
        raise DataError(path, "this fitted model's parameters do not match its spec (saved by another version of "
                              f"bayes_cf, or damaged: {str(exc).splitlines()[0][:100]}); refit into a new folder") from None
    model.eval()
    return model


def _plain(obj):
    """``obj`` as it reads back from JSON (tuples as lists), so a model file's specs compare with fit.json's."""
    import json

    return json.loads(json.dumps(obj, default=str))


def check_model_record(blob: dict, record: dict, path) -> None:
    """Refuse (:class:`~bayes_cf.errors.DataError`) a model file whose fit is not the one ``record``
    (``fit.json``) describes.

    Compared: the model spec, the inference spec, the seed, the data hash, the step, and the best epoch
    where ``record`` gives one.
    """
    data = record.get("data") or {}
    pairs = [("model spec", _plain(blob["model_spec"]), record.get("model_spec")),
             ("inference spec", _plain(blob.get("inference_spec")), record.get("inference_spec")),
             ("seed", blob.get("seed"), record.get("seed")),
             ("data", blob.get("data_hash"), data.get("hash"))]
    if "best_epoch" in record:
        pairs.append(("best epoch", blob["best_epoch"], record.get("best_epoch")))
    differ = [what for what, mine, theirs in pairs if mine != theirs]
    try:
        if abs(float(blob["dt"]) - float(data.get("dt"))) > 1e-9:
            differ.append("step")
    except (TypeError, ValueError):
        differ.append("step")
    if differ:
        name = blob["model_spec"].get("name", "?") if isinstance(blob["model_spec"], dict) else "?"
        raise DataError(path, f"this fitted model ({name!r}) is of another fit than {RunFolder.FIT} describes (its "
                              f"{', '.join(differ)} differ{'s' if len(differ) == 1 else ''}): put back this "
                              "run's model.pt, or refit into a new folder")
