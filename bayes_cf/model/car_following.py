"""The one Pyro model for every mean x residual x likelihood.

Sample sites (module constants, documented once):

- :data:`SITE_ACCEL` (``"a"``): the acceleration over each segment's span, ``(n, L)``, under the
  acceleration-only likelihood :class:`~bayes_cf.likelihoods.BatchGaussian`;
- :data:`SITE_STATES` (``"avp"``): acceleration, speed and position, ``(n, 3, L - 1)``, under the
  multi-state :class:`~bayes_cf.likelihoods.MultiStateGaussian`. The speed and position means are the
  one-step predictions ``v_NN(k+1) = v(k) + a_NN(k) dt`` and ``p_NN(k+1) = p(k) + v(k) dt + a_NN(k) dt^2/2``
  from the observed state, so that each state's residual is ``c_i delta_k`` plus its own noise, as the
  Kronecker covariance assumes; the last step of a span has no successor and is left out.

Both sit inside the plate :data:`PLATE` (``"segments"``). ``model(batch, obs=None)`` with ``obs=None``
samples (the predictive); with observations it scores them.
"""

from __future__ import annotations

import pyro
import torch
from gpytorch.constraints import Positive
from torch import nn

from bayes_cf import settings
from bayes_cf.kernels import make_residual, residual_class
from bayes_cf.likelihoods import BatchGaussian, MultiStateGaussian
from bayes_cf.means import MeanOutput, make_mean
from bayes_cf.model.batch import ModelBatch
from bayes_cf.specs import ModelSpec

__all__ = ["CarFollowingModel", "PLATE", "SITE_ACCEL", "SITE_STATES", "nugget_treatment", "white_nugget"]

SITE_ACCEL = "a"
SITE_STATES = "avp"
PLATE = "segments"


def white_nugget(spec: ModelSpec) -> float | None:
    """The fixed nugget of a white-noise model under the acceleration-only likelihood (else ``None``).

    There ``sigma^2 + sigma_0^2`` is all the data identify; every method (MAP, NUTS, SVI) fixes
    ``sigma_0`` at the spec's ``noise.sigma_0``, and learns ``sigma``, which the simulation draws.
    """
    diagonal = residual_class(spec.residual).diagonal
    return float(spec.noise.sigma_0) if diagonal and spec.likelihood == "accel" else None


def nugget_treatment(spec: ModelSpec) -> str:
    """How a fit treats the nugget ``sigma_0``, in words (recorded in ``fit.json``)."""
    fixed = white_nugget(spec)
    if fixed is None:
        return "learned (measurement noise of the recorded acceleration; not drawn in simulations)"
    return (f"fixed at noise.sigma_0 = {fixed:g} m/s^2: with a white residual under the acceleration-only likelihood "
            "only sigma^2 + sigma_0^2 is identified; sigma is learned and drawn in simulations")


