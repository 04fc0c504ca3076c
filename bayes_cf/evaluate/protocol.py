"""The paper's evaluation protocol, and its summary table.

Test pairs, forecast starts every 5 s along each pair (from :data:`~bayes_cf.simulate.rollout.FIRST_START`
seconds in, the same starts for every model), a 10 s horizon, 200 rollouts per start, at 5 Hz: RMSE, CRPS
and energy score of acceleration, speed and gap per start, in a tidy table with the columns
``model, mean, residual, method, pair, start, t0, state, metric, value``; :func:`summary_table` lays several
models out as the paper's Table 3 (rows metric x state, columns mean model, cells
Gibbs / Matérn / SE / white).
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from bayes_cf.data.table import PairTable
from bayes_cf.evaluate.metrics import crps, energy_score, rmse
from bayes_cf.provenance import atomic_write_json, atomic_write_parquet, atomic_write_text
from bayes_cf.simulate.rollout import STATES, Rollouts, simulate_rollouts

__all__ = ["METRICS", "column_label", "evaluate_model", "evaluate_run", "markdown_table", "score_rollouts",
           "summary_numbers", "summary_table", "write_scores"]

METRICS = {"RMSE": rmse, "CRPS": crps, "ES": energy_score}
RESIDUAL_ORDER = ("gibbs", "matern52", "se", "white")
MEAN_ORDER = ("deepar", "mlp", "idm")
MEAN_LABEL = {"deepar": "DeepAR", "mlp": "MLP (delay embedding)", "idm": "IDM"}


def score_rollouts(ro: Rollouts, model_name: str, mean: str, residual: str, method: str = "map") -> pd.DataFrame:
    """The tidy score table of one model's rollouts."""
    frames = []
    for state in STATES:
        X, y = ro.sim[state], ro.truth[state]
        for metric, fn in METRICS.items():
            frames.append(pd.DataFrame({
                "model": model_name, "mean": mean, "residual": residual, "method": method, "pair": ro.starts["pair_id"].to_numpy(),
                "start": ro.starts["k0"].to_numpy(), "t0": ro.starts["t0"].to_numpy(), "state": state,
                "metric": metric, "value": fn(X, y)}))
    return pd.concat(frames, ignore_index=True)


def evaluate_model(model, test: PairTable, samples: int = 200, horizon: float = 10.0, every: float = 5.0,
                   history: int | None = None, seed: int = 0, draws: dict | None = None, method: str = "map",
                   workers: int | None = None):
    """Simulate and score one fitted model on the test pairs; returns ``(scores, rollouts)``.

    ``method`` (``map``, ``nuts``, ``svi``) labels the scores; ``workers`` is passed to
    :func:`~bayes_cf.simulate.simulate_rollouts`.
    """
    ro = simulate_rollouts(model, test, samples=samples, horizon=horizon, every=every, history=history, seed=seed,
                           draws=draws, workers=workers)
    spec = model.spec
    return score_rollouts(ro, spec.name, spec.mean, spec.residual, method), ro


def evaluate_run(run_dir, table: PairTable, out_dir, samples: int = 200, horizon: float = 10.0, seed: int = 0,
                 workers: int | None = None):
    """Evaluate the model fitted in ``run_dir`` and write its scores to ``out_dir``.

    The test pairs are the run's own test split when ``table`` is the data it was fitted on (same hash),
    else every pair of ``table``. A Bayesian run (with ``posterior.nc``) gives each rollout its own
    posterior draw. Returns ``(scores, rollouts, which)`` with ``which`` saying which pairs were used.
    """
    import json

    from bayes_cf.errors import DataError
    from bayes_cf.fitting import load_fitted

    run = Path(run_dir)
    fit_json = run / "fit.json"
    if not fit_json.exists():
        raise DataError(run, "not a run folder (no fit.json): fit a model there first")
    fit = json.loads(fit_json.read_text())
    model = load_fitted(run)
    draws = None
    if (run / "posterior.nc").exists():
        import arviz as az

        from bayes_cf.fitting.bayes import posterior_draws

        draws = posterior_draws(az.from_netcdf(run / "posterior.nc"), samples, seed)
    if table.content_hash() == fit["data"]["hash"]:
        test = table.subset(fit["split"]["test"], name=f"{table.name}[test]")
        which = "the fit's test pairs"
    else:
        test, which = table, "every pair of SOURCE (not the data the model was fitted on)"
    if len(test) == 0:
        raise DataError(table.name, "no test pairs to evaluate on")
    method = fit.get("inference_spec", {}).get("method", "map")
    scores, ro = evaluate_model(model, test, samples=samples, horizon=horizon, seed=seed, draws=draws, method=method,
                                workers=workers)
    write_scores(scores, out_dir, {"model": model.spec.name, "run": str(run), "pairs": which,
                                   "rollouts": ro.summary()})
    return scores, ro, which


