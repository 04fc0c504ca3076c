"""What the mean models share: standardised context, positive heads, and their output."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn

from bayes_cf.specs import GAP_INPUTS

__all__ = ["MeanOutput", "ContextScaler", "GAP_INPUTS", "LOG_GAP_FLOOR", "AccelScaleHeads", "QUANTILE_LEVELS",
           "inverse_softplus", "L_MIN", "SIGMA_MIN"]

#: Floors added after the softplus of the lengthscale (s) and scale (m/s^2) heads, so that a kernel
#: matrix never degenerates numerically; both are far below the values the data support.
L_MIN = 0.05
SIGMA_MIN = 1e-3


class MeanOutput(NamedTuple):
    """Per-step outputs of a mean model over the likelihood span, each ``(n, L)``.

    ``a``: mean acceleration (m/s^2); ``l``: lengthscale (s) and ``sigma``: residual scale (m/s^2), or
    ``None`` when the kernel uses its own parameters (the IDM with a stationary residual).
    """

    a: torch.Tensor
    l: torch.Tensor | None
    sigma: torch.Tensor | None


def inverse_softplus(y: float) -> float:
    return y + math.log(-math.expm1(-y))


#: Levels of the training contexts' quantiles a fitted model keeps (its range, and where simulations
#: leave it).
QUANTILE_LEVELS = (0.01, 0.1, 0.5, 0.9, 0.99)


#: Gaps below this (m) enter the log-gap input as this.
LOG_GAP_FLOOR = 0.1


class ContextScaler(nn.Module):
    """Standardises ``(s, dv, v)`` with statistics of the training split (saved as buffers), and keeps the
    training contexts' quantiles at :data:`QUANTILE_LEVELS` (``quantiles``, ``(5, 3)``; NaN until fitted).

    With ``gap_input = "log"`` the first input is ``log(max(s, 0.1 m))`` before standardising: a network's
    response to the gap is then as easy to express at a few metres, where the IDM's braking grows like
    ``1 / s^2``, as at a hundred (the quantiles stay those of the raw gap)."""

    def __init__(self, gap_input: str = "linear"):
        super().__init__()
        if gap_input not in GAP_INPUTS:
            raise ValueError(f"gap_input must be one of {', '.join(GAP_INPUTS)}, got {gap_input!r}")
        self.log_gap = gap_input == "log"
        self.register_buffer("loc", torch.zeros(3))
        self.register_buffer("scale", torch.ones(3))
        self.register_buffer("quantiles", torch.full((len(QUANTILE_LEVELS), 3), float("nan")))

    def features(self, context: torch.Tensor) -> torch.Tensor:
        """The inputs before standardising: ``context`` ``(..., 3)``, the gap replaced by its log if asked."""
        if not self.log_gap:
            return context
        return torch.cat([context[..., :1].clamp_min(LOG_GAP_FLOOR).log(), context[..., 1:]], -1)

    def fit(self, context: torch.Tensor) -> "ContextScaler":
        """Set the statistics from rows ``(..., 3)`` of training context."""
        flat = context.reshape(-1, 3).double()
        x = self.features(flat)
        self.loc.copy_(x.mean(0))
        self.scale.copy_(x.std(0).clamp_min(1e-6))
        levels = torch.tensor(QUANTILE_LEVELS, dtype=flat.dtype)
        self.quantiles.copy_(torch.quantile(flat[:: max(1, flat.shape[0] // 200_000)], levels, dim=0))
        return self

    def forward(self, context: torch.Tensor) -> torch.Tensor:
        return (self.features(context) - self.loc.to(context)) / self.scale.to(context)


class AccelScaleHeads(nn.Module):
    """The heads of a neural mean: the mean acceleration, and the residual's lengthscale and scale (positive,
    by a softplus), three feed-forward heads with SiLU.

    .. math::

        a = F_\\mu(h), \\quad \\ell = \\mathrm{softplus}(F_\\ell(h)) + \\ell_{min}, \\quad
        \\sigma = \\mathrm{softplus}(F_\\sigma(h)) + \\sigma_{min}

    The heads are evaluated together (one hidden layer of ``3 * head_hidden`` units with a
    block-diagonal output), which is the same function as three separate heads.
    """

    def __init__(self, width: int, head_hidden: int = 32, init_lengthscale: float = 1.0, init_sigma: float = 0.3):
        super().__init__()
        self.head_hidden = head_hidden
        self.hidden = nn.Linear(width, 3 * head_hidden)
        self.out = nn.Parameter(torch.zeros(3, head_hidden))
        nn.init.normal_(self.out, std=1.0 / math.sqrt(head_hidden) * 0.1)
        self.bias = nn.Parameter(torch.tensor([0.0, inverse_softplus(init_lengthscale - L_MIN),
                                               inverse_softplus(init_sigma - SIGMA_MIN)]))

    def forward(self, h: torch.Tensor):
        z = nn.functional.silu(self.hidden(h)).unflatten(-1, (3, self.head_hidden))
        y = (z * self.out).sum(-1) + self.bias
        a = y[..., 0]
        l = nn.functional.softplus(y[..., 1]) + L_MIN
        s = nn.functional.softplus(y[..., 2]) + SIGMA_MIN
        return a, l, s
