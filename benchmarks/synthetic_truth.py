"""Fitted models against the oracle on a named synthetic truth (10 hours by default).

Runs an ablation grid (:func:`bayes_cf.experiment.run_grid`, a Dask ``LocalCluster``) on
``synthetic:<truth>?hours=H``: the IDM with the truth's kernel, DeepAR + Gibbs and MLP + Gibbs, each by MAP
under the paper's objective (``likelihood``) and, with ``--objectives likelihood closed_loop``, under the
closed-loop one (``--idm-objectives`` gives the IDM its own); the IDM's likelihood is its shipped spec's
(multi-state; ``--both-likelihoods`` adds the paper's acceleration-only one); the oracle (the true process)
is added by the grid. The protocol is the paper's (200
rollouts per start over 10 s on the 30 held-out pairs; a 100-vehicle, 1,000 s platoon per model).

Prints one JSON line per cell: CRPS(v) and CRPS(s) and their ratios to the oracle's, the mean's agreement
with the true IDM on the test pairs (share of the true mean's variance explained, RMS difference of the
gap and closing-speed response curves from the true IDM's), the platoon's collisions and speed
amplification beside the oracle's, and the fit's objective against the truth's: its best validation NLL
(nats per step) beside the NLL of the true process under the cell's own likelihood on the cell's own
validation segments (``oracle_val_nll``; none for the multi-state likelihood on a truth without speed and
position noise, where it is unbounded). A fit that beats the truth on its own objective has learned
something the truth does not do. A last line gives the truth's speed increments: how far ``dv / dt`` is from
the true acceleration (mean + residual) and from the recorded one, RMS over the steps. A measurement, not a
timing (the wall time of each cell is printed).

    cd benchmarks && ../.venv/bin/python synthetic_truth.py [--truth idm-se] [--hours 10] \\
        [--objectives likelihood closed_loop] [--out ../reports/synthetic-idm-se]
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from common import emit

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bayes_cf.data import load  # noqa: E402
from bayes_cf.experiment.grid import Cell, Protocol, run_grid  # noqa: E402
from bayes_cf.specs import INFERENCE_DIR, load_inference_spec, load_model_spec  # noqa: E402

KERNEL = {"idm-se": "se", "idm-gibbs": "gibbs"}


def _map_settings(items: list[str]) -> dict:
    """``KEY=VALUE`` strings as a dict of ``[map]`` settings, each value parsed as TOML (never evaluated)."""
    import tomllib
    from dataclasses import fields

    from bayes_cf.specs import MapSpec

    known = {f.name for f in fields(MapSpec)}
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            sys.exit(f"--map-set: {item!r} is not KEY=VALUE")
        if key.strip() not in known:
            sys.exit(f"--map-set: {key.strip()!r} is not a [map] setting ({', '.join(sorted(known))})")
        try:
            out[key.strip()] = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            sys.exit(f"--map-set: {value!r} (for {key}) is not a TOML value")
    return out


def _oracle_val_nll(table, cell) -> float | None:
    """NLL per step of the true process on ``cell``'s validation segments under ``cell``'s likelihood."""
    import torch

    from bayes_cf.fitting.map import _batches_of, evaluate_nll, segment_for, split_for
    from bayes_cf.fitting.oracle import oracle_spec
    from bayes_cf.model import CarFollowingModel

    truth = oracle_spec(table.info["truth"], table.name)
    if cell.model.likelihood == "multistate" and truth.likelihood != "multistate":
        return None   # no speed and position noise in the truth: the multi-state density is unbounded
    spec = replace(truth, likelihood=cell.model.likelihood)
    split = split_for(cell.inference, table, cell.seed)
    model = CarFollowingModel(spec, table.dt)
    model.mean.scaler.fit(torch.tensor(split.train.frame[["s", "dv", "v"]].to_numpy(), dtype=torch.float32))
    return evaluate_nll(model, _batches_of(segment_for(cell.model, split.val), table.dt))


def _speed_increments(table) -> dict:
    """RMS of ``dv / dt`` against the true acceleration (mean + residual) and the recorded one."""
    import numpy as np

    true_gap, record_gap = [], []
    for _, g in table.frame.groupby("pair_id", sort=False):
        inc = np.diff(g["v"].to_numpy()) / table.dt
        true_gap.append(inc - (g["a_mean"] + g["residual"]).to_numpy()[:-1])
        record_gap.append(inc - g["a"].to_numpy()[:-1])
    rms = lambda parts: float(np.sqrt(np.mean(np.concatenate(parts) ** 2)))  # noqa: E731
    return {"rms_to_true_acceleration": round(rms(true_gap), 4),
            "rms_to_recorded_acceleration": round(rms(record_gap), 4), "nugget": table.info["truth"].get("nugget")}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--truth", default="idm-se", choices=sorted(KERNEL))
    ap.add_argument("--hours", type=float, default=10.0)
    ap.add_argument("--objectives", nargs="+", default=["likelihood"], choices=["likelihood", "closed_loop"])
    ap.add_argument("--idm-objectives", nargs="+", default=None, choices=["likelihood", "closed_loop"],
                    help="the IDM's objectives, when they differ from the neural means' (default: --objectives)")
    ap.add_argument("--models", nargs="+", default=None, help="model specs, shipped names or files (default: the "
                    "IDM with the truth's kernel, deepar-gibbs, mlp-gibbs)")
    ap.add_argument("--both-likelihoods", action="store_true",
                    help="fit the IDM under the other likelihood too (the paper's acceleration-only one beside the "
                         "shipped specs' multi-state one)")
    ap.add_argument("--max-epochs", type=int, default=None)
    ap.add_argument("--rollout-horizon", type=float, default=None, help="closed_loop: seconds per rollout")
    ap.add_argument("--rollout-s-scale", type=float, default=None,
                    help="closed_loop: the gap error (m) that counts one unit (the spec's 2 m by default)")
    ap.add_argument("--rollout-residual", nargs="+", default=["draws"], choices=["draws", "zero"],
                    help="closed_loop: what drives the rollouts besides the mean (draws, the default: one residual "
                         "draw each; zero: the mean alone); both values give both cells in one grid")
    ap.add_argument("--rollout-dropout", nargs="+", default=["on"], choices=["on", "off"],
                    help="closed_loop: the networks' dropout while they drive the rollouts (on, the default: "
                         "training mode; off: as in a simulation); both values give both cells")
    ap.add_argument("--map-set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="other [map] settings of every cell, as TOML values (lr_decay=0.5 lr_patience=5); "
                         "the cells' label says them")
    ap.add_argument("--train-fractions", type=float, nargs="+", default=None,
                    help="a learning curve: shares of the training pairs' driving time")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0],
                    help="seeds of the split, the fits and the rollouts (each with its own oracle); default 0")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--vehicles", type=int, default=100)
    ap.add_argument("--observation-noise", type=float, default=0.0,
                    help="the source's sigma_v (m/s) and sigma_p (m): speed and position noise, which the "
                         "multi-state likelihood needs (default 0: positions integrate speeds exactly)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    settings = _map_settings(args.map_set)
    noise = args.observation_noise
    query = f"&sigma_v={noise:g}&sigma_p={noise:g}" if noise > 0 else ""
    table = load(f"synthetic:{args.truth}?hours={args.hours:g}{query}")
    models = args.models or [f"idm-{KERNEL[args.truth]}", "deepar-gibbs", "mlp-gibbs"]
    base = load_inference_spec(INFERENCE_DIR / "map.toml")
    closed = load_inference_spec(INFERENCE_DIR / "map-closed-loop.toml")  # the shipped closed-loop settings
    idm_objectives = args.idm_objectives or args.objectives
    other = {"multistate": "accel", "accel": "multistate"}
    cells = []
    variants = [(obj, None) for obj in dict.fromkeys(args.objectives + idm_objectives) if obj == "likelihood"]
    if "closed_loop" in args.objectives + idm_objectives:
        variants += [("closed_loop", (rr, rd)) for rr in dict.fromkeys(args.rollout_residual)
                     for rd in dict.fromkeys(args.rollout_dropout)]
    for obj, rollout in variants:
        extra = {"max_epochs": args.max_epochs} if args.max_epochs else {}
        if args.rollout_horizon:
            extra["rollout_horizon"] = args.rollout_horizon
        if args.rollout_s_scale:
            extra["rollout_s_scale"] = args.rollout_s_scale
        extra.update(settings)
        label = "map" if obj == "likelihood" else "map-closed-loop"
        label += "".join(f"-{k.replace('_', '')}{v:g}" if isinstance(v, float) else f"-{k.replace('_', '')}{v}"
                         for k, v in settings.items())
        if obj == "closed_loop":
            residual, dropout = rollout
            extra.update(rollout_residual=residual, rollout_dropout=dropout == "on")
            label += "-zero" * (residual == "zero") + "-evalmode" * (dropout == "off")
        spec = closed if obj == "closed_loop" else base
        inf = replace(spec, map=replace(spec.map, objective=obj, **extra))
        specs = [load_model_spec(m) for m in models]  # a shipped name or a spec file
        specs = [ms for ms in specs if obj in (idm_objectives if ms.mean == "idm" else args.objectives)]
        if args.both_likelihoods:
            specs += [replace(ms, name=f"{ms.name}-{other[ms.likelihood]}", likelihood=other[ms.likelihood])
                      for ms in specs if ms.mean == "idm"]
        for f in args.train_fractions or [1.0]:
            lab = label if not args.train_fractions else f"{label}-f{f:g}"
            sp = replace(inf, split=replace(inf.split, train_fraction=f))
            cells += [Cell(ms, sp, seed, lab) for seed in args.seeds for ms in specs]
    cells.sort(key=lambda c: -c.inference.split.train_fraction)  # the longest fits first: workers finish together
    protocol = Protocol(samples=200, platoon_vehicles=args.vehicles, platoon_duration=1000.0, decompose=False)
    out = Path(args.out or ROOT / "reports" / f"synthetic-{args.truth}")
    res = run_grid(cells, table, out, protocol, workers=args.workers, quiet=True)
    by_name = {c.name: c for c in cells}
    crps = res.scores[(res.scores["metric"] == "CRPS") & (res.scores.get("mode", "conditioned") == "conditioned")]
    by_cell = crps.groupby(["cell", "state"])["value"].mean()
    recs = {r["key"]: r for r in res.records if r.get("status") == "done"}
    oracles = {r["seed"]: k for k, r in recs.items() if r.get("method") == "oracle"}
    for key, r in recs.items():
        oracle = oracles.get(r["seed"])
        test = (r.get("mean_diagnostics") or {}).get("test", {})
        truth = test.get("truth", {})
        plat = r.get("platoon") or {}
        row = {"bench": "synthetic_truth", "truth": args.truth, "hours": args.hours, "cell": r["name"],
               "seed": r["seed"], "train_hours": r.get("train_hours"),
               "crps_v": round(by_cell.get((key, "v"), float("nan")), 4),
               "crps_s": round(by_cell.get((key, "s"), float("nan")), 4)}
        if oracle:
            row["crps_v_ratio"] = round(row["crps_v"] / by_cell[(oracle, "v")], 3)
            row["crps_s_ratio"] = round(row["crps_s"] / by_cell[(oracle, "s")], 3)
        cell = by_name.get(r["name"])
        if cell is not None and r.get("method") != "oracle":
            fit = json.loads((out / r["folder"] / "run" / "fit.json").read_text()) if r.get("folder") else {}
            vals = [h["val_nll"] for h in fit.get("history") or []]
            row.update(best_val_nll=_r(min(vals), 4) if vals else None,
                       oracle_val_nll=_r(_oracle_val_nll(table, cell), 4))
        row.update(explained_variance=_r(test.get("explained_variance")),
                   explained_true_mean=_r(truth.get("explained_true_mean")),
                   gap_response_rmse=_r(truth.get("gap_response_rmse")),
                   gap_response_median_abs=_r(truth.get("gap_response_median_abs")),
                   closing_speed_response_rmse=_r(truth.get("closing_speed_response_rmse")),
                   partial_gap=_r(test.get("partial_gap"), 4), partial_gap_true=_r(truth.get("gap_partial_true"), 4),
                   partial_gap_median_abs=_r(truth.get("gap_partial_median_abs"), 4),
                   partial_dv=_r(test.get("partial_closing_speed")),
                   partial_dv_true=_r(truth.get("closing_speed_partial_true")),
                   partial_dv_median_abs=_r(truth.get("closing_speed_partial_median_abs")),
                   collisions=plat.get("collisions"), vehicles_collided=plat.get("vehicles_collided"),
                   amplification=_r(plat.get("last_vehicle_amplification")),
                   wall_seconds=(r.get("wall_seconds") or {}).get("total"))
        emit(**row)
    for r in res.failed:
        emit(bench="synthetic_truth", cell=r.get("name"), status=r.get("status"), error=r.get("error"))
    emit(bench="synthetic_truth", truth=args.truth, hours=args.hours, speed_increments=_speed_increments(table))


def _r(x, digits=3):
    return None if x is None else round(float(x), digits)


if __name__ == "__main__":
    main()
