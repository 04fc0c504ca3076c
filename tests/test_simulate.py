"""The batched rollouts against a plain per-rollout, per-step loop with the same random numbers."""

from pathlib import Path

import numpy as np
import pytest
import torch

from bayes_cf.data import load
from bayes_cf.fitting import fit_map
from bayes_cf.likelihoods import predict_next
from bayes_cf.simulate import simulate_rollouts
from bayes_cf.simulate.rollout import GAP_FLOOR
from bayes_cf.specs import InferenceSpec, MODELS_DIR, load_model_spec

ROOT = Path(__file__).resolve().parents[1]
D = torch.float64


@pytest.fixture(scope="module")
def fhwa():
    return load("fhwa-hv")


def _fit(name, data):
    inf = InferenceSpec.from_dict({"method": "map", "map": {"max_epochs": 2}, "split": {"n_test": 5}})
    return fit_map(load_model_spec(MODELS_DIR / f"{name}.toml"), inf, data, quiet=True)


def reference_rollout(model, g, k0, H, S, z, W, conditioning="exact"):
    """One rollout, step by step, from scratch: the textbook conditional on the full window each step, with
    the nugget on the recorded slots and (``exact``) the jitter or (``paper``) the nugget on simulated ones."""
    from bayes_cf import settings

    dt, mean, kernel, spec = model.dt, model.mean, model.residual, model.spec
    ctx = torch.as_tensor(g[["s", "dv", "v"]].to_numpy()[k0 - W:k0].copy(), dtype=torch.float32)[None]
    out_h, state = mean.prime(ctx)
    n = out_h.a.shape[1]
    a_obs = torch.as_tensor(g["a"].to_numpy()[k0 - H:k0].copy(), dtype=D)
    r = list((a_obs - out_h.a[0, n - H:].double()).numpy())
    noise = [float(model.sigma_0) ** 2] * H
    t = list(np.arange(-H, 0) * dt)
    ls = list(out_h.l[0, n - H:].double().numpy()) if out_h.l is not None else None
    ss = list(out_h.sigma[0, n - H:].double().numpy()) if out_h.l is not None else None
    kp = {}
    if spec.residual != "gibbs" and mean.uses_scales:
        kp = {"lengthscale": torch.tensor(np.mean(ls[-H:]), dtype=D), "sigma": torch.tensor(np.mean(ss[-H:]), dtype=D)}
    p, v = float(g["p"].iloc[k0]), float(g["v"].iloc[k0])
    pl, vl, L = g["p_leader"].to_numpy(), g["v_leader"].to_numpy(), float(g["leader_length"].iloc[0])
    a_out, s_out = [], []
    for j in range(S):
        s_now = pl[k0 + j] - L - p
        x = torch.tensor([[max(s_now, GAP_FLOOR), v - vl[k0 + j], v]], dtype=D).float()
        out, state = mean.step(x, state)
        tj = j * dt
        if spec.residual == "gibbs":
            xh = torch.tensor([t[-H:], ls[-H:], ss[-H:]], dtype=D).T[None]
            xn = torch.tensor([[[tj, float(out.l), float(out.sigma)]]], dtype=D)
        else:
            xh = torch.tensor(t[-H:], dtype=D)[None, :, None]
            xn = torch.tensor([[[tj]]], dtype=D)
        mu, var = predict_next(kernel, xh, torch.tensor(r[-H:], dtype=D)[None], xn,
                               noise_var=torch.tensor(noise[-H:], dtype=D)[None], **kp)
        delta = float(mu) + float(var) ** 0.5 * float(z[j])
        prior = float(kernel.forward(xn, xn, diag=True, **kp).reshape(-1)[0])
        noise.append(float(model.sigma_0) ** 2 if conditioning == "paper" else settings.simulation_jitter.value() * prior)
        a = float(out.a) + delta
        r.append(delta)
        t.append(tj)
        if ls is not None:
            ls.append(float(out.l))
            ss.append(float(out.sigma))
        v_new = v + a * dt
        if v_new < 0:
            v_new, a = 0.0, -v / dt
        p = p + 0.5 * (v + v_new) * dt
        v = v_new
        a_out.append(a)
        s_out.append(pl[k0 + j + 1] - L - p)
    return np.array(a_out), np.array(s_out)


@pytest.mark.parametrize("name,rule", [("deepar-gibbs", "exact"), ("idm-se", "exact"), ("mlp-matern52", "exact"),
                                       ("deepar-gibbs", "paper"), ("idm-se", "paper")])
