"""Residuals as objects: what the model, the simulator and the figures ask of a GP residual.

A :class:`GPResidual` owns its GPyTorch kernel and answers, for every caller, the questions that used to
be string tests on ``spec.residual``:

- :meth:`~GPResidual.inputs`: the kernel's input rows over span times ``t``, from the mean model's output
  (``[t]`` for a stationary kernel, ``[t, l(t), sigma(t)]`` for Gibbs);
- :meth:`~GPResidual.hyper`: the per-segment scales a call uses when they do not come from the kernel's own
  parameters (sampled values, or the batch means of a network's ``l`` and ``sigma``: the paper's rule for a
  stationary kernel fed by a network, written here once);
- :meth:`~GPResidual.forward`: the dense covariance between input rows;
- :meth:`~GPResidual.covariance`: the covariance over span times for the likelihood, as a
  ``DiagLinearOperator`` when the residual is :attr:`~GPResidual.diagonal` (white noise), so that
  the likelihood takes the cheap diagonal path on its own;
- :attr:`~GPResidual.context_scales`: whether the mean model must predict ``l(t)`` and ``sigma(t)``;
- :meth:`~GPResidual.typical_lengthscale`: the lengthscale that sizes a simulation's history window.

A new kernel is one class in one file, registered by name with :func:`register_residual`; a model spec then
names it (``residual = "<name>"``). A stationary one only says which GPyTorch correlation kernel it is
(:meth:`StationaryResidual.base_kernel`); the scale is GPyTorch's ``ScaleKernel`` around it.
"""

from __future__ import annotations

from typing import ClassVar

import torch
from gpytorch.constraints import Positive
from gpytorch.kernels import ScaleKernel
from gpytorch.utils.transforms import inv_softplus
from linear_operator import LinearOperator
from linear_operator.operators import DiagLinearOperator
from torch import nn

from bayes_cf import settings

__all__ = ["GPResidual", "RESIDUALS", "StationaryResidual", "make_residual", "register_residual",
           "residual_class"]

#: Residual classes by the names model specs use (filled by :func:`register_residual`).
RESIDUALS: dict[str, type] = {}


def register_residual(name: str):
    """Class decorator: make a :class:`GPResidual` subclass available to specs as ``residual = name``."""
    def deco(cls):
        if not issubclass(cls, GPResidual):
            raise TypeError(f"{cls.__name__} is not a GPResidual")
        cls.name = name
        RESIDUALS[name] = cls
        return cls
    return deco


def residual_class(name: str) -> type:
    """The registered residual class of ``name``."""
    try:
        return RESIDUALS[name]
    except KeyError:
        raise ValueError(f"unknown residual {name!r} (one of {', '.join(sorted(RESIDUALS))})") from None


def make_residual(name: str, lengthscale: float = 1.0, sigma: float = 0.3) -> GPResidual:
    """A residual by name, its own scales (where it has them) at ``lengthscale`` (s) and ``sigma`` (m/s^2)."""
    return residual_class(name)(lengthscale=lengthscale, sigma=sigma)


class GPResidual(nn.Module):
    """The residual ``delta ~ GP(0, k)`` over consecutive time steps; see the module docstring."""

    name: ClassVar[str] = ""
    #: ``K = sigma^2 I``: no temporal correlation (the likelihood then needs no ``T x T`` matrix).
    diagonal: ClassVar[bool] = False
    #: The kernel reads a lengthscale and a scale per time step, predicted from the driving context.
    context_scales: ClassVar[bool] = False
    #: The own scales a Bayesian fit samples (with the priors of the same names).
    sampled_scales: ClassVar[tuple] = ()

    def inputs(self, t: torch.Tensor, out=None) -> torch.Tensor:
        """Input rows ``(..., L, d)`` over times ``t`` ``(..., L)``; ``out`` is the mean's output there."""
        return t.unsqueeze(-1)

    def hyper(self, out=None, given: dict | None = None) -> dict:
        """Per-segment scales for :meth:`forward` (empty: the kernel's own parameters)."""
        return {}

    def forward(self, x1: torch.Tensor, x2: torch.Tensor | None = None, diag: bool = False, **hyper) -> torch.Tensor:
        raise NotImplementedError  # pragma: no cover - abstract

    def covariance(self, t: torch.Tensor, out=None, given: dict | None = None):
        """The residual covariance over span times ``t`` ``(n, L)``, for the likelihood."""
        x = self.inputs(t, out)
        if self.diagonal:  # the variances alone: no T x T matrix is built
            return DiagLinearOperator(self.forward(x, x, diag=True, **self.hyper(out, given)))
        return self.forward(x, x, **self.hyper(out, given))

    @property
    def lengthscale(self) -> torch.Tensor | None:
        """The own lengthscale (s), or ``None`` where the residual has none."""
        return None

    @property
    def sigma(self) -> torch.Tensor | None:
        """The own scale (m/s^2), or ``None`` where the residual has none."""
        return None

    def typical_lengthscale(self, out=None, given: dict | None = None) -> float | None:
        """The lengthscale (s) that sizes a history window; ``None`` for a residual without memory."""
        if self.diagonal:
            return None
        if given and "lengthscale" in given:
            return float(torch.as_tensor(given["lengthscale"], dtype=torch.float64).mean())
        if out is not None and out.l is not None:
            return float(out.l.double().mean())
        own = self.lengthscale
        return None if own is None else float(own.detach().mean())

    def own_scales(self) -> dict:
        """The own parameters in physical units, for ``fit.json`` (empty where there are none)."""
        out = {}
        if self.lengthscale is not None:
            out["lengthscale"] = float(self.lengthscale.detach().reshape(-1)[0])
        if self.sigma is not None:
            out["sigma"] = float(self.sigma.detach().reshape(-1)[0])
        return out


