"""The Bayesian IDM: NUTS and SVI runs, the ArviZ groups and dims, diagnostics, failing chains; recovery (slow)."""

import json
import warnings
from dataclasses import replace

import arviz as az
import torch
import pyro
import numpy as np
import pytest

from bayes_cf.cli import main
from bayes_cf.dynamics import IDMParams, Residual, simulate_truth
from bayes_cf.errors import DataError, SpecError
from bayes_cf.fitting import fit_bayes, fit_map
from bayes_cf.fitting.data_checks import require_noisy_records
from bayes_cf.fitting import bayes as bayes_mod
from bayes_cf.specs import InferenceSpec, ModelSpec, Prior

TRUTH = IDMParams(v0=25.0, T=1.3, s0=2.5, a=1.2, b=1.8)
NAMES = ["v0", "T", "s0", "a", "b", "lengthscale", "sigma", "sigma_0"]


@pytest.fixture(scope="module")
def synthetic():
    return simulate_truth(n_pairs=12, duration=40, idm=TRUTH, residual=Residual("se", 1.0, 0.2), nugget=0.05, seed=0)


def _inf(method, **bayes):
    b = {"n_segments": 4, "segment_length": 20, "posterior_predictive_draws": 5, **bayes}
    return InferenceSpec.from_dict({"method": method, "nuts": {"chains": 2, "warmup": 20, "draws": 20,
                                                               "max_tree_depth": 4},
                                    "svi": {"steps": 60, "draws": 20}, "split": {"n_test": 0}, "bayes": b})


def _spec(residual="se"):
    return ModelSpec.from_dict(dict(name=f"idm-{residual}", mean="idm", residual=residual))


def test_nuts_inference_data_has_every_group_with_dims(synthetic, tmp_path):
    r = fit_bayes(_spec(), _inf("nuts"), synthetic, out_dir=tmp_path, seed=0, quiet=True)
    idata = az.from_netcdf(tmp_path / "posterior.nc")
    for g in ("posterior", "sample_stats", "log_likelihood", "posterior_predictive", "observed_data", "prior",
              "prior_predictive"):
        assert g in idata.groups(), g
    post = idata.posterior
    assert dict(post.sizes)["chain"] == 2 and dict(post.sizes)["draw"] == 20
    assert set(NAMES) <= set(post.data_vars) and "z_v0" in post
    assert idata.log_likelihood["accel"].dims == ("chain", "draw", "segment")
    assert idata.observed_data["accel"].dims == ("segment", "step")
    assert idata.posterior_predictive["accel"].shape[-2:] == (4, 20)
    for k in ("diverging", "energy", "step_size", "tree_depth", "acceptance_rate", "lp", "n_steps"):
        assert idata.sample_stats[k].shape == (2, 20), k
    # LOO works on the pointwise log-likelihood (forty draws of four segments: its Pareto k warning is expected)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Estimated shape parameter of Pareto", category=UserWarning)
        assert np.isfinite(az.loo(idata).elpd_loo)
    d = r.diagnostics
    assert {"divergences", "bfmi", "max_r_hat", "min_ess_bulk", "summary"} <= set(d)
    assert (tmp_path / "diagnostics.json").exists() and (tmp_path / "model.pt").exists()
    draws = r.draws(7)
    assert set(draws) == set(NAMES) and all(len(v) == 7 for v in draws.values())
    # named parameters are the log-normal transforms of the sampled z
    v0, z = post["v0"].values, post["z_v0"].values
    assert np.allclose(v0, 25.0 * np.exp(0.4 * z))


@pytest.mark.parametrize("guide", ["normal", "multivariate_normal", "delta"])
def test_svi_guides(synthetic, guide):
    inf = _inf("svi")
    inf = replace(inf, svi=replace(inf.svi, guide=guide))
    r = fit_bayes(_spec(), inf, synthetic, seed=0, quiet=True)
    elbo = r.idata.sample_stats["elbo"].values.ravel()
    assert len(elbo) == 60 and np.isfinite(elbo).all()
    assert r.idata.posterior.sizes["draw"] == (1 if guide == "delta" else 20)


