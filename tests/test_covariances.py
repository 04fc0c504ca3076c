import numpy as np
import pytest
import torch

from bayes_cf.covariances import matern52, squared_exponential, stationary, with_lengthscale_derivative


@pytest.mark.parametrize("kind", ["se", "matern52"])
def test_the_forms_take_numpy_and_torch_alike_and_reduce_per_point(kind):
    d = np.linspace(0.0, 3.0, 16)
    k_np = stationary(kind, d, 1.3, 0.4)
    k_t = stationary(kind, torch.tensor(d), torch.tensor(1.3, dtype=torch.float64), 0.4)
    assert isinstance(k_t, torch.Tensor) and np.allclose(k_t.numpy(), k_np, rtol=1e-15, atol=0)
    assert k_np[0] == pytest.approx(0.16) and np.all(np.diff(k_np) < 0)
    # per-point parameters equal to each other: the stationary form
    assert np.array_equal(stationary(kind, d, 1.3, 0.4, 1.3, 0.4), k_np)


def test_the_forms_are_the_textbook_ones():
    d, ell, s = 0.7, 1.1, 0.3
    assert squared_exponential(d, ell, s) == pytest.approx(s * s * np.exp(-d * d / (2 * ell * ell)), rel=1e-15)
    r = np.sqrt(5.0) * d / ell
    assert matern52(d, ell, s) == pytest.approx(s * s * (1 + r + 5 * d * d / (3 * ell * ell)) * np.exp(-r), rel=1e-14)
    with pytest.raises(ValueError, match="no stationary form 'gibbs'"):
        stationary("gibbs", d, ell, s)


@pytest.mark.parametrize("kind", ["se", "matern52"])
def test_the_lengthscale_derivative_against_central_differences(kind):
    d = np.abs(np.subtract.outer(np.arange(12) * 0.2, np.arange(12) * 0.2))
    ell, sig = 0.9, 0.35
    k, dk = with_lengthscale_derivative(kind, d, ell, sig)
    assert np.allclose(k, stationary(kind, d, ell, sig), rtol=1e-15, atol=1e-17)
    h = 1e-6
    fd = (stationary(kind, d, ell + h, sig) - stationary(kind, d, ell - h, sig)) / (2 * h)
    assert np.allclose(dk, fd, rtol=1e-7, atol=1e-10)
