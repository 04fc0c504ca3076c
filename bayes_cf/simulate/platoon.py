"""A platoon of simulated followers behind a leader with a trapezoidal speed manoeuvre (the paper's Fig. 3).

Vehicle 0 follows the speed profile of :class:`TrapezoidLeader`; vehicle ``i >= 1`` follows vehicle
``i - 1``, driven by a fitted model with its own residual draw: at every step each follower's mean model
sees its own gap, closing speed and speed, its residual is drawn from the GP conditioned on its last
``H`` residuals (:class:`~bayes_cf.likelihoods.SlidingConditioner`), and all vehicles are integrated
together with :func:`~bayes_cf.dynamics.integrate_step`. Followers start at the leader's speed at the
model's own equilibrium gap (the gap at which its mean acceleration is closest to zero at that speed,
found on a grid; the IDM's closed form for the IDM). With ``conditioning="exact"`` (the default) their
residuals start with no history (a draw of the stationary process); with ``"paper"`` from a history of
zeros observed with the nugget.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import torch

from bayes_cf import settings
from bayes_cf.likelihoods import SlidingConditioner, unobserved_variance
from bayes_cf.means import MeanOutput, priming_steps
from bayes_cf.simulate.physics import PhysicalLimits, outside_training, stop_behind_chain
from bayes_cf.simulate.rollout import GAP_FLOOR, advance, history_from_output

__all__ = ["Platoon", "TrapezoidLeader", "default_leader", "simulate_platoon"]

#: Time-to-collision (s) below which a follower counts as in a critical situation.
TTC_CRITICAL = 1.5


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


@dataclass(frozen=True)
class TrapezoidLeader:
    """Cruise at ``v_high``, slow down to ``v_low`` over ``ramp_down`` s from ``t_start``, hold ``hold`` s,
    speed up again over ``ramp_up`` s (smooth ramps), then cruise."""

    v_high: float = 15.0
    v_low: float = 5.0
    t_start: float = 200.0
    ramp_down: float = 20.0
    hold: float = 60.0
    ramp_up: float = 40.0

    def speed(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)
        down = _smoothstep((t - self.t_start) / self.ramp_down)
        up = _smoothstep((t - self.t_start - self.ramp_down - self.hold) / self.ramp_up)
        return self.v_high - (self.v_high - self.v_low) * (down - up)


def default_leader(model, duration: float = 1000.0) -> TrapezoidLeader:
    """A trapezoidal leader inside the speeds the model was trained on.

    It cruises at the 90th percentile of the training split's follower speeds and slows to the 10th
    (at least 1 m/s), so that the platoon asks the model about speeds it has seen; its phases are the
    paper's (start at 200 s, 20 s down, 60 s hold, 40 s up), shrunk for runs shorter than 1,000 s so that
    the manoeuvre ends well before the run does. A model that does not know its training range gets
    :class:`TrapezoidLeader`'s defaults (15 and 5 m/s).
    """
    d = float(duration)
    phases = dict(t_start=min(200.0, 0.25 * d), ramp_down=min(20.0, 0.05 * d), hold=min(60.0, 0.15 * d),
                  ramp_up=min(40.0, 0.1 * d))
    q = getattr(model.mean.scaler, "quantiles", None)
    if q is None or not bool(torch.isfinite(q).all()):
        return TrapezoidLeader(**phases)
    v_low, v_high = float(q[1, 2]), float(q[3, 2])
    v_low = max(v_low, 1.0)
    if v_high < v_low + 1.0:
        v_high = v_low + 1.0
    return TrapezoidLeader(v_high=round(v_high, 2), v_low=round(v_low, 2), **phases)


@dataclass
class Platoon:
    """Trajectories of the platoon; row ``i`` is vehicle ``i`` (0 the leader), column ``k`` time ``t[k]``."""

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    vehicle_length: float
    leader: TrapezoidLeader
    collided: np.ndarray
    speed_clipped: np.ndarray
    events: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=["t", "vehicle", "closing_speed"]))
    info: dict = field(default_factory=dict)

    def safety(self) -> dict:
        """Collisions (contact events), vehicles that collided, the minimum gap, the share of follower-time
        with a time-to-collision under 1.5 s, and the speed amplification of the last follower."""
        gap, dv = self.gap, self.closing_speed
        with np.errstate(divide="ignore", invalid="ignore"):
            ttc = np.where(dv > 0, gap / dv, np.inf)
        ss = self.string_stability()
        return {"collisions": int(len(self.events)), "vehicles_collided": int(np.asarray(self.collided).sum()),
                "min_gap": float(gap.min()), "share_ttc_under_1_5s": float((ttc < TTC_CRITICAL).mean()),
                "last_vehicle_amplification": float(ss["amplification"].iloc[-1])}

    @property
    def gap(self) -> np.ndarray:
        """``(N, K)`` gaps of the followers (row ``i`` is vehicle ``i + 1``)."""
        return self.p[:-1] - self.vehicle_length - self.p[1:]

    @property
    def closing_speed(self) -> np.ndarray:
        """``(N, K)`` closing speeds ``v_follower - v_leader`` (positive when approaching)."""
        return self.v[1:] - self.v[:-1]

    def string_stability(self) -> pd.DataFrame:
        """Speed-oscillation amplitude (max - min after the manoeuvre starts) against platoon position, and
        its ratio to the leader's; a ratio growing along the platoon means string instability."""
        after = self.t >= self.leader.t_start
        if not after.any():  # a run that ends before the manoeuvre: the whole run
            after = np.ones_like(after)
        amp = self.v[:, after].max(1) - self.v[:, after].min(1)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = amp / amp[0] if amp[0] > 0 else np.full_like(amp, np.nan)
        return pd.DataFrame({"vehicle": np.arange(len(amp)), "speed_amplitude": amp,
                             "amplification": ratio, "speed_std": self.v[:, after].std(1)})

    def time_space(self, every: int = 5) -> pd.DataFrame:
        """Long table ``vehicle, t, p, v`` (every ``every``-th step) for a time-space diagram."""
        k = np.arange(0, len(self.t), every)
        n = self.p.shape[0]
        return pd.DataFrame({"vehicle": np.repeat(np.arange(n), len(k)), "t": np.tile(self.t[k], n),
                             "p": self.p[:, k].ravel(), "v": self.v[:, k].ravel()})