def test_white_and_gibbs_residuals_and_hierarchical(synthetic):
    white = fit_bayes(_spec("white"), _inf("nuts"), synthetic, seed=0, quiet=True)
    assert "lengthscale" not in white.idata.posterior and "sigma" in white.idata.posterior
    inf = _inf("nuts")
    inf = replace(inf, map=replace(inf.map, max_epochs=2))
    gibbs = fit_bayes(_spec("gibbs"), inf, synthetic, seed=0, quiet=True)
    assert "lengthscale" not in gibbs.idata.posterior and "sigma_0" in gibbs.idata.posterior
    hier = fit_bayes(_spec(), _inf("nuts", hierarchical=True), synthetic, seed=0, quiet=True)
    post = hier.idata.posterior
    assert "z_driver" in post and post["L_corr"].shape[-2:] == (5, 5) and "v0_pop" in post


def test_loo_comparison_and_prior_predictive_check(synthetic):
    from bayes_cf.fitting import compare_fits
    from bayes_cf.simulate import prior_predictive_check

    se = fit_bayes(_spec("se"), _inf("nuts"), synthetic, seed=0, quiet=True, prior_check=prior_predictive_check)
    white = fit_bayes(_spec("white"), _inf("nuts"), synthetic, seed=0, quiet=True)
    assert "not run" in white.diagnostics["prior_predictive_check"]["note"]
    table = compare_fits({"idm-se": se, "idm-white": white})
    assert set(table.index) == {"idm-se", "idm-white"} and "elpd_loo" in table.columns
    ppc = se.diagnostics["prior_predictive_check"]
    assert ppc["rollouts"] > 0 and 0.0 <= ppc["share_implausible"] <= 1.0
    assert ppc["share_implausible"] >= max(ppc["share_abs_a_over_9"], ppc["share_collisions"])


@pytest.mark.parametrize("sampler", ["lean", "pyro"])
def test_a_failing_chain_keeps_the_others(synthetic, monkeypatch, sampler):
    import bayes_cf.fitting.samplers as samplers_mod

    owner, attr = (samplers_mod, "nuts_chain") if sampler == "lean" else (samplers_mod.MCMC, "run")
    real = getattr(owner, attr)
    calls = {"n": 0}

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("boom")
        return real(*a, **k)

    monkeypatch.setattr(owner, attr, flaky)
    inf = _inf("nuts")
    inf = replace(inf, nuts=replace(inf.nuts, sampler=sampler))
    r = fit_bayes(_spec(), inf, synthetic, seed=0, quiet=True)
    assert r.idata.posterior.sizes["chain"] == 1 and r.diagnostics["sampler"] == sampler
    assert r.chain_errors == [{"chain": 0, "error": "RuntimeError: boom"}]


def test_chains_in_worker_processes_give_the_same_draws(synthetic):
    inf = _inf("nuts")
    one = fit_bayes(_spec(), inf, synthetic, seed=0, quiet=True)
    two = fit_bayes(_spec(), replace(inf, nuts=replace(inf.nuts, workers=2)), synthetic, seed=0, quiet=True)
    for k in ("z_T", "z_v0", "sigma_0"):
        np.testing.assert_array_equal(one.idata.posterior[k].values, two.idata.posterior[k].values)


def test_lean_and_pyro_samplers_agree(synthetic):
    inf = _inf("nuts")
    lean = fit_bayes(_spec(), inf, synthetic, seed=0, quiet=True)
    pyro_ = fit_bayes(_spec(), replace(inf, nuts=replace(inf.nuts, sampler="pyro")), synthetic, seed=0, quiet=True)
    for k in ("T", "v0", "sigma_0"):
        a, b = lean.idata.posterior[k].values.ravel(), pyro_.idata.posterior[k].values.ravel()
        assert abs(a.mean() - b.mean()) < 0.5 * (a.std() + b.std()), k  # the same posterior, up to MC error
    assert set(lean.idata.sample_stats.data_vars) == set(pyro_.idata.sample_stats.data_vars)


