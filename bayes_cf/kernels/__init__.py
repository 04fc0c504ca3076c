"""Residual kernels over time, as GPyTorch kernels (one per file).

- :class:`SEKernel`: squared exponential;
- :class:`Matern52Kernel`: Matérn with smoothness 5/2;
- :class:`WhiteNoiseKernel`: ``sigma^2 I``, the i.i.d. ablation;
- :class:`GibbsKernel`: nonstationary, rows ``[t, l(t), sigma(t)]``.

:func:`make_kernel` builds one by name (``"se"``, ``"matern52"``, ``"white"``, ``"gibbs"``).
"""

from bayes_cf.kernels.base import StationaryResidualKernel, time_distance
from bayes_cf.kernels.gibbs_kernel import GibbsKernel, gibbs_matrix
from bayes_cf.kernels.matern52_kernel import Matern52Kernel
from bayes_cf.kernels.se_kernel import SEKernel
from bayes_cf.kernels.white_noise_kernel import WhiteNoiseKernel

__all__ = ["GibbsKernel", "KERNELS", "Matern52Kernel", "SEKernel", "StationaryResidualKernel", "WhiteNoiseKernel",
           "gibbs_matrix", "make_kernel", "time_distance"]

#: Kernel classes by the names specs use.
KERNELS = {"se": SEKernel, "matern52": Matern52Kernel, "white": WhiteNoiseKernel, "gibbs": GibbsKernel}


def make_kernel(name: str, **kwargs):
    """A residual kernel by name; keyword arguments go to its constructor."""
    try:
        cls = KERNELS[name]
    except KeyError:
        raise ValueError(f"unknown kernel {name!r} (one of {', '.join(KERNELS)})") from None
    return cls(**kwargs)
