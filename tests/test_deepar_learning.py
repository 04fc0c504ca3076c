"""DeepAR learns the mean the MLP learns: the shipped specs on a smooth synthetic truth; and the shortcut the
acceleration-only likelihood offers a network.

The truth's mean is the IDM and its residual a smooth SE process (l = 1.5 s, sigma 0.3 m/s^2) with a nugget
of 0.02 m/s^2, speed and position noise of 0.01 and stop-and-go leaders. Fitted as shipped (the multi-state
likelihood, 16 spans per optimiser step, the MAP spec's settings), DeepAR + Gibbs and MLP + Gibbs must reach
validation NLLs within ``NLL_TOLERANCE`` nats per step of each other and both explain most of the true mean's
variance teacher-forced. With dropout on the LSTM's output (``dropout_at = "output"``) DeepAR's mean learns
far less on this truth (and stays constant on the bundled records): the same test on that variant shows the
criterion tells the two apart.

The likelihood test needs no fit: the speeds in a mean's context are the integral of the follower's latent
acceleration, so their last increment shows the residual of the step before. Under the acceleration-only
likelihood a mean that adds part of that residual to the true mean scores better than the truth itself (a
fitted network finds that shortcut with enough data, and rolls out worse for it); under the multi-state
likelihood, which sees the residual in the speed increments already, the truth scores best.
"""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from bayes_cf.dynamics.synthetic import Residual, simulate_truth
from bayes_cf.fitting.map import fit_map
from bayes_cf.means import MeanOutput
from bayes_cf.specs import load_inference_spec, load_model_spec

#: Nats per step between the two means' best validation NLLs (measured: 0.001-0.007 over three seeds of the
#: fit; the output-dropout variant is 0.15-0.24 behind the MLP)
NLL_TOLERANCE = 0.05
#: Share of the true mean's variance each mean explains on the validation pairs (measured: DeepAR
#: 0.81-0.91, MLP 0.84-0.95; the output-dropout variant 0.47-0.53)
MOST = 0.75
#: Epochs of each fit, each about 7 optimiser steps of 16 spans
EPOCHS = 30
#: Speed (m/s) and position (m) noise of the truths, which the multi-state likelihood needs
OBSERVATION_NOISE = 0.01


@pytest.fixture(scope="module")
def smooth_truth():
    return simulate_truth(n_pairs=16, duration=300.0, residual=Residual("se", lengthscale=1.5, sigma=0.3),
                          nugget=0.02, stop_and_go=0.5, seed=11, speed_noise=OBSERVATION_NOISE,
                          position_noise=OBSERVATION_NOISE)


@pytest.fixture(scope="module")
def map_spec():
    spec = load_inference_spec("map")
    return replace(spec, split=replace(spec.split, n_test=2, min_test_duration=50.0, val_fraction=0.3))


def _fit(spec, map_spec, table):
    result = fit_map(spec, map_spec, table, seed=0, max_epochs=EPOCHS, quiet=True)
    assert (result.segments["batch_size"], result.segments["batch_size_from"]) == (spec.segments.per_step,
                                                                                 "model spec")
    diag = result.mean_diagnostics["validation"]
    return min(h["val_nll"] for h in result.history), diag["truth"]["explained_true_mean"], diag


@pytest.fixture(scope="module")
def mlp(smooth_truth, map_spec):
    return _fit(load_model_spec("mlp-gibbs"), map_spec, smooth_truth)


def test_the_shipped_deepar_learns_the_mean_the_mlp_learns(smooth_truth, map_spec, mlp):
    spec = load_model_spec("deepar-gibbs")
    assert spec.mean_options["dropout_at"] == "layers" and spec.mean_options["dropout"] == 0.1
    assert spec.likelihood == "multistate" and spec.segments.per_step == 16
    nll, explained, diag = _fit(spec, map_spec, smooth_truth)
    mlp_nll, mlp_explained, _ = mlp
    assert abs(nll - mlp_nll) <= NLL_TOLERANCE, (nll, mlp_nll)
    assert explained >= MOST and mlp_explained >= MOST, (explained, mlp_explained)
    assert not diag["degenerate"], diag["reason"]


