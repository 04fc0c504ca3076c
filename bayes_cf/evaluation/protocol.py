"""The paper's evaluation protocol, and its summary table.

Test pairs, forecast starts every 5 s along each pair (from :data:`~bayes_cf.simulate.rollout.FIRST_START`
seconds in, the same starts for every model), a 10 s horizon, 200 rollouts per start, at 5 Hz: RMSE, CRPS
and energy score of acceleration, speed and gap per start, in a tidy table with the columns
``model, mean, residual, method, conditioning, mode, pair, start, t0, state, metric, value``;
:func:`summary_table` lays several models out as the paper's Table 3 (rows metric x state, columns mean
model, cells Gibbs / Matérn / SE / white).

Beside the scores, every evaluation measures calibration: per model, state and horizon step the PIT
histogram of the record among the rollouts, the coverage of the central 50 % and 90 % intervals and the
spread-skill ratio (:func:`calibration_frame`, written as ``calibration.csv``/``.parquet``), and per
start the metrics ``COV50`` and ``COV90`` (the share of the horizon covered) in the tidy scores.

``conditioning`` (``exact`` by default, ``paper`` as an option) says how the rollouts conditioned their
residual on simulated history; ``mode`` is ``conditioned`` (the protocol), ``unconditioned`` (the residual
drawn with no history) or ``off`` (the mean alone). With ``decompose=True`` every model is scored in all
three modes, so that :func:`decomposition_table` shows how much of a score comes from the mean, the
residual's marginal and its conditioning on the record; the summary table uses ``conditioned`` only.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from bayes_cf.data.table import PairTable
import numpy as np

from bayes_cf.evaluation.metrics import (crps, energy_score, interval_coverage, pit, rmse, spread_skill,
                                       spread_skill_ratio)
from bayes_cf.provenance import atomic_write_json, atomic_write_parquet, atomic_write_text
from bayes_cf.runfolder import EvalFolder
from bayes_cf.simulate.rollout import RESIDUAL_MODES, STATES, Rollouts, simulate_rollouts

__all__ = ["EVAL_OUTPUTS", "METRICS", "PIT_BINS", "calibration_frame", "calibration_summary", "column_label",
           "decomposition_table", "evaluate_model", "evaluate_run", "markdown_table", "score_rollouts",
           "summary_numbers", "summary_table", "write_scores"]

METRICS = {"RMSE": rmse, "CRPS": crps, "ES": energy_score}
RESIDUAL_ORDER = ("gibbs", "matern52", "se", "white")
MEAN_ORDER = ("deepar", "mlp", "idm", "hybrid")
MEAN_LABEL = {"deepar": "DeepAR", "mlp": "MLP (delay embedding)", "idm": "IDM", "hybrid": "IDM + MLP correction"}


#: Per-start calibration metrics in the tidy scores: the share of the horizon's steps whose record lies in
#: the rollouts' central 50 % / 90 % interval (metric name -> level).
CALIBRATION_METRICS = {"COV50": 0.5, "COV90": 0.9}
PIT_BINS = 10


def _labels(ro: Rollouts) -> dict:
    return {"conditioning": ro.info.get("conditioning", "exact"), "mode": ro.info.get("residual", "conditioned")}


def score_rollouts(ro: Rollouts, model_name: str, mean: str, residual: str, method: str = "map") -> pd.DataFrame:
    """The tidy score table of one model's rollouts (the scores and the per-start coverages)."""
    frames = []
    lab = _labels(ro)
    for state in STATES:
        X, y = ro.sim[state], ro.truth[state]
        u = pit(X, y, rng=0)  # one PIT for both coverages
        values = {**{metric: fn(X, y) for metric, fn in METRICS.items()},
                  **{metric: interval_coverage(X, y, level, pit_values=u).mean(-1)
                     for metric, level in CALIBRATION_METRICS.items()}}
        for metric, value in values.items():
            frames.append(pd.DataFrame({
                "model": model_name, "mean": mean, "residual": residual, "method": method, **lab,
                "pair": ro.starts["pair_id"].to_numpy(), "start": ro.starts["k0"].to_numpy(),
                "t0": ro.starts["t0"].to_numpy(), "state": state, "metric": metric, "value": value}))
    return pd.concat(frames, ignore_index=True)


