"""The log score: each model's predictive log density of the test record under its own fitted likelihood.

A test pair is cut into the model's likelihood spans (``[segments]`` of its spec, as in training), and each
span's negative log density is the one the likelihood computes: the exact GP predictive of every step of the
span given the span's own past, with the mean model primed on the span's warm-up. The log score of a pair is
its negative log density per observed step (lower is better), so it is a proper score of the whole record,
not of a forecast summary. Models are comparable by it only under the same likelihood (the acceleration-only
one scores the accelerations, the multi-state one the accelerations, speeds and positions) and the same
span length, so the state of its rows is the likelihood's name (and the span's length where models differ in
it) and comparisons never cross them. Under Student-t noise (``noise_family = "student_t"``) the density is
the likelihood's collapsed variational bound (:mod:`bayes_cf.likelihoods.student_t`), a lower bound of the
exact one: its log score is an upper bound of its exact score, so a comparison it wins it wins by at least that.

For a Bayesian fit (``posterior`` given) the density of a pair is its posterior predictive density,
``log mean_s p(pair | theta_s)`` over ``draws`` posterior draws (pooled over chains, seeded), the expected log
predictive density of the test record, not the density at the posterior means; the ``density`` column says
which. PSIS-LOO of the training segments is the report's ArviZ section.
"""

from __future__ import annotations

import pandas as pd

from bayes_cf.data.table import PairTable

__all__ = ["LOG_SCORE", "as_scores", "log_scores"]

#: The metric name of the log score in the tidy tables.
LOG_SCORE = "NLL"


def log_scores(model, test: PairTable, method: str = "map", model_name: str | None = None, posterior=None,
               draws: int = 100, seed: int = 0) -> pd.DataFrame:
    """Per test pair: ``model, mean, residual, method, likelihood, pair, steps, value, span, density`` with
    ``value`` the negative log density of the pair's record per observed step, ``steps`` the observed steps (a
    pair too short for one span is left out), ``span`` the spans' length and ``density`` ``"point"`` (the
    model's own parameters) or ``"posterior predictive, N draws"`` (``posterior``: the fit's ArviZ
    ``InferenceData``; the model's parameters are restored afterwards). In the tidy form of the scores
    (:func:`as_scores`) it pools with them."""
    import copy
    import math

    from scipy.special import logsumexp

    from bayes_cf.fitting.bayes import set_parameters
    from bayes_cf.fitting.inference_data import NAMED, posterior_draws
    from bayes_cf.fitting.map import _batches_of, nll_total, segment_for

    thetas, density = [None], "point"
    if posterior is not None:
        got = posterior_draws(posterior, draws, seed, names=NAMED)
        thetas = [{k: float(v[i]) for k, v in got.items()} for i in range(draws)]
        density = f"posterior predictive, {draws} draws"
    saved = copy.deepcopy(model.state_dict())

    spec = model.spec
    need = spec.segments.warmup + spec.segments.min_span
    sizes = test.frame.groupby("pair_id", sort=False).size()
    rows = []
    for pid in test.pair_ids:
        if int(sizes[pid]) < need:   # shorter than the warm-up and one span
            continue
        groups = _batches_of(segment_for(spec, test.subset([pid])), model.dt)
        if not groups:
            continue
        lls, steps = [], 0
        for theta in thetas:
            if theta is not None:
                set_parameters(model, theta)
            total, steps = nll_total(model, groups)
            lls.append(-total)
        if posterior is not None:
            model.load_state_dict(saved)
        if steps:
            lpd = float(logsumexp(lls) - math.log(len(lls)))
            rows.append((model_name or spec.name, spec.mean, spec.residual, method, spec.likelihood, str(pid),
                         int(steps), -lpd / steps, int(spec.segments.length), density))
    return pd.DataFrame(rows, columns=["model", "mean", "residual", "method", "likelihood", "pair", "steps",
                                       "value", "span", "density"])


def as_scores(frame: pd.DataFrame) -> pd.DataFrame:
    """Log scores as rows of the tidy scores: metric ``NLL``, state the likelihood, one row per pair weighted
    by its steps (``weight``), so that :mod:`bayes_cf.evaluation.intervals` pools them by pair. Where the
    models cut the record into spans of different lengths (their densities condition on different pasts),
    the state also names the span (``multistate/256``), so that only models of one likelihood and one span
    length are compared."""
    state = frame["likelihood"].astype(str)
    if "span" in frame and frame["span"].nunique() > 1:
        state = state + "/" + frame["span"].astype(str)
    return frame.assign(metric=LOG_SCORE, state=state, mode="conditioned", start=0,
                        weight=frame["steps"].astype(float))
