"""bayes_cf: a workbench for stochastic car-following models.

Follower acceleration is modelled as a mean model of the driving context (gap ``s``, closing speed
``dv = v - v_leader``, speed ``v``) plus a Gaussian-process residual over consecutive time steps plus
i.i.d. noise. Data flow, one subpackage per layer (imports only go down)::

    data -> dynamics -> kernels -> likelihoods -> means -> model -> fitting
         -> simulate -> evaluate -> experiment -> report -> cli

Nothing heavy is imported here: ``import bayes_cf`` is cheap, and Pyro, ArviZ, Dask and matplotlib are
imported by the modules that bridge to them.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]

import warnings as _warnings

# Third-party notices that are not the user's business, silenced by their exact text (nothing is imported
# for it): ArviZ 0.23 announces its 1.0 refactor with a five-line FutureWarning on every fresh import.
# Every other warning, the user's own included, still shows.
_warnings.filterwarnings("ignore", message=r"\s*ArviZ is undergoing a major refactor", category=FutureWarning)