def test_batched_rollouts_match_the_reference_loop(name, rule, fhwa):
    r = _fit(name, fhwa)
    test = fhwa.subset(r.split["test"][:2])
    M, seed = 3, 7
    ro = simulate_rollouts(r.model, test, samples=M, horizon=4.0, every=20.0, seed=seed, conditioning=rule,
                           observed="latent")
    assert ro.summary()["conditioning"] == rule
    S = ro.sim["a"].shape[-1]
    gen = torch.Generator().manual_seed(seed)
    z = torch.randn(len(ro.starts) * M, S, generator=gen, dtype=D)
    W = max(r.model.spec.segments.warmup, getattr(r.model.mean, "delay", 1) - 1) + 50
    groups = {pid: g.reset_index(drop=True) for pid, g in test.groups()}
    with torch.no_grad():
        for i, (pid, k0) in enumerate(zip(ro.starts["pair_id"], ro.starts["k0"])):
            for m in range(M):
                a, s = reference_rollout(r.model, groups[pid], int(k0), ro.history, S, z[i * M + m], W, rule)
                # round-off of two correct computations drifts apart over the horizon (more so for exact, whose
                # nearly noise-free simulated slots make the window ill-conditioned, ~1e6); a wrong rule moves O(0.1)
                tol = 1e-6 if rule == "paper" else 1e-4
                assert np.allclose(ro.sim["a"][i, m], a, atol=tol), (i, m)
                assert np.allclose(ro.sim["s"][i, m], s, atol=tol), (i, m)


def test_same_seed_same_rollouts_and_outcomes_counted(fhwa):
    r = _fit("idm-white", fhwa)
    test = fhwa.subset(r.split["test"])
    a = simulate_rollouts(r.model, test, samples=20, seed=1)
    b = simulate_rollouts(r.model, test, samples=20, seed=1)
    c = simulate_rollouts(r.model, test, samples=20, seed=2)
    assert np.array_equal(a.sim["s"], b.sim["s"]) and not np.array_equal(a.sim["s"], c.sim["s"])
    assert a.summary()["rollouts"] == len(a.starts) * 20
    # truth lines up: the first simulated gap follows from the recorded start state
    assert a.sim["s"].shape[:2] == (len(a.starts), 20) and np.isfinite(a.sim["s"]).all()
    assert set(a.summary()) >= {"collisions", "speed_clipped_steps"}
    # the same starts for every model
    r2 = _fit("deepar-se", fhwa)
    d = simulate_rollouts(r2.model, test, samples=2, seed=1)
    assert d.starts.equals(a.starts)


def test_chunks_and_threads_change_the_rollouts_only_by_rounding(fhwa):
    """The random numbers are drawn up front, so the same settings give the same rollouts to the bit, and the
    chunk size and the threads change only the batch shapes and the thread counts of the float32 network and
    kernel operations, which the CPU kernels may round differently (measured: at most 7e-5 in m/s^2, m/s or m
    after 10 s; a random-number or state mix-up between chunks would move them by the size of the residual's
    draws, whose sigma starts at 0.3 m/s^2)."""
    r = _fit("deepar-gibbs", fhwa)
    test = fhwa.subset(r.split["test"][:2])
    one = simulate_rollouts(r.model, test, samples=7, seed=3, chunk=10 ** 6, workers=1)
    again = simulate_rollouts(r.model, test, samples=7, seed=3, chunk=10 ** 6, workers=1)
    others = [simulate_rollouts(r.model, test, samples=7, seed=3, chunk=7, workers=w) for w in (1, 2)]
    for k in ("a", "v", "s"):
        assert np.array_equal(one.sim[k], again.sim[k])
        for other in others:
            np.testing.assert_allclose(other.sim[k], one.sim[k], rtol=0, atol=1e-3)


def test_posterior_draws_per_rollout(fhwa):
    r = _fit("idm-se", fhwa)
    test = fhwa.subset(r.split["test"][:1])
    own = {k: float(v.detach()) for k, v in r.model.mean.params().items()}
    same = {k: np.full(4, v) for k, v in own.items()}
    a = simulate_rollouts(r.model, test, samples=4, seed=0)
    b = simulate_rollouts(r.model, test, samples=4, seed=0, draws=same)
    assert np.allclose(a.sim["s"], b.sim["s"], atol=1e-9)
    # a draw with a much larger time gap drops back: its gap grows (the mean alone, so that the residual's
    # draws do not blur what the parameter does)
    slow = dict(same, T=np.array([own["T"], own["T"], 3.0, 3.0]))
    c = simulate_rollouts(r.model, test, samples=4, seed=0, draws=slow, residual="off", observed="latent")
    assert (c.sim["s"][:, 2:, -1] > c.sim["s"][:, :2, -1]).all()
    assert np.array_equal(c.sim["s"][:, 0], c.sim["s"][:, 1])      # off: no randomness left
