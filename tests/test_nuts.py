"""The lean NUTS: its closed-form potential against Pyro's for the same model, and the sampler against
known distributions and against Pyro's NUTS kernel."""

import math

import numpy as np
import pytest
import torch
from pyro.infer.mcmc.util import initialize_model
from pyro.ops.integrator import potential_grad

from bayes_cf.dynamics import IDMParams, Residual, simulate_truth
from bayes_cf.fitting.bayes import select_segments
from bayes_cf.fitting.nuts import nuts_chain
from bayes_cf.fitting.potentials import potential_for
from bayes_cf.fitting.samplers import bayes_model
from bayes_cf.model import CarFollowingModel
from bayes_cf.model.priors import Priors
from bayes_cf.specs import ModelSpec

#: A spec that fixes parameters by name: none, an IDM parameter (pooled only), a kernel scale and the nugget.
FIXED = {"none": {}, "idm": {"T": 1.3}, "kernel": {"sigma": 0.25, "lengthscale": 1.1, "sigma_0": 0.07}}


@pytest.mark.parametrize("likelihood", ["accel", "multistate"])
@pytest.mark.parametrize("fixed", list(FIXED))
@pytest.mark.parametrize("hierarchical", [False, True], ids=["pooled", "hierarchical"])
@pytest.mark.parametrize("residual", ["white", "se", "matern52", "gibbs"])
def test_potential_equals_the_pyro_models_up_to_a_constant(residual, hierarchical, fixed, likelihood):
    """The closed-form potential the lean NUTS runs on is the one Pyro model's (``CarFollowingModel.model`` with
    the spec's priors), value and gradient, with and without parameters fixed by name."""
    held = {k: v for k, v in FIXED[fixed].items()
            if k == "sigma_0" and (residual != "white" or likelihood == "multistate")
            or k in {"white": ("sigma",), "gibbs": ()}.get(residual, ("sigma", "lengthscale")) or k == "T"}
    if hierarchical and "T" in held or (fixed != "none" and not held):
        pytest.skip("the hierarchical model fixes no IDM parameter; nothing of this residual to fix")
    data = simulate_truth(n_pairs=12, duration=40, idm=IDMParams(v0=25.0, T=1.3, s0=2.5, a=1.2, b=1.8),
                          residual=Residual("se", 1.0, 0.2), nugget=0.05, seed=1)
    batch = select_segments(data, 8, 30, seed=0)
    torch.manual_seed(0)
    model = CarFollowingModel(ModelSpec.from_dict(dict(name="idm", mean="idm", residual=residual, priors=held,
                                                       likelihood=likelihood)), data.dt)
    model.mean.scaler.fit(torch.tensor(data.frame[["s", "dv", "v"]].to_numpy()))
    model.eval()
    priors = Priors(model.spec, hierarchical=hierarchical)
    pot = potential_for(model, priors, batch)
    assert not any(n.removeprefix("z_") in held for n in pot.names)     # a fixed parameter is not sampled
    _, pyro_pot, _, _ = initialize_model(bayes_model(model, priors), model_args=(batch,))
    rng = np.random.default_rng(0)
    diffs = []
    for _ in range(5):
        z = rng.uniform(-1.0, 1.0, pot.dim)
        U, g = pot(z)
        flat = torch.as_tensor(z, dtype=torch.float64)
        params, i = {}, 0
        if hierarchical:
            for name, shape in pot.layout:
                size = int(np.prod(shape))
                params[name] = flat[i:i + size].reshape(shape).clone().requires_grad_()
                i += size
        else:
            params = {n: flat[i].clone().requires_grad_() for i, n in enumerate(pot.names)}
        grads, u = potential_grad(pyro_pot, params)
        diffs.append(U - float(u))
        ref = np.concatenate([grads[n].detach().numpy().reshape(-1) for n in params])
        np.testing.assert_allclose(g, ref, rtol=1e-7, atol=1e-7)
    assert np.ptp(diffs) < 1e-7 * max(1.0, abs(np.mean(diffs)))  # the same density, up to its constant
    assert pot(np.full(pot.dim, 60.0))[0] == math.inf  # overflowing parameters: zero density


def _gaussian(mean, cov):
    P = np.linalg.inv(cov)

    def pot(q):
        d = q - mean
        return 0.5 * float(d @ P @ d), P @ d
    return pot


