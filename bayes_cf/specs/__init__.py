"""Model and inference specs: TOML files parsed into typed, frozen objects (never evaluated).

An experiment is a model spec x an inference spec x a dataset x a seed. Specs are data: every key is
declared here with its type and default, an unknown key, a wrong type or a missing required field is
a :class:`~bayes_cf.errors.SpecError` naming the file and the key, and a spec round-trips to a plain
dict (stored in checkpoints and reports).

The specs the project ships (the paper's twelve models, the MAP, closed-loop, NUTS and SVI inference
specs) are package data under ``bayes_cf/specs/models`` and ``bayes_cf/specs/inference``: wherever a spec
file is asked for, its name (``"idm-se"``, ``"nuts"``) finds the shipped one, and a path finds a file.
A spec composes: ``base = "<name or path>"`` starts from another spec (a relative path from the file's
folder) and the file's own keys replace the base's, table by table, so a variant is a few lines::

    base = "idm-se"              # the shipped IDM + SE
    residual = "matern52"        # what changes (name defaults to the file's stem)
    [residual_init]
    lengthscale = 2.0

A variant that changes ``mean`` starts its ``mean_options`` afresh (the base's belong to its own mean).

Model spec (``<mean>-<residual>.toml``)::

    name = "deepar-gibbs"        # required (a variant with a base: the file's stem by default)
    mean = "deepar"              # deepar | mlp | idm
    residual = "gibbs"           # gibbs | matern52 | se | white
    likelihood = "accel"         # accel (the paper's, and the default when omitted) | multistate (a, v, p:
                                 # the shipped IDM specs' choice, unbiased when the residual moves the follower)
    noise_family = "gaussian"    # gaussian (the default) | student_t (every observation noise term a Student-t
                                 # of [noise] nu degrees of freedom: robust to glitches in the record)

    [mean_options]               # keys depend on the mean (see MEAN_KEYS)
    [residual_init]              # lengthscale (s), sigma (m/s^2): starting values
    [noise]                      # sigma_0 (m/s^2); for multistate also sigma_v (m/s), sigma_p (m); for
                                 # student_t nu (degrees of freedom, fixed) and weight_iterations
    [segments]                   # length, warmup, min_span (steps); per_step: spans per MAP optimiser step
                                 # where the inference spec's batch_size is 0 (its default)
    [priors]                     # the Bayesian methods' priors, per parameter (v0, T, s0, a, b, lengthscale,
                                 # sigma, sigma_0, sigma_v, sigma_p): [median, log_sd] (log-normal), a number
                                 # (fixed at it, by every method), or {family = "lognormal" | "fixed", ...}
    [hyperpriors]                # tau_scale, lkj_concentration (the hierarchical IDM)

Inference spec (``map.toml``, ``map-closed-loop.toml``, ``nuts.toml``, ``svi.toml``)::

    method = "map"               # map | nuts | svi | oracle (the truth of a synthetic source)
    [map]                        # lr, physical_lr, weight_decay, clip_norm, max_epochs, patience, batch_size,
                                 # min_steps, objective (likelihood | closed_loop), rollout_*, selection
                                 # (crps | objective), selection_draws, selection_nll_weight (closed_loop),
                                 # lr_decay, lr_patience, min_lr_factor (learning rates that fall on plateaus),
                                 # shuffle_seed (the spans' order apart from the split's seed)
    [split]                      # n_test, min_test_duration, val_fraction, test_selection (random | longest),
                                 # train_fraction, folds, fold, group (pair | follower): cross-validation
    [nuts]                       # chains, warmup, draws, target_accept, max_tree_depth, jit, sampler, dense_mass
    [svi]                        # guide (normal | lowrank | multivariate_normal | delta), steps, lr, draws
    [bayes]                      # n_segments, segment_length, hierarchical, prior_predictive, ...
"""

from __future__ import annotations

import math
import re
import sys
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from bayes_cf.errors import SpecError

__all__ = ["DEFAULT_PRIORS", "DROPOUT_AT", "GAP_INPUTS", "HyperPriors", "IDM_MEANS", "INFERENCE_DIR", "InferenceSpec",
           "MEANS", "MODELS_DIR", "ModelSpec", "NAME_RULE", "NOISE_FAMILIES", "PRIOR_NAMES", "Prior", "RESIDUALS",
           "check_name", "load_inference_spec", "load_model_spec", "shipped_specs", "spec_path"]

