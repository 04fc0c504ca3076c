"""Coverage of the record by the rollouts' latent states and by draws of the record, step by step.

A held-out IDM + SE truth with speed and position noise of the multi-state likelihood (0.02 m/s, 0.02 m;
48 pairs of 120 s, seed 7), MAP on the shipped idm-se spec (multi-state), 10 test pairs, 200 rollouts per
start. For each state: the 90 % coverage at horizon steps 1, 2, 3, 5, 10, 20 and 50 and its mean over the
50 steps, for ``observed="latent"`` (the simulated states) and ``observed="record"`` (the default: plus the
fitted observation noise as the likelihood has it), and, as a reference, a single independent draw of that
noise per step instead of the accumulated one.

    cd benchmarks && ../.venv/bin/python record_coverage.py

One JSON line per variant and state.
"""

from __future__ import annotations

import numpy as np

from common import emit

from bayes_cf.dynamics import simulate_truth
from bayes_cf.dynamics.synthetic import Residual
from bayes_cf.evaluation import calibration_frame
from bayes_cf.fitting import fit_map
from bayes_cf.simulate import simulate_rollouts
from bayes_cf.specs import MODELS_DIR, InferenceSpec, load_model_spec

STEPS = (1, 2, 3, 5, 10, 20, 50)


def coverage(ro) -> dict:
    cal = calibration_frame(ro, "idm-se", "idm", "se")
    out = {}
    for state in ("a", "v", "s"):
        c = cal[cal["state"] == state].set_index("step")["cov90"]
        out[state] = {"steps": {k: round(float(c.loc[k]), 3) for k in STEPS}, "mean": round(float(c.mean()), 3)}
    return out


def main():
    table = simulate_truth(n_pairs=48, duration=120.0, residual=Residual("se", 1.0, 0.3), nugget=0.05, seed=7,
                           speed_noise=0.02, position_noise=0.02)
    inf = InferenceSpec.from_dict({"method": "map", "map": {"max_epochs": 30}, "split": {"n_test": 10}})
    fit = fit_map(load_model_spec(MODELS_DIR / "idm-se.toml"), inf, table, seed=0, quiet=True)
    sd = fit.model.noise_std.detach().numpy()
    test = table.subset(fit.split["test"])
    latent = simulate_rollouts(fit.model, test, samples=200, seed=0, observed="latent")
    record = simulate_rollouts(fit.model, test, samples=200, seed=0)
    once = simulate_rollouts(fit.model, test, samples=200, seed=0, observed="latent")
    rng = np.random.default_rng(0)
    for state, i, sign in (("a", 0, 1.0), ("v", 1, 1.0), ("s", 2, -1.0)):
        once.sim[state] += sign * sd[i] * rng.standard_normal(once.sim[state].shape)
    for name, ro in (("latent", latent), ("record", record), ("one draw per step", once)):
        for state, c in coverage(ro).items():
            emit(variant=name, state=state, cov90_by_step=c["steps"], cov90_mean=c["mean"], starts=len(ro.starts),
                 fitted_noise={"sigma_0": round(float(sd[0]), 4), "sigma_v": round(float(sd[1]), 4),
                               "sigma_p": round(float(sd[2]), 4)})


if __name__ == "__main__":
    main()
