"""Student-t observation noise in the model, the fits and the simulations; planted glitches in the synthetic
truths; recovery under glitches (slow)."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from bayes_cf.data import load
from bayes_cf.dynamics import IDMParams, Residual, simulate_truth
from bayes_cf.errors import SpecError
from bayes_cf.experiment.grid import grid_cells
from bayes_cf.fitting import fit_bayes, fit_map
from bayes_cf.fitting.map import fitted_parameters
from bayes_cf.likelihoods import MultiStateStudentT
from bayes_cf.model import CarFollowingModel
from bayes_cf.simulate.rollout import observe
from bayes_cf.specs import InferenceSpec, ModelSpec, load_inference_spec, load_model_spec

TRUTH = IDMParams(v0=25.0, T=1.3, s0=2.5, a=1.2, b=1.8)


def _spec(family="student_t", likelihood="multistate", residual="se"):
    return ModelSpec.from_dict(dict(name=f"idm-{residual}-t", mean="idm", residual=residual, likelihood=likelihood,
                                    noise_family=family, noise={"nu": 4.0}))


def test_the_spec_key_round_trips_and_defaults_to_gaussian():
    assert load_model_spec("idm-se").noise_family == "gaussian"
    s = _spec()
    assert ModelSpec.from_dict(s.to_dict()) == s and s.to_dict()["noise"]["nu"] == 4.0


def test_the_model_scores_its_spans_by_the_student_t_bound():
    data = simulate_truth(n_pairs=3, duration=30, idm=TRUTH, residual=Residual("se", 1.0, 0.2), seed=0,
                          speed_noise=0.02, position_noise=0.02)
    from bayes_cf.fitting.map import _batches_of, segment_for

    spec = _spec()
    model = CarFollowingModel(spec, data.dt)
    batch = _batches_of(segment_for(spec, data), data.dt)[0]
    d = model.distribution(batch)
    assert isinstance(d, MultiStateStudentT) and float(d.nu) == 4.0
    obs = model.observations(batch, "multistate")
    gauss = CarFollowingModel(replace(spec, noise_family="gaussian"), data.dt).distribution(batch)
    assert torch.isfinite(d.log_prob(obs)).all()
    assert not torch.allclose(d.log_prob(obs), gauss.log_prob(obs))


def test_nuts_under_student_t_noise_needs_the_lean_sampler_and_the_grid_skips_the_pyro_one():
    data = simulate_truth(n_pairs=4, duration=30, idm=TRUTH, seed=0, speed_noise=0.02, position_noise=0.02)
    inf = InferenceSpec.from_dict({"method": "nuts", "nuts": {"sampler": "pyro"}, "split": {"n_test": 0}})
    with pytest.raises(SpecError, match="sampler"):
        fit_bayes(_spec(), inf, data, seed=0, quiet=True)
    pyro_nuts = replace(load_inference_spec("nuts"), nuts=replace(load_inference_spec("nuts").nuts, sampler="pyro"))
    cells, skipped = grid_cells([_spec(), load_model_spec("idm-se")], [pyro_nuts])
    assert [c.model.name for c in cells] == ["idm-se"]
    assert skipped and "Student-t" in skipped[0]["reason"]
    cells, skipped = grid_cells([_spec(), load_model_spec("idm-se")], [load_inference_spec("nuts")])
    assert len(cells) == 2 and not skipped                       # the shipped (lean) sampler takes it


def test_svi_fits_the_student_t_bound():
    data = simulate_truth(n_pairs=8, duration=40, idm=TRUTH, residual=Residual("se", 1.0, 0.2), seed=0,
                          speed_noise=0.02, position_noise=0.02, glitch_rate=0.02)
    inf = InferenceSpec.from_dict({"method": "svi", "svi": {"steps": 40, "draws": 10}, "split": {"n_test": 0},
                                   "bayes": {"n_segments": 4, "segment_length": 20, "posterior_predictive_draws": 3,
                                             "prior_predictive": False}})
    r = fit_bayes(_spec(), inf, data, seed=0, quiet=True)
    elbo = r.idata.sample_stats["elbo"].values.ravel()
    assert np.isfinite(elbo).all() and elbo[-10:].mean() > elbo[:10].mean()   # the ELBO rose
    assert np.isfinite(r.idata.log_likelihood["avp"].values).all()


def test_planted_glitches_are_jumps_of_the_stated_size_and_rate(tmp_path):
    clean = load("synthetic:idm-se?hours=0.3&sigma_v=0.01&sigma_p=0.01", cache_dir=tmp_path)
    glitchy = load("synthetic:idm-se?hours=0.3&sigma_v=0.01&sigma_p=0.01&glitch_rate=0.02&glitch_size=0.3",
                   cache_dir=tmp_path)
    assert glitchy.name.endswith("glitch_rate=0.02&glitch_size=0.3") and "glitches" not in clean.info["truth"]
    g = glitchy.info["truth"]["glitches"]
    steps = len(glitchy.frame) - glitchy.meta.shape[0]
    assert abs(g["speed"] / steps - 0.02) < 0.004 and abs(g["position"] / steps - 0.02) < 0.004
    ev = []
    for _, p in glitchy.groups():
        a = (p["a_mean"] + p["residual"]).to_numpy()
        v = p["v"].to_numpy()
        ev.append((v[1:] - v[:-1] - a[:-1] * glitchy.dt)[v[1:] > 0])
    ev = np.abs(np.concatenate(ev))
    big = ev > 0.15                                   # 15 noise scales: only a glitch makes one
    assert abs(big.mean() - 0.02) < 0.005 and np.median(ev[big]) == pytest.approx(0.3, abs=0.02)


def test_record_draws_have_student_t_tails_with_the_same_gaussian_stream():
    shape = (1, 4000, 50)
    zeros = {k: np.zeros(shape) for k in ("a", "v", "s")}
    noise = {k: np.full(4000, 0.1) for k in ("a", "v", "p")}
    g1, g2, t = ({k: x.copy() for k, x in zeros.items()} for _ in range(3))
    observe(g1, noise, 3, 0.2)
    observe(g2, noise, 3, 0.2, nu=None)
    observe(t, noise, 3, 0.2, nu=3.0)
    assert np.array_equal(g1["a"], g2["a"])
    from scipy.stats import norm, t as student

    probs = [0.75, 0.9, 0.99]
    assert np.quantile(g1["a"] / 0.1, probs) == pytest.approx(norm.ppf(probs), rel=0.05)
    assert np.quantile(t["a"] / 0.1, probs) == pytest.approx(student.ppf(probs, 3.0), rel=0.05)


@pytest.mark.slow
def test_student_t_map_recovers_the_idm_and_kernel_under_planted_glitches(tmp_path):
    """2 h of ``idm-se`` with 0.02 m/s and 0.02 m noise and 1 % of speed and position updates jumping by
    0.2: the Student-t MAP (nu = 4) recovers every IDM parameter and the kernel within 10 %, and the Gaussian's
    speed noise absorbs the glitches (more than 25 % above the truth's 0.02) where the Student-t's scale
    stays below it (measured: 0.027 and 0.017; benchmarks/robust_noise.py)."""
    data = load("synthetic:idm-se?hours=2&seed=1&sigma_v=0.02&sigma_p=0.02&glitch_rate=0.01&glitch_size=0.2",
                cache_dir=tmp_path)
    truth = {**data.info["truth"]["idm"], "lengthscale": 1.0, "sigma": 0.3}
    base = load_model_spec("idm-se")
    spec = replace(base, segments=replace(base.segments, length=128, warmup=0, min_span=10))
    inf = InferenceSpec.from_dict({"method": "map", "map": {"physical_lr": 0.05, "max_epochs": 40, "patience": 40,
                                                            "batch_size": 32}, "split": {"n_test": 0}})
    fits = {fam: fitted_parameters(fit_map(replace(spec, noise_family=fam), inf, data, seed=0, quiet=True).model)
            for fam in ("gaussian", "student_t")}
    for k, v in truth.items():
        assert abs(fits["student_t"][k] - v) <= 0.10 * v, (k, fits["student_t"][k], v)
    assert fits["gaussian"]["sigma_v"] > 1.25 * 0.02 and fits["student_t"]["sigma_v"] < 0.02


def test_a_student_t_fit_says_which_steps_it_treated_as_glitches(tmp_path):
    data = simulate_truth(n_pairs=6, duration=60, idm=TRUTH, residual=Residual("se", 1.0, 0.2), seed=0,
                          speed_noise=0.02, position_noise=0.02, glitch_rate=0.02, glitch_size=0.6)
    inf = InferenceSpec.from_dict({"method": "map", "map": {"max_epochs": 2, "batch_size": 8, "min_steps": 0},
                                   "split": {"n_test": 0}})
    r = fit_map(_spec(), inf, data, seed=0, quiet=True, out_dir=tmp_path / "run")
    n = r.noise
    assert n["family"] == "student_t" and n["nu"] == 4.0 and set(n) >= {"a", "v", "p"}
    assert 0.005 < n["v"]["downweighted"] < 0.2 and n["v"]["median"] > 0.5
    import json

    assert json.loads((tmp_path / "run" / "fit.json").read_text())["noise"]["v"] == n["v"]
    assert fit_map(load_model_spec("idm-se"), inf, data, seed=0, quiet=True).noise == {"family": "gaussian"}


def test_a_gaussian_fit_warns_of_glitches_in_its_training_records(tmp_path, capsys):
    data = simulate_truth(n_pairs=4, duration=40, idm=TRUTH, seed=0, speed_noise=0.01, position_noise=0.01,
                          glitch_rate=0.01, glitch_size=0.3)
    inf = InferenceSpec.from_dict({"method": "map", "map": {"max_epochs": 1, "min_steps": 0}, "split": {"n_test": 0}})
    gauss = fit_map(load_model_spec("idm-se"), inf, data, seed=0, out_dir=tmp_path / "g")
    err = capsys.readouterr().err
    assert gauss.data_checks["glitches"]["speed_step"] > 0 and 'noise_family = "student_t"' in err
    assert "speed and" in (tmp_path / "g" / "fit.log").read_text()
    robust = fit_map(_spec(), inf, data, seed=0, quiet=False)
    assert robust.data_checks["glitches"] == gauss.data_checks["glitches"]
    assert 'noise_family = "student_t"' not in capsys.readouterr().err
