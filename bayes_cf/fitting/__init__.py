"""Fitting: MAP training (resumable), the Bayesian IDM by NUTS or SVI, and loading fitted models."""

from bayes_cf.fitting.bayes import (BayesianIDM, BayesResult, compare_fits, fit_bayes, prior_predictive_check,
                                    select_segments)
from bayes_cf.fitting.map import FitResult, evaluate_nll, fit_map, fitted_parameters, load_fitted, segment_for
from bayes_cf.fitting.oracle import fit_oracle, oracle_spec

__all__ = ["BayesResult", "BayesianIDM", "FitResult", "compare_fits", "prior_predictive_check", "evaluate_nll", "fit", "fit_bayes", "fit_map", "fit_oracle", "oracle_spec",
           "fitted_parameters", "load_fitted", "segment_for", "select_segments"]


def fit(model_spec, inference_spec, data, out_dir=None, seed: int = 0, quiet: bool = False, **kwargs):
    """Fit by the inference spec's method: :func:`fit_map`, :func:`fit_bayes` for NUTS and SVI, or
    :func:`fit_oracle` (``method = "oracle"``: the truth of a synthetic table; ``model_spec`` is not used)."""
    if inference_spec.method == "oracle":
        return fit_oracle(inference_spec, data, out_dir=out_dir, seed=seed, quiet=quiet, **kwargs)
    if inference_spec.method == "map":
        return fit_map(model_spec, inference_spec, data, out_dir=out_dir, seed=seed, quiet=quiet, **kwargs)
    return fit_bayes(model_spec, inference_spec, data, out_dir=out_dir, seed=seed, quiet=quiet)