METHOD_ORDER = ("map", "nuts", "svi")


def column_label(mean: str, method: str | None = None) -> str:
    """The summary table's column of a mean model fitted by ``method`` (MAP columns carry no suffix)."""
    label = MEAN_LABEL.get(mean, mean)
    return label if method in (None, "map") else f"{label} ({method.upper()})"


def summary_numbers(scores: pd.DataFrame) -> pd.DataFrame:
    """Means over starts, then mean, standard deviation and count across seeds, per table cell.

    One row per ``metric, state, mean, method, residual`` with ``value`` (the mean across seeds of the
    per-seed mean over starts), ``sd`` (across seeds; NaN with one seed) and ``seeds``.
    """
    df = scores
    if "method" not in df:
        df = df.assign(method="map")
    if "seed" not in df:
        df = df.assign(seed=0)
    keys = ["metric", "state", "mean", "method", "residual"]
    per_seed = df.groupby(keys + ["seed"])["value"].mean()
    agg = per_seed.groupby(level=keys).agg(["mean", "std", "count"])
    agg.columns = ["value", "sd", "seeds"]
    return agg.reset_index()


def summary_table(scores: pd.DataFrame, digits: int = 3, spread: bool | None = None,
                  mark: tuple[str, str] | None = None) -> pd.DataFrame:
    """The paper's layout: rows ``metric(state)``, columns mean models, cells ``Gibbs / Matérn / SE / white``.

    Each number is the mean over starts (and over seeds, when the table has a ``seed`` column); a residual
    a model was not run with shows as ``-``. Mean models fitted by NUTS or SVI (a ``method`` column) get
    columns of their own. ``spread`` adds ``±`` the standard deviation across seeds (default: when there
    are several); ``mark = (before, after)`` wraps the best (lowest) number of each row, e.g. ``("**", "**")``.
    """
    nums = summary_numbers(scores)
    if spread is None:
        spread = bool((nums["seeds"] > 1).any())
    cell = {(r.metric, r.state, r.mean, r.method, r.residual): (r.value, r.sd) for r in nums.itertuples()}
    present = set(zip(nums["mean"], nums["method"]))
    order = {m: i for i, m in enumerate(MEAN_ORDER)}
    morder = {m: i for i, m in enumerate(METHOD_ORDER)}
    cols = sorted(present, key=lambda mm: (order.get(mm[0], 99), mm[0], morder.get(mm[1], 99), mm[1]))
    rows = []
    for metric in METRICS:
        for state in STATES:
            keys = [(metric, state, m, meth, r) for m, meth in cols for r in RESIDUAL_ORDER]
            vals = [cell[k][0] for k in keys if k in cell]
            best = min(vals) if vals else None
            row = {"": f"{metric}({state})"}
            for m, meth in cols:
                cells = []
                for r in RESIDUAL_ORDER:
                    key = (metric, state, m, meth, r)
                    if key not in cell:
                        cells.append("-")
                        continue
                    v, sd = cell[key]
                    text = f"{v:.{digits}f}"
                    if spread and sd == sd:  # NaN with a single seed
                        text += f"±{sd:.{digits}f}"
                    if mark and v == best:
                        text = f"{mark[0]}{text}{mark[1]}"
                    cells.append(text)
                row[column_label(m, meth)] = " / ".join(cells)
            rows.append(row)
    return pd.DataFrame(rows).set_index("")


def write_scores(scores: pd.DataFrame, out_dir, extra: dict | None = None) -> dict:
    """Write ``scores.csv``, ``scores.parquet``, ``summary.md`` and ``summary.json`` atomically."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "scores.csv", scores.to_csv(index=False))
    atomic_write_parquet(out_dir / "scores.parquet", scores)
    table = summary_table(scores)
    note = ("Cells: Gibbs / Matérn-5/2 / SE / white noise; each the mean over forecast starts. "
            "Lower is better.")
    atomic_write_text(out_dir / "summary.md", markdown_table(table) + "\n\n" + note + "\n")
    agg = scores.groupby(["model", "state", "metric"])["value"].agg(["mean", "std", "count"]).reset_index()
    summary = {"by_model": agg.to_dict(orient="records"), **(extra or {})}
    atomic_write_json(out_dir / "summary.json", summary)
    return summary


def markdown_table(df: pd.DataFrame) -> str:
    """A pipe table of a frame with its index as the first column."""
    head = [str(df.index.name or "")] + [str(c) for c in df.columns]
    rows = [[str(i)] + [str(v) for v in r] for i, r in zip(df.index, df.to_numpy())]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)
