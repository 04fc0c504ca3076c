"""MLP mean with a delay embedding of the context."""

from __future__ import annotations

import torch
from torch import nn

from bayes_cf.means.base import ContextScaler, MeanOutput, AccelScaleHeads

__all__ = ["MLPMean"]


class MLPMean(nn.Module):
    """An MLP on the last ``delay`` steps of ``(s, dv, v)``, with the same three heads as DeepAR.

    Parameters
    ----------
    delay : int
        Steps in the delay embedding (default 10 = 2 s at 5 Hz); needs a warm-up of ``delay - 1``.
    hidden, depth : int
        Width and number of SiLU hidden layers.
    dropout : float
        After each hidden layer (default 0; the paper gives dropout for DeepAR only).
    head_hidden : int
    gap_input : {"linear", "log"}
        The gap as input: standardised (the paper) or its log standardised (:class:`ContextScaler`).
    init_lengthscale, init_sigma : float
    """

    uses_scales = True

    def __init__(self, delay: int = 10, hidden: int = 64, depth: int = 2, dropout: float = 0.0,
                 head_hidden: int = 32, gap_input: str = "linear", init_lengthscale: float = 1.0,
                 init_sigma: float = 0.3):
        super().__init__()
        self.delay = int(delay)
        self.scaler = ContextScaler(gap_input)
        layers, width = [], 3 * self.delay
        for _ in range(depth):
            layers += [nn.Linear(width, hidden), nn.SiLU(), nn.Dropout(dropout)]
            width = hidden
        self.body = nn.Sequential(*layers)
        self.heads = AccelScaleHeads(width, head_hidden, init_lengthscale, init_sigma)

    @property
    def min_warmup(self) -> int:
        """The least warm-up :meth:`forward` accepts: ``delay - 1`` steps complete the first step's window."""
        return self.delay - 1

    def embed(self, context: torch.Tensor, warmup: int) -> torch.Tensor:
        """``(n, L, 3 * delay)``: for each span step, the flattened last ``delay`` context rows."""
        if warmup < self.delay - 1:
            raise ValueError(f"the delay embedding needs a warm-up of at least {self.delay - 1} steps")
        x = self.scaler(context)
        win = x.unfold(1, self.delay, 1)                 # (n, W + L - d + 1, 3, d)
        return win[:, warmup - self.delay + 1:].flatten(-2)

    def forward(self, context: torch.Tensor, warmup: int = 0) -> MeanOutput:
        a, l, s = self.heads(self.body(self.embed(context, warmup)))
        return MeanOutput(a, l, s)

    def prime(self, context: torch.Tensor):
        """Outputs at the steps of ``context`` ``(n, W, 3)`` that have a full delay window (the last
        ``W - delay + 1``), and the state for :meth:`step`: the last ``delay - 1`` raw context rows."""
        out = self.forward(context, self.delay - 1)
        return out, context[:, context.shape[1] - self.delay + 1:]

    def states_at(self, context: torch.Tensor, ends) -> torch.Tensor:
        """The state for :meth:`step` after ``context[:, :e]`` for each ``e`` of ``ends`` (each at least
        ``delay - 1``), stacked along the batch end-major: the ``delay - 1`` raw rows before ``e``."""
        d = self.delay - 1
        return torch.cat([context[:, e - d:e] for e in ends], 0)

    def step(self, x: torch.Tensor, state):
        """One step from the current context ``x`` ``(n, 3)`` and the previous ``delay - 1`` rows."""
        window = torch.cat([state, x.unsqueeze(1)], 1)
        out = self.forward(window, self.delay - 1)
        return MeanOutput(out.a[:, -1], out.l[:, -1], out.sigma[:, -1]), window[:, 1:]
