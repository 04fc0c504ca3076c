"""A closed-loop (free-running) term for MAP training: the mean model drives the recorded span itself.

The paper trains by the one-step likelihood with the recorded context fed in (teacher forcing). With a
smooth GP residual that likelihood is maximised by a nearly constant mean: conditioned on the recorded
past, the residual interpolates smooth accelerations better than any function of the gap and closing speed
does, so the network need not learn a response (docs/results/demo.md). In closed loop nothing then keeps
a follower behind its leader.

``objective = "closed_loop"`` (``[map]`` of the inference spec) adds, to the likelihood per observed step,
``rollout_weight`` times the free-running error of the model: from starts every ``rollout_every`` seconds
of each span (the model's state read off the recorded context before the start, as in simulation), the
mean model drives for ``rollout_horizon`` seconds behind the recorded leader with its own simulated context
``(s, dv, v)`` as input, its acceleration perturbed by a draw of the residual (below); the term is

.. math::

    \\frac{1}{|J|} \\sum_{j \\in J} \\left[ \\frac{(\\hat v_j - v_j)^2}{c_v^2} + \\frac{(\\hat s_j - s_j)^2}{c_s^2} \\right]

over every simulated step ``j`` of every start, with the scales ``c_v`` (``rollout_v_scale``, m/s) and
``c_s`` (``rollout_s_scale``, m). Gradients flow through the integration (the paper's Algorithm 1 state
update) into the mean's weights. The residual and noise parameters get no gradient from it: it changes
what the mean must explain, not the GP. This is a regulariser, not a likelihood: the fit is no longer the
posterior mode of the paper's model, and every output records which objective ran.

``rollout_residual = "draws"`` (the default) drives each rollout with one draw of the residual added to the
mean's acceleration, the way a simulation drives the model: a path of the fitted GP over the
rollout's steps (unconditioned; the Gibbs residual's ``l(t)``, ``sigma(t)`` are those of the recorded span),
reparameterised as ``L z`` with fixed, detached factors. The term is then the expected error under the
residual's perturbations, which the mean can only lower by feeding back: braking when a draw has closed the
gap, speeding up when it has opened it, as a driver does. Without draws, a mean is never asked what to do
off the recorded path (the perturbations of disturbance injection in imitation learning). Training draws
come from the fit's seeded generator; validation uses the same draws every epoch (a fixed seed), so the
early-stopping criterion stays comparable between epochs. ``rollout_residual = "zero"`` holds the residual
at its unconditional mean, zero: the mean drives alone.

The networks drive the rollouts in training mode, dropout on (``rollout_dropout = true``, the default).
``rollout_dropout = false`` switches dropout off while they drive, as they drive a simulation after the
fit (evaluation mode switches dropout off, nothing else in these networks), so the term trains the
controller that will drive rather than a randomly perturbed one. A network trained without dropout
altogether is ``[mean_options] dropout = 0`` (what the choice did on synthetic truth:
docs/results/closed-loop-training.md).

Which epoch to keep is another question than what to train on. The squared error of single draws is
the squared bias plus the spread of the simulated paths, so a model that damps the residual's
perturbations lowers it even when its simulations are then too narrow. Early stopping therefore watches,
by default, :func:`rollout_crps`: the CRPS of the free-running speed and gap over several residual draws
per start, a proper score of the simulated distribution (``[map] selection = "crps"``, with
``selection_draws`` draws; ``"objective"`` watches the training term; the two compared:
docs/results/closed-loop-training.md).
"""

from __future__ import annotations

from contextlib import contextmanager

import torch

from bayes_cf import settings
from bayes_cf.linalg import psd_cholesky
from bayes_cf.means import MeanOutput
from bayes_cf.model.batch import ModelBatch

__all__ = ["OBJECTIVES", "ROLLOUT_RESIDUALS", "SELECTIONS", "closed_loop_loss", "residual_paths", "rollout_crps",
           "rollout_starts"]

