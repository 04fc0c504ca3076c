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