def test_nuts_samples_a_correlated_gaussian():
    mean = np.array([1.0, -2.0, 0.5])
    A = np.array([[1.0, 0.0, 0.0], [0.8, 0.6, 0.0], [0.1, -0.3, 2.0]])
    cov = np.diag([1.0, 3.0, 0.2]) @ (A @ A.T) @ np.diag([1.0, 3.0, 0.2])  # unequal scales and correlations
    chains = [nuts_chain(_gaussian(mean, cov), np.zeros(3), 300, 700, seed=c)[0] for c in range(4)]
    x = np.concatenate(chains)
    se = np.sqrt(np.diag(cov) / 467)  # a conservative effective sample size: a sixth of the 2,800 draws
    assert np.all(np.abs(x.mean(0) - mean) < 4 * se)
    np.testing.assert_allclose(np.cov(x.T), cov, rtol=0.15, atol=0.05 * np.sqrt(np.outer(np.diag(cov), np.diag(cov))).max())
    _, stats, info = nuts_chain(_gaussian(mean, cov), np.zeros(3), 500, 300, seed=9)
    assert not stats["diverging"].any() and 0.6 < stats["acceptance_rate"].mean() < 0.97
    np.testing.assert_allclose(info["inverse_metric"], np.diag(cov), rtol=0.5)  # the adapted diagonal metric
    # a dense metric learns the correlations: shorter trajectories, the same distribution
    x, dense, info = nuts_chain(_gaussian(mean, cov), np.zeros(3), 500, 700, seed=9, dense_mass=True)
    np.testing.assert_allclose(info["inverse_metric"], cov, rtol=0.3, atol=0.1 * np.abs(cov).max())
    assert dense["n_steps"].mean() < stats["n_steps"].mean()
    assert np.all(np.abs(x.mean(0) - mean) < 4 * np.sqrt(np.diag(cov) / 233))  # a third of the draws


def test_nuts_flags_divergences_in_a_funnel():
    def funnel(q):  # Neal's funnel: the neck defeats one step size
        y, x = q[0], q[1:]
        U = y * y / 18.0 + 0.5 * np.sum(x * x) * math.exp(-y) + 0.5 * len(x) * y
        g = np.concatenate([[y / 9.0 - 0.5 * np.sum(x * x) * math.exp(-y) + 0.5 * len(x)], x * math.exp(-y)])
        return U, g
    # whether one chain of 300 draws enters the neck depends on the seed and on the machine's rounding (seed 0
    # diverged on one machine, not on another): four chains, of which at least one must be flagged
    flagged = [int(nuts_chain(funnel, np.zeros(6), 200, 300, seed=seed, max_tree_depth=6)[1]["diverging"].sum())
               for seed in range(4)]
    assert sum(flagged) > 0, flagged


def test_the_adaptation_windows_are_stans():
    """Stan's schedule: a fast buffer of 75 iterations, slow windows doubling from 25, the last one stretched to
    a final fast buffer of 50; 15 % / 75 % / 10 % of a warm-up shorter than 150; none below 20."""
    from bayes_cf.fitting.tree import adaptation_windows

    assert adaptation_windows(1000) == [(75, 100), (100, 150), (150, 250), (250, 450), (450, 950)]
    assert adaptation_windows(500) == [(75, 100), (100, 150), (150, 450)]
    assert adaptation_windows(200) == [(75, 100), (100, 150)]
    assert adaptation_windows(100) == [(15, 90)]
    assert adaptation_windows(19) == []


def test_nuts_samples_a_truncated_normal_and_repeats_itself():
    """A half-normal (``U = inf`` below zero): the draws stay in the support and have its mean, variance and
    quantiles (Kolmogorov-Smirnov on every tenth draw); the same seed gives the same draws."""
    from scipy import stats

    def half(q):
        if q[0] < 0:
            return math.inf, np.zeros(1)
        return 0.5 * float(q[0] ** 2), q.copy()

    runs = [nuts_chain(half, np.array([0.5]), 300, 3000, seed=c) for c in range(4)]
    x = np.concatenate([r[0][:, 0] for r in runs])
    assert x.min() >= 0
    assert abs(x.mean() - math.sqrt(2 / math.pi)) < 4 * math.sqrt(1 - 2 / math.pi) / math.sqrt(x.size / 4)
    assert abs(x.var() - (1 - 2 / math.pi)) < 0.05
    assert stats.kstest(x[::10], stats.halfnorm.cdf).pvalue > 0.001
    again = nuts_chain(half, np.array([0.5]), 300, 3000, seed=0)
    np.testing.assert_array_equal(again[0], runs[0][0])
    assert again[2]["gradients"] == runs[0][2]["gradients"]


