"""Two models' scores compared pair by pair, with a bootstrap interval over the test pairs.

The starts of one pair are not independent, so the unit is the test pair: each model's score is averaged
over the pair's starts (conditioned rollouts), the paired difference ``B - A`` is taken, and its mean gets a
95 % percentile interval from 4,000 bootstrap resamples of the pairs. A and B are ``FOLDER:MODEL`` (a grid
folder, such as a demo's output, and a model's row name in its ``scores.parquet``), so a model can be
compared with itself run by other code.

    cd benchmarks && ../.venv/bin/python paired_scores.py ../reports/demo:deepar-gibbs ../reports/demo:mlp-gibbs

One JSON line per state and metric: both means, the difference, its interval, the number of pairs, how many
pairs B wins, and "not distinguishable" where the interval holds zero.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from common import emit


def per_pair(ref: str, metric: str) -> pd.DataFrame:
    folder, model = ref.rsplit(":", 1)
    path = Path(folder) / "scores.parquet"
    if not path.is_file():
        raise SystemExit(f"{folder}: no scores.parquet (a finished grid folder, such as a demo's output, has one)")
    scores = pd.read_parquet(path)
    rows = scores[(scores["model"] == model) & (scores["metric"] == metric) & (scores["mode"] == "conditioned")]
    if rows.empty:
        raise SystemExit(f"{ref}: no {metric} rows for that model (models: {', '.join(scores['model'].unique())})")
    return rows.groupby(["state", "pair"])["value"].mean()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("a", help="FOLDER:MODEL")
    ap.add_argument("b", help="FOLDER:MODEL")
    ap.add_argument("--metrics", nargs="+", default=["CRPS", "RMSE"])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    for metric in args.metrics:
        a, b = per_pair(args.a, metric), per_pair(args.b, metric)
        joined = pd.concat({"a": a, "b": b}, axis=1).dropna()
        for state, d in joined.groupby(level="state"):
            diff = (d["b"] - d["a"]).to_numpy()
            boot = rng.choice(diff, (4000, len(diff))).mean(1)
            lo, hi = np.percentile(boot, [2.5, 97.5])
            verdict = "not distinguishable" if lo <= 0 <= hi else ("B better" if hi < 0 else "A better")
            emit(metric=metric, state=state, a=args.a, b=args.b, mean_a=round(float(d["a"].mean()), 4),
                 mean_b=round(float(d["b"].mean()), 4), difference=round(float(diff.mean()), 4),
                 low=round(float(lo), 4), high=round(float(hi), 4), pairs=len(diff),
                 pairs_b_better=int((diff < 0).sum()), verdict=verdict)


if __name__ == "__main__":
    main()
