"""Closed-loop physics: bounded acceleration, no passing through the leader, contact events, the training
range, and a platoon leader inside the model's training speeds."""

import numpy as np
import pandas as pd
import pytest
import torch

from bayes_cf.data import PairTable
from bayes_cf.model import CarFollowingModel
from bayes_cf.simulate import PhysicalLimits, TrapezoidLeader, default_leader, simulate_platoon, simulate_rollouts
from bayes_cf.simulate.physics import outside_training, stop_behind, stop_behind_chain
from bayes_cf.specs import ModelSpec

DT = 0.2


def _idm(v0=30.0, T=1.2, s0=2.0, a=1.0, b=1.5, residual="se", fit_rows=None):
    spec = ModelSpec.from_dict({"name": f"idm-{residual}", "mean": "idm", "residual": residual})
    m = CarFollowingModel(spec, DT)
    for k, x in dict(v0=v0, T=T, s0=s0, a=a, b=b).items():
        m.mean.set_param(k, x)
    if fit_rows is not None:
        m.mean.scaler.fit(torch.as_tensor(fit_rows))
    return m.eval()


def _emergency_stop_pair(v=20.0, gap=12.0, t_stop=14.0, steps=200):
    """A follower behind a leader that stops dead (from v to 0 in one step) at ``t_stop`` s."""
    t = np.arange(steps) * DT
    vl = np.where(t < t_stop, v, 0.0)
    pl = 500.0 + np.concatenate([[0.0], np.cumsum(0.5 * (vl[1:] + vl[:-1]) * DT)])
    al = np.gradient(vl, DT)
    p = pl - 4.5 - gap
    frame = pd.DataFrame({"pair_id": "stop", "t": t, "s": pl - 4.5 - p, "dv": v - vl, "v": np.full(steps, v),
                          "a": np.zeros(steps), "p": p, "p_leader": pl, "v_leader": vl, "a_leader": al,
                          "leader_length": 4.5})
    # the recorded follower is unphysical after the stop (it is only the history and the truth here)
    frame.loc[t >= t_stop, ["v", "dv", "p", "s"]] = frame.loc[t < t_stop, ["v", "dv", "p", "s"]].iloc[-1].to_numpy()
    frame["s"] = frame["p_leader"] - 4.5 - frame["p"]
    frame["dv"] = frame["v"] - frame["v_leader"]
    meta = pd.DataFrame({"source": "test", "recording": "r", "follower_id": "f", "leader_id": "l",
                         "vehicle_class": "car", "leader_class": "car"}, index=pd.Index(["stop"], name="pair_id"))
    return PairTable(frame, meta, DT, name="emergency-stop")


def test_rollouts_never_pass_through_the_leader_and_record_the_contact():
    table = _emergency_stop_pair()
    m = _idm(T=0.3, s0=0.5)                       # tailgating: it cannot stop in 12 m from 20 m/s at -9 m/s^2
    starts = pd.DataFrame({"pair_id": ["stop"], "k0": [65], "t0": [13.0]})
    ro = simulate_rollouts(m, table, samples=16, horizon=10.0, starts=starts, seed=0, observed="latent")
    assert (ro.sim["s"] >= -1e-9).all()             # never through the leader
    assert ro.collided.all()
    ev = ro.events
    assert (ev["contact_step"] >= 0).all() and (ev["contact_speed"] > 5.0).all()   # a real crash, and its speed
    assert (ev["bound_hits"] > 0).all()           # it braked at the limit before the contact
    s = ro.summary()
    assert s["collisions"] == 16 and s["collision_closing_speed_max"] > 5.0 and s["bound_hits"] > 0
    # at the limit, not beyond it, until the contact
    for i in range(16):
        k = ev["contact_step"][0, i]
        assert ro.sim["a"][0, i, :k].min() >= -9.0 - 1e-9
    # a gentler limit: the same scene, harder contacts
    soft = simulate_rollouts(m, table, samples=16, horizon=10.0, starts=starts, seed=0, observed="latent",
                             limits=PhysicalLimits(a_min=-4.0, a_max=2.0))
    assert soft.events["contact_speed"].mean() > ev["contact_speed"].mean()
    assert soft.info["limits"] == {"a_min": -4.0, "a_max": 2.0}