MEANS = ("deepar", "mlp", "idm", "hybrid")
#: The means with the IDM's five parameters (``[priors]`` can fix them; the fit reports them).
IDM_MEANS = ("idm", "hybrid")
#: Integers above this in a spec are taken as typing errors (and would overflow torch's sizes).
MAX_INT = 10 ** 7
#: Keys whose -1 means "not set" (the only negative value they take).
SENTINEL_KEYS = ("map.shuffle_seed",)
#: Most worker processes a spec may ask for (as the command line's --workers).
MAX_WORKERS = 1024
#: Network sizes that must be at least 1 (a zero-size network fits nothing).
SIZE_KEYS = ("hidden", "layers", "head_hidden", "delay", "depth", "context_hidden")
#: The paper's residual kernels (the demo's grid); a spec may name any registered one
#: (:func:`bayes_cf.kernels.register_residual`).
RESIDUALS = ("gibbs", "matern52", "se", "white")
#: The networks' gap input: the gap itself standardised (the paper) or its log (:class:`bayes_cf.means.ContextScaler`).
GAP_INPUTS = ("linear", "log")
#: Where DeepAR's dropout acts: between stacked LSTM layers, or on the LSTM's output as well
#: (:class:`bayes_cf.means.DeepARMean`).
DROPOUT_AT = ("layers", "output")
LIKELIHOODS = ("accel", "multistate")
#: Observation noise families (:mod:`bayes_cf.likelihoods.student_t`).
NOISE_FAMILIES = ("gaussian", "student_t")
#: SVI guides: Pyro's mean-field, low-rank plus diagonal, full-rank Gaussian, and point-mass autoguides.
GUIDES = ("normal", "lowrank", "multivariate_normal", "delta")
#: ``oracle``: no fit, the truth of a synthetic source (:func:`bayes_cf.fitting.fit_oracle`).
METHODS = ("map", "nuts", "svi", "oracle")

#: Hyperparameters each mean accepts, with defaults (the paper's where it gives them).
MEAN_KEYS = {
    "deepar": {"hidden": 64, "layers": 1, "dropout": 0.1, "dropout_at": "layers", "head_hidden": 32,
               "gap_input": "linear"},
    "mlp": {"delay": 10, "hidden": 64, "depth": 2, "dropout": 0.0, "head_hidden": 32, "gap_input": "linear"},
    "idm": {"v0": 30.0, "T": 1.2, "s0": 2.0, "a": 1.0, "b": 1.5, "delta": 4.0, "context_hidden": 16,
            "scales": "network"},
    # the IDM plus an MLP correction bounded by correction_bound (m/s^2): bayes_cf/means/hybrid_mean.py
    "hybrid": {"v0": 30.0, "T": 1.2, "s0": 2.0, "a": 1.0, "b": 1.5, "delta": 4.0, "delay": 10, "hidden": 64,
               "depth": 2, "dropout": 0.1, "head_hidden": 32, "correction_bound": 1.0},
}


@dataclass(frozen=True)
class SegmentSpec:
    length: int = 256
    warmup: int = 10
    min_span: int = 10
    per_step: int = 1   # spans per MAP optimiser step unless the inference spec's batch_size sets it (1: the paper)


@dataclass(frozen=True)
class NoiseSpec:
    sigma_0: float = 0.1
    sigma_v: float = 0.05
    sigma_p: float = 0.05
    nu: float = 4.0                 # student_t: degrees of freedom (held fixed by every method)
    weight_iterations: int = 10     # student_t: closed-form updates of the noise weights per evaluation


@dataclass(frozen=True)
class ResidualInit:
    lengthscale: float = 1.0
    sigma: float = 0.3


#: The parameters a prior can be given (or fixed): the IDM's five, the residual's own scales, the noise terms.
PRIOR_NAMES = ("v0", "T", "s0", "a", "b", "lengthscale", "sigma", "sigma_0", "sigma_v", "sigma_p")
PRIOR_FAMILIES = ("lognormal", "fixed")


