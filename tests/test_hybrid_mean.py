"""The IDM with a bounded MLP correction: the bound holds, simulation steps agree with the teacher-forced
forward, the IDM's parameters are physical ones, and in closed loop the IDM's braking survives a network that
pushes forward as hard as it may (where a plain network mean that does the same drives into its leader)."""

import io

import numpy as np
import pytest
import torch

from bayes_cf.dynamics.idm import idm_acceleration
from bayes_cf.errors import SpecError
from bayes_cf.model import CarFollowingModel
from bayes_cf.simulate import TrapezoidLeader, simulate_platoon
from bayes_cf.specs import ModelSpec, load_model_spec

DT = 0.2


def _context(n=4, steps=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    lo, span = torch.tensor([3.0, -3.0, 0.5]), torch.tensor([60.0, 6.0, 25.0])
    return (lo + span * torch.rand(n, steps, 3, generator=g)).float()


def _hybrid(residual="se", seed=0, **options):
    spec = ModelSpec.from_dict({"name": f"hybrid-{residual}", "mean": "hybrid", "residual": residual,
                                "mean_options": options})
    torch.manual_seed(seed)  # the network's initial weights
    return CarFollowingModel(spec, DT).eval()


def _idm_part(model, ctx, warmup):
    x = ctx[:, warmup:].double()
    p = model.mean.params()
    return idm_acceleration(x[..., 0], x[..., 1], x[..., 2], p["v0"], p["T"], p["s0"], p["a"], p["b"])


def test_the_correction_never_exceeds_its_bound():
    m = _hybrid(correction_bound=0.5)
    ctx = _context()
    with torch.no_grad():
        for p in m.mean.net.parameters():       # a wild network: outputs far beyond the bound
            p.mul_(40.0).add_(3.0)
        out = m.mean(ctx, 9)
        corr = out.a - _idm_part(m, ctx, 9)
    assert corr.abs().max() <= 0.5 + 1e-12 and corr.abs().max() > 0.49   # saturated, and at the bound
    assert out.l is None and out.sigma is None     # a stationary residual uses its own scales


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_near_zero_the_correction_is_the_network_itself(seed):
    m = _hybrid(correction_bound=2.0, seed=seed)
    ctx = _context()
    with torch.no_grad():
        idm = _idm_part(m, ctx, 9)
        corr = m.mean(ctx, 9).a - idm
        f, _, _ = m.mean.net(ctx, 9)
    f = f.double()
    assert f.abs().max() < 0.5                      # the heads start small
    # c tanh(f / c) = f - f^3 / (3 c^2) + ...: the network's own output up to the cubic term, and the float32
    # rounding of the sum (the IDM part reaches hundreds of m/s^2 at the context's shortest gaps)
    rounding = 4 * torch.finfo(torch.float32).eps * (idm.abs() + f.abs()) + 1e-7
    assert ((corr - f).abs() <= f.abs() ** 3 / (3 * 2.0 ** 2) + rounding).all()


def test_steps_reproduce_the_teacher_forced_forward():
    m = _hybrid("gibbs")
    ctx = _context(steps=30)
    with torch.no_grad():
        full = m.mean(ctx, 9)
        out, state = m.mean.prime(ctx[:, :12])
        assert torch.allclose(out.a, full.a[:, :3])
        for k in range(12, 30):
            o, state = m.mean.step(ctx[:, k], state)
            assert torch.allclose(o.a, full.a[:, k - 9], atol=1e-6)
            assert torch.allclose(o.l, full.l[:, k - 9]) and torch.allclose(o.sigma, full.sigma[:, k - 9])
        starts = m.mean.states_at(ctx, [15, 20])
        assert starts.shape == (8, 9, 3) and torch.equal(starts[:4], ctx[:, 6:15])


def test_the_idm_parameters_are_physical_and_can_be_held_fixed():
    spec = load_model_spec("hybrid-gibbs")
    spec = ModelSpec.from_dict({**spec.to_dict(), "priors": {"T": 1.4}})
    m = CarFollowingModel(spec, DT)
    physical = {id(p) for p in m.physical_parameters()}
    names = {n for n, p in m.named_parameters() if id(p) in physical}
    assert {f"mean.raw_{k}" for k in ("v0", "T", "s0", "a", "b")} <= names
    assert not any(n.startswith("mean.net.") for n in names)   # the network gets weight decay, the IDM not
    assert float(m.mean.param("T")) == pytest.approx(1.4) and not m.mean.raw_T.requires_grad
    # saved and loaded as plain tensors (the checkpoint format), the same function
    buf = io.BytesIO()
    torch.save(m.state_dict(), buf)
    buf.seek(0)
    again = CarFollowingModel(spec, DT)
    again.load_state_dict(torch.load(buf, weights_only=True))
    ctx = _context()
    m.eval(), again.eval()
    with torch.no_grad():
        assert torch.equal(m.mean(ctx, 9).a, again.mean(ctx, 9).a)


def test_spec_errors_name_the_key():
    with pytest.raises(SpecError, match="correction_bound"):
        ModelSpec.from_dict({"name": "h", "mean": "hybrid", "residual": "se",
                             "mean_options": {"correction_bound": 0.0}})
    with pytest.raises(SpecError, match="warmup"):
        ModelSpec.from_dict({"name": "h", "mean": "hybrid", "residual": "se", "segments": {"warmup": 3}})
    with pytest.raises(SpecError, match="context_hidden"):
        ModelSpec.from_dict({"name": "h", "mean": "hybrid", "residual": "se", "mean_options": {"context_hidden": 8}})


def _push_forward(model, value):
    """Make the network's acceleration output a constant ``value`` (m/s^2, before any bound)."""
    heads = model.mean.heads if hasattr(model.mean, "heads") else model.mean.net.heads
    with torch.no_grad():
        heads.out[0].zero_()
        heads.bias[0] = value


def test_in_closed_loop_the_idm_brakes_through_a_network_pushing_forward():
    leader = TrapezoidLeader(v_high=15.0, v_low=3.0, t_start=40.0, ramp_down=10.0, hold=30.0, ramp_up=20.0)
    hybrid = _hybrid(correction_bound=1.0)
    _push_forward(hybrid, 50.0)                     # the correction saturates at +1 m/s^2 everywhere
    with torch.no_grad():
        hybrid.residual.sigma = 0.05
    pl = simulate_platoon(hybrid, n_vehicles=8, duration=200.0, leader=leader, seed=0)
    assert pl.safety()["collisions"] == 0 and pl.safety()["min_gap"] > 0.5
    # the same push in a plain network mean (an MLP that has learned nothing but +1 m/s^2) drives into the leader
    mlp = CarFollowingModel(ModelSpec.from_dict({"name": "mlp-se", "mean": "mlp", "residual": "se"}), DT).eval()
    _push_forward(mlp, 1.0)
    with torch.no_grad():
        mlp.residual.sigma = 0.05
    crash = simulate_platoon(mlp, n_vehicles=8, duration=200.0, leader=leader, seed=0)
    assert crash.safety()["collisions"] > 0


@pytest.mark.parametrize("mean", ["mlp", "hybrid"])
def test_a_platoon_primes_a_delay_embedding_whose_warmup_is_the_least_allowed(mean):
    """A spec may give a delay embedding of ``d`` steps a warm-up of ``d - 1``; the platoon still starts."""
    spec = ModelSpec.from_dict({"name": f"{mean}-se", "mean": mean, "residual": "se",
                                "mean_options": {"delay": 12}, "segments": {"warmup": 11}})
    model = CarFollowingModel(spec, DT).eval()
    leader = TrapezoidLeader(v_high=15.0, v_low=10.0, t_start=5.0, ramp_down=5.0, hold=5.0, ramp_up=5.0)
    pl = simulate_platoon(model, n_vehicles=3, duration=30.0, leader=leader, seed=0)
    assert pl.v.shape == (4, 151) and np.isfinite(pl.v).all()
