"""Intervals over test pairs and paired comparisons, against naive references and by their coverage."""

import itertools

import numpy as np
import pandas as pd
import pytest

from bayes_cf.errors import BayesCFError
from bayes_cf.evaluation import summary_numbers, summary_table
from bayes_cf.evaluation.intervals import (best_distinguishable, holm, pair_scores, paired_comparisons,
                                           score_intervals, sign_flip_pvalue)


def _scores(values: dict, starts: dict, seeds=(0,), metric="CRPS", state="v"):
    """A tidy table: ``values[model][pair]`` is the score of every start of that pair (plus a seed offset)."""
    rows = []
    for model, per_pair in values.items():
        mean, residual = model.split("-")
        for pair, v in per_pair.items():
            for seed in seeds:
                for k in range(starts[pair]):
                    rows.append((model, mean, residual, "map", "conditioned", pair, k, seed, state, metric,
                                 v + 0.1 * seed + 0.01 * k))
    return pd.DataFrame(rows, columns=["model", "mean", "residual", "method", "mode", "pair", "start", "seed",
                                       "state", "metric", "value"])


def test_pair_scores_and_the_weighted_mean_equal_a_loop():
    rng = np.random.default_rng(1)
    starts = {f"p{i}": int(rng.integers(1, 6)) for i in range(7)}
    values = {"idm-se": {p: float(rng.normal()) for p in starts}, "mlp-white": {p: float(rng.normal()) for p in starts}}
    scores = _scores(values, starts, seeds=(0, 1))
    per = pair_scores(scores)
    for r in per.itertuples():
        rows = scores[(scores["model"] == r.model) & (scores["pair"] == r.pair)]
        assert r.value == pytest.approx(rows.groupby("seed")["value"].mean().mean())
        assert r.starts == starts[r.pair] and r.seeds == 2
    iv = score_intervals(scores)
    for r in iv.itertuples():
        rows = scores[scores["model"] == r.model]
        assert r.value == pytest.approx(rows["value"].mean())  # the mean over starts, as Table 3 reports
        assert r.n_pairs == 7 and r.seeds == 2
        assert r.seed_sd == pytest.approx(rows.groupby("seed")["value"].mean().std())
        assert r.ci_low < r.value < r.ci_high
        # the cluster-robust standard error, written out
        p = per[per["model"] == r.model]
        w, x = p["starts"].to_numpy(float), p["value"].to_numpy(float)
        m = (w * x).sum() / w.sum()
        assert r.se == pytest.approx(np.sqrt(7 / 6 * np.sum((w * (x - m)) ** 2)) / w.sum())


def test_intervals_are_reproducible_and_do_not_move_when_a_model_joins():
    starts = {f"p{i}": 3 for i in range(6)}
    rng = np.random.default_rng(2)
    a = {"idm-se": {p: float(rng.normal()) for p in starts}}
    b = {**a, "deepar-gibbs": {p: float(rng.normal()) for p in starts}}
    one, two = score_intervals(_scores(a, starts)), score_intervals(_scores(b, starts))
    pd.testing.assert_frame_equal(one, score_intervals(_scores(a, starts)))
    assert two.set_index("model").loc["idm-se", "ci_low"] == pytest.approx(one.iloc[0]["ci_low"], rel=1e-12)


def test_sign_flip_pvalue_equals_enumeration():
    rng = np.random.default_rng(3)
    for n in (1, 4, 9):
        d, w = rng.normal(0.3, 1.0, n), rng.integers(1, 5, n).astype(float)
        obs = abs((w * d).sum())
        count = sum(abs(sum(s * wi * di for s, wi, di in zip(signs, w, d))) >= obs - 1e-12
                    for signs in itertools.product((-1, 1), repeat=n))
        assert sign_flip_pvalue(d, w) == pytest.approx(count / 2 ** n)
    assert sign_flip_pvalue(np.ones(5)) == pytest.approx(2 / 32)  # only all-plus and all-minus are as extreme
    big = sign_flip_pvalue(np.ones(30), rng=np.random.default_rng(0))
    assert 0 < big < 1e-3