def calibration_frame(ro: Rollouts, model_name: str, mean: str, residual: str, method: str = "map",
                      seed: int = 0) -> pd.DataFrame:
    """Calibration of one model's rollouts per state and horizon step, over all starts.

    Columns: the model's labels, ``state``, ``step`` (1 .. S), ``lead`` (s), ``n`` (starts), ``members``
    (rollouts per start), ``cov50``, ``cov90`` (the share of starts whose record lies in the central
    interval), ``spread2`` and ``error2`` (the mean squared ensemble spread and error of the ensemble
    mean, which add up across runs; ``ssr`` is their spread-skill ratio) and ``pit_0 .. pit_9`` (the PIT
    histogram's counts over ten equal bins). ``seed`` seeds the PIT's tie-breaking.
    """
    rng = np.random.default_rng(seed)
    frames = []
    for state in STATES:
        X, y = ro.sim[state], ro.truth[state]
        n, M, S = X.shape
        u = pit(X, y, rng)
        sp, err = spread_skill(X, y)
        c50, c90 = (interval_coverage(X, y, lev, pit_values=u) for lev in (0.5, 0.9))
        df = pd.DataFrame({"model": model_name, "mean": mean, "residual": residual, "method": method, **_labels(ro),
                           "state": state, "step": np.arange(1, S + 1), "lead": np.arange(1, S + 1) * ro.dt,
                           "n": n, "members": M, "cov50": c50.mean(0),
                           "cov90": c90.mean(0), "spread2": np.square(sp).mean(0),
                           "error2": np.square(err).mean(0)})
        df["ssr"] = np.sqrt(df["spread2"] * (M + 1) / M / df["error2"].where(df["error2"] > 0))
        bins = np.minimum((u * PIT_BINS).astype(int), PIT_BINS - 1)
        for b in range(PIT_BINS):
            df[f"pit_{b}"] = (bins == b).sum(0)
        frames.append(df)
    return pd.concat(frames, ignore_index=True)


def _pit_pvalue(counts: np.ndarray) -> float:
    """Chi-square test of a PIT histogram against uniform (NaN without counts)."""
    from scipy.stats import chisquare

    counts = np.asarray(counts, float)
    return float(chisquare(counts).pvalue) if counts.sum() > 0 else float("nan")


def method_by_label(df: pd.DataFrame) -> pd.DataFrame:
    """``df`` with ``method`` replaced by the inference spec's label where a grid recorded one (``inference``),
    so that one method run under several specs (``map`` and ``map-closed-loop``) keeps its rows apart."""
    if "inference" in df and "method" in df and len(df) and df["inference"].notna().all():
        return df.assign(method=df["inference"].astype(str))
    return df