def test_the_lean_sampler_and_pyros_kernel_agree_on_a_posterior():
    """The NumPy tree builder and Pyro's NUTS kernel (the sampler it replaced) on the same pooled IDM potential:
    the same posterior means within 0.25 posterior standard deviations and standard deviations within 20 %."""
    from bayes_cf.fitting.nuts import pyro_nuts_chain

    data = simulate_truth(n_pairs=6, duration=40, idm=IDMParams(v0=25.0, T=1.3, s0=2.5, a=1.2, b=1.8),
                          residual=Residual("white", 1.0, 0.25), nugget=0.1, seed=3)
    model = CarFollowingModel(ModelSpec.from_dict(dict(name="idm", mean="idm", residual="white")), data.dt).eval()
    pot = potential_for(model, Priors(model.spec), select_segments(data, 0, 30, seed=0))
    q0 = np.zeros(pot.dim)
    ours, theirs = (chain(pot, q0, 300, 1200, seed=1)[0] for chain in (nuts_chain, pyro_nuts_chain))
    sd = theirs.std(0)
    assert np.all(np.abs(ours.mean(0) - theirs.mean(0)) < 0.25 * sd), (ours.mean(0), theirs.mean(0), sd)
    np.testing.assert_allclose(ours.std(0), sd, rtol=0.2)


def test_the_recorder_uses_only_public_pyro_api():
    """The statistics come from Pyro's public extension points: no private method of Pyro's NUTS or mass matrix
    is overridden, and the sampler modules read no private attribute, so the code holds across Pyro releases."""
    import ast
    import inspect

    from pyro.infer import NUTS
    from pyro.infer.mcmc.adaptation import BlockMassMatrix

    from bayes_cf.fitting import nuts, samplers

    def private(name):
        return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))

    def overridden(cls, base):  # private methods and properties of ``base`` that ``cls`` redefines
        return [k for k, v in vars(cls).items() if private(k) and hasattr(base, k)
                and (inspect.isfunction(v) or isinstance(v, property))]

    assert overridden(nuts.RecordingNUTS, NUTS) == []
    for module in (nuts, samplers):
        tree = ast.parse(inspect.getsource(module))
        assert sorted({n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute) and private(n.attr)}) == [], module
    assert issubclass(nuts.RecordingMassMatrix, BlockMassMatrix)
    assert overridden(nuts.RecordingMassMatrix, BlockMassMatrix) == []


@pytest.mark.parametrize("residual", ["white", "se", "matern52", "gibbs"])
def test_pointwise_log_likelihood_equals_the_pyro_models(residual):
    """The per-segment log-likelihood LOO uses (closed form, no trace per draw) is the Pyro model's, exactly."""
    import pyro

    data = simulate_truth(n_pairs=10, duration=40, residual=Residual("se", 1.0, 0.2), nugget=0.05, seed=2)
    batch = select_segments(data, 0, 30, seed=0)
    torch.manual_seed(0)
    model = CarFollowingModel(ModelSpec.from_dict(dict(name="idm", mean="idm", residual=residual)), data.dt)
    model.mean.scaler.fit(torch.tensor(data.frame[["s", "dv", "v"]].to_numpy()))
    model.eval()
    priors = Priors(model.spec)
    bm = bayes_model(model, priors)
    pot = potential_for(model, priors, batch)
    rng = np.random.default_rng(1)
    obs = model.observations(batch, "accel")
    for _ in range(3):
        z = rng.uniform(-1.0, 1.0, pot.dim)
        cond = {n: torch.tensor(z[i], dtype=torch.float64) for i, n in enumerate(pot.names)}
        with torch.no_grad():
            tr = pyro.poutine.trace(pyro.poutine.condition(bm, data=cond)).get_trace(batch, obs=True)
            want = tr.nodes[model.site]["fn"].log_prob(obs).numpy()
        np.testing.assert_allclose(pot.segment_ll(z), want, rtol=1e-9, atol=1e-8)
    assert batch.n_segments == len(want) and batch.n_segments > 8   # every segment: n_segments = 0 takes all


