"""The evaluation protocol's tables, the CLI, and the platoon."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bayes_cf.cli import main
from bayes_cf.data import load
from bayes_cf.evaluation import evaluate_model, summary_table
from bayes_cf.fitting import fit_map
from bayes_cf.simulate import TrapezoidLeader, simulate_platoon
from bayes_cf.specs import InferenceSpec, MODELS_DIR, load_model_spec

ROOT = Path(__file__).resolve().parents[1]
INF = InferenceSpec.from_dict({"method": "map", "map": {"max_epochs": 2}, "split": {"n_test": 4}})


@pytest.fixture(scope="module")
def fhwa():
    return load("fhwa-hv")


@pytest.fixture(scope="module")
def fitted(fhwa):
    return {n: fit_map(load_model_spec(MODELS_DIR / f"{n}.toml"), INF, fhwa, quiet=True)
            for n in ("idm-se", "idm-white", "deepar-gibbs")}


def test_tidy_scores_and_the_papers_layout(fitted, fhwa):
    frames = []
    for name, r in fitted.items():
        scores, ro = evaluate_model(r.model, fhwa.subset(r.split["test"]), samples=10, seed=0)
        frames.append(scores)
        assert list(scores.columns) == ["model", "mean", "residual", "method", "conditioning", "mode", "pair", "start",
                                        "t0", "state", "metric", "value"]
        assert set(scores["metric"]) == {"RMSE", "CRPS", "ES", "COV50", "COV90"}
        assert (scores["conditioning"] == "exact").all() and (scores["mode"] == "conditioned").all()
        assert len(scores) == len(ro.starts) * 15 and np.isfinite(scores["value"]).all()
    table = summary_table(pd.concat(frames))
    assert list(table.index) == [f"{m}({s})" for m in ("RMSE", "CRPS", "ES") for s in ("a", "v", "s")]
    assert list(table.columns) == ["DeepAR", "IDM"]
    cell = table.loc["RMSE(a)", "IDM"].split(" / ")
    assert len(cell) == 4 and cell[0] == "-" and cell[1] == "-" and cell[2] != "-" and cell[3] != "-"


def test_summary_table_spread_across_seeds_and_the_best_marked():
    rows = []
    for seed, (g, w, nuts) in enumerate([(1.0, 2.0, 0.5), (3.0, 2.0, 0.7)]):
        for start in range(2):  # the mean over starts first: each seed's value is the same for both starts
            for metric in ("RMSE", "CRPS", "ES"):
                for state in ("a", "v", "s"):
                    rows += [("deepar-gibbs", "deepar", "gibbs", "map", g), ("deepar-white", "deepar", "white", "map", w),
                             ("idm-se", "idm", "se", "nuts", nuts)]
                    rows[-3:] = [(*r[:4], start, seed, metric, state, r[4]) for r in rows[-3:]]
    scores = pd.DataFrame(rows, columns=["model", "mean", "residual", "method", "start", "seed", "metric", "state",
                                         "value"])
    table = summary_table(scores, mark=("<", ">"))
    assert list(table.columns) == ["DeepAR", "IDM (NUTS)"]
    # gibbs: seeds 1 and 3 -> 2 ± 1.414; white: 2 ± 0; the NUTS IDM's SE: 0.6 ± 0.141, the row's best
    assert table.loc["CRPS(v)", "DeepAR"] == "2.000±1.414 / - / - / 2.000±0.000"
    assert table.loc["CRPS(v)", "IDM (NUTS)"] == "- / - / <0.600±0.141> / -"
    single = summary_table(scores[scores["seed"] == 0])
    assert single.loc["ES(a)", "DeepAR"] == "1.000 / - / - / 2.000"  # one seed: no spread, no marks


def test_cli_evaluate_writes_tables(fhwa, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["fit", str(MODELS_DIR / "idm-se.toml"), "--data", "fhwa-hv", "--out", str(run),
                 "--max-epochs", "2", "--quiet"]) == 0
    out = tmp_path / "eval"
    assert main(["evaluate", str(run), "--data", "fhwa-hv", "--out", str(out), "--samples", "8"]) == 0
    stdout = capsys.readouterr().out
    info = json.loads(stdout.strip().splitlines()[-1])
    assert info["pairs"] == "the fit's test pairs" and info["rollouts"] == info["starts"] * 8
    assert isinstance(info["mean_degenerate"], bool) and "bound_hits" in info and "outside_training_share" in info
    for f in ("scores.csv", "scores.parquet", "summary.md", "summary.json", "calibration.csv", "calibration.parquet"):
        assert (out / f).exists()
    assert pd.read_parquet(out / "scores.parquet").equals(pd.read_csv(out / "scores.csv"))
    md = (out / "summary.md").read_text()
    assert "RMSE(a)" in md and "Calibration" in md and "conditioning: exact" in md
    summary = json.loads((out / "summary.json").read_text())
    assert summary["conditioning"] == "exact" and {r["state"] for r in summary["calibration"]} == {"a", "v", "s"}
    # the paper's rule and the decomposition, recorded in every output
    paper = tmp_path / "eval-paper"
    assert main(["evaluate", str(run), "--data", "fhwa-hv", "--out", str(paper), "--samples", "8",
                 "--conditioning", "paper", "--decompose", "--quiet"]) == 0
    sc = pd.read_parquet(paper / "scores.parquet")
    assert set(sc["conditioning"]) == {"paper"} and set(sc["mode"]) == {"conditioned", "unconditioned", "off"}
    assert "Decomposition" in (paper / "summary.md").read_text()
    assert json.loads((paper / "summary.json").read_text())["rollouts"]["conditioning"] == "paper"
    # not a run folder: one line, exit 2
    assert main(["evaluate", str(tmp_path), "--data", "fhwa-hv", "--out", str(out)]) == 2
    assert "no fit.json" in capsys.readouterr().err


def test_platoon_runs_and_reports_string_stability(fitted):
    m = fitted["idm-se"].model
    leader = TrapezoidLeader(v_high=12.0, v_low=6.0, t_start=20.0, ramp_down=10.0, hold=10.0, ramp_up=10.0)
    pl = simulate_platoon(m, n_vehicles=8, duration=90.0, leader=leader, seed=0)
    K = int(round(90.0 / m.dt))
    assert pl.p.shape == (9, K + 1) and pl.gap.shape == (8, K + 1)
    assert np.allclose(pl.v[0], leader.speed(pl.t))
    ss = pl.string_stability()
    assert list(ss["vehicle"]) == list(range(9)) and ss["amplification"].iloc[0] == 1.0
    ts = pl.time_space(every=10)
    assert set(ts.columns) == {"vehicle", "t", "p", "v"} and len(ts) == 9 * len(range(0, K + 1, 10))
    assert pl.info["collisions"] == int(pl.collided.sum())
    again = simulate_platoon(m, n_vehicles=8, duration=90.0, leader=leader, seed=0)
    assert np.array_equal(again.p, pl.p)
    # followers start at the model's equilibrium gap behind each other
    assert np.allclose(pl.gap[:, 0], pl.info["initial_gap"])


def test_decomposition_modes(fitted, fhwa):
    """Off is the mean alone (no spread, one trajectory per start); unconditioned and conditioned differ
    only in the history the residual sees; the conditioned scores are the protocol's."""
    from bayes_cf.evaluation import decomposition_table

    r = fitted["idm-se"]
    test = fhwa.subset(r.split["test"][:2])
    scores, ro, cal = evaluate_model(r.model, test, samples=30, seed=0, decompose=True, calibration=True)
    assert set(scores["mode"]) == {"off", "unconditioned", "conditioned"}
    off = cal[cal["mode"] == "off"]
    assert np.allclose(off["spread2"], 0.0) and ro.info["residual"] == "conditioned"
    t = decomposition_table(scores)
    assert list(t.columns) == [f"CRPS({s}) {m}" for s in ("v", "s") for m in ("off", "unconditioned", "conditioned")]
    # the residual's history helps the first steps: conditioned beats unconditioned on a at step 1
    a1 = cal[(cal["state"] == "a") & (cal["step"] == 1)].set_index("mode")["error2"]
    assert a1["conditioned"] < a1["unconditioned"]
    # the summary table shows the protocol's numbers only
    only = summary_table(scores[scores["mode"] == "conditioned"])
    assert summary_table(scores).equals(only)
