"""Uncertainty of the scores over the independent units, the test pairs, and paired comparisons of models.

The starts of one pair share its driver, its leader and its residual, so they are not independent; the unit
of every interval here is the test pair. A model's score is the summary table's: per seed the mean over all
its starts (as the paper's Table 3 reports it, so the pairs count by their numbers of starts), then the mean
over seeds. Intervals resample whole pairs with their starts (a cluster bootstrap), so a pair's starts are
never taken apart, and the standard error is the estimator's linearisation over pairs, which also holds when
the seeds drew different test pairs. With cross-validated grids each pair is a test pair of exactly one fold,
so pooling by pair pools the folds.

- :func:`pair_scores`: the per-pair table ``metric, state, model, method, mean, residual, pair, value``.
- :func:`score_intervals`: per model, state and metric the score, its cluster-robust standard error, a 95 %
  percentile interval from a bootstrap over pairs, the number of pairs and, with several seeds, the standard
  deviation of the per-seed scores.
- :func:`paired_comparisons`: for every two models, on the pairs both were scored on, the difference ``a -
  b`` (the better of the two there as ``a``), its paired bootstrap interval, a two-sided sign-flip
  randomisation p-value (exact over all sign patterns up to 16 pairs, 20,000 random patterns beyond) with
  Holm's adjustment within each state and metric, and the share of pairs on which ``a`` scores lower (wins;
  every metric here is lower-is-better).
- :func:`best_distinguishable`: the best of each set of test pairs several models share (models on other
  pairs are ranked apart), and whether it leads its runner-up beyond their paired interval.

Bootstraps and randomisations are seeded by the models' labels, so the same scores give the same intervals.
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


def _cells(scores: pd.DataFrame, metrics) -> pd.DataFrame:
    """Per model key, pair and seed: ``total`` (the sum of the values over the pair's starts, or of value x
    weight where the rows carry a ``weight``) and ``weight`` (the starts, or the weights)."""
    df = _conditioned(scores, metrics)
    w = df["weight"].fillna(1.0).astype(float) if "weight" in df else pd.Series(1.0, index=df.index)
    df = df.assign(_total=df["value"].astype(float) * w, _weight=w)
    g = df.groupby(KEYS + ["pair", "seed"], observed=True)
    return pd.concat({"total": g["_total"].sum(), "weight": g["_weight"].sum()}, axis=1).reset_index()


def pair_scores(scores: pd.DataFrame, metrics=None) -> pd.DataFrame:
    """Each model's score per test pair: the mean over the pair's starts, then over the seeds that tested it.

    Rows of the conditioned rollouts only (the protocol's); ``method`` is the inference spec's label where a
    grid recorded one. Columns ``metric, state, model, method, mean, residual, pair, value, starts, seeds``
    (``starts``: the pair's forecast starts per seed that tested it; where the rows carry a ``weight``
    column, the sum of their weights).
    """
    cells = _cells(scores, metrics)
    cells["value"] = cells["total"] / cells["weight"]
    out = cells.groupby(KEYS + ["pair"], observed=True).agg(value=("value", "mean"), starts=("weight", "mean"),
                                                            seeds=("value", "size"))
    return out.reset_index()


class _Dense:
    """Cells (``pair, seed, total, weight``) as dense ``pairs x seeds`` arrays over the sorted pairs and seeds
    they hold: ``T`` (totals), ``W`` (weights), both zero where a seed did not test a pair, and ``M`` (tested)."""

    def __init__(self, cells: pd.DataFrame, pairs=None, seeds=None):
        if pairs is None:
            pc, pairs = pd.factorize(cells["pair"], sort=True)
            sc, seeds = pd.factorize(cells["seed"], sort=True)
        else:
            pc, sc = pairs.get_indexer(cells["pair"]), seeds.get_indexer(cells["seed"])
        self.pairs, self.seeds = pairs, seeds
        shape = (len(pairs), len(seeds))
        self.T, self.W, self.M = np.zeros(shape), np.zeros(shape), np.zeros(shape, bool)
        np.add.at(self.T, (pc, sc), cells["total"].to_numpy(float))
        np.add.at(self.W, (pc, sc), cells["weight"].to_numpy(float))
        self.M[pc, sc] = True


def _estimate(T: np.ndarray, W: np.ndarray) -> float:
    """The score: per seed the mean over its starts (the sum of totals over the sum of weights), then the mean
    over the seeds, as :func:`~bayes_cf.evaluation.summary_numbers` computes the summary table's number."""
    ws = W.sum(0)
    ok = ws > 0
    return float(np.mean(T.sum(0)[ok] / ws[ok]))


def _influence(T: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Each pair's influence on :func:`_estimate` (its linearisation): ``mean_s (T_is - theta_s W_is) / W_s``."""
    ws = W.sum(0)
    ok = ws > 0
    theta = T.sum(0)[ok] / ws[ok]
    return ((T[:, ok] - theta * W[:, ok]) / ws[ok]).mean(1)


def _cluster_se(T: np.ndarray, W: np.ndarray) -> float:
    """The cluster-robust standard error of :func:`_estimate` over pairs (NaN below two pairs); with one seed,
    that of a weighted mean of the pairs' scores."""
    n = T.shape[0]
    if n < 2:
        return float("nan")
    return float(np.sqrt(n / (n - 1) * np.square(_influence(T, W)).sum()))


def _bootstrap_interval(T: np.ndarray, W: np.ndarray, rng: np.random.Generator, level: float,
                        draws: int) -> tuple[float, float]:
    """The ``level`` percentile interval of :func:`_estimate` from ``draws`` resamples of whole pairs."""
    n = T.shape[0]
    if n < 2 or draws < 1:
        return float("nan"), float("nan")
    idx = rng.integers(0, n, size=(draws, n))
    ts, ws = T[idx].sum(1), W[idx].sum(1)  # (draws, seeds)
    per_seed = np.where(ws > 0, ts / np.where(ws > 0, ws, 1.0), np.nan)
    boot = np.nanmean(per_seed, axis=1) if per_seed.shape[1] > 1 else per_seed[:, 0]
    lo, hi = np.nanquantile(boot, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def _seed_for(*parts) -> np.random.Generator:
    """A generator for one model or comparison, from its labels: an interval does not move when other models
    join the table."""
    text = "\x1f".join(map(str, parts)).encode()
    return np.random.default_rng(list(text) or [0])


def score_intervals(scores: pd.DataFrame, metrics=None, level: float = LEVEL, draws: int = BOOTSTRAP) -> pd.DataFrame:
    """Per model, state and metric: ``value, se, ci_low, ci_high, n_pairs, seeds, seed_sd``.

    ``value`` is the mean over starts per seed, then over seeds (the summary table's number), ``se`` its
    cluster-robust standard error over pairs, ``ci_low``/``ci_high`` the ``level`` percentile interval from
    ``draws`` bootstrap resamples of whole pairs (NaN below two pairs, or with ``draws = 0``), ``n_pairs`` the
    pairs any seed tested, ``seeds`` the number of seeds and ``seed_sd`` the standard deviation across seeds
    of the per-seed score (NaN with one seed).
    """
    cells = _cells(scores, metrics)
    cols = KEYS + ["value", "se", "ci_low", "ci_high", "n_pairs", "seeds", "seed_sd"]
    rows = []
    for key, g in cells.groupby(KEYS, observed=True, sort=True):
        d = _Dense(g)
        T, W = d.T, d.W
        per_seed = T.sum(0) / W.sum(0)
        lo, hi = _bootstrap_interval(T, W, _seed_for(*key), level, draws)
        rows.append((*key, _estimate(T, W), _cluster_se(T, W), lo, hi, T.shape[0], T.shape[1],
                     float(np.std(per_seed, ddof=1)) if len(per_seed) > 1 else float("nan")))
    return pd.DataFrame(rows, columns=cols)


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


COMPARISON_COLUMNS = ["metric", "state", "a", "b", "mean_a", "mean_b", "difference", "se", "ci_low", "ci_high",
                      "p_value", "p_holm", "a_wins", "n_pairs", "verdict"]


def _compare(ca: _Dense, cb: _Dense, rng: np.random.Generator, level: float, draws: int) -> dict | None:
    """``a - b`` on the (pair, seed) cells both models tested: each cell's difference of means weighted by the
    smaller of their starts (the same starts for every model of a grid). ``ca`` and ``cb`` are over the same
    pairs and seeds (one :class:`_Dense` index per metric and state)."""
    both = ca.M & cb.M
    rows, cols = both.any(1), both.any(0)
    if not rows.any():
        return None
    both = both[rows][:, cols]

    def part(x):
        return x[rows][:, cols]

    Wa, Wb = part(ca.W), part(cb.W)
    W = np.where(both, np.minimum(Wa, Wb), 0.0)
    ma = np.divide(part(ca.T), Wa, out=np.zeros_like(Wa), where=both)
    mb = np.divide(part(cb.T), Wb, out=np.zeros_like(Wb), where=both)
    T, Ta, Tb = (ma - mb) * W, ma * W, mb * W
    ws = W.sum(0)
    share = (T[:, ws > 0] / ws[ws > 0]).mean(1)  # each pair's share of the difference (the shares sum to it)
    lo, hi = _bootstrap_interval(T, W, rng, level, draws)
    return {"mean_a": _estimate(Ta, W), "mean_b": _estimate(Tb, W), "difference": _estimate(T, W),
            "se": _cluster_se(T, W), "ci_low": lo, "ci_high": hi, "p_value": sign_flip_pvalue(share, rng=rng),
            "a_wins": float((share < 0).mean()), "b_wins": float((share > 0).mean()), "n_pairs": int(T.shape[0])}


def _by_label(g: pd.DataFrame) -> dict:
    """One metric and state's cells as a :class:`_Dense` per label, all over that group's pairs and seeds."""
    _, pairs = pd.factorize(g["pair"], sort=True)
    _, seeds = pd.factorize(g["seed"], sort=True)
    return {lab: _Dense(h, pairs, seeds) for lab, h in g.groupby("label", sort=False)}


def _swapped(r: dict) -> dict:
    """:func:`_compare`'s result for ``b - a``: the same pairs and draws, every difference negated."""
    return {**r, "mean_a": r["mean_b"], "mean_b": r["mean_a"], "difference": -r["difference"],
            "ci_low": -r["ci_high"], "ci_high": -r["ci_low"], "a_wins": r["b_wins"], "b_wins": r["a_wins"]}


def _verdict(lo: float, hi: float) -> str:
    return "not distinguishable" if not lo == lo or lo <= 0 <= hi else ("a better" if hi < 0 else "b better")


def _labelled_cells(scores: pd.DataFrame, metrics) -> pd.DataFrame:
    cells = _cells(scores, metrics)
    cells["label"] = _labels(cells)
    return cells


def paired_comparisons(scores: pd.DataFrame, metrics=None, reference: str | None = None, level: float = LEVEL,
                       draws: int = BOOTSTRAP) -> pd.DataFrame:
    """Every two models scored on common test pairs, compared pair by pair on those pairs.

    One row per state, metric and two models ``a``, ``b``, each unordered pair once with the better of the two
    on their common pairs as ``a`` (with ``reference``, only the comparisons of that model, as ``a``, with each
    other one): ``mean_a``, ``mean_b`` and ``difference`` (``a - b``; negative: ``a`` better) on the common
    pairs, computed as :func:`score_intervals` computes a score; ``se``, ``ci_low``, ``ci_high`` (the paired
    bootstrap interval over those pairs), ``p_value`` (sign-flip randomisation of the pairs' shares of the
    difference), ``p_holm`` (Holm's adjustment over every comparison of that state and metric), ``a_wins``
    (the share of pairs where ``a`` scores lower), ``n_pairs`` and ``verdict`` (``a better``, ``b better`` or
    ``not distinguishable``: whether the interval holds zero). ``reference`` is a model's label in the
    comparisons (its name, with the inference label in parentheses where that name ran under several
    inference specs), or a name that exactly one label carries.
    """
    cells = _labelled_cells(scores, metrics)
    if cells.empty:
        return pd.DataFrame(columns=COMPARISON_COLUMNS)
    labels = list(dict.fromkeys(cells["label"]))
    if reference is not None and reference not in labels:
        matches = [lab for lab in labels if lab.split(" (")[0] == reference]
        if len(matches) != 1:
            from bayes_cf.errors import BayesCFError

            what = "names several models" if matches else "is not in the scores"
            raise BayesCFError(f"reference model {reference!r} {what} (models: {', '.join(matches or labels)})")
        reference = matches[0]
    rows = []
    for (metric, state), g in cells.groupby(["metric", "state"], sort=True):
        by = _by_label(g)
        present = [lab for lab in labels if lab in by]
        todo = ([(reference, m) for m in present if m != reference] if reference is not None
                else list(itertools.combinations(present, 2)))
        family = []
        for a, b in todo:
            if a not in by or b not in by:
                continue
            r = _compare(by[a], by[b], _seed_for(metric, state, *sorted((a, b))), level, draws)
            if r is None:
                continue
            if reference is None and r["difference"] > 0:  # the better of the two on their common pairs as a
                a, b, r = b, a, _swapped(r)
            r.pop("b_wins")
            family.append({"metric": metric, "state": state, "a": a, "b": b, **r,
                           "verdict": _verdict(r["ci_low"], r["ci_high"])})
        if family:
            for row, q in zip(family, holm(np.array([r["p_value"] for r in family]))):
                row["p_holm"] = float(q)
            rows += family
    return pd.DataFrame(rows, columns=COMPARISON_COLUMNS)


def _test_sets(cells: pd.DataFrame) -> dict:
    """Each label's test set: the frozenset of the (pair, seed) cells it was scored on."""
    return {lab: frozenset(zip(h["pair"], h["seed"])) for lab, h in cells.groupby("label")}


def best_distinguishable(scores: pd.DataFrame, metrics=None, level: float = LEVEL, draws: int = BOOTSTRAP) -> dict:
    """For each ``(metric, state)`` and each set of test pairs that several models share, the model with the
    lowest score among them and whether it leads the runner-up of that set by more than their paired interval.

    Models scored on different pairs are never ranked against each other (a cross-validated model's pairs are
    not a single split's). Returns ``{(metric, state): [((mean, method, residual), label, distinguishable),
    ...]}``, one entry per set of test pairs with at least two models.
    """
    cells = _labelled_cells(scores, metrics)
    out = {}
    for (metric, state), g in cells.groupby(["metric", "state"], sort=True):
        sets = _test_sets(g)
        rows = {lab: h.iloc[0] for lab, h in g.groupby("label")}
        by = _by_label(g)
        for test_set in dict.fromkeys(sets.values()):
            members = [lab for lab, ts in sets.items() if ts == test_set]
            if len(members) < 2:
                continue
            score = {lab: _estimate(by[lab].T, by[lab].W) for lab in members}
            best, second = sorted(members, key=lambda lab: (score[lab], lab))[:2]
            r = _compare(by[best], by[second], _seed_for(metric, state, *sorted((best, second))), level, draws)
            h = rows[best]
            key = (h["mean"], h["method"], h["residual"])
            out.setdefault((metric, state), []).append((key, best, bool(r["ci_high"] < 0)))
    return out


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
    ``shown`` scores of every model with their intervals, and each ``compared`` score's best model of each
    set of test pairs against every other model on those pairs) and ``markdown`` (the sections as Markdown).
    """
    from bayes_cf.evaluation.protocol import markdown_table

    iv = score_intervals(scores, metrics=metrics, draws=draws)
    comp = paired_comparisons(scores, metrics=metrics, draws=draws)
    method = {"unit": "test pair", "level": LEVEL, "bootstrap": draws,
              "score": "mean over forecast starts per seed (pairs weighted by their starts), then over seeds",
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
    leads = best_distinguishable(scores, metrics=metrics, draws=draws)
    cells = _labelled_cells(scores, metrics)
    rows = []
    for (metric, state) in compared:
        sel = comp[(comp["metric"] == metric) & (comp["state"] == state)]
        sets = _test_sets(cells[(cells["metric"] == metric) & (cells["state"] == state)])
        for _, top, _clear in leads.get((metric, state), []):
            same = np.array([sets.get(b if a == top else a) == sets[top] for a, b in zip(sel["a"], sel["b"])], bool)
            mine = sel[((sel["a"] == top) | (sel["b"] == top)).to_numpy() & same]
            shown_p = holm(mine["p_value"].to_numpy(float))
            for r, q in zip(mine.itertuples(), shown_p):
                other = r.b if r.a == top else r.a
                sign = 1.0 if r.a == top else -1.0
                lo, hi = sorted((sign * r.ci_low, sign * r.ci_high))
                won = r.a_wins if r.a == top else 1.0 - r.a_wins
                rows.append({"score": f"{metric}({state})", "best": top, "other": other,
                             "difference": f"{f.format(sign * r.difference)} [{f.format(lo)}, {f.format(hi)}]"
                             if r.ci_low == r.ci_low else f.format(sign * r.difference),
                             "p (Holm)": f"{q:.3g}", "pairs won": f"{won:.0%} of {r.n_pairs}",
                             "verdict": "not distinguishable" if r.verdict == "not distinguishable" else
                             ("best better" if hi < 0 else "other better")})
    if rows:
        sections.append(("Each score's best model against every other one scored on the same test pairs (models on "
                         "other pairs, such as cross-validated ones beside a single split, are ranked apart), pair by "
                         "pair: the mean difference (best minus other; negative: the best is lower) with its paired "
                         "95 % bootstrap interval, the sign-flip test's p-value Holm-adjusted over the comparisons "
                         "shown for that score and set of pairs, and the share of test pairs the best wins. The "
                         "verdict reads the unadjusted interval: \"not distinguishable\" where it holds zero. With n "
                         "pairs no sign-flip p-value is below 2 / 2^n. Every comparison of two models is in "
                         "comparisons.csv (Holm-adjusted there over all of them).", pd.DataFrame(rows).set_index("score")))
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
