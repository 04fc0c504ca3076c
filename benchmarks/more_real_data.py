"""Does more real driving help the demo's closed-loop neural cells? fhwa-hv alone against fhwa-hv + fhwa-acc.

The demo's closed-loop DeepAR + Gibbs and MLP + Gibbs cells (``bayes_cf.demo.demo_cells``, the full protocol:
200 rollouts per start, a 100-vehicle, 1,000 s platoon) trained either on the demo's own split of fhwa-hv, or
on that split's training and validation pairs plus fhwa-acc's 49 pairs (split 70/30 by the same seed; none is
a test pair). Both score on the demo's ten fhwa-hv test pairs, so their CRPS compare directly.

No spec key draws the test pairs from one of two sets, so this script fixes the split itself: it replaces
``bayes_cf.fitting.map.split_for``, the function a MAP fit asks for its split, by one that returns the split
above (the run's ``fit.json`` records its pairs as usual). One JSON line per cell::

    cd benchmarks && ../.venv/bin/python more_real_data.py --data both hv --out ../runs/more-real-data
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

MODELS = ("deepar-gibbs", "mlp-gibbs")


def _tables(which: str):
    import pandas as pd

    from bayes_cf.data import load
    from bayes_cf.data.split import Split, split_pairs
    from bayes_cf.data.table import PairTable
    from bayes_cf.demo import SPLIT

    hv = load("fhwa-hv")
    if which == "hv":
        return hv, None
    acc = load("fhwa-acc")
    both = PairTable(pd.concat([hv.frame, acc.frame], ignore_index=True), pd.concat([hv.meta, acc.meta]), hv.dt,
                     name="fhwa-hv+fhwa-acc", info=dict(hv.info))

    def split_for(inference_spec, data, seed):
        ref = split_pairs(hv, seed=seed, **SPLIT)  # the demo's split of fhwa-hv
        extra = split_pairs(acc, n_test=0, val_fraction=SPLIT["val_fraction"], seed=seed)
        return Split(data.subset(ref.train.pair_ids + extra.train.pair_ids, f"{data.name}[train]"),
                     data.subset(ref.val.pair_ids + extra.val.pair_ids, f"{data.name}[val]"),
                     data.subset(ref.test.pair_ids, f"{data.name}[test]"))
    return both, split_for


def one(job) -> dict:
    model, which, out = job
    import pandas as pd

    import bayes_cf.fitting.map as fitting_map
    from bayes_cf.demo import demo_cells, demo_protocol
    from bayes_cf.experiment.grid import run_cell

    table, split_for = _tables(which)
    if split_for is not None:
        fitting_map.split_for = split_for
    cell = next(c for c in demo_cells(False, 0) if c.label == "map-closed-loop" and c.model.name == model)
    t0 = time.perf_counter()
    rec = run_cell(cell, table, Path(out) / f"{model}-{which}", demo_protocol(False), threads=1)
    if rec["status"] != "done":
        return {"model": model, "data": which, "status": rec["status"], "error": rec.get("error")}
    scores = pd.read_parquet(Path(out) / f"{model}-{which}" / "scores.parquet")
    crps = scores[(scores["metric"] == "CRPS") & (scores["mode"] == "conditioned")].groupby("state")["value"].mean()
    fit = json.loads((Path(out) / f"{model}-{which}" / "run" / "fit.json").read_text())
    plat = rec["platoon"]
    return {"model": model, "data": table.name, "train_hours": rec["train_hours"],
            "crps_v": round(float(crps["v"]), 4), "crps_s": round(float(crps["s"]), 4),
            "platoon_contacts": plat["collisions"], "followers_in_contact": plat["vehicles_collided"],
            "amplification": round(float(plat["last_vehicle_amplification"]), 3),
            "outside_training_share": plat["outside_training_share"], "leader_speeds": plat["leader_speeds"],
            "rollout_contacts": rec["rollouts"]["collisions"], "rollouts": rec["rollouts"]["rollouts"],
            "test_explained_variance": (rec["mean_diagnostics"].get("test") or {}).get("explained_variance"),
            "best_epoch": fit.get("best_epoch"), "epochs": len(fit.get("history", [])),
            "minutes": round((time.perf_counter() - t0) / 60, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
    ap.add_argument("--data", nargs="+", default=["both", "hv"], choices=("both", "hv"))
    ap.add_argument("--out", default="../runs/more-real-data")
    ap.add_argument("--workers", type=int, default=2, help="cells at once, one torch thread each")
    args = ap.parse_args()
    jobs = [(m, d, args.out) for d in args.data for m in args.models]
    with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as ex:
        for rec in ex.map(one, jobs):
            print(json.dumps(rec), flush=True)


if __name__ == "__main__":
    main()
