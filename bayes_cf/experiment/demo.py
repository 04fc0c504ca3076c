"""The demo study on the bundled data: the main job of ``python3 tasks.py demo`` / ``bayes-cf demo``.

On ``fhwa-hv`` (split by pair with the paper's protocol): the twelve MAP fits (DeepAR, MLP, IDM x Gibbs,
Matérn-5/2, SE, white), the pooled Bayesian IDM by NUTS with the SE and the Gibbs residual, the
evaluation protocol on the test pairs (RMSE, CRPS, energy score of a, v, s), a platoon driven by the
DeepAR + Gibbs model, and a Markdown report with the summary table in the paper's layout, the NUTS
diagnostics and the provenance. Every fit lives in its own run folder, so an interrupted demo resumes:
finished fits and evaluations are read back, an interrupted MAP fit continues from its checkpoint.

``quick=True`` is the small version tests and CI run (few epochs, few samples, tiny NUTS).
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import pandas as pd

from bayes_cf.data import load
from bayes_cf.evaluate import evaluate_run, markdown_table, summary_table
from bayes_cf.fitting import fit_bayes, fit_map, load_fitted
from bayes_cf.provenance import atomic_write_bytes, atomic_write_json, atomic_write_text, provenance
from bayes_cf.simulate import TrapezoidLeader, simulate_platoon
from bayes_cf.specs import MEANS, RESIDUALS, load_inference_spec, load_model_spec

__all__ = ["run_demo"]

ROOT = Path(__file__).resolve().parents[2]


def _spec_dirs():
    models, inference = ROOT / "models", ROOT / "inference"
    if not models.is_dir():
        raise FileNotFoundError("the demo reads the specs in models/ and inference/ of a checkout")
    return models, inference


def _log(quiet: bool, msg: str) -> None:
    if not quiet:
        print(f"[demo] {msg}", flush=True)


def run_demo(out="reports/demo", quick: bool = False, seed: int = 0, quiet: bool = False) -> dict:
    """Run the demo study; returns its summary (also written to ``out/demo.json``)."""
    t_start = time.perf_counter()
    out = Path(out)
    models_dir, inf_dir = _spec_dirs()
    table = load("fhwa-hv")
    map_spec = load_inference_spec(inf_dir / "map.toml")
    split_kw = {"n_test": 10, "min_test_duration": 50.0, "val_fraction": 0.3}  # fhwa-hv has 15 pairs > 50 s
    map_spec = replace(map_spec, split=replace(map_spec.split, **split_kw))
    samples = 20 if quick else 200
    if quick:
        map_spec = replace(map_spec, map=replace(map_spec.map, max_epochs=3, patience=3))
    wall = {}
    frames = []
    for mean in MEANS:
        for residual in RESIDUALS:
            name = f"{mean}-{residual}"
            spec = load_model_spec(models_dir / f"{name}.toml")
            run = out / "runs" / f"{name}-map"
            t0 = time.perf_counter()
            if not ((run / "model.pt").exists() and (run / "fit.json").exists()):
                fit_map(spec, map_spec, table, out_dir=run, seed=seed, quiet=quiet)
            load_fitted(run, spec)  # the run folder must hold this spec's fit
            frames.append(_evaluate(run, table, samples, seed))
            wall[f"{name}-map"] = round(time.perf_counter() - t0, 2)
            _log(quiet, f"{name} (MAP): done in {wall[f'{name}-map']} s")

    nuts_spec = load_inference_spec(inf_dir / "nuts.toml")
    nuts_spec = replace(nuts_spec, split=replace(nuts_spec.split, **split_kw))
    # two chains of 300 + 300 keep the full demo inside its 30 minutes on two cores
    nuts_spec = replace(nuts_spec, nuts=replace(nuts_spec.nuts, chains=2, warmup=300, draws=300))
    if quick:
        nuts_spec = replace(nuts_spec, nuts=replace(nuts_spec.nuts, chains=2, warmup=30, draws=30, max_tree_depth=5),
                            bayes=replace(nuts_spec.bayes, n_segments=6, segment_length=30,
                                          posterior_predictive_draws=10),
                            map=replace(nuts_spec.map, max_epochs=3, patience=3))
    diagnostics = {}
    for residual in ("se", "gibbs"):
        name = f"idm-{residual}"
        run = out / "runs" / f"{name}-nuts"
        t0 = time.perf_counter()
        spec = load_model_spec(models_dir / f"{name}.toml")
        if not ((run / "posterior.nc").exists() and (run / "diagnostics.json").exists()):
            fit_bayes(spec, nuts_spec, table, out_dir=run, seed=seed, quiet=quiet)
        load_fitted(run, spec)
        diag = json.loads((run / "diagnostics.json").read_text())
        scores = _evaluate(run, table, samples, seed)  # each rollout with its own posterior draw
        scores["model"] = f"{name} (NUTS)"
        scores["mean"] = "idm-bayes"
        frames.append(scores)
        diagnostics[name] = {k: diag.get(k) for k in ("divergences", "max_r_hat", "min_ess_bulk", "bfmi",
                                                      "prior_predictive_check")}
        diagnostics[name]["summary"] = diag.get("summary")
        wall[f"{name}-nuts"] = round(time.perf_counter() - t0, 2)
        _log(quiet, f"{name} (NUTS): done in {wall[f'{name}-nuts']} s")

    scores = pd.concat(frames, ignore_index=True)
    import io

    buf = io.BytesIO()
    scores.to_parquet(buf, index=False)
    atomic_write_bytes(out / "scores.parquet", buf.getvalue())
    atomic_write_text(out / "scores.csv", scores.to_csv(index=False))
    table_md = markdown_table(summary_table(scores[scores["mean"] != "idm-bayes"]))
    bayes_md = markdown_table(_bayes_rows(scores))

    t0 = time.perf_counter()
    model = load_fitted(out / "runs" / "deepar-gibbs-map")
    leader = TrapezoidLeader()
    n_veh, duration = (10, 300.0) if quick else (100, 1000.0)
    platoon = simulate_platoon(model, n_vehicles=n_veh, duration=duration, leader=leader, seed=seed)
    ss = platoon.string_stability()
    buf = io.BytesIO()
    platoon.time_space(every=5).to_parquet(buf, index=False)
    atomic_write_bytes(out / "platoon_time_space.parquet", buf.getvalue())
    atomic_write_text(out / "platoon_string_stability.csv", ss.to_csv(index=False))
    wall["platoon"] = round(time.perf_counter() - t0, 2)

    summary = {
        "data": {"name": table.name, "hash": table.content_hash(), "pairs": len(table), "dt": table.dt},
        "seed": seed, "quick": quick, "samples_per_start": samples,
        "specs": {"map": map_spec.to_dict(), "nuts": nuts_spec.to_dict()},
        "nuts": {k: {kk: vv for kk, vv in v.items() if kk != "summary"} for k, v in diagnostics.items()},
        "platoon": {**platoon.info, "vehicles": n_veh, "duration_s": duration,
                    "last_vehicle_amplification": float(ss["amplification"].iloc[-1])},
        "wall_seconds": {**wall, "total": round(time.perf_counter() - t_start, 2)},
        "provenance": provenance(),
    }
    atomic_write_json(out / "demo.json", summary)
    atomic_write_text(out / "report.md", _report(summary, table_md, bayes_md, diagnostics, ss))
    _log(quiet, f"report: {out / 'report.md'}")
    return summary


def _evaluate(run: Path, table, samples: int, seed: int) -> pd.DataFrame:
    """The run's scores on its test pairs: read back when an earlier demo wrote them."""
    path = run / "eval" / "scores.parquet"
    if path.exists():
        return pd.read_parquet(path)
    return evaluate_run(run, table, run / "eval", samples=samples, seed=seed)[0]