@dataclass(frozen=True)
class Prior:
    """One parameter's prior.

    ``lognormal``: ``theta = median * exp(log_sd * z)``, ``z ~ N(0, 1)`` (the sampler sees ``z``: a
    non-centred, round posterior). ``fixed``: no prior, the parameter is held at ``value`` by every method
    (MAP does not move it; NUTS and SVI do not sample it).
    """

    family: str = "lognormal"
    median: float = 1.0
    log_sd: float = 0.5
    value: float = 0.0

    @property
    def fixed(self) -> bool:
        return self.family == "fixed"

    def to_spec(self):
        """The TOML form: ``[median, log_sd]`` for a log-normal prior, the bare value for a fixed one."""
        return self.value if self.fixed else [self.median, self.log_sd]


#: Log-normal priors around literature values (Treiber and Kesting's IDM values for v0, T, s0, a, b; the
#: nugget, the residual's scales and the multi-state noise around what acceleration data from drones show):
#: name -> (median, log_sd).
DEFAULT_PRIORS = {"v0": (25.0, 0.4), "T": (1.2, 0.4), "s0": (2.0, 0.4), "a": (1.0, 0.5), "b": (1.5, 0.5),
                  "lengthscale": (1.0, 0.5), "sigma": (0.3, 0.5), "sigma_0": (0.1, 0.5),
                  "sigma_v": (0.05, 0.7), "sigma_p": (0.05, 0.7)}


@dataclass(frozen=True)
class HyperPriors:
    """The hierarchical IDM's hyperpriors: per-driver spread ``tau ~ HalfNormal(tau_scale)`` (on the
    standard-normal scale of each parameter) and an ``LKJCholesky(5, lkj_concentration)`` correlation."""

    tau_scale: float = 0.3
    lkj_concentration: float = 2.0


def default_priors() -> dict:
    return {k: Prior("lognormal", m, sd) for k, (m, sd) in DEFAULT_PRIORS.items()}


@dataclass(frozen=True)
class ModelSpec:
    """A mean model x a residual kernel x a likelihood, with hyperparameters."""

    name: str
    mean: str
    residual: str
    likelihood: str = "accel"
    noise_family: str = "gaussian"
    mean_options: dict = field(default_factory=dict)
    residual_init: ResidualInit = field(default_factory=ResidualInit)
    noise: NoiseSpec = field(default_factory=NoiseSpec)
    segments: SegmentSpec = field(default_factory=SegmentSpec)
    priors: dict = field(default_factory=default_priors)
    hyperpriors: HyperPriors = field(default_factory=HyperPriors)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["mean_options"] = dict(self.mean_options)
        d["priors"] = {k: p.to_spec() for k, p in self.priors.items()}
        return d

    def fixed(self) -> dict:
        """``name -> value`` of the parameters the spec fixes."""
        return {k: p.value for k, p in self.priors.items() if p.fixed}

    @classmethod
    def from_dict(cls, d: dict, origin: str = "spec") -> "ModelSpec":
        return _model_from_table(dict(d), origin)


@dataclass(frozen=True)
class MapSpec:
    lr: float = 1e-3
    physical_lr: float = 1e-2
    weight_decay: float = 1e-3
    clip_norm: float = 1.0
    max_epochs: int = 500
    patience: int = 20
    batch_size: int = 0      # spans per optimiser step for every model; 0: each model spec's [segments] per_step
    min_steps: int = 2000    # optimiser steps before early stopping may end a fit
    objective: str = "likelihood"  # likelihood (the paper: teacher-forced one-step) | closed_loop (plus free-running)
    rollout_weight: float = 1.0    # closed_loop: weight of the free-running term against the NLL per step
    rollout_horizon: float = 5.0   # closed_loop: seconds each free-running rollout drives
    rollout_every: float = 5.0     # closed_loop: seconds between rollout starts in a span
    rollout_v_scale: float = 1.0   # closed_loop: speed error (m/s) that counts one unit
    rollout_s_scale: float = 2.0   # closed_loop: gap error (m) that counts one unit
    rollout_residual: str = "draws"  # closed_loop: what drives the rollouts besides the mean: draws | zero
    rollout_dropout: bool = True     # closed_loop: the networks' dropout on while they drive the rollouts
    selection: str = "crps"  # closed_loop: early stopping watches the validation NLL plus rollout_weight x the
    #                          CRPS of free-running v and s over selection_draws residual draws (crps), or plus
    #                          the training term itself (objective)
    selection_draws: int = 8
    selection_nll_weight: float = 1.0  # closed_loop: the validation NLL's weight in that criterion (0: the
    #                                    rollouts' score alone)
    lr_decay: float = 1.0    # multiply every learning rate by this after lr_patience epochs without a better
    lr_patience: int = 5     # criterion (and again after each further lr_patience); 1.0: constant (the paper)
    min_lr_factor: float = 0.01  # the learning rates never fall below this share of their starting values
    shuffle_seed: int = -1   # seeds the order of the spans (and any draws of the objective); -1: the fit's seed,
    #                          which also draws the split, so a shuffle can change alone


