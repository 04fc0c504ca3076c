"""Recovery of the IDM under the acceleration-only and the multi-state likelihood, at two nugget sizes.

Synthetic truth (:func:`bayes_cf.dynamics.simulate_truth`): the default IDM (v0 30, T 1.2, s0 2, a 1,
b 1.5) with an SE residual (l = 1.5 s, sigma = 0.3 m/s^2) that enters the state, and a nugget that is
measurement noise of the recorded acceleration only. Each setting fits ``models/idm-se.toml`` by MAP
(``inference/map.toml``) with ``likelihood`` switched, and prints one JSON line with the estimates and
a Markdown table at the end; ``--profile`` also prints the acceleration-only likelihood's best ``a``
with every other parameter at its true value (a grid profile, no fitting noise).

    cd benchmarks && ../.venv/bin/python likelihood_bias.py [--pairs 60] [--duration 120] [--profile]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from common import emit

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bayes_cf.dynamics import simulate_truth  # noqa: E402
from bayes_cf.dynamics.synthetic import Residual  # noqa: E402
from bayes_cf.fitting import fit_map  # noqa: E402
from bayes_cf.fitting.map import evaluate_nll, fitted_parameters, segment_for, _batches_of  # noqa: E402
from bayes_cf.model import CarFollowingModel  # noqa: E402
from bayes_cf.specs import INFERENCE_DIR, MODELS_DIR, load_inference_spec, load_model_spec  # noqa: E402

TRUE = {"v0": 30.0, "T": 1.2, "s0": 2.0, "a": 1.0, "b": 1.5, "lengthscale": 1.5, "sigma": 0.3}


def _set_truth(model: CarFollowingModel, nugget: float) -> None:
    for k in ("v0", "T", "s0", "a", "b"):
        model.mean.set_param(k, TRUE[k])
    with torch.no_grad():
        model.residual.lengthscale = TRUE["lengthscale"]
        model.residual.sigma = TRUE["sigma"]
        model.raw_sigma_0.copy_(model.positive.inverse_transform(torch.tensor(nugget, dtype=torch.float64)))


def profile_a(table, nugget: float) -> float:
    """The acceleration-only likelihood's best ``a`` on a grid, every other parameter at the truth."""
    spec = load_model_spec(MODELS_DIR / "idm-se.toml")
    model = CarFollowingModel(spec, table.dt)
    _set_truth(model, nugget)
    groups = _batches_of(segment_for(spec, table), table.dt)
    grid = np.linspace(0.4, 1.4, 21)
    nll = []
    for a in grid:
        model.mean.set_param("a", float(a))
        nll.append(evaluate_nll(model, groups))
    return float(grid[int(np.argmin(nll))])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=60)
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--save", metavar="JSON", help="also write the table (with its command and commit) here, e.g. "
                                                    "../bayes_cf/reporting/likelihood_recovery.json for the report")
    args = ap.parse_args()
    profiles = {}
    inf = load_inference_spec(INFERENCE_DIR / "map.toml")
    inf = replace(inf, split=replace(inf.split, n_test=5))
    rows = []
    for nugget in (0.1, 0.02):
        table = simulate_truth(n_pairs=args.pairs, duration=args.duration,
                               residual=Residual("se", TRUE["lengthscale"], TRUE["sigma"]), nugget=nugget, seed=1)
        if args.profile:
            profiles[nugget] = profile_a(table, nugget)
            emit(bench="likelihood_bias", what="profile of a (accel, others true)", nugget=nugget,
                 best_a=profiles[nugget], true_a=TRUE["a"])
        for lik in ("accel", "multistate"):
            spec = replace(load_model_spec(MODELS_DIR / "idm-se.toml"), likelihood=lik)
            t0 = time.perf_counter()
            fit = fit_map(spec, inf, table, seed=0, quiet=True)
            est = fitted_parameters(fit.model)
            row = {"nugget": nugget, "likelihood": lik, **{k: round(est[k], 3) for k in TRUE},
                   "sigma_0": round(est["sigma_0"], 3), "epochs": len(fit.history),
                   "seconds": round(time.perf_counter() - t0, 1)}
            rows.append(row)
            emit(bench="likelihood_bias", pairs=args.pairs, duration_s=args.duration, **row)
    if args.save:
        from bayes_cf.provenance import atomic_write_json, git_commit

        atomic_write_json(args.save, {
            "command": "cd benchmarks && ../.venv/bin/python likelihood_bias.py " + " ".join(sys.argv[1:]),
            "git_commit": git_commit(), "date": time.strftime("%Y-%m-%d"), "truth": TRUE, "pairs": args.pairs,
            "duration_s": args.duration, "rows": rows, "profile_best_a": {str(k): v for k, v in profiles.items()}})
    names = list(TRUE) + ["sigma_0"]
    print("\n| nugget | likelihood | " + " | ".join(names) + " |")
    print("|---|---|" + "---|" * len(names))
    print("| truth | | " + " | ".join(str(TRUE.get(k, "0.1 / 0.02")) for k in names) + " |")
    for r in rows:
        print(f"| {r['nugget']} | {r['likelihood']} | " + " | ".join(str(r[k]) for k in names) + " |")


if __name__ == "__main__":
    main()
