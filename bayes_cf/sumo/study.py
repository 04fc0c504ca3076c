"""``bayes-cf sumo`` and ``bayes-cf sumo-export``: a fitted run folder in a SUMO scenario, its outputs and
the baselines beside it.

:func:`sumo_study` writes into its output folder

- ``scenario/``: the network, routes and SUMO's own outputs (``fcd.xml``, the floating-car data of every
  vehicle and step, and ``statistics.xml``), enough to replay the scenario with SUMO alone;
- ``trajectories.parquet``: one row per vehicle and step (time, vehicle, type, whether the model drove it,
  edge, lane, odometer, position, speed, acceleration, leader, gap, leader's speed);
- ``collisions.csv``: SUMO's collision events; ``contacts.csv``: the model-driven vehicles stopped at a zero
  gap behind their leader (:func:`~bayes_cf.sumo.run.run_scenario`);
- ``summary.json``: the measures of the run (:meth:`~bayes_cf.sumo.run.SumoRun.summary`), the same
  measures for the baselines (the ring driven by SUMO's IDM, EIDM and Krauss with their default parameters,
  and for a point estimate of the IDM mean SUMO's IDM at the fit's own parameters, its ring without the
  residual;
  the platoon as :func:`~bayes_cf.simulate.simulate_platoon` simulates it, with the same residual draws;
  the merge's flows driven by SUMO's IDM alone),
  the published figures of the ring experiment where the scenario is the ring, and the provenance
  (specs, fit, seed, SUMO's version, package versions, git commit);
- ``timespace.png`` and ``speeds.png``.

``sumo.json`` (the settings) is written first, ``summary.json`` last: a folder with it holds a finished run,
which a rerun with the same settings returns without running again (another setting is refused unless ``overwrite``); an interrupted
run leaves no ``summary.json`` and is run again whole. The folder is locked while a run writes to it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from bayes_cf.errors import BayesCFError
from bayes_cf.runfolder import check_identity, locked

__all__ = ["PUBLISHED_RING", "driver_draws", "export_vtypes", "sumo_study"]

#: The ring experiment's published figures (Sugiyama et al., 2008, New J. Phys. 10, 033001: 22 vehicles on
#: a 230 m circuit; the jam travelled upstream at about 20 km/h, vehicles stopped in the jam and left it at
#: up to about 40 km/h after being asked to cruise at 30 km/h).
PUBLISHED_RING = {"source": "Sugiyama et al. (2008), New Journal of Physics 10, 033001", "vehicles": 22,
                  "length_m": 230.0, "wave_speed_upstream_kmh": 20.0, "speed_range_kmh": [0.0, 40.0],
                  "cruise_speed_asked_kmh": 30.0}

DEFAULTS = {"ring": {"vehicles": 22, "duration": 600.0}, "platoon": {"vehicles": 100, "duration": 1000.0},
            "merge": {"vehicles": None, "duration": 600.0}}


def driver_draws(fit, n: int, seed: int) -> dict:
    """Parameter draws for ``n`` drivers from a Bayesian fit: each driver one posterior draw (the IDM, kernel
    and nugget parameters of the same draw), and for a hierarchical posterior the IDM parameters of a new
    driver of that draw's population (``z_d = z_pop + diag(tau) L_corr e``, ``e ~ N(0, I)``, each parameter
    ``median * exp(log_sd * z_d)`` with the spec's priors). ``{}`` for a MAP fit."""
    from bayes_cf.means import IDM_PARAMS

    idata = fit.posterior
    if idata is None:
        return {}
    post = idata.posterior
    names = [k for k in (*IDM_PARAMS, "lengthscale", "sigma", "sigma_0") if k in post]
    total = int(post.sizes["chain"] * post.sizes["draw"])
    idx = np.random.default_rng(seed).choice(total, size=n, replace=total < n)  # one posterior draw per driver
    draws = {k: post[k].values.reshape(-1)[idx] for k in names}
    if all(k in post for k in ("z_pop", "tau", "L_corr")):
        zp = post["z_pop"].values.reshape(total, 5)[idx]
        tau = post["tau"].values.reshape(total, 5)[idx]
        L = post["L_corr"].values.reshape(total, 5, 5)[idx]
        e = np.random.default_rng([int(seed), 0xD21]).standard_normal((n, 5))
        zd = zp + tau * np.einsum("nij,nj->ni", L, e)
        table = fit.model.spec.priors
        for i, k in enumerate(IDM_PARAMS):
            draws[k] = table[k].median * np.exp(table[k].log_sd * zd[:, i])
    return draws