def test_holm_equals_its_definition():
    p = np.array([0.01, 0.04, 0.03, 0.005, np.nan])
    got = holm(p)
    order = np.argsort(p[:4])
    ref = np.empty(4)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (4 - rank) * p[i]))
        ref[i] = running
    np.testing.assert_allclose(got[:4], ref)
    assert np.isnan(got[4])


def test_paired_comparison_of_two_models():
    starts = {f"p{i}": 2 + i % 3 for i in range(12)}
    rng = np.random.default_rng(4)
    base = {p: float(rng.normal(1.0, 0.3)) for p in starts}
    values = {"idm-se": base, "mlp-gibbs": {p: v + 0.5 + 0.05 * rng.normal() for p, v in base.items()},
              "deepar-gibbs": {p: v + 0.02 * rng.normal() for p, v in base.items()}}
    comp = paired_comparisons(_scores(values, starts))
    assert len(comp) == 3
    assert (comp["difference"] <= 0).all()  # the better of each two is a
    row = comp[(comp["a"] == "idm-se") & (comp["b"] == "mlp-gibbs")].iloc[0]
    assert row["difference"] == pytest.approx(-0.5, abs=0.05) and row["verdict"] == "a better"
    assert row["a_wins"] == 1.0 and row["n_pairs"] == 12 and row["p_value"] == pytest.approx(2 / 2 ** 12)
    assert row["ci_low"] < row["difference"] < row["ci_high"] < 0
    tie = comp[comp["a"].isin(["idm-se", "deepar-gibbs"]) & comp["b"].isin(["idm-se", "deepar-gibbs"])].iloc[0]
    assert tie["verdict"] == "not distinguishable" and tie["ci_low"] < 0 < tie["ci_high"]
    assert (comp["p_holm"] >= comp["p_value"]).all()
    ref = paired_comparisons(_scores(values, starts), reference="mlp-gibbs")
    assert set(ref["a"]) == {"mlp-gibbs"} and len(ref) == 2
    # only the pairs both models were scored on are compared
    fewer = {**values, "mlp-gibbs": {p: v for p, v in values["mlp-gibbs"].items() if p != "p0"}}
    comp = paired_comparisons(_scores(fewer, starts), reference="idm-se")
    assert comp.set_index("b").loc["mlp-gibbs", "n_pairs"] == 11


def test_the_paired_interval_covers_a_zero_difference_at_its_level():
    """Under no difference the 95 % interval holds zero in about 95 % of repeated experiments of 20 pairs (the
    percentile bootstrap is a little short with few pairs: its coverage is checked at 0.90-0.98), and the sign
    -flip test rejects at 5 % in about 5 %."""
    rng = np.random.default_rng(5)
    starts = {f"p{i}": int(rng.integers(1, 5)) for i in range(20)}
    covered, rejected, reps = 0, 0, 300
    for _ in range(reps):
        base = {p: float(rng.normal()) for p in starts}
        values = {"idm-se": base, "mlp-se": {p: v + float(rng.standard_t(4)) for p, v in base.items()}}
        row = paired_comparisons(_scores(values, starts), draws=1000).iloc[0]
        covered += row["ci_low"] <= 0 <= row["ci_high"]
        rejected += row["p_value"] < 0.05
    assert 0.90 <= covered / reps <= 0.98
    assert rejected / reps <= 0.09