def calibration_summary(cal: pd.DataFrame) -> pd.DataFrame:
    """Per model (and conditioning, mode) and state: 50 % / 90 % coverage over all steps, the spread-skill
    ratio, and the PIT's uniformity p-value (chi-square, ten bins) at the horizon's last step and at its
    middle step, over the starts (steps of one start are correlated; starts are nearly independent)."""
    cal = method_by_label(cal)
    keys = [k for k in ("model", "mean", "residual", "method", "conditioning", "mode", "state") if k in cal]
    pit_cols = [f"pit_{b}" for b in range(PIT_BINS)]
    rows = []
    for key, g in cal.groupby(keys, sort=False):
        steps = sorted(g["step"].unique())
        last, mid = steps[-1], steps[len(steps) // 2]
        w = g["n"].to_numpy(float)
        members = int(g["members"].iloc[0])
        rows.append({**dict(zip(keys, key)), "cov50": float(np.average(g["cov50"], weights=w)),
                     "cov90": float(np.average(g["cov90"], weights=w)),
                     "ssr": spread_skill_ratio(np.sqrt(np.average(g["spread2"], weights=w)),
                                               np.sqrt(np.average(g["error2"], weights=w)), members),
                     "pit_p_last": _pit_pvalue(g.loc[g["step"] == last, pit_cols].sum().to_numpy()),
                     "pit_p_mid": _pit_pvalue(g.loc[g["step"] == mid, pit_cols].sum().to_numpy())})
    return pd.DataFrame(rows)


def decomposition_table(scores: pd.DataFrame, metric: str = "CRPS", states=("v", "s")) -> pd.DataFrame:
    """``metric`` per model and state with the residual off, unconditioned and conditioned (means over starts
    and seeds): rows ``model``, columns ``metric(state) mode``. Models scored in one mode only show ``NaN``
    in the others."""
    if "mode" not in scores:
        scores = scores.assign(mode="conditioned")
    df = scores[(scores["metric"] == metric) & scores["state"].isin(states)]
    if "conditioning" in df:
        df = df[df["conditioning"] == df["conditioning"].iloc[0]] if len(df) else df
    t = df.groupby(["model", "state", "mode"])["value"].mean().unstack(["state", "mode"])
    cols = [(st, m) for st in states for m in ("off", "unconditioned", "conditioned") if (st, m) in t.columns]
    t = t[cols]
    t.columns = [f"{metric}({st}) {m}" for st, m in cols]
    return t


def evaluate_model(model, test: PairTable, samples: int = 200, horizon: float = 10.0, every: float = 5.0,
                   history: int | None = None, seed: int = 0, draws: dict | None = None, method: str = "map",
                   workers: int | None = None, conditioning: str = "exact", decompose: bool = False,
                   calibration: bool = False, limits=None, observed: str = "record"):
    """Simulate and score one fitted model on the test pairs; returns ``(scores, rollouts)``, or
    ``(scores, rollouts, calibration)`` with ``calibration=True``.

    ``method`` (``map``, ``nuts``, ``svi``) labels the scores; ``workers`` and ``conditioning`` are passed to
    :func:`~bayes_cf.simulate.simulate_rollouts`, and so are ``limits`` (a
    :class:`~bayes_cf.simulate.PhysicalLimits`), and ``observed``: the rollouts scored are draws of the record
    (``record``, the default: the simulated states plus the fitted observation noise) or the latent states
    (``latent``). ``decompose`` also scores the model with the residual unconditioned and off (same seed); the
    rollouts returned are the conditioned ones.
    """
    spec = model.spec
    modes = RESIDUAL_MODES if decompose else ("conditioned",)
    scores, cals, main = [], [], None
    for mode in modes:
        ro = simulate_rollouts(model, test, samples=samples, horizon=horizon, every=every, history=history, seed=seed,
                               draws=draws, workers=workers, conditioning=conditioning, residual=mode,
                               limits=limits, observed=observed)
        scores.append(score_rollouts(ro, spec.name, spec.mean, spec.residual, method))
        if calibration:
            cals.append(calibration_frame(ro, spec.name, spec.mean, spec.residual, method, seed=seed))
        if mode == "conditioned":
            main = ro
    scores = pd.concat(scores, ignore_index=True)
    if calibration:
        return scores, main, pd.concat(cals, ignore_index=True)
    return scores, main


#: What an evaluation folder holds (see :class:`~bayes_cf.runfolder.EvalFolder`).
EVAL_OUTPUTS = EvalFolder.OUTPUTS


def evaluate_run(run_dir, table: PairTable, out_dir, samples: int = 200, horizon: float = 10.0, seed: int = 0,
                 workers: int | None = None, conditioning: str = "exact", decompose: bool = False, limits=None,
                 overwrite: bool = False, lock: bool = True, fitted=None, observed: str = "record"):
    """Evaluate the model fitted in ``run_dir`` and write its scores and calibration to ``out_dir``.

    The test pairs are the run's own test split when ``table`` is the data it was fitted on (same hash),
    else every pair of ``table``. A Bayesian run (with ``posterior.nc``) gives each rollout its own
    posterior draw. Returns ``(scores, rollouts, which)`` with ``which`` saying which pairs were used.
    ``out_dir`` is locked while written (``lock=False`` when the caller holds a lock above it); one that
    holds an evaluation of another run or protocol is refused unless ``overwrite``. ``fitted`` is the run
    already loaded (:func:`~bayes_cf.fitting.load_run`), so a caller that needs the model too reads it once.
    ``observed`` is what the rollouts scored are (:func:`evaluate_model`), recorded in the summary.
    """
    from bayes_cf.runfolder import check_identity, clear, ensure_folder, locked

    protocol = {"samples": int(samples), "horizon": float(horizon), "seed": int(seed), "conditioning": conditioning,
                "decompose": bool(decompose), "data_hash": table.content_hash(),
                "limits": None if limits is None else limits.to_dict(), "observed": observed}
    want = {"run": str(Path(run_dir).resolve()), "protocol": protocol}
    if fitted is None:  # read once; no run folder, or a damaged file, is bad input before anything is written
        from bayes_cf.fitting import load_run

        fitted = load_run(run_dir)

    def work():
        if check_identity(out_dir, EvalFolder.SUMMARY, want, overwrite, "evaluation"):
            clear(out_dir, EVAL_OUTPUTS)
        return _evaluate_run(run_dir, table, out_dir, samples, horizon, seed, workers, conditioning, decompose,
                             limits, protocol, fitted)

    if not lock:
        ensure_folder(out_dir)
        return work()
    with locked(out_dir, "evaluation folder"):
        return work()


def _evaluate_run(run_dir, table, out_dir, samples, horizon, seed, workers, conditioning, decompose, limits,
                  protocol, fitted):
    from bayes_cf.errors import DataError

    run, fit, model = fitted.folder.path, fitted.record, fitted.model
    draws = None
    if fitted.posterior is not None:
        from bayes_cf.fitting.inference_data import posterior_draws

        draws = posterior_draws(fitted.posterior, samples, seed)
    if protocol["data_hash"] == fit["data"].get("hash"):
        test = table.subset(fit["split"].get("test", []), name=f"{table.name}[test]")
        which = "the fit's test pairs"
    else:
        test, which = table, "every pair of SOURCE (not the data the model was fitted on)"
    if len(test) == 0:
        raise DataError(table.name, "no test pairs to evaluate on")
    method = fitted.method
    scores, ro, cal = evaluate_model(model, test, samples=samples, horizon=horizon, seed=seed, draws=draws,
                                     method=method, workers=workers, conditioning=conditioning, decompose=decompose,
                                     calibration=True, limits=limits, observed=protocol["observed"])
    from bayes_cf.evaluation.intervals import interval_records, score_intervals
    from bayes_cf.evaluation.log_score import LOG_SCORE, as_scores, log_scores
    from bayes_cf.model.diagnostics import mean_diagnostics

    md = mean_diagnostics(model, test)
    # a Bayesian fit's posterior predictive density over as many draws as its rollouts take, at most 100
    logs = log_scores(model, test, method=method, posterior=fitted.posterior, draws=min(int(samples), 100),
                      seed=seed)
    atomic_write_parquet(EvalFolder(out_dir).log_scores, logs)
    log_iv = interval_records(score_intervals(as_scores(logs), metrics=[LOG_SCORE])) if len(logs) else []
    write_scores(scores, out_dir, {"model": model.spec.name, "run": str(run.resolve()), "pairs": which,
                                   "rollouts": ro.summary(), "conditioning": conditioning, "decompose": decompose,
                                   "protocol": protocol, "mean_diagnostics": md, "log_score": log_iv},
                 calibration=cal)
    return scores, ro, which


METHOD_ORDER = ("oracle", "map", "nuts", "svi")


def column_label(mean: str, method: str | None = None) -> str:
    """The summary table's column of a mean model fitted by ``method`` (MAP columns carry no suffix)."""
    label = MEAN_LABEL.get(mean, mean)
    if method == "oracle":
        return "Oracle (the truth)"
    return label if method in (None, "map") else f"{label} ({method.upper()})"


def summary_numbers(scores: pd.DataFrame) -> pd.DataFrame:
    """Means over starts, then mean, standard deviation and count across seeds, per table cell.

    One row per ``metric, state, mean, method, residual`` with ``value`` (the mean across seeds of the
    per-seed mean over starts), ``sd`` (across seeds; NaN with one seed) and ``seeds``. Where a grid ran one
    method under several inference specs (an ``inference`` column of labels, e.g. ``map`` and
    ``map-closed-loop``), ``method`` is the label, so that each spec keeps a column of its own.
    """
    df = scores
    if "mode" in df:  # the protocol's numbers: the residual conditioned on the record
        df = df[df["mode"] == "conditioned"]
    df = df[df["metric"].isin(list(METRICS))]
    if "method" not in df:
        df = df.assign(method="map")
    df = method_by_label(df)
    if "seed" not in df:
        df = df.assign(seed=0)
    keys = ["metric", "state", "mean", "method", "residual"]
    per_seed = df.groupby(keys + ["seed"])["value"].mean()
    agg = per_seed.groupby(level=keys).agg(["mean", "std", "count"])
    agg.columns = ["value", "sd", "seeds"]
    return agg.reset_index()


def summary_table(scores: pd.DataFrame, digits: int = 3, spread: bool | None = None,
                  mark: tuple[str, str] | None = None, se: bool | None = None) -> pd.DataFrame:
    """The paper's layout: rows ``metric(state)``, columns mean models, cells ``Gibbs / Matérn / SE / white``.

    Each number is the mean over starts (and over seeds, when the table has a ``seed`` column); a residual
    a model was not run with shows as ``-``. Mean models fitted by NUTS or SVI (a ``method`` column) get
    columns of their own. ``se`` adds the standard error over test pairs in parentheses
    (:func:`~bayes_cf.evaluation.intervals.score_intervals`; default: when the scores have a ``pair``
    column); ``spread`` adds ``±`` the standard deviation across seeds (default: when there are several).
    ``mark = (before, after)`` wraps the best (lowest) number of a row, e.g. ``("**", "**")``, where its lead
    over the runner-up is outside their paired 95 % interval over test pairs (without a ``pair`` column:
    always); models scored on different test pairs are ranked apart (each set of pairs can have its best),
    and a row whose best is not distinguishable from its runner-up has no mark.
    """
    from bayes_cf.evaluation.intervals import best_distinguishable, score_intervals

    nums = summary_numbers(scores)
    if spread is None:
        spread = bool((nums["seeds"] > 1).any())
    by_pair = "pair" in scores
    se = by_pair if se is None else (se and by_pair)
    errors = {}
    if se:
        iv = score_intervals(scores, draws=0)  # the standard errors only
        errors = {(r.metric, r.state, r.mean, r.method, r.residual): r.se for r in iv.itertuples()}
    leads = best_distinguishable(scores) if mark and by_pair else {}
    clear_best = {(metric, state, *key) for (metric, state), found in leads.items() for key, _, ok in found if ok}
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
            if by_pair:  # the best of each set of test pairs that leads its runner-up beyond their interval
                best_keys = {k for k in keys if k in clear_best}
            else:
                best_keys = {next((k for k in keys if k in cell and cell[k][0] == best), None)}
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
                    if se and errors.get(key, float("nan")) == errors.get(key, float("nan")):  # NaN: < 2 pairs
                        text += f" ({errors[key]:.{digits}f})"
                    if spread and sd == sd:  # NaN with a single seed
                        text += f"±{sd:.{digits}f}"
                    if mark and key in best_keys:
                        text = f"{mark[0]}{text}{mark[1]}"
                    cells.append(text)
                row[column_label(m, meth)] = " / ".join(cells)
            rows.append(row)
    return pd.DataFrame(rows).set_index("")


def write_scores(scores: pd.DataFrame, out_dir, extra: dict | None = None,
                 calibration: pd.DataFrame | None = None) -> dict:
    """Write ``scores.csv``, ``scores.parquet``, ``summary.md``, ``summary.json`` and ``comparisons.csv``/
    ``.parquet`` atomically, and with ``calibration`` also ``calibration.csv`` and ``calibration.parquet`` (and its
    summary in both). The summaries give every score with its uncertainty over test pairs and the paired
    comparisons (:func:`~bayes_cf.evaluation.intervals.uncertainty`)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ev = EvalFolder(out_dir)
    atomic_write_text(ev / ev.SCORES_CSV, scores.to_csv(index=False))
    atomic_write_parquet(ev.scores, scores)
    from bayes_cf.evaluation.intervals import uncertainty

    table = summary_table(scores)
    rule = ", ".join(sorted(scores["conditioning"].unique())) if "conditioning" in scores else "exact"
    note = ("Cells: Gibbs / Matérn-5/2 / SE / white noise; each the mean over forecast starts, with its standard "
            f"error over test pairs in parentheses. Lower is better. Residual conditioning: {rule}.")
    unc = uncertainty(scores)
    parts = [markdown_table(table), note, *unc["markdown"]]
    summary = {**(extra or {}), **unc["json"]}
    atomic_write_text(ev / ev.COMPARISONS_CSV, unc["comparisons"].to_csv(index=False))
    atomic_write_parquet(ev.comparisons, unc["comparisons"])
    if calibration is not None:
        atomic_write_text(ev / ev.CALIBRATION_CSV, calibration.to_csv(index=False))
        atomic_write_parquet(ev.calibration, calibration)
        cs = calibration_summary(calibration)
        summary["calibration"] = cs.to_dict(orient="records")
        shown = cs[cs["mode"] == "conditioned"] if "mode" in cs else cs
        parts += ["Calibration (conditioned rollouts; nominal 0.50 and 0.90 coverage, spread-skill ratio 1, "
                  "PIT p-values of a chi-square test of uniformity at the last and middle step of the horizon):",
                  markdown_table(shown.set_index("model")[["state", "cov50", "cov90", "ssr", "pit_p_last",
                                                           "pit_p_mid"]].round(3))]
    if "mode" in scores and scores["mode"].nunique() > 1:
        parts += ["Decomposition (CRPS with the residual off, unconditioned, conditioned):",
                  markdown_table(decomposition_table(scores).round(3))]
    atomic_write_text(ev / ev.SUMMARY_MD, "\n\n".join(parts) + "\n")
    agg = scores.groupby(["model", "mode", "state", "metric"] if "mode" in scores else ["model", "state", "metric"])
    summary["by_model"] = agg["value"].agg(["mean", "std", "count"]).reset_index().to_dict(orient="records")
    atomic_write_json(ev.summary, summary)
    return summary


def markdown_table(df: pd.DataFrame) -> str:
    """A pipe table of a frame with its index as the first column."""
    head = [str(df.index.name or "")] + [str(c) for c in df.columns]
    rows = [[str(i)] + [str(v) for v in r] for i, r in zip(df.index, df.to_numpy())]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)