def test_bayes_needs_the_idm_and_the_cli_runs(synthetic, tmp_path, capsys):
    with pytest.raises(SpecError, match="IDM mean"):
        fit_bayes(ModelSpec.from_dict(dict(name="x", mean="deepar", residual="se")), _inf("nuts"), synthetic)
    path = tmp_path / "syn.csv"
    synthetic.frame.to_csv(path, index=False)
    spec = tmp_path / "nuts.toml"
    spec.write_text('method = "nuts"\n[nuts]\nchains = 1\nwarmup = 10\ndraws = 10\n[split]\nn_test = 2\nmin_test_duration = 10.0\n'
                    '[bayes]\nn_segments = 4\nsegment_length = 20\nposterior_predictive_draws = 2\n')
    model = tmp_path / "idm-se.toml"
    model.write_text('name = "idm-se"\nmean = "idm"\nresidual = "se"\n')
    out = tmp_path / "run"
    assert main(["fit", str(model), "--inference", str(spec), "--data", str(path), "--out", str(out), "--quiet",
                 "--native"]) == 0
    assert (out / "posterior.nc").exists()
    assert main(["evaluate", str(out), "--data", str(path), "--native", "--out", str(tmp_path / "ev"),
                 "--samples", "4"]) == 0


@pytest.mark.slow
def test_nuts_recovers_the_truth_and_svi_agrees():
    # a short lengthscale: with feedback from the residual into the state, the batch likelihood's
    # estimate of the IDM's a is pulled low when the residual is smooth (see the README's notes)
    data = simulate_truth(n_pairs=40, duration=80, idm=TRUTH, residual=Residual("se", 0.4, 0.1), nugget=0.05, seed=0)
    bayes = {"n_segments": 20, "segment_length": 50, "prior_predictive": False, "posterior_predictive_draws": 10}
    # the spec's own 4 x 500 + 500 (two at a time in worker processes, the same draws): R-hat's own noise with
    # 300 draws a chain is close to the 0.01 it is held to
    inf = InferenceSpec.from_dict({"method": "nuts", "nuts": {"chains": 4, "warmup": 500, "draws": 500, "workers": 2},
                                   "split": {"n_test": 0}, "bayes": bayes})
    r = fit_bayes(_spec(), inf, data, seed=0, quiet=True)
    s = az.summary(r.idata, var_names=NAMES, hdi_prob=0.9, round_to="none")
    truth = {**TRUTH.as_dict(), "lengthscale": 0.4, "sigma": 0.1, "sigma_0": 0.05}
    for k in NAMES:
        assert s.loc[k, "hdi_5%"] <= truth[k] <= s.loc[k, "hdi_95%"], (k, s.loc[k].to_dict())
    assert s["r_hat"].max() < 1.01, s["r_hat"].to_dict()
    assert r.diagnostics["divergences"] == 0
    svi = fit_bayes(_spec(), replace(inf, method="svi", svi=replace(inf.svi, steps=1500, lr=0.02)), data, seed=0,
                    quiet=True)
    m = az.summary(svi.idata, var_names=NAMES, kind="stats")["mean"]
    # stated tolerance: SVI's (AutoMultivariateNormal) means within 5 % of NUTS's for every parameter
    for k in NAMES:
        assert abs(m[k] - s.loc[k, "mean"]) <= 0.05 * abs(s.loc[k, "mean"]), (k, m[k], s.loc[k, "mean"])