#: ``"likelihood"``: the paper's teacher-forced one-step likelihood; ``"closed_loop"``: plus the free-running term.
OBJECTIVES = ("likelihood", "closed_loop")
#: What drives the rollouts of the free-running term besides the mean: ``"zero"`` (the residual at its
#: unconditional mean) or ``"draws"`` (one reparameterised draw of the fitted residual per rollout).
ROLLOUT_RESIDUALS = ("zero", "draws")
#: What early stopping watches under the closed-loop objective, besides the validation NLL: ``"crps"`` (the
#: CRPS of free-running speed and gap over several residual draws, :func:`rollout_crps`) or ``"objective"``
#: (the training term itself, :func:`closed_loop_loss`).
SELECTIONS = ("crps", "objective")
#: Gaps fed to the mean are kept at least this (m): the IDM's desired-gap term is singular at zero.
MIN_GAP = 0.1


def rollout_starts(length: int, horizon: int, every: int) -> list[int]:
    """Span steps at which free-running rollouts of ``horizon`` steps start (empty if the span is shorter)."""
    if length < horizon + 1:
        return []
    return list(range(0, length - horizon, max(1, every)))


def residual_paths(model, batch: ModelBatch, starts: list[int], horizon: int,
                   generator: torch.Generator | None = None, draws: int | None = None) -> torch.Tensor:
    """One draw of the fitted residual over span steps ``k .. k + horizon - 1`` for each start ``k`` and
    segment, ``(len(starts) * n, horizon)`` start-major, detached (no gradient reaches the GP); with
    ``draws``, that many such draws ``(draws, len(starts) * n, horizon)`` of one factorised covariance
    (the same numbers as ``draws`` calls one after another).

    The covariance is the residual's over the span's times; where the mean gives the residual its scales
    (Gibbs, or a network's heads) it uses the ``l(t)``, ``sigma(t)`` the mean gives on the recorded context.
    """
    with torch.no_grad():
        win = torch.tensor(starts)[:, None] + torch.arange(horizon)        # (K, H)

        def take(x):  # (n, L) -> (K * n, H), start-major
            return None if x is None else x[:, win].permute(1, 0, 2).reshape(-1, horizon)

        mo = None
        if model.mean.uses_scales:  # otherwise the residual's own scales: no pass of the mean needed
            out = model.mean_outputs(batch)
            mo = MeanOutput(take(out.a), take(out.l), take(out.sigma))
        gp = settings.gp_dtype.value()
        K = model.covariance(take(batch.t).to(gp), mo).to_dense().to(gp)
        scale = K.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(1e-12)   # a smooth kernel is near singular
        K = K + settings.simulation_jitter.value() * scale[:, None, None] * torch.eye(horizon, dtype=gp)
        L = psd_cholesky(K, "closed-loop residual covariance")

        def one():
            return (L @ torch.randn(K.shape[0], horizon, 1, generator=generator, dtype=gp))[..., 0]

        return one() if draws is None else torch.stack([one() for _ in range(draws)])


def _batch_starts(batch: ModelBatch, horizon: int, every: int) -> list[int]:
    """The rollout starts of a batch's spans (empty when they are too short); its warm-up must be at least
    one step, since a mean's state is read off the context before a start."""
    starts = rollout_starts(batch.length, horizon, every)
    if starts and batch.warmup < 1:
        raise ValueError("the closed-loop objective needs a warm-up of at least one step")
    return starts


@contextmanager
def _dropout(module: torch.nn.Module, on: bool):
    """Run the block with ``module`` in training mode (``on``) or evaluation mode, then restore every
    submodule's own mode."""
    modes = [(m, m.training) for m in module.modules()]
    module.train(on)
    try:
        yield
    finally:
        for m, mode in modes:
            m.training = mode


