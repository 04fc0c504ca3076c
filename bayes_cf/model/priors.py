"""The model's priors as Pyro statements: what NUTS and SVI sample, read from the model spec's ``[priors]``.

Every prior is log-normal and non-centred: the sampler sees the standard-normal site ``z_<name>`` and the
parameter is ``theta = median * exp(log_sd * z)`` (recorded in the posterior under its own name). A
parameter the spec fixes has no site: every method holds it at its value.

Which parameters a model samples (:meth:`Priors.names`):

- the IDM's ``v0, T, s0, a, b`` (an IDM mean);
- the residual's own scales (``lengthscale``, ``sigma`` of a stationary kernel; ``sigma`` of white noise;
  none for Gibbs, whose scales come from the context network, a point estimate);
- the nugget ``sigma_0``, except with a white residual under the acceleration-only likelihood, where
  only ``sigma^2 + sigma_0^2`` is identified and the nugget is held at ``noise.sigma_0``
  (:func:`~bayes_cf.model.car_following.white_nugget`);
- ``sigma_v``, ``sigma_p`` under the multi-state likelihood.

Hierarchical (:class:`Priors` with ``hierarchical=True``): per-driver IDM parameters around a population
mean, non-centred, ``z_d = z_pop + diag(tau) L e_d`` with ``e_d ~ N(0, I)`` (site ``z_driver``),
``tau ~ HalfNormal(hyperpriors.tau_scale)`` and ``L ~ LKJCholesky(5, hyperpriors.lkj_concentration)``
(site ``L_corr``). The batch says each segment's driver (``ModelBatch.driver``).
"""

from __future__ import annotations

import numpy as np
import pyro
import pyro.distributions as dist
import torch

from bayes_cf.errors import SpecError
from bayes_cf.means import IDM_PARAMS
from bayes_cf.specs import ModelSpec

__all__ = ["HIERARCHY_SITES", "Priors", "z_site"]

#: The hierarchical model's own sites (besides the ``z_`` sites of the pooled parameters).
HIERARCHY_SITES = ("z_pop", "tau", "L_corr", "z_driver")


def z_site(name: str) -> str:
    """The standard-normal site of parameter ``name``."""
    return f"z_{name}"


