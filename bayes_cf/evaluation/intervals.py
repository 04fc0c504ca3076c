"""Uncertainty of the scores over the independent units, the test pairs, and paired comparisons of models.

The starts of one pair share its driver, its leader and its residual, so they are not independent; the unit
of every interval here is the test pair. A model's score of a pair is the mean over the pair's forecast starts
(conditioned rollouts) and, with several seeds, over the seeds. A model's score is the mean over all its
starts, as the paper's Table 3 reports it: the pairs' scores weighted by their numbers of starts. Intervals
resample whole pairs with their weights (a cluster bootstrap), so a long pair counts as much as its starts
and its starts are never taken apart. With cross-validated grids each pair is a test pair of exactly one
fold, so pooling by pair pools the folds.

- :func:`pair_scores`: the per-pair table ``metric, state, model, method, mean, residual, pair, value``.
- :func:`score_intervals`: per model, state and metric the mean, its standard error (the cluster-robust
  standard error of a weighted mean over pairs), a 95 % percentile interval from a bootstrap over pairs,
  the number of pairs and, with several seeds, the standard deviation of the per-seed means.
- :func:`paired_comparisons`: for every two models scored on the same pairs, the mean difference ``A - B``,
  its paired bootstrap interval, a two-sided sign-flip randomisation p-value (exact over all sign patterns up
  to 16 pairs, 20,000 random patterns beyond) with Holm's adjustment within each state and metric, and the
  share of pairs on which A scores lower (wins; every metric here is lower-is-better).

Bootstraps and randomisations are seeded, so the same scores give the same intervals.
"""

from __future__ import annotations

import itertools

import numpy as np
import pandas as pd

__all__ = ["BOOTSTRAP", "LEVEL", "best_distinguishable", "holm", "interval_records", "model_label",
           "log_score_uncertainty", "paired_comparisons", "pair_scores", "score_intervals", "sign_flip_pvalue",
           "uncertainty"]

#: Bootstrap resamples of the pairs behind every interval.
BOOTSTRAP = 4000
#: The intervals' coverage.
LEVEL = 0.95
#: Up to this many pairs the sign-flip test enumerates every sign pattern; beyond, it draws this many.
EXACT_PAIRS = 16
RANDOM_FLIPS = 20000

KEYS = ["metric", "state", "model", "method", "mean", "residual"]


def _conditioned(scores: pd.DataFrame, metrics) -> pd.DataFrame:
    from bayes_cf.evaluation.protocol import METRICS, method_by_label

    df = scores
    if "mode" in df:
        df = df[df["mode"] == "conditioned"]
    df = df[df["metric"].isin(list(metrics or METRICS))]
    if "method" not in df:
        df = df.assign(method="map")
    df = method_by_label(df)
    if "seed" not in df:
        df = df.assign(seed=0)
    return df


def pair_scores(scores: pd.DataFrame, metrics=None) -> pd.DataFrame:
    """Each model's score per test pair: the mean over the pair's starts, then over seeds.

    Rows of the conditioned rollouts only (the protocol's); ``method`` is the inference spec's label where a
    grid recorded one. Columns ``metric, state, model, method, mean, residual, pair, value, starts, seeds``
    (``starts``: the pair's forecast starts per seed, its weight in a model's score; where the rows carry a
    ``weight`` column, the sum of their weights).
    """
    df = _conditioned(scores, metrics)
    if "weight" in df:  # rows that carry their own weight (the log score: one row per pair, its steps)
        w = df["weight"].fillna(1.0).astype(float)
        df = df.assign(_wv=df["value"] * w, _w=w)
        g = df.groupby(KEYS + ["pair", "seed"], observed=True)
        per_seed = pd.concat({"value": g["_wv"].sum() / g["_w"].sum(), "starts": g["_w"].sum()}, axis=1)
    else:
        g = df.groupby(KEYS + ["pair", "seed"], observed=True)["value"]
        per_seed = pd.concat({"value": g.mean(), "starts": g.size()}, axis=1)
    out = per_seed.groupby(level=KEYS + ["pair"], observed=True).agg(
        value=("value", "mean"), starts=("starts", "mean"), seeds=("value", "size"))
    return out.reset_index()


def _weighted_mean(x: np.ndarray, w: np.ndarray) -> float:
    return float((w * x).sum() / w.sum())