def test_a_careful_model_does_not_collide_with_a_stopping_leader():
    table = _emergency_stop_pair(gap=60.0)
    m = _idm(T=1.5, s0=2.0, b=2.0)
    starts = pd.DataFrame({"pair_id": ["stop"], "k0": [65], "t0": [13.0]})
    ro = simulate_rollouts(m, table, samples=8, horizon=10.0, starts=starts, seed=0, residual="off",
                           observed="latent")
    assert not ro.collided.any() and ro.summary()["collisions"] == 0
    assert (ro.sim["s"][..., -1] > 0.5).all() and (ro.sim["v"][..., -1] < 0.5).all()   # stopped behind


def test_stop_behind_clamps_each_follower_at_its_own_leader():
    p, v, contact, closing = stop_behind(torch.tensor([5.0, 9.0, 12.0]), torch.tensor([3.0, 4.0, 6.0]),
                                         torch.tensor([10.0, 10.0, 10.0]), torch.tensor([2.0, 5.0, -1.0]))
    assert contact.tolist() == [False, False, True]
    assert p.tolist() == [5.0, 9.0, 10.0] and v.tolist() == [3.0, 4.0, 0.0]   # no faster than the leader, not below 0
    assert closing.tolist() == [1.0, -1.0, 7.0]
    p0, v0 = torch.tensor([1.0]), torch.tensor([2.0])
    p, v, contact, closing = stop_behind(p0, v0, torch.tensor([3.0]), torch.tensor([1.0]))
    assert p is p0 and v is v0 and not contact.any() and closing is None      # nothing touched: untouched


def test_stop_behind_chain_stops_a_platoon_front_to_back():
    # leader at 100 m, vehicles 5 m long: the first follower overshoots, and pushes the second back too
    p = np.array([97.0, 91.0, 80.0])
    v = np.array([9.0, 8.0, 7.0])
    contact = stop_behind_chain(p, v, 100.0, 4.0, 5.0)
    assert contact.tolist() == [True, True, False]
    assert p.tolist() == [95.0, 90.0, 80.0] and v.tolist() == [4.0, 4.0, 7.0]
    # a follower in contact but slower than the vehicle ahead keeps its speed
    p, v = np.array([97.0]), np.array([2.0])
    assert stop_behind_chain(p, v, 100.0, 4.0, 5.0).tolist() == [True] and p.tolist() == [95.0] and v.tolist() == [2.0]
    # a leader's negative speed is read as 0
    p, v = np.array([99.0, 94.5]), np.array([0.5, 3.0])
    assert stop_behind_chain(p, v, 100.0, -0.2, 5.0).tolist() == [True, True]
    assert p.tolist() == [95.0, 90.0] and v.tolist() == [0.0, 0.0]
    # no contact: nothing moves (the offsets' round-off is not a contact)
    p, v = np.array([0.1 + 0.2, -7.3]), np.array([1.0, 1.0])
    assert not stop_behind_chain(p, v, 5.3 + 1e-12, 1.0, 5.0).any()
    assert p.tolist() == [0.1 + 0.2, -7.3]


def test_limits_are_validated():
    with pytest.raises(ValueError, match="a_min < 0 < a_max"):
        PhysicalLimits(a_min=1.0, a_max=2.0)


