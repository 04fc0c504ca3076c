"""The public Python interface (``import bayes_cf as bcf``): cheap to import, every name there, a fit that can be
evaluated, simulated and turned into ArviZ data, and a MAP point mass that ``az.compare`` takes beside NUTS."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import bayes_cf as bcf

ROOT = Path(__file__).resolve().parents[1]


def test_import_is_cheap_and_every_public_name_resolves():
    code = ("import sys, bayes_cf as bcf; heavy = {'torch', 'pyro', 'arviz', 'dask', 'pandas', 'matplotlib'}; "
            "print(sorted(heavy & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]", out.stdout
    for name in bcf.__all__:
        assert getattr(bcf, name) is not None, name
    assert {"load", "fit", "evaluate", "simulate_rollouts", "simulate_platoon", "load_run", "ablate", "report",
            "ModelSpec", "InferenceSpec", "settings"} <= set(bcf.__all__)
    assert bcf.settings.simulation_jitter.value() > 0
    with pytest.raises(AttributeError, match="no attribute 'fitt'"):
        bcf.fitt  # noqa: B018


def _dense_multistate_ll(batch, i: int, p: dict) -> float:
    """The multi-state IDM + SE log density of segment ``i`` as one dense 3T x 3T Gaussian (the reference)."""
    from scipy.stats import multivariate_normal

    dt = batch.dt
    x = batch.context[i, batch.warmup:].double().numpy()
    s, dv, v = x[:, 0], x[:, 1], x[:, 2]
    s_star = p["s0"] + np.clip(v * p["T"] + v * dv / (2.0 * np.sqrt(p["a"] * p["b"])), 0.0, None)
    a_mean = (p["a"] * (1.0 - (v / p["v0"]) ** 4 - (s_star / s) ** 2))[:-1]
    a_obs, v_obs, p_obs = (batch.a[i].numpy(), batch.v[i].numpy(), batch.p[i].numpy())
    loc = np.concatenate([a_mean, v_obs[:-1] + a_mean * dt, p_obs[:-1] + v_obs[:-1] * dt + 0.5 * a_mean * dt * dt])
    y = np.concatenate([a_obs[:-1], v_obs[1:], p_obs[1:]])
    t = batch.t[i].numpy()[:-1]
    K = p["sigma"] ** 2 * np.exp(-np.subtract.outer(t, t) ** 2 / (2.0 * p["lengthscale"] ** 2))
    c = np.array([1.0, dt, dt * dt / 2.0])
    noise = np.repeat(np.array([p["sigma_0"], p["sigma_v"], p["sigma_p"]]) ** 2, len(t))
    cov = np.kron(np.outer(c, c), K) + np.diag(noise)
    return float(multivariate_normal(loc, cov).logpdf(y))


@pytest.fixture(scope="module")
def idm_fit(tmp_path_factory):
    out = tmp_path_factory.mktemp("api") / "idm-se"
    return bcf.fit("idm-se", data="fhwa-hv", inference="map", out=out, max_epochs=1)


def test_fit_returns_a_fit_that_evaluates_simulates_and_reloads(idm_fit, tmp_path):
    f = idm_fit
    assert isinstance(f, bcf.Fit) and f.method == "map" and f.model_spec.name == "idm-se"
    assert (f.path / "fit.json").is_file() and set(f.parameters) >= {"v0", "T", "s0", "a", "b", "sigma_v"}
    again = bcf.fit("idm-se", data="fhwa-hv", inference="map", out=f.path, max_epochs=1)  # finished: not refitted
    assert json.loads((again.path / "fit.json").read_text())["history"] == f.record["history"]
    scores = f.evaluate(samples=10, horizon=2.0, out=tmp_path / "eval")
    assert {"model", "state", "metric", "value"} <= set(scores.columns)
    assert set(scores["state"]) == {"a", "v", "s"} and (tmp_path / "eval" / "summary.json").is_file()
    assert scores.equals(bcf.evaluate(f.path, samples=10, horizon=2.0, out=tmp_path / "eval"))  # the same, read again
    ro = f.simulate_rollouts(samples=5, horizon=2.0)
    assert ro.summary()["rollouts"] == 5 * ro.summary()["starts"] > 0
    platoon = bcf.simulate_platoon(f.path, n_vehicles=3, duration=30.0)
    assert platoon.v.shape[0] == 4
    loaded = bcf.load_run(f.path)
    assert loaded.record["seed"] == 0 and loaded.parameters == f.parameters
    with pytest.raises(bcf.DataError, match="no fitted model|no fit"):
        bcf.load_run(tmp_path / "nothing-here")


def test_map_point_mass_scores_the_bayesian_fits_segments_exactly(idm_fit):
    """The point mass's log-likelihood is over the segments a Bayesian fit of the same split and seed scores
    (:func:`~bayes_cf.fitting.select_segments`), each equal to the dense multi-state Gaussian at the fit."""
    from bayes_cf.fitting import select_segments

    f = idm_fit
    idata = f.to_inference_data()
    site = f.model.site
    ll = idata.log_likelihood[site].values
    assert ll.shape[:2] == (1, 1) and idata.posterior.sizes["draw"] == 1
    train = f.data().subset(f.record["split"]["train"])
    bs = f.inference_spec.bayes
    batch = select_segments(train, bs.n_segments, bs.segment_length, seed=0)
    assert list(idata.log_likelihood["pair"].values) == [str(p) for p in batch.pairs]
    for i in (0, len(batch.pairs) // 2, len(batch.pairs) - 1):
        ref = _dense_multistate_ll(batch, i, f.parameters)
        assert ll[0, 0, i] == pytest.approx(ref, rel=1e-7, abs=1e-6)
    assert idata.posterior["T"].item() == pytest.approx(f.parameters["T"])


def test_az_compare_takes_a_map_fit_beside_nuts(quick_demo):
    import arviz as az

    out, _ = quick_demo
    cells = out / "cells"
    nuts = bcf.load_run(next(cells.glob("idm-se-nuts-s0-*")))
    mapped = bcf.load_run(next(cells.glob("idm-se-map-s0-*")))
    point = mapped.to_inference_data(like=nuts)
    post = nuts.to_inference_data()
    site = nuts.model.site
    assert point.log_likelihood[site].shape[2:] == post.log_likelihood[site].shape[2:]
    assert list(point.log_likelihood["pair"].values) == list(post.log_likelihood["pair"].values)
    np.testing.assert_array_equal(point.observed_data[site].values, post.observed_data[site].values)
    with warnings.catch_warnings():   # WAIC's own caution on the tiny quick-demo posterior: not what is tested
        warnings.simplefilter("ignore", UserWarning)
        table = az.compare({"map": point, "nuts": post}, ic="waic")
    assert set(table.index) == {"map", "nuts"} and table.loc["map", "p_waic"] == 0.0


def test_ablate_and_report_from_python(tmp_path):
    """A two-cell grid through ``bcf.ablate`` on twelve pairs (one epoch, few rollouts), then its report."""
    full = bcf.load("fhwa-hv")
    table = full.subset(full.durations().sort_values().index[-12:], name="fhwa-hv-12")
    quick = bcf.InferenceSpec.from_dict({"method": "map", "map": {"max_epochs": 1, "batch_size": 8, "min_steps": 0},
                                         "split": {"n_test": 2, "min_test_duration": 20.0}})
    res = bcf.ablate(["idm-se", "idm-white"], [quick], data=table, out=tmp_path / "grid", workers=1,
                     protocol={"samples": 5, "horizon": 2.0, "platoon_vehicles": 2, "platoon_duration": 20.0,
                               "example_rollouts": 5})
    assert not res.failed and len(res.records) == 2
    assert set(res.scores["model"]) == {"idm-se", "idm-white"}
    out = bcf.report(tmp_path / "grid")
    assert Path(out["html"]).is_file() and Path(out["markdown"]).is_file()