@pytest.mark.parametrize("hierarchical", [False, True], ids=["pooled", "hierarchical"])
@pytest.mark.parametrize("residual", ["white", "se", "matern52", "gibbs"])
def test_the_multi_state_potential_is_the_autograd_one(residual, hierarchical):
    """The multi-state potential NUTS runs (the acceleration-only closed form on pseudo-observations, gradient
    by hand) equals the reduction written in torch and differentiated by autograd: value, gradient and, pooled,
    the pointwise log-likelihood; with and without noise or IDM parameters held."""
    from multistate_reference import MultiStateIDMPotential

    data = simulate_truth(n_pairs=12, duration=40, residual=Residual("se", 1.0, 0.2), seed=0, speed_noise=0.02,
                          position_noise=0.02)
    batch = select_segments(data, 0, 20, seed=0)
    for held in ({}, {"sigma_v": 0.02}, {"sigma_0": 0.05} if hierarchical else {"T": 1.3, "sigma_0": 0.05}):
        torch.manual_seed(0)
        spec = ModelSpec.from_dict(dict(name="x", mean="idm", residual=residual, likelihood="multistate", priors=held))
        model = CarFollowingModel(spec, data.dt).eval()
        priors = Priors(spec, hierarchical=hierarchical)
        ref, pot = MultiStateIDMPotential(model, priors, batch), potential_for(model, priors, batch)
        assert pot.names == ref.names and pot.dim == ref.dim and type(pot) is not MultiStateIDMPotential
        rng = np.random.default_rng(1)
        for _ in range(4):
            q = rng.normal(0.0, 0.5, pot.dim)
            (u, g), (u_ref, g_ref) = pot(q), ref(q)
            assert u == pytest.approx(u_ref, rel=1e-10, abs=1e-8)
            np.testing.assert_allclose(g, g_ref, rtol=1e-8, atol=1e-8)
            if not hierarchical:
                np.testing.assert_allclose(pot.segment_ll(q), ref.segment_ll(q), rtol=1e-10, atol=1e-8)
        assert pot(np.full(pot.dim, 60.0))[0] == math.inf


@pytest.mark.parametrize("likelihood", ["accel", "multistate"])
def test_the_hierarchys_hand_gradient_is_torchs_autograd_far_into_the_tails(likelihood):
    """The hierarchical potential's prior and its map to the segments' IDM parameters, in NumPy with the
    gradient by hand, against the same through torch's graph and autograd: at draws near the prior and into the
    tails of the correlation factor's unconstrained numbers (|x| up to 5: correlations to 0.9999), to rounding.
    (Further out torch's clamped tanh and ``1 - cumsum(y^2)`` lose digits; the NumPy path uses ``sech`` and a
    stable ``log(1 - tanh^2)``.)"""
    data = simulate_truth(n_pairs=6, duration=40, idm=IDMParams(v0=25.0, T=1.3, s0=2.5, a=1.2, b=1.8),
                          residual=Residual("se", 1.0, 0.2), nugget=0.05, seed=2, speed_noise=0.02,
                          position_noise=0.02)
    batch = select_segments(data, 9, 30, seed=0)
    model = CarFollowingModel(ModelSpec.from_dict(dict(name="idm", mean="idm", residual="se",
                                                       likelihood=likelihood)), data.dt).eval()
    pot = potential_for(model, Priors(model.spec, hierarchical=True), batch)
    rng = np.random.default_rng(3)
    for scale in (0.3, 1.0, 2.0):
        q = rng.normal(0.0, 0.3, pot.dim)
        q[10:20] = np.clip(rng.normal(0.0, scale, 10), -5.0, 5.0)   # L_corr's unconstrained numbers
        (u, g), (u_ref, g_ref) = pot(q), pot.torch_call(q)
        assert u == pytest.approx(u_ref, rel=1e-12, abs=1e-9)
        np.testing.assert_allclose(g, g_ref, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(g_ref).max()))