def _equilibrium_gap(model, v: float, warm: int) -> float:
    """The gap at which the model's mean acceleration at speed ``v`` and ``dv = 0`` is closest to 0."""
    spec = model.spec
    if spec.mean == "idm":
        from bayes_cf.dynamics.idm import equilibrium_gap

        prm = {k: float(x) for k, x in model.mean.params().items()}
        if v < prm["v0"]:
            return float(equilibrium_gap(v, prm["v0"], prm["T"], prm["s0"]))
    gaps = torch.linspace(2.0, 120.0, 240)
    ctx = torch.stack([gaps, torch.zeros_like(gaps), torch.full_like(gaps, v)], -1)[:, None].expand(-1, warm, 3)
    out, _ = model.mean.prime(ctx.float().contiguous())
    return float(gaps[out.a[:, -1].abs().argmin()])


def simulate_platoon(model, n_vehicles: int = 100, duration: float = 1000.0, leader: TrapezoidLeader | None = None,
                     vehicle_length: float = 5.0, history: int | None = None, seed: int = 0,
                     conditioning: str = "exact", limits: PhysicalLimits | None = None) -> Platoon:
    """Simulate ``n_vehicles`` followers behind a trapezoidal leader for ``duration`` seconds.

    Parameters
    ----------
    model : CarFollowingModel
        A fitted model; every follower uses it with its own residual draws.
    n_vehicles : int
        Followers (the paper: 100).
    duration : float
        Seconds (the paper: 1,000), at the model's step.
    leader : TrapezoidLeader, optional
        Default :func:`default_leader`: inside the speeds the model was trained on.
    vehicle_length : float
        Length of every vehicle (m).
    history : int, optional
        Residual history in steps (default from the kernel's lengthscale).
    seed : int
    conditioning : {"exact", "paper"}
        How the residual window treats simulated residuals (see :func:`~bayes_cf.simulate.simulate_rollouts`).
    limits : PhysicalLimits, optional
        Bounds on the applied acceleration (default -9 and +5 m/s^2). A follower that would reach the
        vehicle ahead stops at a zero gap behind it, moving on at most at its speed; each contact is an
        event (``Platoon.events``: time, vehicle, closing speed).
    """
    leader = leader or default_leader(model, duration)
    limits = limits or PhysicalLimits()
    model.eval()
    gp = settings.gp_dtype.value()
    dt, N = model.dt, int(n_vehicles)
    K = int(round(duration / dt))
    t = np.arange(K + 1) * dt
    warm = priming_steps(model.mean, model.spec.segments.warmup)  # a delay embedding: one full window
    with torch.no_grad():
        v_start = float(leader.speed(0.0))
        s_eq = _equilibrium_gap(model, v_start, warm)
        ctx = torch.tensor([s_eq, 0.0, v_start], dtype=torch.float32).expand(N, warm, 3).contiguous()
        out_h, state = model.mean.prime(ctx)
        if history is None:
            history = history_from_output(model, out_h)
        H = int(history)
        cond = _start_conditioner(model, out_h, N, H, conditioning)
        z = torch.randn(K, N, generator=torch.Generator().manual_seed(int(seed)), dtype=gp)
        P = np.empty((N + 1, K + 1))
        V, A = np.empty_like(P), np.zeros_like(P)
        V[0] = leader.speed(t)
        P[0] = np.concatenate([[0.0], np.cumsum(0.5 * (V[0, 1:] + V[0, :-1]) * dt)])
        A[0, :-1] = np.diff(V[0]) / dt
        P[1:, 0] = P[0, 0] - np.arange(1, N + 1) * (s_eq + vehicle_length)
        V[1:, 0] = v_start
        run = _drive(model, cond, state, z, P, V, A, vehicle_length, limits)
    q = getattr(model.mean.scaler, "quantiles", None)
    pl = Platoon(t=t, p=P, v=V, a=A, vehicle_length=vehicle_length, leader=leader, collided=run["collided"],
                 speed_clipped=run["clipped"], events=run["events"],
                 info={"model": model.spec.name, "history": H, "initial_gap": s_eq, "seed": int(seed),
                       "conditioning": conditioning, "limits": limits.to_dict(),
                       "speed_clipped_steps": int(run["clipped"].sum()), "bound_hits": run["bound_hits"],
                       "outside_training_share": run["outside"] / (N * K)
                       if q is not None and bool(torch.isfinite(q).all()) else None,
                       "leader_speeds": [leader.v_low, leader.v_high]})
    pl.info.update(pl.safety())
    return pl