def _code() -> str:
    """The hash of the package's sources (as a grid's cells record it): a run of other code is not reused."""
    from bayes_cf.experiment.identity import source_hash   # a leaf module: imports nothing of the layers

    return source_hash()


def _file_hash(path) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _refuse_other_kinds(out: Path) -> None:
    """A SUMO run goes into a new folder or a SUMO run's own, never into a fit's, an evaluation's or a grid's."""
    from bayes_cf.runfolder import EvalFolder, GridFolder, RunFolder

    if not out.is_dir() or (out / "sumo.json").exists():
        return
    theirs = {RunFolder.FIT: "a fit", GridFolder.GRID: "a grid", EvalFolder.SUMMARY: "an evaluation"}
    for name, what in theirs.items():
        if (out / name).exists():
            raise BayesCFError(f"{out}: holds {what} ({name}), not a SUMO run; give --out a new or empty folder")


def _load(run_dir):
    """The fit in a run folder, or in a grid cell's folder (its ``run/``)."""
    from bayes_cf.fitting import load_run
    from bayes_cf.runfolder import run_folder_path

    return load_run(run_folder_path(run_dir))


def _build(name: str, folder: Path, model, vehicles, duration, share, seed, dt):
    from bayes_cf.sumo import scenarios

    if name == "ring":
        return scenarios.ring(folder, vehicles=vehicles, duration=duration, dt=dt, seed=seed), None, None
    if name == "platoon":
        from bayes_cf.means import priming_steps
        from bayes_cf.simulate.platoon import _equilibrium_gap, default_leader
        from bayes_cf.simulate.rollout import history_from_output

        leader = default_leader(model, duration)
        v_start = float(leader.speed(0.0))
        with torch.no_grad():
            warm = priming_steps(model.mean, model.spec.segments.warmup)
            gap = _equilibrium_gap(model, v_start, warm)
            # the residual window simulate_platoon gives its followers, from the mean at the start's equilibrium
            out_h, _ = model.mean.prime(torch.tensor([gap, 0.0, v_start]).reshape(1, 1, 3).expand(1, warm, 3)
                                        .contiguous())
            history = history_from_output(model, out_h)
        sc = scenarios.platoon(folder, leader.speed, vehicles=vehicles, duration=duration, dt=dt, gap=gap, seed=seed)
        sc.info["manoeuvre_start"] = leader.t_start
        sc.info["leader"] = {"v_high": leader.v_high, "v_low": leader.v_low, "t_start": leader.t_start}
        return sc, leader, history
    if name == "merge":
        return scenarios.merge(folder, share=share, duration=duration, dt=dt, seed=seed), None, None
    raise BayesCFError(f"--scenario must be one of ring, platoon, merge, got {name!r}")


