import numpy as np
import pytest
import torch

from bayes_cf.data import load
from bayes_cf.dynamics import (IDMParams, Residual, equilibrium_gap, idm_acceleration, idm_partials, integrate_step,
                               simulate_truth)
from bayes_cf.dynamics.synthetic import truth_covariance

P = IDMParams(v0=30.0, T=1.2, s0=2.0, a=1.0, b=1.5).as_dict()


def test_idm_limits_and_equilibrium():
    assert idm_acceleration(1e9, 0.0, 0.0, **P) == pytest.approx(P["a"])
    v = np.linspace(1, 25, 7)
    assert np.allclose(idm_acceleration(equilibrium_gap(v, P["v0"], P["T"], P["s0"]), 0.0, v, **P), 0.0, atol=1e-12)
    # closing in brakes harder; torch and numpy agree
    s, dv, vv = np.array([20.0, 20.0]), np.array([0.0, 3.0]), np.array([15.0, 15.0])
    a_np = idm_acceleration(s, dv, vv, **P)
    assert a_np[1] < a_np[0]
    a_t = idm_acceleration(torch.tensor(s), torch.tensor(dv), torch.tensor(vv), **P)
    assert np.allclose(a_t.numpy(), a_np)


@pytest.mark.parametrize("delta", [4.0, 2.0, 3.5])
def test_idm_partials_are_the_accelerations_derivatives(delta):
    """``idm_partials``: the acceleration of ``idm_acceleration`` and its five partial derivatives against
    central differences, with the interaction term active and inactive (``v T + v dv / (2 sqrt(a b)) < 0``),
    with parameters per row, and with ``1 / s`` and ``v dv`` passed precomputed."""
    rng = np.random.default_rng(0)
    s = rng.uniform(3.0, 60.0, (4, 30))
    v = rng.uniform(0.5, 28.0, (4, 30))
    dv = rng.uniform(-6.0, 4.0, (4, 30))
    dv[0, :10] = -40.0                                    # opening fast: the interaction term is 0
    theta = np.array([30.0, 1.2, 2.0, 1.1, 1.6])
    acc, partials = idm_partials(s, dv, v, *theta, delta=delta)
    ref = idm_acceleration(s, dv, v, *theta, delta=delta)
    assert np.allclose(acc, ref, rtol=1e-14, atol=1e-13)
    inter = v * theta[1] + v * dv / (2.0 * np.sqrt(theta[3] * theta[4]))
    assert (inter < 0).any() and (inter > 0).any()
    for j in range(5):
        h = 1e-6 * theta[j]
        up, down = theta.copy(), theta.copy()
        up[j] += h
        down[j] -= h
        fd = (idm_acceleration(s, dv, v, *up, delta=delta) - idm_acceleration(s, dv, v, *down, delta=delta)) / (2 * h)
        assert np.allclose(partials[j], fd, rtol=1e-6, atol=1e-7), j
    # per-row parameters (n, 1) and precomputed data terms give the same numbers, bit for bit
    per_row = [np.full((4, 1), x) for x in theta]
    acc2, partials2 = idm_partials(None, None, v, *per_row, delta=delta, inv_s=1.0 / s, v_dv=v * dv)
    assert np.array_equal(acc2, acc) and all(np.array_equal(a2, a1) for a2, a1 in zip(partials2, partials))


def test_integrate_step_is_trapezoidal():
    p, v = integrate_step(10.0, 5.0, 2.0, 0.2)
    assert v == pytest.approx(5.4) and p == pytest.approx(10.0 + 0.5 * (5.0 + 5.4) * 0.2)


def test_truth_is_seeded_and_recorded():
    a = simulate_truth(n_pairs=3, duration=30, seed=4)
    b = simulate_truth(n_pairs=3, duration=30, seed=4)
    c = simulate_truth(n_pairs=3, duration=30, seed=5)
    assert a.frame.equals(b.frame) and not a.frame["a"].equals(c.frame["a"])
    truth = a.info["truth"]
    assert truth["idm"] == IDMParams().as_dict() and truth["residual"]["kind"] == "se" and truth["seed"] == 4
    f = a.frame
    # the recorded acceleration is IDM + residual + nugget, and the state integrates what was applied
    noise = f["a"] - f["a_mean"] - f["residual"]
    assert abs(noise.std() - truth["nugget"]) < 0.01


@pytest.mark.parametrize("kind", ["se", "matern52"])
def test_truth_residual_has_the_kernel_covariance(kind):
    t = simulate_truth(n_pairs=40, duration=100, residual=Residual(kind, 1.5, 0.3), seed=2)
    r = np.stack([g["residual"].to_numpy()[:500] for _, g in t.groups()])
    for lag in (0, 2, 5, 10):
        emp = np.mean(r[:, : r.shape[1] - lag] * r[:, lag:])
        th = truth_covariance(kind, 0.0, lag * 0.2, 1.5, 1.5, 0.3, 0.3)
        assert abs(emp - th) < 0.012, (lag, emp, th)


def test_gibbs_truth_follows_its_context_functions():
    def ell(s, dv, v):
        return 0.5 + 2.0 / (1.0 + np.exp(-(s - 25.0) / 5.0))

    def sig(s, dv, v):
        return 0.1 + 0.02 * np.abs(dv)

    t = simulate_truth(n_pairs=5, duration=60, residual=Residual("gibbs", lengthscale_fn=ell, sigma_fn=sig), seed=0)
    f = t.frame
    assert np.allclose(f["true_l"], ell(f["s"], f["dv"], f["v"]))
    assert t.info["truth"]["residual"] == {"kind": "gibbs", "lengthscale_fn": "ell", "sigma_fn": "sig"}


def test_truth_conditions_on_its_history_with_the_simulation_jitter(tmp_path):
    """The truth's draws take the jitter of ``settings.simulation_jitter``, record it, and a named source
    simulated under another jitter is cached apart from the default's."""
    from bayes_cf import settings

    base = simulate_truth(n_pairs=3, duration=20, seed=4)
    assert base.info["truth"]["jitter"] == settings.simulation_jitter.value() == 1e-6
    with settings.simulation_jitter(1e-2):
        other = simulate_truth(n_pairs=3, duration=20, seed=4)
        cached = load("synthetic:idm-se?hours=0.01&seed=1", cache_dir=tmp_path)
    assert other.info["truth"]["jitter"] == 1e-2
    assert not np.array_equal(other.frame["residual"], base.frame["residual"])
    plain = load("synthetic:idm-se?hours=0.01&seed=1", cache_dir=tmp_path)
    assert cached.info["synthetic_cache"] == plain.info["synthetic_cache"] == "miss"   # two entries, not one
    assert plain.content_hash() != cached.content_hash()
    assert load("synthetic:idm-se?hours=0.01&seed=1", cache_dir=tmp_path).info["synthetic_cache"] == "hit"


def test_truth_behind_recorded_leaders():
    leaders = load("fhwa-hv", min_duration=40.0)
    t = simulate_truth(leaders=leaders, seed=0)
    assert t.dt == leaders.dt and len(t) == len(leaders)
    g, lg = t.pair("syn-0"), leaders.pair(leaders.pair_ids[0])
    assert np.allclose(g["v_leader"], lg["v_leader"][: len(g)])
    assert (t.frame["s"] > 0).all()