@pytest.mark.slow
def test_the_shipped_spec_under_nuts_and_svi_recovers_a_multistate_truth():
    """The shipped ``idm-se`` (multi-state likelihood, its own priors) on a truth with speed and position noise:
    NUTS's posterior mean of every parameter (IDM, kernel, the three noise terms) is within three posterior
    standard deviations of the truth, and SVI's full-rank guide lands within half a NUTS standard deviation of
    NUTS's mean for each."""
    from bayes_cf.specs import load_model_spec

    data = simulate_truth(n_pairs=40, duration=80, idm=TRUTH, residual=Residual("se", 0.6, 0.15), nugget=0.05,
                          seed=1, speed_noise=0.02, position_noise=0.02)
    spec = load_model_spec("idm-se")
    assert spec.likelihood == "multistate"
    bayes = {"n_segments": 20, "segment_length": 50, "prior_predictive": False, "posterior_predictive_draws": 10}
    inf = InferenceSpec.from_dict({"method": "nuts", "nuts": {"chains": 2, "warmup": 300, "draws": 300, "workers": 2},
                                   "split": {"n_test": 0}, "bayes": bayes})
    names = NAMES + ["sigma_v", "sigma_p"]
    r = fit_bayes(spec, inf, data, seed=0, quiet=True)
    s = az.summary(r.idata, var_names=names, kind="stats", round_to="none")
    truth = {**TRUTH.as_dict(), "lengthscale": 0.6, "sigma": 0.15, "sigma_0": 0.05, "sigma_v": 0.02, "sigma_p": 0.02}
    for k in names:
        assert abs(s.loc[k, "mean"] - truth[k]) < 3 * s.loc[k, "sd"], (k, s.loc[k].to_dict(), truth[k])
    assert r.diagnostics["divergences"] == 0
    svi = fit_bayes(spec, replace(inf, method="svi", svi=replace(inf.svi, guide="multivariate_normal", steps=1500,
                                                                 lr=0.02)), data, seed=0, quiet=True)
    m = az.summary(svi.idata, var_names=names, kind="stats")["mean"]
    for k in names:
        assert abs(m[k] - s.loc[k, "mean"]) < 0.5 * s.loc[k, "sd"] + 0.01 * abs(s.loc[k, "mean"]), \
            (k, m[k], s.loc[k].to_dict())


_SBC_NAMES = ["z_v0", "z_T", "z_s0", "z_a", "z_b", "z_sigma"]


def _sbc_replication(rep: int, draws: int, thin: int) -> dict:
    """One replication of the calibration below: parameters from the prior, observations from the model given
    them, NUTS on those, and the rank of the truth among every ``thin``-th draw (seeded by ``rep`` alone, so
    the same in any process)."""
    from bayes_cf.fitting.samplers import bayes_model, run_nuts
    from bayes_cf.model.priors import Priors
    from bayes_cf.specs import NutsSpec

    data = simulate_truth(n_pairs=8, duration=30, idm=TRUTH, residual=Residual("white", 1.0, 0.3), seed=3)
    batch = bayes_mod.select_segments(data, 4, 40, seed=0)
    model = bayes_mod.CarFollowingModel(_spec("white"), data.dt)
    priors = Priors(model.spec)
    bm = bayes_model(model, priors)
    pyro.set_rng_seed(1000 + rep)
    with torch.no_grad():
        tr = pyro.poutine.trace(bm).get_trace(batch, obs=None)
    truth = {k: float(tr.nodes[k]["value"]) for k in _SBC_NAMES}
    fake = replace(batch, a=tr.nodes[model.site]["value"])
    post, _, errors = run_nuts(model, priors, fake, NutsSpec(chains=1, warmup=100, draws=draws, max_tree_depth=6),
                               seed=rep, quiet=True)
    assert not errors
    return {k: int((post[k][0, ::thin] < truth[k]).sum()) for k in _SBC_NAMES}


