"""Adding a kernel is one class plus a spec entry: a Matérn-3/2 residual, written here as a user would."""

import json
import math
import unittest

import numpy as np
import pytest
import torch
from gpytorch.kernels import MaternKernel
from gpytorch.test.base_kernel_test_case import BaseKernelTestCase

from bayes_cf.data import load
from bayes_cf.kernels import RESIDUALS, StationaryResidual, make_residual, register_residual
from bayes_cf.specs import InferenceSpec, load_model_spec


class Matern32Residual(StationaryResidual):
    """Matérn with smoothness 3/2: the whole of a new stationary residual."""

    @staticmethod
    def base_kernel(**kwargs):
        return MaternKernel(nu=1.5, **kwargs)


@pytest.fixture
def matern32():
    register_residual("matern32")(Matern32Residual)
    yield Matern32Residual
    RESIDUALS.pop("matern32", None)


SPEC = """
name = "idm-matern32"
mean = "idm"
residual = "matern32"

[mean_options]
v0 = 30.0
T = 1.2
s0 = 2.0
a = 1.0
b = 1.5

[residual_init]
lengthscale = 1.0
sigma = 0.3
"""


def test_closed_form(matern32):
    r = make_residual("matern32", lengthscale=0.8, sigma=0.6)
    d = 0.37
    K = r.forward(torch.tensor([[0.0], [d]], dtype=torch.float64))
    z = math.sqrt(3) * d / 0.8
    assert K[0, 1].item() == pytest.approx(0.36 * (1 + z) * math.exp(-z), rel=1e-12)


def test_a_spec_names_it_and_every_method_of_the_pipeline_runs(matern32, tmp_path):
    from bayes_cf.fitting import fit_map
    from bayes_cf.simulate import simulate_platoon, simulate_rollouts

    (tmp_path / "idm-matern32.toml").write_text(SPEC)
    spec = load_model_spec(tmp_path / "idm-matern32.toml")
    data = load("fhwa-hv")
    inf = InferenceSpec.from_dict({"method": "map", "map": {"max_epochs": 2, "batch_size": 16},
                                   "split": {"n_test": 5}})
    r = fit_map(spec, inf, data, out_dir=tmp_path / "fit", seed=0, quiet=True)
    assert isinstance(r.model.residual, Matern32Residual)
    fit = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert fit["parameters"]["lengthscale"] > 0 and fit["parameters"]["sigma"] > 0
    assert fit["parameters"]["lengthscale"] != pytest.approx(1.0, abs=1e-6)  # it was learned
    ro = simulate_rollouts(r.model, data.subset(r.split["test"][:2]), samples=5, horizon=5.0, seed=0)
    assert np.isfinite(ro.sim["s"]).all()
    pl = simulate_platoon(r.model, n_vehicles=4, duration=30.0, seed=0)
    assert np.isfinite(pl.gap).all()


class TestMatern32UnderGPyTorchsCase(BaseKernelTestCase, unittest.TestCase):
    def create_kernel_no_ard(self, **kwargs):
        active = {k: kwargs.pop(k) for k in ("active_dims",) if k in kwargs}
        return Matern32Residual.make_kernel(kwargs, **active, **kwargs)

    def create_kernel_ard(self, num_dims, **kwargs):
        return Matern32Residual.make_kernel(dict(ard_num_dims=num_dims, **kwargs), **kwargs)