def test_the_best_is_distinguishable_only_when_its_lead_is_outside_the_interval():
    starts = {f"p{i}": 3 for i in range(10)}
    rng = np.random.default_rng(6)
    base = {p: float(rng.normal(1.0, 0.3)) for p in starts}
    clear = {"idm-se": base, "mlp-se": {p: v + 0.3 for p, v in base.items()}}
    close = {"idm-se": base, "mlp-se": {p: v + 0.3 * rng.normal() for p, v in base.items()}}
    (found,) = best_distinguishable(_scores(clear, starts)).values()
    assert found == [(("idm", "map", "se"), "idm-se", True)]
    (found,) = best_distinguishable(_scores(close, starts)).values()
    assert len(found) == 1 and not found[0][2]
    # in the summary table: one bold number with a clear lead, none without
    table = summary_table(_scores(clear, starts), mark=("<", ">"))
    assert table.loc["CRPS(v)"].str.count("<").sum() == 1 and "<" in table.loc["CRPS(v)", "IDM"]
    assert summary_table(_scores(close, starts), mark=("<", ">")).loc["CRPS(v)"].str.count("<").sum() == 0


def test_paired_comparisons_on_partly_shared_pairs_and_seeds_equal_a_loop():
    """Three models, each tested on its own subset of pairs and seeds (so every two share only some cells):
    every comparison's means, difference, standard error, pairs and wins against the definitions written out
    over the raw rows, cell by cell."""
    rng = np.random.default_rng(11)
    rows = []
    tested = {m: {(f"p{i}", seed) for i in range(9) for seed in range(3) if rng.random() < 0.75}
              for m in ("idm-se", "mlp-gibbs", "deepar-white")}
    for model, cells in tested.items():
        mean, residual = model.split("-")
        for pair, seed in sorted(cells):
            for k in range(1 + int(pair[1:]) % 3):
                rows.append((model, mean, residual, "map", "conditioned", pair, k, seed, "v", "CRPS",
                             float(rng.normal(1.0 + 0.1 * len(mean), 0.3))))
    scores = pd.DataFrame(rows, columns=["model", "mean", "residual", "method", "mode", "pair", "start", "seed",
                                         "state", "metric", "value"])
    comp = paired_comparisons(scores)
    assert len(comp) == 3
    cell_mean = scores.groupby(["model", "pair", "seed"])["value"].agg(["mean", "size"])
    for r in comp.itertuples():
        common = sorted(tested[r.a] & tested[r.b])
        ma = np.array([cell_mean.loc[(r.a, p, s), "mean"] for p, s in common])
        mb = np.array([cell_mean.loc[(r.b, p, s), "mean"] for p, s in common])
        w = np.array([cell_mean.loc[(r.a, p, s), "size"] for p, s in common], float)
        seeds = np.array([s for _, s in common])
        pairs = sorted({p for p, _ in common})

        def score(x):
            return np.mean([np.sum((w * x)[seeds == s]) / np.sum(w[seeds == s]) for s in np.unique(seeds)])

        assert r.mean_a == pytest.approx(score(ma), rel=1e-12) and r.mean_b == pytest.approx(score(mb), rel=1e-12)
        assert r.difference == pytest.approx(score(ma - mb), rel=1e-12) and r.n_pairs == len(pairs)
        # the linearisation over pairs: each pair's mean over seeds of (its total - theta_s its weight) / W_s
        influence = np.zeros(len(pairs))
        share = np.zeros(len(pairs))
        us = np.unique(seeds)
        for s in us:
            at = seeds == s
            theta = np.sum((w * (ma - mb))[at]) / np.sum(w[at])
            for (p, s2), wi, d in zip(common, w, ma - mb):
                if s2 == s:
                    influence[pairs.index(p)] += (wi * d - theta * wi) / np.sum(w[at]) / len(us)
                    share[pairs.index(p)] += wi * d / np.sum(w[at]) / len(us)
        n = len(pairs)
        assert r.se == pytest.approx(np.sqrt(n / (n - 1) * np.sum(influence ** 2)), rel=1e-10)
        assert r.a_wins == pytest.approx(np.mean(share < 0))
        assert r.ci_low <= r.difference <= r.ci_high or r.verdict == "not distinguishable"


