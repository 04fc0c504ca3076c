"""Fitted models inside Eclipse SUMO: the controller, the scenarios, the command, the export.

Every test here runs real SUMO (the ``bayes_cf[sumo]`` extra, which the README's test command installs)."""

import json
from pathlib import Path
import subprocess
import xml.etree.ElementTree as ET

import numpy as np
import pandas as pd
import pytest
import torch

import cli_runner

from bayes_cf.sumo.engine import sumo_version  # noqa: E402 - imports no SUMO module (libsumo prints at import)

if sumo_version() is None:
    pytest.skip("SUMO's wheels (the bayes_cf[sumo] extra) are not installed", allow_module_level=True)

from bayes_cf.model import CarFollowingModel  # noqa: E402
from bayes_cf.specs import ModelSpec  # noqa: E402
from bayes_cf.sumo import ModelDrivers, platoon, ring, run_scenario  # noqa: E402
from bayes_cf.sumo import scenarios  # noqa: E402

IDM = dict(v0=12.0, T=1.0, s0=2.0, a=1.0, b=1.5)


def _idm_model(residual="white", **scales):
    spec = ModelSpec.from_dict({"name": f"idm-{residual}-fixed", "mean": "idm", "residual": residual})
    m = CarFollowingModel(spec, 0.2)
    for k, v in IDM.items():
        m.mean.set_param(k, v)
    with torch.no_grad():
        for k, v in scales.items():
            setattr(m.residual, k, v)
    return m.eval()


def test_the_coupling_equals_sumos_own_idm_on_the_ring(tmp_path):
    """The IDM mean at fixed parameters with no residual, driving the ring through the controller, against
    SUMO's IDM with the same parameters (one IDM update per step, ``stepping = dt``; the lane's limit at v0)
    from the same uneven start: 22 vehicles for 300 s, through stop-and-go waves (vehicles stop and go
    again). The two differ by the float32 rounding of the project's context (1e-9 m/s at the first step),
    which the unstable flow amplifies to a few 1e-6 m/s; the tolerance is 1e-4 m/s and 1e-3 m."""
    ours = run_scenario(_idm_model(), ring(tmp_path / "ours", duration=300, seed=1, jitter=1.0, speed_limit=12.0),
                        tmp_path / "ours", residual="off", fcd=False)
    theirs = run_scenario(None, ring(tmp_path / "sumo", duration=300, seed=1, jitter=1.0, speed_limit=12.0,
                                     driver="IDM", idm=IDM), tmp_path / "sumo", fcd=False)
    a = ours.trajectories.set_index(["step", "vehicle"]).sort_index()
    b = theirs.trajectories.set_index(["step", "vehicle"]).sort_index()
    assert len(a) == len(b) == 22 * 1501
    assert a["model"].all() and not b["model"].any()
    assert (a["v"] - b["v"]).abs().max() < 1e-4
    assert (a["distance"] - b["distance"]).abs().max() < 1e-3
    assert (a["leader"] == b["leader"]).all()
    s = ours.summary()
    assert s["oscillation_amplitude"] > 5.0 and s["wave_speed_kmh"] < -5.0   # a wave runs upstream
    assert ours.info["controller"]["speed_clipped"] > 0                        # some vehicles stopped
    assert s["collisions"] == 0
    assert abs(s["wave_speed_kmh"] - theirs.summary()["wave_speed_kmh"]) < 0.1


def test_a_platoon_in_sumo_equals_the_projects_platoon(tmp_path):
    """The project's platoon (:func:`simulate_platoon`) and the same platoon in SUMO, with the same residual
    draws: the residual's predictive is computed from each vehicle's window from scratch in SUMO and by
    rank-two updates in the platoon, so they differ by rounding only (under 1e-3 m/s over 300 s)."""
    from bayes_cf.simulate import TrapezoidLeader, simulate_platoon

    m = _idm_model("se", lengthscale=1.0, sigma=0.3)
    leader = TrapezoidLeader(v_high=12.0, v_low=4.0, t_start=60.0, ramp_down=10.0, hold=30.0, ramp_up=20.0)
    n, T = 12, 300.0
    pl = simulate_platoon(m, n_vehicles=n, duration=T, leader=leader, seed=3)
    sc = platoon(tmp_path, leader.speed, vehicles=n, duration=T, gap=pl.info["initial_gap"])
    z = torch.randn(int(T / 0.2), n, generator=torch.Generator().manual_seed(3), dtype=torch.float64).numpy()
    run = run_scenario(m, sc, tmp_path, seed=3, z=z, fcd=False)
    V = run.trajectories.pivot(index="step", columns="vehicle", values="v")[sc.order].to_numpy().T
    assert V.shape == pl.v.shape
    assert np.abs(V - pl.v).max() < 1e-3
    assert np.abs(V[1:] - V[1:, :1]).max() > 0.1        # the residual moved the followers
    assert run.summary()["collisions"] == pl.safety()["collisions"] == 0