def closed_loop_loss(model, batch: ModelBatch, horizon: int, every: int, v_scale: float = 1.0,
                     s_scale: float = 2.0, residual: str = "zero",
                     generator: torch.Generator | None = None, dropout: bool = True) -> torch.Tensor | None:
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
    residual : str
        :data:`ROLLOUT_RESIDUALS`: ``"zero"``, or ``"draws"`` (one draw of the residual per rollout, from
        ``generator``; see the module).
    generator : torch.Generator, optional
    dropout : bool
        Keep the networks' dropout on while they drive (in training mode, the default); ``False`` drives
        them in evaluation mode (see the module).
    """
    if residual not in ROLLOUT_RESIDUALS:
        raise ValueError(f"residual must be one of {', '.join(ROLLOUT_RESIDUALS)}, got {residual!r}")
    starts = _batch_starts(batch, horizon, every)
    if not starts:
        return None
    with _dropout(model.mean, dropout and model.mean.training):
        return _free_run(model, batch, starts, horizon, v_scale, s_scale, residual, generator)


def _drive(model, batch, starts, horizon, draws):
    """Free-running paths from every start: simulated and recorded speeds and gaps, ``(horizon, K * n)`` each
    (steps by rollouts, start-major); ``draws`` ``(K * n, horizon)`` or ``None`` is added to the mean."""
    W, dt = batch.warmup, batch.dt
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
    sim_v, sim_s, rec_v, rec_s = [], [], [], []
    for j in range(1, horizon + 1):
        x = torch.stack([s.clamp_min(MIN_GAP), dv, v], -1).to(ctx.dtype)
        out, state = mean.step(x, state)
        a = out.a.to(dtype) if draws is None else out.a.to(dtype) + draws[:, j - 1]
        v_new = v + a * dt
        p = p + 0.5 * (v + v_new) * dt
        v = v_new
        s = at(rear, j) - p
        dv = v - at(v_lead, j)
        sim_v.append(v)
        sim_s.append(s)
        rec_v.append(at(v_rec, j))
        rec_s.append(at(s_rec, j))
    return torch.stack(sim_v), torch.stack(sim_s), torch.stack(rec_v), torch.stack(rec_s)


def _free_run(model, batch, starts, horizon, v_scale, s_scale, residual, generator) -> torch.Tensor:
    draws = (residual_paths(model, batch, starts, horizon, generator).to(batch.v.dtype)
             if residual == "draws" else None)
    v, s, v_rec, s_rec = _drive(model, batch, starts, horizon, draws)
    return ((v - v_rec) / v_scale).pow(2).mean() + ((s - s_rec) / s_scale).pow(2).mean()


def _fair_crps(samples: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """The unbiased (fair) CRPS of ``m`` samples ``(m, ...)`` against ``y`` ``(...)``, elementwise:
    ``mean |X_i - y| - sum_{i,j} |X_i - X_j| / (2 m (m - 1))``."""
    m = samples.shape[0]
    spread = (samples[:, None] - samples[None]).abs().sum((0, 1)) / (2 * m * (m - 1))
    return (samples - y).abs().mean(0) - spread


def rollout_crps(model, batch: ModelBatch, horizon: int, every: int, draws: int, v_scale: float = 1.0,
                 s_scale: float = 2.0, generator: torch.Generator | None = None) -> tuple[float, int] | None:
    """The CRPS of the free-running speed and gap, ``CRPS(v) / c_v + CRPS(s) / c_s``, summed over every
    simulated step of every start, and the number of those steps; ``None`` when no span is long enough.

    Each start is driven ``draws`` times, each with its own draw of the fitted residual (as the ``"draws"``
    term drives it), without gradients; the CRPS is the fair estimator of those samples. It is a proper
    score of the simulated distribution: unlike the squared error of single draws, which a model lowers by
    damping the residual's perturbations (the expected squared error is the squared bias plus the spread),
    it rewards a spread that matches the record. It is what early stopping watches under the closed-loop
    objective (``[map] selection = "crps"``; see :mod:`bayes_cf.fitting.map`).
    """
    if draws < 2:
        raise ValueError(f"the CRPS needs at least two draws per start, got {draws}")
    starts = _batch_starts(batch, horizon, every)
    if not starts:
        return None
    with torch.no_grad():  # one mean pass and one factorisation for all the draws
        paths = [_drive(model, batch, starts, horizon, d.to(batch.v.dtype))
                 for d in residual_paths(model, batch, starts, horizon, generator, draws=draws)]
        v = torch.stack([x[0] for x in paths])
        s = torch.stack([x[1] for x in paths])
        v_rec, s_rec = paths[0][2], paths[0][3]
        score = _fair_crps(v, v_rec) / v_scale + _fair_crps(s, s_rec) / s_scale
    return float(score.sum()), score.numel()
