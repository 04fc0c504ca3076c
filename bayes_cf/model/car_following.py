"""The one Pyro model for every mean x residual x likelihood.

Sample sites (module constants, documented once):

- :data:`SITE_ACCEL` (``"accel"``): the acceleration over each segment's span, ``(n, L)``, under the
  acceleration-only likelihood :class:`~bayes_cf.likelihoods.BatchGaussian`;
- :data:`SITE_STATES` (``"avp"``): acceleration, speed and position, ``(n, 3, L - 1)``, under the
  multi-state :class:`~bayes_cf.likelihoods.MultiStateGaussian`. The speed and position means are the
  one-step predictions ``v_NN(k+1) = v(k) + a_NN(k) dt`` and ``p_NN(k+1) = p(k) + v(k) dt + a_NN(k) dt^2/2``
  from the observed state, so that each state's residual is ``c_i delta_k`` plus its own noise, as the
  Kronecker covariance assumes; the last step of a span has no successor and is left out.

Both sit inside the plate :data:`PLATE` (``"segments"``). ``model(batch, obs=None)`` with ``obs=None``
samples (the predictive); with observations it scores them. With ``noise_family = "student_t"`` the two
likelihoods are :class:`~bayes_cf.likelihoods.BatchStudentT` and :class:`~bayes_cf.likelihoods.MultiStateStudentT`:
their ``log_prob`` is the collapsed variational bound, so MAP is variational EM and SVI's ELBO stays a bound.

Every method fits this one model. MAP takes it with its parameters as point values (the module's own,
optimised; flat priors, as in the paper); NUTS and SVI pass ``priors=`` (:class:`~bayes_cf.model.priors.Priors`,
from the spec's ``[priors]``), and the physical parameters become sample sites ``z_<name>``. A parameter the
spec fixes is held at its value by all three.
"""

from __future__ import annotations

import math

import pyro
import torch
from gpytorch.constraints import Positive
from torch import nn

from bayes_cf import settings
from bayes_cf.kernels import make_residual, residual_class
from bayes_cf.likelihoods import BatchGaussian, BatchStudentT, MultiStateGaussian, MultiStateStudentT
from bayes_cf.means import MeanOutput, make_mean
from bayes_cf.model.batch import ModelBatch
from bayes_cf.specs import ModelSpec

__all__ = ["CarFollowingModel", "PLATE", "SITE_ACCEL", "SITE_STATES", "nugget_treatment", "white_nugget"]

SITE_ACCEL = "accel"
SITE_STATES = "avp"
PLATE = "segments"