class Priors:
    """The priors of a model spec, for one model (its mean, residual and likelihood decide what is sampled).

    Parameters
    ----------
    spec : ModelSpec
    hierarchical : bool
        Per-driver IDM parameters (an IDM mean; none of its five parameters fixed).
    """

    def __init__(self, spec: ModelSpec, hierarchical: bool = False):
        from bayes_cf.kernels import residual_class
        from bayes_cf.model.car_following import white_nugget

        self.spec, self.hierarchical = spec, bool(hierarchical)
        self.table = spec.priors
        self.hyper = spec.hyperpriors
        idm = list(IDM_PARAMS) if spec.mean == "idm" else []
        self.white_nugget = white_nugget(spec)
        noise = [] if self.white_nugget is not None else ["sigma_0"]
        if spec.likelihood == "multistate":
            noise += ["sigma_v", "sigma_p"]
        self.idm = idm
        self.kernel = list(residual_class(spec.residual).sampled_scales)
        self.noise = noise
        if self.hierarchical:
            fixed = [k for k in idm if self.table[k].fixed]
            if not idm or fixed:
                raise SpecError(spec.name, "the hierarchical model takes the IDM mean with none of its five "
                                           f"parameters fixed (fixed: {', '.join(fixed) or 'none'})", key="priors")

    # ------------------------------------------------------------------ what is sampled
    def names(self) -> list[str]:
        """Every parameter the model gives a prior or a fixed value, in a stable order."""
        return self.idm + self.kernel + self.noise

    def free(self, names=None) -> list[str]:
        """The parameters among ``names`` (default: all) that are sampled, not fixed."""
        return [k for k in (self.names() if names is None else names) if not self.table[k].fixed]

    def held(self) -> dict:
        """``name -> value`` of the parameters no method moves: the ones the spec fixes, and the nugget of a
        white residual under the acceleration-only likelihood."""
        out = {k: self.table[k].value for k in self.names() if self.table[k].fixed}
        if self.white_nugget is not None:
            out["sigma_0"] = self.white_nugget
        return out

    def median(self, name: str) -> float:
        p = self.table[name]
        return p.value if p.fixed else p.median

    # ------------------------------------------------------------------ Pyro statements
    def sample(self, name: str) -> torch.Tensor:
        """``theta`` of one pooled parameter: through its site ``z_<name>``, or its fixed value."""
        p = self.table[name]
        if p.fixed:
            return torch.tensor(p.value, dtype=torch.float64)
        z = pyro.sample(z_site(name), dist.Normal(torch.tensor(0.0, dtype=torch.float64), 1.0))
        return p.median * torch.exp(p.log_sd * z)

    def sample_idm(self, driver: torch.Tensor | None = None) -> dict:
        """The IDM parameters: pooled scalars, or ``(n, 1)`` per segment from its driver's (hierarchical)."""
        if not self.hierarchical:
            return {k: self.sample(k) for k in self.idm}
        if driver is None:
            raise ValueError("a hierarchical model needs the batch's driver index (ModelBatch.driver)")
        f64 = torch.float64
        D = int(driver.max()) + 1
        mu = pyro.sample("z_pop", dist.Normal(torch.zeros(5, dtype=f64), 1.0).to_event(1))
        tau = pyro.sample("tau", dist.HalfNormal(torch.full((5,), self.hyper.tau_scale, dtype=f64)).to_event(1))
        L = pyro.sample("L_corr", dist.LKJCholesky(5, torch.tensor(self.hyper.lkj_concentration, dtype=f64)))
        with pyro.plate("drivers", D):
            e = pyro.sample("z_driver", dist.Normal(torch.zeros(5, dtype=f64), 1.0).to_event(1))
        zd = mu + (tau.unsqueeze(-1) * L @ e.unsqueeze(-1)).squeeze(-1)       # (D, 5)
        per_seg = zd[..., driver, :]                                           # (n, 5)
        return {k: self.table[k].median * torch.exp(self.table[k].log_sd * per_seg[..., i:i + 1])
                for i, k in enumerate(IDM_PARAMS)}

    def sample_all(self, driver=None) -> tuple[dict, dict, dict]:
        """``(idm, kernel, noise)`` parameter dicts, each ``name -> tensor``."""
        return (self.sample_idm(driver), {k: self.sample(k) for k in self.kernel},
                {k: self.sample(k) for k in self.noise})

    # ------------------------------------------------------------------ draws as numbers
    def constrain(self, z: dict) -> dict:
        """The named parameters from draws of the sites (NumPy arrays ``(chain, draw, ...)``): every pooled
        parameter (a held one as its constant: :meth:`held`), and ``<name>_pop`` of a hierarchical model."""
        shape = np.shape(next(iter(z.values())))[:2] if z else ()
        out = {k: np.full(shape, v) for k, v in self.held().items()}
        for k in self.names():
            p = self.table[k]
            if not p.fixed and z_site(k) in z:
                out[k] = p.median * np.exp(p.log_sd * np.asarray(z[z_site(k)]))
        if self.hierarchical and "z_pop" in z:
            for i, k in enumerate(IDM_PARAMS):
                out[f"{k}_pop"] = self.table[k].median * np.exp(self.table[k].log_sd * np.asarray(z["z_pop"])[..., i])
        return out

    def draw(self, n: int, rng: np.random.Generator, names=None) -> dict:
        """``n`` independent prior draws (pooled) of ``names`` (default: all), as NumPy arrays."""
        out = {}
        for k in self.names() if names is None else names:
            p = self.table[k]
            out[k] = np.full(n, p.value) if p.fixed else p.median * np.exp(p.log_sd * rng.standard_normal(n))
        return out