@dataclass(frozen=True)
class SplitSpec:
    n_test: int = 30
    min_test_duration: float = 50.0
    val_fraction: float = 0.3
    test_selection: str = "random"   # random (the paper: a seeded draw among the long pairs) | longest
    train_fraction: float = 1.0      # share of the training pairs' driving time used (a learning curve's axis)
    folds: int = 0                   # cross-validation: K >= 2 folds of the pairs longer than min_test_duration,
    #                                  each tested once (0: the single split above)
    fold: int = 0                    # which fold this fit tests (0 .. folds - 1; the grid runs every one)
    group: str = "pair"              # what one fold keeps together: pair | follower (every pair of a driver)


@dataclass(frozen=True)
class NutsSpec:
    chains: int = 4
    warmup: int = 500
    draws: int = 500
    target_accept: float = 0.8
    max_tree_depth: int = 10
    jit: bool = False
    sampler: str = "lean"   # lean (NUTS in NumPy on the closed-form potential) | pyro (Pyro's NUTS tracing the model)
    dense_mass: bool = False  # adapt a dense mass matrix (needs long warm-up windows)
    workers: int = 1        # lean: processes running chains at once (the same draws as one after another)


@dataclass(frozen=True)
class SviSpec:
    guide: str = "multivariate_normal"   # normal (mean-field) | lowrank | multivariate_normal (full rank) | delta
    steps: int = 3000
    lr: float = 0.01
    draws: int = 1000


@dataclass(frozen=True)
class BayesSpec:
    n_segments: int = 0        # 0: every training segment of segment_length steps; N > 0: a seeded subsample
    segment_length: int = 50
    hierarchical: bool = False
    prior_predictive: bool = True
    posterior_predictive_draws: int = 100




@dataclass(frozen=True)
class InferenceSpec:
    """How to fit: the method and its settings, and how to split the data (the priors are the model's)."""

    method: str = "map"
    map: MapSpec = field(default_factory=MapSpec)
    split: SplitSpec = field(default_factory=SplitSpec)
    nuts: NutsSpec = field(default_factory=NutsSpec)
    svi: SviSpec = field(default_factory=SviSpec)
    bayes: BayesSpec = field(default_factory=BayesSpec)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict, origin: str = "spec") -> "InferenceSpec":
        return _inference_from_table(dict(d), origin)


# ---------------------------------------------------------------------- finding and reading
#: The shipped specs (package data).
MODELS_DIR = Path(__file__).resolve().parent / "models"
INFERENCE_DIR = Path(__file__).resolve().parent / "inference"
_DIRS = {"model": MODELS_DIR, "inference": INFERENCE_DIR}


def shipped_specs(kind: str) -> list[str]:
    """The names of the shipped ``"model"`` or ``"inference"`` specs."""
    return sorted(p.stem for p in _DIRS[kind].glob("*.toml"))


def spec_path(ref, kind: str, relative_to: Path | None = None) -> Path:
    """The file a spec reference names: a path (relative to ``relative_to`` when given), else a shipped
    spec's name (``"idm-se"``, ``"nuts"``)."""
    path = Path(ref)
    if relative_to is not None and not path.is_absolute():
        path = relative_to / path
    if path.is_file():
        return path
    name = str(ref)
    if "/" not in name and "\\" not in name:
        shipped = _DIRS[kind] / (name if name.endswith(".toml") else f"{name}.toml")
        if shipped.is_file():
            return shipped
    if path.is_dir():
        raise SpecError(path, f"is a folder, not a {kind} spec file")
    raise SpecError(ref, f"no such spec file, and no shipped {kind} spec of that name "
                         f"(shipped: {', '.join(shipped_specs(kind))})")