def _bayes_rows(scores: pd.DataFrame) -> pd.DataFrame:
    sub = scores[scores["mean"] == "idm-bayes"]
    piv = sub.groupby(["metric", "state", "model"])["value"].mean().unstack("model")
    piv.index = [f"{m}({s})" for m, s in piv.index]
    return piv.round(3)


def _report(summary, table_md, bayes_md, diagnostics, ss) -> str:
    lines = ["# bayes_cf demo study", "",
             f"Data: bundled `{summary['data']['name']}` ({summary['data']['pairs']} pairs, step "
             f"{summary['data']['dt']} s, hash `{summary['data']['hash'][:16]}`); seed {summary['seed']}; "
             f"{summary['samples_per_start']} rollouts per start; quick = {summary['quick']}.", "",
             "## 10-second stochastic simulations (the paper's Table 3 layout)", "",
             "Cells: Gibbs / Matérn-5/2 / SE / white noise, means over forecast starts on the test pairs "
             "(MAP fits). Lower is better.", "", table_md, "",
             "## Pooled Bayesian IDM (NUTS), each rollout with its own posterior draw", "", bayes_md, ""]
    for name, d in diagnostics.items():
        lines += [f"### {name}: NUTS diagnostics", "",
                  f"divergences {d['divergences']}, max R-hat {d['max_r_hat']:.3f}, min bulk ESS "
                  f"{d['min_ess_bulk']:.0f}, BFMI {', '.join(f'{b:.2f}' for b in d['bfmi'] or [])}", ""]
        if d.get("summary"):
            df = pd.DataFrame(d["summary"]).set_index("parameter")
            cols = [c for c in ("mean", "sd", "hdi_3%", "hdi_97%", "r_hat", "ess_bulk", "ess_tail") if c in df]
            lines += [markdown_table(df[cols].round(3)), ""]
        if d.get("prior_predictive_check"):
            lines += [f"Prior predictive check: {json.dumps(d['prior_predictive_check'])}", ""]
    pl = summary["platoon"]
    lines += ["## Platoon", "",
              f"{pl['vehicles']} vehicles behind a trapezoidal leader for {pl['duration_s']:.0f} s with "
              f"{pl['model']}: collisions {pl['collisions']}, speed-clipped steps {pl['speed_clipped_steps']}; "
              "speed-oscillation amplitude along the platoon (amplification relative to the leader):", "",
              markdown_table(ss.set_index("vehicle").iloc[:: max(len(ss) // 10, 1)].round(3)), "",
              "## Provenance", "", "```json", json.dumps({k: summary[k] for k in ("provenance", "wall_seconds")},
                                                        indent=2), "```", ""]
    return "\n".join(lines)