def sumo_study(run_dir, scenario: str, out, vehicles: int | None = None, duration: float | None = None,
               share: float | None = None, seed: int = 0, engine: str = "libsumo", gui: bool = False,
               overwrite: bool = False, quiet: bool = True, baselines: bool = True, conditioning: str = "exact",
               limits=None) -> dict:
    """Run ``scenario`` with the model fitted in ``run_dir`` driving its model vehicles; returns the summary.

    ``conditioning`` and ``limits`` (:class:`~bayes_cf.simulate.PhysicalLimits`) are those of
    :class:`~bayes_cf.sumo.ModelDrivers`; ``baselines`` adds the scenario's baselines (see the module's notes).
    """
    from bayes_cf.provenance import atomic_write_json, atomic_write_parquet, atomic_write_text, provenance
    from bayes_cf.sumo.engine import sumo_version

    if scenario not in DEFAULTS:
        raise BayesCFError(f"--scenario must be one of {', '.join(DEFAULTS)}, got {scenario!r}")
    d = DEFAULTS[scenario]
    if scenario == "merge" and vehicles is not None:
        raise BayesCFError("--vehicles does not apply to the merge scenario: its two flows bring the vehicles")
    if scenario != "merge" and share is not None:
        raise BayesCFError(f"--share applies to the merge scenario only (every vehicle of the {scenario} is the "
                           "model's)")
    vehicles = d["vehicles"] if vehicles is None else int(vehicles)
    duration = d["duration"] if duration is None else float(duration)
    share = 0.5 if share is None else float(share)
    if duration <= 0:
        raise BayesCFError(f"--duration must be positive, got {duration:g}")
    if not 0.0 <= share <= 1.0:
        raise BayesCFError(f"--share must be in [0, 1], got {share:g}")
    if scenario == "ring":
        from bayes_cf.sumo.scenarios import check_ring

        check_ring(vehicles, 230.0)
    if gui:
        engine = "traci"
    if sumo_version() is None:
        from bayes_cf.sumo.engine import SumoMissing

        raise SumoMissing("SUMO is not installed: install the optional extra: pip install 'bayes_cf[sumo]'")
    from bayes_cf.simulate.physics import PhysicalLimits

    limits = limits or PhysicalLimits()
    fit = _load(run_dir)
    model = fit.model
    out = Path(out)
    _refuse_other_kinds(out)
    settings_ = {"scenario": scenario, "vehicles": vehicles, "duration": duration, "seed": int(seed),
                 "share": share if scenario == "merge" else None, "run_dir": str(Path(run_dir).resolve()),
                 "model": model.spec.name, "method": fit.method, "data_hash": fit.record["data"].get("hash"),
                 "fit_hash": _file_hash(fit.folder.path / "fit.json"), "baselines": bool(baselines),
                 "conditioning": conditioning, "limits": limits.to_dict(), "code": _code()}
    with locked(out, "SUMO run folder"):
        if (out / "summary.json").exists():
            if not (out / "sumo.json").exists():
                raise BayesCFError(f"{out}: holds a summary.json that is not a SUMO run's (no sumo.json); give --out "
                                   "a new or empty folder")
            if not check_identity(out, "sumo.json", {"settings": settings_}, overwrite, "SUMO run"):
                return json.loads((out / "summary.json").read_text())
            (out / "summary.json").unlink()   # replaced: no stale summary may outlive an interrupted rerun
        from bayes_cf.sumo.run import run_scenario

        atomic_write_json(out / "sumo.json", {"settings": settings_})   # marks the folder as a SUMO run's
        sc, leader, history = _build(scenario, out / "scenario", model, vehicles, duration, share, seed, model.dt)
        n_model = vehicles if scenario != "merge" else 4096
        draws = driver_draws(fit, n_model, seed)
        z = None
        if scenario == "platoon":  # the draws simulate_platoon makes, so that the two platoons can be compared
            from bayes_cf import settings as bsettings

            K = int(round(duration / model.dt))
            z = torch.randn(K, vehicles, generator=torch.Generator().manual_seed(int(seed)),
                            dtype=bsettings.gp_dtype.value()).numpy()
        bar = _progress(int(round(duration / model.dt)), quiet, f"SUMO {scenario}")
        try:
            run = run_scenario(model, sc, sc.folder, draws=draws, seed=seed, engine=engine, gui=gui,
                               progress=bar.update if bar else None, z=z, history=history,
                               conditioning=conditioning, limits=limits)
        finally:
            if bar:
                bar.close()
        summary = run.summary()
        summary["settings"] = settings_
        summary["baselines"] = _baselines(scenario, out, model, sc, run, leader, vehicles, duration, seed, draws,
                                          conditioning, limits) if baselines else {}
        if scenario == "ring":
            summary["published"] = PUBLISHED_RING
        summary["provenance"] = {**provenance(), "sumo": sumo_version(), "model_spec": fit.record.get("model_spec"),
                                 "inference_spec": fit.record.get("inference_spec"), "fit_seed": fit.record.get("seed"),
                                 "data": fit.record.get("data"), "fit_provenance": fit.record.get("provenance")}
        atomic_write_parquet(out / "trajectories.parquet", run.trajectories)
        atomic_write_text(out / "collisions.csv", run.collisions.to_csv(index=False))
        atomic_write_text(out / "contacts.csv", run.contacts.to_csv(index=False))
        _figures(run, out)
        atomic_write_json(out / "summary.json", summary)
    return summary