def test_each_vehicle_keeps_its_own_state_whoever_else_is_driven():
    """A vehicle's accelerations do not depend on which other vehicles the model drives beside it, nor on
    their order: its recurrent state, residual window and draw follow it by its id (a DeepAR-style network
    with the Gibbs residual, the hardest state to carry)."""
    spec = ModelSpec.from_dict({"name": "deepar-gibbs-test", "mean": "deepar", "residual": "gibbs"})
    torch.manual_seed(0)
    m = CarFollowingModel(spec, 0.2).eval()
    steps = 12
    rng = np.random.default_rng(0)
    ctx = {vid: (20 + rng.normal(0, 1, steps), rng.normal(0, 0.3, steps), 10 + rng.normal(0, 0.5, steps))
           for vid in ("a", "b", "c")}
    z = {vid: rng.standard_normal(steps) for vid in ctx}

    def drive(schedule):
        d = ModelDrivers(m)
        out = {vid: [] for vid in ctx}
        for k in range(steps):
            ids = schedule(k)
            res = d.step(ids, [ctx[v][0][k] for v in ids], [ctx[v][1][k] for v in ids], [ctx[v][2][k] for v in ids],
                         k * 0.2, z=np.array([z[v][k] for v in ids]))
            for v, a in zip(ids, res["a"]):
                out[v].append(a)
        return out

    alone = {vid: drive(lambda k, v=vid: [v])[vid] for vid in ctx}
    together = drive(lambda k: ["c", "a", "b"] if k % 2 else ["b", "c", "a"])
    for vid in ctx:
        np.testing.assert_allclose(together[vid], alone[vid], rtol=1e-5, atol=1e-6)
    late = drive(lambda k: ["a", "b"] if k < 5 else ["b", "a", "c"])       # c enters at step 5: a fresh start
    c_fresh = ModelDrivers(m)
    first = c_fresh.step(["c"], [ctx["c"][0][5]], [ctx["c"][1][5]], [ctx["c"][2][5]], 1.0, z=np.array([z["c"][5]]))
    np.testing.assert_allclose(late["c"][0], first["a"][0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(late["a"], alone["a"], rtol=1e-5, atol=1e-6)


def test_a_free_road_a_posterior_draw_per_vehicle_and_a_vehicle_that_leaves():
    """No leader, or one beyond the free-road gap, is the free-road context; each vehicle keeps the draw it
    entered with; a vehicle that left is forgotten and a new one takes the next draw."""
    from bayes_cf.dynamics.idm import idm_acceleration

    def idm(s, v0):
        return idm_acceleration(s, 0.0, 8.0, v0, IDM["T"], IDM["s0"], IDM["a"], IDM["b"])

    m = _idm_model()
    draws = {"v0": np.array([10.0, 20.0, 30.0, 40.0])}
    d = ModelDrivers(m, draws=draws, residual="off", free_gap=150.0)
    res = d.step(["x", "y", "z"], [np.nan, 240.0, np.nan], [0.0, 3.0, 0.0], [8.0] * 3, 0.0)
    np.testing.assert_allclose(res["a"], [idm(150.0, v0) for v0 in (10.0, 20.0, 30.0)], rtol=1e-5)
    assert d.counts["free_road_steps"] == 3
    d.remove(["y"])
    assert "y" not in d and len(d) == 2
    res = d.step(["w", "x", "z"], [30.0] * 3, [0.0] * 3, [8.0] * 3, 0.2)    # w enters: the fourth draw
    np.testing.assert_allclose(res["a"], [idm(30.0, 40.0), idm(30.0, 10.0), idm(30.0, 30.0)], rtol=1e-5)


@pytest.mark.parametrize("mean,residual", [("idm", "matern52"), ("mlp", "gibbs"), ("deepar", "se"),
                                           ("deepar", "white")])
def test_the_controller_is_the_projects_own_step(mean, residual):
    """Fed the states of the project's platoon step by step, with the platoon's own standard normals and
    residual window, the controller gives the platoon's accelerations: the same mean (with its recurrent
    state), the same conditioned residual draw, the same limits, for every kind of mean and residual, up to
    the first contact of these untrained networks' platoons (where the platoon rewrites the acceleration).
    The platoon updates each window's inverse by rank-two corrections and the controller factorises it
    afresh: on the ill-conditioned windows of smooth kernels the two differ by rounding of up to about 1e-3
    m/s^2 (a state or draw mixed up between vehicles moves the acceleration by tenths)."""
    from bayes_cf.simulate import TrapezoidLeader, simulate_platoon

    torch.manual_seed(0)
    m = CarFollowingModel(ModelSpec.from_dict({"name": f"{mean}-{residual}-test", "mean": mean,
                                               "residual": residual}), 0.2)
    if mean == "idm":
        for k, v in IDM.items():
            m.mean.set_param(k, v)
    m.mean.scaler.fit(torch.tensor([[5.0, -2.0, 2.0], [60.0, 2.0, 20.0]]))
    m.eval()
    leader = TrapezoidLeader(v_high=10.0, v_low=6.0, t_start=10.0, ramp_down=5.0, hold=5.0, ramp_up=5.0)
    n, T = 6, 40.0
    pl = simulate_platoon(m, n_vehicles=n, duration=T, leader=leader, seed=1)
    K = int(T / 0.2)
    first_contact = int(round(pl.events["t"].min() / 0.2)) - 1 if len(pl.events) else K  # a contact rewrites a
    assert first_contact > 50
    z = torch.randn(K, n, generator=torch.Generator().manual_seed(1), dtype=torch.float64).numpy()
    d = ModelDrivers(m, history=pl.info["history"])
    ids = [f"f{i}" for i in range(n)]
    gap = pl.gap
    for k in range(first_contact):
        res = d.step(ids, gap[:, k], pl.closing_speed[:, k], pl.v[1:, k], k * 0.2, z=z[k])
        np.testing.assert_allclose(res["a"], pl.a[1:, k], rtol=1e-3, atol=2e-3)


def test_the_merge_changes_leaders_and_vehicles_leave_the_network(tmp_path):
    """On the on-ramp merge with half the vehicles the model's: leaders change (lane changes, merges),
    vehicles drive on a free road and leave the network, and the run keeps going; the model's vehicles see
    the acceleration lane's end as a standing leader and leave it without SUMO's emergency stops."""
    m = _idm_model("se", lengthscale=1.0, sigma=0.2)
    m.mean.scaler.fit(torch.tensor([[5.0, -2.0, 5.0], [60.0, 2.0, 30.0]]))
    run = run_scenario(m, scenarios.merge(tmp_path, share=0.5, duration=150.0), tmp_path, fcd=False)
    tr = run.trajectories
    mine = tr[tr["model"]]
    assert mine["vehicle"].nunique() > 20 and (~tr["model"]).any()
    leaders = mine[mine["leader"] != ""].groupby("vehicle")["leader"].nunique()
    assert (leaders > 1).sum() >= 3                                   # leader changes
    assert (mine["leader"] == "").any()                               # free road
    assert run.info["controller"]["free_road_steps"] > 0
    last = tr.groupby("vehicle")["step"].max()
    assert (last < tr["step"].max()).sum() >= 10                      # vehicles that left
    s = run.summary()
    assert s["throughput_veh_per_h"] > 1000 and 0 <= s["share_ttc_under_1_5s"] < 0.2
    assert (mine["leader"] == ":lane-end").any() and s["sumo_emergency_stops"] == 0


def test_traci_drives_the_same_run_as_libsumo(tmp_path):
    m = _idm_model("se", lengthscale=1.0, sigma=0.3)
    runs = [run_scenario(m, ring(tmp_path / e, duration=40, seed=2), tmp_path / e, engine=e, seed=5, fcd=False)
            for e in ("libsumo", "traci")]
    a, b = (r.trajectories.set_index(["step", "vehicle"]).sort_index() for r in runs)
    assert (a["v"] - b["v"]).abs().max() < 1e-9


def test_contact_stops_a_model_vehicle_behind_its_leader(tmp_path):
    """A mean that never brakes (each vehicle its own constant acceleration, so that they close in on each
    other): under the default rule a model vehicle that would reach its leader ends the step at a zero gap
    behind it and each contact is counted (one still too fast to stop even at speed 0 overlaps, as SUMO
    records); under SUMO's rule alone the vehicles collide in SUMO and overlap further."""
    from bayes_cf.means import MeanOutput

    m = _idm_model()

    def never_brakes(x, state=None, **kw):
        return MeanOutput(torch.linspace(0.2, 1.5, x.shape[0]), None, None), state

    m.mean.step = never_brakes
    done = {rule: run_scenario(m, ring(tmp_path / rule, duration=60, seed=0), tmp_path / rule, residual="off",
                               fcd=False, contact=rule) for rule in ("stop", "sumo")}
    runs = {rule: r.summary() for rule, r in done.items()}

    def _after_contact(_):
        return int(done["stop"].collisions["after_contact"].sum())
    stop, sumo = runs["stop"], runs["sumo"]
    assert stop["contacts"] > 0 and stop["collisions"] == stop["contacts"] + (
        stop["sumo_collision_events"] - _after_contact(tmp_path / "stop"))          # each event counted once
    assert stop["sumo_collision_events"] < 0.2 * stop["contacts"]   # overlaps only where no speed >= 0 avoids it
    assert stop["min_gap"] > sumo["min_gap"] + 1.0
    assert sumo["sumo_collision_events"] > 0 and sumo["contacts"] == 0
    assert sumo["collisions"] == sumo["sumo_collision_events"]


# ---------------------------------------------------------------------- the command and the export
def _cli(*args, cwd=None):
    return cli_runner.run(*args, cwd=cwd)


@pytest.fixture(scope="module")
def map_run(tmp_path_factory):
    import bayes_cf as bcf

    out = tmp_path_factory.mktemp("sumo_fit") / "idm-se"
    bcf.fit("idm-se", data="fhwa-hv", inference="map", out=out, max_epochs=2)
    return out


def test_the_sumo_command_writes_its_outputs_resumes_and_refuses_bad_input(map_run, tmp_path, capsys):
    out = tmp_path / "ring"
    done = _cli("sumo", map_run, "--scenario", "ring", "--duration", "60", "--out", out, "--quiet")
    assert done.returncode == 0, done.stderr
    assert done.stderr == "" and len(done.stdout.strip().splitlines()) == 1   # no third-party notices
    line = json.loads(done.stdout.strip().splitlines()[-1])
    assert line["scenario"] == "ring" and line["model_vehicles"] == 22
    for name in ("summary.json", "sumo.json", "trajectories.parquet", "collisions.csv", "contacts.csv",
                 "timespace.png", "speeds.png", "scenario/fcd.xml", "scenario/net.net.xml", "scenario/routes.rou.xml"):
        assert (out / name).exists(), name
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["baselines"]) == {"sumo-idm", "sumo-eidm", "sumo-krauss", "sumo-idm-fitted-parameters"}
    assert summary["published"]["wave_speed_upstream_kmh"] == 20.0
    assert summary["provenance"]["sumo"].startswith("1.28")
    tr = pd.read_parquet(out / "trajectories.parquet")
    assert tr["vehicle"].nunique() == 22 and len(tr) == 22 * 301
    fcd = ET.parse(out / "scenario" / "fcd.xml").getroot()
    assert len(fcd.findall("timestep")) > 290
    again = _cli("sumo", map_run, "--scenario", "ring", "--duration", "60", "--out", out, "--quiet")
    assert again.returncode == 0 and json.loads(again.stdout.strip().splitlines()[-1]) == line
    other = _cli("sumo", map_run, "--scenario", "ring", "--duration", "50", "--out", out, "--quiet")
    assert other.returncode == 2 and "--overwrite" in other.stderr and len(other.stderr.strip().splitlines()) == 1
    for args, words in ((["--scenario", "ring", "--vehicles", "1"], "at least 2"),
                        (["--scenario", "ring", "--vehicles", "60"], "do not fit"),
                        (["--scenario", "merge", "--vehicles", "5"], "does not apply"),
                        (["--scenario", "ring", "--share", "0.5"], "merge scenario only"),
                        (["--scenario", "merge", "--share", "1.5"], "share must be"),
                        (["--scenario", "ring", "--duration", "0"], "duration must be"),
                        (["--scenario", "loop"], "invalid choice")):
        rc, err = _main(capsys, "sumo", map_run, *args, "--out", tmp_path / "bad", "--quiet")
        assert rc == 2, (args, err)
        assert words in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    rc, err = _main(capsys, "sumo", tmp_path / "nothing", "--scenario", "ring", "--out", tmp_path / "bad2")
    assert rc == 2 and "fit.json" in err
    rc, err = _main(capsys, "sumo", map_run, "--scenario", "ring", "--out", map_run)
    assert rc == 2 and "holds a fit" in err                     # never into a fit's folder
    rc, err = _main(capsys, "sumo-export", map_run, "--out", tmp_path / "v.add.xml")
    assert rc == 2 and "Bayesian fit" in err
    assert not (tmp_path / "bad").exists() and not (tmp_path / "v.add.xml").exists()


def _main(capsys, *args):
    """The command line in this process (the refusals come before any SUMO or model work)."""
    from bayes_cf.cli import main

    capsys.readouterr()
    try:
        rc = main([str(a) for a in args])
    except SystemExit as exc:   # argparse's usage errors
        rc = exc.code
    return rc, capsys.readouterr().err


@pytest.mark.parametrize("hierarchical", [False, True])
def test_a_posterior_becomes_a_vtype_distribution_sumo_runs(tmp_path, hierarchical):
    """``sumo-export``: the posterior's draws as IDM vehicle types (pooled: the draws themselves; hierarchical:
    new drivers of the population), loaded and driven by SUMO without bayes_cf."""
    from bayes_cf.dynamics import simulate_truth
    from bayes_cf.fitting import fit_bayes
    from bayes_cf.specs import InferenceSpec
    from bayes_cf.sumo.engine import binary

    data = simulate_truth(n_pairs=8, duration=40, seed=0)
    inf = InferenceSpec.from_dict({"method": "svi", "svi": {"steps": 60, "draws": 50}, "split": {"n_test": 0},
                                   "bayes": {"n_segments": 6, "segment_length": 20, "posterior_predictive_draws": 2,
                                             "prior_predictive": False, "hierarchical": hierarchical}})
    spec = ModelSpec.from_dict({"name": "idm-se", "mean": "idm", "residual": "se"})
    run = tmp_path / "run"
    fit_bayes(spec, inf, data, out_dir=run, seed=0, quiet=True)
    out = tmp_path / "vtypes.add.xml"
    done = _cli("sumo-export", run, "--out", out, "--draws", "40")
    assert done.returncode == 0, done.stderr
    root = ET.parse(out).getroot()
    types = root.find("vTypeDistribution").findall("vType")
    assert len(types) == 40 and all(t.get("carFollowModel") == "IDM" for t in types)
    T = np.array([float(t.get("tau")) for t in types])
    assert np.all(T > 0) and T.std() > 0
    assert abs(sum(float(t.get("probability")) for t in types) - 1.0) < 1e-6
    sc = ring(tmp_path / "ring", driver="Krauss", duration=20)
    routes = sc.routes.read_text().replace('type="krauss"', 'type="bayes_cf"')
    routes = routes.replace(routes[routes.index("<vType"):routes.index("/>", routes.index("<vType")) + 2], "")
    sc.routes.write_text(routes)
    sim = subprocess.run([binary("sumo"), *sc.options(), "-a", str(out)], capture_output=True, text=True)
    assert sim.returncode == 0, sim.stderr[-500:]


def test_a_grid_drives_each_cells_model_in_sumo_and_the_report_shows_it(tmp_path):
    """``ablate --sumo ring``: every cell's model on the ring beside SUMO's own models, in the cell's record,
    its ``sumo/`` folder and the report; a grid without the option keeps its cell keys."""
    from dataclasses import replace

    from bayes_cf.data import load
    from bayes_cf.experiment import Protocol, grid_cells, run_grid
    from bayes_cf.reporting import build_report
    from bayes_cf.specs import INFERENCE_DIR, MODELS_DIR

    base = Protocol(samples=8, platoon_vehicles=3, platoon_duration=100.0, example_rollouts=4)
    assert "sumo" not in base.to_dict()
    protocol = replace(base, sumo="ring", sumo_duration=60.0)
    cells, _ = grid_cells([MODELS_DIR / "idm-white.toml"], [INFERENCE_DIR / "map.toml"], max_epochs=1)
    table = load("fhwa-hv")
    assert cells[0].key(table.content_hash(), base) != cells[0].key(table.content_hash(), protocol)
    out = tmp_path / "grid"
    res = run_grid(cells, table, out, protocol, workers=1, quiet=True)
    rec = res.records[0]
    assert rec["status"] == "done", rec.get("error")
    assert rec["sumo"]["scenario"] == "ring" and rec["sumo"]["model_vehicles"] == 22
    assert set(rec["sumo"]["baselines"]) == {"sumo-idm", "sumo-eidm", "sumo-krauss", "sumo-idm-fitted-parameters"}
    assert len(list((out / "cells").glob("*/sumo/summary.json"))) == 1
    rep = build_report(out)
    assert "Inside SUMO: the ring" in rep["sections"]
    md = Path(rep["markdown"]).read_text()
    assert "sumo-eidm (baseline)" in md and "wave speed (km/h)" in md
    from bayes_cf.errors import SpecError

    with pytest.raises(SpecError, match="key 'sumo'"):
        Protocol(sumo="highway")
