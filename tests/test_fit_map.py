"""MAP training: every spec trains, resuming is exact, fitted models save and load; recovery (slow)."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from bayes_cf.data import load
from bayes_cf.dynamics import IDMParams, Residual, simulate_truth
from bayes_cf.errors import SpecError
from bayes_cf.fitting import evaluate_nll, fit_map, fitted_parameters, load_fitted, segment_for
from bayes_cf.model import to_batch
from bayes_cf.specs import InferenceSpec, MODELS_DIR, ModelSpec, load_model_spec

ROOT = Path(__file__).resolve().parents[1]
# 16 spans per optimiser step here: the per-epoch loss of single-span steps is too noisy to fall in 3 epochs
QUICK = InferenceSpec.from_dict({"method": "map", "map": {"lr": 3e-3, "max_epochs": 3, "patience": 10, "batch_size": 16},
                                 "split": {"n_test": 10}})


@pytest.fixture(scope="module")
def fhwa():
    return load("fhwa-hv")


@pytest.mark.parametrize("spec_file", sorted(p.name for p in (MODELS_DIR).glob("*.toml")))
def test_every_spec_trains_with_a_finite_falling_loss(spec_file, fhwa):
    spec = load_model_spec(MODELS_DIR / spec_file)
    r = fit_map(spec, QUICK, fhwa, seed=0, quiet=True)
    nll = [h["train_nll"] for h in r.history]
    assert len(nll) == 3 and np.isfinite(nll).all()
    assert nll[-1] < nll[0], nll


def test_multistate_likelihood_trains(fhwa):
    spec = replace(load_model_spec(MODELS_DIR / "deepar-gibbs.toml"), likelihood="multistate")
    r = fit_map(spec, QUICK, fhwa, seed=0, quiet=True)
    assert r.history[-1]["train_nll"] < r.history[0]["train_nll"]
    assert set(fitted_parameters(r.model)) == {"sigma_0", "sigma_v", "sigma_p"}


def _states_equal(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.mark.parametrize("lr_decay", [1.0, 0.5])
def test_resume_ends_with_the_same_parameters(fhwa, tmp_path, lr_decay):
    spec = load_model_spec(MODELS_DIR / "deepar-gibbs.toml")
    inf = replace(QUICK, map=replace(QUICK.map, max_epochs=4, lr_decay=lr_decay, lr_patience=1))
    straight = fit_map(spec, inf, fhwa, out_dir=tmp_path / "a", seed=3, quiet=True)

    class Stop(Exception):
        pass

    def interrupt(epoch, record):
        if epoch == 2:
            raise Stop

    with pytest.raises(Stop):
        fit_map(spec, inf, fhwa, out_dir=tmp_path / "b", seed=3, quiet=True, callback=interrupt)
    assert not (tmp_path / "b" / "model.pt").exists()
    resumed = fit_map(spec, inf, fhwa, out_dir=tmp_path / "b", seed=3, quiet=True)
    assert [h["train_nll"] for h in resumed.history] == [h["train_nll"] for h in straight.history]
    assert [h["lr"] for h in resumed.history] == [h["lr"] for h in straight.history]
    _states_equal(straight.model.state_dict(), resumed.model.state_dict())
    # a different seed in the same folder is refused, not silently mixed
    from bayes_cf.runfolder import OverwriteError

    with pytest.raises(OverwriteError, match="different seed"):
        fit_map(spec, inf, fhwa, out_dir=tmp_path / "b", seed=4, quiet=True)


def test_fitted_model_saves_and_loads(fhwa, tmp_path):
    spec = load_model_spec(MODELS_DIR / "mlp-se.toml")
    r = fit_map(spec, QUICK, fhwa, out_dir=tmp_path, seed=0, quiet=True)
    blob = torch.load(tmp_path / "model.pt", weights_only=True)
    assert blob["model_spec"]["name"] == "mlp-se"
    m = load_fitted(tmp_path, spec)
    groups = [to_batch(b, fhwa.dt) for b in segment_for(spec, fhwa).batches]
    assert evaluate_nll(m, groups) == evaluate_nll(r.model, groups)
    with pytest.raises(SpecError, match="different spec"):
        load_fitted(tmp_path, load_model_spec(MODELS_DIR / "mlp-gibbs.toml"))
    fit = (tmp_path / "fit.json").read_text()
    assert '"git_commit"' in fit and '"data"' in fit


TRUE_IDM = IDMParams(v0=25.0, T=1.3, s0=2.5, a=1.2, b=1.8)


@pytest.mark.slow
def test_map_recovers_idm_and_se_parameters():
    data = simulate_truth(n_pairs=40, duration=200, idm=TRUE_IDM, residual=Residual("se", 1.2, 0.3), nugget=0.05,
                          seed=0)
    spec = ModelSpec.from_dict(dict(name="idm-se", mean="idm", residual="se",
                                    mean_options=dict(v0=30.0, T=1.0, s0=2.0, a=1.0, b=1.5),
                                    segments=dict(length=128, warmup=0, min_span=10)))
    inf = InferenceSpec.from_dict({"method": "map", "map": {"physical_lr": 0.05, "max_epochs": 70, "patience": 70,
                                                            "batch_size": 32}, "split": {"n_test": 0}})
    r = fit_map(spec, inf, data, seed=0, quiet=True)
    p = fitted_parameters(r.model)
    # stated tolerances (relative): the well-identified parameters tightly; a and b trade off against a
    # smooth residual, and the MLE itself sits below the true a on this data (checked below)
    tol = {"v0": 0.05, "T": 0.05, "s0": 0.08, "lengthscale": 0.08, "sigma": 0.12, "sigma_0": 0.05,
           "b": 0.15, "a": 0.45}
    truth = {**TRUE_IDM.as_dict(), "lengthscale": 1.2, "sigma": 0.3, "sigma_0": 0.05}
    for k, rel in tol.items():
        assert abs(p[k] - truth[k]) <= rel * truth[k], (k, p[k], truth[k])
    # the optimiser reached the likelihood's optimum: no worse than the truth itself
    groups = [to_batch(b, data.dt) for b in segment_for(spec, data).batches]
    fitted_nll = evaluate_nll(r.model, groups)
    m = r.model
    for k, v in TRUE_IDM.as_dict().items():
        m.mean.set_param(k, v)
    m.residual.lengthscale, m.residual.sigma = 1.2, 0.3
    with torch.no_grad():
        m.raw_sigma_0.copy_(m.positive.inverse_transform(torch.tensor(0.05, dtype=torch.float64)))
    assert fitted_nll <= evaluate_nll(m, groups) + 1e-3



def test_the_shipped_idm_spec_recovers_the_idm_that_the_paper_likelihood_biases(tmp_path):
    """The shipped IDM specs fit the multi-state likelihood: on half an hour of a named synthetic truth (the
    residual moves the follower; stop-and-go leaders) it recovers every IDM parameter within 5 %, where the
    paper's acceleration-only likelihood leaves ``a`` more than 20 % low (measured 0.99 against 0.64). In the
    quick loop (about 15 s): a biased estimator of the shipped specs fails it."""
    data = load("synthetic:idm-se?hours=0.5&seed=1", cache_dir=tmp_path)
    base = load_model_spec("idm-se")
    assert base.likelihood == "multistate"
    spec = replace(base, segments=replace(base.segments, length=128, warmup=0, min_span=10))
    inf = InferenceSpec.from_dict({"method": "map", "map": {"physical_lr": 0.05, "max_epochs": 70, "patience": 70,
                                                            "batch_size": 32}, "split": {"n_test": 0}})
    truth = data.info["truth"]["idm"]
    fits = {lik: fitted_parameters(fit_map(replace(spec, likelihood=lik), inf, data, seed=0, quiet=True).model)
            for lik in ("multistate", "accel")}
    for k in ("v0", "T", "s0", "a", "b"):
        assert abs(fits["multistate"][k] - truth[k]) <= 0.05 * truth[k], (k, fits["multistate"][k], truth[k])
    assert fits["accel"]["a"] < 0.8 * truth["a"], fits["accel"]["a"]
    assert abs(fits["multistate"]["sigma"] - 0.3) <= 0.12 * 0.3 and abs(fits["multistate"]["sigma_0"] - 0.1) <= 0.005

def true_lengthscale(s, dv, v):
    return 0.4 + 1.6 / (1.0 + np.exp(-(s - 30.0) / 6.0))


def true_sigma(s, dv, v):
    return 0.2 + 0.0 * s


@pytest.mark.slow
def test_gibbs_model_recovers_a_context_dependent_lengthscale():
    data = simulate_truth(n_pairs=40, duration=150, idm=TRUE_IDM,
                          residual=Residual("gibbs", lengthscale_fn=true_lengthscale, sigma_fn=true_sigma),
                          nugget=0.05, seed=1)
    spec = ModelSpec.from_dict(dict(name="idm-gibbs", mean="idm", residual="gibbs",
                                    mean_options=dict(v0=25.0, T=1.3, s0=2.5, a=1.2, b=1.8),
                                    segments=dict(length=128, warmup=0, min_span=10)))
    inf = InferenceSpec.from_dict({"method": "map", "map": {"lr": 1e-2, "physical_lr": 0.02, "max_epochs": 60,
                                                            "patience": 60, "batch_size": 32},
                                   "split": {"n_test": 0}})
    r = fit_map(spec, inf, data, seed=0, quiet=True)
    segs = segment_for(spec, data)
    with torch.no_grad():
        ls, truth = [], []
        for b in segs.batches:
            out = r.model.mean_outputs(to_batch(b, data.dt))
            ls.append(out.l.numpy().ravel())
            truth.append(true_lengthscale(b.span("s"), None, None).ravel())
    ls, truth = np.concatenate(ls), np.concatenate(truth)
    corr = np.corrcoef(ls, truth)[0, 1]
    assert corr > 0.6, corr


def test_training_unit_min_steps_and_step_counts(fhwa, tmp_path):
    """One span per optimiser step by default; early stopping waits for min_steps; the log counts steps."""
    spec = load_model_spec(MODELS_DIR / "idm-white.toml")
    inf = InferenceSpec.from_dict({"method": "map", "map": {"max_epochs": 6, "patience": 1, "min_steps": 10 ** 6},
                                   "split": {"n_test": 10}})
    r = fit_map(spec, inf, fhwa, out_dir=tmp_path / "run", seed=0, quiet=True)
    n_segments = r.segments["train_segments"]
    assert (r.segments["batch_size"], r.segments["batch_size_from"]) == (1, "model spec")
    assert all(h["optimizer_steps"] == n_segments for h in r.history)        # one step per span
    assert r.history[-1]["optimizer_steps_total"] == 6 * n_segments == r.segments["optimizer_steps"]
    assert len(r.history) == 6 and r.stopped == "max epochs"                  # patience 1, but min_steps not met
    logged = [json.loads(x) for x in (tmp_path / "run" / "fit.log").read_text().splitlines() if x.startswith("{")]
    assert logged[-1]["optimizer_steps_total"] == 6 * n_segments
    early = replace(inf, map=replace(inf.map, min_steps=1))
    r2 = fit_map(spec, early, fhwa, seed=0, quiet=True)
    assert r2.stopped == "early stopping" or len(r2.history) == 6


def test_spans_per_step_are_the_model_specs_unless_the_inference_spec_sets_them(fhwa):
    """``[segments] per_step`` where the inference spec's batch_size is 0; a batch_size of its own wins; the
    same spans per step from either spec give the same fit to the bit; fit.json-bound records say which."""
    spec = load_model_spec(MODELS_DIR / "idm-white.toml")
    spec = replace(spec, segments=replace(spec.segments, per_step=4))
    inf = InferenceSpec.from_dict({"method": "map", "map": {"max_epochs": 1, "min_steps": 0}, "split": {"n_test": 10}})
    assert inf.map.batch_size == 0
    by_model = fit_map(spec, inf, fhwa, seed=0, quiet=True)
    assert (by_model.segments["batch_size"], by_model.segments["batch_size_from"]) == (4, "model spec")
    n = by_model.segments["train_segments"]
    assert n / 4 <= by_model.history[0]["optimizer_steps"] < n / 2
    same = fit_map(replace(spec, segments=replace(spec.segments, per_step=1)),
                   replace(inf, map=replace(inf.map, batch_size=4)), fhwa, seed=0, quiet=True)
    assert same.segments["batch_size_from"] == "inference spec"
    assert same.history[0]["optimizer_steps"] == by_model.history[0]["optimizer_steps"]
    assert same.history[0]["val_nll"] == by_model.history[0]["val_nll"]
    two = fit_map(spec, replace(inf, map=replace(inf.map, batch_size=2)), fhwa, seed=0, quiet=True)
    assert (two.segments["batch_size"], two.segments["batch_size_from"]) == (2, "inference spec")
    with pytest.raises(SpecError, match="per_step"):
        ModelSpec.from_dict({**spec.to_dict(), "segments": {"per_step": 0}})


def test_learning_rates_fall_on_plateaus(fhwa):
    """lr_decay lowers the learning rates after every lr_patience epochs without a better validation NLL,
    down to min_lr_factor of the start; the default (the paper) keeps them constant."""
    spec = load_model_spec(MODELS_DIR / "idm-white.toml")
    inf = InferenceSpec.from_dict({"method": "map", "map": {"lr": 1e-3, "physical_lr": 0.3, "max_epochs": 8,
                                                            "patience": 50, "batch_size": 4, "lr_decay": 0.5,
                                                            "lr_patience": 1, "min_lr_factor": 0.2},
                                   "split": {"n_test": 10}})
    r = fit_map(spec, inf, fhwa, seed=0, quiet=True)
    lrs = [h["lr"] for h in r.history]
    best, scale, expected = float("inf"), 1.0, []
    for h in r.history:     # the schedule, replayed from the recorded criterion
        expected.append(1e-3 * scale)
        if h["val_nll"] < best:
            best = h["val_nll"]
        else:
            scale = max(scale * 0.5, 0.2)
    assert lrs == pytest.approx(expected, rel=1e-12)
    assert min(lrs) < 1e-3, "no plateau in 8 epochs at physical_lr 0.3: the test does not exercise the decay"
    constant = fit_map(spec, replace(inf, map=replace(inf.map, lr_decay=1.0)), fhwa, seed=0, quiet=True)
    assert {h["lr"] for h in constant.history} == {1e-3}
    with pytest.raises(SpecError, match="lr_decay"):
        InferenceSpec.from_dict({"method": "map", "map": {"lr_decay": 1.5}})


@pytest.mark.parametrize("base", ["deepar-gibbs", "mlp-gibbs"])
def test_a_log_gap_input_trains_and_saves(base, fhwa, tmp_path):
    """gap_input = "log": the networks read the standardised log of the gap (floored at 0.1 m), the training
    range keeps the raw gap's quantiles, the fit trains and the saved model reads its gap the same way."""
    d = load_model_spec(base).to_dict()
    d["name"], d["mean_options"]["gap_input"] = f"{base}-log", "log"
    spec = ModelSpec.from_dict(d)
    inf = replace(QUICK, map=replace(QUICK.map, max_epochs=2))
    r = fit_map(spec, inf, fhwa, out_dir=tmp_path, seed=0, quiet=True)
    assert all(np.isfinite(h["train_nll"]) for h in r.history)
    scaler = r.model.mean.scaler
    ctx = torch.tensor([[0.0, 1.0, 10.0], [0.05, 1.0, 10.0], [20.0, -2.0, 25.0]])
    x = scaler(ctx)
    expected = (torch.log(torch.tensor([0.1, 0.1, 20.0])) - scaler.loc[0]) / scaler.scale[0]
    assert torch.allclose(x[:, 0], expected.to(x))
    assert torch.allclose(x[:, 1:], ((ctx - scaler.loc) / scaler.scale)[:, 1:])
    rows = torch.tensor(fhwa.frame[["s", "dv", "v"]].to_numpy(), dtype=torch.float64)
    assert float(scaler.quantiles[2, 0]) == pytest.approx(float(rows[:, 0].median()), rel=0.3)  # raw gap, metres
    loaded = load_fitted(tmp_path)
    assert loaded.mean.scaler.log_gap and torch.equal(loaded.mean.scaler(ctx), x)
    linear = load_model_spec(base)
    assert linear.mean_options["gap_input"] == "linear"  # the paper's input by default
    with pytest.raises(SpecError, match="gap_input"):
        ModelSpec.from_dict({**d, "mean_options": {**d["mean_options"], "gap_input": "inverse"}})


