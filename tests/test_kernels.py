"""Every residual gets the same checks (a shared mixin), and every stationary kernel the project exposes
passes GPyTorch's own ``BaseKernelTestCase``."""

import math
import pickle
import unittest

import gpytorch
import numpy as np
import pytest
import torch
from gpytorch.test.base_kernel_test_case import BaseKernelTestCase

from bayes_cf.dynamics.synthetic import truth_covariance
from bayes_cf.kernels import (RESIDUALS, GibbsKernel, Matern52Residual, SEResidual, StationaryResidual,
                              WhiteResidual, gibbs_matrix, make_residual)
from bayes_cf.means import MeanOutput


def _times(batch=(), n=7, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    t = torch.cumsum(0.05 + torch.rand(*batch, n, generator=g, dtype=dtype) * 0.3, -1)
    return t


def _inputs(kind, batch=(), n=7, dtype=torch.float64, seed=0):
    t = _times(batch, n, dtype, seed)
    if kind == "gibbs":
        g = torch.Generator().manual_seed(seed + 1)
        l = 0.3 + 2.0 * torch.rand(*batch, n, generator=g, dtype=dtype)
        s = 0.1 + 0.5 * torch.rand(*batch, n, generator=g, dtype=dtype)
        return torch.stack([t, l, s], -1)
    return t.unsqueeze(-1)


class KernelChecks:
    kind = None

    def make(self, dtype=torch.float64):
        return make_residual(self.kind, lengthscale=1.3, sigma=0.4).to(dtype)

    def dense(self, k, x1, x2=None, **kw):
        return k.forward(x1, x1 if x2 is None else x2, **kw)

    def test_symmetric_and_positive_definite(self):
        k = self.make()
        x = _inputs(self.kind, (3,), n=12)
        K = self.dense(k, x).detach()
        assert torch.allclose(K, K.mT, atol=1e-14)
        eig = torch.linalg.eigvalsh(K)
        assert (eig > -1e-10 * eig.max()).all()

    def test_diag_equals_the_diagonal(self):
        k = self.make()
        x = _inputs(self.kind, (2, 3), n=9)
        K = self.dense(k, x).detach()
        d = k.forward(x, x, diag=True).detach()
        assert d.shape == K.shape[:-1]
        assert torch.allclose(d, K.diagonal(dim1=-2, dim2=-1), atol=1e-14)

    def test_batch_consistency(self):
        k = self.make()
        x = _inputs(self.kind, (4,), n=8)
        K = self.dense(k, x).detach()
        for i in range(4):
            assert torch.allclose(K[i], self.dense(k, x[i]).detach(), atol=1e-14)

    def test_cross_covariance_is_the_block_of_the_joint(self):
        k = self.make()
        x = _inputs(self.kind, (2,), n=10)
        K = self.dense(k, x).detach()
        assert torch.allclose(self.dense(k, x[:, 7:], x[:, :7]).detach(), K[:, 7:, :7], atol=1e-14)

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_dtypes(self, dtype):
        k = self.make(dtype)
        x = _inputs(self.kind, (2,), n=6, dtype=dtype)
        K = self.dense(k, x)
        assert K.dtype == dtype
        K64 = self.dense(self.make(), x.double()).detach()
        assert torch.allclose(K.detach().double(), K64, atol=1e-5)

    def test_pickles(self):
        k = self.make()
        x = _inputs(self.kind, n=5)
        k2 = pickle.loads(pickle.dumps(k))
        assert torch.allclose(self.dense(k, x), self.dense(k2, x))

    def test_matches_the_numpy_truth(self):
        k = self.make()
        x = _inputs(self.kind, n=8)
        K = self.dense(k, x).detach().numpy()
        t = x[..., 0].numpy()
        if self.kind == "gibbs":
            l, s = x[..., 1].numpy(), x[..., 2].numpy()
        else:
            l, s = np.full(8, 1.3), np.full(8, 0.4)
        ref = truth_covariance(self.kind, t[:, None], t[None, :], l[:, None], l[None, :], s[:, None], s[None, :])
        assert np.allclose(K, ref, rtol=1e-12, atol=1e-15)


class StationaryChecks(KernelChecks):
    def test_gradcheck_parameters(self):
        x = _inputs(self.kind, (2,), n=6)

        def f(l, s):
            return self.make().forward(x, x, lengthscale=l, sigma=s)

        l = torch.tensor([1.1, 0.7], dtype=torch.float64, requires_grad=True)
        s = torch.tensor([0.3, 0.5], dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(f, (l, s))

    def test_own_parameters_get_gradients(self):
        k = self.make()
        x = _inputs(self.kind, n=6)
        self.dense(k, x).sum().backward()
        g = k.kernel.raw_outputscale.grad
        assert g is not None and torch.isfinite(g).all()

    def test_given_scales_equal_own_parameters(self):
        """The path for sampled or network scales gives the kernel's own matrix at the same values."""
        k = self.make()
        x = _inputs(self.kind, (2,), n=9)
        own = self.dense(k, x).detach()
        given = self.dense(k, x, lengthscale=torch.tensor([1.3, 1.3], dtype=torch.float64),
                           sigma=torch.tensor([0.4, 0.4], dtype=torch.float64))
        assert torch.allclose(own, given, rtol=1e-12, atol=1e-14)

    def test_network_scales_use_batch_means(self):
        """The paper's rule: l and sigma from a network enter as their means over the segment's steps."""
        g = torch.Generator().manual_seed(3)
        t = _times((2,), 9)
        l = 0.5 + torch.rand(2, 9, generator=g, dtype=torch.float64)
        s = 0.2 + torch.rand(2, 9, generator=g, dtype=torch.float64)
        k = self.make()
        out = MeanOutput(torch.zeros_like(t), l, s)
        K = k.covariance(t, out)
        K = K.to_dense() if k.diagonal else K
        ref = k.forward(t[..., None], t[..., None], lengthscale=l.mean(-1), sigma=s.mean(-1))
        assert torch.allclose(K, ref, atol=1e-14)
        # sampled scales win over the network's; gradients flow to the network's outputs
        assert k.hyper(out, {"sigma": 0.1}) == {"sigma": 0.1}
        s.requires_grad_(True)
        Kg = k.covariance(t, MeanOutput(torch.zeros_like(t), l, s))
        (Kg.to_dense() if k.diagonal else Kg).sum().backward()
        assert s.grad is not None and (s.grad != 0).any()


class TestSE(StationaryChecks):
    kind = "se"


class TestMatern52(StationaryChecks):
    kind = "matern52"

    def test_closed_form(self):
        k = Matern52Residual(lengthscale=0.8, sigma=0.6)
        d = 0.37
        K = k.forward(torch.tensor([[0.0], [d]], dtype=torch.float64))
        r = math.sqrt(5) * d / 0.8
        assert K[0, 1].item() == pytest.approx(0.36 * (1 + r + r * r / 3) * math.exp(-r), rel=1e-14)


class TestWhite(StationaryChecks):
    kind = "white"

    def test_is_scaled_identity(self):
        k = WhiteResidual(sigma=0.4)
        K = k.forward(_times(n=6)[..., None])
        assert torch.allclose(K, 0.16 * torch.eye(6, dtype=torch.float64))
        assert k.diagonal and k.lengthscale is None and k.typical_lengthscale() is None

    def test_likelihood_takes_the_diagonal_path(self):
        from linear_operator.operators import DiagLinearOperator

        from bayes_cf.likelihoods import BatchGaussian

        k = WhiteResidual(sigma=0.4)
        t = _times((3,), 6)
        K = k.covariance(t)
        assert isinstance(K, DiagLinearOperator)
        a = torch.randn(3, 6, dtype=torch.float64)
        ref = torch.distributions.Normal(torch.zeros(3, 6, dtype=torch.float64), math.sqrt(0.16 + 0.01))
        assert torch.allclose(BatchGaussian(torch.zeros_like(a), K, 0.1).log_prob(a), ref.log_prob(a).sum(-1),
                              atol=1e-13)


class TestGibbs(KernelChecks):
    kind = "gibbs"

    def test_constant_lengthscale_equals_se(self):
        t = _times((3,), 11)
        x = torch.stack([t, torch.full_like(t, 1.7), torch.full_like(t, 0.35)], -1)
        K = GibbsKernel()(x).to_dense()
        ref = SEResidual(lengthscale=1.7, sigma=0.35).forward(t[..., None])
        assert torch.allclose(K, ref, rtol=0, atol=1e-12)

    def test_gradcheck_through_l_and_sigma(self):
        x = _inputs("gibbs", (2,), n=6)
        t = x[..., 0]
        l = x[..., 1].clone().requires_grad_()
        s = x[..., 2].clone().requires_grad_()

        def sym(l, s):  # the same tensor twice: the symmetric path
            z = torch.stack([t, l, s], -1)
            return GibbsKernel().forward(z, z)

        assert torch.autograd.gradcheck(sym, (l, s))
        assert torch.autograd.gradcheck(lambda l, s: GibbsKernel().forward(torch.stack([t, l, s], -1),
                                                                           torch.stack([t, l, s], -1)), (l, s))
        x2 = _inputs("gibbs", (2,), n=4, seed=5)
        assert torch.autograd.gradcheck(lambda l, s: GibbsKernel().forward(torch.stack([x[..., 0], l, s], -1), x2),
                                        (l, s))

    @pytest.mark.parametrize("path", ["general", "symmetric"])
    def test_fast_matrix_matches_naive_autograd(self, path):
        x = _inputs("gibbs", (3,), n=20)
        t = x[..., 0]
        l, s = (x[..., i].clone().requires_grad_() for i in (1, 2))
        if path == "general":
            K = gibbs_matrix(t, l, s, t, l, s)
        else:
            z = torch.stack([t, l, s], -1)
            K = GibbsKernel().forward(z, z)
        q = l[..., :, None] ** 2 + l[..., None, :] ** 2
        ref = s[..., :, None] * s[..., None, :] * torch.sqrt(2 * l[..., :, None] * l[..., None, :] / q) * \
            torch.exp(-(t[..., :, None] - t[..., None, :]) ** 2 / q)
        assert torch.allclose(K, ref, atol=1e-15)
        G = torch.randn_like(K)
        G = G + G.mT  # the upstream gradient of a symmetric matrix's function is symmetric
        g1 = torch.autograd.grad((K * G).sum(), (l, s))
        g2 = torch.autograd.grad((ref * G).sum(), (l, s))
        for a, b in zip(g1, g2):
            assert torch.allclose(a, b, atol=1e-12)

    def test_needs_three_columns(self):
        with pytest.raises(ValueError, match="rows"):
            GibbsKernel()(_times(n=4)[..., None]).to_dense()


def test_make_residual_rejects_unknown_names():
    with pytest.raises(ValueError, match="unknown residual 'rbf'"):
        make_residual("rbf")


def test_gibbs_needs_the_means_scales():
    with pytest.raises(ValueError, match="lengthscale and scale the mean model predicts"):
        make_residual("gibbs").inputs(_times(n=4))


# ---------------------------------------------------------------- GPyTorch's own kernel test case

def _gpytorch_case(cls, ard: bool):
    def no_ard(self, **kwargs):
        active = {k: kwargs.pop(k) for k in ("active_dims",) if k in kwargs}
        return cls.make_kernel(kwargs, **active, **kwargs)   # the very kernel the residual owns

    def with_ard(self, num_dims, **kwargs):
        if not ard:
            raise NotImplementedError
        return cls.make_kernel(dict(ard_num_dims=num_dims, **kwargs), **kwargs)

    return type(f"TestGPyTorchCase_{cls.name}", (BaseKernelTestCase, unittest.TestCase),
                {"create_kernel_no_ard": no_ard, "create_kernel_ard": with_ard, "__test__": True})


TestGPyTorchCaseSE = _gpytorch_case(SEResidual, ard=True)
TestGPyTorchCaseMatern52 = _gpytorch_case(Matern52Residual, ard=True)
TestGPyTorchCaseWhite = _gpytorch_case(WhiteResidual, ard=False)



def _gibbs_rows(*shape, seed=0):
    """Rows ``[t, l, sigma]`` of shape ``(*shape, 3)`` with random times and positive scales."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(*shape, 3, generator=g, dtype=torch.get_default_dtype())
    return torch.stack([4.0 * u[..., 0], 0.3 + 2.0 * u[..., 1], 0.1 + 0.5 * u[..., 2]], -1)


class TestGPyTorchCaseGibbs(BaseKernelTestCase, unittest.TestCase):
    """GPyTorch's kernel checks on rows ``[t, l(t), sigma(t)]``; the active-dims checks select 4 and 6 of ten
    columns, which is not a Gibbs input (it takes exactly three), so they do not apply."""

    def create_kernel_no_ard(self, **kwargs):
        return GibbsKernel(**kwargs)

    def create_data_no_batch(self):
        return _gibbs_rows(50)

    def create_data_single_batch(self):
        return _gibbs_rows(2, 3, seed=1)

    def create_data_double_batch(self):
        return _gibbs_rows(3, 2, 50, seed=2)

    @unittest.skip("a Gibbs row has exactly three columns [t, l, sigma]")
    def test_active_dims_list(self):
        pass

    @unittest.skip("a Gibbs row has exactly three columns [t, l, sigma]")
    def test_active_dims_range(self):
        pass