def _progress(total: int, quiet: bool, desc: str):
    import sys

    if quiet or not sys.stderr.isatty():
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="step", leave=False)


def _baselines(scenario, out, model, sc, run, leader, vehicles, duration, seed, draws, conditioning, limits) -> dict:
    from bayes_cf.sumo import scenarios
    from bayes_cf.sumo.run import run_scenario

    res = {}
    if scenario == "ring":
        keys = ("collisions", "min_gap", "share_ttc_under_1_5s", "mean_speed", "oscillation_amplitude",
                "oscillation_amplitude_kmh", "wave_speed_kmh")
        for cf in scenarios.SUMO_MODELS:
            bsc = scenarios.ring(out / "baselines" / cf.lower(), vehicles=vehicles, duration=duration, dt=sc.dt,
                                 seed=seed, driver=cf)
            b = run_scenario(None, bsc, bsc.folder, seed=seed, fcd=False).summary()
            res[f"sumo-{cf.lower()}"] = {k: b[k] for k in keys}
        if model.spec.mean == "idm" and not draws:
            # SUMO's IDM at the fit's own IDM parameters (one update per step, the lane's limit no lower than
            # v0): the fit's ring without its residual, so the residual's share of the waves shows
            prm = {k: float(v.detach()) for k, v in model.mean.params().items()}
            prm["delta"] = float(getattr(model.mean, "delta", 4.0))
            bsc = scenarios.ring(out / "baselines" / "idm-fitted", vehicles=vehicles, duration=duration, dt=sc.dt,
                                 seed=seed, driver="IDM", idm=prm, speed_limit=max(prm["v0"], 40.0 / 3.6))
            b = run_scenario(None, bsc, bsc.folder, seed=seed, fcd=False).summary()
            res["sumo-idm-fitted-parameters"] = {k: b[k] for k in keys}
    if scenario == "merge":  # the same flows, every vehicle SUMO's IDM
        bsc = scenarios.merge(out / "baselines" / "idm", share=0.0, duration=duration, dt=sc.dt, seed=seed)
        b = run_scenario(None, bsc, bsc.folder, seed=seed, fcd=False).summary()
        res["sumo-idm"] = {k: b.get(k) for k in ("collisions", "sumo_emergency_braking", "min_gap",
                                                  "share_ttc_under_1_5s", "mean_speed", "throughput_veh_per_h")}
    if scenario == "platoon":
        from bayes_cf.simulate import simulate_platoon

        pl = simulate_platoon(model, n_vehicles=vehicles, duration=duration, leader=leader, seed=seed,
                              conditioning=conditioning, limits=limits)
        safety = pl.safety()
        res["bayes_cf-platoon"] = {k: safety[k] for k in ("collisions", "min_gap", "share_ttc_under_1_5s",
                                                          "last_vehicle_amplification")}
        if draws:   # the project's platoon drives at the posterior mean, SUMO's each vehicle at its own draw
            res["bayes_cf-platoon"].update(max_speed_difference=None, median_speed_difference=None,
                                           note="not comparable step by step: the project's platoon drives at "
                                                "the posterior mean, the SUMO platoon each vehicle at its own draw")
        else:   # step by step until the first contact of either (their contact rules differ after it)
            V = run.trajectories.pivot(index="step", columns="vehicle", values="v")[sc.order].to_numpy().T
            firsts = [float(f["t"].min()) for f in (run.contacts, run.collisions, pl.events) if len(f)]
            K = min(V.shape[1], pl.v.shape[1], int(round(min(firsts) / sc.dt)) if firsts else V.shape[1])
            diff = np.abs(V[:, :K] - pl.v[:, :K])
            res["bayes_cf-platoon"].update(max_speed_difference=float(diff.max()) if K else None,
                                           median_speed_difference=float(np.median(diff)) if K else None,
                                           compared_until_s=round(K * sc.dt, 3))
    return res


