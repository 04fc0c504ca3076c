"""Fitted models inside SUMO: the coupling's cross-checks and cost, and the ring, platoon and merge measures.

    ../.venv/bin/python sumo_study.py cross-check
        The IDM mean at fixed parameters, no residual, on the 22-vehicle ring for 600 s through the controller,
        beside SUMO's own IDM with the same parameters in the same process: the largest speed and position
        difference, and the wall time of each (the ratio is the controller's cost over SUMO's own model).
    ../.venv/bin/python sumo_study.py platoon RUN_DIR [--vehicles 100 --duration 1000]
        The fit's platoon in SUMO beside the project's own platoon with the same residual draws: the largest
        and median speed difference, each one's collisions and amplification, and both wall times.
    ../.venv/bin/python sumo_study.py ring RUN_DIR [RUN_DIR ...] --seeds 0 1 2 3 4 [--duration 600]
        Each fit on the ring, one run per seed (the seed moves the residual draws and the start's jitter),
        beside SUMO's IDM, EIDM and Krauss on the same rings: the mean over seeds of the wave speed, the speed
        oscillation, collisions and minimum gap with a 95 % t-interval over the seeds.
    ../.venv/bin/python sumo_study.py merge RUN_DIR --shares 0 0.25 0.5 1 --seeds 0 1 2 [--duration 600]
        The on-ramp merge with those shares of the vehicles driven by the fit: throughput, mean speed,
        time-to-collision share, collisions and SUMO's emergency braking, over seeds.

    ../.venv/bin/python sumo_study.py speed [RUN_DIR] [--vehicles 1000 --duration 60]
        A load test: 1,000 vehicles on a straight three-lane road at 5 Hz, every one driven by the fit
        (default an untrained DeepAR + Gibbs: the cost does not depend on the weights), beside the same road
        with every vehicle on SUMO's IDM: wall seconds per simulated second (under 1: faster than real time),
        SUMO's own step time, the reading of the vehicles and the model's batch step separately.

Each prints one JSON line per measurement.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from common import emit
from scipy import stats


def _interval(x):
    x = np.asarray([v for v in x if v is not None], float)
    if len(x) == 0:
        return {"mean": None, "ci95": None, "n": 0}
    if len(x) == 1:
        return {"mean": float(x[0]), "ci95": None, "n": 1}
    half = float(stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x)))
    return {"mean": float(x.mean()), "ci95": [float(x.mean() - half), float(x.mean() + half)], "n": len(x),
            "values": [round(float(v), 4) for v in x]}


def cross_check(duration: float) -> None:
    import torch

    from bayes_cf.model import CarFollowingModel
    from bayes_cf.specs import ModelSpec
    from bayes_cf.sumo import ring, run_scenario

    prm = dict(v0=12.0, T=1.0, s0=2.0, a=1.0, b=1.5)
    m = CarFollowingModel(ModelSpec.from_dict({"name": "idm", "mean": "idm", "residual": "white"}), 0.2)
    for k, v in prm.items():
        m.mean.set_param(k, v)
    m.eval()
    with tempfile.TemporaryDirectory() as tmp, torch.no_grad():
        tmp = Path(tmp)
        t0 = time.perf_counter()
        ours = run_scenario(m, ring(tmp / "a", duration=duration, seed=1, jitter=1.0, speed_limit=12.0), tmp / "a",
                            residual="off", fcd=False)
        t1 = time.perf_counter()
        theirs = run_scenario(None, ring(tmp / "b", duration=duration, seed=1, jitter=1.0, speed_limit=12.0,
                                         driver="IDM", idm=prm), tmp / "b", fcd=False)
        t2 = time.perf_counter()
    a = ours.trajectories.set_index(["step", "vehicle"]).sort_index()
    b = theirs.trajectories.set_index(["step", "vehicle"]).sort_index()
    so, st = ours.summary(), theirs.summary()
    emit(check="controller IDM vs SUMO IDM, ring", vehicles=22, duration_s=duration,
         max_speed_difference=float((a["v"] - b["v"]).abs().max()),
         max_position_difference=float((a["distance"] - b["distance"]).abs().max()),
         wave_speed_kmh=[so["wave_speed_kmh"], st["wave_speed_kmh"]],
         oscillation_kmh=[so["oscillation_amplitude_kmh"], st["oscillation_amplitude_kmh"]],
         seconds_controller=round(t1 - t0, 2), seconds_sumo_idm=round(t2 - t1, 2),
         ratio=round((t1 - t0) / (t2 - t1), 2))


def platoon(run_dir: str, vehicles: int, duration: float) -> None:
    from bayes_cf.sumo.study import sumo_study

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        s = sumo_study(run_dir, "platoon", Path(tmp) / "p", vehicles=vehicles, duration=duration, seed=0)
        t = time.perf_counter() - t0
    b = s["baselines"]["bayes_cf-platoon"]
    emit(check="platoon in SUMO vs the project's platoon", model=s["settings"]["model"], vehicles=vehicles,
         duration_s=duration, max_speed_difference=b["max_speed_difference"],
         median_speed_difference=b["median_speed_difference"], compared_until_s=b.get("compared_until_s"),
         collisions=[s["collisions"], b["collisions"]],
         amplification=[s["last_vehicle_amplification"], b["last_vehicle_amplification"]],
         min_gap=[s["min_gap"], b["min_gap"]], seconds_both=round(t, 1))


def ring_study(run_dirs, seeds, duration: float) -> None:
    from bayes_cf.sumo import ring, run_scenario
    from bayes_cf.sumo.scenarios import SUMO_MODELS
    from bayes_cf.sumo.study import PUBLISHED_RING, sumo_study

    keys = ("wave_speed_kmh", "oscillation_amplitude_kmh", "mean_speed", "collisions", "min_gap",
            "share_ttc_under_1_5s")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for run_dir in run_dirs:
            runs = [sumo_study(run_dir, "ring", tmp / f"{Path(run_dir).name}-{s}", duration=duration, seed=s,
                               baselines=False) for s in seeds]
            emit(model=f"{runs[0]['settings']['model']} ({runs[0]['settings']['method']})", seeds=list(seeds),
                 duration_s=duration, **{k: _interval([r.get(k) for r in runs]) for k in keys},
                 waves_measured=sum(r.get("wave_speed_kmh") is not None for r in runs))
        for cf in SUMO_MODELS:
            runs = [run_scenario(None, ring(tmp / f"{cf}-{s}", duration=duration, seed=s, driver=cf), tmp / f"{cf}-{s}",
                                 seed=s, fcd=False).summary() for s in seeds]
            emit(model=f"SUMO {cf} (defaults)", seeds=list(seeds), duration_s=duration,
                 **{k: _interval([r.get(k) for r in runs]) for k in keys},
                 waves_measured=sum(r.get("wave_speed_kmh") is not None for r in runs))
    emit(model="published", **PUBLISHED_RING)


def merge_study(run_dir, shares, seeds, duration: float) -> None:
    from bayes_cf.sumo.study import sumo_study

    keys = ("throughput_veh_per_h", "mean_speed", "share_ttc_under_1_5s", "collisions", "sumo_emergency_braking")
    with tempfile.TemporaryDirectory() as tmp:
        for share in shares:
            runs = [sumo_study(run_dir, "merge", Path(tmp) / f"m-{share}-{s}", duration=duration, seed=s,
                               share=share, baselines=False) for s in seeds]
            emit(model=runs[0]["settings"]["model"], share=share, seeds=list(seeds), duration_s=duration,
                 **{k: _interval([r.get(k) for r in runs]) for k in keys})


def speed(run_dir, vehicles: int, duration: float) -> None:
    import torch

    from bayes_cf.model import CarFollowingModel
    from bayes_cf.specs import MODELS_DIR, load_model_spec
    from bayes_cf.sumo import run_scenario
    from bayes_cf.sumo.scenarios import highway
    from bayes_cf.sumo.study import _load

    if run_dir:
        model = _load(run_dir).model
    else:
        torch.manual_seed(0)
        model = CarFollowingModel(load_model_spec(MODELS_DIR / "deepar-gibbs.toml"), 0.2)
        model.mean.scaler.fit(torch.tensor([[5.0, -3.0, 0.0], [80.0, 3.0, 30.0]]))
    model.eval()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        res = {}
        for label, m, share in (("model", model, 1.0), ("sumo-idm", None, 0.0)):
            sc = highway(tmp / label, vehicles=vehicles, duration=duration, share=share)
            t0 = time.perf_counter()
            run = run_scenario(m, sc, tmp / label, fcd=False)
            res[label] = (time.perf_counter() - t0, run)
    wall, run = res["model"]
    ref = res["sumo-idm"][0]
    emit(benchmark="SUMO highway load", model=model.spec.name, vehicles=vehicles, lanes=3, duration_s=duration,
         steps=int(round(duration / 0.2)), wall_s=round(wall, 2), real_time_factor=round(wall / duration, 3),
         seconds=run.info["seconds"], model_step_ms=round(1000 * run.info["seconds"]["model"] / (duration / 0.2), 2),
         sumo_idm_wall_s=round(ref, 2), sumo_idm_real_time_factor=round(ref / duration, 3),
         ratio_to_sumo_idm=round(wall / ref, 2), model_vehicles=run.summary()["model_vehicles"])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=("cross-check", "platoon", "ring", "merge", "speed"))
    ap.add_argument("runs", nargs="*")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    ap.add_argument("--shares", nargs="+", type=float, default=[0.0, 0.25, 0.5, 1.0])
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--vehicles", type=int, default=None)
    a = ap.parse_args()
    if a.what == "cross-check":
        cross_check(a.duration or 600.0)
    elif a.what == "platoon":
        for r in a.runs:
            platoon(r, a.vehicles or 100, a.duration or 1000.0)
    elif a.what == "ring":
        ring_study(a.runs, a.seeds, a.duration or 600.0)
    elif a.what == "merge":
        for r in a.runs:
            merge_study(r, a.shares, a.seeds, a.duration or 600.0)
    else:
        speed(a.runs[0] if a.runs else None, a.vehicles or 1000, a.duration or 60.0)


if __name__ == "__main__":
    main()