def test_platoon_followers_stop_behind_each_other_and_events_are_recorded():
    m = _idm(T=0.6, s0=1.0, a=3.0, b=6.0, residual="white")
    with torch.no_grad():
        m.residual.sigma = 0.05
    # a leader that brakes from 20 m/s to 0 in 2 s (10 m/s^2: beyond the -9 m/s^2 limit)
    leader = TrapezoidLeader(v_high=20.0, v_low=0.0, t_start=30.0, ramp_down=2.0, hold=20.0, ramp_up=20.0)
    pl = simulate_platoon(m, n_vehicles=12, duration=90.0, leader=leader, seed=0)
    assert (pl.gap >= -1e-9).all()                # nobody drives through anybody
    assert len(pl.events) > 0 and set(pl.events.columns) == {"t", "vehicle", "closing_speed"}
    assert pl.events["vehicle"].between(1, 12).all() and (pl.events["t"] >= 30.0).all()
    assert pl.collided.sum() == pl.events["vehicle"].nunique()
    safety = pl.safety()
    assert safety["collisions"] == len(pl.events) and safety["min_gap"] >= -1e-9
    assert 0 < safety["share_ttc_under_1_5s"] <= 1
    assert pl.info["bound_hits"] > 0 and pl.info["collisions"] == len(pl.events)
    # applied accelerations stay within the limits, except the steps a contact stopped a vehicle
    contact_steps = {(int(round(t / DT)) - 1, v) for t, v in zip(pl.events["t"], pl.events["vehicle"])}
    A = pl.a[1:, :-1]
    mask = np.ones_like(A, bool)
    for k, i in contact_steps:
        mask[i - 1, k] = False
    gap_next = pl.gap[:, 1:]
    mask &= gap_next > 1e-9                       # in contact (zero gap): moved with the vehicle ahead
    assert A[mask].min() >= -9.0 - 1e-9 and A[mask].max() <= 5.0 + 1e-9


def test_platoon_of_a_sane_model_has_no_collision():
    m = _idm()
    pl = simulate_platoon(m, n_vehicles=10, duration=300.0, seed=0,
                          leader=TrapezoidLeader(v_high=15.0, v_low=5.0, t_start=60.0, ramp_down=10.0, hold=30.0,
                                                 ramp_up=20.0))
    assert pl.safety()["collisions"] == 0 and pl.safety()["min_gap"] > 2.0


def test_training_range_and_the_default_leader():
    rng = np.random.default_rng(0)
    rows = np.column_stack([rng.uniform(5, 40, 5000), rng.normal(0, 1, 5000), rng.uniform(2, 11, 5000)])
    m = _idm(fit_rows=rows)
    q = m.mean.scaler.quantiles
    assert q.shape == (5, 3) and torch.isfinite(q).all()
    lead = default_leader(m, 1000.0)
    assert 2.0 <= lead.v_low < lead.v_high <= 11.0            # inside the training speeds
    assert lead.v_high == pytest.approx(float(q[3, 2]), abs=0.01) and lead.t_start == 200.0
    x = torch.tensor([[20.0, 0.0, 6.0], [20.0, 0.0, 25.0], [0.5, 0.0, 6.0]], dtype=torch.float64)
    assert outside_training(x, q).tolist() == [False, True, True]
    # an untrained model does not know its range: the documented defaults, and no out-of-range count
    fresh = _idm()
    assert default_leader(fresh, 1000.0).v_high == TrapezoidLeader().v_high
    assert not outside_training(x, fresh.mean.scaler.quantiles).any()
    pl = simulate_platoon(m, n_vehicles=3, duration=120.0, seed=0)
    assert pl.info["leader_speeds"] == [lead.v_low, lead.v_high] and 0 <= pl.info["outside_training_share"] <= 1


def test_a_state_without_the_training_range_does_not_load():
    """The training range is part of every saved model (``load_fitted`` turns this into a one-line error)."""
    m = _idm()
    state = {k: v for k, v in m.state_dict().items() if not k.endswith("quantiles")}
    with pytest.raises(RuntimeError, match="quantiles"):
        _idm().load_state_dict(state)



def test_a_platoon_refactors_its_residual_window():
    """The platoon's sliding window is refactored every ``H`` steps (its rank-one updates drift over
    thousands of steps: ``test_likelihoods.py::test_refreshing_keeps_a_long_sliding_window_exact``), and
    after a run it is still the window's own inverse."""
    import bayes_cf.simulate.platoon as platoon_module

    model = _idm(residual="gibbs")
    made = []
    start = platoon_module._start_conditioner
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(platoon_module, "_start_conditioner", lambda *a, **k: made.append(start(*a, **k)) or made[-1])
        pl = simulate_platoon(model, n_vehicles=4, duration=300.0, seed=1)
    cond = made[0]
    assert np.isfinite(pl.a).all() and cond.refresh == cond.H == pl.info["history"]
    assert cond.inverse_error() < 1e-3