def _figures(run, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bayes_cf.provenance import atomic_write_bytes
    from bayes_cf.sumo.run import ring_positions

    tr = run.trajectories
    every = max(1, int(round(0.5 / run.scenario.dt)))
    sub = tr[tr["step"] % every == 0]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    if run.scenario.name == "ring":
        rp = ring_positions(run)
        rp = rp[tr["step"] % every == 0]
        pts = ax.scatter(rp["t"], rp["ring_pos"], c=rp["v"] * 3.6, s=1.5, cmap="RdYlGn", vmin=0)
        ax.set_ylabel("position on the ring (m)")
    else:
        pts = ax.scatter(sub["t"], sub["x"], c=sub["v"] * 3.6, s=1.0, cmap="RdYlGn", vmin=0)
        ax.set_ylabel("x (m)")
    fig.colorbar(pts, ax=ax, label="speed (km/h)")
    ax.set_xlabel("time (s)")
    ax.set_title(f"{run.scenario.name}: time-space diagram")
    _save(fig, out / "timespace.png", plt, atomic_write_bytes)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ids = list(dict.fromkeys(tr["vehicle"]))
    pick = ids[:: max(1, len(ids) // 6)][:6]
    for vid in pick:
        g = tr[tr["vehicle"] == vid]
        ax.plot(g["t"], g["v"] * 3.6, lw=0.8, label=vid)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("speed (km/h)")
    ax.legend(fontsize=7, ncol=3)
    _save(fig, out / "speeds.png", plt, atomic_write_bytes)


def _save(fig, path, plt, write) -> None:
    import io

    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    write(path, buf.getvalue())


def export_vtypes(run_dir, out, n: int = 100, seed: int = 0, dist_id: str = "bayes_cf") -> Path:
    """A Bayesian IDM posterior as a SUMO ``vTypeDistribution`` of ``n`` IDM vehicle types, each one draw
    (pooled: a posterior draw; hierarchical: a new driver of the population), equally likely.

    SUMO's IDM attributes: ``accel = a``, ``decel = b``, ``tau = T``, ``minGap = s0``, ``maxSpeed = v0``
    (with ``speedFactor = 1``, so that a lane's limit above ``v0`` leaves the desired speed at ``v0``),
    ``delta`` and ``stepping`` the step the model was fitted at."""
    from xml.sax.saxutils import quoteattr

    from bayes_cf.provenance import atomic_write_text, git_commit

    fit = _load(run_dir)
    model = fit.model
    if model.spec.mean != "idm":
        raise BayesCFError(f"{run_dir}: sumo-export needs an IDM mean, this fit's mean is {model.spec.name}")
    if fit.posterior is None:
        raise BayesCFError(f"{run_dir}: sumo-export needs a Bayesian fit (NUTS or SVI); this one is "
                           f"{fit.method}, a point estimate")
    if n < 1:
        raise BayesCFError(f"--draws must be at least 1, got {n}")
    draws = driver_draws(fit, n, seed)
    delta = float(getattr(model.mean, "delta", 4.0))
    note = (f"{n} IDM vehicle types drawn from the posterior of {fit.folder.path} ({model.spec.name}, {fit.method}, "
            f"seed {seed}); bayes_cf {git_commit()}").replace("--", "- -")   # "--" may not appear in a comment
    lines = [f"<!-- {note} -->", "<additional>",
             f"    <vTypeDistribution id={quoteattr(dist_id)}>"]
    for j in range(n):
        p = {k: float(draws[k][j]) for k in ("v0", "T", "s0", "a", "b")}
        lines.append(f'        <vType id="{dist_id}_{j:04d}" carFollowModel="IDM" accel="{p["a"]:.6g}" '
                     f'decel="{p["b"]:.6g}" tau="{p["T"]:.6g}" minGap="{p["s0"]:.6g}" maxSpeed="{p["v0"]:.6g}" '
                     f'delta="{delta:g}" stepping="{model.dt:g}" speedFactor="1" speedDev="0" '
                     f'probability="{1.0 / n:.10g}"/>')
    lines += ["    </vTypeDistribution>", "</additional>", ""]
    out = Path(out)
    atomic_write_text(out, "\n".join(lines))
    return out
