"""bayes_cf: a workbench for stochastic car-following models.

Follower acceleration is modelled as a mean model of the driving context (gap ``s``, closing speed
``dv = v - v_leader``, speed ``v``) plus a Gaussian-process residual over consecutive time steps plus
i.i.d. noise. Data flow, one subpackage per layer (imports only go down)::

    data -> dynamics -> kernels -> likelihoods -> means -> model -> fitting
         -> simulate -> evaluation -> experiment -> reporting -> api, demo -> cli

The public interface (``import bayes_cf as bcf``: ``bcf.load``, ``bcf.fit``, ``bcf.evaluate``,
``bcf.simulate_rollouts``, ``bcf.simulate_platoon``, ``bcf.load_run``, ``bcf.ablate``, ``bcf.report``, the spec
types and ``bcf.settings``; see :mod:`bayes_cf.api`) is imported on first use: ``import bayes_cf`` is cheap,
and Pyro, ArviZ, Dask and matplotlib are imported by the modules that bridge to them.
"""

__version__ = "0.1.0"

#: The public interface, imported on first use (``bayes_cf.NAME``): name -> module that defines it.
_LAZY = {
    "load": "bayes_cf.api", "fit": "bayes_cf.api", "evaluate": "bayes_cf.api", "simulate_rollouts": "bayes_cf.api",
    "simulate_platoon": "bayes_cf.api", "load_run": "bayes_cf.api", "ablate": "bayes_cf.api",
    "report": "bayes_cf.api", "Fit": "bayes_cf.api",
    "ModelSpec": "bayes_cf.specs", "InferenceSpec": "bayes_cf.specs", "load_model_spec": "bayes_cf.specs",
    "load_inference_spec": "bayes_cf.specs", "shipped_specs": "bayes_cf.specs",
    "PairTable": "bayes_cf.data", "Protocol": "bayes_cf.experiment",
    "BayesCFError": "bayes_cf.errors", "DataError": "bayes_cf.errors", "SpecError": "bayes_cf.errors",
}
_MODULES = ("settings",)   # submodules that are part of the interface: ``bcf.settings.simulation_jitter``

__all__ = ["__version__", *_LAZY, *_MODULES]


def __getattr__(name: str):
    import importlib

    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
    elif name in _MODULES:
        value = importlib.import_module(f"{__name__}.{name}")
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value   # later look-ups skip this function
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))

import warnings as _warnings

# Third-party notices that are not the user's business, silenced by their exact text (nothing is imported
# for it): ArviZ 0.23 announces its 1.0 refactor with a five-line FutureWarning on every fresh import.
# Every other warning, the user's own included, still shows.
_warnings.filterwarnings("ignore", message=r"\s*ArviZ is undergoing a major refactor", category=FutureWarning)