def _merge(base: dict, over: dict) -> dict:
    """``over``'s keys replace ``base``'s; a section (a table) merges key by key, and an entry of a section
    (a prior written as a table, say) is replaced whole."""
    out = dict(base)
    if "mean" in over and over["mean"] != base.get("mean"):
        out.pop("mean_options", None)  # the base's options belong to its own mean
    for k, v in over.items():
        out[k] = {**out[k], **v} if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _read(path, kind: str = "model", _chain: tuple = ()) -> tuple[dict, str]:
    path = Path(path)
    if not path.exists():
        raise SpecError(path, "no such spec file")
    try:
        table = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(path, f"not valid TOML: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(path, f"cannot read this spec file: {exc}") from None
    if "base" in table:
        base = table.pop("base")
        if not isinstance(base, str):
            raise SpecError(path, f"must be a spec name or path (a string), got {base!r}", key="base")
        try:
            base_path = spec_path(base, kind, relative_to=path.parent).resolve()
        except SpecError:
            raise SpecError(path, f"no spec file {base!r} beside this one and no shipped {kind} spec of that name "
                                  f"(shipped: {', '.join(shipped_specs(kind))})", key="base") from None
        if base_path in _chain or base_path == path.resolve():
            raise SpecError(path, f"the bases form a cycle through {base_path.name}", key="base")
        base_table, _ = _read(base_path, kind, _chain + (path.resolve(),))
        if kind == "model" and "name" not in table:
            table["name"] = path.stem
        table = _merge(base_table, table)
    return table, str(path)


#: A name that becomes part of a folder's name (a model spec's ``name``, an inference spec's label): a letter or
#: digit, then letters, digits, ``.``, ``_`` and ``-``; no ``..``; at most :data:`MAX_NAME` characters.
NAME_RULE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
MAX_NAME = 100


def check_name(name, origin, key: str = "name") -> str:
    """``name`` if it is a safe folder name by :data:`NAME_RULE`, else :class:`SpecError` naming ``origin``
    and ``key``."""
    if not isinstance(name, str) or not NAME_RULE.fullmatch(name) or ".." in name or len(name) > MAX_NAME:
        raise SpecError(origin, f"{name!r:.120} cannot name a folder: use at most {MAX_NAME} letters, digits, '.', "
                                "'_' and '-', starting with a letter or digit, without '..'", key=key)
    return name


def _typed(value, default, origin, key):
    want = type(default)
    if want is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if want is bool or isinstance(value, bool):
        ok = isinstance(value, bool) and want is bool
    else:
        ok = isinstance(value, want)
    if not ok:
        raise SpecError(origin, f"must be {want.__name__}, got {type(value).__name__} {value!r}", key=key)
    if isinstance(value, float) and not math.isfinite(value):
        raise SpecError(origin, f"must be a finite number, got {value!r}", key=key)
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value < 0 and not (
            key in SENTINEL_KEYS and value == -1):
        raise SpecError(origin, f"must not be negative, got {value!r}", key=key)
    if isinstance(value, int) and not isinstance(value, bool) and value > MAX_INT:
        raise SpecError(origin, f"must be at most {MAX_INT:,}, got {value!r}", key=key)
    return value


def _section(cls, table, origin, prefix):
    if table is None:
        return cls()
    if not isinstance(table, dict):
        raise SpecError(origin, "must be a table", key=prefix)
    known = {f.name: f for f in fields(cls)}
    out = {}
    for k, v in table.items():
        if k not in known:
            raise SpecError(origin, f"unknown key (known: {', '.join(known)})", key=f"{prefix}.{k}")
        out[k] = _typed(v, known[k].default, origin, f"{prefix}.{k}")
    return cls(**out)


def _choice(table, key, choices, origin, required=True, default=None):
    if key not in table:
        if required:
            raise SpecError(origin, "required field is missing", key=key)
        return default
    v = table[key]
    if not isinstance(v, str) or v not in choices:
        raise SpecError(origin, f"must be one of {', '.join(choices)}, got {v!r}", key=key)
    return v


def _model_from_table(t: dict, origin: str) -> ModelSpec:
    allowed = ("name", "mean", "residual", "likelihood", "noise_family", "mean_options", "residual_init", "noise",
               "segments", "priors", "hyperpriors")
    for k in t:
        if k not in allowed:
            raise SpecError(origin, f"unknown key (known: {', '.join(allowed)})", key=k)
    if "name" not in t:
        raise SpecError(origin, "required field is missing", key="name")
    if not isinstance(t["name"], str) or not t["name"]:
        raise SpecError(origin, "must be a non-empty string", key="name")
    check_name(t["name"], origin)
    mean = _choice(t, "mean", MEANS, origin)
    residual = _choice(t, "residual", _residual_names(), origin)
    likelihood = _choice(t, "likelihood", LIKELIHOODS, origin, required=False, default="accel")
    noise_family = _choice(t, "noise_family", NOISE_FAMILIES, origin, required=False, default="gaussian")
    opts_in = t.get("mean_options", {}) or {}
    if not isinstance(opts_in, dict):
        raise SpecError(origin, "must be a table", key="mean_options")
    defaults = MEAN_KEYS[mean]
    opts = dict(defaults)
    for k, v in opts_in.items():
        if k not in defaults:
            raise SpecError(origin, f"unknown key for the {mean} mean (known: {', '.join(defaults)})",
                            key=f"mean_options.{k}")
        opts[k] = _typed(v, defaults[k], origin, f"mean_options.{k}")
    if "gap_input" in opts:
        if opts["gap_input"] not in GAP_INPUTS:
            raise SpecError(origin, f"must be one of {', '.join(GAP_INPUTS)}, got {opts['gap_input']!r}",
                            key="mean_options.gap_input")
    if "dropout_at" in opts:
        if opts["dropout_at"] not in DROPOUT_AT:
            raise SpecError(origin, f"must be one of {', '.join(DROPOUT_AT)}, got {opts['dropout_at']!r}",
                            key="mean_options.dropout_at")
    if "dropout" in opts and not 0 <= opts["dropout"] < 1:
        raise SpecError(origin, f"must be in [0, 1), got {opts['dropout']}", key="mean_options.dropout")
    for k in SIZE_KEYS:
        if k in opts and not 1 <= opts[k] <= 100_000:
            raise SpecError(origin, f"must be between 1 and 100,000, got {opts[k]}", key=f"mean_options.{k}")
    if opts.get("scales", "network") != "network":
        from bayes_cf.dynamics.sources import GIBBS_FUNCTIONS

        if opts["scales"] not in GIBBS_FUNCTIONS or residual != "gibbs":
            raise SpecError(origin, f"must be 'network' or, with the Gibbs residual, a Gibbs truth "
                            f"({', '.join(GIBBS_FUNCTIONS)}), got {opts['scales']!r}", key="mean_options.scales")
    seg = _section(SegmentSpec, t.get("segments"), origin, "segments")
    if seg.length < 2 or seg.min_span < 2 or seg.min_span > seg.length:
        raise SpecError(origin, "need 2 <= min_span <= length", key="segments")
    if not 1 <= seg.per_step <= 100_000:
        raise SpecError(origin, f"must be between 1 and 100,000, got {seg.per_step}", key="segments.per_step")
    if mean in ("mlp", "hybrid") and seg.warmup < opts["delay"] - 1:
        raise SpecError(origin, f"the MLP's delay embedding of {opts['delay']} steps needs a warm-up of at least "
                        f"{opts['delay'] - 1}", key="segments.warmup")
    noise = _section(NoiseSpec, t.get("noise"), origin, "noise")
    init = _section(ResidualInit, t.get("residual_init"), origin, "residual_init")
    for key, v in (("noise.sigma_0", noise.sigma_0), ("residual_init.lengthscale", init.lengthscale),
                   ("residual_init.sigma", init.sigma)):
        if not v > 0:
            raise SpecError(origin, f"must be positive, got {v}", key=key)
    if not (math.isfinite(noise.nu) and noise.nu > 0):
        raise SpecError(origin, f"must be a positive number of degrees of freedom, got {noise.nu}", key="noise.nu")
    if not 1 <= noise.weight_iterations <= 1000:
        raise SpecError(origin, f"must be between 1 and 1000, got {noise.weight_iterations}",
                        key="noise.weight_iterations")
    if not opts.get("correction_bound", 1.0) > 0:
        raise SpecError(origin, f"must be positive, got {opts['correction_bound']}",
                        key="mean_options.correction_bound")
    if not opts.get("delta", 4.0) > 0:
        raise SpecError(origin, f"must be positive, got {opts['delta']}", key="mean_options.delta")
    priors = _priors(t.get("priors"), origin)
    _check_fixed(priors, mean, residual, likelihood, origin)
    hyper = _section(HyperPriors, t.get("hyperpriors"), origin, "hyperpriors")
    if not (hyper.tau_scale > 0 and hyper.lkj_concentration > 0):
        raise SpecError(origin, "tau_scale and lkj_concentration must be positive", key="hyperpriors")
    return ModelSpec(name=t["name"], mean=mean, residual=residual, likelihood=likelihood,
                     noise_family=noise_family, mean_options=opts,
                     residual_init=init, noise=noise, segments=seg, priors=priors,
                     hyperpriors=hyper)


def _residual_names() -> tuple:
    """The residuals a spec may name: the paper's four and any registered in this process. A kernel is
    registered by code that imports :mod:`bayes_cf.kernels` (:func:`~bayes_cf.kernels.register_residual`), so
    where it is not imported there is nothing to add, and checking a spec does not import torch."""
    registry = sys.modules.get("bayes_cf.kernels.residual")
    return tuple(sorted(set(RESIDUALS) | set(getattr(registry, "RESIDUALS", ()))))


def _check_fixed(priors: dict, mean: str, residual: str, likelihood: str, origin) -> None:
    """A parameter fixed by name must be one this model has."""
    if not any(p.fixed for p in priors.values()):
        return
    from bayes_cf.kernels import residual_class

    has = {"sigma_0"} | set(residual_class(residual).sampled_scales)
    if mean in IDM_MEANS:
        has |= {"v0", "T", "s0", "a", "b"}
    if likelihood == "multistate":
        has |= {"sigma_v", "sigma_p"}
    for k, p in priors.items():
        if p.fixed and k not in has:
            raise SpecError(origin, f"fixes a parameter this model does not have ({mean} mean, {residual} residual, "
                                    f"{likelihood} likelihood)", key=f"priors.{k}")


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _prior(v, origin, key) -> Prior:
    """A prior from its TOML form: ``[median, log_sd]`` (log-normal), a number (fixed), or a table with
    ``family`` (``lognormal`` with ``median``, ``log_sd``; ``fixed`` with ``value``)."""
    if _number(v):
        v = {"family": "fixed", "value": v}
    elif isinstance(v, (list, tuple)):
        if len(v) != 2 or not all(_number(x) for x in v):
            raise SpecError(origin, "must be [median, log_sd], a number (fixed) or a table with family", key=key)
        v = {"family": "lognormal", "median": v[0], "log_sd": v[1]}
    if not isinstance(v, dict):
        raise SpecError(origin, "must be [median, log_sd], a number (fixed) or a table with family", key=key)
    family = v.get("family", "lognormal")
    if family not in PRIOR_FAMILIES:
        raise SpecError(origin, f"must be one of {', '.join(PRIOR_FAMILIES)}, got {family!r}", key=f"{key}.family")
    want = ("value",) if family == "fixed" else ("median", "log_sd")
    for k in v:
        if k not in ("family",) + want:
            raise SpecError(origin, f"unknown key for a {family} prior (known: family, {', '.join(want)})",
                            key=f"{key}.{k}")
    for k in want:
        if k not in v:
            raise SpecError(origin, f"a {family} prior needs {k}", key=f"{key}.{k}")
        if not (_number(v[k]) and v[k] > 0):
            raise SpecError(origin, f"must be a positive number, got {v[k]!r}", key=f"{key}.{k}")
    if family == "fixed":
        return Prior("fixed", value=float(v["value"]))
    return Prior("lognormal", median=float(v["median"]), log_sd=float(v["log_sd"]))


def _priors(table, origin) -> dict:
    out = default_priors()
    if table is None:
        return out
    if not isinstance(table, dict):
        raise SpecError(origin, "must be a table", key="priors")
    for k, v in table.items():
        if k not in PRIOR_NAMES:
            raise SpecError(origin, f"unknown key (known: {', '.join(PRIOR_NAMES)})", key=f"priors.{k}")
        out[k] = _prior(v, origin, f"priors.{k}")
    return out


def _inference_from_table(t: dict, origin: str) -> InferenceSpec:
    if "priors" in t:
        raise SpecError(origin, "priors belong to the model: move this table to the model spec's [priors]",
                        key="priors")
    known = ("method", "map", "split", "nuts", "svi", "bayes")
    for k in t:
        if k not in known:
            raise SpecError(origin, f"unknown key (known: {', '.join(known)})", key=k)
    method = _choice(t, "method", METHODS, origin)
    spec = InferenceSpec(method=method, map=_section(MapSpec, t.get("map"), origin, "map"),
                         split=_section(SplitSpec, t.get("split"), origin, "split"),
                         nuts=_section(NutsSpec, t.get("nuts"), origin, "nuts"),
                         svi=_section(SviSpec, t.get("svi"), origin, "svi"),
                         bayes=_section(BayesSpec, t.get("bayes"), origin, "bayes"))
    if spec.svi.guide not in GUIDES:
        raise SpecError(origin, f"must be one of {', '.join(GUIDES)}", key="svi.guide")
    if spec.nuts.sampler not in ("lean", "pyro"):
        raise SpecError(origin, "must be one of lean, pyro", key="nuts.sampler")
    if not 1 <= spec.nuts.workers <= MAX_WORKERS:  # processes: the sampler also stays within the chains
        raise SpecError(origin, f"must be between 1 and {MAX_WORKERS:,}, got {spec.nuts.workers}", key="nuts.workers")
    if spec.nuts.chains < 1 or spec.nuts.draws < 1 or not 0 < spec.nuts.target_accept < 1:
        raise SpecError(origin, "chains and draws must be at least 1 and target_accept in (0, 1)", key="nuts")
    if spec.split.test_selection not in ("random", "longest"):
        raise SpecError(origin, "must be one of random, longest", key="split.test_selection")
    if not 0 < spec.split.train_fraction <= 1:
        raise SpecError(origin, "must be in (0, 1]", key="split.train_fraction")
    if not 0 <= spec.split.val_fraction < 1:
        raise SpecError(origin, "must be in [0, 1)", key="split.val_fraction")
    if spec.split.folds == 1 or spec.split.folds < 0:
        raise SpecError(origin, f"must be 0 (a single split) or at least 2, got {spec.split.folds}", key="split.folds")
    if spec.split.folds and not 0 <= spec.split.fold < spec.split.folds:
        raise SpecError(origin, f"must be in 0 .. {spec.split.folds - 1}, got {spec.split.fold}", key="split.fold")
    if spec.split.group not in ("pair", "follower"):
        raise SpecError(origin, f"must be one of pair, follower, got {spec.split.group!r}", key="split.group")
    if spec.map.objective not in ("likelihood", "closed_loop"):
        raise SpecError(origin, "must be one of likelihood, closed_loop", key="map.objective")
    if spec.map.rollout_residual not in ("zero", "draws"):
        raise SpecError(origin, "must be one of zero, draws", key="map.rollout_residual")
    if spec.map.selection not in ("crps", "objective"):
        raise SpecError(origin, "must be one of crps, objective", key="map.selection")
    if spec.map.selection_draws < 2:
        raise SpecError(origin, f"must be at least 2, got {spec.map.selection_draws}", key="map.selection_draws")
    for k in ("rollout_horizon", "rollout_every", "rollout_v_scale", "rollout_s_scale"):
        if not getattr(spec.map, k) > 0:
            raise SpecError(origin, f"must be positive, got {getattr(spec.map, k)}", key=f"map.{k}")
    if spec.map.max_epochs < 1 or spec.map.patience < 1 or spec.map.lr_patience < 1:
        raise SpecError(origin, "max_epochs, patience and lr_patience must be at least 1", key="map")
    if not 0 <= spec.map.batch_size <= 100_000:
        raise SpecError(origin, f"must be 0 (each model spec's [segments] per_step) or between 1 and 100,000, got "
                        f"{spec.map.batch_size}", key="map.batch_size")
    if not 0 < spec.map.lr_decay <= 1:
        raise SpecError(origin, f"must be in (0, 1], got {spec.map.lr_decay}", key="map.lr_decay")
    if not 0 < spec.map.min_lr_factor <= 1:
        raise SpecError(origin, f"must be in (0, 1], got {spec.map.min_lr_factor}", key="map.min_lr_factor")
    if not -1 <= spec.map.shuffle_seed <= MAX_INT:
        raise SpecError(origin, f"must be -1 (the fit's seed) or in [0, {MAX_INT:,}], got {spec.map.shuffle_seed}",
                        key="map.shuffle_seed")
    return spec


def load_model_spec(ref) -> ModelSpec:
    """Parse a model spec: a file, or a shipped spec's name (``"idm-se"``)."""
    table, origin = _read(spec_path(ref, "model"), "model")
    return _model_from_table(table, origin)


def load_inference_spec(ref) -> InferenceSpec:
    """Parse an inference spec: a file, or a shipped spec's name (``"map"``, ``"nuts"``)."""
    table, origin = _read(spec_path(ref, "inference"), "inference")
    return _inference_from_table(table, origin)