def _softplus_squared(x: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.softplus(x) ** 2


def _inv_softplus_sqrt(y: torch.Tensor) -> torch.Tensor:
    return inv_softplus(y.sqrt())


def sigma_outputscale_constraint() -> Positive:
    """``outputscale = softplus(raw)^2``: the raw parameter is ``sigma``'s softplus pre-image, so an optimiser
    moves ``sigma`` (m/s^2), the scale the specs, priors and reports speak of, as it moves the lengthscale."""
    return Positive(transform=_softplus_squared, inv_transform=_inv_softplus_sqrt)


class StationaryResidual(GPResidual):
    """``sigma^2 rho(|t - t'| / l)``: GPyTorch's ``ScaleKernel`` around a stationary correlation kernel.

    Its lengthscale ``l`` (s) and scale ``sigma`` (m/s^2) are the kernel's own parameters, unless a call
    passes per-segment values (``lengthscale=``, ``sigma=``; from :meth:`hyper`). Subclasses name the
    correlation kernel in :meth:`base_kernel`.

    Parameters
    ----------
    lengthscale, sigma : float
        Initial values of the own parameters.
    """

    sampled_scales = ("lengthscale", "sigma")

    def __init__(self, lengthscale: float = 1.0, sigma: float = 0.3):
        super().__init__()
        gp = settings.gp_dtype.value()
        self.kernel = self.make_kernel().to(gp)               # GP parameters live in the GP's dtype
        unit = self.base_kernel().to(gp)                      # the same correlation at lengthscale 1
        if unit.has_lengthscale:
            unit.lengthscale = 1.0
            unit.raw_lengthscale.requires_grad_(False)
        self.__dict__["_unit"] = unit  # not a submodule: no parameter of the model, nothing in its state
        if self.kernel.base_kernel.has_lengthscale:
            self.lengthscale = lengthscale
        self.sigma = sigma

    @staticmethod
    def base_kernel(**kwargs):  # pragma: no cover - abstract
        """A fresh GPyTorch correlation kernel (unit scale) of this residual."""
        raise NotImplementedError

    @classmethod
    def make_kernel(cls, base_kwargs: dict | None = None, **kwargs) -> ScaleKernel:
        """The GPyTorch kernel this residual owns: ``ScaleKernel(base_kernel())`` with ``sigma`` as its raw
        parameter (``kwargs`` go to the ``ScaleKernel``, ``base_kwargs`` to the correlation kernel)."""
        return ScaleKernel(cls.base_kernel(**(base_kwargs or {})), outputscale_constraint=sigma_outputscale_constraint(),
                           **kwargs)

    @property
    def lengthscale(self):
        base = self.kernel.base_kernel
        return base.lengthscale.reshape(()) if base.has_lengthscale else None

    @lengthscale.setter
    def lengthscale(self, value):
        base = self.kernel.base_kernel
        base.lengthscale = torch.as_tensor(value, dtype=base.raw_lengthscale.dtype)

    @property
    def sigma(self):
        return self.kernel.outputscale.sqrt().reshape(())

    @sigma.setter
    def sigma(self, value):
        value = torch.as_tensor(value, dtype=self.kernel.raw_outputscale.dtype)
        self.kernel.outputscale = value ** 2

    def freeze(self, name: str) -> None:
        """Hold an own scale (``"lengthscale"`` or ``"sigma"``) at its value: no optimiser moves it."""
        raw = self.kernel.raw_outputscale if name == "sigma" else self.kernel.base_kernel.raw_lengthscale
        raw.requires_grad_(False)

    def hyper(self, out=None, given: dict | None = None) -> dict:
        """Sampled scales ``given`` first, then the batch means of the network's ``l`` and ``sigma``."""
        if given:
            return {k: given[k] for k in ("lengthscale", "sigma") if k in given}
        if out is not None and out.l is not None:
            return {"lengthscale": out.l.mean(-1), "sigma": out.sigma.mean(-1)}
        return {}

    def forward(self, x1, x2=None, diag: bool = False, lengthscale=None, sigma=None) -> torch.Tensor:
        x2 = x1 if x2 is None else x2
        if diag and x2 is x1:  # k(x, x) = sigma^2 for a stationary kernel: no kernel call (a simulation step's)
            s = self.sigma if sigma is None else torch.as_tensor(sigma, dtype=x1.dtype)
            s2 = s.to(x1) ** 2
            return s2[..., None].expand(*torch.broadcast_shapes(s2.shape + (1,), x1.shape[:-1]))
        if lengthscale is None and sigma is None:
            K = self.kernel.forward(x1, x2, diag=diag)
            return K.to_dense() if isinstance(K, LinearOperator) else K
        like = x1
        ls = self.lengthscale if lengthscale is None else torch.as_tensor(lengthscale, dtype=like.dtype)
        s = self.sigma if sigma is None else torch.as_tensor(sigma, dtype=like.dtype)
        unit = self._unit
        if unit.has_lengthscale:
            ls = ls.to(like)[..., None, None]
            x1, x2 = x1 / ls, x2 / ls
        R = unit.forward(x1, x2, diag=diag)
        R = R.to_dense() if isinstance(R, LinearOperator) else R
        s2 = s.to(like) ** 2
        return s2[..., None] * R if diag else s2[..., None, None] * R
