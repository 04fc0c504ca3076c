"""A closed-loop (free-running) term for MAP training: the mean model drives the recorded span itself.

The paper trains by the one-step likelihood with the recorded context fed in (teacher forcing). With a
smooth GP residual that likelihood is maximised by a nearly constant mean: conditioned on the recorded
past, the residual interpolates smooth accelerations better than any function of the gap and closing speed
does, so the network never needs to learn a response (measured on ``fhwa-hv``; see the README). In
closed loop nothing then keeps a follower behind its leader.

``objective = "closed_loop"`` (``[map]`` of the inference spec) adds, to the likelihood per observed step,
``rollout_weight`` times the free-running error of the mean alone: from starts every ``rollout_every``
seconds of each span (the model's state read off the recorded context before the start, as in simulation),
the mean model drives for ``rollout_horizon`` seconds behind the recorded leader with its own simulated
context ``(s, dv, v)`` as input and the residual at its unconditional mean, zero; the term is

.. math::

    \\frac{1}{|J|} \\sum_{j \\in J} \\left[ \\frac{(\\hat v_j - v_j)^2}{c_v^2} + \\frac{(\\hat s_j - s_j)^2}{c_s^2} \\right]

over every simulated step ``j`` of every start, with the scales ``c_v`` (``rollout_v_scale``, m/s) and
``c_s`` (``rollout_s_scale``, m). Gradients flow through the integration (the paper's Algorithm 1 state
update) into the mean's weights. The residual and noise parameters get no gradient from it: it changes
what the mean must explain, not the GP. This is a regulariser, not a likelihood: the fit is no longer the
posterior mode of the paper's model, and every output records which objective ran.
"""

from __future__ import annotations

import torch

from bayes_cf.model.batch import ModelBatch

__all__ = ["OBJECTIVES", "closed_loop_loss", "rollout_starts"]

#: ``"likelihood"``: the paper's teacher-forced one-step likelihood; ``"closed_loop"``: plus the free-running term.
OBJECTIVES = ("likelihood", "closed_loop")
#: Gaps fed to the mean are kept at least this (m): the IDM's desired-gap term is singular at zero.
MIN_GAP = 0.1


def rollout_starts(length: int, horizon: int, every: int) -> list[int]:
    """Span steps at which free-running rollouts of ``horizon`` steps start (empty if the span is shorter)."""
    if length < horizon + 1:
        return []
    return list(range(0, length - horizon, max(1, every)))


def closed_loop_loss(model, batch: ModelBatch, horizon: int, every: int, v_scale: float = 1.0,
                     s_scale: float = 2.0) -> torch.Tensor | None:
    """The free-running term of one batch (a scalar tensor), or ``None`` when no span is long enough.

    Parameters
    ----------
    model : CarFollowingModel
    batch : ModelBatch
        Its warm-up must be at least 1 step (the mean's state is read off the context before a start).
    horizon, every : int
        Steps of each rollout and between starts.
    v_scale, s_scale : float
        The speed (m/s) and gap (m) errors that count as one unit of loss.
    """
    starts = rollout_starts(batch.length, horizon, every)
    if not starts:
        return None
    W, dt = batch.warmup, batch.dt
    if W < 1:
        raise ValueError("the closed-loop objective needs a warm-up of at least one step")
    mean = model.mean
    ctx = batch.context                                      # (n, W + L, 3) float32
    dtype = batch.v.dtype
    s_rec, dv_rec = ctx[:, W:, 0].to(dtype), ctx[:, W:, 1].to(dtype)
    v_rec, p_rec = batch.v, batch.p
    rear = p_rec + s_rec                                     # the leader's rear, recorded
    v_lead = v_rec - dv_rec
    idx = torch.tensor(starts)
    state = mean.states_at(ctx, [W + k for k in starts])    # (K * n) rollouts, start-major

    def at(x, j):  # values at span step start + j for every rollout, start-major
        return x[:, idx + j].T.reshape(-1)

    p, v = at(p_rec, 0), at(v_rec, 0)
    s, dv = at(s_rec, 0), at(dv_rec, 0)
    err_v, err_s = [], []
    for j in range(1, horizon + 1):
        x = torch.stack([s.clamp_min(MIN_GAP), dv, v], -1).to(ctx.dtype)
        out, state = mean.step(x, state)
        a = out.a.to(dtype)
        v_new = v + a * dt
        p = p + 0.5 * (v + v_new) * dt
        v = v_new
        s = at(rear, j) - p
        dv = v - at(v_lead, j)
        err_v.append(v - at(v_rec, j))
        err_s.append(s - at(s_rec, j))
    ev, es = torch.stack(err_v), torch.stack(err_s)
    return (ev / v_scale).pow(2).mean() + (es / s_scale).pow(2).mean()