def test_models_on_other_test_pairs_are_ranked_apart_and_compared_on_their_common_pairs():
    """A single split's ten pairs and a cross-validation's thirty: each set has its own best; a comparison
    across them uses the common pairs only, and its better model is the better one there."""
    rng = np.random.default_rng(7)
    starts = {f"p{i}": 2 for i in range(30)}
    hard = {f"p{i}" for i in range(10)}                      # the single split's pairs are the hard ones
    base = {p: float(rng.normal(2.0 if p in hard else 0.5, 0.1)) for p in starts}
    split = {"idm-se": {p: base[p] for p in hard}, "mlp-se": {p: base[p] + 0.4 for p in hard}}
    cv = {"idm-white": {p: base[p] + 0.3 for p in starts}, "deepar-white": {p: base[p] + 0.6 for p in starts}}
    scores = _scores({**split, **cv}, starts)
    found = best_distinguishable(scores)[("CRPS", "v")]
    assert sorted(label for _, label, ok in found if ok) == ["idm-se", "idm-white"]
    comp = paired_comparisons(scores)
    assert (comp["difference"] <= 0).all()
    cross = comp[comp["a"].isin(["idm-se", "idm-white"]) & comp["b"].isin(["idm-se", "idm-white"])].iloc[0]
    # overall idm-white's mean is lower (its easy pairs), but on the ten common pairs idm-se is better
    assert cross["a"] == "idm-se" and cross["n_pairs"] == 10 and cross["difference"] == pytest.approx(-0.3)
    table = summary_table(scores, mark=("<", ">"))
    assert table.loc["CRPS(v)"].str.count("<").sum() == 2


def test_with_seeds_of_different_test_pairs_the_score_is_the_tables_and_its_error_the_bootstraps():
    rng = np.random.default_rng(8)
    rows = []
    for seed in range(3):
        pairs = rng.choice(40, size=12, replace=False)        # each seed draws its own test pairs
        for p in pairs:
            v = float(rng.normal(1.0 + 0.02 * p, 0.2))
            for k in range(1 + p % 4):
                rows.append(("idm-se", "idm", "se", "map", "conditioned", f"p{p}", k, seed, "v", "CRPS",
                             v + 0.01 * k))
    scores = pd.DataFrame(rows, columns=["model", "mean", "residual", "method", "mode", "pair", "start", "seed",
                                         "state", "metric", "value"])
    iv = score_intervals(scores, draws=4000).iloc[0]
    table = summary_numbers(scores).iloc[0]
    assert iv["value"] == pytest.approx(table["value"]) and iv["seed_sd"] == pytest.approx(table["sd"])
    # the linearised standard error against the spread of a brute-force bootstrap of the pairs
    pairs = sorted(set(scores["pair"]))
    boot = []
    for _ in range(600):
        pick = rng.choice(pairs, size=len(pairs))
        res = pd.concat([scores[scores["pair"] == p] for p in pick])
        boot.append(res.groupby("seed")["value"].mean().mean())
    assert iv["se"] == pytest.approx(np.std(boot), rel=0.15)
    assert iv["ci_low"] < iv["value"] < iv["ci_high"]


def test_a_reference_by_name_must_name_one_model():
    starts = {f"p{i}": 2 for i in range(5)}
    rng = np.random.default_rng(9)
    values = {"idm-se": {p: float(rng.normal()) for p in starts}, "mlp-se": {p: float(rng.normal()) for p in starts}}
    scores = _scores(values, starts)
    nuts = scores[scores["model"] == "idm-se"].assign(method="nuts", value=lambda d: d["value"] + 1)
    both = pd.concat([scores, nuts], ignore_index=True)
    with pytest.raises(BayesCFError, match=r"'idm-se' names several models \(models: idm-se \(map\), idm-se \(nuts\)"):
        paired_comparisons(both, reference="idm-se")
    assert set(paired_comparisons(both, reference="idm-se (nuts)")["a"]) == {"idm-se (nuts)"}
    assert set(paired_comparisons(scores, reference="mlp-se")["b"]) == {"idm-se"}