def test_a_degenerate_mean_is_flagged(fhwa, tmp_path, capsys):
    """An untrained DeepAR (one tiny epoch) outputs nearly a constant: fit.json, fit.log and the console say so;
    the IDM's mean responds to the gap and the closing speed with the IDM's signs."""
    spec = load_model_spec(MODELS_DIR / "deepar-gibbs.toml")
    inf = InferenceSpec.from_dict({"method": "map", "map": {"max_epochs": 1, "batch_size": 64},
                                   "split": {"n_test": 10}})
    r = fit_map(spec, inf, fhwa, out_dir=tmp_path / "run", seed=0, quiet=False)
    d = json.loads((tmp_path / "run" / "fit.json").read_text())["mean_diagnostics"]
    assert d["validation"]["degenerate"] is True and "nearly constant" in d["validation"]["reason"]
    assert d["validation"]["degenerate_kind"] == "constant"
    assert d["validation"]["spread_ratio"] < 0.1 and abs(d["validation"]["explained_variance"]) < 0.05
    assert "the fitted mean is degenerate" in (tmp_path / "run" / "fit.log").read_text()
    assert "the fitted mean is degenerate" in capsys.readouterr().err
    # the IDM at its textbook values: brakes harder when closer and when closing faster
    from bayes_cf.model import CarFollowingModel
    from bayes_cf.model.diagnostics import mean_diagnostics

    idm = CarFollowingModel(load_model_spec(MODELS_DIR / "idm-se.toml"), fhwa.dt)
    md = mean_diagnostics(idm, fhwa.subset(r.split["val"]))
    assert md["slope_gap"] > 0 and md["slope_closing_speed"] < 0 and md["spread_ratio"] > 0.1
    # ... and on these records it predicts the next acceleration worse than a constant: flagged, as varying
    assert md["explained_variance"] < 0.05 and md["degenerate"] is True
    assert "nearly constant" not in md["reason"] and "it is not constant" in md["reason"]
    assert md["degenerate_kind"] == "uninformative"
    assert len(md["response"]["gap"]["x"]) == len(md["response"]["gap"]["a"]) == 25
    assert md["partial_gap"] > 0 > md["partial_closing_speed"]  # at the recorded contexts too