class CarFollowingModel(nn.Module):
    """Mean model + GP residual + likelihood, built from a :class:`~bayes_cf.specs.ModelSpec`.

    Parameters
    ----------
    spec : ModelSpec
    dt : float
        The data's step in seconds.

    Attributes
    ----------
    mean : nn.Module
        The mean model (:mod:`bayes_cf.means`).
    residual : bayes_cf.kernels.GPResidual
        The GP residual (:mod:`bayes_cf.kernels`): its kernel, inputs and scales.
    sigma_0 : torch.Tensor
        The nugget standard deviation (m/s^2), stored raw with a ``Positive`` constraint.
    noise_std : torch.Tensor
        ``(s_a, s_v, s_p)`` for the multi-state likelihood (``s_a`` is ``sigma_0``).
    """

    def __init__(self, spec: ModelSpec, dt: float):
        super().__init__()
        self.spec, self.dt = spec, float(dt)
        gp = settings.gp_dtype.value()
        self.mean = make_mean(spec)
        init = spec.residual_init
        self.residual = make_residual(spec.residual, lengthscale=init.lengthscale, sigma=init.sigma)
        self.positive = Positive()
        self.raw_sigma_0 = nn.Parameter(self.positive.inverse_transform(torch.tensor(spec.noise.sigma_0, dtype=gp)),
                                        requires_grad=white_nugget(spec) is None)  # white + accel: fixed
        if spec.likelihood == "multistate":
            self.raw_sigma_vp = nn.Parameter(self.positive.inverse_transform(
                torch.tensor([spec.noise.sigma_v, spec.noise.sigma_p], dtype=gp)))

    # ------------------------------------------------------------------ parameters
    @property
    def sigma_0(self) -> torch.Tensor:
        return self.positive.transform(self.raw_sigma_0)

    @property
    def noise_std(self) -> torch.Tensor:
        return torch.cat([self.sigma_0.reshape(1), self.positive.transform(self.raw_sigma_vp)])

    def network_parameters(self):
        """Weights of the networks (these get weight decay); the rest are physical or GP parameters."""
        return [p for n, p in self.named_parameters() if n.startswith("mean.") and not n.startswith("mean.raw_")]

    def physical_parameters(self):
        ids = {id(p) for p in self.network_parameters()}
        return [p for p in self.parameters() if id(p) not in ids]

    # ------------------------------------------------------------------ pieces
    def mean_outputs(self, batch: ModelBatch, **mean_kwargs) -> MeanOutput:
        return self.mean(batch.context, batch.warmup, **mean_kwargs)

    def covariance(self, t: torch.Tensor, out: MeanOutput, kernel_params=None):
        """The residual covariance over span times ``t`` ``(n, L)`` (GP dtype; diagonal for white noise)."""
        return self.residual.covariance(t, out, kernel_params)

    def distribution(self, batch: ModelBatch, mean_kwargs=None, kernel_params=None, sigma_0=None):
        """The likelihood's distribution for a batch (batch shape ``(n,)``)."""
        out = self.mean_outputs(batch, **(mean_kwargs or {}))
        a_mean = out.a.to(batch.t.dtype)
        nugget = self.sigma_0 if sigma_0 is None else sigma_0
        if self.spec.likelihood == "accel":
            return BatchGaussian(a_mean, self.covariance(batch.t, out, kernel_params), nugget)
        # multi-state: one-step predictions of v and p from the observed state
        t = batch.t[:, :-1]
        if out.l is not None:
            out = MeanOutput(out.a[:, :-1], out.l[:, :-1], out.sigma[:, :-1])
        K = self.covariance(t, out, kernel_params)
        dt = batch.dt
        a0 = a_mean[:, :-1]
        loc = torch.stack([a0, batch.v[:, :-1] + a0 * dt,
                           batch.p[:, :-1] + batch.v[:, :-1] * dt + 0.5 * a0 * dt * dt], -2)
        noise = self.noise_std if sigma_0 is None else torch.cat([nugget.reshape(1), self.noise_std[1:]])
        return MultiStateGaussian(loc, K, noise, dt)

    @staticmethod
    def observations(batch: ModelBatch, likelihood: str) -> torch.Tensor:
        if likelihood == "accel":
            return batch.a
        return torch.stack([batch.a[:, :-1], batch.v[:, 1:], batch.p[:, 1:]], -2)

    def n_observed_steps(self, batch: ModelBatch) -> int:
        L = batch.length if self.spec.likelihood == "accel" else batch.length - 1
        return batch.n_segments * L

    # ------------------------------------------------------------------ the Pyro model
    def model(self, batch: ModelBatch, obs=None, mean_kwargs=None, kernel_params=None, sigma_0=None):
        """The Pyro model: with ``obs=None`` it samples, else it scores ``obs``.

        ``obs=True`` scores the batch's own observations.
        """
        site = SITE_ACCEL if self.spec.likelihood == "accel" else SITE_STATES
        if obs is True:
            obs = self.observations(batch, self.spec.likelihood)
        d = self.distribution(batch, mean_kwargs, kernel_params, sigma_0)
        with pyro.plate(PLATE, batch.n_segments):
            return pyro.sample(site, d, obs=obs)