@pytest.mark.slow
def test_simulation_based_calibration_of_the_pooled_model():
    """Draw parameters from the prior, observations from the model given them, fit by NUTS, and rank the
    truth among the posterior draws: over replications the ranks are uniform (Talts et al. 2018)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from functools import partial

    from scipy import stats

    reps, thin, draws = 30, 10, 150  # thirty replications: the KS test below still sees a rank bias of a few draws
    # two processes, each replication seeded by its number alone: the ranks one process would give
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as ex:
        results = list(ex.map(partial(_sbc_replication, draws=draws, thin=thin), range(reps)))
    n_draws = len(range(0, draws, thin))
    for k in _SBC_NAMES:
        ranks = [r[k] for r in results]
        # the rank of the truth among n_draws thinned draws is uniform on 0..n_draws
        u = (np.array(ranks) + 0.5) / (n_draws + 1)
        p = stats.kstest(u, "uniform").pvalue
        assert p > 0.001, (k, ranks, p)


_SBC_MS_NAMES = ["z_v0", "z_T", "z_s0", "z_a", "z_b", "z_sigma", "z_sigma_0", "z_sigma_v", "z_sigma_p"]


def _sbc_multistate_replication(rep: int, draws: int, thin: int) -> dict:
    """One replication of the multi-state calibration: parameters from the prior, a whole truth simulated with
    them (the follower drives on its noisy recorded state, as the multi-state likelihood has it), the lean NUTS
    on its segments, and the rank of the truth among every ``thin``-th draw (seeded by ``rep`` alone)."""
    from bayes_cf.fitting.samplers import run_nuts
    from bayes_cf.model.priors import Priors
    from bayes_cf.specs import NutsSpec

    # the speed and position noise's priors narrower than the shipped ones, so that no draw gives records whose
    # speeds are mostly noise (the data checks refuse those as accelerations in a wrong unit)
    spec = ModelSpec.from_dict(dict(name="idm-white-ms", mean="idm", residual="white", likelihood="multistate",
                                    priors={"sigma_v": [0.02, 0.5], "sigma_p": [0.02, 0.5]}))
    rng = np.random.default_rng(5000 + rep)
    z = {k: float(rng.standard_normal()) for k in _SBC_MS_NAMES}
    theta = {k[2:]: spec.priors[k[2:]].median * np.exp(spec.priors[k[2:]].log_sd * z[k]) for k in _SBC_MS_NAMES}
    idm = IDMParams(**{k: theta[k] for k in ("v0", "T", "s0", "a", "b")})
    data = simulate_truth(n_pairs=8, duration=40, idm=idm, residual=Residual("white", 1.0, theta["sigma"]),
                          nugget=theta["sigma_0"], speed_noise=theta["sigma_v"], position_noise=theta["sigma_p"],
                          seed=rep)
    batch = bayes_mod.select_segments(data, 6, 40, seed=0)
    model = bayes_mod.CarFollowingModel(spec, data.dt)
    post, _, errors = run_nuts(model, Priors(spec), batch, NutsSpec(chains=1, warmup=150, draws=draws,
                                                                    max_tree_depth=7), seed=rep, quiet=True)
    assert not errors
    return {k: int((post[k][0, ::thin] < z[k]).sum()) for k in _SBC_MS_NAMES}


@pytest.mark.slow
def test_simulation_based_calibration_of_the_multistate_model():
    """The shipped IDM specs' likelihood: the same calibration with the multi-state (a, v, p) likelihood and its
    three noise terms, the data simulated whole from each prior draw (the residual moves the follower, and
    the follower drives on its noisy state). Ranks uniform by the KS test at every parameter."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from functools import partial

    from scipy import stats

    reps, thin, draws = 30, 10, 150
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as ex:
        results = list(ex.map(partial(_sbc_multistate_replication, draws=draws, thin=thin), range(reps)))
    n_draws = len(range(0, draws, thin))
    for k in _SBC_MS_NAMES:
        u = (np.array([r[k] for r in results]) + 0.5) / (n_draws + 1)
        p = stats.kstest(u, "uniform").pvalue
        assert p > 0.001, (k, [r[k] for r in results], p)


