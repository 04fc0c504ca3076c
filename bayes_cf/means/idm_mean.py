"""The Intelligent Driver Model as a mean model."""

from __future__ import annotations

import torch
from gpytorch.constraints import Positive
from torch import nn

from bayes_cf.dynamics.idm import idm_acceleration
from bayes_cf.means.base import ContextScaler, MeanOutput, AccelScaleHeads

__all__ = ["IDMMean", "IDM_PARAMS"]

IDM_PARAMS = ("v0", "T", "s0", "a", "b")


class IDMMean(nn.Module):
    """``a = a_IDM(s, dv, v; v0, T, s0, a, b)`` with the free-road exponent ``delta`` (4, the spec's
    ``mean_options.delta``; :func:`bayes_cf.dynamics.idm_acceleration`).

    The five parameters are stored raw with a ``Positive`` constraint (``raw_v0`` ... and properties
    ``v0`` ...). With ``context_net=True`` (the Gibbs residual) a small network on the standardised
    context predicts the lengthscale and scale per step; otherwise the kernel uses its own parameters
    and ``l``, ``sigma`` are ``None``. :meth:`forward` takes ``params=`` to evaluate the IDM at given
    values (posterior draws, broadcasting over leading dimensions) instead of its own.

    Parameters
    ----------
    v0, T, s0, a, b : float
        Starting values (m/s, s, m, m/s^2, m/s^2).
    delta : float
        The free-road exponent, a constant of the model (not fitted).
    context_net : bool
    context_hidden : int
    init_lengthscale, init_sigma : float
    scales : str
        With ``context_net``: ``"network"`` (learned), or the name of a Gibbs truth of
        :data:`bayes_cf.dynamics.sources.GIBBS_FUNCTIONS`, whose fixed lengthscale and scale functions of the
        context are used instead (the oracle of a synthetic source; nothing is learned).
    """

    #: The parameters a spec can give priors or fix (``model.spec.priors``).
    IDM_NAMES = IDM_PARAMS
    #: The least warm-up :meth:`forward` accepts: the IDM reads the current context only.
    min_warmup = 0

    def __init__(self, v0=30.0, T=1.2, s0=2.0, a=1.0, b=1.5, delta: float = 4.0, context_net: bool = False,
                 context_hidden: int = 16, init_lengthscale: float = 1.0, init_sigma: float = 0.3,
                 scales: str = "network"):
        super().__init__()
        self.delta = float(delta)
        self.uses_scales = bool(context_net)
        self.scaler = ContextScaler()
        self.truth = None
        if context_net and scales != "network":
            from bayes_cf.dynamics.sources import truth_scales

            self.truth = truth_scales(scales)
            context_net = False
        for name, value in zip(IDM_PARAMS, (v0, T, s0, a, b)):
            self.register_parameter(f"raw_{name}", nn.Parameter(torch.zeros((), dtype=torch.float64)))
            self.register_constraint(f"raw_{name}", Positive())
            self.set_param(name, value)
        if context_net:
            self.context = nn.Sequential(nn.Linear(3, context_hidden), nn.SiLU())
            self.heads = AccelScaleHeads(context_hidden, context_hidden, init_lengthscale, init_sigma)

    def register_constraint(self, name: str, constraint) -> None:
        self._constraints = getattr(self, "_constraints", {})
        self._constraints[name] = constraint
        self.add_module(f"{name}_constraint", constraint)

    def set_param(self, name: str, value) -> None:
        c = self._constraints[f"raw_{name}"]
        raw = getattr(self, f"raw_{name}")
        with torch.no_grad():
            raw.copy_(c.inverse_transform(torch.as_tensor(float(value), dtype=raw.dtype)))

    def param(self, name: str) -> torch.Tensor:
        return self._constraints[f"raw_{name}"].transform(getattr(self, f"raw_{name}"))

    def params(self) -> dict:
        """The five IDM parameters as tensors."""
        return {n: self.param(n) for n in IDM_PARAMS}

    def idm(self, context: torch.Tensor, warmup: int = 0, params: dict | None = None) -> torch.Tensor:
        """The IDM's acceleration ``(n, L)`` (float64) over the span of ``context``, at ``params`` or its own."""
        x = context[:, warmup:].double()
        p = params if params is not None else self.params()
        return idm_acceleration(x[..., 0], x[..., 1], x[..., 2], *(p[n] for n in IDM_PARAMS), delta=self.delta)

    def forward(self, context: torch.Tensor, warmup: int = 0, params: dict | None = None) -> MeanOutput:
        a = self.idm(context, warmup, params)
        if not self.uses_scales:
            return MeanOutput(a, None, None)
        if self.truth is not None:
            x = context[:, warmup:].double()
            l_fn, s_fn = self.truth
            return MeanOutput(a, l_fn(x[..., 0], x[..., 1], x[..., 2]), s_fn(x[..., 0], x[..., 1], x[..., 2]))
        _, l, s = self.heads(self.context(self.scaler(context[:, warmup:])))
        return MeanOutput(a, l, s)

    def prime(self, context: torch.Tensor, params: dict | None = None):
        """Outputs at every step of ``context`` ``(n, W, 3)``; the IDM has no state."""
        return self.forward(context, 0, params), None

    def states_at(self, context: torch.Tensor, ends):
        """The IDM has no state (``None`` for every end)."""
        return None

    def step(self, x: torch.Tensor, state=None, params: dict | None = None):
        """One step from the current context ``(n, 3)``; stateless."""
        out = self.forward(x.unsqueeze(1), 0, params)
        return MeanOutput(out.a[:, 0], None if out.l is None else out.l[:, 0],
                          None if out.sigma is None else out.sigma[:, 0]), state
