"""Gaussian against Student-t observation noise on a synthetic truth with planted glitches.

The truth is ``synthetic:idm-se`` with speed and position noise ``--noise`` (m/s, m) and glitches: a share
``--glitch-rate`` of the speed and position updates jump by ``+-glitch-size``. The shipped IDM + SE spec
(multi-state likelihood) is fitted by MAP under both noise families on the same data, split and seed, and
each line printed is one fit: its IDM and kernel parameters, their errors relative to the truth, the largest
of them, and the wall time. ``--glitch-rate 0`` gives the clean truth, where the two families should agree.

    cd benchmarks && ../.venv/bin/python robust_noise.py [--hours 0.5] [--glitch-rate 0.01] [--glitch-size 0.2]

``--record fhwa-hv`` fits the shipped spec (``--model``, IDM + SE by default) with the shipped ``map`` inference
spec on a bundled record instead, once per ``--seeds`` and family, and prints the kept epoch, the validation
criterion of every epoch and the fitted parameters:

    cd benchmarks && ../.venv/bin/python robust_noise.py --record fhwa-hv --seeds 0 1 2

With ``--shuffle-seeds 0 1 2`` the split stays that of ``--seeds``' first seed and only the order of the spans
changes (``[map] shuffle_seed``): each line then also gives the kept epoch's validation NLL per pair with its
95 % bootstrap interval over the validation pairs, and the log score of the test pairs with its interval (the
epoch-selection check: do the kept epochs, and what they score, depend on the shuffle?).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

from common import emit

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bayes_cf.data import load  # noqa: E402
from bayes_cf.fitting import fit_map  # noqa: E402
from bayes_cf.fitting.map import fitted_parameters  # noqa: E402
from bayes_cf.specs import InferenceSpec, load_model_spec  # noqa: E402

NAMES = ("v0", "T", "s0", "a", "b", "lengthscale", "sigma")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=0.5)
    ap.add_argument("--noise", type=float, default=0.02)
    ap.add_argument("--glitch-rate", type=float, default=0.01)
    ap.add_argument("--glitch-size", type=float, default=0.2)
    ap.add_argument("--nu", type=float, default=4.0)
    ap.add_argument("--epochs", type=int, default=70)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--families", nargs="+", default=["gaussian", "student_t"])
    ap.add_argument("--record", help="a bundled record (fhwa-hv) instead of the synthetic truth")
    ap.add_argument("--model", default="idm-se")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--shuffle-seeds", type=int, nargs="+")
    args = ap.parse_args(argv)
    if args.record:
        return on_record(args)
    source = (f"synthetic:idm-se?hours={args.hours:g}&seed={args.seed}&sigma_v={args.noise:g}&sigma_p={args.noise:g}"
              + (f"&glitch_rate={args.glitch_rate:g}&glitch_size={args.glitch_size:g}" if args.glitch_rate else ""))
    data = load(source)
    info = data.info["truth"]
    truth = {**info["idm"], "lengthscale": 1.0, "sigma": 0.3}
    base = load_model_spec("idm-se")
    spec = replace(base, segments=replace(base.segments, length=128, warmup=0, min_span=10))
    inf = InferenceSpec.from_dict({"method": "map", "map": {"physical_lr": 0.05, "max_epochs": args.epochs,
                                                            "patience": args.epochs, "batch_size": 32},
                                   "split": {"n_test": 0}})
    for family in args.families:
        s = replace(spec, noise_family=family, noise=replace(spec.noise, nu=args.nu))
        t0 = time.perf_counter()
        fit = fit_map(s, inf, data, seed=0, quiet=True)
        p = fitted_parameters(fit.model)
        rel = {k: p[k] / truth[k] - 1.0 for k in NAMES}
        emit(**{"source": source, "family": family, "nu": args.nu if family == "student_t" else None,
              "glitches": info.get("glitches"), "fitted": {k: round(p[k], 4) for k in (*NAMES, "sigma_0",
                                                                                       "sigma_v", "sigma_p")},
              "relative_error": {k: round(v, 4) for k, v in rel.items()},
              "worst": max(rel, key=lambda k: abs(rel[k])), "worst_error": round(max(abs(v) for v in rel.values()), 4),
              "best_epoch": fit.best_epoch, "seconds": round(time.perf_counter() - t0, 1)})


def on_record(args) -> None:
    from bayes_cf.specs import load_inference_spec

    from bayes_cf.evaluation.intervals import log_score_uncertainty
    from bayes_cf.evaluation.log_score import log_scores
    from bayes_cf.fitting.map import split_for

    data = load(args.record)
    inf = load_inference_spec("map")
    runs = ([(args.seeds[0], s) for s in args.shuffle_seeds] if args.shuffle_seeds
            else [(s, -1) for s in args.seeds])

    def interval(model, table, name):
        row = log_score_uncertainty(log_scores(model, table, model_name=name))["json"]["intervals"][0]
        return [round(float(row[k]), 4) for k in ("mean", "ci_low", "ci_high")] + [int(row["n_pairs"])]

    for seed, shuffle in runs:
        for family in args.families:
            spec = load_model_spec(args.model)
            spec = replace(spec, noise_family=family, noise=replace(spec.noise, nu=args.nu))
            run_inf = replace(inf, map=replace(inf.map, shuffle_seed=shuffle))
            t0 = time.perf_counter()
            fit = fit_map(spec, run_inf, data, seed=seed, quiet=True)
            line = {"record": args.record, "model": args.model, "family": family, "seed": seed,
                    "shuffle_seed": shuffle, "best_epoch": fit.best_epoch, "stopped": fit.stopped,
                    "val_nll": [round(e["val_nll"], 4) for e in fit.history],
                    "fitted": {k: round(v, 4) for k, v in fitted_parameters(fit.model).items()},
                    "noise": fit.noise, "seconds": round(time.perf_counter() - t0, 1)}
            if args.shuffle_seeds:
                split = split_for(run_inf, data, seed)
                line["val_by_pair"] = interval(fit.model, split.val, spec.name)
                line["test_log_score"] = interval(fit.model, split.test, spec.name)
            emit(**line)


if __name__ == "__main__":
    main()
