"""The IDM with a bounded network correction: a neural mean that cannot unlearn braking.

A DeepAR or MLP mean trained on a few hours of driving has never seen the small gaps a long platoon reaches,
and what it does there is an extrapolation of a network: in closed loop nothing keeps a follower behind its
leader (the demo's neural platoons collide). The IDM's interaction term grows as ``(s*/s)^2`` when the gap
closes, so an IDM brakes at any gap; this mean keeps that term and lets a network change the acceleration by
at most a stated bound,

.. math::

    a = a_{IDM}(s, \\Delta v, v; \\theta) + c \\tanh\\big(F_\\mu(h) / c\\big),

with ``h`` the MLP's hidden state on the delay embedding of ``(s, dv, v)`` (:class:`MLPMean`) and ``c`` the
spec's ``correction_bound`` (m/s^2). Near zero the correction is the network's output itself; it saturates
at ``+-c``. Wherever the IDM brakes harder than ``c`` (at small gaps, closing fast) the IDM decides; the
network can only shade the accelerations the data show. With the Gibbs residual the same network's other
two heads give ``l(t)`` and ``sigma(t)``.

The five IDM parameters are stored as :class:`IDMMean` stores them (``raw_v0`` ... with a ``Positive``
constraint), so a fit gives them the physical learning rate and no weight decay, and the spec's
``[priors]`` can fix them; the network's weights are under ``net``. MAP only: the Bayesian methods sample
the IDM alone.
"""

from __future__ import annotations

import torch

from bayes_cf.means.base import MeanOutput
from bayes_cf.means.idm_mean import IDMMean
from bayes_cf.means.mlp_mean import MLPMean

__all__ = ["HybridMean"]


class HybridMean(IDMMean):
    """``a = a_IDM + c tanh(F(h) / c)``: the IDM plus an MLP correction bounded by ``c`` (see the module).

    Parameters
    ----------
    v0, T, s0, a, b, delta : float
        The IDM's starting values and free-road exponent, as :class:`IDMMean`.
    delay, hidden, depth, dropout, head_hidden : int or float
        The correction network, as :class:`MLPMean` (it needs a warm-up of ``delay - 1`` steps).
    correction_bound : float
        ``c`` (m/s^2): the most the network can add to or take from the IDM's acceleration.
    context_net : bool
        Whether the residual takes ``l(t)``, ``sigma(t)`` from the network (the Gibbs residual).
    init_lengthscale, init_sigma : float
    """

    def __init__(self, v0=30.0, T=1.2, s0=2.0, a=1.0, b=1.5, delta: float = 4.0, delay: int = 10, hidden: int = 64,
                 depth: int = 2, dropout: float = 0.1, head_hidden: int = 32, correction_bound: float = 1.0,
                 context_net: bool = False, init_lengthscale: float = 1.0, init_sigma: float = 0.3):
        super().__init__(v0, T, s0, a, b, delta=delta, context_net=False)
        if not correction_bound > 0:
            raise ValueError(f"correction_bound must be positive, got {correction_bound}")
        self.uses_scales = bool(context_net)
        self.bound = float(correction_bound)
        self.net = MLPMean(delay, hidden, depth, dropout, head_hidden, init_lengthscale=init_lengthscale,
                           init_sigma=init_sigma)
        self.delay = self.net.delay
        del self.scaler
        self.scaler = self.net.scaler   # one set of training statistics (and range) for the whole mean

    @property
    def min_warmup(self) -> int:
        """The least warm-up :meth:`forward` accepts: the correction network's, ``delay - 1``."""
        return self.net.min_warmup

    def correction(self, context: torch.Tensor, warmup: int = 0):
        """The bounded correction ``c tanh(F / c)`` over the span ``(n, L)`` and the network's ``l``, ``sigma``."""
        f, l, s = self.net(context, warmup)
        return self.bound * torch.tanh(f.double() / self.bound), l, s

    def forward(self, context: torch.Tensor, warmup: int = 0, params: dict | None = None) -> MeanOutput:
        c, l, s = self.correction(context, warmup)
        if not self.uses_scales:
            l = s = None
        return MeanOutput(self.idm(context, warmup, params) + c, l, s)

    def prime(self, context: torch.Tensor, params: dict | None = None):
        """Outputs at the steps of ``context`` ``(n, W, 3)`` with a full delay window, and the state for
        :meth:`step` (the last ``delay - 1`` raw rows), as :meth:`MLPMean.prime`."""
        out = self.forward(context, self.delay - 1, params)
        return out, context[:, context.shape[1] - self.delay + 1:]

    def states_at(self, context: torch.Tensor, ends) -> torch.Tensor:
        return self.net.states_at(context, ends)

    def step(self, x: torch.Tensor, state, params: dict | None = None):
        """One step from the current context ``x`` ``(n, 3)`` and the previous ``delay - 1`` rows."""
        window = torch.cat([state, x.unsqueeze(1)], 1)
        out = self.forward(window, self.delay - 1, params)
        return MeanOutput(out.a[:, -1], None if out.l is None else out.l[:, -1],
                          None if out.sigma is None else out.sigma[:, -1]), window[:, 1:]
