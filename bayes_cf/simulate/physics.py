"""Closed-loop physics of a simulated follower: bounded acceleration, no passing through the leader, and
how far the simulation strays from the contexts a model was trained on.

A mean model plus a GP residual can ask for any acceleration and knows nothing of solid vehicles, so the
simulators apply three stated rules after the model has spoken:

1. **Bounded acceleration.** The applied acceleration is clipped to ``[a_min, a_max]``
   (:class:`PhysicalLimits`, default -9 m/s^2, about the braking limit of a car on a dry road, and
   +5 m/s^2, beyond a passenger car's traction-limited launch); each clipped step is counted.
2. **No passing through.** A follower whose integrated position would reach its leader's rear stops at a
   zero gap behind it, moving on at most at the leader's speed; the contact is an event, recorded with its
   time, vehicle and closing speed at impact, and counted as a collision. The residual window keeps the
   residual the model drew: contact changes the state, not the model. :func:`stop_behind` applies it to
   followers that each drive behind their own recorded leader (rollouts), :func:`stop_behind_chain` to a
   platoon, where a stopped vehicle can stop the one behind it.
3. **Speeds do not turn negative** (clipped at 0, the applied acceleration then ``-v / dt``), counted.

:func:`outside_training` measures the share of simulated contexts ``(s, dv, v)`` outside the central
98 % (the 1st to 99th percentile, per column) of the model's training contexts, which every fitted model
keeps (:class:`~bayes_cf.means.ContextScaler`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

__all__ = ["PhysicalLimits", "bound_acceleration", "outside_training", "stop_behind", "stop_behind_chain"]


@dataclass(frozen=True)
class PhysicalLimits:
    """Bounds on the applied acceleration (m/s^2)."""

    a_min: float = -9.0
    a_max: float = 5.0

    def __post_init__(self):
        if not (self.a_min < 0 < self.a_max):
            raise ValueError(f"need a_min < 0 < a_max, got a_min={self.a_min}, a_max={self.a_max}")

    def to_dict(self) -> dict:
        return asdict(self)


def bound_acceleration(a: torch.Tensor, limits: PhysicalLimits) -> tuple[torch.Tensor, torch.Tensor]:
    """``(clipped a, hit)``: the acceleration within the limits and where it was clipped."""
    clipped = a.clamp(limits.a_min, limits.a_max)
    return clipped, clipped != a


def stop_behind(p_new: torch.Tensor, v_new: torch.Tensor, rear: torch.Tensor, v_lead: torch.Tensor):
    """Stop a follower at a zero gap behind its leader's rear ``rear`` when it would reach it.

    Returns ``(p, v, contact, closing_speed)``: the position clamped at ``rear``, the speed at most the
    leader's there, where contact happened, and the closing speed ``v_new - v_lead`` it would have hit with
    (``None`` when nothing touched).
    """
    contact = p_new >= rear
    if not bool(contact.any()):  # the common case: nothing to do
        return p_new, v_new, contact, None
    closing = v_new - v_lead
    p = torch.where(contact, rear, p_new)
    v = torch.where(contact, torch.minimum(v_new, v_lead.clamp_min(0.0)), v_new)
    return p, v, contact, closing


def stop_behind_chain(p: np.ndarray, v: np.ndarray, p_leader: float, v_leader: float, length: float) -> np.ndarray:
    """Stop every vehicle of a platoon that would reach the vehicle ahead at a zero gap behind it, in place,
    front to back (a stopped vehicle can stop the one behind it); returns where contact happened.

    ``p``, ``v``: the followers' new positions and speeds, front first; ``p_leader``, ``v_leader``: the
    platoon leader's; every vehicle is ``length`` long. Positions: ``q_i = min(p_i, q_{i-1} - length)``,
    i.e. ``q_i + i length`` is the running minimum of ``p_j + j length`` with the leader as ``j = 0``; a
    follower counts as in contact when that moves it back by more than 1e-9 m (the offsets' round-off,
    about 1e-12 m, is not a contact), and then moves on at most at the speed of the vehicle ahead (not
    below 0), as in :func:`stop_behind`.
    """
    n = p.shape[0]
    offs = np.arange(1, n + 1) * length
    chain = np.minimum.accumulate(np.concatenate([[p_leader], p + offs]))[1:] - offs
    contact = chain < p - 1e-9
    if contact.any():
        p[:] = np.where(contact, chain, p)
        ahead = v_leader
        for i in range(n):  # speeds: a vehicle in contact is no faster than the one ahead of it
            if contact[i] and v[i] > ahead:
                v[i] = max(ahead, 0.0)
            ahead = v[i]
    return contact


def outside_training(x: torch.Tensor, quantiles: torch.Tensor | None) -> torch.Tensor:
    """``(n,)`` booleans: a context row ``(s, dv, v)`` lies outside the training data's 1st-99th percentile
    box in any column (all False when the model does not know its training range)."""
    if quantiles is None or not bool(torch.isfinite(quantiles).all()):
        return torch.zeros(x.shape[0], dtype=torch.bool)
    q = quantiles.to(x.dtype)
    lo, hi = q[0], q[-1]
    return ((x < lo) | (x > hi)).any(-1)
