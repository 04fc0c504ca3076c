"""DeepAR-style recurrent mean: one LSTM over the context, three heads per step."""

from __future__ import annotations

import torch
from torch import nn

from bayes_cf.means.base import AccelScaleHeads, ContextScaler, MeanOutput
from bayes_cf.specs import DROPOUT_AT

__all__ = ["DeepARMean", "DROPOUT_AT"]


class DeepARMean(nn.Module):
    """``h_t = LSTM(h_{t-1}, x_t)``; ``a_t, l_t, sigma_t`` from three SiLU heads on ``h_t``.

    The LSTM is unrolled once over a segment (warm-up context, then the likelihood span), and carried
    step by step in simulation with :meth:`step`, so training and simulation share one semantics.

    Parameters
    ----------
    hidden : int
        LSTM units (the paper: 64).
    layers : int
        LSTM layers (the paper: 1).
    dropout : float
        The dropout rate (the paper: 0.1), applied where ``dropout_at`` says.
    dropout_at : {"layers", "output"}
        ``"layers"``: between stacked LSTM layers, where DeepAR's reference implementation (GluonTS) applies
        its rate, so a one-layer LSTM trains without dropout. ``"output"``: also on ``h_t`` before the heads,
        which puts independent noise into every step's mean acceleration: a smooth residual cannot absorb it
        and the nugget is small, so under the one-step likelihood the mean head learns to ignore ``h_t``
        (a constant mean; see the documentation's results, *DeepAR's learning*).
    head_hidden : int
        Hidden units of each head.
    gap_input : {"linear", "log"}
        The gap as input: standardised (the paper) or its log standardised (:class:`ContextScaler`).
    init_lengthscale, init_sigma : float
        Starting values of the lengthscale (s) and scale (m/s^2) heads.
    """

    uses_scales = True
    #: The least warm-up :meth:`forward` accepts (the LSTM's state starts at zero, so any).
    min_warmup = 0

    def __init__(self, hidden: int = 64, layers: int = 1, dropout: float = 0.1, dropout_at: str = "layers",
                 head_hidden: int = 32, gap_input: str = "linear", init_lengthscale: float = 1.0,
                 init_sigma: float = 0.3):
        super().__init__()
        if dropout_at not in DROPOUT_AT:
            raise ValueError(f"dropout_at must be one of {', '.join(DROPOUT_AT)}, got {dropout_at!r}")
        self.scaler = ContextScaler(gap_input)
        self.lstm = nn.LSTM(3, hidden, layers, batch_first=True, dropout=dropout if layers > 1 else 0.0)
        self.drop = nn.Dropout(dropout) if dropout_at == "output" else nn.Identity()
        self.heads = AccelScaleHeads(hidden, head_hidden, init_lengthscale, init_sigma)

    def forward(self, context: torch.Tensor, warmup: int = 0) -> MeanOutput:
        """Outputs over the span: ``context`` is ``(n, warmup + L, 3)`` raw ``(s, dv, v)`` in SI units."""
        h, _ = self.lstm(self.scaler(context))
        a, l, s = self.heads(self.drop(h[:, warmup:]))
        return MeanOutput(a, l, s)

    def prime(self, context: torch.Tensor):
        """Teacher-forced outputs at every step of ``context`` ``(n, W, 3)`` and the state after it."""
        h, state = self.lstm(self.scaler(context))
        a, l, s = self.heads(self.drop(h))
        return MeanOutput(a, l, s), state

    def states_at(self, context: torch.Tensor, ends) -> tuple:
        """The LSTM state after reading ``context[:, :e]`` for each ``e`` of increasing ``ends``, stacked along
        the batch (end-major: all segments at ``ends[0]``, then at ``ends[1]``, ...), for :meth:`step`."""
        x = self.scaler(context)
        state, prev, hs, cs = None, 0, [], []
        for e in ends:
            _, state = self.lstm(x[:, prev:e], state) if e > prev else (None, state)
            hs.append(state[0])
            cs.append(state[1])
            prev = e
        return torch.cat(hs, 1), torch.cat(cs, 1)

    def step(self, x: torch.Tensor, state=None):
        """One step: ``x`` ``(n, 3)``; returns ``(a, l, sigma)`` each ``(n,)`` and the new state.

        The LSTM cell is written out (one fused matrix product per layer), the same function as
        ``nn.LSTM`` on a sequence of one step without its per-call overhead, which dominates when
        thousands of rollouts advance one step at a time.
        """
        inp = self.scaler(x)
        n = inp.shape[0]
        lstm = self.lstm
        if state is None:
            zeros = inp.new_zeros(lstm.num_layers, n, lstm.hidden_size)
            state = (zeros, zeros)
        h0, c0 = state
        hs, cs = [], []
        hid = lstm.hidden_size
        ones = inp.new_ones(n, 1)
        for k in range(lstm.num_layers):
            w_ih, w_hh = getattr(lstm, f"weight_ih_l{k}"), getattr(lstm, f"weight_hh_l{k}")
            bias = getattr(lstm, f"bias_ih_l{k}") + getattr(lstm, f"bias_hh_l{k}")
            # one product for the four gates with the bias as a column of the weights (no pass to broadcast
            # it), the gates reordered (i, f, o | g) so that one sigmoid and one tanh cover them
            W = torch.cat([w_ih, w_hh, bias[:, None]], 1)
            W = torch.cat([W[:2 * hid], W[3 * hid:], W[2 * hid:3 * hid]], 0)
            gates = torch.cat([inp, h0[k], ones], 1) @ W.T
            sig = torch.sigmoid(gates[:, :3 * hid])
            g = torch.tanh(gates[:, 3 * hid:])
            c = sig[:, hid:2 * hid] * c0[k] + sig[:, :hid] * g
            h = sig[:, 2 * hid:] * torch.tanh(c)
            hs.append(h)
            cs.append(c)
            inp = h if k == lstm.num_layers - 1 else nn.functional.dropout(h, lstm.dropout, self.training)
        a, l, s = self.heads(self.drop(inp))
        return MeanOutput(a, l, s), (torch.stack(hs), torch.stack(cs))
