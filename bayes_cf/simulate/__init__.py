"""Simulation: GP-conditioned rolling rollouts of recorded pairs, and platoons, with closed-loop physics
(bounded acceleration, no passing through the leader)."""

from bayes_cf.simulate.physics import PhysicalLimits
from bayes_cf.simulate.platoon import Platoon, TrapezoidLeader, default_leader, simulate_platoon
from bayes_cf.simulate.prior_predictive import prior_predictive_check
from bayes_cf.simulate.rollout import (FIRST_START, RESIDUAL_MODES, STATES, Rollouts, default_history, forecast_starts,
                                       simulate_rollouts)

__all__ = ["FIRST_START", "PhysicalLimits", "Platoon", "RESIDUAL_MODES", "Rollouts", "STATES", "TrapezoidLeader",
           "default_history", "default_leader", "forecast_starts", "prior_predictive_check", "simulate_platoon",
           "simulate_rollouts"]