def _start_conditioner(model, out_h: MeanOutput, N: int, H: int, conditioning: str) -> SlidingConditioner:
    """The residual's window of ``H`` steps before the start: zeros that carry no information (``exact``), at
    the scales of the equilibrium the platoon starts from.

    The window's inverse is refactored from scratch every ``H`` pushes. Its rank-one updates drift: the
    window is ill-conditioned (a smooth kernel with near-noise-free simulated slots, condition numbers of
    1e7 to 1e8), and over the thousands of steps of a platoon the round-off grew to a relative error of 14 %
    after 1,500 steps and to a NaN acceleration after 3,600 (an MLP + Gibbs platoon of the demo); refactored
    every ``H`` steps it stays under 1e-4, as over a rollout's 50 steps without a refactor (5e-5), at the
    cost of one factorisation per ``H`` steps."""
    gp = settings.gp_dtype.value()
    residual = model.residual
    t_hist = (torch.arange(-H, 0, dtype=gp) * model.dt)[None]
    window = None
    if out_h.l is not None:
        window = MeanOutput(out_h.a[:, -1:].expand(N, H), out_h.l[:, -1:].to(gp).expand(N, H),
                            out_h.sigma[:, -1:].to(gp).expand(N, H))
    X = residual.inputs(t_hist, window)
    kp = residual.hyper(window)
    hist_var = None
    if conditioning == "exact":  # no recorded history: the window's initial slots carry no information
        hist_var = unobserved_variance(residual.forward(X, X, diag=True, **kp))
    return SlidingConditioner(residual, X, torch.zeros(N, H, dtype=gp), model.sigma_0.to(gp), refresh=H,
                              conditioning=conditioning, history_var=hist_var, **kp)


def _drive(model, cond, state, z, P, V, A, vehicle_length: float, limits: PhysicalLimits) -> dict:
    """Every follower step by step behind the one ahead (row 0 of ``P, V, A`` is the leader), filling the
    rows in place; a follower that would reach the vehicle ahead stops behind it (a contact event)."""
    gp = settings.gp_dtype.value()
    dt = model.dt
    N, K = P.shape[0] - 1, P.shape[1] - 1
    p = torch.tensor(P[1:, 0], dtype=gp)
    v = torch.tensor(V[1:, 0], dtype=gp)
    collided = np.zeros(N, dtype=bool)
    in_contact = np.zeros(N, dtype=bool)
    clipped = torch.zeros(N, dtype=torch.int32)
    hits = torch.zeros(N, dtype=torch.int32)
    outside = 0
    events = []
    q = getattr(model.mean.scaler, "quantiles", None)
    for k in range(K):
        p_lead = torch.cat([torch.tensor([P[0, k]], dtype=gp), p[:-1]])
        v_lead = torch.cat([torch.tensor([V[0, k]], dtype=gp), v[:-1]])
        s = p_lead - vehicle_length - p
        x = torch.stack([s.clamp_min(GAP_FLOOR), v - v_lead, v], -1)
        outside += int(outside_training(x, q).sum())
        v_old = v
        a, p, v, neg, state, _, hit = advance(model, cond, state, x, k * dt, z[k], p, v, limits=limits)
        clipped += neg.to(torch.int32)
        hits += hit.to(torch.int32)
        pn, vn, an = p.numpy().copy(), v.numpy().copy(), a.numpy().copy()
        contact = stop_behind_chain(pn, vn, P[0, k + 1], V[0, k + 1], vehicle_length)
        if contact.any():
            an[contact] = (vn[contact] - v_old.numpy()[contact]) / dt
            lead_v = np.concatenate([[V[0, k + 1]], vn[:-1]])
            for i in np.flatnonzero(contact & ~in_contact):  # a new contact: an event
                events.append((float((k + 1) * dt), int(i + 1), float(v.numpy()[i] - lead_v[i])))
            collided |= contact
            p, v = torch.from_numpy(pn), torch.from_numpy(vn)
        in_contact = contact
        P[1:, k + 1], V[1:, k + 1], A[1:, k] = pn, vn, an
    return {"collided": collided, "clipped": clipped.numpy(), "bound_hits": int(hits.sum()), "outside": outside,
            "events": pd.DataFrame(events, columns=["t", "vehicle", "closing_speed"])}
