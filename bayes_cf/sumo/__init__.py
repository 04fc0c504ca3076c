"""Fitted bayes_cf models inside Eclipse SUMO (the optional extra ``bayes_cf[sumo]``).

- :mod:`~bayes_cf.sumo.engine`: SUMO's bindings (libsumo in-process, or traci on a socket) and programs;
- :mod:`~bayes_cf.sumo.scenarios`: the ring road, the platoon and the on-ramp merge, built at run time;
- :mod:`~bayes_cf.sumo.controller`: :class:`ModelDrivers`, a fitted model driving a changing set of vehicles;
- :mod:`~bayes_cf.sumo.run`: :func:`run_scenario` and the measures of a run.

Nothing here imports SUMO until a run starts, so the package imports without the extra.
"""

from bayes_cf.sumo.controller import ModelDrivers
from bayes_cf.sumo.engine import ENGINES, SumoMissing, sumo_version
from bayes_cf.sumo.run import SumoRun, run_scenario
from bayes_cf.sumo.scenarios import MODEL_TYPE, SCENARIOS, SUMO_MODELS, Scenario, merge, platoon, ring

__all__ = ["ENGINES", "MODEL_TYPE", "ModelDrivers", "SCENARIOS", "SUMO_MODELS", "Scenario", "SumoMissing", "SumoRun",
           "merge", "platoon", "ring", "run_scenario", "sumo_version"]
