"""The demo study on the bundled data: the main job of ``python3 tasks.py demo`` / ``bayes-cf demo``.

On ``fhwa-hv`` (split by pair with the paper's protocol): the twelve MAP fits (DeepAR, MLP, IDM x Gibbs,
Matérn-5/2, SE, white) under the paper's objective, DeepAR + Gibbs, MLP + Gibbs and IDM + SE again under the
closed-loop objective (the shipped ``map-closed-loop`` spec) beside the IDM with a bounded MLP correction
(``hybrid-gibbs``, :class:`~bayes_cf.means.HybridMean`) under the same objective, the pooled Bayesian IDM by
NUTS with the SE and the Gibbs residual, IDM + SE by SVI with the mean-field, low-rank and full-rank guides,
the evaluation protocol on the test pairs (RMSE, CRPS, energy score of a, v, s), and six of the MAP models again
cross-validated in five folds of every pair longer than 25 s (``map-cv``) beside IDM + Matérn-5/2 with
Student-t observation noise (``idm-matern52-t``), a platoon per model, every model on SUMO's ring road
(22 vehicles on 230 m for 300 s, beside SUMO's own IDM, EIDM and Krauss; where the ``bayes_cf[sumo]`` extra
is installed, as ``python3 tasks.py`` installs it), and the report
(``report.html``, self-contained, and ``report.md``) with every score's interval over test pairs and the
paired comparisons. It is an ablation grid of fifty-six cells run on a Dask
``LocalCluster`` (:func:`~bayes_cf.experiment.run_grid`), so an interrupted demo resumes: finished cells
are skipped, an interrupted MAP fit continues from its checkpoint.

``quick=True`` is the small version tests and CI run (few epochs, few samples, tiny NUTS).

It reads the specs the package ships (:data:`~bayes_cf.specs.MODELS_DIR`), so it runs from any folder of an
installed copy. It sits above the report (it builds one) and below the command line.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

from bayes_cf.data import load
from bayes_cf.experiment.grid import Cell, Protocol, run_grid
from bayes_cf.provenance import atomic_write_json, provenance
from bayes_cf.reporting import build_report
from bayes_cf.runfolder import GridFolder
from bayes_cf.specs import INFERENCE_DIR, MODELS_DIR, RESIDUALS, load_inference_spec, load_model_spec

__all__ = ["demo_cells", "run_demo"]

#: The paper's mean models (the twelve MAP cells with its four residuals)
PAPER_MEANS = ("deepar", "mlp", "idm")
#: fhwa-hv has 15 pairs longer than 50 s: ten of them, drawn with the seed, are the test pairs
SPLIT = {"n_test": 10, "min_test_duration": 50.0, "val_fraction": 0.3}
#: The cross-validated cells: five folds of the 38 pairs longer than 25 s (a 25 s pair holds at least one
#: start with its history and a 10 s horizon), each tested once, fitting on the other pairs
CV_SPLIT = {"folds": 5, "min_test_duration": 25.0, "val_fraction": 0.3, "group": "pair"}
#: The models the demo cross-validates: the IDM with every residual, IDM + Matérn-5/2 again with Student-t
#: observation noise, and DeepAR and the MLP with Gibbs
CV_MODELS = ("idm-gibbs", "idm-matern52", "idm-matern52-t", "idm-se", "idm-white", "deepar-gibbs", "mlp-gibbs")
#: The quick version's cross-validated models
QUICK_CV_MODELS = ("idm-se", "idm-white", "idm-matern52-t")


def demo_cells(quick: bool = False, seed: int = 0) -> list[Cell]:
    """The demo's cells: twelve MAP fits, four closed-loop MAP fits (DeepAR + Gibbs, MLP + Gibbs, IDM + SE,
    IDM + MLP correction with Gibbs), the pooled Bayesian IDM by NUTS (SE, Gibbs) and IDM + SE by SVI with
    three guides, on one split of ten test pairs; and seven models (:data:`CV_MODELS`) cross-validated in five
    folds of the 38 pairs longer than 25 s (``map-cv``; ``quick``: :data:`QUICK_CV_MODELS` in three folds of the
    15 pairs longer than 50 s)."""
    models_dir, inf_dir = MODELS_DIR, INFERENCE_DIR
    map_spec = load_inference_spec(inf_dir / "map.toml")
    map_spec = replace(map_spec, split=replace(map_spec.split, **SPLIT))
    closed = load_inference_spec(inf_dir / "map-closed-loop.toml")
    closed = replace(closed, split=replace(closed.split, **SPLIT))
    if quick:  # eight spans per optimiser step only here, to keep the small version fast (recorded in its specs)
        map_spec = replace(map_spec, map=replace(map_spec.map, max_epochs=3, patience=3, batch_size=8))
        closed = replace(closed, map=replace(closed.map, max_epochs=3, patience=3, batch_size=8))
    nuts_spec = load_inference_spec(inf_dir / "nuts.toml")
    nuts_spec = replace(nuts_spec, split=replace(nuts_spec.split, **SPLIT))
    # the spec's own four chains of 500 + 500 on the closed-form potential
    if quick:
        nuts_spec = replace(nuts_spec, nuts=replace(nuts_spec.nuts, chains=2, warmup=30, draws=30, max_tree_depth=5),
                            bayes=replace(nuts_spec.bayes, n_segments=6, segment_length=30,
                                          posterior_predictive_draws=10),
                            map=replace(nuts_spec.map, max_epochs=3, patience=3, batch_size=8))
    cells = [Cell(load_model_spec(models_dir / f"{m}-{r}.toml"), map_spec, seed, "map")
             for m in PAPER_MEANS for r in RESIDUALS]
    cells += [Cell(load_model_spec(models_dir / f"{m}.toml"), closed, seed, "map-closed-loop")
              for m in ("deepar-gibbs", "mlp-gibbs", "idm-se", "hybrid-gibbs")]
    cells += [Cell(load_model_spec(models_dir / f"idm-{r}.toml"), nuts_spec, seed, "nuts") for r in ("se", "gibbs")]
    # SVI beside NUTS on the same segments: the report's table says how far each guide lands from NUTS
    svi_spec = load_inference_spec(inf_dir / "svi.toml")
    svi_spec = replace(svi_spec, split=replace(svi_spec.split, **SPLIT), bayes=nuts_spec.bayes)
    if quick:
        svi_spec = replace(svi_spec, svi=replace(svi_spec.svi, steps=200, draws=100))
    cells += [Cell(load_model_spec(models_dir / "idm-se.toml"), replace(svi_spec, svi=replace(svi_spec.svi, guide=g)),
                   seed, f"svi-{g}") for g in ("normal", "lowrank", "multivariate_normal")]
    # cross-validated MAP fits: every eligible pair a test pair once, pooled by pair into one column per model
    cv = replace(map_spec, split=replace(map_spec.split, **(CV_SPLIT if not quick else
                                                            {**CV_SPLIT, "folds": 3, "min_test_duration": 50.0})))
    for name in (CV_MODELS if not quick else QUICK_CV_MODELS):
        cells += [Cell(load_model_spec(models_dir / f"{name}.toml"), replace(cv, split=replace(cv.split, fold=k)),
                       seed, "map-cv") for k in range(cv.split.folds)]
    return cells


def demo_protocol(quick: bool = False) -> Protocol:
    """The demo's protocol; the full demo also drives every model on SUMO's ring for 300 s where the
    ``bayes_cf[sumo]`` extra is installed (:func:`bayes_cf.sumo.study.sumo_study`)."""
    if quick:
        return Protocol(samples=20, platoon_vehicles=10, platoon_duration=300.0, example_rollouts=20, decompose=True)
    from bayes_cf.sumo.engine import sumo_version

    return Protocol(samples=200, platoon_vehicles=100, platoon_duration=1000.0, example_rollouts=100, decompose=True,
                    sumo="ring" if sumo_version() else "", sumo_duration=300.0)


def run_demo(out="reports/demo", quick: bool = False, seed: int = 0, quiet: bool = False,
             workers: int | None = None, scheduler: str | None = None, overwrite: bool = False,
             force: bool = False) -> dict:
    """Run the demo study and write its report; returns its summary (also ``demo.json`` in ``out``).
    ``overwrite`` recomputes the finished cells of ``out`` that other code or settings computed (see
    :func:`~bayes_cf.experiment.run_grid`); ``force`` allows more ``workers`` than cores."""
    t_start = time.perf_counter()
    out = Path(out)
    table = load("fhwa-hv")
    cells = demo_cells(quick, seed)
    result = run_grid(cells, table, out, demo_protocol(quick), scheduler=scheduler, workers=workers, quiet=quiet,
                      overwrite=overwrite, force=force)
    t0 = time.perf_counter()
    report = build_report(out, title="bayes_cf demo study: stochastic car-following on the bundled FHWA pairs")
    report_s = round(time.perf_counter() - t0, 2)
    recs = {f"{r['name']}": r for r in result.records}
    summary = {
        "data": {"name": table.name, "hash": table.content_hash(), "pairs": len(table), "dt": table.dt},
        "seed": seed, "quick": quick, "protocol": demo_protocol(quick).to_dict(),
        "cells": {k: {"status": r.get("status"), "wall_seconds": r.get("wall_seconds", {}).get("total"),
                      **({"error": r["error"]} if r.get("error") else {})} for k, r in recs.items()},
        "nuts": {k: {kk: r.get("diagnostics", {}).get(kk) for kk in ("divergences", "max_r_hat", "min_ess_bulk", "bfmi")}
                 for k, r in recs.items() if r.get("method") == "nuts"},
        "platoon": recs.get(f"deepar-gibbs-map-s{seed}", {}).get("platoon"),
        "report": {"html": report["html"], "markdown": report["markdown"], "figures": report["figures"]},
        "wall_seconds": {"report": report_s, "total": round(time.perf_counter() - t_start, 2)},
        "provenance": provenance(),
    }
    atomic_write_json(GridFolder(out).demo, summary)
    if not quiet:
        print(f"[demo] report: {report['html']} (and {report['markdown']})", flush=True)
    summary["result"] = result
    return summary