@pytest.mark.slow
def test_hierarchical_nuts_recovers_each_drivers_parameters():
    """Observations drawn from the hierarchical model itself at known population and driver parameters
    (behind real synthetic contexts), then fitted by the lean NUTS: the drivers' 90 % intervals cover their
    true parameters about as often as they should, and the population's cover it."""
    from bayes_cf.fitting.samplers import bayes_model, run_nuts
    from bayes_cf.model.priors import Priors
    from bayes_cf.specs import NutsSpec

    data = simulate_truth(n_pairs=4, duration=60, idm=TRUTH, residual=Residual("white", 1.0, 0.2), seed=4)
    batch = bayes_mod.select_segments(data, 12, 30, seed=0)
    assert len(set(batch.driver.tolist())) == 4
    model = bayes_mod.CarFollowingModel(_spec("white"), data.dt)
    priors = Priors(model.spec, hierarchical=True)
    bm = bayes_model(model, priors)
    rng = np.random.default_rng(5)
    truth = {"z_pop": torch.tensor([0.3, 0.2, 0.1, 0.2, 0.1], dtype=torch.float64),
             "tau": torch.full((5,), 0.3, dtype=torch.float64),
             "L_corr": torch.eye(5, dtype=torch.float64),
             "z_driver": torch.as_tensor(rng.standard_normal((4, 5))),
             "z_sigma": torch.tensor(-1.0, dtype=torch.float64)}  # sigma = 0.3 exp(-0.5) = 0.18
    pyro.set_rng_seed(6)
    with torch.no_grad():
        tr = pyro.poutine.trace(pyro.poutine.condition(bm, data=truth)).get_trace(batch, obs=None)
    fake = replace(batch, a=tr.nodes[model.site]["value"])
    ns = NutsSpec(chains=2, warmup=200, draws=150, max_tree_depth=7, workers=2)  # the chains in two processes
    post, sstats, errors = run_nuts(model, priors, fake, ns, seed=0, quiet=True)
    assert not errors
    assert sstats["diverging"].mean() < 0.02
    # each driver's log-parameters z_pop + tau * L e_d, from the draws and the truth
    zd = post["z_pop"][..., None, :] + post["tau"][..., None, :] * np.einsum("cdij,cdkj->cdki", post["L_corr"],
                                                                               post["z_driver"])
    zd_true = (truth["z_pop"] + truth["tau"] * truth["z_driver"]).numpy()
    lo, hi = np.quantile(zd.reshape(-1, 4, 5), [0.05, 0.95], axis=0)
    covered = (lo <= zd_true) & (zd_true <= hi)
    assert covered.sum() >= 15, covered  # of 20; under a right posterior P(fewer) is about 1 %
    lo, hi = np.quantile(post["z_pop"].reshape(-1, 5), [0.005, 0.995], axis=0)
    assert np.all((lo <= truth["z_pop"].numpy()) & (truth["z_pop"].numpy() <= hi))
    assert az.rhat(az.convert_to_dataset({"z_pop": post["z_pop"]}))["z_pop"].values.max() < 1.05


@pytest.fixture(scope="module")
def noisy():
    """The same truth with the multi-state likelihood's observation noise on speed and position."""
    return simulate_truth(n_pairs=12, duration=40, idm=TRUTH, residual=Residual("se", 1.0, 0.2), nugget=0.05, seed=0,
                          speed_noise=0.02, position_noise=0.02)


