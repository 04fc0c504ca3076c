"""Car-following dynamics: the Intelligent Driver Model, the state update, and synthetic truth."""

from bayes_cf.dynamics.idm import IDM_DELTA, IDMParams, equilibrium_gap, idm_acceleration, idm_partials
from bayes_cf.dynamics.state import integrate_step
from bayes_cf.dynamics.synthetic import Residual, simulate_truth

__all__ = ["IDM_DELTA", "IDMParams", "Residual", "equilibrium_gap", "idm_acceleration", "idm_partials",
           "integrate_step", "simulate_truth"]
