"""DeepAR learns the mean the MLP learns: the shipped specs on a smooth synthetic truth.

The truth's mean is the IDM and its residual a smooth SE process (l = 1.5 s, sigma 0.3 m/s^2) with a nugget
of 0.02 m/s^2, stop-and-go leaders included. Under the paper's one-step likelihood the shipped DeepAR + Gibbs
and MLP + Gibbs must reach validation NLLs within ``NLL_TOLERANCE`` nats per step of each other and both
explain most of the true mean's variance teacher-forced. With dropout on the LSTM's output
(``dropout_at = "output"``) DeepAR's mean learns far less on this truth (and stays constant on the bundled
records): the same test on that variant shows the criterion tells the two apart.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from bayes_cf.dynamics.synthetic import Residual, simulate_truth
from bayes_cf.fitting.map import fit_map
from bayes_cf.specs import load_inference_spec, load_model_spec

#: Nats per step between the two means' best validation NLLs (measured: 0.004-0.021 over three seeds of the
#: fit; the output-dropout variant is 0.12-0.20 behind the MLP)
NLL_TOLERANCE = 0.05
#: Share of the true mean's variance each mean explains on the validation pairs (measured: DeepAR
#: 0.863-0.864, MLP 0.86-0.94; the output-dropout variant 0.36-0.45)
MOST = 0.75
EPOCHS = 6


@pytest.fixture(scope="module")
def smooth_truth():
    return simulate_truth(n_pairs=16, duration=300.0, residual=Residual("se", lengthscale=1.5, sigma=0.3),
                          nugget=0.02, stop_and_go=0.5, seed=11)


@pytest.fixture(scope="module")
def map_spec():
    spec = load_inference_spec("map")
    return replace(spec, split=replace(spec.split, n_test=2, min_test_duration=50.0, val_fraction=0.3))


def _fit(spec, map_spec, table):
    result = fit_map(spec, map_spec, table, seed=0, max_epochs=EPOCHS, quiet=True)
    diag = result.mean_diagnostics["validation"]
    return min(h["val_nll"] for h in result.history), diag["truth"]["explained_true_mean"], diag


@pytest.fixture(scope="module")
def mlp(smooth_truth, map_spec):
    return _fit(load_model_spec("mlp-gibbs"), map_spec, smooth_truth)


def test_the_shipped_deepar_learns_the_mean_the_mlp_learns(smooth_truth, map_spec, mlp):
    spec = load_model_spec("deepar-gibbs")
    assert spec.mean_options["dropout_at"] == "layers" and spec.mean_options["dropout"] == 0.1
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
    import torch

    from bayes_cf.means import make_mean

    spec = load_model_spec("deepar-gibbs")
    context = torch.rand(4, 30, 3) * torch.tensor([30.0, 2.0, 20.0])
    mean = make_mean(spec).train()
    torch.testing.assert_close(mean(context, 10).a, mean.eval()(context, 10).a, rtol=0, atol=0)
    output = make_mean(replace(spec, mean_options={**spec.mean_options, "dropout_at": "output"})).train()
    torch.manual_seed(0)
    assert not torch.equal(output(context, 10).a, output(context, 10).a)   # fresh units dropped each call
