"""Fitting: MAP training (resumable), the Bayesian IDM by NUTS or SVI, and loading fitted models."""

from bayes_cf.fitting.bayes import (BayesianIDM, BayesResult, compare_fits, fit_bayes, prior_predictive_check,
                                    select_segments)
from bayes_cf.fitting.map import FitResult, evaluate_nll, fit_map, fitted_parameters, load_fitted, segment_for

__all__ = ["BayesResult", "BayesianIDM", "FitResult", "compare_fits", "prior_predictive_check", "evaluate_nll", "fit", "fit_bayes", "fit_map",
           "fitted_parameters", "load_fitted", "segment_for", "select_segments"]


def fit(model_spec, inference_spec, data, out_dir=None, seed: int = 0, quiet: bool = False, **kwargs):
    """Fit by the inference spec's method: :func:`fit_map`, or :func:`fit_bayes` for NUTS and SVI."""
    if inference_spec.method == "map":
        return fit_map(model_spec, inference_spec, data, out_dir=out_dir, seed=seed, quiet=quiet, **kwargs)
    return fit_bayes(model_spec, inference_spec, data, out_dir=out_dir, seed=seed, quiet=quiet)