def _cluster_se(x: np.ndarray, w: np.ndarray) -> float:
    """The cluster-robust standard error of the weighted mean of the clusters' means ``x`` (weights ``w``)."""
    n = len(x)
    if n < 2:
        return float("nan")
    m = _weighted_mean(x, w)
    return float(np.sqrt(n / (n - 1) * np.square(w * (x - m)).sum()) / w.sum())


def _bootstrap_interval(x: np.ndarray, w: np.ndarray, rng: np.random.Generator, level: float,
                        draws: int) -> tuple[float, float]:
    """The ``level`` percentile interval of the weighted mean from ``draws`` resamples of whole clusters."""
    n = len(x)
    if n < 2 or draws < 1:
        return float("nan"), float("nan")
    idx = rng.integers(0, n, size=(draws, n))
    boot = (w[idx] * x[idx]).sum(1) / w[idx].sum(1)
    lo, hi = np.quantile(boot, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def _seed_for(*parts) -> np.random.Generator:
    """A generator for one model or comparison, from its labels: an interval does not move when other models
    join the table."""
    text = "\x1f".join(map(str, parts)).encode()
    return np.random.default_rng(list(text) or [0])


def score_intervals(scores: pd.DataFrame, metrics=None, level: float = LEVEL, draws: int = BOOTSTRAP) -> pd.DataFrame:
    """Per model, state and metric: ``value, se, ci_low, ci_high, n_pairs, seeds, seed_sd``.

    ``value`` is the mean over all starts (the per-pair scores weighted by their starts), ``se`` its
    cluster-robust standard error over pairs, ``ci_low``/``ci_high`` the ``level`` percentile interval from
    ``draws`` bootstrap resamples of whole pairs (NaN below two pairs, or with ``draws = 0``), ``seeds`` the number of seeds and
    ``seed_sd`` the standard deviation across seeds of the per-seed score (NaN with one seed).
    """
    df = _conditioned(scores, metrics)
    per = pair_scores(scores, metrics)
    cols = KEYS + ["value", "se", "ci_low", "ci_high", "n_pairs", "seeds", "seed_sd"]
    rows = []
    for key, g in per.groupby(KEYS, observed=True, sort=True):
        x, w = g["value"].to_numpy(float), g["starts"].to_numpy(float)
        lo, hi = _bootstrap_interval(x, w, _seed_for(*key), level, draws)
        rows.append((*key, _weighted_mean(x, w), _cluster_se(x, w), lo, hi, len(x)))
    out = pd.DataFrame(rows, columns=cols[:-2])
    per_seed = df.groupby(KEYS + ["seed"], observed=True)["value"].mean()
    spread = per_seed.groupby(level=KEYS, observed=True).agg(["count", "std"]).reset_index()
    spread.columns = KEYS + ["seeds", "seed_sd"]
    return out.merge(spread, on=KEYS, how="left")[cols]


def sign_flip_pvalue(diff: np.ndarray, weights: np.ndarray | None = None,
                     rng: np.random.Generator | None = None) -> float:
    """Two-sided randomisation p-value of the (weighted) mean of paired differences under no difference.

    Under the null each pair's difference is as likely to have either sign; the p-value is the share of sign
    patterns whose weighted mean is at least as far from zero as the observed one. Exact over all ``2**n``
    patterns for ``n <= 16`` pairs, from :data:`RANDOM_FLIPS` random patterns (with ``rng``) beyond, counting
    the observed pattern so that it is never zero.
    """
    d = np.asarray(diff, float)
    n = len(d)
    if n == 0:
        return float("nan")
    wd = d * (np.ones(n) if weights is None else np.asarray(weights, float))
    obs = abs(wd.sum())
    tol = 1e-9 * max(1.0, float(np.abs(wd).sum()))
    if n <= EXACT_PAIRS:
        signs = 1 - 2 * ((np.arange(2 ** n)[:, None] >> np.arange(n)) & 1)
        return float((np.abs(signs @ wd) >= obs - tol).mean())
    rng = rng if rng is not None else np.random.default_rng(0)
    signs = rng.choice([-1.0, 1.0], size=(RANDOM_FLIPS, n))
    return float(((np.abs(signs @ wd) >= obs - tol).sum() + 1) / (RANDOM_FLIPS + 1))


def holm(p: np.ndarray) -> np.ndarray:
    """Holm's step-down adjustment of a family of p-values (NaN entries are left out of the family)."""
    p = np.asarray(p, float)
    out = np.full_like(p, np.nan)
    ok = np.flatnonzero(~np.isnan(p))
    if not len(ok):
        return out
    order = ok[np.argsort(p[ok], kind="stable")]
    m = len(order)
    adj = np.maximum.accumulate(np.minimum(1.0, (m - np.arange(m)) * p[order]))
    out[order] = adj
    return out


def model_label(model: str, method: str, several_methods: bool) -> str:
    """A model's name in comparisons: its name in the scores, with the inference label where that name ran
    under several inference specs."""
    return f"{model} ({method})" if several_methods else str(model)


def _labels(frame: pd.DataFrame) -> list[str]:
    """:func:`model_label` of each row of a frame with ``model`` and ``method`` columns."""
    several = frame.groupby("model")["method"].nunique()
    return [model_label(m, meth, bool(several[m] > 1)) for m, meth in zip(frame["model"], frame["method"])]


def paired_comparisons(scores: pd.DataFrame, metrics=None, reference: str | None = None, level: float = LEVEL,
                       draws: int = BOOTSTRAP) -> pd.DataFrame:
    """Every two models scored on the same test pairs, compared pair by pair.

    One row per state, metric and two models ``a``, ``b``, each unordered pair once with the model of the
    lower score as ``a`` (with ``reference``, only the comparisons of that model, as ``a``, with each other): ``mean_a``, ``mean_b``,
    ``difference`` (the mean over the common pairs' starts of ``a - b``; negative: ``a`` better), ``se``, ``ci_low``,
    ``ci_high`` (the paired bootstrap interval), ``p_value`` (sign-flip randomisation), ``p_holm`` (Holm's
    adjustment within the state and metric), ``a_wins`` (the share of pairs where ``a`` scores lower),
    ``n_pairs`` and ``verdict`` (``a better``, ``b better`` or ``not distinguishable``: whether the interval
    holds zero).
    """
    per = pair_scores(scores, metrics)
    if per.empty:
        return pd.DataFrame(columns=["metric", "state", "a", "b", "mean_a", "mean_b", "difference", "se", "ci_low",
                                     "ci_high", "p_value", "p_holm", "a_wins", "n_pairs", "verdict"])
    per["label"] = _labels(per)
    labels = list(dict.fromkeys(per["label"]))
    if reference is not None and reference not in labels:
        from bayes_cf.errors import BayesCFError

        raise BayesCFError(f"reference model {reference!r} is not in the scores (models: {', '.join(labels)})")
    rows = []
    for (metric, state), g in per.groupby(["metric", "state"], sort=True):
        wide = g.pivot_table(index="pair", columns="label", values="value", aggfunc="mean")
        starts = g.pivot_table(index="pair", columns="label", values="starts", aggfunc="mean")
        order = g.groupby("label").apply(lambda h: _weighted_mean(h["value"].to_numpy(float),
                                                                  h["starts"].to_numpy(float)), include_groups=False)
        present = sorted((m for m in labels if m in wide), key=lambda m: (order[m], m))  # the better one as a
        pairs = ([(reference, m) for m in present if m != reference] if reference is not None
                 else list(itertools.combinations(present, 2)))
        family = []
        for a, b in pairs:
            if a not in wide or b not in wide:
                continue
            both = wide[[a, b]].dropna()
            d = (both[a] - both[b]).to_numpy(float)
            n = len(d)
            if n == 0:
                continue
            w = starts.loc[both.index, [a, b]].min(axis=1).to_numpy(float)  # the same starts for every model
            rng = _seed_for(metric, state, a, b)
            lo, hi = _bootstrap_interval(d, w, rng, level, draws)
            verdict = ("not distinguishable" if not (lo == lo) or lo <= 0 <= hi else
                       ("a better" if hi < 0 else "b better"))
            family.append({"metric": metric, "state": state, "a": a, "b": b, "mean_a": _weighted_mean(both[a].to_numpy(float), w),
                           "mean_b": _weighted_mean(both[b].to_numpy(float), w), "difference": _weighted_mean(d, w),
                           "se": _cluster_se(d, w), "ci_low": lo, "ci_high": hi,
                           "p_value": sign_flip_pvalue(d, w, rng),
                           "a_wins": float((d < 0).mean()), "n_pairs": n, "verdict": verdict})
        if family:
            adj = holm(np.array([r["p_value"] for r in family]))
            for r, q in zip(family, adj):
                r["p_holm"] = float(q)
            rows += family
    cols = ["metric", "state", "a", "b", "mean_a", "mean_b", "difference", "se", "ci_low", "ci_high", "p_value",
            "p_holm", "a_wins", "n_pairs", "verdict"]
    return pd.DataFrame(rows, columns=cols)


def best_distinguishable(per_pair: pd.DataFrame, level: float = LEVEL, draws: int = BOOTSTRAP) -> dict:
    """For each ``(metric, state)`` of a per-pair table (:func:`pair_scores`), whether the model with the lowest
    score leads the runner-up by more than the paired bootstrap interval of their difference.

    Returns ``{(metric, state): ((mean, method, residual), distinguishable)}`` for the best model; the
    runner-up is compared on the pairs both were scored on.
    """
    out = {}
    for (metric, state), g in per_pair.groupby(["metric", "state"], sort=True):
        keys = list(zip(g["mean"], g["method"], g["residual"]))
        names = {"\x1f".join(map(str, k)): k for k in keys}
        g = g.assign(key=["\x1f".join(map(str, k)) for k in keys])
        score = {k: _weighted_mean(h["value"].to_numpy(float), h["starts"].to_numpy(float))
                 for k, h in g.groupby("key")}
        ranked = sorted(score, key=lambda k: (score[k], k))
        best = ranked[0]
        if len(ranked) == 1:
            out[(metric, state)] = (names[best], True)
            continue
        second = ranked[1]
        wide = g.pivot_table(index="pair", columns="key", values="value", aggfunc="mean")[[best, second]].dropna()
        w = g.pivot_table(index="pair", columns="key", values="starts", aggfunc="mean").loc[
            wide.index, [best, second]].min(axis=1).to_numpy(float)
        d = (wide[best] - wide[second]).to_numpy(float)
        lo, hi = _bootstrap_interval(d, w, _seed_for(metric, state, best, second), level, draws)
        out[(metric, state)] = (names[best], bool(hi < 0))
    return out


def _family_best(iv: pd.DataFrame) -> dict:
    """The label of the model with the lowest score of each ``(metric, state)`` (``iv`` has ``label``)."""
    return {(r.metric, r.state): r.label
            for r in iv.sort_values(["value", "label"], kind="stable").drop_duplicates(["metric", "state"]).itertuples()}


def interval_records(iv: pd.DataFrame) -> list[dict]:
    """:func:`score_intervals` as JSON records: ``model, method, mean_model, residual, state, metric, mean, se,
    ci_low, ci_high, n_pairs, seeds, seed_sd`` (``mean`` is the score; NaN becomes null)."""
    df = iv.rename(columns={"mean": "mean_model"}).rename(columns={"value": "mean"})
    df = df[["model", "method", "mean_model", "residual", "state", "metric", "mean", "se", "ci_low", "ci_high",
             "n_pairs", "seeds", "seed_sd"]]
    return [{k: (None if isinstance(v, float) and v != v else v) for k, v in r.items()}
            for r in df.to_dict(orient="records")]


def uncertainty(scores: pd.DataFrame, digits: int = 3, shown=(("CRPS", "a"), ("CRPS", "v"), ("CRPS", "s")),
                compared=(("CRPS", "v"), ("CRPS", "s")), draws: int = BOOTSTRAP, metrics=None,
                what: str = "the mean over forecast starts") -> dict:
    """What every summary writes about its scores' uncertainty.

    Returns ``intervals`` (:func:`score_intervals`), ``comparisons`` (:func:`paired_comparisons`, every two
    models), ``json`` (the records and the method, for ``summary.json``), ``sections`` (``(text, table)``: the
    ``shown`` scores of every model with their intervals, and each ``compared`` score's best model against
    every other one) and ``markdown`` (the sections as Markdown).
    """
    from bayes_cf.evaluation.protocol import markdown_table

    iv = score_intervals(scores, metrics=metrics, draws=draws)
    comp = paired_comparisons(scores, metrics=metrics, draws=draws)
    method = {"unit": "test pair", "level": LEVEL, "bootstrap": draws,
              "score": "mean over forecast starts (pairs weighted by their starts), then over seeds",
              "interval": "percentile bootstrap over test pairs (whole pairs resampled)",
              "se": "cluster-robust standard error over test pairs",
              "test": "two-sided sign-flip randomisation test of the paired differences, Holm-adjusted within each "
                      "state and metric"}
    out = {"intervals": iv, "comparisons": comp,
           "json": {"uncertainty": method, "intervals": interval_records(iv), "comparisons": len(comp)}}
    if iv.empty:
        out["sections"], out["markdown"] = [], []
        return out
    iv = iv.assign(label=_labels(iv))
    f = f"{{:.{digits}f}}"
    table = {}
    for r in iv.itertuples():
        if (r.metric, r.state) in shown:
            ci = f" [{f.format(r.ci_low)}, {f.format(r.ci_high)}]" if r.ci_low == r.ci_low else ""
            table.setdefault(r.label, {})[f"{r.metric}({r.state})"] = f.format(r.value) + ci
            table[r.label]["test pairs"] = r.n_pairs
            if r.seeds > 1:
                table[r.label]["seeds (sd)"] = f"{r.seeds} ({f.format(r.seed_sd)})"
    wide = pd.DataFrame.from_dict(table, orient="index")
    wide = wide[[c for c in [f"{m}({st})" for m, st in shown] + ["test pairs", "seeds (sd)"] if c in wide]]
    first = f"{shown[1][0]}({shown[1][1]})" if len(shown) > 1 else None
    if first in wide:
        wide = wide.loc[sorted(wide.index, key=lambda m: float(str(wide.loc[m, first]).split(" ")[0])
                               if wide.loc[m, first] == wide.loc[m, first] else float("inf"))]
    wide.index.name = "model"
    n_pairs = sorted(set(iv["n_pairs"]))
    sections = [(f"Scores with their uncertainty: {what} and its 95 % interval from a bootstrap over test pairs "
                 f"({', '.join(map(str, n_pairs))} pairs; each pair resampled whole). Lower is better.",
                 wide.fillna("-"))]
    best = _family_best(iv)
    rows, family = [], {}
    for (metric, state) in compared:
        family[(metric, state)] = int(((comp["metric"] == metric) & (comp["state"] == state)).sum())
        top = best.get((metric, state))
        sel = comp[(comp["metric"] == metric) & (comp["state"] == state) & (comp["a"] == top)]
        for r in sel.itertuples():
            rows.append({"score": f"{metric}({state})", "best": r.a, "other": r.b,
                         "difference": f"{f.format(r.difference)} [{f.format(r.ci_low)}, {f.format(r.ci_high)}]"
                         if r.ci_low == r.ci_low else f.format(r.difference),
                         "p (Holm)": f"{r.p_holm:.3g}", "pairs won": f"{r.a_wins:.0%} of {r.n_pairs}",
                         "verdict": "best better" if r.verdict == "a better" else r.verdict})
    if rows:
        m = max(family.values())
        sections.append((f"Each score's best model against every other one, pair by pair: the mean difference (best "
                         f"minus other; negative: the best is lower) with its paired 95 % bootstrap interval, the "
                         f"sign-flip test's p-value Holm-adjusted for all {m} comparisons of two models on that score, "
                         f"and the share of test pairs the best wins. The verdict reads the unadjusted interval: "
                         f"\"not distinguishable\" where it holds zero. Every comparison of every score is in "
                         f"comparisons.csv.", pd.DataFrame(rows).set_index("score")))
    out["sections"] = sections
    out["markdown"] = [part for text, frame in sections for part in (text, markdown_table(frame))]
    return out


def log_score_uncertainty(logs: pd.DataFrame, draws: int = BOOTSTRAP) -> dict:
    """:func:`uncertainty` of the log scores (:func:`~bayes_cf.evaluation.log_score.log_scores`, with the grid's
    tags): per likelihood, every model's negative log density of the test record per step with its interval
    over pairs (each pair weighted by its steps), and the best of each likelihood against the others."""
    from bayes_cf.evaluation.log_score import LOG_SCORE, as_scores

    tidy = as_scores(logs)
    keys = tuple((LOG_SCORE, lik) for lik in sorted(set(tidy["state"])))
    out = uncertainty(tidy, shown=keys, compared=keys, draws=draws, metrics=[LOG_SCORE],
                      what="the log score (the negative log density of the test record per observed step under each "
                           "model's own fitted likelihood, columns NLL(likelihood): comparable only within one "
                           "likelihood)")
    return out