def test_the_bayesian_methods_refuse_records_that_leave_the_multi_state_noise_unbounded(synthetic, noisy, tmp_path,
                                                                                         capsys):
    """A simulation's positions are the exact integral of its speeds: the multi-state likelihood grows without
    bound as sigma_v, sigma_p go to zero, and NUTS sat on a wrong posterior there (a 4.69 for 1.0, measured). NUTS
    and SVI refuse such records in one line (exit 2 through the CLI) unless a noise term carrying the relation is
    held; noisy records pass; MAP warns and records the finding in fit.json."""
    spec = ModelSpec.from_dict(dict(name="idm-se-ms", mean="idm", residual="se", likelihood="multistate"))
    for method in ("nuts", "svi"):
        with pytest.raises(DataError, match="trapezoid integral of the speeds.*sigma_v and sigma_p have no lower bound"):
            fit_bayes(spec, _inf(method), synthetic, seed=0, quiet=True)
    held = replace(spec, priors={**spec.priors, "sigma_p": Prior(family="fixed", value=0.01)})
    assert require_noisy_records(held, synthetic)["held"] == ["sigma_p"]
    assert require_noisy_records(spec, noisy) is None
    assert require_noisy_records(replace(spec, likelihood="accel"), synthetic) is None
    capsys.readouterr()
    code = main(["fit", "idm-se", "--inference", "nuts", "--data", "synthetic:idm-se?hours=0.05",
                 "--out", str(tmp_path / "run"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and not (tmp_path / "run" / "fit.json").exists()
    assert "trapezoid" in err[0] and "sigma_p = 0.01" in err[0]
    fit = fit_map(spec, InferenceSpec.from_dict({"method": "map", "split": {"n_test": 0}}), synthetic,
                  out_dir=tmp_path / "map", max_epochs=1, quiet=True)
    record = json.loads((tmp_path / "map" / "fit.json").read_text())["data_checks"]["kinematics"]
    assert record["terms"] == ["sigma_v", "sigma_p"] and record["rms"] < 1e-9 and fit.data_checks["kinematics"]
    assert "warning: idm-se-ms" in (tmp_path / "map" / "fit.log").read_text()


def test_a_fixed_parameter_and_the_multi_state_noise_under_nuts(noisy):
    """One model for every method: the multi-state likelihood's noise terms get their priors (they used to be
    held silently), and a parameter fixed by name has no site, its constant in the posterior and no row in
    the diagnostics."""
    spec = ModelSpec.from_dict(dict(name="idm-se-ms", mean="idm", residual="se", likelihood="multistate",
                                    priors={"T": 1.3}))
    r = fit_bayes(spec, _inf("nuts"), noisy, seed=0, quiet=True)
    post = r.idata.posterior
    assert "z_T" not in post and np.all(post["T"].values == 1.3)
    assert {"z_sigma_v", "z_sigma_p"} <= set(post.data_vars) and float(post["sigma_v"].std()) > 0
    assert "T" not in r.diagnostics["parameters"] and r.diagnostics["fixed"] == {"T": 1.3}
    assert r.diagnostics["sampler"] == "lean"             # the multi-state likelihood's closed form
    assert list(r.idata.log_likelihood.data_vars) == ["avp"]
    assert float(r.model.mean.param("T").detach()) == pytest.approx(1.3)
    # (that the closed form is the traced model's density, value and gradient, is tests/test_nuts.py's); the
    # pointwise log-likelihood from the closed form is the traced model's at the same draws
    np.testing.assert_allclose(r.idata.log_likelihood["avp"].values[0, :3],
                               _traced_ll(r.model, spec, noisy, post), rtol=1e-9, atol=1e-8)


def _traced_ll(model, spec, data, post):
    from bayes_cf.fitting.bayes import select_segments
    from bayes_cf.fitting.map import split_for
    from bayes_cf.fitting.samplers import bayes_model
    from bayes_cf.model.priors import Priors

    inf = _inf("nuts")
    batch = select_segments(split_for(inf, data, 0).train, 4, 20, seed=0)
    fn = bayes_model(model, Priors(spec))
    out = []
    for d in range(3):
        cond = {k: torch.as_tensor(post[k].values[0, d]) for k in post.data_vars if k.startswith("z_")}
        with torch.no_grad():
            tr = pyro.poutine.trace(pyro.poutine.condition(fn, data=cond)).get_trace(batch, obs=True)
        out.append(tr.nodes["avp"]["fn"].log_prob(model.observations(batch, "multistate")).numpy())
    return np.stack(out)


def test_svi_draws_say_nothing_of_the_expected_jitter():
    """Drawing the guide runs the model forward, observation site included: on a smooth kernel over 50 steps
    its covariance needs a jitter of 1e-10 at most draws, which is expected and not the user's business (it
    printed one warning per draw)."""
    from bayes_cf.data import load
    from bayes_cf.linalg import JitterWarning
    from bayes_cf.specs import MODELS_DIR, load_model_spec

    inf = InferenceSpec.from_dict({"method": "svi", "svi": {"steps": 30, "draws": 50}, "split": {"n_test": 0},
                                   "bayes": {"n_segments": 8, "segment_length": 50, "prior_predictive": False,
                                             "posterior_predictive_draws": 5}})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", JitterWarning)
        fit_bayes(load_model_spec(MODELS_DIR / "idm-se.toml"), inf, load("fhwa-hv"), seed=0, quiet=True)
    assert not [w for w in caught if issubclass(w.category, JitterWarning)]


def test_a_posterior_with_another_observed_variable_is_refused_in_one_line():
    """The observed variable is the model's site (``accel`` or ``avp``); another name is a posterior of
    another version of the code, refused with what to do."""
    import arviz as az

    from bayes_cf.errors import DataError
    from bayes_cf.fitting.inference_data import observed_name

    assert observed_name(az.from_dict(log_likelihood={"accel": np.zeros((1, 4, 3))})) == "accel"
    assert observed_name(az.from_dict(log_likelihood={"avp": np.zeros((1, 4, 3))})) == "avp"
    with pytest.raises(DataError, match="'obs'.*another version of bayes_cf; refit"):
        observed_name(az.from_dict(log_likelihood={"obs": np.zeros((1, 4, 3))}))
