"""Fitting: MAP training (resumable), and loading fitted models."""

from bayes_cf.fitting.map import FitResult, evaluate_nll, fit_map, fitted_parameters, load_fitted, segment_for

__all__ = ["FitResult", "evaluate_nll", "fit_map", "fitted_parameters", "load_fitted", "segment_for"]
