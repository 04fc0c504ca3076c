"""The data behind the report's figures, computed where the fitted model is at hand (in the cell).

* :func:`context_scales`: the learned ``l(t)`` and ``sigma(t)`` along the test pairs beside the context
  (``s, dv, v``) and the recorded acceleration (the paper's Figure 2);
* :func:`example_rollouts`: a few test pairs with rollouts of gap, speed and acceleration against the
  truth, the simulated ``l(t)`` and ``sigma(t)``, and the residual kernel matrix over the horizon
  (Figure 4);
* :func:`platoon_arrays`: a platoon's trajectories and string stability (Figure 3).
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pandas as pd
import torch

from bayes_cf import settings
from bayes_cf.data.table import PairTable
from bayes_cf.means import MeanOutput
from bayes_cf.simulate import simulate_platoon, simulate_rollouts
from bayes_cf.simulate.rollout import FIRST_START

__all__ = ["context_scales", "example_rollouts", "platoon_arrays"]


def context_scales(model, table: PairTable) -> pd.DataFrame | None:
    """``pair_id, t, s, dv, v, a, l, sigma`` along every pair, teacher-forced on the recorded context.

    ``None`` when the model's residual scales do not depend on the context (a stationary kernel with its
    own parameters, or white noise).
    """
    if not model.mean.uses_scales or model.residual.diagonal:
        return None
    frames = []
    model.eval()
    with torch.no_grad():
        for pid, g in table.groups():
            ctx = torch.from_numpy(np.array(g[["s", "dv", "v"]].to_numpy(np.float32)))[None]
            out, _ = model.mean.prime(ctx)
            n = out.l.shape[1]
            rows = g.iloc[len(g) - n:]
            frames.append(pd.DataFrame({"pair_id": pid, "t": rows["t"].to_numpy(), "s": rows["s"].to_numpy(),
                                        "dv": rows["dv"].to_numpy(), "v": rows["v"].to_numpy(),
                                        "a": rows["a"].to_numpy(), "l": out.l[0].double().numpy(),
                                        "sigma": out.sigma[0].double().numpy()}))
    return pd.concat(frames, ignore_index=True) if frames else None


def _kernel_matrix(model, l: np.ndarray, sigma: np.ndarray, dt: float) -> np.ndarray:
    """The residual covariance over the horizon's steps, at one rollout's simulated scales."""
    gp = settings.gp_dtype.value()
    S = len(l)
    t = (torch.arange(S, dtype=gp) * dt)[None]
    residual = model.residual
    with torch.no_grad():
        out = None
        if model.mean.uses_scales:  # the network's scales along the rollout
            out = MeanOutput(torch.zeros_like(t), torch.as_tensor(l, dtype=gp)[None],
                             torch.as_tensor(sigma, dtype=gp)[None])
        X = residual.inputs(t, out)
        K = residual.forward(X, X, **residual.hyper(out))[0]
    return K.double().numpy()  # the kernels' forward gives dense tensors


def example_rollouts(model, table: PairTable, n_pairs: int = 3, samples: int = 100, horizon: float = 10.0,
                     seed: int = 0, draws: dict | None = None, before: float = 10.0,
                     conditioning: str = "exact", observed: str = "record") -> dict:
    """Rollouts from the middle of the ``n_pairs`` longest pairs, for plotting; a dict of arrays (``observed``:
    draws of the record, the default, or the latent states, as :func:`~bayes_cf.simulate.simulate_rollouts`).

    Keys: ``pair_id (P,)``, ``t0 (P,)``, ``t (S,)`` (seconds after the start), ``sim_a, sim_v, sim_s
    (P, samples, S)``, ``true_a, true_v, true_s (P, S)``, ``hist_t (B,)``, ``hist_a, hist_v, hist_s
    (P, B)`` (the record before the start), ``l, sigma (P, samples, S)`` when the model predicts them,
    and ``K (P, S, S)``, the residual kernel over the horizon at the first rollout's scales.
    """
    dt = table.dt
    S = int(round(horizon / dt))
    B = int(round(before / dt))
    lengths = sorted(((len(g), pid) for pid, g in table.groups()), reverse=True)[:n_pairs]
    first = int(round(FIRST_START / dt))
    rows = []
    for n, pid in lengths:
        if n - S - 1 <= first:
            continue
        rows.append((pid, max(first, (n - S) // 2)))
    if not rows:
        return {}
    starts = pd.DataFrame(rows, columns=["pair_id", "k0"])
    if draws is not None:
        draws = {k: np.asarray(v)[:samples] for k, v in draws.items()}
    ro = simulate_rollouts(model, table, samples=samples, horizon=horizon, seed=seed, starts=starts, draws=draws,
                           workers=1, conditioning=conditioning, observed=observed)
    groups = dict(table.groups())
    out = {"pair_id": np.array([str(p) for p in starts["pair_id"]]),
           "t0": np.array([float(groups[p]["t"].iloc[k]) for p, k in rows]), "t": np.arange(S) * dt,
           "hist_t": np.arange(-B, 0) * dt}
    for st in ("a", "v", "s"):
        out[f"sim_{st}"] = ro.sim[st].astype(np.float32)
        out[f"true_{st}"] = ro.truth[st]
        out[f"hist_{st}"] = np.stack([groups[p][st].to_numpy()[max(k - B, 0):k] if k >= B else
                                      np.pad(groups[p][st].to_numpy()[:k], (B - k, 0), constant_values=np.nan)
                                      for p, k in rows])
    if ro.scales:
        out["l"], out["sigma"] = ro.scales["l"], ro.scales["sigma"]
        l0, s0 = ro.scales["l"][:, 0], ro.scales["sigma"][:, 0]
    else:
        own = model.residual.own_scales()
        ell, sig = own.get("lengthscale", 0.0), own.get("sigma", 0.0)
        l0, s0 = np.full((len(rows), S), ell), np.full((len(rows), S), sig)
    out["K"] = np.stack([_kernel_matrix(model, l0[i], s0[i], dt) for i in range(len(rows))])
    return out


def platoon_arrays(model, n_vehicles: int, duration: float, seed: int = 0, every: int = 5,
                   conditioning: str = "exact", limits=None):
    """A platoon behind :func:`~bayes_cf.simulate.default_leader` (inside the model's training speeds):
    ``(arrays, info, string_stability)``; ``info`` holds the safety figures and the contact events.

    Arrays (every ``every``-th step): ``t (K,)``, ``v, p (N + 1, K)`` (row 0 the leader), ``gap, dv
    (N, K)``, ``collided (N,)``.
    """
    pl = simulate_platoon(model, n_vehicles=n_vehicles, duration=duration, seed=seed, conditioning=conditioning,
                          limits=limits)
    k = slice(None, None, every)
    arrays = {"t": pl.t[k], "v": pl.v[:, k].astype(np.float32), "p": pl.p[:, k], "gap": pl.gap[:, k].astype(np.float32),
              "dv": pl.closing_speed[:, k].astype(np.float32), "collided": np.asarray(pl.collided)}
    ss = pl.string_stability()
    info = {**{k: (v.item() if hasattr(v, "item") else v) for k, v in pl.info.items()}, "vehicles": n_vehicles,
            "events": pl.events.head(50).to_dict(orient="records"),
            "duration_s": duration, "leader": asdict(pl.leader), "last_vehicle_amplification": float(ss["amplification"].iloc[-1])}
    return arrays, info, ss