def test_dropout_on_the_lstm_output_keeps_deepar_from_learning(smooth_truth, map_spec, mlp):
    spec = load_model_spec("deepar-gibbs")
    spec = replace(spec, mean_options={**spec.mean_options, "dropout_at": "output"})
    nll, explained, _ = _fit(spec, map_spec, smooth_truth)
    assert nll > mlp[0] + NLL_TOLERANCE and explained < MOST, (nll, mlp[0], explained)


def test_the_shipped_one_layer_lstm_trains_without_dropout_and_output_dropout_is_an_option():
    from bayes_cf.means import make_mean

    spec = load_model_spec("deepar-gibbs")
    context = torch.rand(4, 30, 3) * torch.tensor([30.0, 2.0, 20.0])
    mean = make_mean(spec).train()
    torch.testing.assert_close(mean(context, 10).a, mean.eval()(context, 10).a, rtol=0, atol=0)
    output = make_mean(replace(spec, mean_options={**spec.mean_options, "dropout_at": "output"})).train()
    torch.manual_seed(0)
    assert not torch.equal(output(context, 10).a, output(context, 10).a)   # fresh units dropped each call


class _SpeedShortcut(torch.nn.Module):
    """A mean that adds ``rho`` times the residual the context's last speed increment shows to ``base``'s:
    ``a_t = m(x_t) + rho ((v_t - v_{t-1}) / dt - m(x_{t-1}))``."""

    def __init__(self, base, rho: float, dt: float):
        super().__init__()
        self.base, self.rho, self.dt = base, rho, dt

    def forward(self, context, warmup=0):
        out = self.base(context, warmup)
        before = self.base(context, warmup - 1).a[:, :-1]
        v = context[..., 2]
        shown = (v[:, warmup:] - v[:, warmup - 1:-1]) / self.dt - before
        return MeanOutput(out.a + self.rho * shown, out.l, out.sigma)

    def __getattr__(self, name):   # everything else (its scaler, its flags) is the base mean's
        try:
            return super().__getattr__(name)
        except AttributeError:
            return getattr(self.base, name)


def test_only_the_acceleration_only_likelihood_prefers_a_mean_that_copies_the_residual_from_the_speeds():
    """The truth's own model, with and without the speed shortcut, scored on every segment of a noisy truth
    (nugget 0.1 m/s^2, as the named synthetic truths; measured: acceleration-only -0.635 for the truth,
    -0.659 with rho 0.3, -0.650 with 0.6; multi-state -6.883, -6.830, -6.667)."""
    from bayes_cf.fitting.map import _batches_of, evaluate_nll, segment_for
    from bayes_cf.fitting.oracle import oracle_spec
    from bayes_cf.model import CarFollowingModel

    table = simulate_truth(n_pairs=16, duration=300.0, residual=Residual("se", lengthscale=1.5, sigma=0.3),
                           nugget=0.1, stop_and_go=0.5, seed=11, speed_noise=OBSERVATION_NOISE,
                           position_noise=OBSERVATION_NOISE)
    truth = oracle_spec(table.info["truth"])
    assert truth.likelihood == "multistate"
    nll = {}
    for likelihood in ("accel", "multistate"):
        spec = replace(truth, likelihood=likelihood)
        batches = _batches_of(segment_for(spec, table), table.dt)
        for rho in (0.0, 0.3, 0.6):
            model = CarFollowingModel(spec, table.dt).eval()
            model.mean = _SpeedShortcut(model.mean, rho, table.dt)
            nll[likelihood, rho] = evaluate_nll(model, batches)
    assert nll["accel", 0.3] < nll["accel", 0.0] - 0.01, nll
    assert nll["multistate", 0.0] < min(nll["multistate", 0.3], nll["multistate", 0.6]) - 0.01, nll