def white_nugget(spec: ModelSpec) -> float | None:
    """The fixed nugget of a white-noise model under the acceleration-only likelihood (else ``None``).

    There ``sigma^2 + sigma_0^2`` is all the data identify; every method (MAP, NUTS, SVI) fixes
    ``sigma_0`` at the spec's ``noise.sigma_0`` (or the value ``[priors]`` fixes it at), and learns ``sigma``,
    which the simulation draws.
    """
    diagonal = residual_class(spec.residual).diagonal
    if not (diagonal and spec.likelihood == "accel"):
        return None
    prior = spec.priors.get("sigma_0")
    return float(prior.value) if prior is not None and prior.fixed else float(spec.noise.sigma_0)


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
        self._hold_fixed()

    def _hold_fixed(self) -> None:
        """Set the parameters the spec's ``[priors]`` fixes to their values and stop their gradients."""
        fixed = self.spec.fixed()
        gp = settings.gp_dtype.value()
        with torch.no_grad():
            for name, value in fixed.items():
                if name in getattr(self.mean, "IDM_NAMES", ()):
                    self.mean.set_param(name, value)
                    getattr(self.mean, f"raw_{name}").requires_grad_(False)
                elif name in ("lengthscale", "sigma") and name in self.residual.sampled_scales:
                    setattr(self.residual, name, value)
                    self.residual.freeze(name)
                elif name == "sigma_0":
                    self.raw_sigma_0.copy_(self.positive.inverse_transform(torch.tensor(value, dtype=gp)))
                    self.raw_sigma_0.requires_grad_(False)
                elif name in ("sigma_v", "sigma_p") and self.spec.likelihood == "multistate":
                    i = 0 if name == "sigma_v" else 1
                    self.raw_sigma_vp[i] = self.positive.inverse_transform(torch.tensor(value, dtype=gp))
        held = [i for i, k in enumerate(("sigma_v", "sigma_p")) if k in fixed]
        if held and self.spec.likelihood == "multistate":
            mask = torch.ones(2, dtype=gp)
            mask[held] = 0.0
            self.raw_sigma_vp.register_hook(lambda g: g * mask)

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

    def distribution(self, batch: ModelBatch, mean_kwargs=None, kernel_params=None, sigma_0=None, noise_vp=None):
        """The likelihood's distribution for a batch (batch shape ``(n,)``); the keywords replace the module's
        own values (the mean's parameters, the residual's scales, the nugget, ``(sigma_v, sigma_p)``)."""
        out = self.mean_outputs(batch, **(mean_kwargs or {}))
        a_mean = out.a.to(batch.t.dtype)
        nugget = self.sigma_0 if sigma_0 is None else sigma_0
        noise = self.spec.noise
        student = self.spec.noise_family == "student_t"
        if self.spec.likelihood == "accel":
            K = self.covariance(batch.t, out, kernel_params)
            if student:
                return BatchStudentT(a_mean, K, nugget, noise.nu, noise.weight_iterations)
            return BatchGaussian(a_mean, K, nugget)
        # multi-state: one-step predictions of v and p from the observed state
        t = batch.t[:, :-1]
        if out.l is not None:
            out = MeanOutput(out.a[:, :-1], out.l[:, :-1], out.sigma[:, :-1])
        K = self.covariance(t, out, kernel_params)
        dt = batch.dt
        a0 = a_mean[:, :-1]
        loc = torch.stack([a0, batch.v[:, :-1] + a0 * dt,
                           batch.p[:, :-1] + batch.v[:, :-1] * dt + 0.5 * a0 * dt * dt], -2)
        vp = self.noise_std[1:] if noise_vp is None else noise_vp
        scales = torch.cat([nugget.reshape(1).to(vp.dtype), vp])
        if student:
            return MultiStateStudentT(loc, K, scales, dt, noise.nu, noise.weight_iterations)
        return MultiStateGaussian(loc, K, scales, dt)

    @staticmethod
    def observations(batch: ModelBatch, likelihood: str) -> torch.Tensor:
        if likelihood == "accel":
            return batch.a
        return torch.stack([batch.a[:, :-1], batch.v[:, 1:], batch.p[:, 1:]], -2)

    def n_observed_steps(self, batch: ModelBatch) -> int:
        L = batch.length if self.spec.likelihood == "accel" else batch.length - 1
        return batch.n_segments * L

    # ------------------------------------------------------------------ the Pyro model
    @property
    def site(self) -> str:
        """The observed site's name: :data:`SITE_ACCEL` or :data:`SITE_STATES`."""
        return SITE_ACCEL if self.spec.likelihood == "accel" else SITE_STATES

    def model(self, batch: ModelBatch, obs=None, priors=None):
        """The Pyro model: with ``obs=None`` it samples, else it scores ``obs`` (``obs=True``: the batch's own).

        ``priors`` (:class:`~bayes_cf.model.priors.Priors`): the physical parameters are drawn from them
        (NUTS, SVI, the prior predictive); without, they are the module's own point values (MAP).
        """
        if obs is True:
            obs = self.observations(batch, self.spec.likelihood)
        d = self.distribution(batch) if priors is None else self._sampled_distribution(batch, priors)
        with pyro.plate(PLATE, batch.n_segments):
            return pyro.sample(self.site, d, obs=obs)

    def _sampled_distribution(self, batch: ModelBatch, priors):
        idm, kernel, noise = priors.sample_all(batch.driver)
        held = priors.white_nugget  # white residual, acceleration-only likelihood: the nugget is not sampled
        nugget = noise.get("sigma_0")
        if nugget is None:
            nugget = torch.tensor(held, dtype=torch.float64)
        vp = torch.stack([noise["sigma_v"], noise["sigma_p"]]) if "sigma_v" in noise else None
        a_mean = self.mean(batch.context, batch.warmup, params=idm or None).a
        scales = [nugget, *kernel.values()] + ([] if vp is None else [vp])
        if not (bool(torch.isfinite(a_mean).all()) and all(bool(((x > 1e-8) & (x < 1e6)).all()) for x in scales)):
            # outside the support the sampler can handle (a warm-up proposal with v0 near 0, or a scale that
            # over- or underflows): zero density, a divergent transition for NUTS, rather than an error that
            # would end the chain; the distribution below is evaluated at the priors' medians
            pyro.factor("outside_support", torch.tensor(-math.inf, dtype=torch.float64))
            idm = {k: torch.tensor(priors.median(k), dtype=torch.float64) for k in idm}
            kernel = {k: torch.tensor(priors.median(k), dtype=torch.float64) for k in kernel}
            nugget = torch.tensor(priors.median("sigma_0") if "sigma_0" in noise else held, dtype=torch.float64)
            vp = None if vp is None else torch.tensor([priors.median("sigma_v"), priors.median("sigma_p")],
                                                      dtype=torch.float64)
        return self.distribution(batch, mean_kwargs={"params": idm} if idm else None, kernel_params=kernel or None,
                                 sigma_0=nugget, noise_vp=vp)
