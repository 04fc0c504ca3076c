"""Calibration of fitted models on their own synthetic truth, beside the oracle (the true process itself).

Synthetic truth (:func:`bayes_cf.dynamics.simulate_truth`): the default IDM behind generated leaders, an SE
residual (l = 1 s, sigma = 0.3) and a nugget of 0.1. ``models/idm-se.toml`` is fitted by MAP (acceleration-only
or multi-state likelihood) or by NUTS (``inference/nuts.toml``, a posterior draw per rollout), and rolled out
on the held-out pairs with the protocol (200 rollouts per start, 10 s); the oracle is rolled out from the same
starts. Prints one JSON line per model and state: 50 % / 90 % coverage (mean and per-step range), spread-skill
ratio, PIT uniformity p-values. A measurement, not a timing.

    cd benchmarks && ../.venv/bin/python calibration_synthetic.py [--fits accel nuts multistate] [--pairs 60]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from common import emit

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bayes_cf.dynamics import simulate_truth  # noqa: E402
from bayes_cf.dynamics.synthetic import Residual  # noqa: E402
from bayes_cf.evaluation import calibration_frame, calibration_summary  # noqa: E402
from bayes_cf.fitting import fit_bayes, fit_map  # noqa: E402
from bayes_cf.fitting.inference_data import posterior_draws  # noqa: E402
from bayes_cf.fitting.map import fitted_parameters  # noqa: E402
from bayes_cf.model import CarFollowingModel  # noqa: E402
from bayes_cf.simulate import simulate_rollouts  # noqa: E402
from bayes_cf.specs import INFERENCE_DIR, MODELS_DIR, load_inference_spec, load_model_spec  # noqa: E402

ELL, SIG, NUGGET = 1.0, 0.3, 0.1


def oracle(table, spec):
    m = CarFollowingModel(spec, table.dt)
    for k, v in table.info["truth"]["idm"].items():
        m.mean.set_param(k, v)
    with torch.no_grad():
        m.residual.lengthscale, m.residual.sigma = ELL, SIG
        m.raw_sigma_0.copy_(m.positive.inverse_transform(torch.tensor(NUGGET, dtype=torch.float64)))
    return m.eval()


def report(name, model, test, draws=None, **extra):
    ro = simulate_rollouts(model, test, samples=200, seed=0, draws=draws)
    cal = calibration_frame(ro, name, "idm", "se")
    cs = calibration_summary(cal).set_index("state")
    for state in ("a", "v", "s"):
        per = cal.loc[cal["state"] == state, "cov90"]
        emit(bench="calibration_synthetic", model=name, state=state, starts=len(ro.starts),
             cov50=round(cs.loc[state, "cov50"], 3), cov90=round(cs.loc[state, "cov90"], 3),
             cov90_min=round(per.min(), 3), cov90_max=round(per.max(), 3), ssr=round(cs.loc[state, "ssr"], 3),
             pit_p_last=round(cs.loc[state, "pit_p_last"], 4), pit_p_mid=round(cs.loc[state, "pit_p_mid"], 4), **extra)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fits", nargs="+", default=["accel", "nuts"], choices=["accel", "multistate", "nuts"])
    ap.add_argument("--pairs", type=int, default=60)
    ap.add_argument("--duration", type=float, default=120.0)
    args = ap.parse_args()
    table = simulate_truth(n_pairs=args.pairs, duration=args.duration, residual=Residual("se", ELL, SIG),
                           nugget=NUGGET, seed=3)
    spec = load_model_spec(MODELS_DIR / "idm-se.toml")
    split = None
    for what in args.fits:
        t0 = time.perf_counter()
        draws = None
        if what == "nuts":
            inf = load_inference_spec(INFERENCE_DIR / "nuts.toml")
            inf = replace(inf, split=replace(inf.split, n_test=15))
            # acceleration-only: this truth's positions are the exact integral of its speeds, where the
            # multi-state likelihood has no bound (bayes_cf.fitting.data_checks); as before that spec changed
            res = fit_bayes(replace(spec, likelihood="accel"), inf, table, seed=0, quiet=True)
            model, draws = res.model, posterior_draws(res.idata, 200, 0)
            from bayes_cf.data.split import split_pairs

            split = split_pairs(table, n_test=15, seed=0).ids()
        else:
            inf = load_inference_spec(INFERENCE_DIR / "map.toml")
            inf = replace(inf, split=replace(inf.split, n_test=15))
            res = fit_map(replace(spec, likelihood=what), inf, table, seed=0, quiet=True)
            model, split = res.model, res.split
        params = {k: round(v, 3) for k, v in fitted_parameters(model).items()}
        report(what, model, table.subset(split["test"]), draws, fit_seconds=round(time.perf_counter() - t0, 1),
               parameters=params)
    report("oracle", oracle(table, spec), table.subset(split["test"]))


if __name__ == "__main__":
    main()
