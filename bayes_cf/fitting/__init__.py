"""Fitting: MAP training (resumable), the Bayesian IDM by NUTS or SVI (one Pyro model, with the spec's priors),
and loading fitted models."""

from bayes_cf.fitting.bayes import BayesResult, compare_fits, fit_bayes, select_segments
from bayes_cf.fitting.map import FitResult, evaluate_nll, fit_map, fitted_parameters, load_fitted, segment_for
from bayes_cf.fitting.oracle import fit_oracle, oracle_spec
from bayes_cf.fitting.run import FittedRun, load_posterior, load_run

__all__ = ["BayesResult", "FitResult", "FittedRun", "compare_fits", "evaluate_nll", "fit_bayes",
           "fit_map", "fit_oracle", "fitted_parameters", "load_fitted", "load_posterior", "load_run", "oracle_spec",
           "segment_for", "select_segments"]

