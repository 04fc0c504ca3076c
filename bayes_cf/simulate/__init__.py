"""Simulation: GP-conditioned rolling rollouts of recorded pairs, and platoons."""

from bayes_cf.simulate.platoon import Platoon, TrapezoidLeader, simulate_platoon
from bayes_cf.simulate.rollout import (FIRST_START, RESIDUAL_MODES, STATES, Rollouts, default_history, forecast_starts,
                                       simulate_rollouts)

__all__ = ["FIRST_START", "Platoon", "RESIDUAL_MODES", "Rollouts", "STATES", "TrapezoidLeader", "default_history", "forecast_starts",
           "simulate_platoon", "simulate_rollouts"]