def test_the_partial_derivatives_are_the_idms_own():
    """The central differences of the mean diagnostics give the IDM's analytic derivatives:
    ``da/ds = 2 a s*^2 / s^3`` and ``da/d(dv) = -a s* v / (s^2 sqrt(a b))`` where ``s* > s0``."""
    from bayes_cf.dynamics.idm import idm_acceleration
    from bayes_cf.model.diagnostics import _central_difference

    rng = np.random.default_rng(0)
    ctx = np.stack([rng.uniform(5, 60, 200), rng.uniform(-3, 3, 200), rng.uniform(2, 25, 200)], -1)
    prm = dict(v0=30.0, T=1.2, s0=2.0, a=1.0, b=1.5)
    s, dv, v = ctx.T
    s_star = prm["s0"] + np.maximum(v * prm["T"] + v * dv / (2 * np.sqrt(prm["a"] * prm["b"])), 0)
    dads = 2 * prm["a"] * s_star ** 2 / s ** 3
    dadv = -prm["a"] * s_star * v / (s ** 2 * np.sqrt(prm["a"] * prm["b"]))
    f = lambda c: idm_acceleration(c[:, 0], c[:, 1], c[:, 2], **prm)  # noqa: E731
    # the differences' truncation error: 2 (h / s)^2 of the gap's derivative, at most 0.5 % for h = 0.25, s >= 5
    np.testing.assert_allclose(_central_difference(f, ctx, 0), dads, rtol=6e-3)
    away = np.abs(v * prm["T"] + v * dv / (2 * np.sqrt(prm["a"] * prm["b"]))) > 0.2 * v  # off the kink at s* = s0
    np.testing.assert_allclose(_central_difference(f, ctx, 1)[away], dadv[away], rtol=2e-3)
